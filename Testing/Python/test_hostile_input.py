"""Hostile input: each case gets one clear error line, exit 2, and nothing written."""

from __future__ import annotations

import gzip
import json
import os

import pytest
import SimpleITK as sitk

from ColonTextureLib.batch import Case, case_request, read_cases
from ColonTextureLib.cli import main
from ColonTextureLib.errors import InputError
from ColonTextureLib.synthetic import phantoms


@pytest.fixture(scope="module")
def tube_image():
    tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
    return tube.geometry.to_sitk(tube.mask)


def _refused(capsys, args, fragment: str, out) -> None:
    assert main([*args, "--out", str(out), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and fragment in lines[0], lines
    assert not out.exists()


@pytest.mark.parametrize("name", ["colon.nii", "colon.nii.gz"])
def test_a_truncated_nifti_is_refused(tube_image, tmp_path, capsys, name):
    whole = tmp_path / name
    sitk.WriteImage(tube_image, str(whole))
    data = gzip.decompress(whole.read_bytes()) if name.endswith(".gz") else whole.read_bytes()
    cut = tmp_path / ("cut_" + name)
    half = data[: len(data) // 2]
    cut.write_bytes(gzip.compress(half) if name.endswith(".gz") else half)
    _refused(capsys, ["run", str(cut), "--mask"], "truncated", tmp_path / "out")
    # a .gz stream cut short (not recompressed) is refused too
    if name.endswith(".gz"):
        raw = whole.read_bytes()
        (tmp_path / "short.nii.gz").write_bytes(raw[: len(raw) // 2])
        _refused(capsys, ["run", str(tmp_path / "short.nii.gz"), "--mask"], "truncated", tmp_path / "out2")


@pytest.mark.parametrize(("spacing", "fragment"), [(0.0015, "metres"), (1e-5, "metres"), (1000.0, "implausible")])
def test_implausible_spacing_is_refused(tube_image, tmp_path, capsys, spacing, fragment):
    image = sitk.Image(tube_image)
    image.SetSpacing((spacing,) * 3)
    path = tmp_path / "odd.nrrd"
    sitk.WriteImage(image, str(path))
    _refused(capsys, ["run", str(path), "--mask"], fragment, tmp_path / "out")


def test_a_pipe_is_refused_without_hanging(tmp_path, capsys):
    fifo = tmp_path / "pipe.nrrd"
    os.mkfifo(fifo)
    _refused(capsys, ["run", str(fifo), "--mask"], "not a regular file", tmp_path / "out")


def test_a_non_orthonormal_direction_is_refused(tube_image, tmp_path, capsys):
    path = tmp_path / "sheared.nrrd"
    sitk.WriteImage(tube_image, str(path))
    text = path.read_bytes()
    header, _, body = text.partition(b"\n\n")
    lines = [
        b"space directions: (1.5,0,0) (1.5,1.5,0) (0,0,1.5)" if line.startswith(b"space directions") else line
        for line in header.split(b"\n")
    ]
    path.write_bytes(b"\n".join(lines) + b"\n\n" + body)
    _refused(capsys, ["run", str(path), "--mask"], "geometry", tmp_path / "out")


def test_manifests_are_read_strictly(tmp_path):
    mask = tmp_path / "m.nrrd"
    mask.write_bytes(b"")
    bom = tmp_path / "bom.csv"
    bom.write_bytes("\ufeffid,input\na,m.nrrd\n".encode())
    assert [c.id for c in read_cases(bom)] == ["a"]  # Excel's byte-order mark
    latin = tmp_path / "latin.csv"
    latin.write_bytes("id,input\nd\xe9j\xe0,m.nrrd\n".encode("latin-1"))
    with pytest.raises(InputError, match="not UTF-8"):
        read_cases(latin)
    extra = tmp_path / "extra.csv"
    extra.write_text("id,input,mode,closed\na,m.nrrd,mask,true\n")
    with pytest.raises(InputError, match="unknown column"):
        read_cases(extra)
    base = {"id": "a", "input": str(mask), "mode": "mask"}
    assert case_request(Case(**base, parameters={"closed": "false"})).closed is False
    with pytest.raises(InputError, match="closed must be true or false"):  # (read strictly: not yes/no)
        case_request(Case(**base, parameters={"closed": "Yes"}))
    with pytest.raises(InputError, match="closed must be true or false"):
        case_request(Case(**base, parameters={"closed": "maybe"}))


def _dicom_series(folder, slices: int = 8):
    """A small synthetic DICOM series (24 x 24 x ``slices``, 1.5 mm), one file per slice."""
    import locale

    import numpy as np

    folder.mkdir()
    before = locale.setlocale(locale.LC_ALL)  # GDCM's writer leaves the process in the C locale
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    rng = np.random.default_rng(0)
    for k in range(slices):
        image = sitk.GetImageFromArray(rng.integers(-1000, 100, (24, 24)).astype(np.int16))
        image.SetSpacing((1.5, 1.5))
        tags = {
            "0008|0060": "CT", "0020|000d": "1.2.3", "0020|000e": "1.2.3.4", "0020|0032": f"0\\0\\{1.5 * k}",
            "0020|0037": "1\\0\\0\\0\\1\\0", "0020|0013": str(k + 1), "0008|0018": f"1.2.3.4.{k + 1}",
        }  # fmt: skip
        for tag, value in tags.items():
            image.SetMetaData(tag, value)
        writer.SetFileName(str(folder / f"slice{k:03d}.dcm"))
        writer.Execute(image)
    locale.setlocale(locale.LC_ALL, before)
    return sorted(folder.iterdir())


@pytest.mark.parametrize("which", ["last", "middle"])
def test_a_dicom_series_with_a_corrupt_slice_is_refused_by_name(tmp_path, capsys, which):
    from ColonTextureLib.io import read_image

    files = _dicom_series(tmp_path / "series")
    (tmp_path / "series" / "README.txt").write_text("notes beside the series are ignored")
    assert read_image(tmp_path / "series").GetSize() == (24, 24, 8)
    broken = files[-1] if which == "last" else files[len(files) // 2]
    data = broken.read_bytes()
    broken.write_bytes(data[: len(data) - 100])  # a slice cut short: GDCM leaves it out of the series
    _refused(capsys, ["run", str(tmp_path / "series")], broken.name, tmp_path / "out")


# --- output folders: the run owns its set, checks before computing, readers see only complete sets ---
@pytest.fixture(scope="module")
def tube_mask(tmp_path_factory):
    tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
    mask_path, _ = phantoms.write_phantom(tube, tmp_path_factory.mktemp("tube") / "tube.nrrd")
    return mask_path


@pytest.fixture(scope="module")
def tube_run(tube_mask, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    assert main(["run", str(tube_mask), "--mask", "--out", str(out), "--quiet"]) == 0
    return out


def _visible(folder) -> set[str]:
    return {p.name for p in folder.iterdir() if not p.name.startswith(".")}


def _one_error_line(capsys, fragment: str) -> None:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and fragment in lines[0], lines


def test_a_rerun_owns_its_output_set(tube_mask, tmp_path, capsys):
    from ColonTextureLib.evaluation.qc import QC_FILES
    from ColonTextureLib.report import Report

    out = tmp_path / "out"
    run = ["run", str(tube_mask), "--mask", "--out", str(out), "--quiet"]
    assert main([*run, "--report-html"]) == 0
    assert main(["export", str(out), "--glb", str(out / "colon.glb")]) == 0
    (out / "notes.txt").write_text("the user's own file")
    assert set(QC_FILES) | {"colon.glb", "notes.txt"} <= _visible(out)
    # a CT run's folder names segmentation.nrrd in its set: a mask run there must not leave it behind
    (out / "segmentation.nrrd").write_bytes(b"a CT run's colon mask")
    report = Report.read(out)
    report.with_outputs({"segmentation.nrrd": out / "segmentation.nrrd"}, by="run", base=out).write(out)
    assert main([*run, "--decimation", "0.5"]) == 0
    again = Report.read(out)
    assert _visible(out) == {*again.outputs, "report.json", "notes.txt"} == {
        "colon.vtp", "centreline.vtp", "report.json", "notes.txt",
    }  # fmt: skip
    assert (out / "notes.txt").read_text() == "the user's own file"
    # a set's file the user has changed since is no longer the tool's to remove
    assert main([*run, "--report-html"]) == 0
    (out / "report.html").write_text("my edited QC page")
    assert main(run) == 0
    assert (out / "report.html").read_text() == "my edited QC page" and not (out / "qc_chart.png").exists()
    capsys.readouterr()


@pytest.mark.parametrize("where", ["folder", "proc", "under a file"])
def test_render_refuses_a_png_it_cannot_write(tube_run, tmp_path, capsys, monkeypatch, where):
    from ColonTextureLib.outputs import render

    monkeypatch.setattr(render, "render_png", lambda *a, **k: pytest.fail("rendered before checking the PNG path"))
    (tmp_path / "file").write_text("")
    png = {"folder": tmp_path, "proc": "/proc/colon.png", "under a file": tmp_path / "file" / "x.png"}[where]
    assert main(["render", str(tube_run), "--png", str(png), "--size", "32", "32"]) == 2
    _one_error_line(capsys, "--png")


def test_render_checks_that_it_really_wrote(tube_run, tmp_path, capsys, monkeypatch):
    import vtk

    monkeypatch.setattr(vtk, "vtkPNGWriter", _SilentWriter)  # a writer that fails quietly
    assert main(["render", str(tube_run), "--png", str(tmp_path / "x.png"), "--size", "32", "32"]) == 2
    _one_error_line(capsys, "could not write")
    assert not list(tmp_path.iterdir())


class _SilentWriter:
    """Stands in for a VTK writer whose write fails with nothing but a log line: an empty file (a full disk)."""

    def SetFileName(self, name: str) -> None:
        self.name = name

    def Write(self) -> int:
        open(self.name, "wb").close()
        return 1

    def __getattr__(self, name):
        return lambda *args: None


def test_the_output_folder_is_checked_before_computing(tube_mask, tmp_path, capsys, monkeypatch):
    from ColonTextureLib import pipeline

    monkeypatch.setattr(pipeline, "run", lambda request: pytest.fail("computed before checking --out"))
    (tmp_path / "file").write_text("")
    for out, fragment in (
        (tmp_path / ("x" * 256), "too long"),  # past the file system's 255
        ("/proc/colontexture-out", "cannot write"),
        (tmp_path / "file" / "out", "is a file"),
    ):
        assert main(["run", str(tube_mask), "--mask", "--out", str(out), "--quiet"]) == 2
        _one_error_line(capsys, fragment)
    with pytest.raises(SystemExit, match="2"):  # a bad command line (argparse) exits 2 too
        main(["run", str(tube_mask), "--mask", "--out", "", "--quiet"])
    _one_error_line(capsys, "empty")


def test_long_names_and_a_read_only_parent_are_fine(tube_mask, tmp_path, monkeypatch):
    from ColonTextureLib import runner

    long = tmp_path / ("y" * 250)  # the hidden staging name once passed 255 here
    assert main(["run", str(tube_mask), "--mask", "--out", str(long), "--quiet"]) == 0
    staged_in = []
    write_run = runner.write_run
    monkeypatch.setattr(runner, "write_run", lambda result, folder, **k: staged_in.append(folder) or write_run(
        result, folder, **k))  # fmt: skip
    parent = tmp_path / "read-only"
    (parent / "out").mkdir(parents=True)
    parent.chmod(0o555)  # (root writes anyway; the staging place is checked below)
    try:
        assert main(["run", str(tube_mask), "--mask", "--out", str(parent / "out"), "--quiet"]) == 0
    finally:
        parent.chmod(0o755)
    assert staged_in[0].parent == parent / "out"  # an existing folder stages inside itself
    assert _visible(parent / "out") == {"colon.vtp", "centreline.vtp", "report.json"}
    assert not list((parent / "out").glob(".*")) and not list(parent.glob(".*"))


def test_readers_treat_an_incomplete_set_as_absent(tube_run, tube_mask, tmp_path, capsys):
    import shutil

    from ColonTextureLib.batch import Case, _up_to_date, case_request

    request = case_request(Case(id="tube", input=str(tube_mask), mode="mask"))
    damages = {
        "no report": lambda f: (f / "report.json").unlink(),
        "cut report": lambda f: (f / "report.json").write_text((f / "report.json").read_text()[:300]),
        "changed mesh": lambda f: (f / "colon.vtp").write_bytes((f / "colon.vtp").read_bytes()[:-1000]),
        "missing centreline": lambda f: (f / "centreline.vtp").unlink(),
    }
    for name, damage in damages.items():
        folder = tmp_path / name.replace(" ", "_")
        shutil.copytree(tube_run, folder)
        assert _up_to_date(request, folder)
        damage(folder)
        assert not _up_to_date(request, folder), name
        for command in (
            ["render", str(folder), "--png", str(tmp_path / "x.png"), "--size", "32", "32"],
            ["export", str(folder), "--glb", str(tmp_path / "x.glb")],
            ["report", str(folder)],
        ):
            assert main(command) == 2, (name, command)
            _one_error_line(capsys, str(folder))
        assert not (tmp_path / "x.png").exists() and not (tmp_path / "x.glb").exists()


def test_stale_staging_folders_are_cleaned_or_finished(tube_run, tube_mask, tmp_path):
    import fcntl
    import json
    import shutil
    import time

    from ColonTextureLib.report import Report
    from ColonTextureLib.runfolder import COMMIT_NAME, LOCK_NAME, PENDING_PREFIX, STAGING_PREFIX, read_complete_run

    out = tmp_path / "out"
    shutil.copytree(tube_run, out)
    dead = out / f"{STAGING_PREFIX}deadbeef"  # a run killed while writing: its lock is free
    dead.mkdir()
    (dead / LOCK_NAME).write_text("")
    (dead / "colon.vtp").write_bytes(b"half a mesh")
    alive = out / f"{STAGING_PREFIX}alive123"  # a run writing now: its lock is held
    alive.mkdir()
    held = open(alive / LOCK_NAME, "w")  # noqa: SIM115
    fcntl.flock(held, fcntl.LOCK_EX)
    legacy = tmp_path / ".out.partial-abc123"  # what older versions left beside the folder
    legacy.mkdir()
    old = time.time() - 3600
    os.utime(legacy, (old, old))
    pending = out / f"{PENDING_PREFIX}killed12"  # a run killed before its staging folder was named
    pending.mkdir()
    (pending / LOCK_NAME).write_text("")
    try:
        assert main(["run", str(tube_mask), "--mask", "--out", str(out), "--quiet", "--decimation", "0.6"]) == 0
        assert not dead.exists() and not legacy.exists() and not pending.exists() and alive.is_dir()
    finally:
        held.close()
    # a run killed half-way through installing a complete set: the next reader finishes the install
    new = tmp_path / "new"
    assert main(["run", str(tube_mask), "--mask", "--out", str(new), "--quiet", "--decimation", "0.4"]) == 0
    cut = out / f"{STAGING_PREFIX}cutshort"
    shutil.copytree(new, cut)
    (cut / LOCK_NAME).write_text("")
    names = ["centreline.vtp", "colon.vtp", "report.json"]
    (cut / COMMIT_NAME).write_text(json.dumps({"target": str(out), "install": names, "remove": []}))
    os.replace(cut / "centreline.vtp", out / "centreline.vtp")  # the first file went in, then the kill
    assert read_complete_run(out) == Report.read(new)
    assert not cut.exists() and not alive.exists()  # (its lock is free now)


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--laplace-tolerance", "1e-12"),  # never reached: the run once failed after minutes
        ("--centreline-sample-spacing-mm", "1e-7"),
        ("--interpolation-cutoff-mm", "1e6"),
        ("--smoothing-iterations", "100000"),
        ("--decimation", "nan"),
    ],
)
def test_every_parameter_is_range_checked_up_front(tube_mask, tmp_path, capsys, monkeypatch, flag, value):
    from ColonTextureLib import pipeline

    monkeypatch.setattr(pipeline, "run", lambda request: pytest.fail("computed with an unusable parameter"))
    _refused(capsys, ["run", str(tube_mask), "--mask", flag, value], flag[2:].replace("-", "_"), tmp_path / "out")


def test_a_nan_origin_is_refused(tube_image, tmp_path, capsys):
    header = tmp_path / "nan.mhd"
    sitk.WriteImage(tube_image, str(header))
    text = header.read_text()
    header.write_text("\n".join("Offset = nan 0 0" if line.startswith("Offset") else line for line in text.split("\n")))
    assert sitk.ReadImage(str(header)).GetOrigin() == (0.0, 0.0, 0.0)  # what MetaIO makes of it, silently
    _refused(capsys, ["run", str(header), "--mask"], "origin", tmp_path / "out")


def test_library_chatter_stays_off_the_terminal(tmp_path, capfd):
    (tmp_path / "run").mkdir()
    assert main(["run", str(tmp_path / "run"), "--mask", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capfd.readouterr().err  # ITK and GDCM talk on the native stderr about a folder without DICOM
    assert err.count("\n") == 1 and err.startswith("error:") and "without a DICOM series" in err, err
    assert main(["run", str(tmp_path / "run"), "--mask", "--out", str(tmp_path / "o"), "--verbose"]) == 2
    assert capfd.readouterr().err.splitlines()[-1].startswith("error:")


# --- misleading wordings: each says what is really wrong ---
def _header_edited(source, target, key: bytes, value: bytes):
    header, _, body = source.read_bytes().partition(b"\n\n")
    lines = [key + b": " + value if line.startswith(key) else line for line in header.split(b"\n")]
    target.write_bytes(b"\n".join(lines) + b"\n\n" + body)
    return target


def test_misleading_wordings_are_plain(tube_image, tmp_path, capsys):
    import numpy as np

    nrrd = tmp_path / "tube.nrrd"
    sitk.WriteImage(tube_image, str(nrrd))
    _refused(capsys, ["run", str(nrrd), "--mask", "--roi", "500", "500", "500", "600", "600", "600"],
             "--roi 500 500 500 600 600 600 does not overlap", tmp_path / "out")  # fmt: skip
    _refused(capsys, ["run", str(nrrd), "--mask", "--roi", "0", "0", "0", "0", "10", "10"], "zero volume",
             tmp_path / "out")  # fmt: skip
    uniform = sitk.Image(tube_image.GetSize(), sitk.sitkInt16) + 40
    uniform.CopyInformation(tube_image)
    sitk.WriteImage(uniform, str(tmp_path / "uniform.nrrd"))
    _refused(capsys, ["run", str(tmp_path / "uniform.nrrd")], "one value (40) in every voxel", tmp_path / "out")
    sitk.WriteImage(sitk.GetImageFromArray(np.ones((1, 30, 30), np.uint8)), str(tmp_path / "one.nrrd"))
    _refused(capsys, ["run", str(tmp_path / "one.nrrd"), "--mask"], "has one slice", tmp_path / "out")
    (tmp_path / "loop.nrrd").symlink_to(tmp_path / "loop.nrrd")
    _refused(capsys, ["run", str(tmp_path / "loop.nrrd"), "--mask"], "symbolic link loop", tmp_path / "out")
    singular = _header_edited(nrrd, tmp_path / "singular.nrrd", b"space directions", b"(1.5,0,0) (1.5,0,0) (0,0,1.5)")
    _refused(capsys, ["run", str(singular), "--mask"], "direction matrix", tmp_path / "out")
    mha = tmp_path / "tube.mha"
    sitk.WriteImage(tube_image, str(mha))
    (tmp_path / "cut.mha").write_bytes(mha.read_bytes()[: mha.stat().st_size // 2])
    _refused(capsys, ["run", str(tmp_path / "cut.mha"), "--mask"], "is truncated", tmp_path / "out")
    point = ["95.1", "-6.87", "-50.27"]  # inside the tube, near its rectum end
    _refused(capsys, ["run", str(nrrd), "--mask", "--rectum", *point, "--caecum", *point], "the same place",
             tmp_path / "out")  # fmt: skip


def test_an_unreachable_scheduler_is_named(tube_mask, tmp_path, capsys, monkeypatch):
    from ColonTextureLib import batch

    monkeypatch.setattr(batch, "SCHEDULER_TIMEOUT_S", 2.0)
    manifest = tmp_path / "cases.csv"
    manifest.write_text(f"id,input,mode\na,{tube_mask},mask\n", encoding="utf-8")
    assert main(["batch", str(manifest), "--out", str(tmp_path / "lib"), "--scheduler", "tcp://127.0.0.1:9"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: cannot reach the Dask scheduler at tcp://127.0.0.1:9")


BATCH_TWICE = """
import sys
from ColonTextureLib import batch
from ColonTextureLib.errors import InputError
batch.SCHEDULER_TIMEOUT_S = 1.0
for _ in range(2):  # the first batch of a fresh Python, then another
    try:
        batch.run_batch(sys.argv[1], sys.argv[2], scheduler="tcp://127.0.0.1:9", progress=False)
    except InputError as error:
        print("refused:", str(error).startswith("cannot reach the Dask scheduler at tcp://127.0.0.1:9"))
import dask
print(dask.config.get("distributed.comm.timeouts.connect"))
"""


def test_a_second_batch_in_one_python_finds_dasks_settings(tube_mask, tmp_path):
    # the first batch of a process imports distributed inside its dask.config.set: that must not drop
    # distributed's own settings (a second batch, or any cluster, then failed with a KeyError)
    import subprocess
    import sys

    manifest = tmp_path / "cases.csv"
    manifest.write_text(f"id,input,mode\na,{tube_mask},mask\n", encoding="utf-8")
    result = subprocess.run([sys.executable, "-c", BATCH_TWICE, str(manifest), str(tmp_path / "lib")],
                            capture_output=True, text=True, timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.splitlines() == ["refused: True"] * 2 + ["30s"]


def test_running_out_of_memory_says_how_much_and_what_helps(tube_mask, tmp_path, capsys, monkeypatch):
    import numpy as np

    from ColonTextureLib import pipeline

    try:  # (what NumPy raises when an allocation fails; whether a huge one fails depends on overcommit)
        from numpy._core._exceptions import _ArrayMemoryError
    except ImportError:
        from numpy.core._exceptions import _ArrayMemoryError

    def exhausted(*args, **kwargs):
        raise _ArrayMemoryError((1 << 28, 16), np.dtype(np.float64))  # 32 GiB

    monkeypatch.setattr(pipeline, "_texture_lumen", exhausted)
    assert main(["run", str(tube_mask), "--mask", "--out", str(tmp_path / "out"), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: out of memory (it needed 32.0 GB"), lines
    assert "--roi" in lines[0]
    assert not (tmp_path / "out").exists()


def test_the_qc_page_is_written_in_the_ascii_locale(tube_run, tmp_path, capsys):
    """GDCM's DICOM writer leaves a process in the C locale, where text files default to ASCII."""
    import locale
    import shutil

    tube_run = shutil.copytree(tube_run, tmp_path / "run")
    before = locale.setlocale(locale.LC_ALL)
    locale.setlocale(locale.LC_ALL, "C")
    try:
        assert main(["report", str(tube_run)]) == 0
    finally:
        locale.setlocale(locale.LC_ALL, before)
    assert "\u2192" in (tube_run / "report.html").read_text(encoding="utf-8")


def test_export_and_report_wait_for_a_run_installing_its_set(tube_run, tmp_path):
    """They name their files in report.json under the lock a run's install holds (neither undoes the other)."""
    import shutil
    import threading

    from ColonTextureLib.runfolder import folder_lock, record_outputs

    tube_run = shutil.copytree(tube_run, tmp_path / "run")
    before = (tube_run / "report.json").read_bytes()
    extra = tube_run / "colon.glb"
    extra.write_bytes(b"glTF")
    with folder_lock(tube_run):  # (flock: a second open of the folder waits, in this process too)
        writer = threading.Thread(target=record_outputs, args=(tube_run, {"colon.glb": extra}), kwargs={"by": "export"})
        writer.start()
        writer.join(1.0)
        assert writer.is_alive() and (tube_run / "report.json").read_bytes() == before
    writer.join(30)
    assert "colon.glb" in json.loads((tube_run / "report.json").read_text(encoding="utf-8"))["outputs"]
