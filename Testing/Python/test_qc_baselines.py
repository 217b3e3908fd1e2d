"""Baselines on the same mesh and centreline, and the visual QC report."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import points_of, tcoords_of

from ColonTextureLib import baselines, quality
from ColonTextureLib.surface import polydata_triangles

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
    """Two tubes joined by a bridge: cutting the ends leaves a surface with a handle."""
    from ColonTextureLib import pipeline
    from ColonTextureLib.geometry import ImageGeometry

    mask = np.zeros((40, 60, 110), np.uint8)
    z, y, x = np.ogrid[:40, :60, :110]
    ring = ((y - 30) ** 2 + (z - 20) ** 2 < 100) & (x > 5) & (x < 105)  # a straight tube ...
    mask[ring] = 1
    mask[((y - 30) ** 2 + (z - 20) ** 2 < 300) & ((y - 30) ** 2 + (z - 20) ** 2 > 160) & (x > 30) & (x < 80)] = 1
    mask[(np.abs(z - 20) < 3) & (np.abs(y - 30) < 17) & (((x > 30) & (x < 36)) | ((x > 74) & (x < 80)))] = 1
    result = pipeline.texture_mask(mask, ImageGeometry(mask.shape), rectum=(10, 30, 20), caecum=(100, 30, 20))
    points = points_of(result.surface)
    with pytest.raises(baselines.NotApplicableError, match="Euler characteristic"):
        baselines.harmonic_tcoords(points, polydata_triangles(result.surface), result.centreline)


def test_qc_report(tmp_path, tube_phantom):
    from ColonTextureLib import phantoms
    from ColonTextureLib.textures import read_png

    mask_path, _ = phantoms.write_phantom(phantoms.tube_phantom(spacing=(1.2, 1.2, 1.2)), tmp_path / "t.nrrd")
    out = tmp_path / "case"
    subprocess.run(
        [str(EXECUTABLE), "run", str(mask_path), "--mask", "--out", str(out), "--quiet", "--report-html"], check=True
    )
    page = (out / "report.html").read_text()
    references = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert references, "the report shows figures"
    for name in references:
        assert "/" not in name and ":" not in name, f"{name} is not a file beside the report"
        image = read_png(out / name)
        assert image.size > 0 and image.std() > 5, f"{name} is blank"
    assert "Fit for the simulator" in page or "Check before use" in page
    # the standalone command regenerates it from the run folder alone
    (out / "report.html").unlink()
    subprocess.run([str(EXECUTABLE), "report", str(out)], check=True, capture_output=True)
    assert (out / "report.html").is_file()
