"""LAMMPS in this process (the wheel's Python module, one rank) for minimisers driven from Python.

A :class:`LammpsSession` reads a bundle with the plugin's styles from a deck rendered by
:func:`lmpbundle.lammps.decks.render_deck` (written beside the log: the exact input). Each
:meth:`~LammpsSession.energy_gradient` puts new positions into the atoms and runs ``run 1 pre no
post no`` with no integrator: one evaluation of bending + cohesion; LAMMPS re-neighbours when
atoms moved more than half the skin, and the contact fix keeps its adapted windows between
calls. :meth:`~LammpsSession.reset` (``run 0``, a full set-up) starts every minimisation from
the same window state, so its numbers depend on its start only (a resumed sweep repeats an
uninterrupted one bit for bit).

:func:`minimize_lbfgs` is the ``lbfgs`` minimiser: :mod:`lmpbundle.minimize.lbfgs` with the
preconditioner of :mod:`lmpbundle.minimize.precondition` on a session's forces. :func:`run_sweep_job`
is the child process of the session back-end (:class:`lmpbundle.workflow.backends.SessionBackend`):
the steps of a job file (:func:`write_sweep_job`) by the step contract of
:class:`lmpbundle.workflow.backends.Backend`.
"""

from __future__ import annotations

import json
import os
import sys
import threading
from dataclasses import asdict
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from ..energy.model import Model
from ..geometry.bundle import Bundle, largest_run
from ..minimize import lbfgs
from ..minimize.precondition import REBUILD_EVERY, BundlePreconditioner
from ..minimize.record import RESULT_EXPRESSIONS, StepFiles, StepRecord, result_print, step_header
from ..minimize.settings import Minimizer
from .datafiles import read_bundle, topology_path, write_bundle
from .decks import NEIGHBOR_SKIN, angle_coeff_command, communication_cutoff, render_deck
from .environment import lammps_environment, preload_mpi

_CREATE = threading.Lock()  # LAMMPS's plugin registry is process-global
DRIVER_COMMENT = (
    "Python drives the minimisation: lmpbundle's preconditioned L-BFGS (lmpbundle.minimize.lbfgs, in the",
    "Python process that runs this LAMMPS as a library) sets the atoms' x, y and runs",
    "'run 1 pre no post no' for each evaluation of the energy and forces, and sets B with",
    "angle_coeff at each step of a sweep. This deck only sets the system up; LAMMPS's own",
    "minimize command is not used.",
)


class LammpsSession:
    """One in-process LAMMPS holding ``bundle`` (positions in atom-ID order = reference order)."""

    def __init__(
        self,
        bundle: Bundle,
        model: Model,
        workdir: Path,
        name: str = "session",
        data_file: Path | None = None,
        topology_file: Path | None = None,
        skin: float = NEIGHBOR_SKIN,
    ):
        preload_mpi()
        os.environ["LAMMPS_PLUGIN_PATH"] = lammps_environment()["LAMMPS_PLUGIN_PATH"]  # read by lammps()
        from lammps import lammps

        workdir = Path(workdir).resolve()
        workdir.mkdir(parents=True, exist_ok=True)
        if data_file is None:
            data_file, topology_file = write_bundle(bundle, workdir / f"{name}.data")
        elif topology_file is None:
            topology_file = topology_path(data_file)  # its companion, as read_bundle takes it
        deck = render_deck(
            data_file=str(Path(data_file).resolve()),
            topology_file=str(Path(topology_file).resolve()),
            model=model,
            comm_cutoff=communication_cutoff(bundle),
            mode="energy",
            title=f"in-process LAMMPS ({name})",
            comment=DRIVER_COMMENT,
            skin=skin,
        )
        self.deck_path = workdir / f"{name}.in"
        self.deck_path.write_text(deck)
        self.shape = bundle.xy.shape
        self.model = model
        with _CREATE:
            self.lmp = lammps(cmdargs=["-screen", "none", "-log", str(workdir / f"{name}.log"), "-nocite"])
        self.lmp.file(str(self.deck_path))
        n = self.shape[0] * self.shape[1]
        if self.lmp.get_natoms() != n:
            raise ValueError(f"data file holds {self.lmp.get_natoms()} atoms, the bundle {n}")

    def command(self, line: str) -> None:
        self.lmp.command(line)

    def set_model(self, model: Model) -> None:
        """New bending stiffness (eps, l0 and the bending variant are the deck's)."""
        self.command(angle_coeff_command(model))
        self.model = model

    def reset(self) -> None:
        """A full set-up (``run 0``): re-neighbouring and the contact fix's initial windows."""
        self.command("run 0")

    def energy_gradient(self, flat: np.ndarray) -> tuple[float, np.ndarray]:
        """E_total and its gradient w.r.t. the flat (N_f N_v 2) in-plane positions."""
        x = self.lmp.numpy.extract_atom("x")
        ids = self.lmp.numpy.extract_atom("id")
        pos = flat.reshape(-1, 2)
        x[:, :2] = pos if _identity(ids) else pos[ids - 1]
        self.command("run 1 pre no post no")
        f = self.lmp.numpy.extract_atom("f")
        ids = self.lmp.numpy.extract_atom("id")
        if _identity(ids):
            grad = -f[:, :2]
        else:  # LAMMPS reordered its atoms
            grad = np.empty((len(ids), 2))
            grad[ids - 1] = -f[:, :2]
        return float(self.lmp.get_thermo("pe")), grad.ravel()

    def close(self) -> None:
        self.lmp.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _identity(ids: np.ndarray) -> bool:
    return ids[0] == 1 and ids[-1] == len(ids) and bool(np.all(np.diff(ids) == 1))


