"""Run a configuration into a run directory: tasks on a Dask cluster, continuation decks,
resume, logs and progress.

Run directory ``<dir>/``::

    config.toml             the configuration as given
    config.resolved.json    every default filled in, the gamma values and the task list
    results.h5              every minimum (schema: :mod:`lmpbundle.workflow.storage`)
    run.log                 every ``lmpbundle run`` on it: start, each step, warnings, failures
    status.json             each task's state (queued, running, done, failed), by the driver
    .lock                   held by the ``lmpbundle run`` (or analysis) using the directory
    tasks/<task>/           initial.data/.topology   the seeded start
                            worker.json              the worker host and pid of the last attempt,
                                                     and the step it started from
                            deck_KKKK.in, log_KKKK.lammps   the deck that started at step K
                              (LAMMPS min styles), or
                            job_KKKK.json, session_KKKK.{in,log}   the job, its LAMMPS deck and
                              log (minimizer.style = lbfgs, :mod:`lmpbundle.lammps.session`)
                            restart_KKKK.data        the start of a resumed deck (step K-1)
                            step_KKKK.{log,dump,data,topology,done}   one per minimum
                            step_KKKK.json           its record (lbfgs and rigid)
                            rigid_*.npz              a running rigid step's minima so far

A step is complete when its ``.done`` marker exists; the back-end writes the marker after the
step's log is closed and its dump, data file and record are written (the step contract of
:class:`lmpbundle.workflow.backends.Backend`; the files and the record: :mod:`lmpbundle.minimize.record`).

The driver (the Dask client) submits the unfinished tasks, largest first, to the cluster of
``[cluster]`` (:mod:`lmpbundle.workflow.cluster`; to an own local cluster as many as it has run
slots and the next as one ends, to others all at once); a worker runs it (:func:`run_task`)
from the last complete step it finds on disk, with the task's back-end
(:func:`lmpbundle.workflow.backends.backend_for`: which one, the driver does not know) and its
child process in the task directory. Only the driver writes
``results.h5``: it appends complete steps as they appear. A worker lost mid-task costs the
step in progress: Dask runs the task again and it resumes after the last complete step.
SIGINT or SIGTERM to the driver cancels the queued tasks and ends the running ones' child
processes (the workers poll a Dask event), and the driver exits. After an interruption
(SIGKILL included) ``run`` again ingests what is complete, rebuilds ``results.h5`` if it was
left unreadable, and restarts each unfinished task from its last complete minimum. LAMMPS
keeps atoms in ID order (no sorting) and the restart file holds the dump's 17 significant
digits, so a resumed run gives the same numbers bit for bit.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from importlib import metadata
from pathlib import Path

import numpy as np
from distributed import Event
from rich.console import Console
from rich.logging import RichHandler
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from .. import __version__
from ..errors import InputError, require
from ..geometry.bundle import mean_tilt
from ..lammps.datafiles import read_dump_positions, write_bundle
from ..lammps.environment import available_cores, build_digest
from ..lammps.processes import Stopped
from ..minimize.record import StepFiles, StepRecord, complete_steps
from . import cluster, storage
from .backends import backend_for
from .config import RunConfig, Task
from .protocols import initial_bundle
from .resources import footprint

POLL_S = 1.0  # the driver looks for new steps and finished tasks this often (a step takes seconds)
WIDE = 200  # console columns when stderr is not a terminal (no table cut at 80)


def versions() -> dict:
    """Versions of the software a run used; ``lmpbundle_build`` is a digest of lmpbundle's own
    code (:func:`lmpbundle.lammps.environment.build_digest`), which changes where the version
    number does not."""
    out: dict[str, str | None] = {"lmpbundle": __version__, "lmpbundle_build": build_digest()}
    for pkg in ("lammps", "mpich", "numpy", "scipy", "h5py", "distributed"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


class Interrupted(Exception):
    """The driver stopped on SIGINT or SIGTERM; the run resumes with the same command."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(f"interrupted by {signal.Signals(signum).name}")


@dataclass
class TaskState:
    task: Task
    directory: Path
    n_total: int
    n_stored: int = 0
    status: str = "pending"  # pending, queued, running, done, failed, stopped
    error: str = ""
    attempt: dict = field(default_factory=dict)  # worker.json of the running attempt
    last: dict = field(default_factory=dict)
    non_converged: list = field(default_factory=list)


