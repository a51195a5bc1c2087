"""Run configurations: a TOML file validated into frozen dataclasses (schema in docs/config.md).

Every value is checked before anything is written; an :class:`~lmpbundle.errors.InputError`
names the field (``section.key``), the value and the allowed range. Unknown keys are errors
too, so a typo never silently falls back to a default. So are scans that repeat a value, runs
whose tasks would not fit in memory (:mod:`lmpbundle.workflow.resources`), and lists of disclinations
the construction refuses at some R (built here once per R; the run reuses them).

Scans: ``bundle.R``, ``bundle.length_ratio``, ``bundle.l0`` and ``bundle.r_d`` take a number
or a list; the run is the Cartesian product of the lists (the *branches*) times the seed modes
``protocol.seeds`` times the seed amplitudes ``protocol.amplitude`` (a number or a list: several
starts of each branch). Each (branch, amplitude, seed) is one *task*: one continuation path in
gamma (or one rigid minimisation).

``[cluster]`` says where the tasks run (:mod:`lmpbundle.workflow.cluster`); it is not part of the
configuration a resumed run must match, as ``resources.parallel_runs`` is not.
"""

from __future__ import annotations

import itertools
import json
import re
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..energy.model import BENDING_VARIANTS
from ..errors import InputError, require
from ..errors import integer as _integer
from ..errors import number as _number
from ..geometry.bundle import SEED_AMPLITUDE, SEED_AMPLITUDES, SEED_MODES
from ..geometry.crosssection import DEFECTS, multi_disclination
from ..minimize.settings import Minimizer
from .resources import footprint, require_run_fits

PROTOCOLS = ("sweep", "rigid")
PATTERNS = ("twist", "counter-twist")
MAX_KICK = 0.5  # Delta0: the saddle check displaces by less than half a lattice spacing
SPACINGS = ("log", "linear")
JOBQUEUE_KINDS = ("slurm", "pbs", "sge", "lsf")
CLUSTER_KINDS = ("local", "scheduler") + JOBQUEUE_KINDS
_ADDRESS = re.compile(r"^((tcp|tls|ws|wss)://)?[A-Za-z0-9_.\-\[\]:]+:(\d{1,5})$")


@dataclass(frozen=True)
class BundleSpec:
    """Cross-section and extrusion. ``defects`` is ``"none"``, ``"5"``, ``"7"`` or a tuple of
    ``(x, y, q)`` disclinations (q = +1 five-fold, -1 seven-fold); lists are scans."""

    defects: str | tuple = "5"
    R: tuple[float, ...] = (10.0,)
    length_ratio: tuple[float, ...] = (8.0,)
    l0: tuple[float, ...] = (0.2,)
    r_d: tuple[float, ...] = (0.0,)


@dataclass(frozen=True)
class ModelSpec:
    """``[model]``: the cohesion eps (> 0, so that gamma is defined) and the bending variant;
    checked on construction, messages naming ``model.<key>``."""

    eps: float = 1.0
    bending: str = "paper"

    def __post_init__(self):
        object.__setattr__(self, "eps", _number("model.eps", self.eps, "eps > 0", lambda x: x > 0))
        require(
            self.bending in BENDING_VARIANTS, "model.bending", self.bending, " or ".join(BENDING_VARIANTS)
        )


@dataclass(frozen=True)
class GammaPath:
    """gamma values of a continuation path, in the order they are visited; with a return leg
    (``protocol.gamma.return_to``) the values after the turn are those before it, in reverse."""

    values: tuple[float, ...]

    @property
    def direction(self) -> str:
        """The first leg's: "up", "down" or "single" (one value)."""
        if len(self.values) < 2:
            return "single"
        return "down" if self.values[1] < self.values[0] else "up"


