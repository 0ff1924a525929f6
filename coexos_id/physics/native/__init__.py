"""Native engine: the model's physics as the C MuJoCo plugin ``coexos.physics`` (see ``engine``).

Importing this package registers the plugin with MuJoCo (once per process; :func:`register`), so
any MJCF that names it loads afterwards, e.g. ``mujoco.MjModel.from_xml_path("models/scene_native.xml")``.
``import mujoco`` alone does the same where coexos-id is installed (the package's
``mujoco.plugins`` entry point), which is how ``python -m mujoco.viewer`` finds it.  The library
is compiled by the install (``pip install -e .``, ``setup.py``); a missing or stale one raises
:class:`LibraryError` saying to re-run it.

This module stays light (no JAX: mujoco imports it); the engine's functions (``native_model``,
``write_native_params``, ``rollout``, ...) load ``engine`` on first use.
"""

from coexos_id.physics.native.library import (
    PLUGIN_NAME,
    LibraryError,
    library_path,
    register,
)

register()

__all__ = ["NSENSOR", "PLUGIN_NAME", "STATE_SPEC", "LibraryError", "controls", "initial_state",
           "layout_vector", "library_path", "load", "native_model", "native_model_for", "native_spec",
           "param_layout", "param_vector", "register", "rollout", "rollout_batch", "state_slices",
           "trajectory_from", "write_native_params"]
_ENGINE = frozenset(__all__) - {"PLUGIN_NAME", "LibraryError", "library_path", "register"}   # engine: loaded on first use


def __getattr__(name):
    if name in _ENGINE:
        from coexos_id.physics.native import engine
        return getattr(engine, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_ENGINE))
