"""Values from outside, second round: points, markers, CSV queries and damaged run folders are refused
where they are read, each with one ``error:`` line naming what is wrong and exit 2."""

from __future__ import annotations

import csv
import io
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import SimpleITK as sitk
import vtk
from vtk.util import numpy_support

from ColonTextureLib.batch import read_cases
from ColonTextureLib.cli import main
from ColonTextureLib.errors import InputError
from ColonTextureLib.files import input_sha256
from ColonTextureLib.runfolder import record_outputs
from ColonTextureLib.synthetic import phantoms
from ColonTextureLib.targets import Output, check_outputs, written_by_this_tool


@pytest.fixture(scope="module")
def tube_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("values")
    mask, _ = phantoms.write_phantom(phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5)), folder / "tube.nrrd")
    assert main(["run", str(mask), "--mask", "--out", str(folder / "out"), "--quiet"]) == 0
    return folder / "out"


def _error(capsys, argv: list[str]) -> str:
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), lines
    return lines[0]


@pytest.mark.parametrize(
    ("point", "fragment"),
    [
        (["1e200", "0", "0"], "1e+200 mm outside the colon's bounding box"),
        (["0", "-3000", "0"], "mm outside the colon's bounding box"),
        (["0", "nan", "0"], "finite numbers"),
        (["1" * 400, "0", "0"], "finite numbers"),  # (read as a float: infinite)
    ],
)
def test_locate_refuses_points_far_from_the_colon(tube_run, capsys, point, fragment):
    assert fragment in _error(capsys, ["locate", str(tube_run), "--lps", *point])


def test_negative_numbers_with_exponents_are_numbers(tube_run, capsys):
    assert main(["locate", str(tube_run), "--lps", "-1e1", "0", "1.5E1"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["distance_mm"] >= 0


@pytest.mark.parametrize(
    ("marker", "fragment"),
    [
        ({"name": "far", "lps": [1e200, 0, 0]}, "marker 'far' lies 1e+200 mm outside"),
        ({"name": "huge", "lps": [int("9" * 400), 0, 0]}, "marker 'huge': 'lps' must hold finite numbers"),
    ],
)
def test_markers_far_away_or_too_large_are_refused(tube_run, tmp_path, capsys, marker, fragment):
    markers = tmp_path / "m.json"
    markers.write_text(json.dumps({"markers": [marker]}))
    for argv in (["export", str(tube_run), "--glb", str(tmp_path / "c.glb"), "--markers", str(markers)],
                 ["unfold", str(tube_run), "--png", str(tmp_path / "u.png"), "--markers", str(markers)]):  # fmt: skip
        assert fragment in _error(capsys, argv)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]


def test_csv_queries_keep_quoted_cells_whole(tube_run, tmp_path, capsys):
    queries = tmp_path / "q.csv"
    queries.write_text('name,u,v\n"two\nlines, and a comma",0.5,0.5\nplain,1.5,0.25\n')
    assert main(["locate", str(tube_run), "--csv", str(queries)]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out, newline="")))
    assert [row["name"] for row in rows] == ["two\nlines, and a comma", "plain"]


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ('name,u,v\n"a\nb",0.5,0.5\nc,abc,0.5\n', "line 4, column 'u': expected a number, got 'abc'"),
        ("u,v\n0.5,0.5\n0.5,2\n", "line 3: V must be between 0 and 1"),
        ("x,y,z\n0,0,0\n0,1e200,0\n", "line 3 lies 1e+200 mm outside"),
        ("x,y,z\n0,0\n", "line 2, column 'z': expected a number, got ''"),
    ],
)
def test_csv_errors_name_their_line_and_column(tube_run, tmp_path, capsys, text, fragment):
    queries = tmp_path / "q.csv"
    queries.write_text(text)
    line = _error(capsys, ["locate", str(tube_run), "--csv", str(queries)])
    assert fragment in line and "--uv" not in line


def test_a_colon_vtp_with_non_finite_points_is_a_damaged_run_folder(tube_run, tmp_path, capsys):
    damaged = tmp_path / "damaged"
    shutil.copytree(tube_run, damaged)
    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(damaged / "colon.vtp"))
    reader.Update()
    surface = reader.GetOutput()
    numpy_support.vtk_to_numpy(surface.GetPoints().GetData())[3] = np.nan
    writer = vtk.vtkXMLPolyDataWriter()
    writer.SetFileName(str(damaged / "colon.vtp"))
    writer.SetInputData(surface)
    writer.Write()
    report = json.loads((damaged / "report.json").read_text())  # (checksum made to agree: only the points are wrong)
    report["outputs"]["colon.vtp"].update(sha256=input_sha256(damaged / "colon.vtp"),
                                          bytes=(damaged / "colon.vtp").stat().st_size)  # fmt: skip
    (damaged / "report.json").write_text(json.dumps(report))
    for argv in (["locate", str(damaged), "--uv", "0.5", "0.5"],
                 ["export", str(damaged), "--glb", str(tmp_path / "c.glb")],
                 ["unfold", str(damaged), "--png", str(tmp_path / "u.png")]):  # fmt: skip
        assert "colon.vtp' is damaged: it has points that are not finite numbers" in _error(capsys, argv)
    assert not (tmp_path / "c.glb").exists() and not (tmp_path / "u.png").exists()


