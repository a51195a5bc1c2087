"""The Dask cluster a run's tasks go to (``[cluster]`` of the configuration, :class:`ClusterSpec`).

Placement: a task asks for ``resources.ranks_per_run`` units of the worker resource
``cores`` (:data:`RESOURCE`) and one worker thread. ``local``: a LocalCluster of
``parallel_runs`` worker processes, one thread and ``cores = ranks_per_run`` each, so one task
per worker; jobqueue kinds: one worker per job with ``cluster.cores`` threads and as many
``cores``, so a job runs ``cluster.cores // ranks_per_run`` tasks at once; ``scheduler``: the
workers must be started with ``--resources cores=N`` (N cores each may use).

The workers run the tasks' child processes (LAMMPS, or the lmpbundle L-BFGS session) in the
run directory, so it must be on a filesystem every worker sees (:func:`check_shared`).
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import signal
import socket
import time
import uuid
from contextlib import contextmanager
from importlib.util import find_spec
from pathlib import Path

import dask
from distributed import Client, LocalCluster

from ..errors import InputError
from .config import ClusterSpec, Resources

RESOURCE = "cores"
CONNECT_TIMEOUT_S = 5
# a task's key is "lmpbundle-<task>-<run id>", its prefix "lmpbundle": tasks take minutes to
# hours, and adaptive jobqueue clusters size themselves on this expected duration
TASK_PREFIX = "lmpbundle"
# Dask's own periodic work is turned down: its statistical profiler samples every worker thread
# every 10 ms and its system monitor runs twice a second, about 17 % of a core for an idle
# two-worker LocalCluster (5 % with these settings), taken from the LAMMPS processes beside it;
# a task waits on a child process, so the profile would show nothing anyway
_DASK_SETTINGS = {
    "distributed.scheduler.default-task-durations": {TASK_PREFIX: "1h"},
    "distributed.worker.profile.enabled": False,
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.admin.system-monitor.gil.enabled": False,
    "distributed.admin.tick.interval": "1s",
}


def _jobqueue_class(kind: str):
    import dask_jobqueue

    return {
        "slurm": dask_jobqueue.SLURMCluster,
        "pbs": dask_jobqueue.PBSCluster,
        "sge": dask_jobqueue.SGECluster,
        "lsf": dask_jobqueue.LSFCluster,
    }[kind]


def jobqueue_cluster(spec: ClusterSpec, resources: Resources, log_directory: Path):
    """The dask-jobqueue cluster of ``spec`` (no job submitted until it scales): one worker
    process per job with ``spec.cores`` threads and the resource ``cores = spec.cores``; the
    jobs' output goes to ``log_directory``."""
    cls = _jobqueue_class(spec.kind)
    opts = {
        "cores": spec.cores,
        "memory": spec.memory,
        "processes": 1,
        "walltime": spec.walltime,
        "queue": spec.queue,
        "job_extra_directives": list(spec.job_extra),
        "worker_extra_args": ["--resources", f"{RESOURCE}={spec.cores}"],
        "log_directory": str(log_directory),
        "job_name": "lmpbundle",
        "scheduler_options": {"dashboard_address": ":0"},
        "silence_logs": "error",
    }
    opts["account" if spec.kind in ("slurm", "pbs") else "project"] = spec.account
    return cls(**{k: v for k, v in opts.items() if v is not None})


