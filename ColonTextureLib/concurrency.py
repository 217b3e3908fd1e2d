"""Background jobs: a stage's call run in a thread of its own beside the stages that follow.

:class:`Background` runs one call in a thread and hands back its result or its error;
:func:`lower_thread_priority` lowers a thread's priority so that such a job takes only the CPU the
voxel stages' threads leave idle. The voxel stages' own thread pool is
:class:`ColonTextureLib.arrays.Threads`.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading

from . import compat

__all__ = ["BACKGROUND_NICE", "Background", "lower_thread_priority", "stop_all"]

BACKGROUND_NICE = 10  # niceness of the background thread (Linux): it takes the cores the voxel stages leave

START_POLL_S = 0.05  # a wait's check whether the job's thread has started at all
START_WITHIN_S = 1.0  # a thread being started has its identity by then
_RUNNING: set[Background] = set()  # jobs whose thread has not ended (stop_all; no lock: a signal handler reads it)


def lower_thread_priority() -> None:
    """Lower the calling thread's priority (Linux: a thread is a task of its own there), so a background
    stage takes only the CPU the voxel stages' threads leave idle, and all of it when they wait for it."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError):  # not permitted here: the thread keeps the caller's priority
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), BACKGROUND_NICE)


class Background:
    """``function(*args)`` in a thread of its own; :meth:`result` waits for it and re-raises its error.

    VTK's filters release the GIL, so a VTK stage runs on the second core beside NumPy and SciPy
    work on the first. Not a daemon: a thread still inside VTK when the interpreter shuts down
    corrupts the heap (a failed run's exit aborted), so a run that fails or is cancelled calls
    :meth:`cancel`, which sets ``abort`` (the mesh stops as its running filter ends) and waits.
    Where VTK holds the GIL (:data:`ColonTextureLib.compat.VTK_RELEASES_GIL`, what ``threaded=None``
    reads), nothing runs until :meth:`result`, which then calls ``function`` itself, and
    :meth:`cancel` drops the call unmade. ``threaded=True`` runs it in a thread whatever VTK does
    (NumPy and SciPy work); ``low`` runs the thread at :data:`BACKGROUND_NICE` (``False`` for work
    the caller will soon wait on).
    """

    def __init__(
        self, function, *args, abort: threading.Event | None = None, threaded: bool | None = None, low: bool = True
    ) -> None:
        self._value = None
        self._error: BaseException | None = None
        self._call = None
        self._abort = abort
        self._ended = threading.Event()  # set as the call returns or raises: what every wait waits on
        if not (compat.VTK_RELEASES_GIL if threaded is None else threaded):
            self._call, self._thread = (function, args), None
            return

        def target() -> None:
            if low:  # (at the lower priority: it takes the cores the caller's work leaves)
                lower_thread_priority()
            try:
                self._value = function(*args)
            except BaseException as error:  # handed to the caller by result()
                self._error = error
            finally:
                _RUNNING.discard(self)
                self._ended.set()

        self._thread = threading.Thread(target=target, name=f"colontexture-{function.__name__}")
        _RUNNING.add(self)
        self._thread.start()

    def _wait(self) -> None:
        # Not Thread.join alone: on Python 3.9-3.12 a join that a signal handler's exception interrupts
        # marks the thread ended while it still runs, so every later join returns at once, and the
        # interpreter then shuts down under a running VTK filter (heap corruption, a signal death).
        waited = 0.0
        while not self._ended.wait(START_POLL_S):
            waited += START_POLL_S
            if self._thread.ident is None and waited >= START_WITHIN_S:
                # never started: the signal's handler (stop_all) ran in __init__ between the job's
                # registration and its thread's start, which only this thread could make
                _RUNNING.discard(self)
                return
        self._thread.join()

    def stop(self) -> None:
        """Set ``abort`` and wait for the thread to end (its result or error then reads as usual)."""
        if self._abort is not None:
            self._abort.set()
        if self._thread is not None:
            self._wait()

    def cancel(self) -> None:
        """Stop the call (at its next check of ``abort``) and wait for it, discarding its result and any error."""
        self.stop()
        self._value = self._error = self._call = None

    def result(self):
        """The call's value (made here where it was deferred), or its error raised again."""
        if self._call is not None:
            function, args = self._call
            self._call = None
            return function(*args)
        self._wait()
        if self._error is not None:
            raise self._error
        return self._value


def stop_all() -> None:
    """Stop every job whose thread still runs and wait for each (see :meth:`Background.stop`).

    Called by the command line's signal handler before the interruption unwinds the main thread, so
    that no VTK filter still runs when the interpreter shuts down.
    """
    for job in list(_RUNNING):
        job.stop()