def _work(state: TaskState, defects) -> float:
    """A task's remaining work, for the order tasks start in (largest first, so that the
    longest does not start last): its estimated vertex count times its steps to go."""
    t = state.task
    return footprint(defects, t.R, t.length_ratio, t.l0).vertices * (state.n_total - state.n_stored)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _write_json(path: Path, obj: dict) -> None:
    _write_text(path, json.dumps(obj, indent=1) + "\n")


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


class RunDirectory(storage.RunLock):
    """The files of the run of ``config``; holds the directory's lock while open
    (:class:`lmpbundle.workflow.storage.RunLock`)."""

    def __init__(self, root: Path, config: RunConfig):
        super().__init__(root)
        self.config = config
        self.results = self.root / "results.h5"

    def task_dir(self, task: Task) -> Path:
        return self.root / "tasks" / task.name

    def clear(self) -> None:
        """Delete everything but the lock and run.log (``--force``; an lmpbundle run directory only)."""
        for p in self.root.iterdir():
            if p.name not in (".lock", "run.log"):
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()


def _comparable(resolved: dict) -> dict:
    d = json.loads(json.dumps(resolved))
    d["resources"].pop("parallel_runs", None)
    d.pop("cluster", None)
    # runs made before these keys existed: the values they ran with
    for key, default in (("pattern", "twist"), ("counter_amplitude", 0.0), ("restarts", 0), ("kick", 0.0)):
        d["protocol"].setdefault(key, default)
    if not isinstance(d["protocol"]["amplitude"], list):  # one amplitude, a number before lists
        d["protocol"]["amplitude"] = [d["protocol"]["amplitude"]]
    for t in d["tasks"]:
        t.setdefault("amplitude", d["protocol"]["amplitude"][0])
    d["minimizer"].setdefault("memory", 8)
    d["minimizer"].setdefault("max_run", None)  # no limit
    d["minimizer"].setdefault("max_run_patience", 250)  # (without a limit, no matter)
    d["minimizer"].setdefault("coarse", None)  # bundle/lbfgs had no coarse correction
    d["minimizer"].setdefault("dmax", None)  # no step cap
    if d["minimizer"].get("style", "bundle/lbfgs") != "bundle/lbfgs":
        d["minimizer"].pop("coarse")  # the other styles have none
    return d


def _differences(old: dict, new: dict, prefix: str = "") -> list[tuple[str, object, object]]:
    """(dotted key, old value, new value) wherever two resolved configurations differ (None
    where a key is absent)."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append((f"{prefix}{k}", a, b))
    return out


def _refuse_foreign(root: Path) -> None:
    """InputError unless ``root`` is absent, empty or an lmpbundle run directory (nothing is
    ever written into or deleted from another directory)."""
    if root.exists() and not root.is_dir():
        raise InputError(
            f"output directory {root} is a file; allowed: a new directory or an lmpbundle run directory"
        )
    if (
        root.exists()
        and not (root / "config.resolved.json").exists()
        and any(p.name != ".lock" for p in root.iterdir())
    ):
        raise InputError(
            f"output directory {root} exists and is not an lmpbundle run directory; "
            "allowed: a new directory or a run of the same configuration"
        )


#: what a configuration may change in a run and still extend it: the scanned lists (the new
#: tasks' parameters) and the task list itself
_EXTENDABLE = {f"bundle.{k}" for k in ("R", "length_ratio", "l0", "r_d")} | {
    "protocol.seeds",
    "protocol.amplitude",
    "tasks",
}


def _lengthened(old: dict, new: dict) -> bool:
    """True if ``new`` continues the gamma path of ``old`` (resolved, comparable forms): the
    same values first, then more (a return leg, ``protocol.gamma.return_to``, or values beyond
    the last), so that every task goes on from its last minimum."""
    a, b = old["protocol"]["gamma"], new["protocol"]["gamma"]
    return len(b) > len(a) and b[: len(a)] == a


def _added_tasks(old: dict, new: dict) -> list[str] | None:
    """Names of the tasks a configuration ``new`` adds to a run of ``old`` (resolved, comparable
    forms) when it only adds tasks or lengthens the path (:func:`_lengthened`): the same
    settings, every task of ``old`` kept as it was (name and parameters) and more scanned values;
    None when it changes anything else."""
    allowed = _EXTENDABLE | ({"protocol.gamma"} if _lengthened(old, new) else set())
    if any(k not in allowed for k, _, _ in _differences(old, new)):
        return None
    before = {t["name"]: t for t in old["tasks"]}
    after = {t["name"]: t for t in new["tasks"]}
    if any(after.get(name) != t for name, t in before.items()):
        return None
    return [name for name in after if name not in before]


@dataclass(frozen=True)
class _Extension:
    """What a configuration adds to the run a directory holds: the names of its new tasks, and
    the path's length in the run when it lengthens the gamma path (else None)."""

    added: list[str]
    steps_before: int | None


