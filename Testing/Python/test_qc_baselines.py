"""Baselines on the same mesh and centreline, and the visual QC report."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import points_of, tcoords_of

from ColonTextureLib.arrays import polydata_triangles
from ColonTextureLib.evaluation import baselines, quality

EXECUTABLE = Path(sys.executable).parent / "colontexture"


def test_closest_point_baseline_runs_on_the_same_inputs(tube_result):
    points = points_of(tube_result.surface)
    triangles = polydata_triangles(tube_result.surface)
    u, v = baselines.closest_point_tcoords(points, tube_result.centreline)
    assert np.all((u >= 0) & (u < 2)) and np.all((v >= 0) & (v <= 1))
    ours_u, ours_v = tcoords_of(tube_result.surface)
    body = (ours_v > 0.2) & (ours_v < 0.8)
    # on a gently curved tube both agree in the body (within a few mm along, a few degrees round)
    assert np.median(np.abs(v[body] - ours_v[body])) * tube_result.centreline.length < 3.0
    assert np.median(np.abs(quality.circular_difference(u[body], ours_u[body], 2.0))) * 180 < 5.0
    q = quality.parameterisation_quality(points, triangles, u, v, tube_result.centreline)
    assert q["stretch_l2_mesh"] > tube_result.report["quality"]["stretch_l2_mesh"]  # the caps collapse


def test_harmonic_baseline_on_the_tube(tube_result):
    points = points_of(tube_result.surface)
    triangles = polydata_triangles(tube_result.surface)
    result = baselines.harmonic_tcoords(points, triangles, tube_result.centreline)
    v = result.v[result.keep]
    assert 0 < v.min() < 0.1 and 0.9 < v.max() < 1
    q = quality.parameterisation_quality(
        points, result.triangles, np.nan_to_num(result.u), np.nan_to_num(result.v), tube_result.centreline
    )
    assert q["folded_triangles"] == 0  # a harmonic map to a cylinder does not fold


def test_harmonic_baseline_says_why_not(torus_result):
    points = points_of(torus_result.surface)
    with pytest.raises(baselines.NotApplicableError, match="closed loop"):
        baselines.harmonic_tcoords(points, polydata_triangles(torus_result.surface), torus_result.centreline)


def test_harmonic_baseline_rejects_a_handle():
    """Two tubes joined by a bridge: cutting the ends leaves a surface with a handle (kept: the handle
    repair would fill or cut it)."""
    from ColonTextureLib import pipeline
    from ColonTextureLib.geometry import ImageGeometry
    from ColonTextureLib.parameters import Parameters

    mask = np.zeros((40, 60, 110), np.uint8)
    z, y, x = np.ogrid[:40, :60, :110]
    ring = ((y - 30) ** 2 + (z - 20) ** 2 < 100) & (x > 5) & (x < 105)  # a straight tube ...
    mask[ring] = 1
    mask[((y - 30) ** 2 + (z - 20) ** 2 < 300) & ((y - 30) ** 2 + (z - 20) ** 2 > 160) & (x > 30) & (x < 80)] = 1
    mask[(np.abs(z - 20) < 3) & (np.abs(y - 30) < 17) & (((x > 30) & (x < 36)) | ((x > 74) & (x < 80)))] = 1
    result = pipeline.texture_mask(mask, ImageGeometry(mask.shape), rectum=(10, 30, 20), caecum=(100, 30, 20),
                                   parameters=Parameters(keep_handles=True))  # fmt: skip
    points = points_of(result.surface)
    with pytest.raises(baselines.NotApplicableError, match="Euler characteristic"):
        baselines.harmonic_tcoords(points, polydata_triangles(result.surface), result.centreline)


@pytest.fixture(scope="module")
def qc_case(tmp_path_factory) -> Path:
    """A run folder with ``report.html``, from the tube phantom at 1.2 mm."""
    from ColonTextureLib.synthetic import phantoms

    folder = tmp_path_factory.mktemp("qc")
    mask_path, _ = phantoms.write_phantom(phantoms.tube_phantom(spacing=(1.2, 1.2, 1.2)), folder / "t.nrrd")
    out = folder / "case"
    subprocess.run(
        [str(EXECUTABLE), "run", str(mask_path), "--mask", "--out", str(out), "--quiet", "--report-html"], check=True
    )
    return out


def test_qc_report(qc_case):
    from ColonTextureLib.outputs.textures import read_png

    out = qc_case
    page = (out / "report.html").read_text()
    references = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert references, "the report shows figures"
    for name in references:
        assert "/" not in name and ":" not in name, f"{name} is not a file beside the report"
        image = read_png(out / name)
        assert image.size > 0 and image.std() > 5, f"{name} is blank"
    assert "Fit for the simulator" in page or "Check before use" in page
    assert "genus (before → after repair)</td><td>0.0 → 0.0" in page  # the repairs are shown
    # the standalone command regenerates it from the run folder alone
    (out / "report.html").unlink()
    subprocess.run([str(EXECUTABLE), "report", str(out)], check=True, capture_output=True)
    assert (out / "report.html").is_file()


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium on this machine (.ci/run installs Debian's chromium)")
def test_qc_report_in_a_real_browser(qc_case):
    """Chromium opens the report from disk: every figure decodes, nothing is fetched from elsewhere."""
    playwright = pytest.importorskip("playwright.sync_api", reason="playwright is in the test extra")
    page_url = (qc_case / "report.html").as_uri()
    requested, failed, errors = [], [], []
    with playwright.sync_playwright() as driver:
        browser = driver.chromium.launch(
            executable_path=CHROMIUM,
            args=["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update"],
        )
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("request", lambda request: requested.append(request.url))
            page.on("requestfailed", lambda request: failed.append(request.url))
            page.on("pageerror", lambda error: errors.append(str(error)))
            page.goto(page_url, wait_until="load")
            images = page.eval_on_selector_all(
                "img", "els => els.map(e => [e.getAttribute('src'), e.complete, e.naturalWidth, e.naturalHeight])"
            )
            text = page.inner_text("body")
            width = page.evaluate("document.documentElement.scrollWidth")
            screenshot = page.screenshot(full_page=True)
        finally:
            browser.close()
    assert not errors and not failed, (errors, failed)
    assert all(url.startswith("file://") for url in requested), requested
    assert len(images) >= 5, images
    for src, complete, natural_width, natural_height in images:
        assert complete and natural_width > 50 and natural_height > 50, f"{src} did not decode in the browser"
    assert "Fit for the simulator" in text or "Check before use" in text
    assert "folded" in text.lower()
    assert width <= 1280 + 1, "the report fits the window without sideways scrolling"
    assert len(screenshot) > 10_000


def test_qc_page_names_the_case_and_shows_the_meshs_numbers(qc_case):
    """The page run --report-html writes names the run folder (not its staging folder), shows the
    mesh's own MeanRadiusMM and the stretch rounded."""
    from ColonTextureLib.fielddata import MEAN_RADIUS_MM, field_value
    from ColonTextureLib.io import read_polydata

    page = (qc_case / "report.html").read_text()
    assert "<title>ColonTexture QC: case</title>" in page and "staging" not in page
    radius = field_value(read_polydata(qc_case / "colon.vtp"), MEAN_RADIUS_MM)
    assert f"MeanRadiusMM)</td><td>{round(radius, 3)}</td>" in page
    stretch = re.search(r"stretch L2 \(mesh, 1 = ideal\)</td><td>([^<]+)</td>", page).group(1)
    assert len(stretch.split(".")[-1]) <= 3, stretch


def test_qc_histograms_count_what_they_do_not_show_and_the_colour_bar_reads_plainly():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import colors, pyplot

    from ColonTextureLib.evaluation import qc

    figure, axis = pyplot.subplots()
    values = np.concatenate([np.linspace(0.5, 1.5, 1000), np.full(300, 9.0)])  # 300 far over the range
    outside = qc._histogram(axis, values, (0.0, 4.0), "#3b75af", "L2")
    heights = [patch.get_height() for patch in axis.patches]
    assert outside == 300 and sum(heights) == 1000 and heights[-1] == 0  # no overflow pile in the last bin
    assert any("300 outside" in text.get_text() for text in axis.texts)
    mappable = pyplot.cm.ScalarMappable(norm=colors.LogNorm(vmin=1.0, vmax=4.0))
    bar = figure.colorbar(mappable, ax=axis)
    qc._plain_ticks(bar, qc.CHART_K_TICKS)
    figure.canvas.draw()
    labels = [label.get_text() for label in bar.ax.get_yticklabels()]
    assert labels == ["1", "1.5", "2", "3", "4"], labels
    pyplot.close(figure)
