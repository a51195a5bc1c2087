"""``results.h5``: every minimum of a run (schema in docs/results.md, version ``SCHEMA_VERSION``),
and the lock of a run directory (:class:`RunLock`).

Layout::

    /                  attrs: schema_version, run_name, protocol, config_toml (as given),
                       config_resolved (JSON), versions (JSON: lmpbundle, lammps, numpy, ...)
    /tasks/<task>/     attrs: R, length_ratio, l0, r_d, seed, amplitude, eps, bending,
                       defects (JSON), n_filaments, n_layers, n_steps_planned,
                       metastable_steps (JSON list, written when a step is flagged: step k-1 is
                       metastable if step k's configuration is lower at step k-1's B, see
                       lmpbundle.energy.model.metastable_previous)
        pairs          (P, 2) int64   neighbour filaments (0-based, i < j)
        initial_xy     (N_f, N_v, 2)  the seeded, unrelaxed start
        gamma, B, eps, E_bend, E_coh, E_total, E_initial, fnorm, fmax, mean_tilt   (S,) float64
        iterations, evaluations                                                    (S,) int64
        converged                                                                  (S,) bool
        stop_criterion, stage_criteria                                             (S,) str
        positions      (S, N_f, N_v, 2) float64   x, y of each minimum (z_n = n l0)

                       one dataset of each field of the step record, with its dtype and units:
                       :class:`lmpbundle.minimize.record.StepRecord` is their only definition

    /analysis/<task>/  written by ``lmpbundle analyze RUN_DIR`` (:mod:`lmpbundle.analysis.run`);
                       row k analyses stored step ``step[k]``; fields in docs/results.md

Every dataset has a ``units`` attribute (:data:`UNITS`); text comes back as ``str``
(:func:`read_results`, :func:`read_task`; with h5py itself use ``dataset.asstr()``).

Step k of a task is row k. The durable record of a step is its files in the task directory
(dump, log, done marker); ``results.h5`` is appended one step at a time (open, write, flush,
close) and rebuilt from those files if an interruption left it unreadable. While a write is
under way the marker ``results.h5.writing`` exists: a kill in the middle of a write leaves it
(and an HDF5 file that may open but not take the next write), so :func:`is_readable` says no.
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import IO

import h5py
import numpy as np

from ..energy.model import metastable_previous
from ..errors import InputError
from ..minimize.record import DTYPES, STORED_FIELDS, StepRecord, fields_of
from ..minimize.record import UNITS as STEP_UNITS

SCHEMA_VERSION = 1
STR_FIELDS = fields_of("str")
STEP_FIELDS = STORED_FIELDS
_STR = h5py.string_dtype()
_DTYPES = {"float": np.float64, "int": np.int64, "bool": bool, "str": _STR}

# the ``units`` attribute of every dataset: LAMMPS lj units with the length unit Delta0 (the
# preferred filament spacing) and "energy" the lj energy unit; "1": a pure number (counts,
# indices, flags, gamma); "": text
UNITS = {
    "pairs": "1",
    "initial_xy": "Delta0",
    "positions": "Delta0",
    **STEP_UNITS,  # the step record's fields
    # /analysis/<task> (lmpbundle.analysis.run)
    "step": "1",
    "mean_dtheta": "rad",
    "centreline_tilt": "rad",
    "reversals": "1",
    "twist_rate": "rad / Delta0",
    "radius": "Delta0",
    "theta_r": "rad",
    "kappa_c": "1 / Delta0",
    "kappa_c_mean": "1 / Delta0",
    "kappa_c_max": "1 / Delta0",
    "keff_layer_total": "rad",
    "keff_mid": "1 / Delta0^2",
    "keff_maps": "1 / Delta0^2",
    "double_twist_maps": "1 / Delta0",
    "splay_maps": "1 / Delta0",
    "surface_vertices": "Delta0",
    "surface_K": "1 / Delta0^2",
    "surface_strain": "1",
    "surface_converged": "1",
}


class RunLock:
    """The exclusive lock on a run directory's ``.lock`` file, held while open: by the driver of
    ``lmpbundle run`` for the whole run (:class:`lmpbundle.workflow.sweep.RunDirectory`), and by
    a reader of a finished run (the analysis, the plots) while it reads. Creates the directory."""

    WAIT_S = 1.0  # a status probe holds the lock for a moment (:func:`in_use`)

    def __init__(self, root: Path):
        self.root = Path(root)
        self._lock: IO[str] | None = None

    def __enter__(self):
        self.root.mkdir(parents=True, exist_ok=True)
        lock = self._lock = open(self.root / ".lock", "a")
        deadline = time.monotonic() + self.WAIT_S
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return self
            except BlockingIOError:
                if time.monotonic() > deadline:
                    lock.close()
                    raise InputError(
                        f"run directory {self.root} is in use by another lmpbundle process "
                        f"(see lmpbundle status {self.root}); allowed: a directory no other "
                        "lmpbundle process uses"
                    ) from None
                time.sleep(0.05)

    def __exit__(self, *exc) -> None:
        if self._lock is not None:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()
            self._lock = None


def in_use(root: Path) -> bool:
    """True if a process holds the lock of run directory ``root`` (:class:`RunLock`)."""
    try:
        fh = open(Path(root) / ".lock")
    except FileNotFoundError:
        return False
    with fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(fh, fcntl.LOCK_UN)
        return False


def create(path: Path, attrs: dict) -> None:
    """A new, empty results file with the run's attributes."""
    with h5py.File(path, "w") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION
        for k, v in attrs.items():
            f.attrs[k] = v
        f.create_group("tasks")


