"""Command-line interface: ``lmpbundle build | energy | minimize | run | status | demo | analyze | plot |
view | reproduce | stability | filvk``."""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

import click
import numpy as np

from . import __version__
from .energy.model import BENDING_VARIANTS, Model
from .errors import InputError, require
from .geometry.bundle import (
    SEED_AMPLITUDE,
    SEED_AMPLITUDES,
    SEED_MODES,
    apply_seed,
    extrude,
    validate_l0,
    validate_length_ratio,
    validate_seed,
)
from .geometry.crosssection import DEFECTS, disclination, validate_geometry
from .lammps.datafiles import read_bundle, require_writable, topology_path, write_bundle
from .minimize.settings import Minimizer


def _fail(exc: Exception):
    click.echo(f"error: {exc}", err=True)
    sys.exit(2)


def _model(bundle, data, gamma, R, B, eps, bending) -> tuple[Model, float | None]:
    """The model of ``energy``/``minimize`` and the bundle's R (None if neither the files nor
    --R give it): R is the one the data file (or its topology) records, which --R must equal."""
    if (B is None) == (gamma is None):
        raise InputError("give either --B, or --gamma (with --R when the data file does not record R)")
    source = f"the files of {data}"
    radius = bundle.radius(R, source) if gamma is not None or R is not None or bundle.info else None
    if B is None:
        assert gamma is not None and radius is not None
        return Model.from_gamma(gamma, radius, eps=eps, l0=bundle.l0, bending=bending), radius
    return Model(B=B, eps=eps, l0=bundle.l0, bending=bending), radius


def _describe(bundle, model, radius) -> dict:
    out = {
        "N_f": bundle.n_filaments,
        "N_v": bundle.n_layers,
        "B": model.B,
        "eps": model.eps,
        "l0": model.l0,
        "bending": model.bending,
        "R": radius,
        "gamma": model.gamma(radius) if radius is not None and model.B > 0 else None,
    }
    return out | {"bundle": bundle.info.as_dict() if bundle.info else None}


def _model_options(f):
    for opt in reversed(
        [
            click.option(
                "--topology",
                type=click.Path(path_type=Path),
                default=None,
                help="Topology file (default: the data file's stem + .topology).",
            ),
            click.option("--gamma", type=float, default=None, help="fil-vK number (with --R)."),
            click.option(
                "--R",
                "R",
                type=float,
                default=None,
                help="Bundle radius in Delta0 (with --gamma), if the data file does not record it; "
                "must equal the recorded one.",
            ),
            click.option(
                "--B", "B", type=float, default=None, help="Bending stiffness (instead of --gamma)."
            ),
            click.option("--eps", type=float, default=1.0, show_default=True, help="Cohesive stiffness."),
            click.option(
                "--bending", type=click.Choice(BENDING_VARIANTS), default="paper", show_default=True
            ),
            click.option(
                "--np",
                "np_ranks",
                type=int,
                default=1,
                show_default=True,
                help="MPI ranks for LAMMPS (at most the cores available).",
            ),
            click.option("--json", "as_json", is_flag=True, help="Print one JSON object."),
        ]
    ):
        f = opt(f)
    return f


@click.group()
@click.version_option(__version__)
def main():
    """lmpbundle: twist, wrinkles and buckling of defective filament bundles."""


