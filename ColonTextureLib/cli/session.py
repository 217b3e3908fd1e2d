"""What holds around every command: the exit status of each failure, SIGINT and SIGTERM, and the
libraries' own output kept off the terminal.

Exit status: 0 on success, 2 on bad input or arguments (one ``error: ...`` line on stderr), 1 on an
unexpected failure, 128 + the signal's number when interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import warnings
from collections.abc import Callable, Iterator

from ..errors import CancelledError, InputError, out_of_memory_message
from . import progress

_SIGNALLED: list[int] = []  # SIGINT or SIGTERM received during this command


def execute(handler: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run one command's ``handler``: its exit status, each failure as one ``error:`` line."""
    _SIGNALLED.clear()
    handled = (signal.SIGINT, signal.SIGTERM)
    previous = {signum: signal.signal(signum, _interrupt) for signum in handled} if _main_thread() else {}
    try:
        with library_output_captured(verbose=getattr(args, "verbose", False)):
            return handler(args)
    except InputError as error:
        progress.abort_all()
        sys.stderr.write(f"error: {error}\n")
        return 2
    except MemoryError as error:
        progress.abort_all()
        sys.stderr.write(f"error: {out_of_memory_message(error)}\n")
        return 2
    except (KeyboardInterrupt, CancelledError) as interruption:
        progress.abort_all()
        signum = _SIGNALLED[0] if _SIGNALLED else signal.SIGINT
        if isinstance(interruption, CancelledError) and not _SIGNALLED:
            sys.stderr.write(f"error: unexpected failure (cancelled: {interruption}); please report it\n")
            return 1
        sys.stderr.write(f"error: {'terminated' if signum == signal.SIGTERM else 'interrupted'}\n")
        return 128 + signum
    except Exception as error:
        progress.abort_all()
        sys.stderr.write(f"error: unexpected failure ({type(error).__name__}: {error}); please report it\n")
        return 1
    finally:
        progress.forget_all()
        for signum, handler_before in previous.items():
            signal.signal(signum, handler_before)


@contextlib.contextmanager
def library_output_captured(*, verbose: bool) -> Iterator[None]:
    """Keep what the libraries print (VTK, ITK, GDCM and MetaIO on the native stderr, Python warnings)
    off the terminal, so an error stays one line; ``verbose`` prints it after the command.

    The native stderr (file descriptor 2) goes to a temporary file; Python's ``sys.stderr``, when it
    is that descriptor, is moved to a copy of the real one, so the command's own lines still show.
    """
    import tempfile  # (imported here: --help stays fast)

    notes: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    original = sys.stderr
    with tempfile.TemporaryFile() as capture, warnings.catch_warnings():
        os.dup2(capture.fileno(), 2)
        try:
            if original.fileno() == 2:
                sys.stderr = open(os.dup(saved), "w", buffering=1, errors="backslashreplace")  # noqa: SIM115
        except (AttributeError, OSError, ValueError):  # (a test's captured stream has no descriptor)
            pass
        warnings.showwarning = lambda message, category, *rest, **kw: notes.append(f"{category.__name__}: {message}")
        try:
            yield
        finally:
            if sys.stderr is not original:
                sys.stderr.close()
                sys.stderr = original
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            native = capture.read().decode(errors="replace").strip()
            if verbose and (native or notes):
                details = "\n".join([*notes, native]).strip()
                sys.stderr.write(f"library output (--verbose):\n{details}\n")


def _interrupt(signum, frame) -> None:
    """SIGINT and SIGTERM: stop and clean up (staging folders go), as Ctrl-C does.

    Background jobs are stopped first (:func:`ColonTextureLib.concurrency.stop_all`), before the
    interruption unwinds anything. The interruption is raised where the program is; where that is
    inside a library's callback (VTK and ITK swallow exceptions there), the run's cancel check
    (:func:`signalled`) stops it at the next check.
    """
    _SIGNALLED.append(signum)
    running = sys.modules.get("ColonTextureLib.concurrency")  # (not loaded yet: no job to stop)
    if running is not None:
        running.stop_all()
    raise KeyboardInterrupt


def signalled() -> bool:
    """The cancel callback of the command's runs: True once SIGINT or SIGTERM arrived."""
    return bool(_SIGNALLED)


def _main_thread() -> bool:
    import threading  # (imported here: --help stays fast)

    return threading.current_thread() is threading.main_thread()
