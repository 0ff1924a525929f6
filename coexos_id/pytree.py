"""The one decorator for parameter and state sets: a frozen dataclass registered as a JAX pytree."""

from __future__ import annotations

import dataclasses

import jax


def frozen_pytree(cls):
    """``cls`` as a frozen dataclass whose fields are pytree leaves (vmap, grad and jit see through it)."""
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))
