"""``twin report`` end to end: a short simulated flight replayed through the real twin, its
report page checked as HTML (sections, embedded PNGs, nothing external) and as rendered by a
real headless browser (Debian's chromium): the screenshot is not blank and the places where the
figures are show the plots' colours.
"""

from __future__ import annotations

import base64
import io
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from _run import run_twin

from twin.adapters.sim_output import write_mcap
from twin.simulator import default_mission, fly

SECTIONS = ("overview", "trajectory", "error", "consistency", "counts", "model")
FIGURES = ("trajectory", "error", "nis")
IMG = re.compile(r'<img alt="[^"]*" src="data:image/png;base64,([A-Za-z0-9+/=]+)">')
#: matplotlib's tab:blue (estimates, twin, NIS) and tab:orange (constant velocity), 0..1 RGB
TAB_BLUE = (0x1F / 255, 0x77 / 255, 0xB4 / 255)
TAB_ORANGE = (0xFF / 255, 0x7F / 255, 0x0E / 255)
TAB_PURPLE = (0x94 / 255, 0x67 / 255, 0xBD / 255)
#: the NIS band: tab:green at alpha 0.18 on white
BAND_GREEN = tuple(0.82 + 0.18 * c for c in (0x2C / 255, 0xA0 / 255, 0x2C / 255))
WIDTH, HEIGHT = 1280, 2400


