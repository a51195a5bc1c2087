"""Runs on Dask with real clusters, LAMMPS and processes: placement, worker loss, Ctrl-C, --force,
scheduler errors, shared filesystem, SLURM job scripts, run.log, status."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from lmpbundle.errors import InputError
from lmpbundle.workflow.cluster import connect, jobqueue_cluster
from lmpbundle.workflow.config import ClusterSpec, Resources, load_config, parse_config
from lmpbundle.workflow.storage import read_results
from lmpbundle.workflow.sweep import check_existing, execute, run_status

TINY = """
name = "tiny"
[bundle]
defects = "5"
R = 2.0
length_ratio = 2.0
l0 = 0.2
[protocol]
seeds = [0, 1]
[protocol.gamma]
start = 1000.0
stop = 100.0
steps = 2
[minimizer]
style = "lbfgs"   # the tests find the task's child process (python -m lmpbundle.lammps.session) by name
etol = 1e-10
[resources]
parallel_runs = 2
"""

# one task of six steps (R = 3): each step takes long enough to be interrupted in
LONG = """
name = "long"
[bundle]
defects = "5"
R = 3.0
length_ratio = 4.0
[protocol]
seeds = [1]
[protocol.gamma]
start = 20000.0
stop = 20.0
steps = 5
[minimizer]
style = "lbfgs"   # the tests find the task's child process (python -m lmpbundle.lammps.session) by name
etol = 1e-10
[resources]
parallel_runs = 2
"""


def _write(tmp_path, text, name="cfg.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _lmpbundle(*args):
    return [sys.executable, "-c", "from lmpbundle.cli import main; main()", *args]


def _datasets(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
    return out


def _assert_same_results(a, b):
    a, b = _datasets(a / "results.h5"), _datasets(b / "results.h5")
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def _wait_for(predicate, proc, timeout=300):
    t0 = time.time()
    while not predicate():
        assert proc.poll() is None, (
            f"lmpbundle run ended (status {proc.returncode}) before the awaited moment"
        )
        assert time.time() - t0 < timeout
        time.sleep(0.01)


def _session(pid):
    """The LAMMPS session process (``lmpbundle.lammps.session``) under ``pid``, or None."""
    return next((p for p in _descendants(pid) if "lmpbundle.lammps.session" in _cmdline(p)), None)


def _children(pid):
    """Child pids of ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _descendants(pid):
    todo, out = [pid], []
    while todo:
        kids = _children(todo.pop())
        out += kids
        todo += kids
    return out


