"""MDAnalysis interface: a data file or a run directory as a Universe, and the observables of
:mod:`lmpbundle.analysis.observables` as ``AnalysisBase`` classes over its frames.

``load(PATH.data)``: topology and the one frame from the data file (MDAnalysis DATA reader).
``load(RUN_DIR)``: topology from the first task's ``initial.data``, one frame per stored minimum
from the step dumps (MDAnalysis LAMMPSDUMP reader; tasks in results.h5 order, steps in order).
Tasks must share one topology (seeds of one bundle); pick one with ``task=`` otherwise.

Conventions: atoms are in ID order, filament (molecule/resid) major, so the positions reshape
to (N_f, N_v, 3). MDAnalysis's dump reader puts the box's lower corner at the origin and stores
float32; ``load`` shifts each frame back to the dump's coordinates (all lmpbundle observables are
translation invariant anyway). ``u.lmpbundle`` holds the run's metadata (:class:`RunInfo`) and
each frame's ``ts.data`` has ``task``, ``step``, ``seed``, ``gamma``, ``B``, ``E_total`` and
``converged``. For exact (float64) numbers use results.h5, as ``lmpbundle analyze RUN_DIR`` does.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from MDAnalysis.analysis.base import AnalysisBase

from ..errors import InputError
from ..geometry.bundle import mean_tilt
from ..lammps.datafiles import read_bundle
from ..minimize.record import StepFiles
from ..workflow.storage import read_results
from . import observables as an

ATOM_STYLE = "id resid type x y z"  # LAMMPS atom_style molecular
FRAME_FIELDS = ("task", "step", "seed", "gamma", "B", "E_total", "converged")


@dataclass(frozen=True)
class RunInfo:
    """Per-frame metadata of a loaded run (arrays of length n_frames) and the bundle's shape."""

    n_filaments: int
    n_layers: int
    l0: float
    pairs: np.ndarray
    task: np.ndarray
    step: np.ndarray
    seed: np.ndarray
    gamma: np.ndarray
    B: np.ndarray
    E_total: np.ndarray
    converged: np.ndarray
    run_attrs: dict

    @classmethod
    def of_frames(
        cls,
        n_filaments: int,
        n_layers: int,
        l0: float,
        pairs: np.ndarray,
        meta: dict[str, list],
        run_attrs: dict,
    ) -> RunInfo:
        """The info of frames whose :data:`FRAME_FIELDS` are the lists ``meta``."""
        a = {k: np.array(meta[k]) for k in FRAME_FIELDS}
        return cls(
            n_filaments,
            n_layers,
            l0,
            pairs,
            task=a["task"],
            step=a["step"],
            seed=a["seed"],
            gamma=a["gamma"],
            B=a["B"],
            E_total=a["E_total"],
            converged=a["converged"],
            run_attrs=run_attrs,
        )


class _FrameMetadata:
    """MDAnalysis on-the-fly transformation: restore the dump's origin and attach metadata."""

    def __init__(self, info: RunInfo, origins: np.ndarray):
        self.info = info
        self.origins = origins.astype(np.float32)

    def __call__(self, ts):
        k = ts.frame
        ts.positions += self.origins[k]
        for name in FRAME_FIELDS:
            ts.data[name] = getattr(self.info, name)[k].item()
        return ts


def _box_origin(dump: Path) -> np.ndarray:
    with open(dump) as fh:
        lines = [next(fh) for _ in range(8)]
    return np.array([float(lines[k].split()[0]) for k in (5, 6, 7)])


