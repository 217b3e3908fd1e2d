"""What a command may write: every output it was given and every side file those imply (an OBJ's
MTL and textures, a marker atlas), checked against the command's inputs and against what is
already there, before any work.

The rule, for every command that writes: an output is never the same file as one of the command's
inputs (the run folder's own files, the CT, the markers, the manifest) or as another output of the
same command; a side file the user did not name replaces only a file this tool wrote (one that a
``report.json`` names, with the same sha256). Paths are compared as the file system sees them:
symbolic links resolved, and hard links by their inode where the files exist.
"""

from __future__ import annotations

import contextlib
import glob
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError
from .files import input_sha256
from .report import REPORT_NAME, Report
from .runfolder import check_output_file, remove_dead_partials

__all__ = ["Output", "check_outputs", "recorded_outputs", "run_folder_inputs", "same_file", "written_by_this_tool"]


@dataclass(frozen=True)
class Output:
    """One file a command will write: its path, how messages call it, and whether the user named it."""

    path: Path
    flag: str  # "--glb", or "the MTL beside --obj" for a side file
    named: bool = True  # False: a side file whose name the tool chose
    content: str | None = None  # outputs with the same content (a texture two exports share) may share a file


def check_outputs(
    outputs: Iterable[Output],
    inputs: Mapping[str, Path],
    *,
    owned: Callable[[Path], bool] = lambda _: False,
) -> None:
    """Refuse, before any work, outputs that would destroy an input, each other, or a user's file.

    Parameters
    ----------
    outputs
        Every file the command will write, side files included.
    inputs
        ``{what it is (in words): path}`` of every file the command reads.
    owned
        Whether an existing side file was written by this tool (:func:`written_by_this_tool`).

    Raises
    ------
    InputError
        One line naming the output and what it would replace.
    """
    seen: list[Output] = []
    for output in outputs:
        if output.named:
            check_output_file(output.path, output.flag)
        elif output.path.is_dir():
            msg = f"'{output.path}' ({output.flag}) is a folder; move it or choose another name"
            raise InputError(msg)
        for what, path in inputs.items():
            if path is not None and same_file(output.path, path):
                named = "" if str(path) == str(output.path) else f" '{path}'"
                msg = f"{output.flag} '{output.path}' is {what}{named}; writing would destroy it: choose another name"
                raise InputError(msg)
        for other in seen:
            if same_file(output.path, other.path) and (output.content is None or output.content != other.content):
                msg = f"{other.flag} and {output.flag} name the same file '{output.path}'; give each its own name"
                raise InputError(msg)
        if not output.named and (output.path.exists() or output.path.is_symlink()) and not owned(output.path):
            msg = (f"'{output.path}' ({output.flag}) exists and was not written by colontexture; move it or "
                   "choose another name")  # fmt: skip
            raise InputError(msg)
        seen.append(output)
    for output in seen:  # what a killed command left beside its outputs (atomic_file's temporary twins)
        with contextlib.suppress(OSError):
            remove_dead_partials(output.path.parent, f".{glob.escape(output.path.stem)}.partial-*")


def same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` are one file: the same inode where both exist, else the same real path."""
    try:
        if os.path.lexists(a) and os.path.lexists(b):
            return os.path.samefile(a, b)
    except OSError:  # (a dangling link: compared by its real path below)
        pass
    return os.path.realpath(a) == os.path.realpath(b)


def recorded_outputs(folder: Path) -> dict | None:
    """The ``outputs`` a run folder's ``report.json`` names (None where it has no readable report);
    read once and handed to :func:`run_folder_inputs` and :func:`written_by_this_tool`."""
    try:
        return Report.read(folder).outputs
    except InputError:
        return None


def run_folder_inputs(folder: Path, outputs: dict | None = ...) -> dict[str, Path]:
    """The files of a run folder that its commands read: ``report.json`` and every output it names
    there (``outputs``: :func:`recorded_outputs`, read here when not given)."""
    folder = Path(folder)
    outputs = recorded_outputs(folder) if outputs is ... else outputs
    inputs = {f"the run folder's {REPORT_NAME}": folder / REPORT_NAME}
    if outputs is None:
        return inputs
    for name in outputs:
        if not Path(name).is_absolute():
            inputs[f"the run folder's {name}"] = folder / name
    for name in ("colon.vtp", "centreline.vtp", "segmentation.nrrd", "normal_map.png", "report.html", "ct.nrrd"):
        inputs.setdefault(f"the run folder's {name}", folder / name)
    return inputs


def written_by_this_tool(folder: Path, outputs: dict | None = ...) -> Callable[[Path], bool]:
    """The ``owned`` test of :func:`check_outputs` for a command on run folder ``folder``: a file its
    ``report.json`` names among its outputs (by its absolute path, or inside the folder) with the
    sha256 it has now (``outputs``: :func:`recorded_outputs`, read here when not given)."""
    outputs = recorded_outputs(folder) if outputs is ... else outputs
    outputs = outputs or {}

    def owned(path: Path) -> bool:
        absolute = Path(path).absolute()
        keys = [str(absolute)]
        with contextlib.suppress(ValueError):  # (outside the folder: named by its absolute path only)
            keys.append(str(absolute.relative_to(Path(folder).absolute())))
        for key in keys:
            record = outputs.get(key)
            if isinstance(record, dict) and absolute.is_file() and record.get("sha256") == input_sha256(absolute):
                return True
        return False

    return owned