@pytest.fixture
def manifest_folder(tmp_path):
    mask, _ = phantoms.write_phantom(phantoms.tube_phantom(spacing=(3.0, 3.0, 3.0)), tmp_path / "tube.nrrd")
    return tmp_path, mask


@pytest.mark.parametrize(
    ("row", "fragment"),
    [
        ("a" * 300 + ",tube.nrrd,mask,", "line 2: the id is 300 characters long; at most 100"),
        ('a,tube.nrrd,mask,"{""closed"": ""yes""}"', 'line 2: closed must be true or false, got "yes"'),
        ('a,tube.nrrd,mask,"{""decimation"": ""abc""}"', 'line 2: parameter decimation = "abc"'),
        ("a,tube.nrrd,mask,,surplus", "line 2: 1 cell(s) more than the header's 4 columns"),
    ],
)
def test_manifest_rows_are_read_strictly(manifest_folder, capsys, row, fragment):
    folder, _ = manifest_folder
    manifest = folder / "cases.csv"
    manifest.write_text(f"id,input,mode,parameters\n{row}\n")
    assert fragment in _error(capsys, ["batch", str(manifest), "--out", str(folder / "root")])
    assert not (folder / "root").exists()


def test_the_summary_never_replaces_the_manifest_a_folder_or_a_users_file(manifest_folder, capsys):
    folder, _ = manifest_folder
    root = folder / "root"
    root.mkdir()
    manifest = root / "summary.csv"
    manifest.write_text("id,input,mode\na,../tube.nrrd,mask\n")
    assert "is the batch's 'summary.csv'" in _error(capsys, ["batch", str(manifest), "--out", str(root)])
    assert manifest.read_text() == "id,input,mode\na,../tube.nrrd,mask\n"
    elsewhere = folder / "cases.csv"
    manifest.rename(elsewhere)
    (root / "summary.csv").mkdir()
    assert "summary.csv' is not a file" in _error(capsys, ["batch", str(elsewhere), "--out", str(root)])
    (root / "summary.csv").rmdir()
    (root / "summary.json").write_text('{"mine": 1}\n')
    assert "was not written by 'colontexture batch'" in _error(capsys, ["batch", str(elsewhere), "--out", str(root)])
    assert (root / "summary.json").read_text() == '{"mine": 1}\n'
    assert sorted(p.name for p in root.iterdir()) == ["summary.json"]  # no case ran


def test_a_folder_of_inputs_skips_the_batchs_own_output_inside_it(manifest_folder):
    folder, _ = manifest_folder
    library = folder / "library"
    (library / "tube").mkdir(parents=True)
    assert [case.id for case in read_cases(folder, root=library)] == ["tube"]
    assert [case.id for case in read_cases(folder)] == ["library", "tube"]


def test_a_malformed_scheduler_address_is_not_called_a_timeout(manifest_folder, capsys):
    folder, _ = manifest_folder
    manifest = folder / "cases.csv"
    manifest.write_text("id,input,mode\na,tube.nrrd,mask\n")
    line = _error(capsys, ["batch", str(manifest), "--out", str(folder / "root"), "--scheduler", "tcp://no such:x"])
    assert "cannot reach the Dask scheduler at tcp://no such:x (" in line and "within 30 s" not in line


def test_a_side_file_replaces_only_what_the_tool_wrote(tube_run, tmp_path):
    folder = tmp_path / "run"
    shutil.copytree(tube_run, folder)
    texture = tmp_path / "x_mucosa.png"
    texture.write_bytes(b"the user's own picture")
    side = Output(texture, "the texture beside --obj", named=False)
    with pytest.raises(InputError, match="exists and was not written by colontexture"):
        check_outputs([side], {}, owned=written_by_this_tool(folder))
    record_outputs(folder, {"x_mucosa.png": texture}, by="export")
    check_outputs([side], {}, owned=written_by_this_tool(folder))  # named in the run's report, same sha256
    texture.write_bytes(b"changed since")
    with pytest.raises(InputError, match="exists and was not written by colontexture"):
        check_outputs([side], {}, owned=written_by_this_tool(folder))


