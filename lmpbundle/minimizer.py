"""How each minimum is found: the ``[minimizer]`` settings (:class:`Minimizer`), validated here
once, whoever builds them (a run configuration, ``lmpbundle minimize``, the benchmarks, a
session job); every message names the field as ``minimizer.<key>``.

Which back-end runs a style is :func:`lmpbundle.backends.backend_for`'s business.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import integer, number, require

LAMMPS_MIN_STYLES = ("cg", "sd", "fire", "hftn", "quickmin")
MIN_STYLES = ("lbfgs",) + LAMMPS_MIN_STYLES
DEFAULT_POLISH = {"lbfgs": None, **{s: "hftn" for s in LAMMPS_MIN_STYLES}}


@dataclass(frozen=True)
class Minimizer:
    """How each minimum is found: ``style`` ``lbfgs`` (the default) is lmpbundle's preconditioned
    L-BFGS on LAMMPS's forces in this process (:mod:`lmpbundle.session`, one rank); any other is
    LAMMPS ``min_style`` in a deck (``minimize etol ftol maxiter maxeval``), followed by an
    optional ``polish`` stage (LAMMPS styles only; ``"auto"``: hftn after a LAMMPS style, none
    after lbfgs; ``"none"`` or None: no polish).

    The values are checked (and numbers made float and int) on construction; the fields keep
    the keys of ``[minimizer]``."""

    style: str = "lbfgs"
    etol: float = 1e-12
    ftol: float = 1e-8
    maxiter: int = 20000
    maxeval: int = 200000
    polish: str | None = "auto"

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        style = self.style
        require(style in MIN_STYLES, "minimizer.style", style, ", ".join(MIN_STYLES))
        given = self.polish
        polish = DEFAULT_POLISH[style] if given == "auto" else (None if given == "none" else given)
        require(polish in (None,) + LAMMPS_MIN_STYLES, "minimizer.polish", given,
                "none or " + ", ".join(LAMMPS_MIN_STYLES))
        require(style in LAMMPS_MIN_STYLES or polish is None, "minimizer.polish", given,
                f"none with minimizer.style = {style}")
        set_("polish", polish)
        set_("etol", number("minimizer.etol", self.etol, "0 <= etol < 1", lambda x: 0 <= x < 1))
        set_("ftol", number("minimizer.ftol", self.ftol, "ftol >= 0", lambda x: x >= 0))
        set_("maxiter", integer("minimizer.maxiter", self.maxiter, "integer >= 1", lambda x: x >= 1))
        set_("maxeval", integer("minimizer.maxeval", self.maxeval, "integer >= 1", lambda x: x >= 1))

    @property
    def in_process(self) -> bool:
        """True for ``lbfgs``: driven from Python, not by a LAMMPS ``minimize`` command."""
        return self.style not in LAMMPS_MIN_STYLES