@dataclass(frozen=True)
class ProtocolSpec:
    """Protocol kind, twist seed modes n, the seed's rim tilt slopes ``amplitudes`` A (the seed
    is t_phi(r, z) = A (r / R) cos(n pi z / L), :mod:`lmpbundle.geometry.bundle`; the default and why:
    docs/model.md, "Twist seeds"; one task per A and n: several A are several starts of the same
    branch, of which the analyses keep the lowest), the gamma path, for the rigid protocol the
    start pattern, the counter-twist slope dtheta and the number of extra random starts, and for
    a sweep the saddle check's ``kick`` (Delta0; 0: none): after each step's minimisation every
    in-plane coordinate is displaced by a uniform random amount in [-kick, kick] and minimised
    again, and the lower of the two minima is kept (a minimisation that starts on a stationary
    point of a symmetric state, such as the straight 7-fold bundle, can end on a saddle)."""

    kind: str = "sweep"
    seeds: tuple[int, ...] = (0,)
    amplitudes: tuple[float, ...] = (SEED_AMPLITUDE,)
    gamma: GammaPath = GammaPath((25000.0,))
    pattern: str = "twist"  # rigid only: "twist" or "counter-twist"
    counter_amplitude: float = 0.0  # rigid counter-twist: dtheta (slope units)
    restarts: int = 0  # rigid only: extra random counter-twist starts
    kick: float = 0.0  # sweep only: the saddle check's displacement (Delta0), 0: no check


@dataclass(frozen=True)
class Resources:
    ranks_per_run: int = 1
    parallel_runs: int = 1


@dataclass(frozen=True)
class ClusterSpec:
    """Where the tasks run: ``local`` (a LocalCluster of ``resources.parallel_runs`` worker
    processes), ``scheduler`` (a running Dask scheduler at ``address``), or a batch system
    through dask-jobqueue (``slurm``, ``pbs``, ``sge``, ``lsf``): one worker per job with
    ``cores`` cores, ``memory`` and ``walltime``, ``adapt_min`` .. ``adapt_max`` jobs (None: as
    many as run every task at once)."""

    kind: str = "local"
    address: str | None = None
    cores: int | None = None
    memory: str | None = None
    walltime: str | None = None
    queue: str | None = None
    account: str | None = None
    job_extra: tuple[str, ...] = ()
    adapt_min: int = 0
    adapt_max: int | None = None


@dataclass(frozen=True)
class Task:
    """One continuation path (sweep) or one rigid minimisation: a branch, a seed mode n and its
    rim tilt slope A."""

    name: str
    R: float
    length_ratio: float
    l0: float
    r_d: float
    seed: int
    amplitude: float


@dataclass(frozen=True)
class RunConfig:
    name: str
    bundle: BundleSpec
    model: ModelSpec
    protocol: ProtocolSpec
    minimizer: Minimizer
    resources: Resources
    cluster: ClusterSpec = ClusterSpec()
    source_text: str = field(default="", compare=False)

    def tasks(self) -> list[Task]:
        """Tasks in a fixed order; names show the scanned parameters (the seed amplitude ``A``
        when there are several) and the seed mode ``n``."""
        b, p = self.bundle, self.protocol
        scanned = [k for k in ("R", "length_ratio", "l0", "r_d") if len(getattr(b, k)) > 1]
        short = {"R": "R", "length_ratio": "LR", "l0": "l0", "r_d": "rd"}
        out = []
        for R, lr, l0, rd, A, n in itertools.product(b.R, b.length_ratio, b.l0, b.r_d, p.amplitudes, p.seeds):
            vals = {"R": R, "length_ratio": lr, "l0": l0, "r_d": rd}
            parts = [f"{short[k]}{vals[k]:g}" for k in scanned]
            parts += [f"A{A:g}"] * (len(p.amplitudes) > 1) + [f"n{n}"]
            out.append(Task("-".join(parts), R, lr, l0, rd, n, A))
        return out

    def resolved(self) -> dict:
        """The configuration with every default filled in (JSON-serialisable)."""
        d = {
            "name": self.name,
            "bundle": asdict(self.bundle),
            "model": asdict(self.model),
            "protocol": {
                "kind": self.protocol.kind,
                "seeds": list(self.protocol.seeds),
                "amplitude": list(self.protocol.amplitudes),
                "pattern": self.protocol.pattern,
                "counter_amplitude": self.protocol.counter_amplitude,
                "restarts": self.protocol.restarts,
                "kick": self.protocol.kick,
                "gamma": list(self.protocol.gamma.values),
            },
            "minimizer": asdict(self.minimizer),
            "resources": asdict(self.resources),
            "cluster": asdict(self.cluster),
            "tasks": [asdict(t) for t in self.tasks()],
        }
        return json.loads(json.dumps(d))


