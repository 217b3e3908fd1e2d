"""``colontexture run``: texture one colon segmentation or CT colonography scan into a run folder."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from ..errors import InputError
from ..parameters import Parameters, SegmentationParameters
from ..position import POSITIONS
from .common import add_bake_options, bake_options, given_bake_options, path, point, print_warnings, summary_line
from .progress import progress
from .session import signalled

COMMANDS = ("run",)


def add_parser(subparsers) -> None:
    """The ``run`` command's options, the pipeline's and the segmentation's parameters among them."""
    run = subparsers.add_parser(
        "run",
        help="texture a colon segmentation (--mask) or a CT colonography scan",
        description="Texture a colon: writes colon.vtp, centreline.vtp and report.json to DIR.",
    )
    run.add_argument("input", help="image file readable by SimpleITK (.nrrd, .nii.gz, .mha, ...) or a DICOM folder")
    run.add_argument("--out", required=True, type=path, metavar="DIR", help="output folder")
    run.add_argument("--mask", action="store_true", help="the input is a binary colon mask (nonzero = lumen)")
    run.add_argument("--rectum", **point("rectum"))
    run.add_argument("--caecum", **point("caecum"))
    run.add_argument(
        "--seed",
        action="append",
        nargs=3,
        type=float,
        default=[],
        metavar=("X", "Y", "Z"),
        help="extra point inside the colon (CT input; repeat for colons split by collapsed segments)",
    )
    run.add_argument(
        "--position",
        choices=POSITIONS,
        default=None,
        help="patient position for the vertical filter (CT input; default: the DICOM Patient Position, else supine)",
    )
    run.add_argument(
        "--roi",
        nargs=6,
        type=float,
        metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
        help="process only this LPS box (mm)",
    )
    run.add_argument("--closed", action="store_true", help="the lumen is a closed loop (torus phantom)")
    run.add_argument(
        "--label",
        type=int,
        default=None,
        metavar="N",
        help="with --mask: the label value of the lumen in a label map (default: every nonzero voxel)",
    )
    run.add_argument("--quiet", action="store_true", help="no progress output")
    run.add_argument("--report-html", action="store_true", help="also write the visual QC report DIR/report.html")
    run.add_argument(
        "--bake-normal-map",
        action="store_true",
        help="also bake DIR/normal_map.png, the fine surface detail smoothing and decimation removed (see 'bake')",
    )
    add_bake_options(run)
    _add_parameters(run)
    _add_segmentation_parameters(run)


def _add_parameters(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("pipeline parameters (all recorded in report.json)")
    for spec in dataclasses.fields(Parameters):
        flag = "--" + spec.name.replace("_", "-")
        unit = f" [{spec.metadata['unit']}]" if spec.metadata.get("unit") else ""
        help_text = f"{spec.metadata['help']}{unit} (default: {spec.default})"
        if isinstance(spec.default, bool):
            group.add_argument(
                flag, dest=spec.name, action=argparse.BooleanOptionalAction, default=None, help=help_text
            )
        else:
            group.add_argument(
                flag,
                dest=spec.name,
                type=type(spec.default),
                default=None,
                choices=spec.metadata.get("choices"),
                help=help_text,
            )


def _add_segmentation_parameters(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("CT segmentation parameters (CT input only; recorded in report.json)")
    for spec in dataclasses.fields(SegmentationParameters):
        unit = f" [{spec.metadata['unit']}]" if spec.metadata.get("unit") else ""
        group.add_argument(
            "--" + spec.name.replace("_", "-"),
            dest="seg_" + spec.name,
            type=type(spec.default),
            default=None,
            help=f"{spec.metadata['help']}{unit} (default: {spec.default})",
        )


def _parameters_from(args: argparse.Namespace):
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(Parameters) if getattr(args, f.name) is not None}
    return Parameters(**given)


def _segmentation_parameters_from(args: argparse.Namespace):
    given = {
        f.name: getattr(args, "seg_" + f.name)
        for f in dataclasses.fields(SegmentationParameters)
        if getattr(args, "seg_" + f.name) is not None
    }
    return SegmentationParameters(**given)


def _check_input_outside_the_run(given, out) -> None:
    """Refuse an input that is one of ``--out``'s own files: the new set replaces or removes them."""
    from ..targets import run_folder_inputs, same_file  # (imported here: --help stays fast)

    try:
        inputs = run_folder_inputs(out)
    except OSError:  # (a name too long, a folder not readable: the run's own folder check says which)
        return
    for what, file in inputs.items():
        if Path(given).is_file() and same_file(Path(given), file):
            msg = f"the input '{given}' is one of --out's own files ({what}); the run replaces or removes it"
            raise InputError(msg)


def run(args: argparse.Namespace) -> int:
    """Texture the input into ``--out``; its warnings and, unless ``--quiet``, a summary line on stderr."""
    from ..request import CaseRequest  # (heavy: the request loads VTK and SciPy; --help stays fast)
    from ..runner import run_to_folder  # (heavy: the pipeline's VTK, SciPy and ITK; --help stays fast)

    start = time.perf_counter()
    if not args.bake_normal_map and given_bake_options(args):
        msg = f"{', '.join(given_bake_options(args))}: for the normal map; add --bake-normal-map (or use 'bake')"
        raise InputError(msg)
    _check_input_outside_the_run(args.input, args.out)
    bake = bake_options(args) if args.bake_normal_map else None
    request = CaseRequest(
        args.input,
        mode="mask" if args.mask else "ct",
        rectum=args.rectum,
        caecum=args.caecum,
        seeds=args.seed,
        position=args.position,
        closed=args.closed,
        roi=args.roi,
        label=args.label,
        parameters=_parameters_from(args),
        segmentation_parameters=_segmentation_parameters_from(args),
        progress=progress(not args.quiet),
        cancel=signalled,
    )
    report = run_to_folder(request, args.out, report_html=args.report_html, bake=bake)
    print_warnings(report)
    if not args.quiet:
        summary_line(f"{args.out}/colon.vtp", report, time.perf_counter() - start)
    return 0
