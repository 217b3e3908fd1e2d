"""The command-line contract: files, arrays, physical space, exit codes and atomic output."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from ColonTextureLib.synthetic import phantoms

EXECUTABLE = Path(sys.executable).parent / "colontexture"


def colontexture(*args, check_ok=True) -> subprocess.CompletedProcess:
    result = subprocess.run([str(EXECUTABLE), *map(str, args)], capture_output=True, text=True, timeout=600)
    if check_ok and result.returncode != 0:
        raise AssertionError(f"exit {result.returncode}: {result.stderr}")
    return result


def assert_bad_input(result: subprocess.CompletedProcess, out: Path, fragment: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    assert fragment in lines[0], lines[0]
    assert not out.exists() or not any(out.iterdir())
    assert not list(out.parent.glob(f".{out.name}.partial-*"))


@pytest.fixture(scope="module")
def small_tube(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tube")
    path = folder / "tube.nrrd"
    colontexture("phantom", "tube", "--out", path, "--spacing", 1.2, 1.2, 1.2)
    return path, json.loads(path.with_suffix(".json").read_text())


@pytest.fixture(scope="module")
def tube_run(small_tube, tmp_path_factory):
    path, truth = small_tube
    out = tmp_path_factory.mktemp("run") / "out"
    result = colontexture(
        "run",
        path,
        "--mask",
        "--out",
        out,
        "--quiet",
        "--rectum",
        *truth["rectum_lps"],
        "--caecum",
        *truth["caecum_lps"],
    )
    assert result.stderr == ""
    return out, truth


def test_phantom_files(small_tube):
    path, truth = small_tube
    image = sitk.ReadImage(str(path))
    assert image.GetSpacing() == pytest.approx((1.2, 1.2, 1.2))
    assert sitk.GetArrayFromImage(image).max() == 1
    assert truth["kind"] == "tube" and len(truth["centreline_lps"]) > 100


def test_outputs_follow_the_contract(tube_run):
    import pyvista as pv  # an independent reader

    out, truth = tube_run
    assert sorted(p.name for p in out.iterdir()) == ["centreline.vtp", "colon.vtp", "report.json"]
    colon = pv.read(out / "colon.vtp")
    tcoords = colon.active_texture_coordinates
    assert colon.point_data.active_texture_coordinates_name == "TextureCoordinates"
    assert tcoords.shape == (colon.n_points, 2)
    assert np.all((tcoords[:, 0] >= 0) & (tcoords[:, 0] < 2)) and np.all((tcoords[:, 1] >= 0) & (tcoords[:, 1] <= 1))
    for name in ("U1", "U2", "Normals"):
        assert name in colon.point_data
    assert np.allclose(colon.point_data["U1"], np.where(tcoords[:, 0] < 1, tcoords[:, 0], 2 - tcoords[:, 0]), atol=1e-6)
    # V = 0 at the rectum end
    rectum = np.asarray(truth["rectum_lps"])
    nearest_rectum = np.argmin(np.linalg.norm(colon.points - rectum, axis=1))
    assert tcoords[nearest_rectum, 1] < 0.05
    centreline = pv.read(out / "centreline.vtp")
    for name in ("ArcLength", "V", "Heading", "Up"):
        assert name in centreline.point_data
    assert centreline.point_data["V"][0] == 0 and centreline.point_data["V"][-1] == pytest.approx(1)
    report = json.loads((out / "report.json").read_text())
    for key in ("input", "parameters", "timings_s", "counts", "centreline_length_mm", "endpoints", "quality"):
        assert key in report
    for key in ("lumen_voxels", "surface_voxels", "vertices", "triangles"):
        assert report["counts"][key] > 0
    assert report["counts"]["vertices"] == colon.n_points
    if sys.platform.startswith("linux"):  # each stage's peak resident memory, sampled from /proc
        assert list(report["peak_rss_mb"]) == [*report["timings_s"], "total"]
        assert all(10 < mb < 1e5 for mb in report["peak_rss_mb"].values())
        assert report["peak_rss_mb"]["total"] == max(report["peak_rss_mb"].values())
    assert len(report["input"]["sha256"]) == 64 and report["input"]["spacing"] == pytest.approx([1.2] * 3)
    for key in ("folded_triangles", "tears", "filled_by_nearest"):
        assert key in report["quality"]
    assert report["parameters"]["interpolation_cutoff_mm"] == 2.0


def test_surface_lies_in_the_input_physical_space(tube_run):
    import pyvista as pv
    from scipy.spatial import cKDTree

    out, truth = tube_run
    colon = pv.read(out / "colon.vtp")
    curve = np.asarray(truth["centreline_lps"])
    radius = np.asarray(truth["radius_mm"])
    distance, index = cKDTree(curve).query(colon.points)
    interior = (index > 0) & (index < len(curve) - 1)
    assert np.median(np.abs(distance[interior] - radius[index[interior]])) < 0.6  # on the analytic wall


def test_direction_cosines_are_honoured(tmp_path):
    """A phantom stored with direction diag(-1, -1, 1) (like the real CT) lands in the same LPS place."""
    tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5), direction=np.diag([-1.0, -1.0, 1.0]))
    path, _ = phantoms.write_phantom(tube, tmp_path / "flipped.nii.gz")
    assert sitk.ReadImage(str(path)).GetDirection() == pytest.approx((-1, 0, 0, 0, -1, 0, 0, 0, 1))
    out = tmp_path / "out"
    colontexture(
        "run",
        path,
        "--mask",
        "--out",
        out,
        "--quiet",
        "--rectum",
        *tube.truth["rectum_lps"],
        "--caecum",
        *tube.truth["caecum_lps"],
    )
    import pyvista as pv
    from scipy.spatial import cKDTree

    colon = pv.read(out / "colon.vtp")
    distance, index = cKDTree(np.asarray(tube.truth["centreline_lps"])).query(colon.points)
    radius = np.asarray(tube.truth["radius_mm"])[index]
    assert np.median(np.abs(distance - radius)) < 0.8


def test_rerun_replaces_outputs(tube_run, small_tube):
    out, _ = tube_run
    path, _ = small_tube
    before = (out / "report.json").stat().st_mtime_ns
    colontexture("run", path, "--mask", "--out", out, "--quiet", "--decimation", 0.5)
    report = json.loads((out / "report.json").read_text())
    assert report["parameters"]["decimation"] == 0.5 and (out / "report.json").stat().st_mtime_ns > before
    assert report["endpoints"]["rectum"]["source"].startswith("automatic")


# --- bad input ----------------------------------------------------------------------------------
def write_mask(path: Path, mask: np.ndarray, spacing=(1.0, 1.0, 1.0)) -> Path:
    image = sitk.GetImageFromArray(mask.astype(np.uint8))
    image.SetSpacing(spacing)
    sitk.WriteImage(image, str(path))
    return path


def test_unreadable_file(tmp_path):
    path = tmp_path / "broken.nrrd"
    path.write_bytes(b"NRRD0004\nthis is not an image\n")
    out = tmp_path / "out"
    assert_bad_input(colontexture("run", path, "--mask", "--out", out, check_ok=False), out, "cannot read")


def test_missing_file(tmp_path):
    out = tmp_path / "out"
    assert_bad_input(
        colontexture("run", tmp_path / "nope.nrrd", "--mask", "--out", out, check_ok=False), out, "does not exist"
    )


def test_empty_mask(tmp_path):
    path = write_mask(tmp_path / "empty.nrrd", np.zeros((20, 20, 20)))
    out = tmp_path / "out"
    assert_bad_input(colontexture("run", path, "--mask", "--out", out, check_ok=False), out, "empty")


def test_all_ones_mask(tmp_path):
    path = write_mask(tmp_path / "ones.nrrd", np.ones((20, 20, 20)))
    out = tmp_path / "out"
    assert_bad_input(colontexture("run", path, "--mask", "--out", out, check_ok=False), out, "everywhere")


def test_endpoint_far_outside(small_tube, tmp_path):
    path, truth = small_tube
    far = np.asarray(truth["rectum_lps"]) + np.array([0.0, 0.0, -80.0])  # 50+ mm below the narrow rectum end
    out = tmp_path / "out"
    result = colontexture(
        "run", path, "--mask", "--out", out, "--rectum", *far, "--caecum", *truth["caecum_lps"], check_ok=False
    )
    assert_bad_input(result, out, "rectum point")


def test_endpoint_just_outside_snaps(small_tube, tmp_path):
    path, truth = small_tube
    rectum = np.asarray(truth["rectum_lps"])
    outward = rectum - np.asarray(truth["centreline_lps"][40])
    near = rectum + 14.0 * outward / np.linalg.norm(outward)  # past the 10 mm radius cap, within 10 mm of it
    out = tmp_path / "out"
    colontexture("run", path, "--mask", "--out", out, "--quiet", "--rectum", *near, "--caecum", *truth["caecum_lps"])
    report = json.loads((out / "report.json").read_text())
    assert 0 < report["endpoints"]["rectum"]["snapped_mm"] <= 10


def test_endpoints_in_different_components(tmp_path):
    mask = np.zeros((30, 30, 80), np.uint8)
    mask[8:22, 8:22, 5:35] = 1
    mask[8:22, 8:22, 45:75] = 1
    path = write_mask(tmp_path / "two.nrrd", mask)
    out = tmp_path / "out"
    result = colontexture(
        "run", path, "--mask", "--out", out, "--rectum", 15, 15, 15, "--caecum", 60, 15, 15, check_ok=False
    )
    assert_bad_input(result, out, "different parts")
    assert "mm apart" in result.stderr


def test_ct_given_as_mask(tmp_path):
    ct = np.full((20, 20, 20), -1000, np.int16)
    ct[5:15, 5:15, 5:15] = 40
    image = sitk.GetImageFromArray(ct)
    path = tmp_path / "ct.nrrd"
    sitk.WriteImage(image, str(path))
    out = tmp_path / "out"
    assert_bad_input(colontexture("run", path, "--mask", "--out", out, check_ok=False), out, "looks like a CT")


def test_bad_arguments_are_one_error_line(tmp_path):
    result = colontexture("run", "x.nrrd", "--out", tmp_path / "o", "--decimation", "lots", check_ok=False)
    assert result.returncode == 2 and result.stderr.startswith("error:") and len(result.stderr.splitlines()) == 1
    result = colontexture("run", "x.nrrd", "--out", tmp_path / "o", "--decimation", "1.5", check_ok=False)
    assert_bad_input(result, tmp_path / "o", "decimation")