WRITES_OVER_INPUTS = [
    (["unfold", "{run}", "--png", "{run}/colon.vtp"], "--png '{run}/colon.vtp' is the run folder's colon.vtp"),
    (["unfold", "{run}", "--png", "{run}/report.json"], "is the run folder's report.json"),
    (["export", "{run}", "--glb", "{run}/colon.vtp"], "--glb '{run}/colon.vtp' is the run folder's colon.vtp"),
    (["export", "{run}", "--obj", "{run}/report.json"], "is the run folder's report.json"),
    (["export", "{run}", "--glb", "{run}/normal_map.png", "--normal-map"], "is the run folder's normal_map.png"),
    (["render", "{run}", "--png", "{run}/centreline.vtp"], "is the run folder's centreline.vtp"),
    (["unfold", "{run}", "--png", "{tmp}/u.png", "--ct", "{tmp}/c.nrrd", "--nrrd", "{tmp}/c.nrrd"], "the CT"),
    (["export", "{run}", "--glb", "{tmp}/m.json", "--markers", "{tmp}/m.json"], "is the markers file"),
    (["export", "{run}", "--glb", "{tmp}/x.obj", "--obj", "{tmp}/x.obj"], "--glb and --obj name the same file"),
    (["export", "{run}", "--obj", "{tmp}/x.mtl"], "--obj and the MTL beside --obj name the same file"),
    (["export", "{run}", "--obj", "{tmp}/mine.obj"], "'{tmp}/mine_mucosa.png' (the texture beside --obj) exists"),
    (["export", "{run}", "--obj", "{tmp}/folder.obj"], "'{tmp}/folder.mtl' (the MTL beside --obj) is a folder"),
    (["export", "{run}", "--glb", "{tmp}/a.glb", "--repeats", "1e300"], "--repeats must be in (0, 10000]"),
    (["unfold", "{run}", "--png", "{tmp}/u.png", "--nrrd", "{tmp}/x.txt"], "--nrrd writes NRRD: give a FILE ending"),
    (["run", "{run}/colon.vtp", "--mask", "--out", "{run}"], "one of --out's own files (the run folder's colon.vtp)"),
    (["run", "{tmp}/c.nrrd", "--mask", "--out", "{tmp}/o", "--texel-mm", "0.3"], "--texel-mm: for the normal map"),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "fragment"), WRITES_OVER_INPUTS, ids=[" ".join(a[2:]) for a, _ in WRITES_OVER_INPUTS])
def test_no_command_writes_over_an_input_or_a_users_file(tube_run, tmp_path, capsys, argv, fragment):
    run = tmp_path / "run"
    shutil.copytree(tube_run, run)
    (tmp_path / "c.nrrd").write_bytes(b"the user's CT")
    (tmp_path / "m.json").write_text('{"markers": [{"name": "a", "uv": [0.5, 0.5]}]}')
    (tmp_path / "mine_mucosa.png").write_bytes(b"the user's own picture")
    (tmp_path / "folder.mtl").mkdir()
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    names = {"run": run, "tmp": tmp_path}
    line = _error(capsys, [part.format(**names) for part in argv])
    assert fragment.format(**names) in line
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before  # nothing written or lost


def test_an_export_cleans_up_what_a_killed_export_left_beside_its_file(tube_run, tmp_path):
    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    left = tmp_path / f".colon.partial-{ended.pid}.glb"
    left.write_bytes(b"glTF half")
    run = tmp_path / "run"
    shutil.copytree(tube_run, run)
    assert main(["export", str(run), "--glb", str(tmp_path / "colon.glb")]) == 0
    assert not left.exists() and (tmp_path / "colon.glb").is_file()


def test_a_second_part_larger_than_a_tenth_of_the_textured_one_is_a_warning(tmp_path, capsys):
    """Two disconnected pieces of colon: the larger is textured, and the one left is named."""
    tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
    mask = tube.mask.copy()
    zs = np.flatnonzero(mask.any(axis=(1, 2)))
    cut = zs[len(zs) * 3 // 4]
    mask[cut - 2 : cut + 2] = 0  # (the stretch beyond the gap: a quarter of the colon, on its own)
    path = tmp_path / "two.nrrd"
    sitk.WriteImage(tube.geometry.to_sitk(mask), str(path))
    assert main(["run", str(path), "--mask", "--out", str(tmp_path / "out"), "--quiet"]) == 0
    lines = capsys.readouterr().err.strip().splitlines()
    assert any("second separate part of the lumen" in line and "[second-part-left]" in line for line in lines), lines
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [w["code"] for w in report["warnings"]].count("second-part-left") == 1