def _existing(root: Path, config: RunConfig) -> _Extension | None:
    """None if ``root`` holds no run; else what ``config`` adds to the run it holds (nothing for
    the same configuration); InputError if it holds another configuration's run."""
    _refuse_foreign(root)
    resolved = root / "config.resolved.json"
    if not resolved.exists():
        return None
    old, new = _comparable(json.loads(resolved.read_text())), _comparable(config.resolved())
    added = [] if old == new else _added_tasks(old, new)
    if added is None:
        differ = [f"{k} ({a!r} in the run, {b!r} here)" for k, a, b in _differences(old, new) if k != "tasks"]
        shown = ", ".join(differ) or "tasks"
        raise InputError(
            f"run directory {root} holds a run of a different configuration: {shown}; "
            "allowed: the same configuration (to resume), one that adds tasks to it (more values of "
            "a scanned list, more seeds) or lengthens its gamma path (the same values first), "
            "--force to start over, or another name"
        )
    return _Extension(added, len(old["protocol"]["gamma"]) if _lengthened(old, new) else None)


def _warn_other_software(recorded: dict, log: logging.Logger) -> None:
    """A warning in the run's log when the software differs from what started the run (results.h5
    records that): the steps computed from here on are then not bit for bit those of an
    uninterrupted run."""
    now = versions()
    differ = [f"{k} {recorded.get(k)} -> {v}" for k, v in now.items() if recorded.get(k) != v]
    if differ:
        log.warning(
            "the run was started with other software (%s): the steps computed from here on are not "
            "bit for bit those of an uninterrupted run (results.h5 keeps the versions it started with)",
            ", ".join(differ),
        )


def check_existing(root: Path, config: RunConfig) -> bool:
    """True if ``root`` holds a run of this configuration, or of one that this configuration
    extends by more tasks or a longer path; InputError if it holds another."""
    return _existing(root, config) is not None


def _task_attrs(config: RunConfig, task: Task, bundle) -> dict:
    return {
        "R": task.R,
        "length_ratio": task.length_ratio,
        "l0": task.l0,
        "r_d": task.r_d,
        "seed": task.seed,
        "amplitude": task.amplitude,
        "eps": config.model.eps,
        "bending": config.model.bending,
        "protocol": config.protocol.kind,
        "defects": json.dumps(config.bundle.defects),
        "n_filaments": bundle.n_filaments,
        "n_layers": bundle.n_layers,
        "n_steps_planned": len(config.protocol.gamma.values),
    }


