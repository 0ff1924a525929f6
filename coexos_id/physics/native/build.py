"""Compiling the plugin library: the one build step, run by the install (``setup.py``).

Standard library only, so that ``setup.py`` can load this file in pip's isolated build
environment (where ``coexos_id`` is not importable and ``mujoco`` is the pinned wheel of
``[build-system] requires``).  ``pip install -e .`` / ``pip install .`` call :func:`compile_library`
through ``setup.py``'s ``build_ext``; a developer who edits ``coexos_plugin.c`` re-runs the install
(or, quicker, ``python coexos_id/physics/native/build.py``, which compiles in place with the same
command against the environment's mujoco; run it as a file: importing the package would refuse the
stale library first).

The library carries a marker string with the mujoco version it was compiled against and the
SHA-256 of the source (:func:`build_info` reads it from the file without loading it), so the
runtime refuses a library built for another mujoco or from an older ``coexos_plugin.c``.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import re
import shlex
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "coexos_plugin.c"
LIBRARY_NAME = "libcoexos_physics.dylib" if sys.platform == "darwin" else "libcoexos_physics.so"
MARKER = b"coexos-build-info:"

NO_COMPILER = (
    "coexos-id needs a C compiler to build its native engine (the MuJoCo plugin "
    "coexos_id/physics/native/coexos_plugin.c), and none was found{tried}. Install one and re-run "
    "the install: on Debian/Ubuntu `apt-get install gcc` (or `build-essential`), on Fedora "
    "`dnf install gcc`, on macOS `xcode-select --install`; or point the CC environment variable at "
    "a compiler (`CC=clang pip install -e .`)."
)


class BuildError(RuntimeError):
    """The plugin library could not be compiled (no compiler, or the compiler failed)."""


def source_sha256(source: Path = SOURCE) -> str:
    return hashlib.sha256(Path(source).read_bytes()).hexdigest()


def mujoco_dir() -> Path:
    """The installed mujoco package's folder (found without importing it)."""
    spec = importlib.util.find_spec("mujoco")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError("the mujoco package is not installed (it is a build requirement: pyproject.toml)")
    return Path(next(iter(spec.submodule_search_locations))).resolve()


def mujoco_version(mdir: Path) -> str:
    """The wheel's version, from ``mujoco/_version.py``, else from the libmujoco file name."""
    text = (mdir / "_version.py").read_text() if (mdir / "_version.py").exists() else ""
    m = re.search(r"""__version__\s*=\s*['"]([^'"]+)['"]""", text)
    if m:
        return m.group(1)
    m = re.search(r"libmujoco\.so\.(\d+\.\d+\.\d+)", " ".join(p.name for p in mdir.glob("libmujoco*")))
    if m:
        return m.group(1)
    raise BuildError(f"cannot tell the version of the mujoco wheel in {mdir}")


def libmujoco(mdir: Path) -> Path:
    libs = sorted(mdir.glob("libmujoco.so*")) + sorted(mdir.glob("libmujoco*.dylib"))
    if not libs:
        raise BuildError(f"no libmujoco in {mdir}: is the mujoco wheel complete?")
    return libs[0]


def find_compiler(cc: str | None = None) -> list[str]:
    """The C compiler command: ``cc``, else ``$CC``, else Python's own, else cc/gcc/clang on PATH."""
    candidates = [cc] if cc else [os.environ["CC"]] if os.environ.get("CC") else \
        [sysconfig.get_config_var("CC") or "", "cc", "gcc", "clang"]
    tried = []
    for c in candidates:
        words = shlex.split(c or "")
        if not words:
            continue
        tried.append(words[0])
        if shutil.which(words[0]):
            return words
    raise BuildError(NO_COMPILER.format(tried=f" (tried {', '.join(dict.fromkeys(tried))})" if tried else ""))


def compile_command(cc: list[str], out: Path, mdir: Path, source: Path = SOURCE) -> list[str]:
    lib = libmujoco(mdir)
    info = f"mujoco={mujoco_version(mdir)} source={source_sha256(source)}"
    if sys.platform == "darwin":
        link = ["-dynamiclib", str(lib), "-Wl,-rpath,@loader_path/../../../mujoco"]
    else:
        # libmujoco is found by its soname when mujoco (always imported first) has loaded it; the
        # rpath covers a regular install, where site-packages/mujoco is three folders up.
        link = ["-shared", str(lib), "-Wl,-rpath,$ORIGIN/../../../mujoco"]
    return [*cc, "-O2", "-fPIC", "-std=c11", "-D_DEFAULT_SOURCE", f"-DCOEXOS_BUILD_INFO=\"{info}\"",
            f"-I{mdir / 'include'}", str(source), "-o", str(out), *link, "-lm"]


def compile_library(out: Path | str, cc: str | None = None, source: Path = SOURCE) -> Path:
    """Compile ``coexos_plugin.c`` into the shared library ``out`` against the installed mujoco."""
    if sys.platform == "win32":
        raise BuildError("the native engine's build supports Linux and macOS only")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    mdir = mujoco_dir()
    words = find_compiler(cc)
    fd, tmp = tempfile.mkstemp(suffix=out.suffix, dir=out.parent, prefix=".tmp-")
    os.close(fd)
    cmd = compile_command(words, Path(tmp), mdir, source)
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, check=False)
    except OSError as e:
        os.unlink(tmp)
        raise BuildError(NO_COMPILER.format(tried=f" ({words[0]}: {e.strerror})")) from None
    if r.returncode != 0:
        os.unlink(tmp)
        raise BuildError(f"compiling the native engine failed:\n{shlex.join(cmd)}\n{r.stderr}")
    os.chmod(tmp, 0o755)
    os.replace(tmp, out)
    return out


def build_info(path: Path | str) -> dict[str, str]:
    """``{"mujoco": ..., "source": ...}`` from a compiled library's marker ({} if it has none)."""
    data = Path(path).read_bytes()
    i = data.find(MARKER)
    if i < 0:
        return {}
    text = data[i + len(MARKER): data.find(b"\0", i)].decode("ascii", "replace")
    return dict(kv.split("=", 1) for kv in text.split() if "=" in kv)


if __name__ == "__main__":  # developer shortcut: python coexos_id/physics/native/build.py [OUT]
    try:
        print(compile_library(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / LIBRARY_NAME))
    except BuildError as e:
        sys.exit(str(e))