def load(path: str | Path, task: str | None = None):
    """An MDAnalysis Universe of a data file or a run directory (module docstring)."""
    import MDAnalysis as mda

    path = Path(path)
    if path.is_file():
        b = read_bundle(path)
        u = mda.Universe(str(path), topology_format="DATA", atom_style=ATOM_STYLE, dt=1.0)
        one = (path.stem, 0, -1, np.nan, np.nan, np.nan, True)  # a data file: one frame, no run
        u.lmpbundle = RunInfo.of_frames(
            b.n_filaments, b.n_layers, b.l0, b.pairs, {k: [v] for k, v in zip(FRAME_FIELDS, one)}, {}
        )
        return u
    if not (path / "results.h5").exists():
        raise InputError(f"{path}: not a data file or a run directory (no results.h5)")
    res = read_results(path)
    names = list(res["tasks"]) if task is None else [task]
    if task is not None and task not in res["tasks"]:
        raise InputError(f"task {task!r} not in {path}; allowed: {', '.join(res['tasks'])}")
    shapes = {
        (
            res["tasks"][n]["attrs"]["n_filaments"],
            res["tasks"][n]["attrs"]["n_layers"],
            res["tasks"][n]["attrs"]["l0"],
            res["tasks"][n]["attrs"]["defects"],
            res["tasks"][n]["attrs"]["R"],
            res["tasks"][n]["attrs"]["r_d"],
        )
        for n in names
    }
    if len(shapes) > 1:
        raise InputError(
            f"the tasks of {path} have different bundles; load one with task=, allowed: "
            + ", ".join(res["tasks"])
        )
    frames: list[Path] = []
    meta: dict[str, list] = {k: [] for k in FRAME_FIELDS}
    for n in names:
        t = res["tasks"][n]
        for k in range(len(t["gamma"])):
            frames.append(StepFiles(path / "tasks" / n, k).dump)
            for key, v in (
                ("task", n),
                ("step", k),
                ("seed", t["attrs"]["seed"]),
                ("gamma", t["gamma"][k]),
                ("B", t["B"][k]),
                ("E_total", t["E_total"][k]),
                ("converged", t["converged"][k]),
            ):
                meta[key].append(v)
    if not frames:
        raise InputError(f"{path} has no stored minimum yet")
    first = path / "tasks" / names[0]
    start = read_bundle(first / "initial.data")  # with its topology, checked to belong together
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Reader has no dt information")
        u = mda.Universe(
            str(first / "initial.data"),
            [str(f) for f in frames],
            topology_format="DATA",
            atom_style=ATOM_STYLE,
            format="LAMMPSDUMP",
            lammps_coordinate_convention="unscaled",
            dt=1.0,
        )
    info = RunInfo.of_frames(
        start.n_filaments,
        start.n_layers,
        float(res["tasks"][names[0]]["attrs"]["l0"]),
        start.pairs,
        meta,
        res["attrs"],
    )
    u.lmpbundle = info
    u.trajectory.add_transformations(_FrameMetadata(info, np.array([_box_origin(f) for f in frames])))
    return u


def bundle_xy(atoms, n_filaments: int) -> np.ndarray:
    """x, y of an atom group in ID order as (N_f, N_v, 2), float64."""
    pos = atoms.positions[np.argsort(atoms.ids)].astype(np.float64)
    return pos[:, :2].reshape(n_filaments, -1, 2)


class _BundleAnalysis(AnalysisBase):
    """Common set-up: the universe's bundle shape and l0 (from ``u.lmpbundle`` if present,
    otherwise from the residues and the first filament's z spacing)."""

    def __init__(self, universe, l0: float | None = None, **kwargs):
        super().__init__(universe.trajectory, **kwargs)
        self.atoms = universe.atoms
        info = getattr(universe, "lmpbundle", None)
        self.n_filaments = info.n_filaments if info else len(universe.residues)
        nv = len(self.atoms) // self.n_filaments
        if l0 is None:
            l0 = info.l0 if info else float(np.mean(np.diff(np.sort(self.atoms.positions[:nv, 2]))))
        self.l0 = float(l0)
        self.n_layers = nv

    def _xy(self):
        return bundle_xy(self.atoms, self.n_filaments)

    def _conclude(self):
        for k, v in self._frames.items():
            self.results[k] = np.asarray(v)

    def _prepare(self):
        self._frames = {}

    def _store(self, **values):
        for k, v in values.items():
            self._frames.setdefault(k, []).append(v)


class Tilt(_BundleAnalysis):
    """Per frame: ``mean_tilt``, ``mean_dtheta`` (rad), ``reversals``, ``twist_rate`` (N_v - 1,),
    and theta(r): ``radius``, ``theta_r`` (N_f,)."""

    def _single_frame(self):
        xy = self._xy()
        r, th = an.tilt_profile(xy, self.l0)
        self._store(
            mean_tilt=mean_tilt(xy, self.l0),
            mean_dtheta=an.mean_dtheta(xy, self.l0),
            reversals=an.twist_reversals(xy, self.l0),
            twist_rate=an.twist_rate(xy, self.l0),
            radius=r,
            theta_r=th,
        )


class EffectiveCurvature(_BundleAnalysis):
    """Per frame: ``keff`` (N_f, N_v; NaN at boundary vertices) and ``layer_total`` (N_v,)."""

    def _single_frame(self):
        K, totals = an.keff(self._xy(), self.l0)
        self._store(keff=K, layer_total=totals)


class TwistSplay(_BundleAnalysis):
    """Per frame: ``double_twist`` and ``splay`` densities (N_f, len(layers)) at ``layers``
    (default :func:`lmpbundle.analysis.observables.map_layers`)."""

    def __init__(self, universe, layers=None, **kwargs):
        super().__init__(universe, **kwargs)
        self.layers = an.map_layers(self.n_layers) if layers is None else np.asarray(layers, int)

    def _single_frame(self):
        dtw, spl = an.twist_splay(self._xy(), self.l0, self.layers)
        self._store(double_twist=dtw, splay=spl)


class CentrelineCurvature(_BundleAnalysis):
    """Per frame: ``kappa_c`` at each layer (N_v,) and its ``mean``."""

    def _single_frame(self):
        k = an.centreline_curvature(self._xy(), self.l0)
        self._store(kappa_c=k, mean=float(k.mean()))
