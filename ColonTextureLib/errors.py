"""Errors raised for input a user can fix (the CLI turns them into ``error: ...`` and exit 2)."""

from __future__ import annotations

__all__ = ["CancelledError", "InputError", "out_of_memory_message"]


class InputError(ValueError):
    """Bad input: unreadable file, empty or broken mask, endpoints outside the lumen, wrong units.

    The message is one line that says what to fix.
    """


class CancelledError(Exception):
    """A run stopped because its cancel callback asked it to; nothing was written or added."""


def out_of_memory_message(error: MemoryError) -> str:
    """What to say when a run ran out of memory: how much was asked for (when NumPy says), and what helps."""
    size = getattr(error, "_total_size", None)  # (NumPy's allocation failures carry the size they asked for)
    asked = f" (it needed {size / 2**30:.1f} GB more for one array)" if isinstance(size, (int, float)) else ""
    return (
        f"out of memory{asked}; process a smaller region with --roi X0 Y0 Z0 X1 Y1 Z1 (LPS mm), or the image "
        "resampled to a coarser grid"
    )
