"""LAMMPS input decks rendered from the Jinja2 templates in ``templates/``.

The templates take what they print from Python, so that it has one definition: the angle
coefficient (:func:`lmpbundle.energy.model.angle_coefficient`, a template function), the
``LMPBUNDLE_RESULT``, ``LMPBUNDLE_STEP`` and ``LMPBUNDLE_KICK`` lines (the printing functions of
:mod:`lmpbundle.minimize.record`, which also parses them) and the minimiser's settings
(:class:`Minimizer`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jinja2
import numpy as np

from .. import __version__
from ..energy.model import Model, angle_coefficient
from ..errors import require
from ..geometry.bundle import Bundle
from ..minimize.record import StepFiles, kick_print, kick_verdict_print, result_print, step_header
from ..minimize.settings import Minimizer
from .environment import templates_directory


def angle_coeff_command(model: Model) -> str:
    """The ``angle_coeff`` line of ``model``'s bending (the decks' ``_system.in.j2`` writes the same K)."""
    return f"angle_coeff 1 {model.angle_coefficient!r}"


def communication_cutoff(bundle: Bundle) -> float:
    """Ghost cutoff that holds every segment a closest-contact search can reach.

    The closest point of j to vertex (i, n) is no farther than x_{j,n} (distance rho), so it
    lies within a height offset rho; its segment reaches one more layer. We allow neighbours
    to separate by half again during the minimisation.
    """
    p = bundle.pairs
    rho = np.linalg.norm(bundle.xy[p[:, 0]] - bundle.xy[p[:, 1]], axis=-1).max() if len(p) else 1.0
    return float(max(2.0, 1.5 * rho + 2.0 * bundle.l0))


def _environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(templates_directory())),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
    )
    env.globals.update(
        angle_coefficient=angle_coefficient,
        step_header=step_header,
        result_print=result_print(),
        kick_print=kick_print,
        kick_verdict_print=kick_verdict_print,
    )
    return env


def _minimizer_vars(minimizer: Minimizer) -> dict:
    return dict(
        min_style=minimizer.style,
        etol=minimizer.etol,
        ftol=minimizer.ftol,
        polish=minimizer.polish,
        maxiter=int(minimizer.maxiter),
        maxeval=int(minimizer.maxeval),
        memory=int(minimizer.memory),
        max_run=minimizer.max_run,
        max_run_patience=int(minimizer.max_run_patience),
        coarse="none" if minimizer.coarse is None else int(minimizer.coarse),
        dmax=minimizer.dmax,
    )


def render_minimization(minimizer: Minimizer) -> str:
    """The lines of one minimisation under ``minimizer`` (its style's command, then the optional
    polish stage), as every deck writes them; for a deck put together by hand (benchmarks)."""
    return _environment().get_template("_minimize.in.j2").render(**_minimizer_vars(minimizer))


#: Neighbour skin (Delta0) of every deck. LAMMPS rebuilds its lists when an atom has moved more
#: than half of it. The atoms move only in x and y, and the ranks' domains are slabs in z
#: (``processors 1 1 *``), so the ghosts never change and a rebuild only re-sorts the same atoms
#: (at the cost of about a third of an evaluation); a wide skin saves most of them. It stays
#: below the ghost cutoff (:func:`communication_cutoff`, >= 2), which it would otherwise raise.
NEIGHBOR_SKIN = 2.0


def _system_vars(
    data_file: str, topology_file: str, model: Model, comm_cutoff: float, title: str, skin: float
) -> dict:
    return dict(
        title=title,
        version=__version__,
        data_file=data_file,
        topology_file=topology_file,
        bending=model.bending,
        B=model.B,
        l0=model.l0,
        eps=model.eps,
        comm_cutoff=comm_cutoff,
        skin=skin,
        thermo_every=100,
    )


def render_deck(
    *,
    data_file: str,
    topology_file: str,
    model: Model,
    comm_cutoff: float,
    mode: str = "minimize",
    minimizer: Minimizer | None = None,
    output_data: str | None = None,
    dump_file: str | None = None,
    forces_file: str | None = None,
    title: str = "lmpbundle run",
    comment: tuple[str, ...] = (),
    skin: float = NEIGHBOR_SKIN,
) -> str:
    """Text of a deck that reads ``data_file``, applies the model and minimises (``mode =
    "minimize"``) or just evaluates (``mode = "energy"``: ``run 0``); ``comment``: lines said
    at the top, after the title; ``skin``: the neighbour skin (Delta0)."""
    require(mode in ("minimize", "energy"), "mode", mode, "minimize or energy")
    return (
        _environment()
        .get_template("minimize.in.j2")
        .render(
            **_system_vars(data_file, topology_file, model, comm_cutoff, title, skin),
            **_minimizer_vars(minimizer or Minimizer()),
            mode=mode,
            output_data=output_data,
            dump_file=dump_file,
            forces_file=forces_file,
            comment=comment,
        )
    )


@dataclass(frozen=True)
class SweepStep:
    """One step of a continuation deck; its files (:class:`lmpbundle.minimize.record.StepFiles`) by
    name, relative to the task directory the deck runs in."""

    index: int
    gamma: float
    B: float

    @property
    def files(self) -> StepFiles:
        return StepFiles(Path(), self.index)

    @property
    def log(self) -> str:
        return self.files.log.name

    @property
    def dump(self) -> str:
        return self.files.dump.name

    @property
    def data(self) -> str:
        return self.files.data.name

    @property
    def done(self) -> str:
        return self.files.done.name


def render_sweep_deck(
    *,
    data_file: str,
    topology_file: str,
    model: Model,
    comm_cutoff: float,
    steps: list[SweepStep],
    minimizer: Minimizer | None = None,
    main_log: str = "log.lammps",
    title: str = "continuation sweep",
    kick: float = 0.0,
    kick_rtol: float | None = None,
) -> str:
    """Text of a deck that minimises at each step's B in turn, in one LAMMPS process, starting
    from ``data_file`` (``model.B`` is replaced by each step's B; eps, l0, bending are kept).
    ``kick`` > 0: each step's minimum is kicked (x, y of every atom displaced uniformly in
    [-kick, kick], LAMMPS's ``displace_atoms random``, seed 1 + the step's index) and minimised
    again; the kicked minimum is kept if it is lower by more than ``kick_rtol`` (relative), else
    the first is put back."""
    require(len(steps) >= 1, "steps", len(steps), ">= 1")
    require(kick == 0 or kick_rtol is not None, "kick_rtol", kick_rtol, "a relative tolerance with kick > 0")
    return (
        _environment()
        .get_template("sweep.in.j2")
        .render(
            **_system_vars(data_file, topology_file, model, comm_cutoff, title, NEIGHBOR_SKIN),
            **_minimizer_vars(minimizer or Minimizer()),
            steps=steps,
            main_log=main_log,
            kick=kick,
            kick_rtol=kick_rtol,
        )
    )


def render_external_deck(
    *, data_file: str, comm_cutoff: float, thermo_every: int = 1000, title: str = "fix external"
) -> str:
    """Text of a deck whose only forces come from ``fix ext`` (``external pf/callback``): the
    caller registers a Python callback (used by the benchmarks to run the numpy reference
    inside LAMMPS)."""
    return (
        _environment()
        .get_template("external.in.j2")
        .render(
            title=title,
            version=__version__,
            data_file=data_file,
            comm_cutoff=comm_cutoff,
            thermo_every=thermo_every,
        )
    )
