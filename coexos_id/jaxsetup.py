"""JAX process settings in one place: quiet start-up, persistent compilation cache and precision.

MJX programs take 15-100 s to compile on a CPU; the persistent cache makes
the second run of any command (and every test session after the first) skip
that.  Set ``COEXOS_JAX_CACHE`` to move the cache, or to ``off`` to disable it.

:func:`quiet_startup` silences the notices of optional parts we do not use, where they come from:
MJX's ``print`` of "Failed to import warp" (the GPU Warp backend; not installed, not needed), JAX's
INFO lines probing for a TPU, and MJX's INFO "Using JAX default device".  Everything else, a warp
that is installed but broken included, still shows.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import logging
import os
import sys
from pathlib import Path

_DONE = False
_QUIET = False

# MJX's mujoco/mjx/warp/__init__.py prints these when the optional ``warp`` package is absent.
_WARP_MODULE = "mujoco.mjx.warp"
_WARP_ABSENT = ("Failed to import warp: No module named 'warp'",
                "Failed to import mujoco_warp: No module named 'warp'")


class NoticeFilter(logging.Filter):
    """Drops records whose message starts with one of ``prefixes`` (the root logger's INFO notices of MJX)."""

    def __init__(self, prefixes: tuple[str, ...]):
        super().__init__()
        self.prefixes = prefixes

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.levelno < logging.WARNING and str(record.msg).startswith(self.prefixes))


class _QuietWarpFinder(importlib.abc.MetaPathFinder):
    """Imports ``mujoco.mjx.warp`` with stdout captured; prints back every line but the two 'absent' notices."""

    def find_spec(self, name, path=None, target=None):
        if name != _WARP_MODULE:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        real = spec.loader.exec_module

        def exec_module(module):
            buf = io.StringIO()
            try:
                with contextlib.redirect_stdout(buf):
                    real(module)
            finally:
                kept = [ln for ln in buf.getvalue().splitlines() if ln.strip() not in _WARP_ABSENT]
                if kept:
                    print("\n".join(kept))
        spec.loader.exec_module = exec_module
        return spec


def quiet_startup() -> None:
    """Silence the foreign notices named in the module docstring (idempotent; imports nothing heavy)."""
    global _QUIET
    if _QUIET:
        return
    _QUIET = True
    if _WARP_MODULE not in sys.modules:
        sys.meta_path.insert(0, _QuietWarpFinder())
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)      # "Unable to initialize backend 'tpu'"
    logging.getLogger().addFilter(NoticeFilter(("Using JAX default device",)))


def configure(x64: bool = False) -> None:
    """Enable the compilation cache (idempotent) and optionally float64."""
    global _DONE
    import jax
    quiet_startup()
    if x64:
        jax.config.update("jax_enable_x64", True)
    if _DONE:
        return
    _DONE = True
    where = os.environ.get("COEXOS_JAX_CACHE", str(Path.home() / ".cache" / "coexos-id" / "jax"))
    if where.lower() == "off":
        return
    Path(where).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
