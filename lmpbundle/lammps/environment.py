"""Where the compiled LAMMPS plugin and the deck templates live, the environment that the
wheel's LAMMPS needs (libmpi from the mpich wheel, LAMMPS_PLUGIN_PATH) and the cores this
process may run LAMMPS on.

``plugin_directory`` is the ``lammps.plugins`` entry point: LAMMPS auto-loads every
``*plugin.so`` in it at start-up.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.metadata as metadata
import importlib.util
import os
import sys
from pathlib import Path

PLUGIN_FILE = "lmpbundleplugin.so"
PACKAGE_DIR = Path(__file__).resolve().parents[1]  # lmpbundle/ (this module is lmpbundle/lammps/)


def _package_dirs() -> list[Path]:
    """Every directory that holds part of the lmpbundle package: this one (an installed wheel,
    or a source tree) and, for a source tree on ``PYTHONPATH`` or an editable install, every
    ``lmpbundle/`` on ``sys.path`` (an installed copy holds the compiled plugin)."""
    dirs = [PACKAGE_DIR]
    for entry in sys.path:
        candidate = Path(entry) / "lmpbundle"
        if candidate.is_dir() and candidate.resolve() not in dirs:
            dirs.append(candidate.resolve())
    return dirs


def plugin_directory() -> str:
    """Directory holding ``lmpbundleplugin.so`` (entry point of group ``lammps.plugins``)."""
    for d in _package_dirs():
        if (d / "_plugin" / PLUGIN_FILE).is_file():
            return str(d / "_plugin")
    raise FileNotFoundError(f"{PLUGIN_FILE} not found: reinstall lmpbundle with pip install .")


def build_digest() -> str:
    """The first 16 hex digits of a SHA-256 over the files of this lmpbundle that decide its
    numbers: its Python modules, the deck templates and the compiled plugin, each with its name
    relative to its folder (so two installs of the same code agree). It changes with any change
    to the code, where the version number may not."""
    files = [(str(p.relative_to(PACKAGE_DIR)), p) for p in PACKAGE_DIR.rglob("*.py")]
    files += [(f"templates/{p.name}", p) for p in templates_directory().glob("*.j2")]
    files.append((PLUGIN_FILE, Path(plugin_directory()) / PLUGIN_FILE))
    h = hashlib.sha256()
    for name, path in sorted(files):
        h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def templates_directory() -> Path:
    """Deck templates: installed beside the package, or the top-level ``templates/`` of a
    source checkout."""
    here = PACKAGE_DIR
    for d in [here / "templates", here.parent / "templates"] + [p / "templates" for p in _package_dirs()]:
        if (d / "minimize.in.j2").is_file():
            return d
    raise FileNotFoundError("lmpbundle deck templates not found")


@functools.cache
def mpi_library_dir() -> Path:
    """Directory of ``libmpi.so.12`` from the mpich wheel."""
    for f in metadata.files("mpich") or []:
        if f.name.startswith("libmpi.so"):
            return Path(f.locate()).resolve().parent
    raise FileNotFoundError("libmpi.so from the mpich wheel not found: pip install 'lammps[mpi]'")


def lammps_package_dir() -> Path:
    spec = importlib.util.find_spec("lammps")
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError("the lammps wheel is not installed: pip install 'lammps[mpi]'")
    return Path(spec.origin).resolve().parent


def lammps_binary() -> Path:
    return lammps_package_dir() / "lmp"


def mpirun_binary() -> Path:
    return (
        Path(sys.executable).parent / "mpirun"
        if (Path(sys.executable).parent / "mpirun").exists()
        else mpi_library_dir().parent / "bin" / "mpirun"
    )


def available_cores() -> int:
    """Cores this process may run on."""
    return len(os.sched_getaffinity(0))


def lammps_environment(base: dict | None = None) -> dict:
    """Environment for a LAMMPS subprocess: libmpi on the loader path, our plugin on
    ``LAMMPS_PLUGIN_PATH``, one OpenMP thread."""
    env = dict(os.environ if base is None else base)
    libdir = str(mpi_library_dir())
    env["LD_LIBRARY_PATH"] = ":".join(p for p in (libdir, env.get("LD_LIBRARY_PATH", "")) if p)
    env["LAMMPS_PLUGIN_PATH"] = ":".join(
        p for p in (plugin_directory(), env.get("LAMMPS_PLUGIN_PATH", "")) if p
    )
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


@functools.cache
def preload_mpi() -> None:
    """Make ``import lammps; lammps.lammps()`` work in this process (libmpi preloaded)."""
    lib = next(mpi_library_dir().glob("libmpi.so.12*"))
    ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
