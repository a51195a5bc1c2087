"""``lmpbundle view``: the figure built from arrays, and the written page opened in a real
headless Chromium with the network off (console, pixels, buttons, slider)."""

import io
import shutil
import tomllib

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import wrinkled_bundle
from PIL import Image
from scipy.spatial import ConvexHull

from lmpbundle.analysis import observables as an
from lmpbundle.cli import main
from lmpbundle.view import TRIMS, build_figure, subsample
from lmpbundle.workflow.config import parse_config
from lmpbundle.workflow.storage import read_results
from lmpbundle.workflow.sweep import execute

L0 = 0.2
SWEEP = """
name = "tiny-view"
[bundle]
defects = "5"
R = 3.0
length_ratio = 2.0
l0 = 0.2
[protocol]
seeds = [1]
amplitude = 0.3
[protocol.gamma]
start = 3000.0
stop = 30.0
steps = 2
spacing = "log"
[minimizer]
etol = 1e-10
"""
CHROMIUM = next(filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome"))), None)
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None,
    reason="no Chromium binary: apt-get install chromium (.ci/run installs it where apt-get is available)",
)
VIEWPORT = {"width": 1000, "height": 800}
# the filaments moved along x by DX: out of the scene's fixed range (clipped), axes and colour bar stay
SHIFT = "Plotly.restyle(gd, {{x: [Array.from(gd._fullData[0].x, v => v + {})]}}, [0])"


def _frames():
    """Three tilted, wrinkled R = 3 bundles (F, N_f, N_v, 2)."""
    return np.stack([wrinkled_bundle(R=3.0, l0=L0, A=a).xy for a in (0.1, 0.3, 0.5)])


def _on_hull(points):
    """Points on the boundary of their convex hull (collinear hull points included), from the
    hull's facet equations."""
    eq = ConvexHull(points).equations
    return (points @ eq[:, :2].T + eq[:, 2]).max(axis=1) > -1e-9


def _polylines(trace):
    """(x, y, z) of a line trace split at its NaN gaps: a list of (M, 3) arrays."""
    pts = np.stack([np.asarray(trace[k], float) for k in "xyz"], axis=1)
    pieces = (p[~np.isnan(p[:, 0])] for p in np.split(pts, np.flatnonzero(np.isnan(pts[:, 0]))))
    return [p for p in pieces if len(p)]


