"""The record of one minimum (:class:`StepRecord`) and the files of one step (:class:`StepFiles`).

This module is the only definition of what a step of a task records and where its files are.
Every back-end (:mod:`lmpbundle.workflow.backends`) writes a :class:`StepRecord`; the driver
(:mod:`lmpbundle.workflow.sweep`) reads it back, completes it (``eps``, ``mean_tilt``) and hands it to
:mod:`lmpbundle.workflow.storage`, which makes one ``results.h5`` dataset of each stored field with the
field's dtype and units from here; :mod:`lmpbundle.analysis.universe` finds the dumps through
:class:`StepFiles`.

To add a field to the record: add it to :class:`StepRecord` below with :func:`_field` (dtype,
units, and which part of the pipeline fills it) and fill it in the back-end(s) that know it
(:mod:`lmpbundle.workflow.backends`). A LAMMPS quantity printed at the end of every minimisation
goes into :data:`RESULT_EXPRESSIONS` instead: the decks and the in-process session print
:func:`result_print` and :func:`parse_result` reads it back. Run directories and
``results.h5`` files written before the field existed do not hold it.

On disk a record is one of two formats, both read by :meth:`StepRecord.read`:

* ``step_KKKK.json`` (the in-process back-ends: lmpbundle's L-BFGS, the rigid protocol): the
  record's fields that are set, plus back-end extras (the rigid protocol's ``checks``);
* ``step_KKKK.log``, the step's LAMMPS log (the LAMMPS deck back-end, whose LAMMPS process
  cannot write JSON): the ``LMPBUNDLE_STEP`` line (:func:`step_header`), LAMMPS's
  ``Minimization stats`` blocks (:func:`parse_minimization`) and the ``LMPBUNDLE_RESULT``
  line (:func:`result_print`).

Stop criteria are LAMMPS's names; a minimisation is ``converged`` when it stopped on one of
:data:`CONVERGED_CRITERIA` and its minimum is within ``minimizer.max_run`` (the driver's test,
:meth:`StepRecord.resolved`, for every style).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import LammpsError
from ..geometry.bundle import largest_run

CONVERGED_CRITERIA = ("energy tolerance", "force tolerance", "linesearch at energy tolerance")

# the parts of the pipeline that fill a field
MINIMISER = "minimiser"  # the back-end's minimisation (or its log)
STEP = "step"  # the back-end, from the task's path (gamma, B)
DRIVER = "driver"  # the driver when it stores the step (not in step_KKKK.json)


def _field(dtype: str, units: str, source: str = MINIMISER, **kw):
    """A record field: ``dtype`` (float, int, bool or str: the results.h5 dataset), ``units``
    (its ``units`` attribute, :data:`lmpbundle.workflow.storage.UNITS`) and who fills it."""
    return field(metadata={"dtype": dtype, "units": units, "source": source}, **kw)


_E = "energy"  # LAMMPS lj energy unit; lengths in Delta0 (see lmpbundle.workflow.storage)


@dataclass(frozen=True)
class StepRecord:
    """The record of one minimum. Field order is the order of ``step_KKKK.json``."""

    E_total: float = _field("float", _E)
    E_bend: float = _field("float", _E)
    E_coh: float = _field("float", _E)
    stop_criterion: str = _field("str", "")
    converged: bool = _field("bool", "1")
    fnorm: float = _field("float", "energy / Delta0")
    fmax: float = _field("float", "energy / Delta0")
    iterations: int = _field("int", "1")
    evaluations: int = _field("int", "1")
    E_initial: float = _field("float", _E)
    stage_criteria: str = _field("str", "")
    gamma: float | None = _field("float", "1", STEP, default=None)
    B: float | None = _field("float", "energy Delta0", STEP, default=None)
    eps: float | None = _field("float", "energy / Delta0^2", DRIVER, default=None)
    mean_tilt: float | None = _field("float", "rad", DRIVER, default=None)
    max_run: float | None = _field("float", "Delta0", DRIVER, default=None)
    extra: dict = field(default_factory=dict, compare=False)  # back-end extras, JSON only

    # ---- construction -------------------------------------------------------------------

    @classmethod
    def from_dict(cls, d: dict) -> StepRecord:
        """A record from a ``step_KKKK.json`` mapping: keys that are not fields go to ``extra``."""
        known = {k: v for k, v in d.items() if k in FIELDS}
        return cls(**known, extra={k: v for k, v in d.items() if k not in FIELDS})

    @classmethod
    def from_result(cls, result, **fields) -> StepRecord:
        """A record from a Python minimiser's result (:class:`lmpbundle.minimize.lbfgs.LbfgsResult`,
        the rigid minimiser's): its stop, norms and counts (one stage: ``stage_criteria`` is its
        stop), with the energies and any other ``fields`` given."""
        stop = result.stop_criterion
        return cls(
            stop_criterion=stop,
            converged=result.converged,
            fnorm=result.fnorm,
            fmax=result.fmax,
            iterations=result.iterations,
            evaluations=result.evaluations,
            E_initial=result.E_initial,
            stage_criteria=stop,
            **fields,
        )

    @classmethod
    def from_log(cls, log: str, index: int | None = None, where: str = "step log") -> StepRecord:
        """A record from a LAMMPS log (a deck's step log, or any log of a ``minimize`` run):
        the energies of its last ``LMPBUNDLE_RESULT`` line, the stop and counts of its
        ``Minimization stats`` blocks (:func:`parse_minimization`) and, if it has one, gamma
        and B of its ``LMPBUNDLE_STEP`` line; ``index`` given: that line must be there and
        name step ``index``."""
        out = {**parse_result(log), **parse_minimization(log)}
        head = parse_step_header(log)
        if index is not None and (head is None or head[0] != index):
            raise LammpsError(f"{where} does not record step {index}")
        if head is not None:
            out["gamma"], out["B"] = head[1], head[2]
        return cls(**out)

    @classmethod
    def read(cls, files: StepFiles) -> StepRecord:
        """The record of a complete step: its ``.json`` if there is one, else its LAMMPS log."""
        if files.record.exists():
            return cls.from_dict(json.loads(files.record.read_text()))
        return cls.from_log(files.log.read_text(), files.index, where=str(files.log))

    def resolved(self, xy, max_run: float) -> StepRecord:
        """The record with ``max_run`` of the minimum ``xy`` (N_f, N_v, 2) and, if that exceeds
        the limit ``max_run`` (a LAMMPS style does not stop there), ``converged`` false."""
        run = largest_run(xy)
        return self.with_(max_run=run, converged=bool(self.converged and run <= max_run))

    def why_not_converged(self, max_run: float) -> str:
        """The reason a record is not converged: its stop criterion or, where that is one of
        :data:`CONVERGED_CRITERIA`, its run beyond the limit ``max_run`` (Delta0)."""
        if self.stop_criterion in CONVERGED_CRITERIA and self.max_run is not None and self.max_run > max_run:
            return (
                f"{self.stop_criterion}, but a segment runs {self.max_run:.3g} Delta0 over its layer "
                f"(minimizer.max_run = {max_run:g})"
            )
        return self.stop_criterion

    def with_(self, **changes) -> StepRecord:
        return dataclasses.replace(self, **changes)

    # ---- output ---------------------------------------------------------------------------

    def as_dict(self) -> dict:
        """The fields that are set (not None), in field order, then the extras."""
        out = {k: getattr(self, k) for k in FIELDS if getattr(self, k) is not None}
        return {**out, **self.extra}

    def write(self, files: StepFiles) -> None:
        """``step_KKKK.json``, atomically (written whole or not at all)."""
        tmp = files.record.with_name(files.record.name + ".tmp")
        tmp.write_text(json.dumps(self.as_dict(), indent=1) + "\n")
        os.replace(tmp, files.record)

    def stored(self) -> dict:
        """The row of ``results.h5``: every field of :data:`STORED_FIELDS` (all must be set)."""
        missing = [k for k in STORED_FIELDS if getattr(self, k) is None]
        if missing:
            raise ValueError(f"step record without {', '.join(missing)}: {self}")
        return {k: getattr(self, k) for k in STORED_FIELDS}


FIELDS = tuple(f.name for f in dataclasses.fields(StepRecord) if f.name != "extra")
STORED_FIELDS = FIELDS  # every field is a results.h5 dataset
DTYPES = {f.name: f.metadata["dtype"] for f in dataclasses.fields(StepRecord) if f.name in FIELDS}
UNITS = {f.name: f.metadata["units"] for f in dataclasses.fields(StepRecord) if f.name in FIELDS}


def fields_of(dtype: str) -> tuple[str, ...]:
    """The stored fields of one dtype (float, int, bool, str), in field order."""
    return tuple(k for k in STORED_FIELDS if DTYPES[k] == dtype)


# ---- the LAMMPS log lines ---------------------------------------------------------------------

STEP_TAG = "LMPBUNDLE_STEP"
RESULT_TAG = "LMPBUNDLE_RESULT"
KICK_TAG = "LMPBUNDLE_KICK"  # the saddle check's lines (templates/sweep.in.j2)
# record field -> LAMMPS expression (the system of templates/_system.in.j2), printed after
# every minimisation's final ``run 0``; the session reads the variables of the same names
RESULT_EXPRESSIONS = (("E_total", "pe"), ("E_bend", "c_ebend"), ("E_coh", "f_coh"))
_FLOAT = r"([-+0-9.eEinfINFnaN]+)"


def step_header(index: int, gamma: float, B: float) -> str:
    """The ``LMPBUNDLE_STEP`` line that opens a step's log (17 significant digits)."""
    return f"{STEP_TAG} index={index} gamma={gamma:.17g} B={B:.17g}"


def parse_step_header(log: str) -> tuple[int, float, float] | None:
    """Index, gamma and B of a log's ``LMPBUNDLE_STEP`` line, or None."""
    head = re.search(rf"^{STEP_TAG} index=(\d+) gamma=(\S+) B=(\S+)$", log, re.M)
    return None if head is None else (int(head.group(1)), float(head.group(2)), float(head.group(3)))


def result_print() -> str:
    """The text of the LAMMPS ``print`` that follows every minimisation's ``run 0``."""
    return RESULT_TAG + " " + " ".join(f"{k}=$({expr}:%.17g)" for k, expr in RESULT_EXPRESSIONS)


def parse_result(log: str) -> dict:
    """Energies printed by the deck's LMPBUNDLE_RESULT line (the last one)."""
    pattern = "^" + RESULT_TAG + "".join(f" {k}={_FLOAT}" for k, _ in RESULT_EXPRESSIONS)
    found = re.findall(pattern, log, re.M)
    if not found:
        raise LammpsError(f"LAMMPS log has no {RESULT_TAG} line")
    values = found[-1] if isinstance(found[-1], tuple) else (found[-1],)
    return {k: float(v) for (k, _), v in zip(RESULT_EXPRESSIONS, values)}


def kick_print(kick: float) -> str:
    """The text of the ``print`` that opens a step's saddle check (kick of ``kick`` Delta0)."""
    return f"{KICK_TAG} kick={kick:.17g}"


def kick_verdict_print(lower: int) -> str:
    """The text of the ``print`` that closes a saddle check: ``lower`` 1, the kicked minimum is
    kept; 0, the first (its energy in LAMMPS variable ``lmpb_first``) is put back."""
    return f"{KICK_TAG} lower={lower} first=${{lmpb_first}}"


def parse_minimization(log: str) -> dict:
    """Stop criterion and force norms of the minimum the log kept (the last ``Minimization
    stats`` block; with a saddle check that was not lower, the last block before the kick),
    initial energy of the first block, iterations and evaluations summed over all blocks
    (stages and saddle check). ``stage_criteria`` lists every block's stop, the kicked ones
    prefixed "kick: "."""
    kick = re.search(rf"^{KICK_TAG} kick=", log, re.M)
    verdict = re.search(rf"^{KICK_TAG} lower=([01])", log, re.M)
    if (kick is None) != (verdict is None):
        raise LammpsError(f"LAMMPS log has an unfinished saddle check ({KICK_TAG} lines)")
    if kick is None:
        stages, kicked_stages = _stats_blocks(log), []
    else:  # each part has its blocks (_stats_blocks refuses a part without)
        stages, kicked_stages = _stats_blocks(log[: kick.start()]), _stats_blocks(log[kick.start() :])
    kept = kicked_stages if verdict is not None and verdict.group(1) == "1" else stages
    return {
        "stop_criterion": kept[-1]["criterion"],
        "converged": kept[-1]["criterion"] in CONVERGED_CRITERIA,
        "stage_criteria": "; ".join(
            [b["criterion"] for b in stages] + [f"kick: {b['criterion']}" for b in kicked_stages]
        ),
        "E_initial": stages[0]["E_initial"],
        "fnorm": kept[-1]["fnorm"],
        "fmax": kept[-1]["fmax"],
        "iterations": sum(b["iterations"] for b in stages + kicked_stages),
        "evaluations": sum(b["evaluations"] for b in stages + kicked_stages),
    }


def _stats_blocks(log: str) -> list[dict]:
    """Stop criterion, counts, initial energy and final force norms of each ``Minimization
    stats`` block of ``log``, in order (at least one)."""
    blocks = log.split("Minimization stats:")[1:]
    if not blocks:
        raise LammpsError("LAMMPS log has no 'Minimization stats' block")
    out = []
    for b in blocks:
        crit = re.search(r"Stopping criterion = (.+)", b)
        it = re.search(r"Iterations, force evaluations = (\d+) (\d+)", b)
        e = re.search(rf"Energy initial, next-to-last, final =\s*\n\s*{_FLOAT}\s+{_FLOAT}\s+{_FLOAT}", b)
        fn = re.search(rf"Force two-norm initial, final = {_FLOAT} {_FLOAT}", b)
        fm = re.search(rf"Force max component initial, final = {_FLOAT} {_FLOAT}", b)
        if crit is None or it is None:
            raise LammpsError("LAMMPS log's 'Minimization stats' block lacks the stop criterion or counts")
        if e is None or fn is None or fm is None:
            raise LammpsError("LAMMPS log's 'Minimization stats' block lacks the energies or force norms")
        out.append(
            {
                "criterion": crit.group(1).strip(),
                "iterations": int(it.group(1)),
                "evaluations": int(it.group(2)),
                "E_initial": float(e.group(1)),
                "fnorm": float(fn.group(2)),
                "fmax": float(fm.group(2)),
            }
        )
    return out


# ---- the files of a step ----------------------------------------------------------------------


def step_name(k: int) -> str:
    """``step_KKKK``: the stem of step k's files in its task directory."""
    return f"step_{k:04d}"


@dataclass(frozen=True)
class StepFiles:
    """The files of step ``index`` in a task directory (the step contract of
    :class:`lmpbundle.workflow.backends.Backend` says who writes them, in which order)."""

    directory: Path
    index: int

    # what a back-end writes for a step (``topology`` is the driver's copy of initial.topology)
    WRITTEN = (".log", ".dump", ".data", ".json", ".done")

    @property
    def name(self) -> str:
        return step_name(self.index)

    def _path(self, suffix: str) -> Path:
        return Path(self.directory) / f"{self.name}{suffix}"

    @property
    def log(self) -> Path:
        return self._path(".log")

    @property
    def dump(self) -> Path:
        return self._path(".dump")

    @property
    def data(self) -> Path:
        return self._path(".data")

    @property
    def topology(self) -> Path:
        return self._path(".topology")

    @property
    def record(self) -> Path:
        return self._path(".json")

    @property
    def done(self) -> Path:
        return self._path(".done")

    def complete(self) -> bool:
        """True once the ``.done`` marker exists: every other file of the step is written."""
        return self.done.exists()

    def mark_done(self) -> None:
        """The marker, last of all (its text is the step index, as the decks write it)."""
        self.done.write_text(f"{self.index}\n")

    def remove(self) -> None:
        """Delete what an interrupted attempt at this step left."""
        for suffix in self.WRITTEN:
            self._path(suffix).unlink(missing_ok=True)


def complete_steps(directory: Path, n_total: int) -> int:
    """How many steps of the task directory are complete in a row from step 0."""
    k = 0
    while k < n_total and StepFiles(directory, k).complete():
        k += 1
    return k
