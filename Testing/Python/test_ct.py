"""The CT front end: segmentation accuracy on the synthetic scan, real files, bad input."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import shutil
import struct
import subprocess
import sys
import termios
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from conftest import REAL_CT

from ColonTextureLib.geometry import ImageGeometry
from ColonTextureLib.stages import segmentation
from ColonTextureLib.synthetic import ct_phantom

EXECUTABLE = Path(sys.executable).parent / "colontexture"
SMALL = {"size": (256, 256, 225), "spacing": (1.4, 1.4, 2.0)}  # the default field of view, coarser


def colontexture(*args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([str(EXECUTABLE), *map(str, args)], capture_output=True, text=True, timeout=900, **kwargs)


def scores(mask: np.ndarray, truth: dict) -> dict:
    lumen, fluid = truth["lumen_mask"] > 0, truth["fluid_mask"] > 0
    m = mask > 0
    hit = np.count_nonzero(m & lumen)
    return {
        "dice": 2 * hit / (m.sum() + lumen.sum()),
        "precision": hit / m.sum(),
        "recall": hit / lumen.sum(),
        "fluid_recall": np.count_nonzero(m & fluid) / fluid.sum(),
    }


@pytest.fixture(scope="module")
def supine():
    return ct_phantom.abdomen_phantom(**SMALL, position="supine", seed=1)


@pytest.fixture(scope="module")
def prone():
    return ct_phantom.abdomen_phantom(**SMALL, position="prone", seed=2)


def check(result: segmentation.SegmentationResult, phantom) -> dict:
    s = scores(result.mask, phantom.truth)
    print({k: round(v, 4) for k, v in s.items()})
    assert s["dice"] >= 0.95
    assert s["fluid_recall"] >= 0.95
    assert s["precision"] >= 0.97  # no bone, lung or outside air
    return s


def test_supine_segmentation(supine):
    check(segmentation.segment_colon(supine.mask, supine.geometry, position="supine"), supine)


def test_prone_segmentation(prone):
    check(segmentation.segment_colon(prone.mask, prone.geometry, position="prone"), prone)


def test_gravity_comes_from_the_position(prone):
    """Told the wrong position, the vertical filter looks the wrong way and loses the fluid pools."""
    wrong = scores(segmentation.segment_colon(prone.mask, prone.geometry, position="supine").mask, prone.truth)
    assert wrong["fluid_recall"] < 0.95


def test_gravity_comes_from_the_direction_cosines(supine):
    """The same scan stored with direction diag(-1, -1, 1) (array y runs anterior) segments the same."""
    flipped = np.ascontiguousarray(supine.mask[:, ::-1, ::-1])
    g = supine.geometry
    origin = g.zyx_to_lps([[0, g.shape[1] - 1, g.shape[2] - 1]])[0]
    geometry = ImageGeometry(g.shape, g.spacing, tuple(origin), (-1, 0, 0, 0, -1, 0, 0, 0, 1))
    result = segmentation.segment_colon(flipped, geometry, position="supine")
    truth = {key: np.ascontiguousarray(supine.truth[key][:, ::-1, ::-1]) for key in ("lumen_mask", "fluid_mask")}
    assert scores(result.mask, truth)["fluid_recall"] >= 0.95
    assert result.report["gravity_array_axis"] == "y" and result.report["gravity_axis_cosine"] == 1.0


def test_points_select_the_colon(supine):
    result = segmentation.segment_colon(
        supine.mask, supine.geometry, rectum=supine.truth["rectum_lps"], caecum=supine.truth["caecum_lps"]
    )
    check(result, supine)


def test_collapsed_segment_is_bridged():
    phantom = ct_phantom.abdomen_phantom(**SMALL, seed=4, collapse=(600.0, 20.0))
    result = segmentation.segment_colon(
        phantom.mask, phantom.geometry, rectum=phantom.truth["rectum_lps"], caecum=phantom.truth["caecum_lps"]
    )
    assert len(result.report["bridges"]) == 1
    assert 10 < result.report["bridges"][0]["length_mm"] < 30
    from scipy import ndimage

    assert ndimage.label(result.mask)[1] == 1  # one lumen from rectum to caecum


@pytest.fixture(scope="module")
def ct_files(tmp_path_factory, supine):
    folder = tmp_path_factory.mktemp("ct")
    ct = folder / "ct.nrrd"
    sitk.WriteImage(supine.geometry.to_sitk(supine.mask), str(ct), True)
    mask = folder / "truth.nrrd"
    sitk.WriteImage(supine.geometry.to_sitk(supine.truth["lumen_mask"]), str(mask), True)
    return folder, ct, mask


def test_full_ct_pipeline_writes_outputs(ct_files, supine):
    folder, ct, _ = ct_files
    out = folder / "out"
    result = colontexture(
        "run",
        ct,
        "--out",
        out,
        "--quiet",
        "--rectum",
        *supine.truth["rectum_lps"],
        "--caecum",
        *supine.truth["caecum_lps"],
    )
    assert result.returncode == 0, result.stderr
    assert {"colon.vtp", "centreline.vtp", "report.json", "segmentation.nrrd"} <= {p.name for p in out.iterdir()}
    segmented = sitk.ReadImage(str(out / "segmentation.nrrd"))
    source = sitk.ReadImage(str(ct))
    assert segmented.GetSize() == source.GetSize() and segmented.GetPixelID() == sitk.sitkUInt8
    assert segmented.GetOrigin() == pytest.approx(source.GetOrigin()) and segmented.GetSpacing() == source.GetSpacing()
    report = json.loads((out / "report.json").read_text())
    assert report["input"]["mode"] == "ct"
    assert report["segmentation"]["position"] == "supine"
    assert report["segmentation"]["parameters"]["air_threshold_hu"] == -800
    assert "segment" in report["timings_s"]
    import pyvista as pv

    colon = pv.read(out / "colon.vtp")
    assert colon.n_points > 1000 and colon.point_data.active_texture_coordinates_name == "TextureCoordinates"


def test_the_qc_page_shows_the_tagged_fluid(ct_files, supine):
    """A clinician checks the fluid on the QC page: a CT slice through each pool report.json lists,
    with the colon found outlined and the fluid kept tinted, and a table of the decisions."""
    from PIL import Image

    folder, _, _ = ct_files
    out = folder / "out"  # written by test_full_ct_pipeline_writes_outputs
    if not (out / "report.json").is_file():
        pytest.skip("needs the CT run of test_full_ct_pipeline_writes_outputs")
    result = colontexture("report", out)
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    pools = report["segmentation"]["pools"]
    assert pools and all(pool["joined"] for pool in pools)  # the phantom's pools all lie in the colon
    page = (out / "report.html").read_text(encoding="utf-8")
    assert "<h2>Tagged fluid</h2>" in page and "qc_fluid.png" in page
    assert page.count("<td>kept</td>") == len(pools)
    assert "qc_fluid.png" in report["outputs"]
    figure = np.asarray(Image.open(out / "qc_fluid.png").convert("RGB")).astype(int)
    r, g, b = figure[..., 0], figure[..., 1], figure[..., 2]
    cyan = (b > 150) & (g > 120) & (r < 120)  # fluid kept, tinted over the white tagging
    green = (g > 150) & (r < 120) & (b < 140)  # the colon's outline
    assert cyan.sum() > 500 and green.sum() > 200


def test_progress_is_shown_on_a_terminal_and_silenced_by_quiet(ct_files, tmp_path):
    _, _, mask = ct_files
    main, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 100, 0, 0))  # a 100-column terminal
    process = subprocess.Popen(
        [str(EXECUTABLE), "run", str(mask), "--mask", "--out", str(tmp_path / "o")],
        stdout=follower,
        stderr=follower,
        close_fds=True,
    )
    os.close(follower)
    output = b""
    while True:
        try:
            chunk = os.read(main, 4096)
        except OSError:
            break
        if not chunk:
            break
        output += chunk
    process.wait(timeout=600)
    os.close(main)
    text = output.decode(errors="replace")
    assert process.returncode == 0
    for stage in ("prepare", "surface", "centreline", "laplace", "quality"):
        assert stage in text
    from ColonTextureLib.pipeline import STAGES

    assert f"[{len(STAGES)}/{len(STAGES)}]" in text and "00:0" in text  # stage counter and elapsed time
    quiet = colontexture("run", mask, "--mask", "--out", tmp_path / "q", "--quiet")
    assert quiet.returncode == 0  # (--quiet: no progress and no summary; a run's warnings still print)
    assert all(line.startswith("warning: ") for line in quiet.stderr.splitlines()), quiet.stderr


# --- real clinical files -----------------------------------------------------------------------
@pytest.mark.real_data
def test_real_ct_runs_through_the_ct_path(tmp_path):
    if not (REAL_CT / "ct.nii.gz").is_file():
        pytest.skip(f"real CT not found at {REAL_CT} (needs ../shared beside the repository)")
    out = tmp_path / "out"
    result = colontexture("run", REAL_CT / "ct.nii.gz", "--out", out, "--quiet")
    assert result.returncode == 0, result.stderr
    segmented = sitk.ReadImage(str(out / "segmentation.nrrd"))
    source = sitk.ReadImage(str(REAL_CT / "ct.nii.gz"))
    assert segmented.GetDirection() == pytest.approx((-1, 0, 0, 0, -1, 0, 0, 0, 1))
    assert segmented.GetOrigin() == pytest.approx(source.GetOrigin())
    ours = sitk.GetArrayFromImage(segmented) > 0
    reference = sitk.GetArrayFromImage(sitk.ReadImage(str(REAL_CT / "colon_mask_predicted.nii.gz"))) > 0
    inside = np.count_nonzero(ours & reference) / max(np.count_nonzero(ours), 1)
    print(f"\nreal CT: {ours.sum()} lumen voxels found, {100 * inside:.0f} % inside TotalSegmentator's colon")
    assert inside > 0.8  # bowel gas, not bone or vessels


@pytest.mark.real_data
def test_dicom_series_geometry():
    folder = REAL_CT / "dicom"
    if not folder.is_dir():
        pytest.skip(f"DICOM series not found at {folder}")
    from ColonTextureLib.io import read_image

    ours = read_image(folder)
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(folder)))
    expected = reader.Execute()
    assert ours.GetSize() == expected.GetSize() == (512, 512, 20)
    assert ours.GetOrigin() == pytest.approx(expected.GetOrigin())
    assert ours.GetSpacing() == pytest.approx(expected.GetSpacing())
    assert ours.GetDirection() == pytest.approx(expected.GetDirection())
    assert ours.GetMetaData("0018|5100") == "HFS"


# --- bad input ---------------------------------------------------------------------------------
def assert_error(result: subprocess.CompletedProcess, out: Path, fragment: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    assert fragment in lines[0], lines[0]
    assert not out.exists()


def test_binary_mask_without_mask_flag(ct_files):
    folder, _, mask = ct_files
    assert_error(colontexture("run", mask, "--out", folder / "bad1"), folder / "bad1", "--mask")


def test_2d_image(tmp_path):
    path = tmp_path / "slice.nrrd"
    sitk.WriteImage(sitk.Image(64, 64, sitk.sitkInt16), str(path))
    assert_error(colontexture("run", path, "--out", tmp_path / "o"), tmp_path / "o", "2D")


def test_nan_voxels(tmp_path):
    array = np.full((20, 30, 30), -1000.0, np.float32)
    array[5, 5, 5] = np.nan
    path = tmp_path / "nan.nrrd"
    sitk.WriteImage(sitk.GetImageFromArray(array), str(path))
    assert_error(colontexture("run", path, "--out", tmp_path / "o"), tmp_path / "o", "NaN")


def test_volume_too_large_for_memory(tmp_path):
    header = tmp_path / "huge.nhdr"
    header.write_text(
        "NRRD0004\ntype: short\ndimension: 3\nsizes: 5000 5000 5000\nspacings: 0.5 0.5 0.5\n"
        "encoding: raw\nendian: little\ndata file: huge.raw\n"
    )
    (tmp_path / "huge.raw").write_bytes(b"")  # the header alone says how big it is; nothing is read
    result = colontexture("run", header, "--out", tmp_path / "o")
    assert_error(result, tmp_path / "o", "--roi")
    # --roi does not stop the whole file being read: it says so instead of suggesting itself
    result = colontexture("run", header, "--out", tmp_path / "o", "--roi", "0", "0", "0", "10", "10", "10")
    assert_error(result, tmp_path / "o", "--roi cannot help")


def test_points_outside_the_body(ct_files):
    folder, ct, _ = ct_files
    result = colontexture("run", ct, "--out", folder / "bad2", "--rectum", 0, -170, 0)  # in front of the belly
    assert_error(result, folder / "bad2", "outside the body")


@pytest.fixture
def dicom_copy(tmp_path) -> Path:
    """A writable copy of the real DICOM series, to break."""
    folder = REAL_CT / "dicom"
    if not folder.is_dir():
        pytest.skip(f"DICOM series not found at {folder}")
    copy = tmp_path / "series"
    shutil.copytree(folder, copy)
    return copy


@pytest.mark.real_data
def test_dicom_with_a_missing_slice(dicom_copy, tmp_path):
    files = sorted(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(dicom_copy)))
    Path(files[len(files) // 2]).unlink()
    assert_error(colontexture("run", dicom_copy, "--out", tmp_path / "o"), tmp_path / "o", "missing slices")


@pytest.mark.real_data
def test_dicom_with_mixed_series(dicom_copy, tmp_path):
    # a second series over the same slices in the same folder (these anonymised files share an empty
    # series UID, so the series only differ by file): the slice positions repeat
    for name in sorted((REAL_CT / "dicom").iterdir()):
        shutil.copyfile(name, dicom_copy / f"second_{name.name}")
    assert_error(colontexture("run", dicom_copy, "--out", tmp_path / "o"), tmp_path / "o", "series")


def _fluid_regions_by_passes(low, core, growth):
    """The definition of the fluid regions' growth, by whole-grid passes: every round, each free voxel
    (low, unlabelled) takes the largest label among its face neighbours."""
    from scipy import ndimage

    labels, _ = ndimage.label(core & low)
    padded = np.pad(labels, 1)
    for _ in range(growth):
        centre = tuple(slice(1, -1) for _ in range(3))
        grown = np.zeros_like(labels)
        for axis in range(3):
            for side in (-1, 1):
                moved = list(centre)
                moved[axis] = slice(1 + side, padded.shape[axis] - 1 + side)
                grown = np.maximum(grown, padded[tuple(moved)])
        taken = low & (labels == 0) & (grown > 0)
        labels[taken] = grown[taken]
        padded = np.pad(labels, 1)
    return labels


def _sandwiched_by_brute_force(first, second, reach):
    out = np.zeros(first.shape, dtype=bool)
    for p in np.ndindex(*first.shape):
        for direction in (d for d in np.ndindex(3, 3, 3) if d > (1, 1, 1)):
            step = np.asarray(direction) - 1

            def any_of(mask, sign, p=p, step=step):
                for k in range(1, reach + 1):
                    q = np.asarray(p) + sign * k * step
                    if np.all(q >= 0) and np.all(q < first.shape) and mask[tuple(q)]:
                        return True
                return False

            if (any_of(first, 1) and any_of(second, -1)) or (any_of(second, 1) and any_of(first, -1)):
                out[p] = True
    return out


def test_fluid_regions_grow_by_their_definition():
    rng = np.random.default_rng(4)
    low = rng.random((23, 17, 19)) < 0.55
    core = rng.random(low.shape) < 0.04
    got = segmentation._fluid_regions(low, core)
    want = _fluid_regions_by_passes(low, core, segmentation.FLUID_GROWTH_VOXELS)
    assert got.max() > 3 and np.count_nonzero(got) > np.count_nonzero(core & low) * 2  # it grew, near the edges too
    assert np.array_equal(got, want)


def test_sandwiched_voxels_by_their_definition():
    rng = np.random.default_rng(5)
    first = rng.random((9, 8, 10)) < 0.08
    second = rng.random(first.shape) < 0.08
    where = np.nonzero(rng.random(first.shape) < 0.5)
    for reach in (1, 2):
        want = _sandwiched_by_brute_force(first, second, reach)[where]
        got = segmentation._sandwiched_at(where, first, second, reach)
        assert 0 < np.count_nonzero(want) < want.size
        assert np.array_equal(got, want)


def _vertical_filter_by_scans(air, fluid, axis, sign, gap):
    """The layer's definition: along each column against gravity, the last air at or above and the next
    fluid at or below, both within ``gap`` and at most ``gap + 1`` apart."""
    a, f = np.moveaxis(air, axis, 0), np.moveaxis(fluid, axis, 0)
    if sign < 0:
        a, f = a[::-1], f[::-1]
    layer = np.zeros(a.shape, dtype=bool)
    for column in np.ndindex(*a.shape[1:]):
        last_air = None
        for i in range(a.shape[0]):
            if a[(i, *column)]:
                last_air = i
            below = [k for k in range(i, a.shape[0]) if f[(k, *column)]]
            if last_air is None or not below or a[(i, *column)] or f[(i, *column)]:
                continue
            layer[(i, *column)] = i - last_air <= gap and below[0] - i <= gap and below[0] - last_air <= gap + 1
    if sign < 0:
        layer = layer[::-1]
    return np.moveaxis(layer, 0, axis)


@pytest.mark.parametrize(("axis", "sign"), [(0, 1), (1, -1), (2, 1)])
def test_vertical_filter_by_its_definition(axis, sign):
    rng = np.random.default_rng(6 + axis)
    air = rng.random((14, 12, 13)) < 0.15
    fluid = ~air & (rng.random(air.shape) < 0.15)
    for gap in (1, 3, 20):
        want = _vertical_filter_by_scans(air, fluid, axis, sign, gap)
        assert want.any()
        assert np.array_equal(segmentation.vertical_filter(air, fluid, axis, sign, gap), want)