def _marker(path: Path) -> Path:
    return Path(f"{path}.writing")


@contextmanager
def _writing(path: Path):
    """``path`` open for appending, the write marker on disk meanwhile (module docstring)."""
    marker = _marker(path)
    marker.touch()
    with h5py.File(path, "a") as f:
        yield f
        f.flush()
    marker.unlink()


def install(tmp: Path, path: Path) -> None:
    """Put a freshly created results file in place of ``path`` (atomically; clears its marker)."""
    os.replace(tmp, path)
    _marker(path).unlink(missing_ok=True)


def is_readable(path: Path) -> bool:
    """True if ``path`` is a complete results file of this schema (no interrupted write)."""
    if _marker(path).exists():
        return False
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("schema_version") == SCHEMA_VERSION and "tasks" in f
    except (OSError, KeyError):
        return False


def set_attrs(path: Path, attrs: dict) -> None:
    """Replace file attributes of ``path`` (a run extended by more tasks: its configuration)."""
    with _writing(path) as f:
        for k, v in attrs.items():
            f.attrs[k] = v


def add_task(path: Path, name: str, attrs: dict, pairs: np.ndarray, initial_xy: np.ndarray) -> None:
    """Create the group of a task (no-op if it exists)."""
    with _writing(path) as f:
        if name in f["tasks"]:
            return
        g = f["tasks"].create_group(name)
        for k, v in attrs.items():
            g.attrs[k] = v
        g["pairs"] = np.asarray(pairs, np.int64)
        g["initial_xy"] = initial_xy
        nf, nv, _ = initial_xy.shape
        for k in STEP_FIELDS:
            g.create_dataset(k, (0,), _DTYPES[DTYPES[k]], maxshape=(None,))
        g.create_dataset(
            "positions", (0, nf, nv, 2), np.float64, maxshape=(None, nf, nv, 2), chunks=(1, nf, nv, 2)
        )
        for k, d in g.items():
            d.attrs["units"] = UNITS[k]


def set_task_attrs(path: Path, name: str, attrs: dict) -> None:
    """Set attributes of an existing task's group."""
    with _writing(path) as f:
        for k, v in attrs.items():
            f["tasks"][name].attrs[k] = v


def task_progress(path: Path, name: str) -> tuple[int, dict, list[int]]:
    """Steps stored, the last step's record and the indices of non-converged steps."""
    with h5py.File(path, "r") as f:
        g = f["tasks"][name]
        n = int(g["gamma"].shape[0])
        last = {k: (g[k].asstr() if k in STR_FIELDS else g[k])[n - 1] for k in STEP_FIELDS} if n else {}
        return n, last, [int(k) for k in np.flatnonzero(~g["converged"][()])]


