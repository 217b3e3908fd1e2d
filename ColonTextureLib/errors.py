"""Errors raised for input a user can fix (the CLI turns them into ``error: ...`` and exit 2)."""

from __future__ import annotations

__all__ = ["CancelledError", "InputError"]


class InputError(ValueError):
    """Bad input: unreadable file, empty or broken mask, endpoints outside the lumen, wrong units.

    The message is one line that says what to fix.
    """


class CancelledError(Exception):
    """A run stopped because its cancel callback asked it to; nothing was written or added."""
