"""What the commands share: the parser that fails in one line, argument types, the bake options,
and the lines a command prints about a run."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from .. import warning_table
from ..errors import InputError
from ..outputs import DEFAULT_MAX_SIZE, DEFAULT_TEXEL_MM, RAY_MM

RUN_FOLDER_HELP = "a folder written by 'colontexture run'"


NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


class Parser(argparse.ArgumentParser):
    """argparse that reports a bad command line as one ``error:`` line and exit status 2, and reads
    ``-1e3`` as a number (argparse alone takes it for an option: ``--lps -1e3 0 0`` would lack arguments)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = NEGATIVE_NUMBER  # (argparse's own matcher knows no exponents)

    def error(self, message: str):
        sys.stderr.write(f"error: {message} (see '{self.prog} --help')\n")
        raise SystemExit(2)


def path(text: str) -> Path:
    """A file or folder argument; an empty one (``--out ""``) is refused rather than read as the current folder."""
    if not text.strip():
        msg = "an empty path; give a file or folder name"
        raise argparse.ArgumentTypeError(msg)
    return Path(text)


def point(name: str) -> dict:
    """The options of an LPS point argument (``--rectum X Y Z``)."""
    return {"nargs": 3, "type": float, "metavar": ("X", "Y", "Z"), "help": f"{name} point in LPS millimetres"}


def add_bake_options(parser: argparse.ArgumentParser) -> None:
    """The normal map's bake options (``run --bake-normal-map`` and ``bake``)."""
    parser.add_argument(
        "--texel-mm",
        type=float,
        default=None,
        help=f"normal map: mm of wall per texel (default {DEFAULT_TEXEL_MM}, or the coarser texel at which the map "
        "fits --max-size; the texel used is in report.json)",
    )
    parser.add_argument(
        "--max-size",
        type=int,
        default=None,
        help=f"normal map: largest side in texels ({DEFAULT_MAX_SIZE}, what mobile and web GPUs take; raise it to "
        "allow more); with --texel-mm a larger map is refused",
    )
    parser.add_argument(
        "--ray-mm", type=float, default=None, help=f"normal map: ray reach either side of the mesh, mm ({RAY_MM})"
    )


BAKE_FLAGS = {"texel_mm": "--texel-mm", "max_size": "--max-size", "ray_mm": "--ray-mm"}


def given_bake_options(args: argparse.Namespace) -> list[str]:
    """The bake options given on the command line (``run`` refuses them without ``--bake-normal-map``)."""
    return [flag for name, flag in BAKE_FLAGS.items() if getattr(args, name) is not None]


def bake_options(args: argparse.Namespace):
    """The :class:`~ColonTextureLib.outputs.normal_map.BakeOptions` the command line gave."""
    from ..outputs.normal_map import BakeOptions  # (heavy: VTK and SciPy, only when baking)

    return BakeOptions(
        texel_mm=args.texel_mm,
        max_size=DEFAULT_MAX_SIZE if args.max_size is None else args.max_size,
        ray_mm=RAY_MM if args.ray_mm is None else args.ray_mm,
    )


def check_command_outputs(folder: Path, outputs, inputs: dict | None = None) -> None:
    """The rule of every command that writes from a run folder (:func:`ColonTextureLib.targets.check_outputs`):
    no output is one of the folder's own files, another input (``inputs``: ``{what: path}``) or another
    output, and a side file replaces only a file this tool wrote."""
    from ..targets import (  # (imported here: --help stays fast)
        check_outputs,
        recorded_outputs,
        run_folder_inputs,
        written_by_this_tool,
    )

    given = {what: Path(file) for what, file in (inputs or {}).items() if file is not None}
    recorded = recorded_outputs(folder)  # (the report read once for both)
    check_outputs(outputs, {**run_folder_inputs(folder, recorded), **given},
                  owned=written_by_this_tool(folder, recorded))  # fmt: skip


def print_warnings(report) -> None:
    """A run's warnings (also in its report.json), one ``warning:`` line each, even with --quiet."""
    for entry in report.warnings:
        code = warning_table.code_of(entry)
        sys.stderr.write(f"warning: {warning_table.message_of(entry)}" + (f" [{code}]" if code else "") + "\n")


def summary_line(what: str, report, seconds: float) -> None:
    """The one line a finished run prints: its size, centreline length and defects."""
    q = report.quality
    sys.stderr.write(
        f"wrote {what}: {report.counts['triangles']} triangles, centreline {report.centreline_length_mm:.0f} mm, "
        f"{q['folded_triangles']} folded, {q['tears']} tears ({seconds:.1f} s)\n"
    )


def record_later_outputs(folder: Path, files: dict, *, by: str) -> None:
    """Name files a later command wrote in the run's report (a run folder from before reports named outputs
    is left as it is)."""
    from ..runfolder import record_outputs  # (imported here: --help stays fast)

    try:
        record_outputs(folder, files, by=by)
    except (InputError, OSError) as error:  # a read-only or older run folder: the export itself succeeded
        sys.stderr.write(f"note: the files were written, but {folder}/report.json could not name them ({error})\n")
