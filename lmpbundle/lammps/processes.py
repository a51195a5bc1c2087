"""Run LAMMPS as a real process (``lmp``, or ``mpirun -np K lmp``) and read its log.

:func:`run_deck` runs one deck in a child process that dies with its parent
(:func:`run_child`); :func:`lammps_energy` evaluates a bundle (``run 0``). Minimisations are
the back-ends' (:mod:`lmpbundle.workflow.backends`), their records
:mod:`lmpbundle.minimize.record`'s.

Convergence of a deck's minimisation: it runs the caller's style (cg by default) and then, by
default, a ``hftn`` polish stage from its result: E_coh has convex kinks (a compressed contact
whose closest segment switches) and minima sit on them, where the force does not vanish and the
cg line search stalls ("linesearch alpha is zero"). It is ``converged`` when the last stage
stopped on its energy or force tolerance; the criteria of all stages are recorded. Any other
stop (``linesearch alpha is zero``, ``quadratic factors are zero``, ``max iterations``, ``max
force evaluations``) is recorded with its criterion and flagged ``converged = False``; E_coh has
kinks where the closest segment switches, so line searches can stall in the last digits: the
record keeps fnorm and fmax for the caller to judge.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..energy.model import Model
from ..errors import LammpsError, require
from ..geometry.bundle import Bundle
from ..minimize.record import parse_result
from .datafiles import write_bundle
from .decks import communication_cutoff, render_deck
from .environment import available_cores, lammps_binary, lammps_environment, mpirun_binary


class Stopped(Exception):
    """A child process was stopped on request (:func:`run_child`)."""


def lammps_command(np_ranks: int = 1) -> list[str]:
    """``lmp`` or ``mpirun -np K lmp``; K at most the cores available (as ``run`` requires)."""
    cores = available_cores()
    require(
        int(np_ranks) == np_ranks and 1 <= np_ranks <= cores,
        "np",
        np_ranks,
        f"an integer 1 <= np <= {cores} (cores available to this process)",
    )
    lmp = str(lammps_binary())
    if np_ranks == 1:
        return [lmp]
    return [str(mpirun_binary()), "-np", str(int(np_ranks)), lmp]


_LIBC = ctypes.CDLL(None, use_errno=True)
_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """In the child before exec: get SIGKILL when the Python parent dies (Linux), so a killed
    sweep leaves no orphan LAMMPS writing into the run directory."""
    _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def _end(proc: subprocess.Popen, grace_s: float = 3.0) -> None:
    """SIGTERM to the child's process group (mpirun forwards it to its ranks), SIGKILL after ``grace_s``."""
    for sig, wait in ((signal.SIGTERM, grace_s), (signal.SIGKILL, None)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(wait)
            break
        except subprocess.TimeoutExpired:
            continue


def run_child(
    cmd: list[str], cwd: Path, stop: Callable[[], bool] | None = None, poll_s: float = 0.5
) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd, capture_output=True, text=True)`` in the LAMMPS environment. The
    child dies with the calling thread (:func:`die_with_parent`) and leads its own process group,
    so a Ctrl-C on the terminal reaches only the driver, which ends it: ``stop()`` is asked every
    ``poll_s`` and True ends the child and raises :class:`Stopped`; so does any exception here."""
    with subprocess.Popen(
        cmd,
        cwd=cwd,
        env=lammps_environment(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=die_with_parent,
        start_new_session=True,
    ) as proc:
        try:
            while True:
                try:
                    out, err = proc.communicate(timeout=poll_s)
                    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)
                except subprocess.TimeoutExpired:
                    if stop is not None and stop():
                        raise Stopped(f"{cmd[0]} in {cwd} stopped") from None
        except BaseException:
            _end(proc)
            raise


def run_deck(
    deck_path: Path,
    workdir: Path,
    np_ranks: int = 1,
    log_name: str = "log.lammps",
    stop: Callable[[], bool] | None = None,
) -> str:
    """Run one deck in ``workdir`` (:func:`run_child`, ``stop`` as there); return the log text,
    raise :class:`LammpsError` on failure."""
    workdir = Path(workdir)
    log = workdir / log_name
    cmd = lammps_command(np_ranks) + [
        "-in",
        str(Path(deck_path).name),
        "-log",
        log_name,
        "-screen",
        "none",
        "-nocite",
    ]
    proc = run_child(cmd, workdir, stop)
    text = log.read_text() if log.exists() else ""
    error_lines = [
        ln for ln in (text + "\n" + proc.stdout + "\n" + proc.stderr).splitlines() if "ERROR" in ln
    ]
    if proc.returncode != 0 or error_lines:
        tail = "\n".join((text or proc.stdout + proc.stderr).strip().splitlines()[-15:])
        head = error_lines[0].strip() if error_lines else f"exit code {proc.returncode}"
        raise LammpsError(
            f"LAMMPS failed in {workdir}: {head}\n--- end of log ---\n{tail}\n{proc.stderr[-2000:]}"
        )
    return text


def read_forces(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """IDs and forces (N, 3) from a ``write_dump ... id x y z fx fy fz`` file."""
    lines = Path(path).read_text().splitlines()
    start = next(k for k, ln in enumerate(lines) if ln.startswith("ITEM: ATOMS")) + 1
    arr = np.loadtxt(lines[start:])
    return arr[:, 0].astype(np.int64), arr[:, 4:7]


def prepare(bundle: Bundle, workdir: Path) -> tuple[Path, Path]:
    """``workdir`` created and ``bundle`` written to it as ``input.data`` and its topology."""
    workdir.mkdir(parents=True, exist_ok=True)
    return write_bundle(bundle, workdir / "input.data")


def lammps_energy(bundle: Bundle, model: Model, workdir: Path, np_ranks: int = 1) -> dict:
    """E_bend, E_coh, E_total and forces (N_f, N_v, 3) of ``bundle`` from LAMMPS (``run 0``)."""
    workdir = Path(workdir)
    data, topo = prepare(bundle, workdir)
    deck = render_deck(
        data_file=data.name,
        topology_file=topo.name,
        model=model,
        comm_cutoff=communication_cutoff(bundle),
        mode="energy",
        forces_file="forces.dump",
        title="energy evaluation",
    )
    (workdir / "energy.in").write_text(deck)
    log = run_deck(workdir / "energy.in", workdir, np_ranks)
    out = parse_result(log)
    ids, f = read_forces(workdir / "forces.dump")
    out["forces"] = f[np.argsort(ids)].reshape(bundle.n_filaments, bundle.n_layers, 3)
    return out