@main.command()
@click.option("--defect", type=click.Choice(DEFECTS), default="5", show_default=True)
@click.option("--R", "R", type=float, default=5.0, show_default=True, help="Bundle radius (Delta0).")
@click.option("--length-ratio", type=float, default=2.0, show_default=True, help="L / R.")
@click.option("--l0", type=float, default=0.2, show_default=True, help="Layer spacing (Delta0).")
@click.option("--rd", type=float, default=0.0, show_default=True, help="Defect distance from the axis.")
@click.option(
    "--seed-n",
    type=int,
    default=None,
    help=f"Twist seed: number of handedness reversals n, {SEED_MODES[0]}..{SEED_MODES[1]}.",
)
@click.option(
    "--seed-A",
    "seed_A",
    type=float,
    default=SEED_AMPLITUDE,
    show_default=True,
    help="Twist seed amplitude A (azimuthal tilt slope at the rim), "
    f"{SEED_AMPLITUDES[0]:g}..{SEED_AMPLITUDES[1]:g}.",
)
@click.option("-o", "output", type=click.Path(path_type=Path), required=True, help="PATH.data")
def build(defect, R, length_ratio, l0, rd, seed_n, seed_A, output):
    """Write PATH.data and PATH.topology: the unrelaxed (Volterra-mapped) bundle. Refused before
    anything is built when the estimated memory or disk (lmpbundle.workflow.resources) is not free."""
    from .workflow.resources import footprint, require_build_fits

    try:
        validate_geometry(R, rd)
        validate_length_ratio(length_ratio)
        validate_l0(l0)
        if seed_n is not None:
            validate_seed(seed_n, seed_A)
        require_writable(output, "-o")
        require_writable(topology_path(output), "-o")
        fp = footprint(defect, R, length_ratio, l0)
        require_build_fits(fp, output, "--R", R, fp.describe(R, length_ratio, l0))
        cs = disclination(R, defect, rd)
        bundle = extrude(cs, R, length_ratio, l0)
        if seed_n is not None:
            bundle = apply_seed(bundle, R, seed_n, seed_A)
        data, topo = write_bundle(bundle, output, title=f"lmpbundle {cs.description}")
    except InputError as exc:
        _fail(exc)
    content = cs.defect_content()
    click.echo(
        f"wrote {data} and {topo}: N_f={bundle.n_filaments} N_v={bundle.n_layers} "
        f"topological charge {content['net_charge']:+d} (units of pi/3)"
    )


@main.command()
@click.argument("data", type=click.Path(path_type=Path))
@_model_options
@click.option("--engine", type=click.Choice(["reference", "lammps"]), default="reference", show_default=True)
def energy(data, topology, gamma, R, B, eps, bending, np_ranks, as_json, engine):
    """Energy of a data file, from the numpy reference or from LAMMPS with the plugin."""
    try:
        bundle = read_bundle(data, topology)
        model, radius = _model(bundle, data, gamma, R, B, eps, bending)
        if engine == "reference":
            from .energy.reference import energy as reference_energy

            e = reference_energy(bundle.xy, bundle.pairs, model)
            out = {"E_bend": e.E_bend, "E_coh": e.E_coh, "E_total": e.E_total}
        else:
            from .lammps.processes import lammps_energy

            with tempfile.TemporaryDirectory(prefix="lmpbundle-energy-") as tmp:
                res = lammps_energy(bundle, model, Path(tmp), np_ranks)
            out = {k: res[k] for k in ("E_bend", "E_coh", "E_total")}
    except InputError as exc:
        _fail(exc)
    out.update(engine=engine, **_describe(bundle, model, radius))
    click.echo(json.dumps(out) if as_json else "\n".join(f"{k} = {v}" for k, v in out.items()))


