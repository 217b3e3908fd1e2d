"""Degenerate input that textures but maybe not as meant: a ``warning:`` line each on
stderr, the same lines in ``report.json``'s ``warnings``, exit 0."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ColonTextureLib.batch import Case, case_request
from ColonTextureLib.cli import main
from ColonTextureLib.synthetic import phantoms

SPACING = (2.0, 2.0, 2.0)  # coarse: each run takes a second or two


@pytest.fixture(scope="module")
def tube():
    return phantoms.tube_phantom(spacing=SPACING)


def _write(phantom, mask, path):
    import SimpleITK as sitk

    image = sitk.GetImageFromArray(mask.astype(np.uint8))  # (padded at the far end of x: the same origin)
    reference = phantom.geometry.to_sitk(np.zeros(phantom.geometry.shape, np.uint8))
    image.SetSpacing(reference.GetSpacing())
    image.SetOrigin(reference.GetOrigin())
    image.SetDirection(reference.GetDirection())
    sitk.WriteImage(image, str(path), True)
    return path


def _run(capsys, args, out) -> tuple[list[str], list[str]]:
    """Run ``colontexture run``; the warning lines it printed and the report's warnings."""
    assert main(["run", *map(str, args), "--out", str(out), "--quiet"]) == 0
    lines = capsys.readouterr().err.strip().splitlines()
    assert all(line.startswith("warning: ") for line in lines), lines
    report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    assert [line.removeprefix("warning: ") for line in lines] == [
        f"{w['message']} [{w['code']}]" for w in report["warnings"]
    ]
    return lines, [w["message"] for w in report["warnings"]]


def _ends(phantom) -> list[str]:
    return ["--rectum", *map(str, phantom.truth["rectum_lps"]), "--caecum", *map(str, phantom.truth["caecum_lps"])]


def test_a_clean_tube_gives_no_warning(tube, tmp_path, capsys):
    path = _write(tube, tube.mask, tmp_path / "tube.nrrd")
    assert _run(capsys, [path, "--mask", *_ends(tube)], tmp_path / "out") == ([], [])


def test_a_kept_part_holding_less_than_half_the_lumen_warns(tube, tmp_path, capsys):
    mask = np.pad(tube.mask.astype(np.uint8), ((0, 0), (0, 0), (0, 60)))  # room beside the tube (x)
    x = mask.shape[2]
    side = int(np.ceil((1.2 * tube.mask.sum()) ** (1 / 3)))  # a block larger than the tube, apart from it
    mask[2 : 2 + side, 2 : 2 + side, x - side - 2 : x - 2] = 1
    assert mask[:, :, x - side - 4 : x - side - 2].sum() == 0
    path = _write(tube, mask, tmp_path / "tube_and_block.nrrd")
    _, warnings = _run(capsys, [path, "--mask", *_ends(tube)], tmp_path / "out")
    assert len(warnings) == 1 and "separate parts" in warnings[0] and "% of the mask's" in warnings[0], warnings
    # a batch's summary carries the case's warnings too (one column; a list in summary.json)
    import csv

    from ColonTextureLib import batch
    from ColonTextureLib.report import Report

    record = {"id": "tube_and_block", "status": "done", **batch._quality(Report.read(tmp_path / "out"))}
    csv_path, json_path = batch.summarise([record], tmp_path)
    with open(csv_path, encoding="utf-8") as handle:
        assert next(csv.DictReader(handle))["warnings"] == warnings[0]
    assert json.loads(json_path.read_text(encoding="utf-8"))["cases"][0]["warnings"] == warnings