_SCHEMA = {
    "": {"name", "bundle", "model", "protocol", "minimizer", "resources", "cluster"},
    "bundle": {"defects", "R", "length_ratio", "l0", "r_d"},
    "model": {"eps", "bending"},
    "protocol": {"kind", "seeds", "amplitude", "gamma", "pattern", "counter_amplitude", "restarts", "kick"},
    "protocol.gamma": {"start", "stop", "steps", "spacing", "direction", "values", "return_to"},
    "minimizer": {
        "style",
        "polish",
        "etol",
        "ftol",
        "maxiter",
        "maxeval",
        "memory",
        "max_run",
        "max_run_patience",
        "coarse",
        "dmax",
    },
    "resources": {"ranks_per_run", "parallel_runs"},
    "cluster": {
        "kind",
        "address",
        "cores",
        "memory",
        "walltime",
        "queue",
        "account",
        "job_extra",
        "adapt_min",
        "adapt_max",
    },
}
_CLUSTER_KEYS = {
    "local": {"kind"},
    "scheduler": {"kind", "address"},
    **{k: _SCHEMA["cluster"] - {"address"} for k in JOBQUEUE_KINDS},
}


def _check_keys(section: str, table) -> dict:
    require(isinstance(table, dict), section or "config", table, "a TOML table")
    unknown = sorted(set(table) - _SCHEMA[section])
    if unknown:
        where = f"[{section}]" if section else "the top level"
        raise InputError(
            f"unknown key {unknown[0]!r} in {where}: allowed {', '.join(sorted(_SCHEMA[section]))}"
        )
    return table


def _numbers(field_name: str, v, allowed: str, ok) -> tuple[float, ...]:
    values = v if isinstance(v, list) else [v]
    require(len(values) >= 1, field_name, v, "a number or a non-empty list of numbers")
    out = tuple(_number(field_name, x, allowed, ok) for x in values)
    require(
        len(set(out)) == len(out), field_name, v, "a list of distinct values (a scan visits each value once)"
    )
    return out


def _defects(v):
    if isinstance(v, str):
        require(v in DEFECTS, "bundle.defects", v, ", ".join(DEFECTS) + " or a list of [x, y, q]")
        return v
    ok = (
        isinstance(v, list)
        and len(v) >= 1
        and all(
            isinstance(d, list)
            and len(d) == 3
            and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in d)
            and d[2] in (1, -1)
            for d in v
        )
    )
    require(ok, "bundle.defects", v, '"none", "5", "7" or a list of [x, y, q] with q = +1 or -1')
    return tuple((float(x), float(y), int(q)) for x, y, q in v)


def _gamma_path(t: dict) -> GammaPath:
    t = _check_keys("protocol.gamma", t)

    def pos(x):
        return x > 0

    if "values" in t:
        extra = sorted(set(t) & {"start", "stop", "steps", "spacing"})
        require(
            not extra,
            f"protocol.gamma.{extra[0]}" if extra else "",
            "given with values",
            "either values = [...] or start/stop/steps/spacing, not both",
        )
        vals = _numbers("protocol.gamma.values", t["values"], "gamma > 0", pos)
    else:
        start = _number("protocol.gamma.start", t.get("start", 25000.0), "gamma > 0", pos)
        stop = _number("protocol.gamma.stop", t.get("stop", start), "gamma > 0", pos)
        steps = _integer(
            "protocol.gamma.steps",
            t.get("steps", 0),
            "integer 0 <= steps <= 10000",
            lambda s: 0 <= s <= 10000,
        )
        require(steps > 0 or start == stop, "protocol.gamma.steps", steps, ">= 1 when start != stop")
        spacing = t.get("spacing", "log")
        require(spacing in SPACINGS, "protocol.gamma.spacing", spacing, " or ".join(SPACINGS))
        grid = np.geomspace if spacing == "log" else np.linspace
        vals = tuple(float(g) for g in grid(start, stop, steps + 1)) if steps else (start,)
    path = GammaPath(vals)
    if "direction" in t:
        require(t["direction"] in ("up", "down"), "protocol.gamma.direction", t["direction"], "up or down")
        require(
            path.direction in (t["direction"], "single"),
            "protocol.gamma.direction",
            t["direction"],
            f"'{path.direction}' for a path from {vals[0]:g} to {vals[-1]:g}",
        )
    if "return_to" in t:
        turn = t["return_to"]
        require(
            isinstance(turn, (int, float)) and not isinstance(turn, bool) and float(turn) in vals[:-1],
            "protocol.gamma.return_to",
            turn,
            f"one of the path's values before its last ({', '.join(f'{g:g}' for g in vals[:-1])})"
            if len(vals) > 1
            else "absent for a path of one value",
        )
        back = vals[vals.index(float(turn)) : -1][::-1]
        path = GammaPath(vals + back)
    return path