def test_figure_has_a_frame_per_step_two_traces_and_the_tilt_colour_range():
    xy = _frames()
    F, nf, nv, _ = xy.shape
    labels = [f"frame {k}" for k in range(F)]
    fig = build_figure(xy, L0, labels, "title")
    assert len(fig.frames) == F and len(fig.data) == 2
    assert all(len(f.data) == 2 and list(f.traces) == [0, 1] for f in fig.frames)
    assert [s.label for s in fig.layout.sliders[0].steps] == labels
    # colours: the vertex tilt from central differences (one-sided at the ends), in degrees
    slope = np.gradient(xy, L0, axis=2)
    theta = np.degrees(np.arctan(np.hypot(slope[..., 0], slope[..., 1])))
    line = fig.data[0].line
    assert line.cmin == pytest.approx(theta.min(), rel=1e-12, abs=1e-12)
    assert line.cmax == pytest.approx(theta.max(), rel=1e-12)
    # the highlight trace: the filaments on the convex hull of the first frame's middle layer
    hull = _on_hull(xy[0][:, nv // 2])
    assert 0 < hull.sum() < nf
    for k, frame in enumerate(fig.frames):
        colours = np.asarray(frame.data[0].line.color, float)
        np.testing.assert_allclose(colours[~np.isnan(colours)], theta[k].ravel(), rtol=1e-6)
        for trace, filaments in ((0, slice(None)), (1, hull)):
            lines = _polylines({"x": frame.data[trace].x, "y": frame.data[trace].y, "z": fig.data[trace].z})
            np.testing.assert_allclose(np.stack(lines)[..., :2], xy[k][filaments], atol=1e-6)
            np.testing.assert_allclose(
                np.stack(lines)[..., 2], np.broadcast_to(np.arange(nv) * L0, (len(lines), nv)), atol=1e-6
            )
    assert fig.data[1].visible is False
    toggle = fig.layout.updatemenus[1].buttons[0]
    assert (toggle.args, toggle.args2) == (({"visible": True}, (1,)), ({"visible": False}, (1,)))


def test_trim_sets_the_z_range_and_the_active_button():
    xy = _frames()[:1]
    length = (xy.shape[2] - 1) * L0
    fig = build_figure(xy, L0, ["only"], "title", trim=0.25)
    assert fig.layout.scene.zaxis.range == pytest.approx((0.25 * length - L0 / 2, 0.75 * length + L0 / 2))
    buttons = fig.layout.updatemenus[0].buttons
    trims = sorted(set(TRIMS) | {0.25})
    assert [b.label for b in buttons] == ["ends: all" if f == 0 else f"trim {f:.0%}" for f in trims]
    assert buttons[fig.layout.updatemenus[0].active].label == "trim 25%"
    assert not fig.layout.sliders  # one frame: no slider


def test_caps_subsample_frames_and_layers_keeping_the_ends():
    s = subsample(100, 30)
    assert len(s) == 30 and s[0] == 0 and s[-1] == 99 and np.all(np.diff(s) > 0)
    assert list(subsample(3, 30)) == [0, 1, 2]
    xy = _frames()
    F, nf, nv, _ = xy.shape
    fig = build_figure(xy, L0, list("abc"), "title", max_vertices=F * nf * 8)
    lines = _polylines(fig.data[0])
    assert len(lines) == nf and all(len(p) == 8 for p in lines)
    np.testing.assert_allclose(lines[0][[0, -1], 2], [0.0, (nv - 1) * L0], atol=1e-6)


def test_keff_colours_are_symmetric_and_undefined_on_the_hull():
    xy = _frames()[1:2]
    fig = build_figure(xy, L0, ["k"], "title", colour="keff")
    K = an.keff(xy[0], L0)[0]
    m = np.nanmax(np.abs(K))
    assert (fig.data[0].line.cmin, fig.data[0].line.cmax) == pytest.approx((-m, m), rel=1e-12)
    colours = np.asarray(fig.data[0].line.color, float).reshape(xy.shape[1], -1)[:, :-1]
    np.testing.assert_array_equal(np.isnan(colours), np.isnan(K))
    assert np.isnan(colours[_on_hull(xy[0][:, xy.shape[2] // 2]), xy.shape[2] // 2]).all()


@pytest.fixture(scope="module")
def sweep_run(tmp_path_factory):
    cfg = parse_config(tomllib.loads(SWEEP), source_text=SWEEP)
    out = tmp_path_factory.mktemp("runs") / cfg.name
    assert not execute(cfg, out, quiet=True).failed
    return out


def _view(*args):
    return CliRunner().invoke(main, ["view", *map(str, args)])


def test_view_refuses_a_missing_task_or_step_naming_the_allowed_values(sweep_run, tmp_path):
    for args, words in (
        (["--task", "n7"], ["--task", "'n7'", "allowed n1"]),
        (["--step", "3"], ["--step", "-3 .. 2", "3 stored steps"]),
        (["--trim", "0.5"], ["--trim", "0 <= trim < 0.5"]),
    ):
        result = _view(sweep_run, *args, "-o", tmp_path / "x.html")
        assert result.exit_code == 2 and all(w in result.output for w in words), result.output
    result = _view(sweep_run / "tasks" / "n1" / "step_0000.data", "--step", "0", "-o", tmp_path / "x.html")
    assert (
        result.exit_code == 2 and "--task/--step" in result.output and "only with a RUN_DIR" in result.output
    )
    assert not (tmp_path / "x.html").exists()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        # WebGL in headless Chromium without a GPU is SwiftShader's, which Chromium wants opted in
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--enable-unsafe-swiftshader"])
        yield b
        b.close()


class Page:
    """A page in its own offline browser context; every request that is not a local file is
    recorded and aborted, console errors and uncaught exceptions are recorded."""

    def __init__(self, browser, url):
        self.requests, self.errors = [], []
        self.context = browser.new_context(offline=True, viewport=VIEWPORT)
        self.context.route("**/*", self._route)
        self.page = self.context.new_page()
        self.page.set_default_timeout(120_000)  # parsing plotly.js takes seconds on a busy machine
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.goto(url)

    def _route(self, route):
        if route.request.url.startswith(("file:", "about:")):
            route.continue_()
        else:
            self.requests.append(route.request.url)
            route.abort()

    def settle(self):
        """Wait for plotly's 3D scene and two animation frames (WebGL draws in them)."""
        self.page.wait_for_function(
            "() => document.querySelector('.js-plotly-plot')?._fullLayout?.scene?._scene"
        )
        self.page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        self.page.wait_for_timeout(300)

    def pixels(self) -> np.ndarray:
        self.settle()
        return np.asarray(Image.open(io.BytesIO(self.page.screenshot())).convert("RGB"), int)

    def js(self, expr):
        return self.page.evaluate(
            f"() => {{ const gd = document.querySelector('.js-plotly-plot'); return {expr}; }}"
        )


def _changed(a, b, threshold=60):
    """Pixels where two screenshots differ by more than ``threshold`` in some channel."""
    return np.abs(a - b).max(axis=-1) > threshold


def _black(img):
    return (img < 40).all(axis=-1)


@needs_chromium
def test_page_renders_offline_with_buttons_and_slider(sweep_run, tmp_path, browser):
    html = tmp_path / "bundle.html"
    result = _view(sweep_run, "-o", html)
    assert result.exit_code == 0, result.output
    assert 4e6 < html.stat().st_size < 10e6 and "<script src=" not in html.read_text()
    blank = Page(browser, "about:blank")
    white = np.asarray(Image.open(io.BytesIO(blank.page.screenshot())).convert("RGB"), int)
    assert (white == 255).all()
    p = Page(browser, html.as_uri())
    shown = p.pixels()
    assert _changed(shown, white, 10).sum() > 0.2 * shown[..., 0].size  # axes, grid, title, colour bar
    p.js(SHIFT.format(1e3))
    no_filaments = p.pixels()
    p.js(SHIFT.format(-1e3))
    assert not _changed(p.pixels(), shown).any()
    filaments = _changed(shown, no_filaments)
    assert filaments.sum() > 5000, filaments.sum()
    # where the filaments are: in the scene, left of the colour bar and below the buttons
    rows, cols = np.nonzero(filaments)
    bar = p.page.locator(".colorbar").bounding_box()
    buttons = p.page.locator(".updatemenu-container").bounding_box()
    assert cols.max() < bar["x"] and rows.min() > buttons["y"] + buttons["height"] / 2
    # outer filaments: the button shows them drawn black
    assert _black(shown).sum() < 50
    p.page.get_by_text("outer filaments").click()
    highlighted = p.pixels()
    assert p.js("gd.data[1].visible") is True and _black(highlighted).sum() > 2000
    p.page.get_by_text("outer filaments").click()
    assert p.js("gd.data[1].visible") is False
    # trimming the ends: the z range shown shrinks and fewer filament pixels are drawn
    p.page.get_by_text("trim 30%").click()
    length = 6.0  # R L/R of SWEEP
    assert p.js("gd.layout.scene.zaxis.range") == pytest.approx(
        [0.3 * length - L0 / 2, 0.7 * length + L0 / 2]
    )
    trimmed = _changed(p.pixels(), no_filaments)
    assert trimmed.sum() < 0.8 * filaments.sum()
    # the slider: a click at its right end shows the last step, labelled with gamma and E_total
    t = read_results(sweep_run, positions=True)["tasks"]["n1"]
    rail = p.page.locator(".slider-rail-rect").bounding_box()
    p.page.mouse.click(rail["x"] + rail["width"] - 2, rail["y"] + rail["height"] / 2)
    p.settle()
    label = p.page.locator(".slider-group > text.slider-label").text_content()  # the current value
    assert label == f"step 2: γ = {t['gamma'][2]:.5g}, E_total = {t['E_total'][2]:.8g}", label
    x = np.array(p.js("Array.from(gd._fullData[0].x)"), float)
    np.testing.assert_allclose(x[~np.isnan(x)], t["positions"][2][..., 0].ravel(), atol=1e-5)
    assert not p.errors and not p.requests and not blank.errors


@needs_chromium
def test_data_file_page_renders_offline_coloured_by_keff(sweep_run, tmp_path, browser):
    html = tmp_path / "data.html"
    result = _view(sweep_run / "tasks" / "n1" / "step_0002.data", "--colour", "keff", "-o", html)
    assert result.exit_code == 0, result.output
    p = Page(browser, html.as_uri())
    shown = p.pixels()
    p.js(SHIFT.format(1e3))
    assert _changed(shown, p.pixels()).sum() > 5000
    assert p.js("gd.layout.sliders") is None and "step_0002.data" in p.js("gd.layout.title.text")
    assert not p.errors and not p.requests
