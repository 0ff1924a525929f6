"""Build step of the install: compiles the native engine (MuJoCo plugin) into the package.

Everything else about the package is in pyproject.toml.  ``pip install -e .`` and ``pip install .``
both run ``build_ext``: setuptools runs it in place for an editable install (the library lands in
``coexos_id/physics/native/``, git-ignored) and into the wheel's tree for a regular one (the
library ships inside the package).  The compile command itself is
``coexos_id/physics/native/build.py`` (loaded by path: ``coexos_id`` is not importable in pip's
isolated build environment), against the mujoco wheel pinned in ``[build-system] requires``.
"""

import importlib.util
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent
NATIVE = "coexos_id/physics/native"


def _native_build():
    spec = importlib.util.spec_from_file_location("_coexos_native_build", HERE / NATIVE / "build.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class BuildNative(build_ext):
    """``build_ext`` whose one extension is the plugin: a plain shared library, not a Python module."""

    def get_ext_filename(self, fullname):
        return str(Path(*fullname.split(".")[:-1], _native_build().LIBRARY_NAME))

    def build_extension(self, ext):
        nb = _native_build()
        out = Path(self.get_ext_fullpath(ext.name))
        try:
            nb.compile_library(out)
        except nb.BuildError as e:
            print(f"\nerror: {e}\n", file=sys.stderr)
            raise SystemExit(1) from None
        print(f"coexos-id: compiled the native engine into {out}")


setup(
    ext_modules=[Extension(NATIVE.replace("/", ".") + ".libcoexos_physics", sources=[f"{NATIVE}/coexos_plugin.c"])],
    cmdclass={"build_ext": BuildNative},
)