def _initialise(run: RunDirectory, extended: bool = False) -> list[TaskState]:
    """Write config files and initial bundles (once, and again when the configuration adds tasks
    to the run: ``extended``); open or rebuild results.h5."""
    cfg = run.config
    root = run.root
    config_attrs = {"config_toml": cfg.source_text, "config_resolved": json.dumps(cfg.resolved())}
    if extended or not (root / "config.resolved.json").exists():
        _write_text(root / "config.toml", cfg.source_text)
        _write_json(root / "config.resolved.json", cfg.resolved())
    rebuild = not storage.is_readable(run.results)
    if rebuild:
        tmp = run.results.with_suffix(".h5.tmp")
        storage.create(
            tmp,
            {
                "run_name": cfg.name,
                "protocol": cfg.protocol.kind,
                **config_attrs,
                "versions": json.dumps(versions()),
            },
        )
        storage.install(tmp, run.results)
    elif extended:
        storage.set_attrs(run.results, config_attrs)
    states = []
    for task in cfg.tasks():
        d = run.task_dir(task)
        bundle = initial_bundle(cfg, task)
        if not (d / "initial.data").exists():
            d.mkdir(parents=True, exist_ok=True)
            write_bundle(bundle, d / "initial.tmp.data", title=f"lmpbundle {cfg.name} {task.name} seed")
            os.replace(d / "initial.tmp.topology", d / "initial.topology")
            os.replace(d / "initial.tmp.data", d / "initial.data")
        attrs = _task_attrs(cfg, task, bundle)
        storage.add_task(run.results, task.name, attrs, bundle.pairs, bundle.xy)
        if extended:  # a longer path: more steps planned
            storage.set_task_attrs(run.results, task.name, {"n_steps_planned": attrs["n_steps_planned"]})
        st = TaskState(task, d, len(cfg.protocol.gamma.values))
        st.n_stored, st.last, st.non_converged = storage.task_progress(run.results, task.name)
        states.append(st)
    return states


# ---- reading one complete step ---------------------------------------------------------------


def _read_step(state: TaskState, k: int) -> tuple[StepRecord, np.ndarray] | None:
    """The record and positions (N, 3) of step k if its done marker exists, else None."""
    files = StepFiles(state.directory, k)
    if not files.complete():
        return None
    _, pos = read_dump_positions(files.dump)
    return StepRecord.read(files), pos


def _wall_time(d: Path, k: int) -> float | None:
    """Seconds step k took: from the previous step's marker or the attempt's start
    (``worker.json``), whichever is later but not after step k's marker."""

    def mtime(p: Path):
        try:
            return p.stat().st_mtime
        except FileNotFoundError:
            return None

    end = mtime(StepFiles(d, k).done)
    starts = [
        t
        for t in (mtime(StepFiles(d, k - 1).done) if k else None, mtime(d / "worker.json"))
        if t is not None and end is not None and t <= end
    ]
    return end - max(starts) if starts else None


def _steps_text(indices: list[int]) -> str:
    """``-``, ``step 3``, ``steps 9, 10`` or ``12 steps: 3, 4, 5, ...``."""
    if not indices:
        return "-"
    if len(indices) <= 5:
        return ("step " if len(indices) == 1 else "steps ") + ", ".join(map(str, indices))
    return f"{len(indices)} steps: " + ", ".join(map(str, indices[:3])) + ", ..."


def _ingest(run: RunDirectory, state: TaskState, log: logging.Logger) -> int:
    """Append every complete, not yet stored step of a task to results.h5 and log it; returns how many."""
    cfg = run.config
    shape = None
    added = 0
    while state.n_stored < state.n_total:
        k = state.n_stored
        got = _read_step(state, k)
        if got is None:
            break
        rec, pos = got
        if shape is None:
            with open(state.directory / "initial.topology") as fh:
                shape = tuple(int(v) for v in next(ln for ln in fh if not ln.startswith("#")).split())
        xy = pos[:, :2].reshape(shape[0], shape[1], 2)
        rec = rec.with_(eps=cfg.model.eps, mean_tilt=mean_tilt(xy, state.task.l0))
        rec = rec.resolved(xy, cfg.minimizer.max_run)
        storage.append_step(run.results, state.task.name, k, rec, xy)
        topo = StepFiles(state.directory, k).topology
        if not topo.exists():
            shutil.copyfile(state.directory / "initial.topology", topo)
        state.n_stored += 1
        state.last = rec.stored()
        wall = _wall_time(state.directory, k)
        log.info(
            "task %s step %d (%d/%d): gamma=%.6g E_total=%.10g E_coh=%.10g evaluations=%d stop=%r wall=%s",
            state.task.name,
            k,
            k + 1,
            state.n_total,
            rec.gamma,
            rec.E_total,
            rec.E_coh,
            rec.evaluations,
            rec.stop_criterion,
            "-" if wall is None else f"{wall:.1f}s",
        )
        if not rec.converged:
            state.non_converged.append(k)
            log.warning(
                "task %s step %d (gamma=%.6g) not converged: %s (fnorm=%.3g)",
                state.task.name,
                k,
                rec.gamma,
                rec.why_not_converged(cfg.minimizer.max_run),
                rec.fnorm,
            )
        added += 1
    return added