@main.command()
@click.argument("data", type=click.Path(path_type=Path))
@_model_options
@click.option(
    "--min-style",
    default=Minimizer.style,
    show_default=True,
    help="bundle/lbfgs (lmpbundle's preconditioned L-BFGS inside LAMMPS, any --np), lbfgs (the same "
    "in Python, one rank) or a LAMMPS min style (cg, fire, hftn, ...).",
)
@click.option("--etol", type=float, default=Minimizer.etol, show_default=True)
@click.option("--ftol", type=float, default=Minimizer.ftol, show_default=True)
@click.option("--maxiter", type=int, default=Minimizer.maxiter, show_default=True)
@click.option("--maxeval", type=int, default=Minimizer.maxeval, show_default=True)
@click.option(
    "--max-run",
    type=float,
    default=Minimizer.max_run,
    show_default=True,
    help="Delta0: a minimum whose segments run farther in-plane over one layer is not converged "
    "(docs/model.md, Resolution).",
)
@click.option(
    "--max-run-patience",
    type=int,
    default=Minimizer.max_run_patience,
    show_default=True,
    help="The L-BFGS styles stop ('max run') after this many checks in a row beyond --max-run.",
)
@click.option(
    "--memory", type=int, default=Minimizer.memory, show_default=True, help="L-BFGS pairs kept (1 .. 100)."
)
@click.option(
    "--coarse",
    default="none" if Minimizer.coarse is None else str(Minimizer.coarse),
    show_default=True,
    help="bundle/lbfgs: Legendre order of the coarse correction (0 .. 16) or none (docs/minimizers.md).",
)
@click.option(
    "--dmax",
    type=float,
    default=None,
    help="Delta0: the largest change of a coordinate in one step (bundle/lbfgs's dmax, LAMMPS's "
    "min_modify dmax); default: no cap (LAMMPS styles: their 0.1).",
)
@click.option("-o", "output", type=click.Path(path_type=Path), required=True, help="OUT.data")
def minimize(
    data,
    topology,
    gamma,
    R,
    B,
    eps,
    bending,
    np_ranks,
    as_json,
    min_style,
    etol,
    ftol,
    maxiter,
    maxeval,
    max_run,
    max_run_patience,
    memory,
    coarse,
    dmax,
    output,
):
    """One minimisation on LAMMPS's forces; writes OUT.data and OUT.topology."""
    from .workflow.backends import minimize as lammps_minimize

    try:
        bundle = read_bundle(data, topology)
        model, radius = _model(bundle, data, gamma, R, B, eps, bending)
        minimizer = Minimizer(
            min_style,
            etol,
            ftol,
            maxiter,
            maxeval,
            memory=memory,
            max_run=max_run,
            max_run_patience=max_run_patience,
            coarse=int(coarse) if coarse.lstrip("-").isdigit() else coarse,  # (only bundle/lbfgs has one)
            dmax=dmax,
        )
        require_writable(output, "-o")
        require_writable(topology_path(output), "-o")
        with tempfile.TemporaryDirectory(prefix="lmpbundle-min-") as tmp:
            rec = lammps_minimize(
                bundle,
                model,
                Path(tmp),
                minimizer,
                np_ranks,
                title=f"lmpbundle minimum ({min_style}, B={model.B:.6g}) of {data.name}",
            )
            output.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(Path(tmp) / "minimum.data", output)
            shutil.copyfile(Path(tmp) / "minimum.topology", topology_path(output))
    except InputError as exc:
        _fail(exc)
    out = rec.as_dict()
    out.update(output=str(output), **_describe(bundle, model, radius))
    click.echo(json.dumps(out) if as_json else "\n".join(f"{k} = {v}" for k, v in out.items()))


def _execute(config, out, force, quiet):
    from .workflow.sweep import Interrupted, execute

    try:
        summary = execute(config, out, force=force, quiet=quiet)
    except Interrupted as exc:
        click.echo(f"{exc}: {out} resumes with the same command", err=True)
        sys.exit(128 + exc.signum)
    if summary.failed:
        click.echo(f"error: {len(summary.failed)} task(s) failed: {', '.join(summary.failed)}", err=True)
        sys.exit(1)
    return summary


@main.command()
@click.argument("config", type=click.Path(path_type=Path))
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=None,
    help="Run directory (default: runs/<name> in the current directory).",
)
@click.option("--force", is_flag=True, help="Delete an existing run of this name and start over.")
@click.option("--quiet", is_flag=True, help="No progress bar, progress lines or summary table.")
@click.option(
    "--scheduler",
    default=None,
    metavar="ADDRESS",
    help="Run the tasks on the Dask scheduler at ADDRESS (tcp://HOST:PORT) instead of [cluster].",
)
def run(config, out, force, quiet, scheduler):
    """Run (or resume) the sweeps of CONFIG.toml into a run directory with results.h5, on a
    Dask cluster: by default a local one of resources.parallel_runs worker processes."""
    from dataclasses import replace

    from .workflow.config import ClusterSpec, load_config, scheduler_address

    try:
        cfg = load_config(config)
        if scheduler is not None:
            cfg = replace(
                cfg, cluster=ClusterSpec("scheduler", address=scheduler_address("--scheduler", scheduler))
            )
        _execute(cfg, out or Path("runs") / cfg.name, force, quiet)
    except InputError as exc:
        _fail(exc)


