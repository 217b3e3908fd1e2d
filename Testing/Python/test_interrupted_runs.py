"""Runs killed on the way: SIGTERM and SIGKILL during the computation and during the write.

After any kill the output folder holds either the old complete set or the new complete set, never
a mix, as its readers see it; what the kill left behind is cleaned up by the next run. The kill
"during the write" lands while the QC page is rendered into the staging folder (about 2 s with
``--report-html``): the test sends the signal as soon as that folder appears. The kill "during
the computation" is sent when the progress lines on a terminal say the centreline is done.
"""

from __future__ import annotations

import contextlib
import os
import pty
import select
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from ColonTextureLib.report import Report
from ColonTextureLib.runfolder import STAGING_PREFIX, read_complete_run
from ColonTextureLib.synthetic import phantoms

EXECUTABLE = Path(sys.executable).parent / "colontexture"
TIMEOUT_S = 120.0


@pytest.fixture(scope="module")
def old_run(tmp_path_factory):
    """A small tube and a complete run of it (the old set a killed run must not spoil)."""
    folder = tmp_path_factory.mktemp("killed")
    tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
    mask, _ = phantoms.write_phantom(tube, folder / "tube.nrrd")
    out = folder / "old"
    subprocess.run([str(EXECUTABLE), "run", str(mask), "--mask", "--out", str(out), "--quiet"], check=True)
    return mask, out


def _staging(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p.name.startswith(STAGING_PREFIX)] if folder.is_dir() else []


def _run_and_kill(command: list[str], out: Path, phase: str, signum: int) -> int:
    """Start ``command``, send ``signum`` at ``phase`` ("compute" or "write"), return its exit status."""
    leader, follower = pty.openpty()  # a terminal of no width: one line per finished stage
    environment = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    process = subprocess.Popen(
        command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=follower, env=environment
    )
    os.close(follower)
    seen, deadline = b"", time.monotonic() + TIMEOUT_S
    try:
        while process.poll() is None and time.monotonic() < deadline:
            if select.select([leader], [], [], 0.002)[0]:
                with contextlib.suppress(OSError):  # (the run has ended: the loop says so)
                    seen += os.read(leader, 4096)
            if (phase == "compute" and b"centreline" in seen) or (phase == "write" and _staging(out)):
                assert phase == "write" or not _staging(out)
                process.send_signal(signum)
                break
        else:
            pytest.fail(f"the run ended before the {phase} phase: {seen.decode(errors='replace')[-500:]}")
        return process.wait(timeout=TIMEOUT_S)
    finally:
        os.close(leader)
        if process.poll() is None:
            process.kill()


def _files(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir() if not p.name.startswith(".")}


@pytest.mark.parametrize("phase", ["compute", "write"])
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_a_killed_run_leaves_the_old_set_or_the_new_one(old_run, tmp_path, phase, signum):
    mask, old = old_run
    out = tmp_path / "out"
    shutil.copytree(old, out)
    before = Report.read(out)
    command = [str(EXECUTABLE), "run", str(mask), "--mask", "--out", str(out), "--report-html", "--decimation", "0.5"]
    status = _run_and_kill(command, out, phase, signum)
    assert status == (128 + signal.SIGTERM if signum == signal.SIGTERM else -signal.SIGKILL)
    if signum == signal.SIGTERM:  # handled like Ctrl-C: the run cleans up its own staging folder
        assert not _staging(out)
    # what a reader sees: one complete set, the old one or the new one, and nothing of the other
    seen = read_complete_run(out)
    assert seen in (before, Report.read(out))
    assert _files(out) == {*seen.outputs, "report.json"}
    if seen.created_utc == before.created_utc:
        assert seen == before and not (out / "report.html").exists()
    else:
        assert seen.parameters["decimation"] == 0.5 and (out / "report.html").is_file()
    assert not _staging(out) and not list(out.glob(".colontexture-*"))  # the reader cleaned up too
    assert not list(tmp_path.glob(".*"))
    # the next run into the folder completes and leaves nothing behind
    subprocess.run([*command[:-2], "--decimation", "0.6", "--quiet"], check=True)
    again = read_complete_run(out)
    assert again.parameters["decimation"] == 0.6 and _files(out) == {*again.outputs, "report.json"}
    assert not list(out.glob(".*")) and not list(tmp_path.glob(".*"))


def test_a_kill_during_the_write_is_cleaned_up_by_the_next_run(old_run, tmp_path):
    mask, old = old_run
    out = tmp_path / "out"
    shutil.copytree(old, out)
    command = [str(EXECUTABLE), "run", str(mask), "--mask", "--out", str(out), "--report-html"]
    assert _run_and_kill(command, out, "write", signal.SIGKILL) == -signal.SIGKILL
    assert _staging(out), "SIGKILL cannot clean up: its staging folder stays until the next run"
    subprocess.run([*command, "--quiet"], check=True)
    assert not list(out.glob(".*")) and (out / "report.html").is_file()
    assert _files(out) == {*read_complete_run(out).outputs, "report.json"}


