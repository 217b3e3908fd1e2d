"""glibc's malloc on transparent huge pages: the environment the command line starts itself with."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from ColonTextureLib import memory

CAN_USE = memory.huge_page_environment({}) is not None
NEEDS_HUGE_PAGES = pytest.mark.skipif(
    not CAN_USE, reason="not Linux with glibc >= 2.35 and transparent huge pages on request (madvise or always)"
)


def without_tunables() -> dict:
    return {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}


@NEEDS_HUGE_PAGES
def test_tunable_is_added_after_the_users_own():
    environ = memory.huge_page_environment({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2", "HOME": "/x"})
    assert environ == {"GLIBC_TUNABLES": f"glibc.malloc.arena_max=2:{memory.HUGE_PAGE_TUNABLE}", "HOME": "/x"}
    assert memory.huge_page_environment({})["GLIBC_TUNABLES"] == memory.HUGE_PAGE_TUNABLE


def test_without_huge_pages_drops_only_that_tunable():
    assert memory.without_huge_pages({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1", "HOME": "/x"}) == {
        "GLIBC_TUNABLES": "",
        "HOME": "/x",
    }
    given = {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1:glibc.malloc.tcache_count=0"}
    assert memory.without_huge_pages(given) == {
        "GLIBC_TUNABLES": "glibc.malloc.arena_max=2:glibc.malloc.tcache_count=0"
    }


@pytest.mark.parametrize("given", ["glibc.malloc.hugetlb=0", "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"])
def test_a_users_own_choice_is_kept(given):
    assert memory.huge_page_environment({"GLIBC_TUNABLES": given}) is None


PROBE = """
import os, sys
print('GLIBC_TUNABLES=' + os.environ.get('GLIBC_TUNABLES', ''), flush=True)
from ColonTextureLib.cli import entry
raise SystemExit(entry())
"""


def run_probe(tmp_path, environ: dict, *, as_code: bool = False) -> list[str]:
    """The probe run as a script file (as the console script runs), or as ``python -c``."""
    script = tmp_path / "probe.py"
    script.write_text(PROBE)
    command = [sys.executable, "-c", PROBE] if as_code else [sys.executable, str(script)]
    command.append("--version")
    result = subprocess.run(command, capture_output=True, text=True, env=environ)
    assert result.returncode == 0, result.stderr
    return result.stdout.splitlines()


VERSION = f"colontexture {__import__('ColonTextureLib').__version__}"  # (the parser's own name)


@NEEDS_HUGE_PAGES
def test_command_starts_itself_again_with_the_tunable(tmp_path):
    lines = run_probe(tmp_path, without_tunables())
    # the first start, then the same command again with the tunable, which runs it once
    assert lines == ["GLIBC_TUNABLES=", f"GLIBC_TUNABLES={memory.HUGE_PAGE_TUNABLE}", VERSION]


@NEEDS_HUGE_PAGES
def test_command_never_restarts_twice_nor_what_it_cannot_run_again(tmp_path):
    # a process glibc ran in secure mode drops the tunable: the restarted one must not restart again
    restarted = {**without_tunables(), "COLONTEXTURE_HUGE_PAGES_RESTARTED": "1"}
    assert run_probe(tmp_path, restarted) == ["GLIBC_TUNABLES=", VERSION]
    # python -c (or standard input) cannot be run again as it was: it runs on as it is
    assert run_probe(tmp_path, without_tunables(), as_code=True) == ["GLIBC_TUNABLES=", VERSION]


def test_command_keeps_a_users_opt_out(tmp_path):
    environ = {**without_tunables(), "GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}
    assert run_probe(tmp_path, environ) == ["GLIBC_TUNABLES=glibc.malloc.hugetlb=0", VERSION]  # started once


@NEEDS_HUGE_PAGES
def test_library_batch_workers_start_with_the_tunable_and_the_users_own(monkeypatch):
    # a script calling the library's batch (no restarted command above it), with a tunable of its own
    from ColonTextureLib import batch

    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.arena_max=8")
    with batch._cluster([], 1, None) as (client, _, _):
        seen = list(client.run(lambda: os.environ.get("GLIBC_TUNABLES")).values())
    assert seen == [f"glibc.malloc.arena_max=8:{memory.HUGE_PAGE_TUNABLE}"]
    assert os.environ["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=8"  # this process's as it was


# an ITK image of 128 MiB, zero-filled by ITK's own malloc'd buffer, and the process's huge pages
ITK_BUFFER = """
import SimpleITK as sitk
image = sitk.Image(512, 512, 128, sitk.sitkUInt32)
with open('/proc/self/smaps_rollup') as smaps:
    huge = [line for line in smaps if line.startswith('AnonHugePages:')][0]
print(int(huge.split()[1]) // 1024)
"""


@NEEDS_HUGE_PAGES
def test_itk_buffers_are_on_huge_pages_with_the_tunable():
    def huge_mib(environ: dict) -> int:
        result = subprocess.run([sys.executable, "-c", ITK_BUFFER], capture_output=True, text=True, env=environ)
        assert result.returncode == 0, result.stderr
        return int(result.stdout.split()[-1])

    assert huge_mib(memory.huge_page_environment(without_tunables())) >= 120
    assert huge_mib({**without_tunables(), "GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}) < 16


PEAK_CHILD = """
import json, sys, numpy as np
from ColonTextureLib import memory, progress
timer = progress.StageTimer()
with timer("short peak"):
    block = np.ones(400 * 2**20 // 8)  # touched at once and freed: a peak between two samples
    del block
print(json.dumps({"total": memory.peak_resident_mb(), "stage": timer.peak_rss_mb.get("short peak")}))
"""


@pytest.mark.skipif(
    not (sys.platform.startswith("linux") and os.path.exists("/usr/bin/time")), reason="needs GNU time on Linux"
)
def test_peak_resident_memory_is_the_os_measure():
    """The process's peak as GNU time reports it (within 5 %), however short, never below a stage's sample."""
    run = subprocess.run(
        ["/usr/bin/time", "-v", sys.executable, "-c", PEAK_CHILD], capture_output=True, text=True, check=True,
        env={**without_tunables(), "PYTHONPATH": os.pathsep.join(sys.path)},
    )  # fmt: skip
    reported = json.loads(run.stdout.strip().splitlines()[-1])
    line = next(line for line in run.stderr.splitlines() if "Maximum resident set size" in line)
    time_mb = int(line.split()[-1]) / 1024
    assert time_mb > 400  # the block was resident
    assert abs(reported["total"] - time_mb) <= 0.05 * time_mb
    assert reported["stage"] is None or reported["stage"] <= reported["total"]


def test_peak_counts_the_children():
    """A child's peak, once waited for, is part of the process tree's."""
    size_mb = int(memory.peak_resident_mb()) + 200  # more than this process has ever held
    child = f"import numpy as np; block = np.ones({size_mb} * 2**20 // 8); print(block.sum() > 0)"
    subprocess.run([sys.executable, "-c", child], check=True, capture_output=True, env=without_tunables())
    assert memory.peak_resident_mb() >= size_mb