def _cmdline(pid):
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _pending(pid, sig):
    """True if ``sig`` waits to be delivered to ``pid`` (a stopped process): /proc/pid/status."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return False
    masks = [int(ln.split()[1], 16) for ln in lines if ln.startswith(("SigPnd:", "ShdPnd:"))]
    return any(m >> (sig - 1) & 1 for m in masks)


def _status(root):
    proc = subprocess.run(
        _lmpbundle("status", str(root), "--json"), capture_output=True, text=True, check=True
    )
    return {t["task"]: t for t in json.loads(proc.stdout)["tasks"]}


def test_two_local_workers_give_the_numbers_of_one(tmp_path):
    runs = {}
    for n in (1, 2):
        cfg = load_config(
            _write(tmp_path, TINY.replace("parallel_runs = 2", f"parallel_runs = {n}"), f"w{n}.toml")
        )
        runs[n] = tmp_path / f"workers{n}"
        assert execute(cfg, runs[n], quiet=True).computed_steps == 6
    _assert_same_results(runs[1], runs[2])
    # the tasks ran in Dask worker processes (worker.json), two of them with two workers
    pids = {
        n: {json.loads((runs[n] / "tasks" / t / "worker.json").read_text())["pid"] for t in ("n0", "n1")}
        for n in (1, 2)
    }
    assert len(pids[1]) == 1 and len(pids[2]) == 2 and os.getpid() not in pids[1] | pids[2]
    assert "LocalCluster of 2 worker processes" in (runs[2] / "run.log").read_text()


def test_local_workers_run_without_dask_profiler_and_with_a_slow_system_monitor(tmp_path):
    import dask

    def settings():
        get = dask.config.get
        return (get("distributed.worker.profile.enabled"), get("distributed.admin.system-monitor.interval"))

    assert settings() == (True, "500ms")  # Dask's defaults, in this process
    with connect(ClusterSpec(), Resources(parallel_runs=2), 2, tmp_path) as (client, _):
        per_worker = client.run(settings)
        assert len(per_worker) == 2 and set(per_worker.values()) == {(False, "5s")}
    assert settings() == (True, "500ms")  # nothing left behind


def test_a_killed_worker_costs_only_the_step_in_progress(tmp_path):
    cfg_path = _write(tmp_path, LONG)
    ref, cut = tmp_path / "uninterrupted", tmp_path / "killed"
    execute(load_config(cfg_path), ref, quiet=True)
    proc = subprocess.Popen(_lmpbundle("run", str(cfg_path), "--out", str(cut), "--quiet"))
    d = cut / "tasks" / "n1"
    _wait_for(lambda: (d / "step_0002.done").exists(), proc)
    session = _session(proc.pid)
    assert session is not None
    worker = int(Path(f"/proc/{session}/stat").read_text().rsplit(")", 1)[1].split()[1])
    os.kill(worker, signal.SIGKILL)
    t0 = time.time()
    while _alive(session):  # the child dies with its worker
        assert time.time() - t0 < 5
        time.sleep(0.01)
    done = {p.name: p.stat().st_mtime_ns for p in d.glob("*.done")}
    assert 3 <= len(done) < 6, sorted(done)
    assert proc.wait(timeout=300) == 0  # Dask ran the task again: the campaign completes
    _assert_same_results(ref, cut)
    # nothing complete was computed again: the markers are the ones of before the kill, the second
    # attempt started after them, and run.log records every step once
    assert {p: (d / p).stat().st_mtime_ns for p in done} == done
    attempt = json.loads((d / "worker.json").read_text())
    assert attempt["pid"] != worker and attempt["start_step"] == len(done)
    assert sorted(p.name for p in d.glob("job_*.json")) == [
        "job_0000.json",
        f"job_{attempt['start_step']:04d}.json",
    ]
    log = (cut / "run.log").read_text()
    attempts = re.findall(r"INFO task n1 running on \S+ \(pid (\d+)\) from step (\d+)", log)
    assert attempts == [(str(worker), "0"), (str(attempt["pid"]), str(len(done)))]
    assert f"WARNING task n1: worker {attempt['host']} pid {worker} was lost; Dask runs the task again" in log
    assert [len(re.findall(rf"task n1 step {k} \({k + 1}/6\):", log)) for k in range(6)] == [1] * 6


TWO_TASKS = TINY.replace("parallel_runs = 2", "parallel_runs = 1").replace("steps = 2", "steps = 8")


@pytest.fixture(scope="module")
def two_tasks_reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reference")
    out = tmp / "run"
    execute(load_config(_write(tmp, TWO_TASKS)), out, quiet=True)
    return out


@pytest.mark.parametrize(
    "target, sig", [("driver", signal.SIGINT), ("group", signal.SIGINT), ("driver", signal.SIGTERM)]
)
def test_a_signal_stops_the_run_within_seconds_and_it_resumes(tmp_path, two_tasks_reference, target, sig):
    # one worker, two tasks: the second is queued while the first runs
    cfg_path = _write(tmp_path, TWO_TASKS)
    out = tmp_path / "run"
    proc = subprocess.Popen(
        _lmpbundle("run", str(cfg_path), "--out", str(out)),
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    # the first task's session is paused in its third step while the status is read and the
    # signal is sent (its steps take a fraction of a second: the process is found beforehand,
    # so that nothing but the 10 ms poll lies between the second step's end and the pause); it
    # stays paused until the run has ended it (its SIGTERM pending, or gone), so that a loaded
    # machine cannot let it finish its steps between the signal and the end
    _wait_for(lambda: _session(proc.pid) is not None, proc)
    session = _session(proc.pid)
    _wait_for(lambda: (out / "tasks" / "n0" / "step_0001.done").exists(), proc)
    os.kill(session, signal.SIGSTOP)
    try:
        st = _status(out)
        assert (st["n0"]["state"], st["n1"]["state"], st["n1"]["steps"]) == ("running", "queued", 0)
        t0 = time.time()
        os.killpg(proc.pid, sig) if target == "group" else os.kill(proc.pid, sig)
        while _alive(session) and not _pending(session, signal.SIGTERM):
            assert time.time() - t0 < 10, "the run did not end its paused child within 10 s"
            time.sleep(0.01)
    finally:
        os.kill(session, signal.SIGCONT)
    _, err = proc.communicate(timeout=60)
    assert time.time() - t0 < 10
    assert proc.returncode == 128 + sig and "resumes with the same command" in err
    assert "Traceback" not in err and not _alive(session)
    n0 = {p.name: p.stat().st_mtime_ns for p in (out / "tasks" / "n0").iterdir()}
    assert "step_0008.done" not in n0  # n0 did not run to its end
    time.sleep(1.0)  # nothing goes on after the driver is gone
    assert {p.name: p.stat().st_mtime_ns for p in (out / "tasks" / "n0").iterdir()} == n0
    assert sorted(p.name for p in (out / "tasks" / "n1").iterdir()) == ["initial.data", "initial.topology"]
    st = {t["task"]: t for t in run_status(out)["tasks"]}
    assert st["n0"]["state"] == st["n1"]["state"] == "stopped" and st["n0"]["steps"] >= 2
    subprocess.run(_lmpbundle("run", str(cfg_path), "--out", str(out), "--quiet"), check=True)
    _assert_same_results(two_tasks_reference, out)
    assert {t["state"] for t in run_status(out)["tasks"]} == {"done"}


def test_force_is_refused_while_another_run_uses_the_directory(tmp_path):
    cfg_path = _write(tmp_path, LONG)
    out = tmp_path / "run"
    first = subprocess.Popen(_lmpbundle("run", str(cfg_path), "--out", str(out), "--quiet"))
    _wait_for(lambda: (out / "tasks" / "n1" / "step_0000.done").exists(), first)
    # the first run's LAMMPS session is paused meanwhile, so that it is still going
    session = _session(first.pid)
    assert session is not None
    os.kill(session, signal.SIGSTOP)
    before = {
        p: p.stat().st_ino for p in out.rglob("*") if p.is_file() and p.name.startswith(("config", "initial"))
    }
    try:
        forced = subprocess.run(
            _lmpbundle("run", str(cfg_path), "--out", str(out), "--force"), capture_output=True, text=True
        )
    finally:
        os.kill(session, signal.SIGCONT)
    assert forced.returncode == 2 and "is in use by another lmpbundle process" in forced.stderr
    assert "Traceback" not in forced.stderr
    assert {p: p.stat().st_ino for p in before} == before
    assert first.wait(timeout=300) == 0
    assert len(read_results(out)["tasks"]["n1"]["gamma"]) == 6
    # --force deletes lmpbundle run directories only
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    proc = subprocess.run(
        _lmpbundle("run", str(cfg_path), "--out", str(other), "--force"), capture_output=True, text=True
    )
    assert proc.returncode == 2 and "not an lmpbundle run directory" in proc.stderr
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]


def test_a_scheduler_that_does_not_answer_is_refused_before_anything_is_written(tmp_path):
    cfg_path = _write(tmp_path, TINY)
    out = tmp_path / "run"
    t0 = time.time()
    proc = subprocess.run(
        _lmpbundle("run", str(cfg_path), "--out", str(out), "--scheduler", "tcp://127.0.0.1:1"),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and time.time() - t0 < 60
    assert "no Dask scheduler answered" in proc.stderr and "tcp://127.0.0.1:1" in proc.stderr
    assert "Traceback" not in proc.stderr and not out.exists()
    proc = subprocess.run(
        _lmpbundle("run", str(cfg_path), "--out", str(out), "--scheduler", "nowhere"),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "--scheduler = 'nowhere' is invalid: allowed" in proc.stderr
    assert not out.exists()


def _unshare_works():
    return (
        shutil.which("unshare") is not None
        and subprocess.run(["unshare", "-m", "true"], capture_output=True).returncode == 0
    )


def _scheduler_address(sched_file, scheduler, timeout=120.0):
    """The address in a scheduler file, once the scheduler has written all of it.

    The scheduler creates the file before it writes the JSON, so an existing file may still be
    empty or half written."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert scheduler.poll() is None, "the Dask scheduler exited before writing its file"
        try:
            return json.loads(sched_file.read_text())["address"]
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            time.sleep(0.1)
    raise AssertionError(f"no address in {sched_file} after {timeout:.0f} s")


