"""Minimiser back-ends: what computes the minima of a task, behind one interface (:class:`Backend`).

==============  ===========================================  ==============================
back-end        minimiser                                    where the steps run
==============  ===========================================  ==============================
DeckBackend     a LAMMPS ``min_style`` (cg, fire, hftn, ...)  a deck (``templates/sweep.in.j2``)
                                                             run by ``lmp`` (or ``mpirun``)
SessionBackend  lmpbundle's preconditioned L-BFGS (lbfgs)    a child Python process holding
                                                             LAMMPS in process
                                                             (:func:`lmpbundle.lammps.session.run_sweep_job`)
RigidBackend    scipy over straight filaments (protocol      this process (LAMMPS in process,
                ``rigid``)                                   B = 0)
==============  ===========================================  ==============================

:func:`backend_for` picks the back-end of a run configuration; the driver
(:func:`lmpbundle.workflow.sweep.run_task`) calls its :meth:`Backend.run_task` and never asks which one
it is. :func:`minimize` is one minimisation outside a sweep (``lmpbundle minimize``) with the
back-end of a :class:`~lmpbundle.minimize.settings.Minimizer`.

To add a minimiser back-end: a subclass of :class:`Backend` here (``run_task`` by the step
contract, ``minimize_one`` if it can minimise one bundle), chosen in :func:`backend_for` (and
:func:`minimizer_backend`); its style goes into :mod:`lmpbundle.minimize.settings`. A new LAMMPS
``min_style`` needs no back-end: it is a style of :class:`DeckBackend`
(:data:`lmpbundle.minimize.settings.LAMMPS_MIN_STYLES`), as is the plugin's ``bundle/minimize``
(``bundle/lbfgs``, :data:`lmpbundle.minimize.settings.DECK_STYLES`).
"""

from __future__ import annotations

import sys
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..energy.model import Model
from ..errors import LammpsError, require
from ..geometry.bundle import Bundle
from ..lammps.datafiles import format_dump_frame, read_data, read_dump_positions, write_bundle
from ..lammps.decks import SweepStep, communication_cutoff, render_deck, render_sweep_deck
from ..lammps.processes import prepare, run_child, run_deck
from ..lammps.session import LammpsSession, minimize_step, write_sweep_job
from ..minimize.precondition import BundlePreconditioner
from ..minimize.record import StepFiles, StepRecord
from ..minimize.settings import LAMMPS_MIN_STYLES, Minimizer
from .config import RunConfig, Task
from .protocols import (
    SADDLE_RTOL,
    bending_values,
    clear_checkpoints,
    initial_bundle,
    minimize_rigid_checked,
)

StopCheck = Callable[[], bool] | None


class Backend(ABC):
    """Computes the steps of a task in its directory, by the step contract.

    **The step contract** (the one statement of it; every back-end keeps it). A task is a
    path of steps k = 0, 1, ..., n - 1 at given (gamma_k, B_k) (the rigid protocol: one step,
    gamma = 0, B = inf). :meth:`run_task` computes steps ``from_step`` .. n - 1 in order, each
    from the minimum of the step before (``from_step``: from ``initial.data``, or from
    ``restart_KKKK.data``, step K - 1's dump with all its 17 digits). For each step k, in this
    order (files :class:`lmpbundle.minimize.record.StepFiles`):

    1. **set B**: ``angle_coeff 1 K`` with K of :func:`lmpbundle.energy.model.angle_coefficient`
       (rigid: B = 0, no bending);
    2. **reset**: a full set-up (``run 0``: neighbour lists and the contact fix's initial
       windows; decks: ``reset_timestep 0`` and ``minimize``'s own set-up), so that the minimum
       depends on its start alone;
    3. **minimise**, then evaluate the minimum (``run 0``, the ``LMPBUNDLE_RESULT`` line in
       ``step_KKKK.log``);
    4. **dump**: ``step_KKKK.dump``, one frame, atoms in ID order, 17 significant digits;
    5. **data file**: ``step_KKKK.data``;
    6. **record**: ``step_KKKK.json`` (:meth:`lmpbundle.minimize.record.StepRecord.write`), or, for a
       LAMMPS deck, the close of ``step_KKKK.log``, which holds it (``StepRecord.from_log``);
    7. **done**: ``step_KKKK.done``, last. A step is complete when its marker exists; nothing
       of a step without one is read, and the driver deletes such a step's files
       (``StepFiles.remove``) before it runs the task again from there.

    LAMMPS keeps atoms in ID order and every step starts from a full set-up, so a task run
    again from step K gives the numbers of an uninterrupted one bit for bit. The driver copies
    ``initial.topology`` to ``step_KKKK.topology`` and adds ``eps`` and ``mean_tilt`` to the
    record when it stores a complete step (:mod:`lmpbundle.workflow.sweep`).
    """

    def __init__(self, config: RunConfig):
        self.config = config

    @abstractmethod
    def run_task(self, task: Task, directory: Path, from_step: int, stop: StopCheck = None) -> None:
        """Steps ``from_step`` .. of ``task`` in its ``directory``; ``stop()`` True ends a child
        process and raises :class:`lmpbundle.lammps.processes.Stopped`."""

    @classmethod
    def minimize_one(
        cls,
        bundle: Bundle,
        model: Model,
        workdir: Path,
        data: Path,
        topology: Path,
        minimizer: Minimizer,
        np_ranks: int,
        output_data: str,
        dump_file: str | None,
    ) -> tuple[StepRecord, np.ndarray]:
        """One minimisation of the bundle in ``data`` (and ``topology``) in ``workdir``: the
        record (no gamma, B) and the minimum's xy."""
        raise NotImplementedError(f"{cls.__name__} does not minimise a single bundle")


