"""glibc's malloc on transparent huge pages: the environment the command line starts itself with."""

from __future__ import annotations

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


@pytest.mark.parametrize("given", ["glibc.malloc.hugetlb=0", "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"])
def test_a_users_own_choice_is_kept(given):
    assert memory.huge_page_environment({"GLIBC_TUNABLES": given}) is None


PROBE = """
import os, sys
print('GLIBC_TUNABLES=' + os.environ.get('GLIBC_TUNABLES', ''), flush=True)
from ColonTextureLib.cli import entry
sys.argv = ['colontexture', '--version']
raise SystemExit(entry())
"""


@NEEDS_HUGE_PAGES
def test_command_starts_itself_again_with_the_tunable():
    result = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=without_tunables())
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    # the first start, then the same command again with the tunable, which runs it once
    assert lines[:2] == ["GLIBC_TUNABLES=", f"GLIBC_TUNABLES={memory.HUGE_PAGE_TUNABLE}"]
    assert lines[2:] == [f"colontexture {__import__('ColonTextureLib').__version__}"]


def test_command_keeps_a_users_opt_out():
    environ = {**without_tunables(), "GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}
    result = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=environ)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[0] == "GLIBC_TUNABLES=glibc.malloc.hugetlb=0"
    assert len(result.stdout.splitlines()) == 2  # started once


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