DEMO_RUNS = ("demo-5fold", "demo-7fold", "demo-rigid", "demo-offcentre")  # lmpbundle/configs/<name>.toml


@main.command()
@click.argument("run_dir", type=click.Path(path_type=Path, file_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def status(run_dir, as_json):
    """Each task of RUN_DIR: done, running, queued, failed or stopped, and its steps done of
    planned; read from the run directory alone, also while a run is going."""
    from rich.console import Console
    from rich.table import Table

    from .workflow.sweep import run_status

    try:
        st = run_status(run_dir)
    except InputError as exc:
        _fail(exc)
    if as_json:
        click.echo(json.dumps(st))
        return
    r = st["run"]
    done = sum(t["steps"] for t in st["tasks"])
    planned = sum(t["planned"] for t in st["tasks"])
    if st["live"]:
        head = f"running: driver pid {r['pid']} on {r['host']} since {r['started']}, {r['cluster']}"
        head += f", dashboard {r['dashboard']}" if r["dashboard"] else ""
    else:
        head = f"not running (last run {r['state'] or 'unknown'})"
    click.echo(f"{st['name']} in {run_dir}: {head}; {done} of {planned} steps done")
    t = Table(box=None)
    for col in ("task", "state", "steps", "worker / error"):
        t.add_column(col)
    for row in st["tasks"]:
        error = row["error"].splitlines()[0] if row["error"] else ""
        t.add_row(row["task"], row["state"], f"{row['steps']}/{row['planned']}", row["worker"] or error)
    console = Console()
    if not console.is_terminal:
        console.width = max(console.width, 200)
    console.print(t)


@main.command()
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=Path("runs/demo"),
    show_default=True,
    help=f"Directory for the {len(DEMO_RUNS)} demo runs and their figures.",
)
@click.option("--quiet", is_flag=True, help="No progress bar or summary table.")
def demo(out, quiet):
    """The built-in demo, analysed (results.h5 /analysis), with every figure including the
    equivalent surfaces: a small 5-fold sweep (two seeds), a tiny 7-fold sweep, a rigid-filament
    L/R scan and an off-centre r_d scan. Running it again on the same directory resumes or does
    nothing."""
    import tomllib
    from importlib import resources

    from .analysis.run import analyze_run
    from .plots import plot_run
    from .workflow.config import parse_config

    try:
        for name in DEMO_RUNS:
            text = resources.files("lmpbundle").joinpath("configs", f"{name}.toml").read_text()
            cfg = parse_config(tomllib.loads(text), source_text=text)
            _execute(cfg, out / name, False, quiet)
            analyze_run(out / name, quiet=quiet)
            figures = plot_run(out / name, out / name / "figures", surfaces=True)
            click.echo(
                f"{name}: results and analysis in {out / name / 'results.h5'}, "
                f"{len(figures)} figures in {out / name / 'figures'}"
            )
    except InputError as exc:
        _fail(exc)


@main.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option(
    "--topology",
    type=click.Path(path_type=Path),
    default=None,
    help="Topology file of PATH.data (default: the data file's stem + .topology).",
)
@click.option("--json", "as_json", is_flag=True, help="PATH.data: print one JSON object.")
@click.option("--quiet", is_flag=True, help="RUN_DIR: no progress bar.")
def analyze(path, topology, as_json, quiet):
    """Observables of PATH.data (tilt, reversals, centreline curvature, K_eff), or of every
    minimum of RUN_DIR into its results.h5 under /analysis (resumable)."""
    try:
        if path.is_dir():
            from .analysis.run import analyze_run

            s = analyze_run(path, quiet=quiet)
            click.echo(f"{path}: analysed {s.analysed_steps} new minima into {path / 'results.h5'} /analysis")
            for name, fit in s.fits.items():
                if fit["ok"]:
                    click.echo(
                        f"  {name}: theta0 = {np.degrees(fit['theta0']):.4g} "
                        f"+- {np.degrees(fit['theta0_err']):.2g} deg, "
                        f"zeta = {fit['zeta']:.4g} +- {fit['zeta_err']:.2g}, "
                        f"gamma_c = {fit['gamma_c']:.4g} +- {fit['gamma_c_err']:.2g}"
                    )
                else:
                    click.echo(
                        f"  {name}: no {'reliable ' if 'theta0' in fit else ''}tilt fit ({fit['reason']})"
                    )
            return
        from .analysis.observables import summary

        bundle = read_bundle(path, topology)
    except InputError as exc:
        _fail(exc)
    out = summary(bundle.xy, bundle.l0)
    if as_json:
        click.echo(json.dumps(out))
    else:
        for k in (
            "mean_tilt_deg",
            "mean_dtheta_deg",
            "centreline_tilt_deg",
            "reversals",
            "centreline_curvature",
        ):
            click.echo(f"{k} = {out[k]}")


@main.command()
@click.argument("run_dir", type=click.Path(path_type=Path, file_okay=False))
@click.option(
    "--out", type=click.Path(path_type=Path), default=None, help="Figure directory (default RUN_DIR/figures)."
)
@click.option(
    "--step",
    type=int,
    default=-1,
    show_default=True,
    help="Stored minimum of each task shown in maps, renderings and surfaces (-1: the last).",
)
@click.option(
    "--trim",
    type=float,
    default=0.0,
    show_default=True,
    help="Fraction of L cut off each end in 3D renderings.",
)
@click.option(
    "--highlight", type=int, default=6, show_default=True, help="Outer filaments drawn thick in renderings."
)
@click.option(
    "--colour",
    type=click.Choice(["tilt", "keff"]),
    default="tilt",
    show_default=True,
    help="Colour of the filaments in 3D renderings.",
)
@click.option(
    "--heights",
    default=None,
    help="Map heights z in Delta0, comma-separated "
    "(default: the analysis's quarter, middle, three quarters).",
)
@click.option(
    "--surfaces",
    is_flag=True,
    help="Also the equivalent surfaces (the slow part; those `analyze RUN_DIR` stored are reused).",
)
def plot(run_dir, out, step, trim, highlight, colour, heights, surfaces):
    """Every figure of RUN_DIR (PNG and PDF): energies and tilt vs gamma with fits, theta(r),
    K_eff/double-twist/splay maps, 3D renderings, L/R and r_d scans, and with --surfaces the
    equivalent surfaces. Reads results.h5, writes only the figure directory."""
    from .plots import plot_run

    try:
        require(0.0 <= trim < 0.5, "--trim", trim, "0 <= trim < 0.5")
        require(highlight >= 0, "--highlight", highlight, ">= 0")
        try:
            z = None if heights is None else [float(v) for v in heights.split(",")]
        except ValueError:
            raise InputError(f"--heights {heights!r} is not a comma-separated list of numbers") from None
        paths = plot_run(
            run_dir,
            out,
            step=step,
            trim=trim,
            highlight=highlight,
            colour=colour,
            heights=z,
            surfaces=surfaces,
        )
    except InputError as exc:
        _fail(exc)
    click.echo(f"{len(paths)} figures in {paths[0].parent if paths else out}")


@main.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--task", default=None, help="RUN_DIR: the task shown (default: the first with stored minima).")
@click.option(
    "--step",
    type=int,
    default=None,
    help="RUN_DIR: show this stored step only (negative: from the end; default: every step, at most 30).",
)
@click.option(
    "--color",
    "--colour",
    "colour",
    type=click.Choice(["tilt", "keff"]),
    default="tilt",
    show_default=True,
    help="Filament colour: local tilt (degrees) or K_eff.",
)
@click.option(
    "--trim",
    type=float,
    default=0.0,
    show_default=True,
    help="Fraction of L hidden at each end at first (the page's buttons change it).",
)
@click.option("-o", "output", type=click.Path(path_type=Path), required=True, help="bundle.html")
def view(path, task, step, colour, trim, output):
    """One self-contained HTML page (opens with no network) with RUN_DIR's task or PATH.data in
    3D: filaments coloured by tilt or K_eff, buttons to trim the ends and show the outer
    filaments, a slider over the sweep's steps."""
    from .view import data_figure, run_figure, write_page

    try:
        require(0.0 <= trim < 0.5, "--trim", trim, "0 <= trim < 0.5")
        if path.is_dir():
            fig = run_figure(path, task, step, colour, trim)
        else:
            require(task is None and step is None, "--task/--step", (task, step), "only with a RUN_DIR")
            fig = data_figure(path, colour, trim)
    except InputError as exc:
        _fail(exc)
    out = write_page(fig, output)
    click.echo(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")


@main.command()
@click.option(
    "--defect", type=click.Choice(["5", "7"]), required=True, help="Disclination: s = +pi/3 or -pi/3."
)
@click.option("--mode", type=str, required=True, help="splay (radial) or torsion (azimuthal).")
@click.option("--kR-min", "kR_min", type=float, default=0.05, show_default=True)
@click.option("--kR-max", "kR_max", type=float, default=60.0, show_default=True)
@click.option("--points", type=int, default=120, show_default=True, help="Log-spaced kR values.")
@click.option("--nu", type=float, default=1 / 3, show_default=True, help="2D Poisson ratio (-1 < nu < 1).")
@click.option("--resolution", type=int, default=64, show_default=True, help="Chebyshev nodes in t = ln r.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option(
    "--plot",
    type=click.Path(path_type=Path),
    default=None,
    help="Draw the stability map of both defects (both modes) to FILE (.png/.pdf).",
)
def stability(defect, mode, kR_min, kR_max, points, nu, resolution, as_json, plot):
    """Continuum linear stability: gamma_c(kR) of the splay or torsional mode."""
    from .theory.continuum import MODES, Grid, stability_curve, validate

    try:
        validate(mode, nu)
        grid = Grid(resolution)
        curve = stability_curve(mode, defect, kR_min, kR_max, points, nu, grid)
        if plot is not None:
            from .plots import plot_stability_map

            curves = [
                curve if (m, d) == (mode, defect) else stability_curve(m, d, kR_min, kR_max, points, nu, grid)
                for m in MODES
                for d in ("5", "7")
            ]
            plot_stability_map(curves, plot)
    except InputError as exc:
        _fail(exc)
    out = curve.as_dict()
    if as_json:
        click.echo(json.dumps(out))
    else:
        m = out["min"]
        click.echo(
            f"{defect}-fold {mode}, nu = {nu:.4g}: "
            + (
                f"minimum gamma_c = {m['gamma_c']:.6g} at kR = {m['kR']:.6g}"
                if m
                else "never unstable in this kR range"
            )
        )
        for a, b in out["stable_ranges"]:
            click.echo(f"  no instability for {a:.4g} <= kR <= {b:.4g}")


@main.command()
@click.option("--diameter", default=None, help='Filament diameter d, e.g. "1.4 nm".')
@click.option("--radius", default=None, help='Bundle radius R, e.g. "10 nm".')
@click.option("--bending", default=None, help='Bending stiffness B, e.g. "4e-26 J*m".')
@click.option("--cohesion", default=None, help='Cohesion per length eps, e.g. "0.8 eV/nm".')
@click.option("--range", "range_", default=None, help='Cohesive range sigma, e.g. "0.2 nm".')
@click.option("--json", "as_json", is_flag=True)
def filvk(diameter, radius, bending, cohesion, range_, as_json):
    """Estimate gamma ~ (eps/sigma^2) R^2 d^2 / B, and print the table of material classes."""
    from rich.console import Console
    from rich.table import Table

    from .theory.materials import MACROSCOPIC_NOTE, MATERIALS
    from .theory.materials import filvk as estimate

    given = [diameter, radius, bending, cohesion, range_]
    try:
        if any(v is not None for v in given) and not all(v is not None for v in given):
            raise InputError(
                "give all of --diameter --radius --bending --cohesion --range, or none (table only)"
            )
        gamma = estimate(*given) if diameter is not None else None
        table = [
            {
                "class": m.name,
                "gamma_min": m.gamma_range()[0],
                "gamma_max": m.gamma_range()[1],
                "diameter": m.diameter,
                "radius": m.radius,
                "bending": m.bending,
                "cohesion": m.cohesion,
                "range": m.range_,
                "note": m.note,
            }
            for m in MATERIALS
        ]
    except InputError as exc:
        _fail(exc)
    if as_json:
        click.echo(json.dumps({"gamma": gamma, "materials": table, "macroscopic": MACROSCOPIC_NOTE}))
        return
    if gamma is not None:
        click.echo(f"gamma = {gamma:.4g}")
    t = Table(title="fil-vK number of material classes (order of magnitude)")
    for col in ("class", "gamma", "d", "R", "B", "eps", "sigma"):
        t.add_column(col)
    for row in table:
        t.add_row(
            row["class"],
            f"{row['gamma_min']:.2g} - {row['gamma_max']:.2g}",
            *[" - ".join(row[k]) for k in ("diameter", "radius", "bending", "cohesion", "range")],
        )
    Console().print(t)
    click.echo(MACROSCOPIC_NOTE)


@main.command()
@click.argument("figures", nargs=-1, required=True)
@click.option(
    "--size",
    type=click.Choice(["reduced", "paper"]),
    default="reduced",
    show_default=True,
    help="reduced: the same protocol at a small size; paper: the paper's sizes.",
)
@click.option(
    "--out",
    type=click.Path(path_type=Path, file_okay=False),
    default=Path("runs/reproduce"),
    show_default=True,
    help="Where reproduction.md, its figures and compact data go.",
)
@click.option(
    "--runs",
    "runs_dir",
    type=click.Path(path_type=Path, file_okay=False),
    default=Path("runs/reproduce"),
    show_default=True,
    help="Where the run directories go (resumable).",
)
@click.option(
    "--from-results",
    is_flag=True,
    help="Run nothing: panels and report from the compact data already in OUT/reproduction/data.",
)
@click.option(
    "--from-runs",
    is_flag=True,
    help="Run nothing: reduce what the run directories in --runs hold (an unfinished campaign too), "
    "then panels and report.",
)
@click.option("--quiet", is_flag=True, help="No progress bars.")
def reproduce(figures, size, out, runs_dir, from_results, from_runs, quiet):
    """Recompute the paper's FIGURES (fivefold, fivefold-l0, sevenfold-rigid, sevenfold, offcentre,
    continuum, materials, or all): run the protocols, reduce them to compact data, draw the panels and write
    OUT/reproduction.md with one row per claim of the paper."""
    from .reproduce.report import reproduce as run_reproduction
    from .workflow.sweep import Interrupted

    try:
        report = run_reproduction(
            list(figures), size, out, runs_dir, from_results=from_results, quiet=quiet, from_runs=from_runs
        )
    except InputError as exc:
        _fail(exc)
    except Interrupted as exc:
        click.echo(
            f"{exc}: the same command resumes the campaign; --from-runs reports what it has so far", err=True
        )
        sys.exit(128 + exc.signum)
    verdicts = [r["verdict"] for r in report["rows"]]
    click.echo(
        f"{out / 'reproduction.md'}: {len(verdicts)} claims, {verdicts.count('agrees')} agree, "
        f"{verdicts.count('differs')} differ, {verdicts.count('not run')} not run"
    )


if __name__ == "__main__":
    main()
