"""What building or running a bundle needs (memory, disk, time), estimated before anything is
built, against what this machine has (memory, disk; its cores:
:func:`lmpbundle.lammps.environment.available_cores`).

Size: N_f ~ (2 pi / sqrt 3) (1 - Q / 6) R^2 + 2 R filaments (the hexagonal lattice has
2 / sqrt 3 sites per Delta0^2; disclinations of total charge Q remove (Q > 0) or insert
(Q < 0) Q sixths of the disk; 2 R for the boundary sites; within 10 % from R = 3 on), and
N_v = round(L / l0) + 1 layers, N_f N_v vertices. Costs per unit, calibrated on a 2-core
x86-64 machine (docs/conventions.md, "Resources"):

* ``lmpbundle build``: memory 100 MB + 650 B per vertex (the data file's text is formed
  whole before it is written), time 1.2 ms per filament (the Volterra construction) + 20 us
  per vertex (formatting, writing), 125 B per vertex on disk;
* one running task (a sweep's minimiser process, or a rigid minimisation): memory 150 MB +
  2 kB per vertex (LAMMPS with the plugin peaked at 195 MB for 122,706 vertices; the L-BFGS
  history and the preconditioner's vectors) + 24 (N_f^2 + N_v^2) B (the preconditioner's two
  dense eigendecompositions, float64, with their workspace).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import psutil

from ..errors import InputError
from ..geometry.bundle import n_layers_for

BUILD_BASE_BYTES = 100e6
BUILD_BYTES_PER_VERTEX = 650.0
BUILD_SECONDS_PER_FILAMENT = 1.2e-3
BUILD_SECONDS_PER_VERTEX = 20e-6
FILE_BYTES_PER_VERTEX = 125.0
RUN_BASE_BYTES = 150e6
RUN_BYTES_PER_VERTEX = 2000.0
RUN_BYTES_PER_DENSE_ENTRY = 24.0
_CHARGE = {"none": 0, "5": 1, "7": -1}
_UNITS = {"kB": 1e3, "MB": 1e6, "GB": 1e9, "TB": 1e12}


def available_memory() -> int:
    """Memory (bytes) the machine can give without swapping (``psutil``: MemAvailable)."""
    return int(psutil.virtual_memory().available)


def _size(n_bytes: float) -> str:
    unit = next((u for u in ("TB", "GB", "MB") if n_bytes >= _UNITS[u]), "kB")
    return f"{n_bytes / _UNITS[unit]:.3g} {unit}"


def _duration(seconds: float) -> str:
    return (
        f"{seconds:.2g} s"
        if seconds < 120
        else f"{seconds / 60:.2g} min"
        if seconds < 7200
        else f"{seconds / 3600:.2g} h"
    )


@dataclass(frozen=True)
class Footprint:
    """Estimated size of a bundle (module docstring) and what building and running it cost
    (bytes, seconds)."""

    n_filaments: int
    n_layers: int

    @property
    def vertices(self) -> int:
        return self.n_filaments * self.n_layers

    @property
    def build_memory(self) -> float:
        return BUILD_BASE_BYTES + BUILD_BYTES_PER_VERTEX * self.vertices

    @property
    def build_seconds(self) -> float:
        return BUILD_SECONDS_PER_FILAMENT * self.n_filaments + BUILD_SECONDS_PER_VERTEX * self.vertices

    @property
    def file_bytes(self) -> float:
        return FILE_BYTES_PER_VERTEX * self.vertices

    @property
    def run_memory(self) -> float:
        dense = float(self.n_filaments) ** 2 + float(self.n_layers) ** 2
        return RUN_BASE_BYTES + RUN_BYTES_PER_VERTEX * self.vertices + RUN_BYTES_PER_DENSE_ENTRY * dense

    def describe(self, R: float, length_ratio: float, l0: float) -> str:
        return (
            f"R = {R:g}, L/R = {length_ratio:g}, l0 = {l0:g} gives ~{self.n_filaments:,} filaments x "
            f"{self.n_layers:,} layers = {self.vertices:.3g} vertices"
        )


def footprint(defects, R: float, length_ratio: float, l0: float) -> Footprint:
    """The estimated :class:`Footprint` of a bundle; ``defects`` as in
    :class:`lmpbundle.geometry.bundle.BundleInfo` (a name or ``(x, y, q)`` triples)."""
    charge = _CHARGE.get(defects, 0) if isinstance(defects, str) else sum(q for *_, q in defects)
    nf = int(np.ceil(2 * np.pi / np.sqrt(3) * (1 - charge / 6) * R**2 + 2 * R))
    return Footprint(nf, n_layers_for(length_ratio * R, l0))


def require_build_fits(fp: Footprint, output: Path, field: str, value, what: str) -> None:
    """Refuse a build whose estimated memory or file size exceeds what is free (``output``: the
    data file to be written, whose nearest existing directory is asked for its free space)."""
    memory = available_memory()
    where = next(p for p in Path(output).absolute().parents if p.exists())
    disk = shutil.disk_usage(where).free
    if fp.build_memory > memory or fp.file_bytes > disk:
        raise InputError(
            f"{field} = {value!r} is invalid: {what}; building it needs ~{_size(fp.build_memory)} "
            f"of memory ({_size(memory)} available) and ~{_size(fp.file_bytes)} of disk "
            f"({_size(disk)} free in {where}), and would take ~{_duration(fp.build_seconds)}; "
            "allowed: a bundle that fits (smaller R, L/R, or a larger l0)"
        )


def require_run_fits(footprints: list[Footprint], parallel_runs: int, field: str, value, what: str) -> None:
    """Refuse a run whose ``parallel_runs`` largest tasks at once need more memory than is
    available (estimate of the module docstring)."""
    per_task = sorted((fp.run_memory for fp in footprints), reverse=True)
    need = sum(per_task[:parallel_runs])
    memory = available_memory()
    if need > memory:
        raise InputError(
            f"{field} = {value!r} is invalid: {what}; running it needs ~{_size(per_task[0])} "
            f"of memory per task, ~{_size(need)} for {min(parallel_runs, len(per_task))} task(s) "
            f"at once ({_size(memory)} available); allowed: a bundle that fits (smaller R, "
            "L/R, a larger l0, or fewer resources.parallel_runs)"
        )
