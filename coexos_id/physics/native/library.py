"""Finding, checking and registering the plugin library (no JAX: ``import mujoco`` runs this).

The library ``libcoexos_physics.so`` beside this file is compiled by the install (``setup.py``
through :mod:`coexos_id.physics.native.build`); nothing compiles at run time.  :func:`register`
loads it into MuJoCo's plugin table once per process.  It runs

* when ``coexos_id.physics.native`` is imported, and
* when ``mujoco`` is imported in an environment where coexos-id is installed: the package declares
  the entry point ``[project.entry-points."mujoco.plugins"]``, which mujoco (>= 3.3) calls at
  import, so MuJoCo's own tools (``python -m mujoco.viewer --mjcf models/scene_native.xml``) find
  the plugin ``coexos.physics`` without any setting.

``$COEXOS_NATIVE_LIB`` points at another build of the library instead.
"""

from __future__ import annotations

import ctypes
import os
import threading
from pathlib import Path

from coexos_id.physics.native import build

LIB_ENV = "COEXOS_NATIVE_LIB"
PLUGIN_NAME = "coexos.physics"

_lock = threading.RLock()       # re-entrant: register() imports mujoco, whose entry points call it
_lib: ctypes.CDLL | None = None

REINSTALL = ("re-run the install in the repository root (`pip install -e .`, what `sh .ci/with-env` runs; "
             "it compiles the plugin with the system C compiler)")


class LibraryError(ImportError):
    """The plugin library is missing or does not match this mujoco / this source."""


def library_path() -> Path:
    env = os.environ.get(LIB_ENV)
    return Path(env) if env else build.HERE / build.LIBRARY_NAME


def check(path: Path, mujoco_version: str) -> None:
    """Refuse a missing library, one built for another mujoco, or one older than ``coexos_plugin.c``."""
    if not path.is_file():
        raise LibraryError(f"the native engine's library {path} is missing: {REINSTALL}")
    info = build.build_info(path)
    if info.get("mujoco") != mujoco_version:
        raise LibraryError(f"{path} was built for mujoco {info.get('mujoco', '(unknown)')}, this is mujoco "
                           f"{mujoco_version}: {REINSTALL}")
    if os.environ.get(LIB_ENV) is None and build.SOURCE.is_file() and \
            info.get("source") != build.source_sha256(build.SOURCE):
        raise LibraryError(f"{build.SOURCE.name} changed since {path.name} was built: {REINSTALL} "
                           "(or, quicker: python coexos_id/physics/native/build.py)")


def register() -> ctypes.CDLL:
    """Load the library into MuJoCo (once per process); returns its ctypes handle."""
    global _lib
    with _lock:
        if _lib is not None:
            return _lib
        import mujoco  # may re-enter register() through mujoco's plugin entry points
        if _lib is not None:
            return _lib
        path = library_path().resolve()
        check(path, mujoco.__version__)
        mujoco.mj_loadPluginLibrary(str(path))
        lib = ctypes.CDLL(str(path))          # the same handle: dlopen does not load it twice
        for f in ("coexos_param_name", "coexos_layout_name"):
            getattr(lib, f).restype = ctypes.c_char_p
        _lib = lib
        return _lib


def entry_point() -> None:
    """``mujoco.plugins`` entry point (called by ``import mujoco``)."""
    register()