def parse_config(data: dict, default_name: str = "run", source_text: str = "") -> RunConfig:
    """Validate a configuration dictionary (as read from TOML)."""
    data = _check_keys("", data)
    name = data.get("name", default_name)
    require(
        isinstance(name, str) and name and all(c.isalnum() or c in "-_." for c in name) and name[0] != ".",
        "name",
        name,
        "a non-empty run name of letters, digits, '-', '_' and '.'",
    )

    b = _check_keys("bundle", data.get("bundle", {}))
    defects = _defects(b.get("defects", "5"))
    bundle = BundleSpec(
        defects=defects,
        R=_numbers("bundle.R", b.get("R", 10.0), "1 <= R <= 100 (units of Delta0)", lambda x: 1 <= x <= 100),
        length_ratio=_numbers(
            "bundle.length_ratio", b.get("length_ratio", 8.0), "0 < L/R <= 1000", lambda x: 0 < x <= 1000
        ),
        l0=_numbers("bundle.l0", b.get("l0", 0.2), "0 < l0 <= 1 (units of Delta0)", lambda x: 0 < x <= 1),
        r_d=_numbers("bundle.r_d", b.get("r_d", 0.0), "r_d >= 0 (units of Delta0)", lambda x: x >= 0),
    )
    for R in bundle.R:
        for rd in bundle.r_d:
            require(rd < R, "bundle.r_d", rd, f"0 <= r_d < R = {R:g}")
    require(
        not isinstance(defects, tuple) or bundle.r_d == (0.0,),
        "bundle.r_d",
        list(bundle.r_d),
        "0 when bundle.defects is a list of positioned disclinations",
    )
    require(
        defects != "none" or bundle.r_d == (0.0,), "bundle.r_d", list(bundle.r_d), "0 for defects = 'none'"
    )
    for R in bundle.R:
        for lr in bundle.length_ratio:
            for l0 in bundle.l0:
                require(
                    round(lr * R / l0) >= 2,
                    "bundle.length_ratio",
                    lr,
                    f"L = L/R * R >= 2 l0 (R = {R:g}, l0 = {l0:g})",
                )

    model = ModelSpec(**_check_keys("model", data.get("model", {})))  # validates itself

    p = _check_keys("protocol", data.get("protocol", {}))
    kind = p.get("kind", "sweep")
    require(kind in PROTOCOLS, "protocol.kind", kind, " or ".join(PROTOCOLS))
    seeds = p.get("seeds", [0])
    seeds = seeds if isinstance(seeds, list) else [seeds]
    require(
        len(seeds) >= 1 and len(set(map(str, seeds))) == len(seeds),
        "protocol.seeds",
        seeds,
        "a non-empty list of distinct integers n >= 0",
    )
    (n_lo, n_hi), (a_lo, a_hi) = SEED_MODES, SEED_AMPLITUDES
    seeds = tuple(
        _integer("protocol.seeds", n, f"integers {n_lo} <= n <= {n_hi}", lambda x: n_lo <= x <= n_hi)
        for n in seeds
    )
    amplitudes = _numbers(
        "protocol.amplitude",
        p.get("amplitude", SEED_AMPLITUDE),
        f"{a_lo:g} <= A <= {a_hi:g} (tilt slope at the rim; a list: one start each)",
        lambda x: a_lo <= x <= a_hi,
    )
    if kind == "rigid":
        require(
            "gamma" not in p, "protocol.gamma", p.get("gamma"), "absent for the rigid protocol (gamma -> 0)"
        )
        gamma = GammaPath((0.0,))
    else:
        gamma = _gamma_path(p.get("gamma", {}))
    pattern = p.get("pattern", "twist")
    require(pattern in PATTERNS, "protocol.pattern", pattern, " or ".join(PATTERNS))
    require(
        pattern == "twist" or kind == "rigid", "protocol.pattern", pattern, "twist for the sweep protocol"
    )
    counter = _number(
        "protocol.counter_amplitude",
        p.get("counter_amplitude", 0.0),
        "0 <= dtheta <= 2 (counter-twist slope)",
        lambda x: 0 <= x <= 2,
    )
    restarts = _integer(
        "protocol.restarts", p.get("restarts", 0), "integer 0 <= restarts <= 100", lambda x: 0 <= x <= 100
    )
    for key in ("counter_amplitude", "restarts"):
        require(
            key not in p or kind == "rigid", f"protocol.{key}", p.get(key), "absent for the sweep protocol"
        )
    kick = _number(
        "protocol.kick",
        p.get("kick", 0.0),
        f"0 <= kick <= {MAX_KICK:g} (Delta0; 0: no saddle check)",
        lambda x: 0 <= x <= MAX_KICK,
    )
    require(
        "kick" not in p or kind == "sweep", "protocol.kick", p.get("kick"), "absent for the rigid protocol"
    )
    protocol = ProtocolSpec(kind, seeds, amplitudes, gamma, pattern, counter, restarts, kick)

    minimizer = Minimizer(**_check_keys("minimizer", data.get("minimizer", {})))  # validates itself
    require(
        kick == 0 or minimizer.style != "lbfgs",
        "protocol.kick",
        kick,
        "0 with minimizer.style lbfgs (the saddle check runs in the deck styles: bundle/lbfgs or a "
        "LAMMPS min_style)",
    )

    r = _check_keys("resources", data.get("resources", {}))
    resources = Resources(
        ranks_per_run=_integer(
            "resources.ranks_per_run", r.get("ranks_per_run", 1), "integer >= 1", lambda x: x >= 1
        ),
        parallel_runs=_integer(
            "resources.parallel_runs", r.get("parallel_runs", 1), "integer >= 1", lambda x: x >= 1
        ),
    )
    if minimizer.in_process and kind != "rigid":
        require(
            resources.ranks_per_run == 1,
            "resources.ranks_per_run",
            resources.ranks_per_run,
            "1 with minimizer.style = lbfgs (LAMMPS in the lmpbundle process; bundle/lbfgs, the same "
            "L-BFGS inside LAMMPS, runs on more ranks)",
        )
    if kind == "rigid":
        require(
            resources.ranks_per_run == 1,
            "resources.ranks_per_run",
            resources.ranks_per_run,
            "1 for the rigid protocol (scipy over straight lines on an in-process LAMMPS)",
        )
    _require_fits(bundle, len(seeds) * len(amplitudes), resources.parallel_runs)
    if isinstance(defects, tuple):
        for R in bundle.R:  # the construction's own checks (overlapping wedges, sites too close)
            try:
                multi_disclination(R, defects)
            except InputError as exc:
                raise InputError(f"bundle.defects at R = {R:g}: {exc}") from None
    cluster = parse_cluster(data.get("cluster", {}), resources)
    return RunConfig(name, bundle, model, protocol, minimizer, resources, cluster, source_text)