def minimize_lbfgs(
    session: LammpsSession,
    start: np.ndarray,
    minimizer: Minimizer,
    preconditioner: BundlePreconditioner,
    callback=None,
) -> lbfgs.LbfgsResult:
    """Preconditioned L-BFGS from ``start`` (N_f, N_v, 2) on the session's forces, after a
    :meth:`~LammpsSession.reset`; ``preconditioner`` for the session's model. BLAS runs on one
    thread meanwhile: its idle threads spin on the core LAMMPS computes on and slow down both the
    preconditioner and the L-BFGS vector updates."""
    session.reset()
    return minimize_function(session.energy_gradient, start, minimizer, preconditioner, callback)


def minimize_function(
    fun, start: np.ndarray, minimizer: Minimizer, preconditioner: BundlePreconditioner, callback=None
) -> lbfgs.LbfgsResult:
    """Preconditioned L-BFGS on any ``fun(flat xy) -> (E, grad)`` (a session's or the numpy
    reference's) with ``minimizer``'s tolerances, caps and ``max_run``, BLAS on one thread; P
    rebuilt with the slope stiffness of the current state when it has moved
    (``BundlePreconditioner.rebuilt``)."""
    current = preconditioner

    def run_of(x):
        return largest_run(x.reshape(preconditioner.shape))

    def rebuild(x):
        nonlocal current
        new = current.rebuilt(x.reshape(current.shape))
        if new is None:
            return None
        current = new
        return new.apply

    with threadpool_limits(1, user_api="blas"):
        return lbfgs.minimize(
            fun,
            np.asarray(start, float).ravel(),
            preconditioner.apply,
            etol=minimizer.etol,
            ftol=minimizer.ftol,
            maxiter=int(minimizer.maxiter),
            maxeval=int(minimizer.maxeval),
            memory=int(minimizer.memory),
            callback=callback,
            rebuild=rebuild,
            rebuild_every=REBUILD_EVERY,
            run_of=run_of,
            max_run=minimizer.max_run,
            patience=minimizer.max_run_patience,
        )


def _q(path: Path | str) -> str:
    """A path for a LAMMPS command (quoted: paths may hold spaces)."""
    return f'"{Path(path).resolve()}"'