# ---- on a worker ----------------------------------------------------------------------------


def _stop_name(run_id: str) -> str:
    return f"lmpbundle-stop-{run_id}"


def run_task(root: str, config: RunConfig, task: Task, run_id: str) -> None:
    """On a Dask worker: the remaining steps of one task, from the last complete step in its
    directory, so a task run again after its worker died goes on where it stopped (the step in
    progress is computed again, nothing before it: its files are deleted first). Records the
    worker in ``worker.json``. Does nothing once the run's stop event is set; ends its child
    process when it is set. The task's back-end (:func:`lmpbundle.workflow.backends.backend_for`)
    computes the steps."""
    stop = Event(_stop_name(run_id))
    if stop.is_set():
        return
    d = Path(root) / "tasks" / task.name
    if not (d / "initial.data").exists():
        raise InputError(
            f"task directory {d} is not visible on worker host {socket.gethostname()}; allowed: a "
            "run directory on a filesystem every worker sees"
        )
    n_total = len(config.protocol.gamma.values)
    start = complete_steps(d, n_total)
    if start == n_total:
        return
    _write_json(
        d / "worker.json",
        {"run": run_id, "host": socket.gethostname(), "pid": os.getpid(), "start_step": start},
    )
    for k in range(start, n_total):  # stale files of an interrupted step
        StepFiles(d, k).remove()
    try:
        backend_for(config).run_task(task, d, start, stop.is_set)
    except Stopped:
        return


# ---- driver ------------------------------------------------------------------------------


class _Display:
    """On stderr: rich progress bars (overall and per running task) on a terminal, plain log
    lines otherwise (:func:`_run_log`); the summary table at the end, at full width."""

    def __init__(self, console: Console, states: list[TaskState]):
        self.console = console
        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(),
            TextColumn("left"),
            TimeRemainingColumn(),
            console=console,
            disable=not console.is_terminal,
        )
        total = sum(s.n_total for s in states)
        self.overall = self.progress.add_task(
            "all steps", total=total, completed=sum(s.n_stored for s in states), status=""
        )
        self.rows = {}
        for s in states:
            self.rows[s.task.name] = self.progress.add_task(
                f"  {s.task.name}",
                total=s.n_total,
                completed=s.n_stored,
                status=self._status(s),
                visible=False,
            )

    @staticmethod
    def _status(s: TaskState) -> str:
        if s.status == "failed":
            return "[red]FAILED"
        if not s.last:
            return s.status
        g = s.last["gamma"]
        flag = f" [yellow]{len(s.non_converged)} not converged" if s.non_converged else ""
        return f"gamma={g:.4g} E={s.last['E_total']:.6g}{flag}"

    def update(self, states: list[TaskState]) -> None:
        for s in states:
            self.progress.update(
                self.rows[s.task.name],
                completed=s.n_stored,
                status=self._status(s),
                visible=s.status == "running",
            )
        self.progress.update(self.overall, completed=sum(s.n_stored for s in states))

    def table(self, states: list[TaskState]) -> Table:
        t = Table(title="lmpbundle run summary")
        for col in (
            "task",
            "steps",
            "last gamma",
            "E_total",
            "E_coh",
            "<theta> (deg)",
            "not converged",
            "status",
        ):
            t.add_column(col)
        for s in states:
            L = s.last
            nc = _steps_text(s.non_converged)
            t.add_row(
                s.task.name,
                f"{s.n_stored}/{s.n_total}",
                f"{L['gamma']:.4g}" if L else "-",
                f"{L['E_total']:.8g}" if L else "-",
                f"{L['E_coh']:.8g}" if L else "-",
                f"{np.degrees(L['mean_tilt']):.3f}" if L else "-",
                f"[yellow]{nc}" if s.non_converged else nc,
                "[red]failed" if s.status == "failed" else s.status,
            )
        return t


def _console(quiet: bool) -> Console:
    console = Console(stderr=True, quiet=quiet)
    if not console.is_terminal:
        console.width = max(console.width, WIDE)
    return console