def scheduler_address(field_name: str, v) -> str:
    """A Dask scheduler address, ``tcp://HOST:PORT`` (or tls://, ws://, wss://, or HOST:PORT)."""
    m = _ADDRESS.match(v) if isinstance(v, str) else None
    require(
        m is not None and 1 <= int(m.group(3)) <= 65535,
        field_name,
        v,
        "a scheduler address tcp://HOST:PORT (or tls://, ws://, wss://), 1 <= PORT <= 65535",
    )
    return v


def _text(field_name: str, v, allowed: str, ok=lambda s: True) -> str:
    require(
        isinstance(v, str) and v.strip() == v and v != "" and "\n" not in v and ok(v), field_name, v, allowed
    )
    return v


def parse_cluster(t: dict, resources: Resources) -> ClusterSpec:
    """Validate ``[cluster]``: each kind takes only its own keys (:class:`ClusterSpec`)."""
    t = _check_keys("cluster", t)
    kind = t.get("kind", "local")
    require(kind in CLUSTER_KINDS, "cluster.kind", kind, ", ".join(CLUSTER_KINDS))
    extra = sorted(set(t) - _CLUSTER_KEYS[kind])
    if extra:
        allowed = ", ".join(sorted(_CLUSTER_KEYS[kind] - {"kind"})) or "no other key"
        raise InputError(f"cluster.{extra[0]} is invalid with cluster.kind = {kind!r}: allowed {allowed}")
    if kind == "local":
        return ClusterSpec()
    if kind == "scheduler":
        require(
            "address" in t,
            "cluster.address",
            None,
            "a scheduler address tcp://HOST:PORT with kind = 'scheduler'",
        )
        return ClusterSpec(kind, address=scheduler_address("cluster.address", t["address"]))
    from dask.utils import parse_bytes

    ranks = resources.ranks_per_run
    for key in ("cores", "memory"):
        require(key in t, f"cluster.{key}", None, f"given with cluster.kind = {kind!r} (per job)")
    cores = _integer(
        "cluster.cores",
        t["cores"],
        f"integer {ranks} <= cores <= 4096, a multiple of "
        f"resources.ranks_per_run = {ranks} (cores of one job)",
        lambda x: ranks <= x <= 4096 and x % ranks == 0,
    )

    def size(s):
        try:
            return parse_bytes(s) > 0
        except ValueError:
            return False

    memory = _text("cluster.memory", t["memory"], 'a size per job such as "16GB" or "4 GiB"', size)
    hhmm = kind == "lsf"
    walltime = t.get("walltime")
    if walltime is not None:
        pattern = r"\d+:[0-5]\d" if hhmm else r"\d+:[0-5]\d:[0-5]\d"
        walltime = _text(
            "cluster.walltime",
            walltime,
            "HH:MM (LSF)" if hhmm else "HH:MM:SS",
            lambda s: re.fullmatch(pattern, s) is not None,
        )
    queue = t.get("queue")
    queue = None if queue is None else _text("cluster.queue", queue, "a queue (partition) name")
    account = t.get("account")
    account = None if account is None else _text("cluster.account", account, "an account (project) name")
    job_extra = t.get("job_extra", [])
    require(
        isinstance(job_extra, list)
        and all(isinstance(x, str) and x.strip() and "\n" not in x for x in job_extra),
        "cluster.job_extra",
        job_extra,
        'a list of extra job directives such as ["--constraint=cpu"]',
    )
    adapt_min = _integer("cluster.adapt_min", t.get("adapt_min", 0), "integer >= 0 (jobs)", lambda x: x >= 0)
    adapt_max = t.get("adapt_max")
    if adapt_max is not None:
        adapt_max = _integer(
            "cluster.adapt_max",
            adapt_max,
            f"integer >= max(1, cluster.adapt_min = {adapt_min}) (jobs)",
            lambda x: x >= max(1, adapt_min),
        )
    return ClusterSpec(
        kind, None, cores, memory, walltime, queue, account, tuple(job_extra), adapt_min, adapt_max
    )


def _require_fits(bundle: BundleSpec, n_seeds: int, parallel_runs: int) -> None:
    """Refuse a run whose tasks would not fit in memory (estimate of :mod:`lmpbundle.workflow.resources`)."""
    branches = list(itertools.product(bundle.R, bundle.length_ratio, bundle.l0))
    sizes = [footprint(bundle.defects, R, lr, l0) for R, lr, l0 in branches]
    k = max(range(len(sizes)), key=lambda i: sizes[i].run_memory)
    R, lr, l0 = branches[k]
    require_run_fits(sizes * n_seeds, parallel_runs, "bundle.R", R, sizes[k].describe(R, lr, l0))


def load_config(path: str | Path) -> RunConfig:
    """Read and validate a TOML configuration file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"config file {path} does not exist")
    text = path.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"config file {path} is not valid TOML: {exc}") from None
    return parse_config(data, default_name=path.stem, source_text=text)