def backend_for(config: RunConfig) -> Backend:
    """The back-end of a run: rigid for ``protocol.kind = "rigid"``, else the minimiser's."""
    if config.protocol.kind == "rigid":
        return RigidBackend(config)
    return minimizer_backend(config.minimizer)(config)


def minimizer_backend(minimizer: Minimizer) -> type[Backend]:
    """lbfgs: :class:`SessionBackend`; a LAMMPS min style: :class:`DeckBackend`."""
    return SessionBackend if minimizer.in_process else DeckBackend


def minimize(
    bundle: Bundle,
    model: Model,
    workdir: Path,
    minimizer: Minimizer | None = None,
    np_ranks: int = 1,
    output_data: str = "minimum.data",
    dump_file: str | None = None,
    title: str = "lmpbundle minimum",
) -> StepRecord:
    """Minimise ``bundle`` with the back-end of ``minimizer``; writes the start as
    ``input.data``, the minimum as ``output_data`` and its topology in workdir
    (:func:`lmpbundle.lammps.datafiles.write_bundle`: ``title``, the bundle's records, the box margin).
    Style ``lbfgs`` (the default): lmpbundle's L-BFGS on an in-process LAMMPS, one rank
    (``minimize.in``/``minimize.log`` are then the session's deck and the minimisation's log);
    any other: a deck with ``minimize`` run by ``lmp``, whose ``dump_file`` holds every iteration."""
    workdir = Path(workdir)
    minimizer = minimizer or Minimizer()
    data, topo = prepare(bundle, workdir)
    rec, xy = minimizer_backend(minimizer).minimize_one(
        bundle, model, workdir, data, topo, minimizer, np_ranks, output_data, dump_file
    )
    minimum = bundle.with_xy(xy)
    write_bundle(minimum, workdir / output_data, title=title)
    return rec.resolved(minimum.xy, minimizer.max_run)


class _Continuation(Backend):
    """A continuation path in gamma: steps from the previous minimum, each at its own B."""

    def _start(self, task: Task, directory: Path, from_step: int) -> tuple[Bundle, str, list[SweepStep]]:
        """The seeded bundle, the start's data file (written for a resumed task) and the steps."""
        cfg = self.config
        gammas = cfg.protocol.gamma.values
        Bs = bending_values(cfg, task)
        seed = initial_bundle(cfg, task)
        if from_step == 0:
            data = "initial.data"
        else:  # resume from the stored minimum, all digits
            _, pos = read_dump_positions(StepFiles(directory, from_step - 1).dump)
            data = f"restart_{from_step:04d}.data"
            write_bundle(
                seed.with_xy(pos[:, :2]), directory / data, title=f"lmpbundle {cfg.name} {task.name} restart"
            )
        steps = [SweepStep(k, gammas[k], float(Bs[k])) for k in range(from_step, len(gammas))]
        return seed, data, steps


class DeckBackend(_Continuation):
    """A LAMMPS min style: the steps in one deck (``deck_KKKK.in``, ``templates/sweep.in.j2``)
    run by ``lmp`` on ``resources.ranks_per_run`` ranks, its main log ``log_KKKK.lammps``; the
    step's record is its log ``step_KKKK.log``."""

    def run_task(self, task: Task, directory: Path, from_step: int, stop: StopCheck = None) -> None:
        cfg, d = self.config, directory
        seed, data, steps = self._start(task, d, from_step)
        model = Model(B=steps[0].B, eps=cfg.model.eps, l0=task.l0, bending=cfg.model.bending)
        main_log = f"log_{from_step:04d}.lammps"
        deck = render_sweep_deck(
            data_file=data,
            topology_file="initial.topology",
            model=model,
            comm_cutoff=communication_cutoff(seed),
            steps=steps,
            minimizer=cfg.minimizer,
            main_log=main_log,
            title=f"{cfg.name} {task.name} from step {from_step}",
            kick=cfg.protocol.kick,
            kick_rtol=SADDLE_RTOL,
        )
        deck_path = d / f"deck_{from_step:04d}.in"
        deck_path.write_text(deck)
        try:
            run_deck(deck_path, d, cfg.resources.ranks_per_run, log_name=main_log, stop=stop)
        except LammpsError as exc:
            logs = sorted(d.glob("step_*.log"))
            tail = "\n".join(logs[-1].read_text().strip().splitlines()[-15:]) if logs else ""
            raise LammpsError(
                f"{exc}\n--- end of {logs[-1].name if logs else 'step log'} ---\n{tail}"
            ) from None

    @classmethod
    def minimize_one(
        cls, bundle, model, workdir, data, topology, minimizer, np_ranks, output_data, dump_file
    ):
        require(
            dump_file is None or minimizer.style in LAMMPS_MIN_STYLES,
            "dump_file",
            dump_file,
            f"none with min style {minimizer.style} (a LAMMPS min-style feature)",
        )
        deck = render_deck(
            data_file=data.name,
            topology_file=topology.name,
            model=model,
            comm_cutoff=communication_cutoff(bundle),
            mode="minimize",
            minimizer=minimizer,
            output_data=output_data,
            dump_file=dump_file,
            title="minimisation",
        )
        (workdir / "minimize.in").write_text(deck)
        log = run_deck(workdir / "minimize.in", workdir, np_ranks)
        xy = read_data(workdir / output_data).positions[:, :2]  # write_data: 17 digits
        return StepRecord.from_log(log), xy