@contextmanager
def connect(spec: ClusterSpec, resources: Resources, n_tasks: int, log_directory: Path):
    """A Client of the cluster of ``spec``, and the cluster's description; an own cluster
    (local, jobqueue) is started here and closed on exit, a scheduler is only connected to.
    InputError if the scheduler does not answer within :data:`CONNECT_TIMEOUT_S` or a batch
    system's submit command is missing."""
    if spec.kind == "scheduler":
        try:
            client = Client(spec.address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise InputError(
                f"cluster.address (--scheduler) = {spec.address!r} is invalid: no Dask scheduler "
                f"answered within {CONNECT_TIMEOUT_S} s ({exc}); allowed: the address of a running "
                "scheduler"
            ) from None
        with client:
            yield client, f"scheduler {spec.address}"
        return
    if spec.kind == "local":
        with dask.config.set(_DASK_SETTINGS):  # the workers take the config at their start
            cluster = _local_cluster(resources)
        n = resources.parallel_runs
        what = f"LocalCluster of {n} worker process{'es' if n > 1 else ''}"
    else:
        submit = _jobqueue_class(spec.kind).job_cls.submit_command
        if shutil.which(submit) is None:
            raise InputError(
                f"cluster.kind = {spec.kind!r} is invalid here: its submit command {submit!r} is not "
                f"on PATH; allowed: a batch system this machine submits to, or kind = 'local'"
            )
        cluster = jobqueue_cluster(spec, resources, log_directory)
        assert spec.cores is not None  # required for a jobqueue kind (config.py)
        per_job = spec.cores // resources.ranks_per_run
        jobs = spec.adapt_max or max(1, math.ceil(n_tasks / per_job))
        cluster.adapt(minimum_jobs=spec.adapt_min, maximum_jobs=jobs)
        what = (
            f"{spec.kind} jobs of {spec.cores} cores ({per_job} tasks each), {spec.adapt_min} to {jobs} jobs"
        )
    with dask.config.set(_DASK_SETTINGS), cluster, Client(cluster, set_as_default=False) as client:
        yield client, what


def _local_cluster(resources: Resources) -> LocalCluster:
    return LocalCluster(
        n_workers=resources.parallel_runs,
        threads_per_worker=1,
        processes=True,
        resources={RESOURCE: resources.ranks_per_run},
        silence_logs=logging.ERROR,
        dashboard_address=":0",
        preload=[__name__],
    )


def dask_setup(worker) -> None:
    """Dask preload of the LocalCluster's workers: ignore SIGINT, so that a Ctrl-C on the
    terminal (sent to the whole process group) stops the run through the driver alone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def dashboard(client: Client, spec: ClusterSpec) -> str | None:
    """The dashboard address of the client's scheduler; None for a scheduler in this process
    without bokeh (its HTTP server then serves no dashboard)."""
    if spec.kind != "scheduler" and find_spec("bokeh") is None:
        return None
    return client.dashboard_link


def check_resources(client: Client, ranks: int) -> None:
    """InputError if the scheduler has workers but none offers ``ranks`` units of :data:`RESOURCE`."""
    workers = client.scheduler_info(n_workers=-1)["workers"].values()
    if workers and not any(w.get("resources", {}).get(RESOURCE, 0) >= ranks for w in workers):
        raise InputError(
            f"no worker of this scheduler offers the resource {RESOURCE} >= {ranks} "
            f"(resources.ranks_per_run); allowed: workers started with --resources {RESOURCE}=N, "
            f"N >= {ranks}"
        )


def _write_marker(path: str) -> str:
    """On a worker: write the marker ``path`` (its host and pid); returns the host."""
    host = socket.gethostname()
    Path(path).write_text(f"{host} {os.getpid()}\n")
    return host


def check_shared(client: Client, root: Path, ranks: int, stopped) -> None:
    """A worker that may run a task writes a marker in ``root``, the client reads it back;
    InputError if the worker cannot write there or the client does not see what it wrote.
    Waits for a worker as long as it takes (a batch job may queue) unless ``stopped()``."""
    marker = root / f".worker-check-{uuid.uuid4().hex}"
    future = client.submit(_write_marker, str(marker.resolve()), resources={RESOURCE: ranks}, pure=False)
    while not future.done():
        if stopped():
            future.cancel()
            return
        time.sleep(0.1)
    try:
        host = future.result()
    except OSError as exc:
        raise InputError(
            f"run directory {root} is not on a filesystem the Dask workers see (a worker failed to "
            f"write into it: {exc}); allowed: a directory every worker and this process share"
        ) from None
    try:
        seen = marker.read_text().split()[0] == host
        marker.unlink()
    except (OSError, IndexError):
        seen = False
    if not seen:
        raise InputError(
            f"run directory {root} is not on a filesystem the Dask workers see (worker host {host} "
            f"wrote {marker.name}, this process on {socket.gethostname()} does not find it); "
            "allowed: a directory every worker and this process share"
        )
