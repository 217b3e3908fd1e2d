"""One stage timer for every stage and sub-step: times it, reports progress, honours cancel.

``progress(stage, fraction)`` is called with 0 when a stage starts and 1 when it ends; a timer
made for the sub-steps of one stage (``parent=``) reports the parent stage's fraction instead.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable, Iterator

from .errors import CancelledError

__all__ = ["Progress", "StageTimer", "resident_mb"]

MEMORY_SAMPLE_S = 0.02  # how often a stage's resident memory is sampled for its peak


def resident_mb() -> float | None:
    """The process's resident memory now (MB), from ``/proc/self/statm``; None where there is none."""
    try:
        with open("/proc/self/statm", "rb") as statm:
            pages = int(statm.read().split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


class _PeakMemory:
    """Samples :func:`resident_mb` in a daemon thread until :meth:`stop`, which returns the largest seen."""

    def __init__(self) -> None:
        self.peak = resident_mb()
        self._done = threading.Event()
        self._thread = None
        if self.peak is not None:
            self._thread = threading.Thread(target=self._sample, name="colontexture-memory", daemon=True)
            self._thread.start()

    def _sample(self) -> None:
        while not self._done.wait(MEMORY_SAMPLE_S):
            self.peak = max(self.peak, resident_mb() or 0.0)

    def stop(self) -> float | None:
        if self._thread is None:
            return None
        self._done.set()
        self._thread.join()
        return round(max(self.peak, resident_mb() or 0.0), 1)


Progress = Callable[[str, float], None]


class StageTimer:
    """``with timer("surface"): ...`` times the stage into ``timer.timings`` (s) and reports it.

    Parameters
    ----------
    progress
        ``progress(stage, fraction)`` or None.
    cancel
        Called before each stage and at :meth:`check`; True raises :class:`~ColonTextureLib.errors.CancelledError`.
    parent
        For the sub-steps of one stage: ``with timer("diffusion", 0.6)`` reports ``(parent, 0.6)`` when it ends.
    """

    def __init__(self, progress: Progress | None = None, cancel: Callable[[], bool] | None = None, *, parent=None):
        self.progress = progress
        self.cancel = cancel
        self.parent = parent
        self.timings: dict[str, float] = {}
        self.peak_rss_mb: dict[str, float] = {}  # each stage's largest resident memory (Linux; top-level stages)

    def check(self) -> None:
        """Raise :class:`CancelledError` if the cancel callback says so."""
        if self.cancel is not None and self.cancel():
            msg = "cancelled"
            raise CancelledError(msg)

    def within(self, stage: str, start: float = 0.0, end: float = 1.0) -> Callable[[float], None]:
        """A callback for the inside of a long stage: ``report(f)`` says ``f`` (0..1) of it is done
        (mapped onto ``start..end`` of the stage) and raises :class:`CancelledError` if cancel says so."""

        def report(fraction: float) -> None:
            self.check()
            if self.progress:
                self.progress(self.parent or stage, start + (end - start) * min(max(fraction, 0.0), 0.999))

        return report

    @contextlib.contextmanager
    def __call__(self, name: str, fraction: float = 1.0) -> Iterator[None]:
        self.check()
        if self.progress and self.parent is None:
            self.progress(name, 0.0)
        start = time.perf_counter()
        memory = _PeakMemory() if self.parent is None else None
        try:
            yield
        finally:
            peak = memory.stop() if memory is not None else None
        self.timings[name] = round(time.perf_counter() - start, 3)
        if peak is not None:
            self.peak_rss_mb[name] = peak
        if self.progress:
            self.progress(self.parent or name, fraction if self.parent else 1.0)