class SessionBackend(_Continuation):
    """lmpbundle's L-BFGS: the steps in a child Python process (``python -m lmpbundle.lammps.session
    job_KKKK.json``, :func:`lmpbundle.lammps.session.run_sweep_job`) holding one in-process LAMMPS
    (its deck and log ``session_KKKK.{in,log}``); the step's record is ``step_KKKK.json``."""

    def run_task(self, task: Task, directory: Path, from_step: int, stop: StopCheck = None) -> None:
        cfg, d = self.config, directory
        _, data, steps = self._start(task, d, from_step)
        name = f"session_{from_step:04d}"
        job_path = d / f"job_{from_step:04d}.json"
        write_sweep_job(
            job_path,
            name=name,
            data_file=data,
            topology_file="initial.topology",
            eps=cfg.model.eps,
            l0=task.l0,
            bending=cfg.model.bending,
            minimizer=cfg.minimizer,
            steps=[(s.index, s.gamma, s.B) for s in steps],
        )
        proc = run_child([sys.executable, "-m", "lmpbundle.lammps.session", job_path.name], d, stop)
        if proc.returncode != 0:
            log = d / f"{name}.log"
            tail = "\n".join(log.read_text().strip().splitlines()[-15:]) if log.exists() else ""
            raise LammpsError(
                f"lmpbundle L-BFGS in {d} failed (exit code {proc.returncode}):\n"
                f"{proc.stderr.strip()[-3000:]}\n--- end of {log.name} ---\n{tail}"
            )

    @classmethod
    def minimize_one(
        cls, bundle, model, workdir, data, topology, minimizer, np_ranks, output_data, dump_file
    ):
        require(np_ranks == 1, "np", np_ranks, "1 with min style lbfgs (LAMMPS in this process)")
        require(
            dump_file is None,
            "dump_file",
            dump_file,
            "none with min style lbfgs (a LAMMPS min-style feature)",
        )
        with LammpsSession(
            bundle, model, workdir, name="minimize", data_file=data, topology_file=topology
        ) as s:
            return minimize_step(
                s,
                bundle.xy,
                minimizer,
                BundlePreconditioner.for_bundle(bundle, model),
                workdir / "minimize.log",
            )


class RigidBackend(Backend):
    """The rigid protocol: one minimisation of straight filaments (scipy over lines on the
    plugin's cohesion, an in-process LAMMPS with B = 0: ``rigid.{in,log}``), checked to be a
    minimum (:func:`lmpbundle.workflow.protocols.minimize_rigid_checked`); its record (with the
    ``checks``) is ``step_0000.json``."""

    def run_task(self, task: Task, directory: Path, from_step: int, stop: StopCheck = None) -> None:
        cfg, d, p = self.config, directory, self.config.protocol
        seed = initial_bundle(cfg, task)
        model = Model(B=0.0, eps=cfg.model.eps, l0=task.l0, bending=cfg.model.bending)  # 1. B = 0
        with LammpsSession(
            seed, model, d, name="rigid", data_file=d / "initial.data", topology_file=d / "initial.topology"
        ) as session:
            session.reset()  # 2.

            def cohesion(xy):
                e, g = session.energy_gradient(np.ascontiguousarray(xy).ravel())
                return e, g.reshape(xy.shape)

            res, checks = minimize_rigid_checked(
                seed,
                task.R,
                cohesion,
                cfg.minimizer,
                p.restarts,  # 3.
                task.amplitude,
                p.counter_amplitude,
                seed=task.seed,
                checkpoint=d,
            )
        files = StepFiles(d, 0)
        out = seed.with_xy(res.xy)
        files.dump.write_text(format_dump_frame(out))  # 4.
        write_bundle(out, files.data, title=f"lmpbundle {cfg.name} {task.name} rigid minimum")  # 5.
        StepRecord.from_result(
            res,
            E_total=res.E_coh,
            E_bend=0.0,
            E_coh=res.E_coh,
            gamma=0.0,
            B=float("inf"),
            extra={"checks": checks},
        ).write(files)  # 6.
        files.mark_done()  # 7.
        clear_checkpoints(d)