def minimize_step(
    session: LammpsSession,
    start: np.ndarray,
    minimizer: Minimizer,
    preconditioner: BundlePreconditioner,
    log: Path,
    dump: Path | None = None,
    data: Path | None = None,
    header: str | None = None,
) -> tuple[StepRecord, np.ndarray]:
    """One minimisation with the files a deck's minimisation writes: LAMMPS's ``log`` (the
    ``header`` line, the final ``run 0`` and its LMPBUNDLE_RESULT line; the evaluations
    themselves are not logged), the minimum as a ``dump`` frame (17 digits) and a ``data`` file.
    Returns the record (no gamma or B) and xy."""
    session.command(f"log {_q(log)}")
    if header:
        session.command(f'print "{header}"')
    session.command("log none")
    res = minimize_lbfgs(session, start, minimizer, preconditioner)
    session.energy_gradient(res.x)  # the atoms hold the last trial, not the minimum
    session.command(f"log {_q(log)} append")
    session.command(
        f'print "LMPBUNDLE_LBFGS stop={res.stop_criterion} iterations={res.iterations} '
        f'evaluations={res.evaluations} E_initial={res.E_initial!r}"'
    )
    session.command("run 0")
    session.command(f'print "{result_print()}"')
    energies = {k: float(session.lmp.extract_variable(k)) for k, _ in RESULT_EXPRESSIONS}
    rec = StepRecord.from_result(res, **energies)
    if dump is not None:
        session.command(
            f"write_dump all custom {_q(dump)} id mol type x y z modify sort id format float %.17g"
        )
    if data is not None:
        session.command(f"write_data {_q(data)} nocoeff")
    return rec, res.x.reshape(session.shape)


def write_sweep_job(
    path: Path,
    *,
    name: str,
    data_file: str,
    topology_file: str,
    eps: float,
    l0: float,
    bending: str,
    minimizer: Minimizer,
    steps: list[tuple[int, float, float]],
) -> None:
    """``job_KKKK.json`` for :func:`run_sweep_job`: the session's name (its deck and log
    ``NAME.{in,log}``), the start and its topology (names relative to the job's directory),
    the model but B, the minimiser and the steps as (index, gamma, B)."""
    job = {
        "name": name,
        "data_file": data_file,
        "topology_file": topology_file,
        "eps": eps,
        "l0": l0,
        "bending": bending,
        "minimizer": asdict(minimizer),
        "steps": [{"index": k, "gamma": g, "B": B} for k, g, B in steps],
    }
    Path(path).write_text(json.dumps(job, indent=1) + "\n")


def run_sweep_job(job_file: Path) -> None:
    """Every step of a continuation job (``job_KKKK.json`` in a task directory,
    :func:`write_sweep_job`): one session, each step from the previous minimum at its own B, by
    the step contract of :class:`lmpbundle.workflow.backends.Backend` (files: :class:`StepFiles`)."""
    job_file = Path(job_file).resolve()
    job = json.loads(job_file.read_text())
    d = job_file.parent
    bundle = read_bundle(d / job["data_file"], d / job["topology_file"])
    minimizer = Minimizer(**job["minimizer"])
    first = job["steps"][0]
    model = Model(B=first["B"], eps=job["eps"], l0=job["l0"], bending=job["bending"])
    base = BundlePreconditioner.for_bundle(bundle, model)
    xy = bundle.xy
    with LammpsSession(
        bundle,
        model,
        d,
        name=job["name"],
        data_file=d / job["data_file"],
        topology_file=d / job["topology_file"],
    ) as session:
        for step in job["steps"]:
            files = StepFiles(d, step["index"])
            model = Model(B=step["B"], eps=job["eps"], l0=job["l0"], bending=job["bending"])
            session.set_model(model)  # 1. B
            rec, xy = minimize_step(
                session,
                xy,
                minimizer,
                base.for_model(model, xy=xy),  # the slope term of this step's start
                files.log,  # 2.-5.
                files.dump,
                files.data,
                header=step_header(step["index"], step["gamma"], step["B"]),
            )
            rec.with_(gamma=step["gamma"], B=step["B"]).write(files)  # 6. the record
            files.mark_done()  # 7. .done


if __name__ == "__main__":  # the child process of the session back-end (lmpbundle.workflow.backends)
    run_sweep_job(Path(sys.argv[1]))
