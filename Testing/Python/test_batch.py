"""Batch processing on a real dask.distributed LocalCluster of two worker processes.

One batch of four cases (a tube mask with endpoints, a slower tube mask chosen from its voxels,
a small synthetic CT, an unreadable file) is run as ``colontexture batch``; while the slow case
runs, its worker process is killed. Then: three done and one failed with its error, the killed
case retried and done, an immediate rerun skips the good cases, and each case's files are
byte-identical to a single ``colontexture run``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from test_cli import EXECUTABLE, colontexture

from ColonTextureLib import memory
from ColonTextureLib.batch import Case, local_workers, read_cases

KILL_CASE = "slow"
WORKER_ENVIRON: dict[str, bytes] = {}  # the killed worker's environment, read just before the kill


def _points(truth: dict, name: str) -> str:
    return " ".join(str(v) for v in truth[f"{name}_lps"])


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cases")
    colontexture("phantom", "tube", "--out", folder / "tube.nrrd", "--spacing", 1.2, 1.2, 1.2)
    colontexture("phantom", "tube", "--out", folder / "slow.nrrd", "--spacing", 0.8, 0.9, 1.0)
    colontexture("phantom", "abdomen", "--out", folder / "ct.nrrd", "--size", 96, 96, 96, "--spacing", 3.6, 3.6, 4.5)
    (folder / "broken.nrrd").write_text("not an image\n")
    tube = json.loads((folder / "tube.json").read_text())
    rows = [
        "id,input,mode,rectum,caecum,seeds,parameters",
        f"tube,tube.nrrd,mask,{_points(tube, 'rectum')},{_points(tube, 'caecum')},,",
        f'{KILL_CASE},slow.nrrd,,,,,"{{""decimation"": 0.6}}"',
        "ct,ct.nrrd,ct,,,,",
        "broken,broken.nrrd,mask,,,,",
    ]
    manifest = folder / "cases.csv"
    manifest.write_text("\n".join(rows) + "\n")
    return folder, manifest, tube


@pytest.fixture(scope="module")
def killed_batch(cases, tmp_path_factory):
    """Run the batch and SIGKILL the worker process running the slow case as soon as it starts."""
    _, manifest, _ = cases
    root = tmp_path_factory.mktemp("batch") / "root"
    process = subprocess.Popen(
        [str(EXECUTABLE), "batch", str(manifest), "--out", str(root), "--workers", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    marker = root / ".attempts" / f"{KILL_CASE}.json"
    killed_pid = None
    deadline = time.monotonic() + 300
    while killed_pid is None and time.monotonic() < deadline and process.poll() is None:
        try:
            killed_pid = json.loads(marker.read_text())["pid"]
        except (OSError, ValueError, KeyError):
            time.sleep(0.02)
    assert killed_pid is not None, "the slow case never started"
    with contextlib.suppress(OSError):
        WORKER_ENVIRON["environ"] = Path(f"/proc/{killed_pid}/environ").read_bytes()
    os.kill(killed_pid, signal.SIGKILL)
    _, stderr = process.communicate(timeout=600)
    summary = json.loads((root / "summary.json").read_text())
    return root, process.returncode, stderr, summary, killed_pid


def test_failures_are_isolated_and_recorded(killed_batch):
    root, returncode, stderr, summary, _ = killed_batch
    assert returncode == 1, stderr  # some case failed
    assert summary["cluster"] == {
        "scheduler": "local",
        "workers": 2,
        "memory_limit_per_worker_bytes": summary["cluster"]["memory_limit_per_worker_bytes"],
    }
    status = {case["id"]: case["status"] for case in summary["cases"]}
    assert status == {"tube": "done", KILL_CASE: "done", "ct": "done", "broken": "failed"}
    broken = next(case for case in summary["cases"] if case["id"] == "broken")
    assert "cannot read" in broken["error"] and "broken.nrrd" in broken["error"]
    assert "broken: cannot read" in stderr
    csv_lines = (root / "summary.csv").read_text().splitlines()
    assert csv_lines[0].startswith("id,status,error,attempts,seconds") and len(csv_lines) == 5
    # each good case is a complete run folder; nothing partial or bookkeeping is left behind
    for case_id in ("tube", KILL_CASE):
        assert sorted(p.name for p in (root / case_id).iterdir()) == ["centreline.vtp", "colon.vtp", "report.json"]
    assert (root / "ct" / "segmentation.nrrd").is_file()
    assert not (root / "broken").exists()
    assert sorted(p.name for p in root.iterdir()) == sorted(["ct", KILL_CASE, "summary.csv", "summary.json", "tube"])
    for case in summary["cases"]:
        if case["status"] == "done":
            assert case["triangles"] > 1000 and case["centreline_length_mm"] > 100
            assert case["folded_triangles"] is not None


@pytest.mark.skipif(memory.huge_page_environment({}) is None, reason="no glibc huge-page tunable on this machine")
def test_workers_start_with_huge_pages(killed_batch):
    assert "environ" in WORKER_ENVIRON, "the worker's environment could not be read"
    entries = WORKER_ENVIRON["environ"].decode().split("\0")
    tunables = [e for e in entries if e.startswith("GLIBC_TUNABLES=")]
    assert tunables and memory.HUGE_PAGE_TUNABLE in tunables[0].split("=", 1)[1].split(":")


def test_a_case_lost_with_its_worker_is_retried(killed_batch):
    root, _, _, summary, killed_pid = killed_batch
    slow = next(case for case in summary["cases"] if case["id"] == KILL_CASE)
    assert slow["status"] == "done" and slow["attempts"] == 2
    report = json.loads((root / KILL_CASE / "report.json").read_text())
    assert report["parameters"]["decimation"] == 0.6  # the manifest's override
    assert report["input"]["mode"] == "mask"  # decided from the voxels
    with pytest.raises(ProcessLookupError):
        os.kill(killed_pid, 0)


def test_an_immediate_rerun_skips_every_good_case(killed_batch, cases):
    root, *_ = killed_batch
    _, manifest, _ = cases
    before = {p: p.stat().st_mtime_ns for p in root.glob("*/*")}
    result = colontexture("batch", manifest, "--out", root, "--workers", "2", "--quiet", check_ok=False)
    assert result.returncode == 1  # the unreadable file fails again: it is not skipped
    summary = json.loads((root / "summary.json").read_text())
    assert summary["counts"] == {"done": 0, "skipped": 3, "failed": 1}
    assert {p: p.stat().st_mtime_ns for p in root.glob("*/*")} == before


def test_outputs_are_byte_identical_to_single_runs(killed_batch, cases, tmp_path):
    root, *_ = killed_batch
    folder, _, tube = cases
    colontexture(
        "run", folder / "tube.nrrd", "--mask", "--out", tmp_path / "tube", "--quiet",
        "--rectum", *tube["rectum_lps"], "--caecum", *tube["caecum_lps"],
    )  # fmt: skip
    colontexture("run", folder / "slow.nrrd", "--mask", "--out", tmp_path / KILL_CASE, "--quiet", "--decimation", 0.6)
    colontexture("run", folder / "ct.nrrd", "--out", tmp_path / "ct", "--quiet")
    for case_id, names in (
        ("tube", ["colon.vtp", "centreline.vtp"]),
        (KILL_CASE, ["colon.vtp", "centreline.vtp"]),
        ("ct", ["colon.vtp", "centreline.vtp", "segmentation.nrrd"]),
    ):
        for name in names:
            assert (root / case_id / name).read_bytes() == (tmp_path / case_id / name).read_bytes(), (case_id, name)
        batch_report = json.loads((root / case_id / "report.json").read_text())
        single_report = json.loads((tmp_path / case_id / "report.json").read_text())
        for report in (batch_report, single_report):
            del report["created_utc"], report["timings_s"], report["peak_rss_mb"]  # measurements of the run
            report.get("segmentation", {}).pop("timings_s", None)
        assert batch_report == single_report, case_id


def test_force_recomputes_and_a_clean_batch_exits_zero(cases, tmp_path):
    folder, _, tube = cases
    manifest = tmp_path / "one.csv"
    manifest.write_text(
        f"id,input,rectum,caecum\ntube,{folder / 'tube.nrrd'},{_points(tube, 'rectum')},{_points(tube, 'caecum')}\n"
    )
    root = tmp_path / "root"
    assert colontexture("batch", manifest, "--out", root, "--workers", "1", "--quiet").returncode == 0
    colontexture("batch", manifest, "--out", root, "--workers", "1", "--quiet", "--force")
    assert json.loads((root / "summary.json").read_text())["counts"] == {"done": 1, "skipped": 0, "failed": 0}


def test_bad_arguments_exit_2_before_any_work(cases, tmp_path):
    _, manifest, _ = cases
    bad_point = tmp_path / "bad.csv"
    bad_point.write_text("id,input,rectum\na,tube.nrrd,1 2\n")
    duplicate = tmp_path / "dup.csv"
    duplicate.write_text("id,input\na,x.nrrd\na,y.nrrd\n")
    parent = tmp_path / "parent.csv"
    parent.write_text("id,input\n..,x.nrrd\n")
    unknown = tmp_path / "unknown.csv"
    unknown.write_text('id,input,parameters\na,x.nrrd,"{""no_such_parameter"": 1}"\n')
    for args, fragment in (
        ((tmp_path / "missing.csv",), "does not exist"),
        ((bad_point,), "three numbers"),
        ((duplicate,), "unique"),
        ((parent,), "start with a letter"),
        ((unknown,), "unknown parameter(s) no_such_parameter"),
        ((manifest, "--workers", "0"), "at least 1"),
        ((manifest, "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"), "own workers"),
    ):
        out = tmp_path / "out"
        result = colontexture("batch", *args, "--out", out, check_ok=False)
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and fragment in lines[0], result.stderr
        assert not out.exists()


def test_a_folder_of_inputs_gives_one_case_per_file(cases):
    folder, *_ = cases
    found = read_cases(folder)
    assert [case.id for case in found] == ["broken", "ct", "ct_truth", "slow", "tube"]
    assert all(case.mode is None and case.rectum is None for case in found)


def test_workers_fit_the_largest_case_in_memory(cases):
    folder, *_ = cases
    one = [Case("ct", str(folder / "ct.nrrd"), "ct")] * 4
    gigabyte = 2.0**30
    assert local_workers(one, available_bytes=64 * gigabyte, cpus=2)[0] == 2  # capped by the cores
    assert local_workers(one, 3, available_bytes=64 * gigabyte, cpus=8)[0] == 3  # by --workers
    assert local_workers(one, available_bytes=1.5 * gigabyte, cpus=8) == (1, int(0.85 * 1.5 * gigabyte))
