"""How each minimum is found: the ``[minimizer]`` settings (:class:`Minimizer`), validated here
once, whoever builds them (a run configuration, ``lmpbundle minimize``, the benchmarks, a
session job); every message names the field as ``minimizer.<key>``.

Which back-end runs a style is :func:`lmpbundle.workflow.backends.backend_for`'s business.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import integer, number, require

LAMMPS_MIN_STYLES = ("cg", "sd", "fire", "hftn", "quickmin")
PLUGIN_MIN_STYLE = "bundle/lbfgs"  # the plugin's bundle/minimize command in a deck
DECK_STYLES = (PLUGIN_MIN_STYLE,) + LAMMPS_MIN_STYLES
MIN_STYLES = DECK_STYLES + ("lbfgs",)
DEFAULT_STYLE = PLUGIN_MIN_STYLE
DEFAULT_POLISH = {"lbfgs": None, PLUGIN_MIN_STYLE: None, **{s: "hftn" for s in LAMMPS_MIN_STYLES}}


@dataclass(frozen=True)
class Minimizer:
    """How each minimum is found. ``style``:

    * ``bundle/lbfgs`` (the default): the plugin's ``bundle/minimize`` command in a deck, the
      preconditioned L-BFGS inside LAMMPS, on any number of ranks (docs/bundle-minimize.md);
    * ``lbfgs``: the same L-BFGS in Python, without the coarse correction
      (:mod:`lmpbundle.minimize.lbfgs`), on an in-process LAMMPS, one rank: the reference that
      ``bundle/lbfgs`` is tested against;
    * a LAMMPS ``min_style`` (cg, fire, hftn, ...): ``minimize etol ftol maxiter maxeval`` in a
      deck.

    ``polish``: an optional second stage (a LAMMPS style) after a deck style; ``"auto"``: hftn
    after a LAMMPS style, none after the L-BFGS styles; ``"none"`` or None: no polish.

    ``memory``: the (s, y) pairs the two L-BFGS styles keep (LAMMPS's styles have none).

    ``coarse``: bundle/lbfgs's coarse correction of its preconditioner, the Legendre order K
    along z of its 6 (K + 1) global directions (docs/minimizers.md, "The coarse correction");
    ``"none"`` or None: off. The Python ``lbfgs`` has none (it is the reference for the
    minimum, not for the path).

    ``dmax`` (Delta0): the largest change of any coordinate in one step, as LAMMPS's
    ``min_modify dmax`` (there, with a LAMMPS style); bundle/lbfgs's line search then starts at
    and never goes beyond that step (on the 7-fold paper path it changes nothing, and it slows
    minimisations that start far from a minimum: docs/benchmarks.md, "A step cap"). ``"none"``
    or None: no cap for bundle/lbfgs, LAMMPS's default (0.1) for its styles; not for the Python
    ``lbfgs``.

    ``max_run`` (Delta0): the largest in-plane run of a segment over one layer that a minimum
    may have (docs/model.md, "Resolution"); a minimum beyond it is not converged. The two
    L-BFGS styles stop with ``max run`` once their state has exceeded it for
    ``max_run_patience`` iterations in a row (the first steps from a strained start may cross
    it on their way); a LAMMPS style runs on and its step is flagged. A polish stage runs after
    a ``max run`` stop too, and the step stays flagged if its minimum is still beyond.

    The values are checked (and numbers made float and int) on construction; the fields keep
    the keys of ``[minimizer]``."""

    style: str = DEFAULT_STYLE
    etol: float = 1e-12
    ftol: float = 1e-8
    maxiter: int = 20000
    maxeval: int = 200000
    polish: str | None = "auto"
    memory: int = 8
    max_run: float = 1.0
    max_run_patience: int = 250
    coarse: int | None = 4
    dmax: float | None = None

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        style = self.style
        require(style in MIN_STYLES, "minimizer.style", style, ", ".join(MIN_STYLES))
        given = self.polish
        polish = DEFAULT_POLISH[style] if given == "auto" else (None if given == "none" else given)
        require(
            polish in (None,) + LAMMPS_MIN_STYLES,
            "minimizer.polish",
            given,
            "none or " + ", ".join(LAMMPS_MIN_STYLES),
        )
        require(
            style in DECK_STYLES or polish is None,
            "minimizer.polish",
            given,
            f"none with minimizer.style = {style}",
        )
        set_("polish", polish)
        set_("etol", number("minimizer.etol", self.etol, "0 <= etol < 1", lambda x: 0 <= x < 1))
        set_("ftol", number("minimizer.ftol", self.ftol, "ftol >= 0", lambda x: x >= 0))
        set_("maxiter", integer("minimizer.maxiter", self.maxiter, "integer >= 1", lambda x: x >= 1))
        set_("maxeval", integer("minimizer.maxeval", self.maxeval, "integer >= 1", lambda x: x >= 1))
        set_("memory", integer("minimizer.memory", self.memory, "integer 1 .. 100", lambda x: 1 <= x <= 100))
        set_("max_run", number("minimizer.max_run", self.max_run, "max_run > 0 (Delta0)", lambda x: x > 0))
        if self.coarse is not None and self.coarse != "none":
            allowed = "none or an integer 0 .. 16"
            set_("coarse", integer("minimizer.coarse", self.coarse, allowed, lambda x: 0 <= x <= 16))
        else:
            set_("coarse", None)
        if self.dmax is not None and self.dmax != "none":
            require(style != "lbfgs", "minimizer.dmax", self.dmax, "none with minimizer.style = lbfgs")
            set_("dmax", number("minimizer.dmax", self.dmax, "dmax > 0 (Delta0) or none", lambda x: x > 0))
        else:
            set_("dmax", None)
        set_(
            "max_run_patience",
            integer("minimizer.max_run_patience", self.max_run_patience, "integer >= 1", lambda x: x >= 1),
        )

    @property
    def in_process(self) -> bool:
        """True for ``lbfgs``: driven from Python, not by a command in a LAMMPS deck."""
        return self.style not in DECK_STYLES