def test_several_label_values_warn_and_label_picks_one(tube, tmp_path, capsys):
    mask = np.pad(tube.mask.astype(np.uint8) * 2, ((0, 0), (0, 0), (0, 12)))
    mask[4:14, 4:14, -10:-2] = 5  # a small "organ" apart from the colon (label 2)
    path = _write(tube, mask, tmp_path / "labels.nrrd")
    _, warnings = _run(capsys, [path, "--mask", *_ends(tube)], tmp_path / "all")
    assert len(warnings) == 1 and "2 label values (2, 5)" in warnings[0] and "--label N" in warnings[0], warnings
    _, warnings = _run(capsys, [path, "--mask", "--label", "2", *_ends(tube)], tmp_path / "two")
    report = json.loads((tmp_path / "two" / "report.json").read_text(encoding="utf-8"))
    assert warnings == [] and report["request"]["label"] == 2
    # a label the mask lacks is refused, naming the labels it has; manifests give the label as CaseRequest does
    assert main(["run", str(path), "--mask", "--label", "3", "--out", str(tmp_path / "three"), "--quiet"]) == 2
    assert "(its nonzero values: 2, 5)" in capsys.readouterr().err
    case = Case(id="a", input=str(path), mode="mask", parameters={"label": 2})
    assert case_request(case).label == 2


def test_a_loop_run_open_warns(tmp_path, capsys):
    torus = phantoms.torus_phantom(spacing=SPACING)
    path = _write(torus, torus.mask, tmp_path / "torus.nrrd")
    _, warnings = _run(capsys, [path, "--mask"], tmp_path / "open")
    assert "closed loop" in warnings[0] and "--closed" in warnings[0], warnings
    # the map of a loop run open also folds where the cut was made: said too, never in place of the first
    assert all("closed loop" in w or "folds on" in w for w in warnings), warnings
    assert _run(capsys, [path, "--mask", "--closed"], tmp_path / "closed") == ([], [])


def test_endpoints_close_together_warn(tube, tmp_path, capsys):
    path = _write(tube, tube.mask, tmp_path / "tube.nrrd")
    rectum = np.asarray(tube.truth["rectum_lps"])
    near = [*map(str, rectum), "--caecum", *map(str, rectum + np.array([0.0, 0.0, 4.0]))]
    _, warnings = _run(capsys, [path, "--mask", "--rectum", *near], tmp_path / "out")
    assert "follows only part of the lumen" in warnings[0], warnings
    assert all("follows only part" in w or "folds on" in w for w in warnings), warnings


def test_the_real_colon_gives_no_warning(real_colon_result):
    assert real_colon_result.report.warnings == []


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, bool])
def test_a_cavity_inside_the_lumen_is_filled_and_counted(tube, dtype):
    # a label-valued or boolean mask (nonzero is the lumen, read in place for uint8 and bool) with a closed bubble of
    # background inside the lumen and a second, separate part: the report counts the voxels filled and
    # discarded, and the caller's mask is left as it was
    from scipy import ndimage

    from ColonTextureLib import pipeline

    mask = (tube.mask != 0) if dtype is bool else tube.mask.astype(dtype) * 3
    assert mask.dtype == dtype
    depth = ndimage.distance_transform_edt(tube.mask)
    z, y, x = np.unravel_index(int(np.argmax(depth)), mask.shape)  # the deepest voxel of the lumen
    assert depth[z, y, x] > 3
    bubble = (slice(z - 1, z + 2), slice(y - 1, y + 2), slice(x - 1, x + 2))
    assert mask[bubble].all()  # deep inside: the bubble is enclosed by lumen
    mask[bubble] = 0
    mask[1:3, 1:3, 1:3] = 1 if dtype is bool else 3  # a separate part in a corner
    before = mask.copy()
    ends = {"rectum": tube.truth["rectum_lps"], "caecum": tube.truth["caecum_lps"]}
    result = pipeline.texture_mask(mask, tube.geometry, **ends)
    components = result.report["components"]
    assert components["holes_filled_voxels"] == 27
    assert components["discarded_voxels"] == 8 and components["count"] == 2
    assert components["kept_voxels"] == int(np.count_nonzero(tube.mask)) - 27
    assert np.array_equal(mask, before)
    if dtype is bool:  # a lumen of one part (only counted, not labelled) with the same bubble: filled too
        mask[1:3, 1:3, 1:3] = 0
        components = pipeline.texture_mask(mask, tube.geometry, **ends).report["components"]
        assert components == {**components, "count": 1, "discarded_voxels": 0, "holes_filled_voxels": 27}