def append_step(path: Path, name: str, index: int, step: StepRecord, xy: np.ndarray) -> None:
    """Write step ``index`` (must be the next row) of task ``name``: every field of the record
    (all set: :meth:`lmpbundle.minimize.record.StepRecord.stored`) and the positions ``xy``."""
    row = step.stored()
    with _writing(path) as f:
        g = f["tasks"][name]
        n = g["gamma"].shape[0]
        if index != n:
            raise ValueError(f"task {name}: step {index} appended after {n} stored steps")
        for k in STEP_FIELDS:
            g[k].resize((n + 1,))
            g[k][n] = row[k]
        g["positions"].resize((n + 1,) + g["positions"].shape[1:])
        g["positions"][n] = xy
        if n > 0:
            prev = {k: float(g[k][n - 1]) for k in ("B", "E_total", "E_bend", "E_coh")}
            if np.isfinite(prev["B"]) and metastable_previous(prev, row):
                g.attrs["metastable_steps"] = json.dumps(metastable_steps(g) + [n - 1])


def metastable_steps(group) -> list[int]:
    """Steps of a task flagged as metastable (see :func:`lmpbundle.energy.model.metastable_previous`)."""
    return json.loads(group.attrs.get("metastable_steps", "[]"))


def metastable_by_task(path: Path) -> dict[str, list[int]]:
    """``{task: metastable step indices}`` for the tasks that have any."""
    with h5py.File(path, "r") as f:
        out = {name: metastable_steps(g) for name, g in f["tasks"].items()}
    return {k: v for k, v in out.items() if v}


def _read_group(g, positions: bool) -> dict:
    """Datasets as numpy arrays (text as ``str``) and the attributes of a task group."""
    out = {k: (g[k].asstr() if k in STR_FIELDS else g[k])[()] for k in g if positions or k != "positions"}
    out["attrs"] = dict(g.attrs)
    return out


def read_task(path: Path, name: str, positions: bool = True) -> dict:
    """All step fields and attributes of one task as numpy arrays."""
    with h5py.File(path, "r") as f:
        return _read_group(f["tasks"][name], positions)


def _run_attrs(f: h5py.File) -> dict:
    attrs = dict(f.attrs)
    attrs["versions"] = json.loads(attrs.get("versions", "{}"))
    return attrs


def run_versions(path: Path) -> dict:
    """The software versions a results file records (its ``versions`` attribute, decoded)."""
    with h5py.File(path, "r") as f:
        return _run_attrs(f)["versions"]


def read_results(path: str | Path, positions: bool = False) -> dict:
    """``{"attrs": run attributes, "tasks": {name: fields}}`` of a results file or run
    directory; positions only if asked."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.h5"
    with h5py.File(path, "r") as f:
        return {
            "attrs": _run_attrs(f),
            "tasks": {name: _read_group(g, positions) for name, g in f["tasks"].items()},
        }


def analysed_steps(path: Path, task: str, version: int) -> int:
    """Rows stored under /analysis/<task> by analysis ``version`` (0 if none). Rows of another
    version are removed, to be analysed again: their fields are not this version's."""
    with h5py.File(path, "r") as f:
        g = f.get(f"analysis/{task}")
        if g is None or "step" not in g:
            return 0
        if g.attrs.get("analysis_version") == version:
            return int(g["step"].shape[0])
    with _writing(path) as f:
        del f[f"analysis/{task}"]
    return 0


def append_analysis(path: Path, task: str, index: int, record: dict) -> None:
    """Append row ``index`` (must be the next) to /analysis/<task>; datasets are created on the
    first row from the record's shapes and dtypes, resizable along the first axis."""
    with _writing(path) as f:
        g = f.require_group(f"analysis/{task}")
        n = g["step"].shape[0] if "step" in g else 0
        if index != n:
            raise ValueError(f"analysis of task {task}: row {index} appended after {n} rows")
        for k, v in record.items():
            v = np.asarray(v)
            if k not in g:
                g.create_dataset(
                    k,
                    (0,) + v.shape,
                    v.dtype,
                    maxshape=(None,) + v.shape,
                    chunks=(1,) + v.shape if v.shape else (64,),
                )
                g[k].attrs["units"] = UNITS[k]
            g[k].resize((n + 1,) + v.shape)
            g[k][n] = v


def set_analysis_attrs(path: Path, task: str, attrs: dict) -> None:
    with _writing(path) as f:
        g = f.require_group(f"analysis/{task}")
        for k, v in attrs.items():
            g.attrs[k] = v


def read_analysis(path: str | Path) -> dict:
    """``{task: {field: array, "attrs": {...}}}`` of /analysis (empty if not analysed)."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.h5"
    with h5py.File(path, "r") as f:
        g = f.get("analysis")
        if g is None:
            return {}
        return {name: {**{k: t[k][()] for k in t}, "attrs": dict(t.attrs)} for name, t in g.items()}
