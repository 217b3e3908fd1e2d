"""How the process's large buffers are backed (glibc's ``malloc`` and transparent huge pages), and
its peak resident memory as the operating system counts it (:func:`peak_resident_mb`).

NumPy asks the kernel for transparent huge pages for its own large arrays (``madvise``). The
buffers that ITK, VTK and SciPy's SuperLU allocate come from ``malloc``, and glibc asks for huge
pages only when the process starts with ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` (glibc 2.35 and
later, on a kernel whose huge pages are ``madvise`` or ``always``). A large run touches many times
its peak in fresh memory over its course, and the kernel hands fresh memory over several times
faster in huge pages than in 4 KiB ones (the measurements are ``benchmarks/core.py --huge-pages
on|off``, quoted on the performance page). Which blocks are allocated, and when they are freed, is
the same either way; the outputs are the same bytes.

glibc reads the tunable only when a process starts. The command line therefore starts itself
once more with it (:func:`restart_with_huge_pages`), and batch workers are started with it. A
script that calls the library sets it for its own interpreter:
``GLIBC_TUNABLES=glibc.malloc.hugetlb=1 python script.py``. Slicer starts its own process, so it
runs without it.

This module imports only the standard library; the command line calls it before it reads or
writes anything.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping

__all__ = [
    "HUGE_PAGE_TUNABLE",
    "huge_page_environment",
    "peak_resident_mb",
    "restart_with_huge_pages",
    "without_huge_pages",
]

HUGE_PAGE_TUNABLE = "glibc.malloc.hugetlb=1"
_TUNABLE_NAME = HUGE_PAGE_TUNABLE.split("=")[0]
_GLIBC_WITH_TUNABLE = (2, 35)
_THP_SETTING = "/sys/kernel/mm/transparent_hugepage/enabled"
# set in the restarted process: it never restarts again, even where glibc drops the tunable
# (a secure-mode process: setuid, or file capabilities)
_RESTARTED = "COLONTEXTURE_HUGE_PAGES_RESTARTED"


def _glibc_version() -> tuple[int, int] | None:
    try:
        name, version = os.confstr("CS_GNU_LIBC_VERSION").split()  # "glibc 2.36"
        major, minor = version.split(".")[:2]
        return (int(major), int(minor)) if name == "glibc" else None
    except (AttributeError, OSError, ValueError):  # not glibc (musl, macOS, Windows)
        return None


def _huge_pages_on_request() -> bool:
    """Whether the kernel gives transparent huge pages to the memory that asks (``madvise``) or all."""
    try:
        with open(_THP_SETTING) as setting:
            chosen = setting.read()
    except OSError:
        return False
    return "[madvise]" in chosen or "[always]" in chosen


def _name(entry: str) -> str:
    """The tunable an entry of ``GLIBC_TUNABLES`` sets (``name=value``)."""
    return entry.split("=")[0].strip()


def huge_page_environment(environ: Mapping[str, str] | None = None) -> dict[str, str] | None:
    """``environ`` with glibc's huge-page tunable added, or None where it would change nothing.

    None: not Linux with glibc 2.35 or later, the kernel gives no huge pages on request, or
    ``GLIBC_TUNABLES`` already sets ``glibc.malloc.hugetlb`` (a user's own choice, ``=0`` included,
    is kept). Other tunables are kept, and the huge-page tunable is added after them.

    Parameters
    ----------
    environ
        The environment to extend (default: this process's).

    Returns
    -------
    dict or None
        The new environment.

    Examples
    --------
    >>> huge_page_environment({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}) is None
    True
    """
    environ = dict(os.environ if environ is None else environ)
    tunables = environ.get("GLIBC_TUNABLES", "")
    if _TUNABLE_NAME in map(_name, tunables.split(":")) or not sys.platform.startswith("linux"):
        return None
    version = _glibc_version()
    if version is None or version < _GLIBC_WITH_TUNABLE or not _huge_pages_on_request():
        return None
    environ["GLIBC_TUNABLES"] = f"{tunables}:{HUGE_PAGE_TUNABLE}" if tunables else HUGE_PAGE_TUNABLE
    return environ


def without_huge_pages(environ: Mapping[str, str]) -> dict[str, str]:
    """``environ`` as a process started without the huge-page tunable sees it (others kept).

    Examples
    --------
    >>> without_huge_pages({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"})
    {'GLIBC_TUNABLES': 'glibc.malloc.arena_max=2'}
    """
    environ = dict(environ)
    kept = [entry for entry in environ.get("GLIBC_TUNABLES", "").split(":") if entry and _name(entry) != _TUNABLE_NAME]
    environ["GLIBC_TUNABLES"] = ":".join(kept)
    return environ


def _own_command() -> list[str] | None:
    """The command line that started this interpreter, to run again: only a script file or a
    ``-m`` module (None for ``-c``, standard input, an interactive session, or an unknown start)."""
    if not sys.executable or sys.flags.interactive:
        return None
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    module = spec.name if spec is not None and spec.name else None
    script = sys.argv[0] if sys.argv and os.path.isfile(sys.argv[0]) else None
    if module is None and script is None:  # (-c, -, or an embedding interpreter)
        return None
    if getattr(sys, "orig_argv", None):  # (Python 3.10 and later: the interpreter's own options too)
        return [sys.executable, *sys.orig_argv[1:]]
    if module is not None:  # python -m package.module
        module = module[: -len(".__main__")] if module.endswith(".__main__") else module
        return [sys.executable, "-m", module, *sys.argv[1:]]
    return [sys.executable, *sys.argv]  # a script (the console script's wrapper)


def restart_with_huge_pages() -> None:
    """Run this process's own command again with :data:`HUGE_PAGE_TUNABLE`, where it would help.

    Called first by the command line, before anything is read or written; returns where nothing
    changes (see :func:`huge_page_environment`) or the command cannot be run again. The new
    process has the same process id, standard streams and arguments, and finds the tunable set.
    """
    if os.environ.get(_RESTARTED):
        return
    environ = huge_page_environment()
    command = _own_command()
    if environ is None or command is None:
        return
    environ[_RESTARTED] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, command, environ)
    except OSError:  # (the interpreter cannot be run again: go on as it is)
        return


def _high_water_mark_kib() -> int | None:
    """``VmHWM`` of ``/proc/self/status`` (KiB), None where there is none."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def peak_resident_mb() -> float | None:
    """The peak resident memory of this process and of its children, as the operating system counts
    it (MB of 2**20 bytes): the largest of ``ru_maxrss`` of the process, of its waited-for children
    and ``VmHWM``. None where the system keeps none (Windows).

    Unlike a sampler it misses no short peak; it is the process's peak since it started (in
    Slicer, the application's), what ``/usr/bin/time -v`` reports as its maximum resident set.

    Examples
    --------
    >>> peak_resident_mb() is None or peak_resident_mb() > 1.0
    True
    """
    try:
        import resource  # (POSIX only: not on Windows)
    except ImportError:
        return None
    # ru_maxrss is in KiB on Linux and in bytes on macOS
    unit = 1.0 / 2**20 if sys.platform == "darwin" else 1.0 / 2**10
    peaks = [resource.getrusage(who).ru_maxrss * unit for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    high_water = _high_water_mark_kib()
    if high_water is not None:
        peaks.append(high_water / 2**10)
    return round(max(peaks), 1)