@contextmanager
def _run_log(path: Path, console: Console, quiet: bool):
    """The run's logger: INFO and up appended to ``path`` (run.log); on stderr (unless quiet)
    the same as plain lines when it is not a terminal, else warnings above the progress bars."""
    log = logging.getLogger("lmpbundle.run")
    log.setLevel(logging.INFO)
    log.propagate = False
    to_file = logging.FileHandler(path)
    to_file.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    handlers: list[logging.Handler] = [to_file]
    if not quiet:
        if console.is_terminal:
            handlers.append(RichHandler(logging.WARNING, console=console, show_path=False))
        else:
            plain = logging.StreamHandler(sys.stderr)
            plain.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%H:%M:%S"))
            handlers.append(plain)
    for h in handlers:
        log.addHandler(h)
    try:
        yield log
    finally:
        for h in handlers:
            log.removeHandler(h)
            h.close()


class _StopSignals:
    """SIGINT and SIGTERM to the driver set ``signum`` (the run then stops in order); a second
    one acts as it would without this (KeyboardInterrupt, termination). Main thread only."""

    def __enter__(self):
        self.signum = None
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        self.signum = signum
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def stopped(self) -> bool:
        return self.signum is not None


class _Status:
    """``status.json``: the run (driver pid and host, cluster, state) and each task's state,
    rewritten when it changes (read by :func:`run_status`)."""

    def __init__(self, path: Path, run_id: str, where: str, dashboard: str | None):
        self.path = path
        self.head = {
            "run_id": run_id,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": datetime.now().isoformat(timespec="seconds"),
            "cluster": where,
            "dashboard": dashboard,
        }
        self._last: dict | None = None

    def write(self, states: list[TaskState], state: str) -> None:
        body = {
            **self.head,
            "state": state,
            "tasks": {s.task.name: {"state": s.status, "error": s.error} for s in states},
        }
        if body != self._last:
            _write_json(self.path, body)
            self._last = body


def _follow(
    run: RunDirectory,
    pending: list[TaskState],
    futures: dict,
    submit_next: Callable[..., None],
    run_id: str,
    display: _Display,
    states: list[TaskState],
    status: _Status,
    stop: _StopSignals,
    log: logging.Logger,
) -> None:
    """Ingest steps and note started and finished tasks until all are finished or a stop signal;
    ``futures`` holds the submitted tasks' futures (None once ended), and ``submit_next(future)``
    submits the next as one ends."""
    while not stop.stopped():
        for s in pending:
            if s.status in ("queued", "running"):
                w = _read_json(s.directory / "worker.json")
                if w.get("run") == run_id and w != s.attempt:
                    if s.attempt:
                        log.warning(
                            "task %s: worker %s pid %s was lost; Dask runs the task again",
                            s.task.name,
                            s.attempt["host"],
                            s.attempt["pid"],
                        )
                    s.status, s.attempt = "running", w
                    log.info(
                        "task %s running on %s (pid %s) from step %d",
                        s.task.name,
                        w["host"],
                        w["pid"],
                        w["start_step"],
                    )
            f = futures.get(s.task.name)
            if f is None:  # not submitted yet, or ended and released
                continue
            _ingest(run, s, log)
            if f.done() and s.status in ("queued", "running"):
                _ingest(run, s, log)
                exc = f.exception()
                if exc is not None:
                    s.status, s.error = "failed", str(exc)
                elif s.n_stored < s.n_total:
                    s.status, s.error = "failed", "the task ended before every step was complete"
                else:
                    s.status = "done"
                if s.status == "failed":
                    log.error(
                        "task %s failed after %d of %d steps: %s", s.task.name, s.n_stored, s.n_total, s.error
                    )
                else:
                    log.info("task %s done: %d steps", s.task.name, s.n_total)
                submit_next(f)
                futures[s.task.name] = None  # its (None) result is released
        display.update(states)
        status.write(states, "running")
        if all(s.status in ("done", "failed") for s in pending):
            return
        time.sleep(POLL_S)


@dataclass(frozen=True)
class RunSummary:
    directory: Path
    tasks: list[dict]
    failed: list[str]
    non_converged: dict
    computed_steps: int
    metastable: dict = field(default_factory=dict)