@pytest.fixture(scope="module")
def output(tmp_path_factory) -> Path:
    """A 10 s simulated flight (seed 0) replayed through the twin into ``out.mcap``."""
    from twin.cli import main

    folder = tmp_path_factory.mktemp("report")
    write_mcap(fly(default_mission(seed=0, duration_s=10.0), seed=0), folder / "f.mcap")
    out = folder / "out.mcap"
    assert main(["replay", str(folder / "f.mcap"), "-o", str(out), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def page(output: Path) -> Path:
    """The report of ``output``, written by the real command."""
    from twin.cli import main

    html = output.with_name("report.html")
    assert main(["report", str(output), "-o", str(html), "--quiet"]) == 0
    return html


def _png(data: bytes) -> np.ndarray:
    import matplotlib.image as mpimg

    return mpimg.imread(io.BytesIO(data), format="png")[..., :3]


def test_page_has_sections_and_embedded_figures(page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    for section in SECTIONS:
        assert f'<section id="{section}">' in text, section
    for fig in FIGURES:
        assert f'<figure id="fig-{fig}">' in text, fig
    images = IMG.findall(text)
    assert len(images) == len(FIGURES)
    for b64 in images:
        data = base64.b64decode(b64, validate=True)
        assert data.startswith(b"\x89PNG\r\n\x1a\n")
        assert _png(data).std() > 0.05  # a drawn figure, not an empty canvas
    # self-contained: no script, no external resource
    assert "<script" not in text.lower()
    assert not re.search(r'(src|href)="(?!data:)', text)
    for words in ("twin-resmlp", "chi-square", "Attitude", "LocalPositionNed", "cv vs truth"):
        assert words in text, words


def test_page_numbers_agree_with_the_output(output: Path, page: Path) -> None:
    from twin.adapters.export.flight import read_flight
    from twin.adapters.mcap.twin_output import position_rmse, read_twin_output
    from twin.evaluation.flight_report import error_curves, nis_stats

    back = read_twin_output(output)
    flight = read_flight(output)
    assert len(flight.est_t) == len(back.estimate_t_ns)
    assert len(flight.forecasts) == len(back.forecast_t0_ns)
    np.testing.assert_allclose(flight.est_x, back.estimate_x)
    horizons, splits = error_curves(flight)  # the summary's own
    tau, rmse = position_rmse(back.errors, "vs_truth")
    np.testing.assert_allclose(horizons, tau)
    np.testing.assert_allclose(splits["steady"]["twin_vs_truth"]["position"], rmse, rtol=1e-6)
    flight.summary = {}  # the same curves from the records alone
    _, computed = error_curves(flight)
    np.testing.assert_allclose(computed["steady"]["twin_vs_truth"]["position"], rmse, rtol=1e-9)
    stats = {s.measurement: s for s in nis_stats(flight)}
    assert {"Attitude", "LocalPositionNed"} <= stats.keys()
    for s in stats.values():
        assert s.band[0] < s.dof < s.band[1] and 0.5 < s.inside <= 1.0


def test_the_hold_baseline_is_twin_exports_hold_on_the_same_forecasts(output: Path, tmp_path):
    """The report's hold curves (the output does not record hold) are the RMS of what the
    ``twin export`` forecasts table says for the same forecasts: |hold - real| at each
    horizon, against the estimates, in each split; and they are drawn and tabled."""
    import pyarrow.parquet as pq

    from twin.adapters.export.flight import read_flight
    from twin.adapters.export.tables import export_tables
    from twin.evaluation.flight_report import error_curves, render_html

    flight = read_flight(output)
    horizons, splits = error_curves(flight)
    export_tables(output, tmp_path / "tables")
    table = pq.read_table(tmp_path / "tables" / "forecasts.parquet")
    col = {n: table.column(n).to_numpy(zero_copy_only=False) for n in table.column_names}
    steady_t0 = [
        e["t0_ns"]
        for e in flight.errors
        if not (e.get("setpoint_changed") or e.get("setpoint_stale"))
    ]
    xyz = ("x_m", "y_m", "z_m")
    hold = np.column_stack([col[f"hold_{c}"] for c in xyz]).astype(float)
    real = np.column_stack([col[f"real_{c}"] for c in xyz]).astype(float)
    err = np.linalg.norm(hold - real, axis=1)
    steady = np.isin(col["t0_ns"], steady_t0)
    for tau, ours in zip(horizons, splits["steady"]["hold_vs_estimate"]["position"], strict=True):
        at = err[steady & np.isclose(col["tau_s"], tau) & np.isfinite(err)]
        assert len(at) > 10
        assert ours == pytest.approx(float(np.sqrt(np.mean(at**2))), rel=1e-5)
    assert set(splits["steady"]["hold_vs_estimate"]) == {"position"}  # position only
    hold = np.asarray(splits["steady"]["hold_vs_truth"]["position"])
    cv = np.asarray(splits["steady"]["cv_vs_truth"]["position"])
    assert np.all(np.isfinite(hold)) and not np.allclose(hold, cv)
    text = render_html(flight)
    assert "hold vs truth" in text and "hold vs estimate" in text


@pytest.mark.parametrize("kind", ["missing", "corrupt", "not-twin", "truncated"])
def test_bad_input_is_one_line(kind: str, output: Path, tmp_path: Path, capsys) -> None:
    source = tmp_path / f"{kind}.mcap"
    if kind == "corrupt":
        source.write_bytes(b"not an mcap at all")
    elif kind == "not-twin":  # an input log: MCAP, but no twin channels
        write_mcap(fly(default_mission(seed=1, duration_s=2.0), seed=1), source)
    elif kind == "truncated":
        data = output.read_bytes()
        source.write_bytes(data[: len(data) // 2])
    html = tmp_path / "r.html"
    code, out, err = run_twin(["report", str(source), "-o", str(html)], capsys)
    assert code == 1, (out, err)
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("twin report: error: "), err
    assert not html.exists()


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def screenshot(html: Path, png: Path, width: int = WIDTH, height: int = HEIGHT) -> None:
    """``html`` rendered by headless chromium into ``png`` (device scale 1)."""
    browser = _chromium()
    if browser is None:
        pytest.skip(
            "no chromium on PATH (Debian: apt-get install -y chromium; .ci/run installs it "
            "when it runs as root): the rendered-page test needs a real browser"
        )
    args = [
        browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
        "--hide-scrollbars", "--force-device-scale-factor=1", "--no-first-run",
        f"--user-data-dir={png.parent / 'chromium-profile'}",
        f"--window-size={width},{height}", f"--screenshot={png}", html.resolve().as_uri(),
    ]  # fmt: skip
    done = subprocess.run(args, capture_output=True, text=True, timeout=180, check=False)
    assert done.returncode == 0 and png.is_file(), done.stderr[-2000:]


def _near(image: np.ndarray, colour: tuple[float, float, float], tol: float = 0.06) -> np.ndarray:
    return np.all(np.abs(image - np.asarray(colour)) < tol, axis=-1)


def locate(figure: np.ndarray, shot: np.ndarray, tol: float = 0.03) -> tuple[int, int] | None:
    """Where ``figure`` appears pixel for pixel (within ``tol``) in ``shot``, as its top-left
    (row, column); None if nowhere. Anchored on one of the figure's blue pixels: each blue pixel
    of the screenshot proposes an offset, a 17 x 17 patch around the anchor tests it, the whole
    figure confirms it."""
    h, w = figure.shape[:2]
    ys, xs = np.nonzero(_near(figure[8:-8, 8:-8], TAB_BLUE, 0.01))
    assert ys.size, "the figure has no blue pixel to anchor on"
    y, x = int(ys[ys.size // 2]) + 8, int(xs[ys.size // 2]) + 8
    patch = figure[y - 8 : y + 9, x - 8 : x + 9]
    for r, c in zip(*np.nonzero(_near(shot, TAB_BLUE)), strict=True):
        top, left = int(r) - y, int(c) - x
        if top < 0 or left < 0 or top + h > shot.shape[0] or left + w > shot.shape[1]:
            continue
        if np.abs(shot[r - 8 : r + 9, c - 8 : c + 9] - patch).max() > tol:
            continue
        if np.abs(shot[top : top + h, left : left + w] - figure).mean() < tol / 3:
            return top, left
    return None


def test_rendered_page_shows_the_figures(page: Path, tmp_path: Path) -> None:
    shot_png = tmp_path / "shot.png"
    screenshot(page, shot_png)
    shot = _png(shot_png.read_bytes())
    assert shot.shape[:2] == (HEIGHT, WIDTH)
    assert shot.std() > 0.08, "the rendered page is blank"
    header = shot[:140]
    assert (header.mean(axis=-1) < 0.3).sum() > 500, "no title text at the top of the page"
    assert not _near(header, TAB_BLUE).any(), "plot colours in the header"
    figures = [_png(base64.b64decode(b)) for b in IMG.findall(page.read_text(encoding="utf-8"))]
    # the trajectory and error figures lie inside the first 2400 px: each is drawn there at its
    # own size, pixel for pixel, one below the other, under the header
    places = [locate(fig, shot) for fig in figures[:2]]
    assert None not in places, places
    (top0, left0), (top1, _) = places  # type: ignore[misc]
    assert top0 > 140 and top0 + figures[0].shape[0] < top1
    # and show what they plot: estimates (blue) and forecasts (purple); twin and baseline
    traj = shot[top0 : top0 + figures[0].shape[0], left0 : left0 + figures[0].shape[1]]
    assert _near(traj, TAB_BLUE).sum() > 200 and _near(traj, TAB_PURPLE).sum() > 200
    err = shot[top1 : top1 + figures[1].shape[0]]
    assert _near(err, TAB_BLUE).sum() > 200 and _near(err, TAB_ORANGE).sum() > 200
    # the NIS figure starts below them: its band's green fills rows further down
    green = np.flatnonzero(_near(shot[top1 + figures[1].shape[0] :], BAND_GREEN, 0.03).sum(1) > 300)
    assert green.size > 50, "no NIS band on the rendered page"
