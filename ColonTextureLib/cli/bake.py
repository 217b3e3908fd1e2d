"""``colontexture bake`` and ``colontexture report``: what a later command adds to a run folder, its
normal map and its visual quality report."""

from __future__ import annotations

import argparse
import sys
import time

from .common import RUN_FOLDER_HELP, add_bake_options, bake_options, path
from .render import ENDOSCOPIC_NEEDS_CENTRELINE

COMMANDS = ("bake", "report")


def add_parser(subparsers) -> None:
    """The ``bake`` and ``report`` commands' options."""
    bake = subparsers.add_parser(
        "bake",
        help="bake a run's normal map DIR/normal_map.png (the detail smoothing and decimation removed)",
        description=(
            "Bake the tangent-space normal map of the lumen's full-resolution surface onto DIR/colon.vtp, in a "
            "unique atlas over (U, V): DIR/normal_map.png, recorded in DIR/report.json as normal_map."
        ),
    )
    bake.add_argument("dir", type=path, help=RUN_FOLDER_HELP)
    add_bake_options(bake)

    report = subparsers.add_parser("report", help="write the visual quality report DIR/report.html of a run")
    report.add_argument("dir", type=path, help=RUN_FOLDER_HELP)


def run(args: argparse.Namespace) -> int:
    """The command ``args`` names: ``bake`` or ``report``."""
    return {"bake": _bake, "report": _report}[args.command](args)


def _bake(args: argparse.Namespace) -> int:
    from ..report import Report  # (imported here: --help stays fast)
    from ..runner import bake_run_folder  # (heavy: the normal map bake's VTK and SciPy)

    options = bake_options(args)
    start = time.perf_counter()
    written = bake_run_folder(args.dir, options)
    record = Report.read(args.dir).normal_map  # the record the bake just wrote
    sys.stderr.write(
        f"wrote {written}: {record['width']} x {record['height']} texels at {record['texel_mm']} mm, "
        f"{100 * record['hit_fraction']:.2f} % hit the full-resolution surface ({time.perf_counter() - start:.1f} s)\n"
    )
    return 0


def _report(args: argparse.Namespace) -> int:
    from ..evaluation.qc import write_qc_report  # (heavy: VTK rendering)
    from ..runfolder import RunFolder, record_outputs  # (imported here: --help stays fast)

    folder = RunFolder(args.dir)
    folder.surface()
    folder.centreline(ENDOSCOPIC_NEEDS_CENTRELINE)
    files = write_qc_report(args.dir, report=folder.report)
    record_outputs(args.dir, {file.name: file for file in files}, by="report")
    sys.stderr.write(f"wrote {files[0]}\n")
    return 0