def execute(config: RunConfig, root: str | Path, force: bool = False, quiet: bool = False) -> RunSummary:
    """Run (or resume) ``config`` into directory ``root``; see the module docstring. The lock is
    taken before anything is written or (``force``) deleted. Raises :class:`Interrupted` after
    an orderly stop on SIGINT or SIGTERM."""
    root = Path(root)
    res, spec = config.resources, config.cluster
    if spec.kind == "local":
        cores = available_cores()
        require(
            res.ranks_per_run * res.parallel_runs <= cores,
            "resources.ranks_per_run * resources.parallel_runs",
            res.ranks_per_run * res.parallel_runs,
            f"<= {cores} (cores available to this process)",
        )
    _refuse_foreign(root)
    t0 = time.monotonic()
    tasks = config.tasks()
    n_total = len(config.protocol.gamma.values)
    with ExitStack() as stack:
        stop = stack.enter_context(_StopSignals())

        def connect():
            return stack.enter_context(cluster.connect(spec, res, len(tasks), root / "cluster-logs"))

        client, where = connect() if spec.kind == "scheduler" else (None, "")
        created = not root.exists()
        run = stack.enter_context(RunDirectory(root, config))
        extension = None if force else _existing(root, config)
        added = extension.added if extension else []
        steps_before = extension.steps_before if extension else None
        console = _console(quiet)
        log = stack.enter_context(_run_log(root / "run.log", console, quiet))
        log.info(
            "start: run %s, lmpbundle %s, %d tasks of %d steps, driver pid %d on %s",
            config.name,
            __version__,
            len(tasks),
            n_total,
            os.getpid(),
            socket.gethostname(),
        )
        link = None
        try:
            if force or any(complete_steps(run.task_dir(t), n_total) < n_total for t in tasks):
                if client is None:
                    client, where = connect()
                link = cluster.dashboard(client, spec)
                log.info("cluster: %s%s", where, f", dashboard {link}" if link else "")
                if spec.kind == "scheduler":
                    cluster.check_resources(client, res.ranks_per_run)
                if spec.kind != "local":
                    log.info("waiting for a worker to check that it sees %s", root)
                cluster.check_shared(client, root, res.ranks_per_run, stop.stopped)
        except InputError as exc:
            log.error("%s", exc)
            if created:
                shutil.rmtree(root, ignore_errors=True)
            raise
        if force:
            run.clear()
        if added:
            log.info("the configuration adds tasks to the run: %s", ", ".join(added))
        if steps_before is not None:
            log.info("the configuration lengthens the gamma path: %d -> %d steps", steps_before, n_total)
        states = _initialise(run, extended=bool(added) or steps_before is not None)
        _warn_other_software(storage.run_versions(run.results), log)
        for s in states:
            _ingest(run, s, log)
            if s.n_stored == s.n_total:
                s.status = "done"
        before = sum(s.n_stored for s in states)
        display = _Display(console, states)
        work = {s.task.name: _work(s, config.bundle.defects) for s in states if s.status != "done"}
        pending = sorted(
            (s for s in states if s.task.name in work), key=lambda s: work[s.task.name], reverse=True
        )
        run_id = uuid.uuid4().hex[:8]
        status = _Status(root / "status.json", run_id, where, link)
        status.write(states, "running")
        futures: dict = {}
        if pending and not stop.stopped():
            assert client is not None, "connected above: a pending task has a step to compute"
            # Dask gives a task to a worker when it is submitted, so "largest first" would hold per
            # worker only, and it may pick a busy worker whose task has outlived the mean duration
            # over an idle one. An own cluster's slots are known: the next task is submitted as
            # one ends, to the worker that ran it. A batch-system cluster sizes itself on the
            # tasks waiting, so it gets them all at once.
            unsubmitted = list(pending)
            window = res.parallel_runs if spec.kind == "local" else len(pending)

            def submit_next(freed=None) -> None:
                if not unsubmitted or stop.stopped():
                    return
                s = unsubmitted.pop(0)
                placement = {}
                if freed is not None:  # on the worker that ran the ended task, if it is idle
                    busy = client.processing()
                    idle = [w for w in client.who_has(freed).get(freed.key, ()) if not busy.get(w)]
                    placement = {"workers": idle, "allow_other_workers": True} if idle else {}
                futures[s.task.name] = client.submit(
                    run_task,
                    str(root.resolve()),
                    config,
                    s.task,
                    run_id,
                    key=f"{cluster.TASK_PREFIX}-{s.task.name}-{run_id}",
                    resources={cluster.RESOURCE: res.ranks_per_run},
                    pure=False,
                    priority=work[s.task.name],
                    **placement,
                )

            for _ in range(window):
                submit_next()
            for s in pending:
                s.status = "queued"
            with display.progress:
                _follow(run, pending, futures, submit_next, run_id, display, states, status, stop, log)
        if stop.stopped():
            if futures:
                assert client is not None  # they were submitted to it
                client.cancel([f for f in futures.values() if f is not None], force=True)
                Event(_stop_name(run_id), client=client).set()
            for s in pending:
                if s.status not in ("done", "failed"):
                    _ingest(run, s, log)
                    s.status = "stopped"
            status.write(states, "interrupted")
        else:
            status.write(states, "finished")
        display.console.print(display.table(states))
        for s in states:
            if s.status == "failed":
                display.console.print(f"[red]task {s.task.name} failed:[/red] {s.error}")
        computed = sum(s.n_stored for s in states) - before
        if stop.stopped():
            log.warning(
                "stopped by %s after %.1f s, %d steps computed; the same command resumes",
                signal.Signals(stop.signum).name,
                time.monotonic() - t0,
                computed,
            )
            raise Interrupted(stop.signum)
        failed = [s.task.name for s in states if s.status == "failed"]
        log.info(
            "end: %d steps computed in %.1f s, %d of %d tasks done%s",
            computed,
            time.monotonic() - t0,
            sum(s.status == "done" for s in states),
            len(states),
            f", failed: {', '.join(failed)}" if failed else "",
        )
        metastable = storage.metastable_by_task(run.results)
        for name, steps in metastable.items():
            log.warning(
                "task %s: metastable minima at steps %s (the next step's configuration is lower at "
                "their B: E_total must not fall as B grows along a branch of minima)",
                name,
                ", ".join(map(str, steps)),
            )
        return RunSummary(
            root,
            [
                {"task": s.task.name, "steps": s.n_stored, "planned": s.n_total, "status": s.status}
                for s in states
            ],
            failed,
            {s.task.name: s.non_converged for s in states if s.non_converged},
            computed,
            metastable,
        )


