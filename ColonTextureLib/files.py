"""Files as bytes: their checksums, and writing one so that an existing file is never left half written.

A leaf module (only :mod:`ColonTextureLib.errors` below it): the report, the readers and the run
folder all name files by these checksums.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Iterator
from pathlib import Path

from .errors import InputError

__all__ = ["atomic_file", "input_sha256"]


def input_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file, or of a folder's files in name order (a DICOM series)."""
    path = Path(path)
    digest = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for name in files:
        if path.is_dir():
            digest.update(name.relative_to(path).as_posix().encode())
        with open(name, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); on success it replaces ``path``, on
    failure it is removed, so an existing file is never left truncated or half written."""
    path = Path(path)
    if path.is_dir():
        msg = f"'{path}' is a folder; give a file name"
        raise InputError(msg)
    temporary = path.with_name(f".{path.stem}.partial-{os.getpid()}{''.join(path.suffixes[-1:])}")
    try:
        yield temporary
        if not temporary.is_file() or temporary.stat().st_size == 0:  # (VTK's writers only log a failure)
            msg = f"could not write '{path}'; check that its folder exists and is writable"
            raise InputError(msg)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
