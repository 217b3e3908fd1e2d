"""The one entry point (CaseRequest -> run -> Report): report round trips, what a request fingerprints,
cancellation, and the patient-position rules."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ColonTextureLib import position
from ColonTextureLib.errors import CancelledError, InputError
from ColonTextureLib.pipeline import STAGES, run
from ColonTextureLib.report import REPORT_VERSION, Report
from ColonTextureLib.request import CaseRequest
from ColonTextureLib.runner import run_to_folder
from ColonTextureLib.synthetic import phantoms


@pytest.fixture(scope="module")
def small_tube(tmp_path_factory):
    tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
    mask_path, _ = phantoms.write_phantom(tube, tmp_path_factory.mktemp("tube") / "tube.nrrd")
    return tube, mask_path


@pytest.fixture(scope="module")
def tube_folder(small_tube, tmp_path_factory):
    tube, mask_path = small_tube
    folder = tmp_path_factory.mktemp("run") / "out"
    request = CaseRequest(mask_path, mode="mask", rectum=tube.truth["rectum_lps"], caecum=tube.truth["caecum_lps"])
    return request, folder, run_to_folder(request, folder)


def test_the_report_is_written_last_and_reads_back_the_same(tube_folder):
    request, folder, written = tube_folder
    text = json.loads((folder / "report.json").read_text())
    assert list(text)[:3] == ["report_version", "colontexture_version", "created_utc"]
    assert text["report_version"] == REPORT_VERSION
    again = Report.read(folder)
    assert again == written and again.to_dict() == text
    assert again.input.mode == "mask" and again.input.sha256 and again.input.path.endswith("tube.nrrd")
    from ColonTextureLib.io import input_sha256

    for name in ("colon.vtp", "centreline.vtp"):
        assert again.outputs[name]["sha256"] == input_sha256(folder / name) and again.outputs[name]["by"] == "run"
    assert again.request == json.loads(json.dumps(request.fingerprint(again.input.sha256, "mask")))
    with pytest.raises(TypeError):
        again["quality"] = {}  # a report is never edited after it is built


def test_the_skip_test_sees_every_option_that_changes_the_result(tube_folder, small_tube):
    from ColonTextureLib.batch import Case, _up_to_date, case_request

    _, folder, _ = tube_folder
    tube, mask_path = small_tube
    base = {"id": "tube", "input": str(mask_path), "mode": "mask"}
    points = {"rectum": list(tube.truth["rectum_lps"]), "caecum": list(tube.truth["caecum_lps"])}
    assert _up_to_date(case_request(Case(**base, **points)), folder)
    assert not _up_to_date(case_request(Case(**base, **points, parameters={"closed": True})), folder)
    assert not _up_to_date(case_request(Case(**base, **points, parameters={"decimation": 0.5})), folder)
    assert not _up_to_date(case_request(Case(**base, rectum=points["rectum"])), folder)  # caecum now automatic


def test_a_later_command_records_its_outputs_in_the_report(tube_folder, tmp_path):
    from ColonTextureLib.cli import main

    _, folder, _ = tube_folder
    glb = tmp_path / "colon.glb"
    assert main(["export", str(folder), "--glb", str(glb)]) == 0
    outputs = Report.read(folder).outputs
    assert outputs[str(glb.absolute())]["by"] == "export" and outputs["colon.vtp"]["by"] == "run"


def test_cancel_stops_at_the_next_check_and_returns_nothing(small_tube):
    tube, _ = small_tube
    seen = []

    def progress(stage, fraction):
        seen.append((stage, fraction))

    request = CaseRequest(
        tube.mask, tube.geometry, mode="mask", progress=progress, cancel=lambda: ("centreline", 1.0) in seen
    )
    with pytest.raises(CancelledError, match="cancelled"):
        run(request)
    assert seen[-1] == ("centreline", 1.0) and ("laplace", 0.0) not in seen  # stopped before the next stage
    assert [stage for stage, fraction in seen if fraction == 1.0] == list(STAGES[:2])


def test_requests_refuse_options_that_do_not_fit(small_tube):
    tube, mask_path = small_tube
    with pytest.raises(InputError, match="--closed needs a mask"):
        CaseRequest(mask_path, mode="ct", closed=True)
    with pytest.raises(InputError, match="--seed is for CT input"):
        CaseRequest(mask_path, mode="mask", seeds=[(0, 0, 0)])
    with pytest.raises(InputError, match="six finite numbers"):
        CaseRequest(mask_path, roi=[0, 0, 0, 1, 1])
    with pytest.raises(InputError, match="does not match geometry"):
        run(CaseRequest(tube.mask[:-1], tube.geometry, mode="mask"))
    # mode decided from the voxels: a mask file given as "any" runs as a mask and says so
    report = run(CaseRequest(mask_path, mode=None, parameters=None)).report
    assert report["input"]["mode"] == "mask" and report.request["mode"] == "mask"


def test_patient_position_names_codes_and_where_it_came_from():
    assert position.canonical("HFP") == "prone" and position.canonical(" Supine ") == "supine"
    assert position.gravity_lps("FFDL").tolist() == [1.0, 0.0, 0.0]
    assert position.choose("prone", "HFS") == ("prone", "--position")
    assert position.choose(None, "HFDR") == ("right-decubitus", "DICOM Patient Position")
    assert position.choose(None, "") == ("supine", "default (supine)")
    with pytest.raises(InputError, match="unknown patient position 'sideways'"):
        position.canonical("sideways")
    assert np.allclose([np.linalg.norm(position.gravity_lps(p)) for p in position.POSITIONS], 1.0)


def test_a_manifest_position_is_checked_before_any_case_runs(tmp_path, small_tube):
    from ColonTextureLib.batch import read_cases

    _, mask_path = small_tube
    manifest = tmp_path / "m.csv"
    manifest.write_text(f'id,input,parameters\na,{mask_path},"{{""position"": ""upside-down""}}"\n')
    with pytest.raises(InputError, match=r"m.csv line 2: unknown patient position"):
        read_cases(manifest)


def test_long_stages_report_progress_inside_and_cancel_there(small_tube):
    from ColonTextureLib.synthetic.ct_phantom import abdomen_phantom

    tube, _ = small_tube
    seen = []
    inside = lambda stage: [f for s, f in seen if s == stage and 0.0 < f < 1.0]  # noqa: E731
    run(CaseRequest(tube.mask, tube.geometry, mode="mask", progress=lambda s, f: seen.append((s, f))))
    assert inside("laplace"), "the Laplace solve reports its iterations"
    # cancel inside the Laplace solve: the stage never ends
    seen.clear()
    request = CaseRequest(
        tube.mask, tube.geometry, mode="mask", progress=lambda s, f: seen.append((s, f)),
        cancel=lambda: bool(inside("laplace")),
    )  # fmt: skip
    with pytest.raises(CancelledError):
        run(request)
    assert ("laplace", 1.0) not in seen and ("laplace", 0.0) in seen
    # and inside the CT's curvature anisotropic diffusion, after its first iteration
    ct = abdomen_phantom(size=(120, 120, 112), spacing=(3.0, 3.0, 4.0))  # the default field of view, coarse
    seen.clear()
    request = CaseRequest(
        ct.mask, ct.geometry, mode="ct", rectum=ct.truth["rectum_lps"], caecum=ct.truth["caecum_lps"],
        progress=lambda s, f: seen.append((s, f)), cancel=lambda: any(0.15 < f < 0.6 for s, f in seen),
    )  # fmt: skip
    with pytest.raises(CancelledError):
        run(request)
    assert [s for s, _ in seen] == ["segment"] * len(seen) and ("segment", 1.0) not in seen


def test_reports_and_entry_points_refuse_what_they_cannot_read(tmp_path):
    (tmp_path / "list").mkdir()
    (tmp_path / "list" / "report.json").write_text("[]")
    with pytest.raises(InputError, match="does not exist"):
        Report.read(tmp_path / "nowhere")
    with pytest.raises(InputError, match="not a ColonTexture report"):
        Report.read(tmp_path / "list")
    with pytest.raises(TypeError, match="takes a CaseRequest"):
        run_to_folder("colon.nrrd", tmp_path / "out")
    with pytest.raises(TypeError, match="takes a CaseRequest"):
        run("colon.nrrd")


def test_export_succeeds_where_the_report_cannot_be_rewritten(tube_folder, tmp_path, monkeypatch):
    from ColonTextureLib.cli import main

    _, folder, _ = tube_folder

    def read_only(self, folder):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Report, "write", read_only)  # a run folder on a read-only disk
    assert main(["export", str(folder), "--glb", str(tmp_path / "c.glb")]) == 0
    assert (tmp_path / "c.glb").stat().st_size > 0


def test_a_run_never_replaces_what_it_did_not_write(small_tube, tmp_path):
    from ColonTextureLib.cli import main

    _, mask_path = small_tube
    out = tmp_path / "out"
    (out / "colon.vtp").mkdir(parents=True)
    (out / "colon.vtp" / "notes.txt").write_text("mine")
    args = ["run", str(mask_path), "--mask", "--out", str(out), "--quiet"]
    assert main(args) == 2 and (out / "colon.vtp" / "notes.txt").read_text() == "mine"
    other = tmp_path / "other"
    other.mkdir()
    (other / "centreline.vtp").write_text("a file of the user's")
    assert main([*args[:-3], "--out", str(other), "--quiet"]) == 2
    assert (other / "centreline.vtp").read_text() == "a file of the user's"
    # the tool's own earlier outputs (named in its report.json) are replaced
    again = tmp_path / "again"
    assert main([*args[:-3], "--out", str(again), "--quiet"]) == 0
    assert main([*args[:-3], "--out", str(again), "--quiet", "--decimation", "0.5"]) == 0
    assert Report.read(again).parameters["decimation"] == 0.5


def test_export_validates_before_touching_a_good_file(tube_folder, tmp_path):
    from ColonTextureLib.cli import main

    _, folder, _ = tube_folder
    glb = tmp_path / "y.glb"
    assert main(["export", str(folder), "--glb", str(glb)]) == 0
    good = glb.read_bytes()
    for bad in ("nan", "inf", "-1"):
        assert main(["export", str(folder), "--glb", str(glb), "--repeats", bad]) == 2
        assert glb.read_bytes() == good
    assert not list(tmp_path.glob(".*partial*"))


def test_surface_is_meshed_in_the_stage_itself_where_vtk_holds_the_gil(small_tube, monkeypatch):
    import threading

    from vtk.util.numpy_support import vtk_to_numpy

    from ColonTextureLib import pipeline
    from ColonTextureLib.arrays import polydata_points

    calls = []
    deferred = pipeline._Background(lambda x: calls.append(threading.current_thread()) or x, 7, threaded=False)
    deferred.cancel()
    assert calls == []  # a mesh that a cut made useless is never made
    deferred = pipeline._Background(lambda x: calls.append(threading.current_thread()) or x, 7, threaded=False)
    assert deferred.result() == 7 and calls == [threading.current_thread()]
    # the pipeline gives the same surface and texture coordinates either way
    tube, _ = small_tube
    results = []
    for releases in (True, False):
        monkeypatch.setattr(pipeline, "VTK_RELEASES_GIL", releases)
        result = run(CaseRequest(tube.mask, tube.geometry, mode="mask"))
        tcoords = vtk_to_numpy(result.surface.GetPointData().GetTCoords())
        results.append((polydata_points(result.surface), tcoords))
    assert np.array_equal(results[0][0], results[1][0]) and np.array_equal(results[0][1], results[1][1])


def test_a_run_that_fails_mid_way_stops_its_background_mesh_before_the_error_leaves(small_tube, monkeypatch):
    """A VTK thread still running when the interpreter exits corrupted the heap (a failed CLI run
    aborted with SIGABRT or SIGSEGV instead of its exit status): the failed run waits for its mesh,
    which the abort flag stops as its running filter ends."""
    import threading

    from ColonTextureLib import pipeline
    from ColonTextureLib.stages import surface

    tube, _ = small_tube

    def failing_trace(*args, **kwargs):  # fails while the mesh has only begun
        msg = "the trace failed"
        raise RuntimeError(msg)

    monkeypatch.setattr(pipeline, "VTK_RELEASES_GIL", True)
    monkeypatch.setattr(pipeline, "_trace_centreline", failing_trace)
    with pytest.raises(RuntimeError, match="the trace failed"):
        run(CaseRequest(tube.mask, tube.geometry, mode="mask"))
    assert not [t for t in threading.enumerate() if t.name.startswith("colontexture-_mesh")]
    # a set abort flag stops the mesh with CancelledError
    abort = threading.Event()
    abort.set()
    with pytest.raises(CancelledError):
        surface.mesh_lumen(tube.mask, tube.geometry, abort=abort)