@pytest.mark.skipif(not _unshare_works(), reason="needs unshare -m (a private mount namespace)")
def test_external_scheduler_runs_the_sweep_and_a_worker_that_cannot_see_the_directory_is_refused(tmp_path):
    cfg_path = _write(tmp_path, TINY)
    sched_file = tmp_path / "scheduler.json"
    hidden = tmp_path / "hidden"
    hidden.mkdir()
    python_m = [sys.executable, "-m"]
    procs = [
        subprocess.Popen(
            python_m
            + [
                "distributed.cli.dask_scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--no-dashboard",
                "--scheduler-file",
                str(sched_file),
            ],
            stderr=subprocess.DEVNULL,
        )
    ]
    worker = python_m + [
        "distributed.cli.dask_worker",
        "--scheduler-file",
        str(sched_file),
        "--nthreads",
        "2",
        "--resources",
        "cores=2",
        "--no-dashboard",
    ]
    try:
        address = _scheduler_address(sched_file, procs[0])
        # a worker in its own mount namespace, where the run directory's parent is a private tmpfs
        # holding a directory of the same name
        run = hidden / "run"
        script = f"mount -t tmpfs tmpfs {hidden} && mkdir {run} && exec " + " ".join(worker)
        procs.append(subprocess.Popen(["unshare", "-m", "sh", "-c", script], stderr=subprocess.DEVNULL))
        proc = subprocess.run(
            _lmpbundle("run", str(cfg_path), "--out", str(run), "--scheduler", address),
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 2, proc.stderr
        assert "is not on a filesystem the Dask workers see" in proc.stderr and "Traceback" not in proc.stderr
        assert not run.exists()
        hidden_worker = procs.pop()
        hidden_worker.terminate()
        hidden_worker.wait()
        # a worker that shares the filesystem: the sweep runs there
        procs.append(subprocess.Popen(worker, stderr=subprocess.DEVNULL))
        out = tmp_path / "run"
        proc = subprocess.run(
            _lmpbundle("run", str(cfg_path), "--out", str(out), "--scheduler", address, "--quiet"),
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 0, proc.stderr
        assert len(read_results(out)["tasks"]["n1"]["gamma"]) == 3
        assert f"scheduler {address}" in (out / "run.log").read_text()
    finally:
        for p in procs:
            p.terminate()
            p.wait()


SLURM = (
    TINY
    + """
[cluster]
kind = "slurm"
cores = 8
memory = "16GB"
walltime = "04:00:00"
queue = "compute"
account = "bundles"
job_extra = ["--exclusive"]
adapt_max = 3
"""
)


def test_slurm_job_script_and_cluster_validation(tmp_path):
    cfg = load_config(_write(tmp_path, SLURM))
    cluster = jobqueue_cluster(cfg.cluster, cfg.resources, tmp_path / "logs")
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    for line in (
        "#SBATCH --cpus-per-task=8",
        "#SBATCH --mem=15G",
        "#SBATCH -t 04:00:00",
        "#SBATCH -p compute",
        "#SBATCH -A bundles",
        "#SBATCH --exclusive",
        f"#SBATCH -e {tmp_path / 'logs'}/",
    ):
        assert line in script, (line, script)
    command = script.strip().splitlines()[-1]
    assert command.startswith(sys.executable) and "distributed.cli.dask_worker" in command
    assert "--nthreads 8" in command and "--resources cores=8" in command
    # no sbatch here: a clear error, nothing written
    proc = subprocess.run(
        _lmpbundle("run", str(tmp_path / "cfg.toml"), "--out", str(tmp_path / "run")),
        capture_output=True,
        text=True,
    )
    assert (
        proc.returncode == 2 and "'sbatch' is not on PATH" in proc.stderr and not (tmp_path / "run").exists()
    )
    # where the tasks run is not part of the configuration a resumed run must match
    root = tmp_path / "resumable"
    root.mkdir()
    (root / "config.resolved.json").write_text(json.dumps(cfg.resolved()))
    assert check_existing(root, load_config(_write(tmp_path, TINY, "local.toml")))


@pytest.mark.parametrize(
    "cluster, field, allowed",
    [
        ({"kind": "kubernetes"}, "cluster.kind", "local, scheduler, slurm, pbs, sge, lsf"),
        ({"kind": "local", "cores": 4}, "cluster.cores", "no other key"),
        ({"kind": "scheduler"}, "cluster.address", "tcp://HOST:PORT"),
        ({"kind": "scheduler", "address": "tcp://host:70000"}, "cluster.address", "1 <= PORT <= 65535"),
        ({"kind": "slurm", "memory": "4GB"}, "cluster.cores", "given with cluster.kind = 'slurm'"),
        (
            {"kind": "slurm", "cores": 3, "memory": "4GB"},
            "cluster.cores",
            "a multiple of resources.ranks_per_run = 2",
        ),
        ({"kind": "pbs", "cores": 2, "memory": "lots"}, "cluster.memory", '"16GB"'),
        ({"kind": "sge", "cores": 2, "memory": "4GB", "walltime": "2h"}, "cluster.walltime", "HH:MM:SS"),
        (
            {"kind": "lsf", "cores": 2, "memory": "4GB", "walltime": "02:00:00"},
            "cluster.walltime",
            "HH:MM (LSF)",
        ),
        ({"kind": "slurm", "cores": 2, "memory": "4GB", "queue": ""}, "cluster.queue", "a queue"),
        (
            {"kind": "slurm", "cores": 2, "memory": "4GB", "job_extra": "--exclusive"},
            "cluster.job_extra",
            "a list",
        ),
        (
            {"kind": "slurm", "cores": 2, "memory": "4GB", "adapt_min": -1},
            "cluster.adapt_min",
            "integer >= 0",
        ),
        (
            {"kind": "slurm", "cores": 2, "memory": "4GB", "adapt_min": 4, "adapt_max": 2},
            "cluster.adapt_max",
            "integer >= max(1, cluster.adapt_min = 4)",
        ),
    ],
)
def test_cluster_values_are_checked(cluster, field, allowed):
    with pytest.raises(InputError, match=re.escape(field) + ".*" + re.escape(allowed)):
        parse_config({"minimizer": {"style": "cg"}, "resources": {"ranks_per_run": 2}, "cluster": cluster})


def test_run_log_and_plain_progress_lines(tmp_path):
    # stderr is a pipe, not a terminal: one plain line per step, warnings, the whole summary table
    text = TINY.replace("seeds = [0, 1]", "seeds = [1]").replace(
        "etol = 1e-10", "etol = 0.0\nftol = 0.0\nmaxeval = 5"
    )
    out = tmp_path / "run"
    proc = subprocess.run(
        _lmpbundle("run", str(_write(tmp_path, text)), "--out", str(out)), capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    err = proc.stderr
    assert "all steps" not in err and "\x1b[" not in err  # no progress bar, no colour codes
    for k, gamma in ((1, "1000"), (2, "316.228"), (3, "100")):
        assert re.search(
            rf"^\d\d:\d\d:\d\d INFO task n1 step {k - 1} \({k}/3\): gamma={gamma} E_total=\S+ "
            r"E_coh=\S+ evaluations=\d+ stop='max [a-z ]+' wall=[\d.]+s$",
            err,
            re.M,
        ), err
    assert re.search(
        r"WARNING task n1 step 2 \(gamma=100\) not converged: max (force evaluations|iterations)", err
    )
    E = read_results(out)["tasks"]["n1"]["E_total"][-1]
    row = next(ln for ln in err.splitlines() if ln.startswith("│ n1"))
    assert f"{E:.8g}" in row and "steps 0, 1, 2" in row and "…" not in err
    assert "not converged" in next(ln for ln in err.splitlines() if ln.startswith("┃ task"))
    log = (out / "run.log").read_text()
    for pattern in (
        r"INFO start: run tiny, lmpbundle \S+, 1 tasks of 3 steps, driver pid \d+",
        r"INFO cluster: LocalCluster of 2 worker processes",
        r"INFO task n1 running on \S+ \(pid \d+\) from step 0",
        r"INFO task n1 step 2 \(3/3\): gamma=100 E_total=\S+ E_coh=\S+ evaluations=\d+ "
        r"stop='max [a-z ]+' wall=[\d.]+s",
        r"WARNING task n1 step 0 \(gamma=1000\) not converged",
        r"INFO task n1 done: 3 steps",
        r"INFO end: 3 steps computed in [\d.]+ s, 1 of 1 tasks done",
    ):
        assert re.search(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} " + pattern, log, re.M), pattern