def test_an_interrupted_wait_on_a_background_job_still_waits_for_it_when_cancelled():
    """A signal handler's exception in the middle of ``result()`` (Ctrl-C, SIGTERM): ``cancel`` then
    still waits for the job. Python 3.9-3.12's ``Thread.join`` takes an interrupted join's thread for
    ended, and a process that then exits under a running VTK filter corrupts its heap."""
    from ColonTextureLib.concurrency import Background

    abort, ended = threading.Event(), threading.Event()

    def work() -> None:
        while not abort.is_set():
            time.sleep(0.01)
        time.sleep(0.3)  # (a filter that ends some time after the abort: the running one finishes)
        ended.set()

    previous = signal.signal(signal.SIGALRM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt))
    try:
        job = Background(work, abort=abort, threaded=True)
        signal.setitimer(signal.ITIMER_REAL, 0.2)
        with pytest.raises(KeyboardInterrupt):
            job.result()
        job.cancel()
        assert ended.is_set(), "cancel returned while the job was still running"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def test_a_signal_between_a_jobs_registration_and_its_start_does_not_hang_the_handler(monkeypatch):
    """SIGTERM's handler stops every registered job (``stop_all``). Where it runs in ``Background``'s
    constructor after the job is registered and before its thread is started, it must not wait for
    that thread, which only the interrupted constructor could start."""
    from ColonTextureLib import concurrency

    start = threading.Thread.start

    def interrupted_start(thread) -> None:  # (the job's start: the handler runs first, and raises)
        if thread.name != "colontexture-sleep":
            return start(thread)
        concurrency.stop_all()
        raise KeyboardInterrupt

    outcome = []

    def construct() -> None:
        try:
            concurrency.Background(time.sleep, 0.0, abort=threading.Event(), threaded=True)
        except KeyboardInterrupt:
            outcome.append("interrupted")

    monkeypatch.setattr(threading.Thread, "start", interrupted_start)
    runner = threading.Thread(target=construct, daemon=True)  # (a hung one must not hold the test run)
    runner.start()
    runner.join(timeout=30)
    assert not runner.is_alive(), "stop_all waited for a job whose thread was never started"
    assert outcome == ["interrupted"]


REAL_COLON = Path(__file__).resolve().parents[3] / "shared" / "data" / "gca-edin-00090" / "mask.nrrd"


@pytest.mark.skipif(not REAL_COLON.is_file(), reason="needs ../shared/data/gca-edin-00090 (the shared real colon)")
def test_sigterm_at_several_points_of_a_real_colon_run_exits_143_every_time(old_run, tmp_path):
    """SIGTERM while the background mesh of a real colon's run (its full-grid surface, the longest
    mesh) runs beside the voxel stages and while the run waits on it: exit 143 with one line every
    time, never a signal death, and the old outputs intact."""
    out = tmp_path / "out"
    shutil.copytree(old_run[1], out)
    before = Report.read(out)
    command = [str(EXECUTABLE), "run", str(REAL_COLON), "--mask", "--out", str(out), "--surface-grid", "1"]
    for stage, delay in (("centreline", 0.0), ("handles", 0.0), ("handles", 0.5)):
        status, stderr = _terminate_after(command, stage, delay)
        assert status == 128 + signal.SIGTERM, f"after {stage} + {delay} s: status {status}: {stderr[-300:]}"
        assert stderr.strip().splitlines()[-1] == "error: terminated", stderr[-300:]
    assert read_complete_run(out) == before and not _staging(out)


def _terminate_after(command: list[str], stage: str, delay: float) -> tuple[int, str]:
    """Run ``command`` on a terminal, send SIGTERM ``delay`` s after ``stage``'s progress line."""
    leader, follower = pty.openpty()
    environment = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    process = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=follower,
                               env=environment)  # fmt: skip
    os.close(follower)
    seen, sent = b"", False
    deadline = time.monotonic() + TIMEOUT_S
    try:
        while time.monotonic() < deadline:  # (a run that hangs fails the test instead of holding it)
            if not sent and f"] {stage} ".encode() in seen:
                time.sleep(delay)
                process.send_signal(signal.SIGTERM)
                sent = True
            if select.select([leader], [], [], 0.002)[0]:
                try:
                    chunk = os.read(leader, 4096)
                except OSError:  # (the run has ended)
                    break
                if not chunk:
                    break
                seen += chunk
            elif process.poll() is not None:
                break
        return process.wait(timeout=max(deadline - time.monotonic(), 1.0)), seen.decode(errors="replace").replace(
            "\r", "\n"
        )
    finally:
        os.close(leader)
        if process.poll() is None:
            process.kill()


def test_the_temporary_files_of_a_killed_command_go_with_the_next_command_on_the_folder(old_run, tmp_path):
    """A bake killed while writing its map leaves ``.normal_map.partial-PID.png``; the next command
    that reads the folder removes it (its process is gone), and leaves a live process's alone."""
    out = tmp_path / "out"
    shutil.copytree(old_run[1], out)
    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    dead = out / f".normal_map.partial-{ended.pid}.png"
    live = out / f".normal_map.partial-{os.getpid()}.png"
    for leftover in (dead, live):
        leftover.write_bytes(b"\x89PNG half")
    read_complete_run(out)
    assert not dead.exists() and live.exists()
