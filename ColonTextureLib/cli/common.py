"""What the commands share: the parser that fails in one line, argument types, the bake options,
and the lines a command prints about a run."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .. import warning_table
from ..errors import InputError
from ..outputs import DEFAULT_MAX_SIZE, DEFAULT_TEXEL_MM, RAY_MM

RUN_FOLDER_HELP = "a folder written by 'colontexture run'"


class Parser(argparse.ArgumentParser):
    """argparse that reports a bad command line as one ``error:`` line and exit status 2."""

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
        default=DEFAULT_TEXEL_MM,
        help=f"normal map: mm of wall per texel ({DEFAULT_TEXEL_MM})",
    )
    parser.add_argument(
        "--max-size",
        type=int,
        default=DEFAULT_MAX_SIZE,
        help=f"normal map: largest side in texels, a larger map is refused ({DEFAULT_MAX_SIZE})",
    )
    parser.add_argument(
        "--ray-mm", type=float, default=RAY_MM, help=f"normal map: ray reach either side of the mesh, mm ({RAY_MM})"
    )


def bake_options(args: argparse.Namespace):
    """The :class:`~ColonTextureLib.outputs.normal_map.BakeOptions` the command line gave."""
    from ..outputs.normal_map import BakeOptions  # (heavy: VTK and SciPy, only when baking)

    return BakeOptions(texel_mm=args.texel_mm, max_size=args.max_size, ray_mm=args.ray_mm)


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