# ---- status of a run directory ------------------------------------------------------------


def run_status(root: str | Path) -> dict:
    """Each task's state (done, running, queued, failed, stopped) and steps done / planned,
    from the run directory alone (step markers, ``status.json``, the lock); works while a run
    is going. ``stopped``: not finished and no run going (the same ``lmpbundle run`` resumes)."""
    root = Path(root)
    resolved = _read_json(root / "config.resolved.json")
    if not resolved:
        raise InputError(
            f"{root} is not an lmpbundle run directory (no config.resolved.json); allowed: a "
            "directory written by lmpbundle run"
        )
    recorded = _read_json(root / "status.json")
    live = recorded.get("state") == "running" and storage.in_use(root)
    n_total = len(resolved["protocol"]["gamma"])
    rows = []
    for t in resolved["tasks"]:
        d = root / "tasks" / t["name"]
        rec = recorded.get("tasks", {}).get(t["name"], {})
        steps = complete_steps(d, n_total)
        state = rec.get("state", "queued")
        if steps == n_total:
            state = "done"
        elif state in ("pending", "queued", "running") and not live:
            state = "stopped"
        w = _read_json(d / "worker.json") if state == "running" else {}
        rows.append(
            {
                "task": t["name"],
                "state": state,
                "steps": steps,
                "planned": n_total,
                "worker": f"{w['host']} pid {w['pid']}" if w else "",
                "error": rec.get("error", ""),
            }
        )
    run = {k: recorded.get(k) for k in ("pid", "host", "started", "cluster", "dashboard", "state")}
    return {"name": resolved["name"], "directory": str(root), "live": live, "run": run, "tasks": rows}
