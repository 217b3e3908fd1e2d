"""``colontexture unfold``: the virtual dissection, a run's colon wall unfolded into one image at a fixed scale."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..markers import place_markers, read_markers
from ..parameters import DEPTH_MM, PIXEL_MM
from ..targets import Output
from .common import RUN_FOLDER_HELP, check_command_outputs, path, record_later_outputs

COMMANDS = ("unfold",)

RECORDED_CT = "<recorded>"  # --ct given without a file: the CT path the run's report.json records
RELIEF_NEEDS_CENTRELINE = "which the relief is lit from; give --ct, or run the case again"


def add_parser(subparsers) -> None:
    """The ``unfold`` command's options: the images, the CT and how it is sampled, the markers."""

    unfold = subparsers.add_parser(
        "unfold",
        help="the virtual dissection: the colon wall unfolded into one image at a fixed scale",
        description=(
            "Unfold a run's colon wall into one image: columns around the colon (one column is --pixel-mm of wall "
            "at the mean circumference), rows along the centreline (one row is --pixel-mm), rectum at the top, "
            "the local stretch in a side strip. With --ct, the CT sampled on the wall; without, the wall's relief "
            "lit from the centreline."
        ),
    )
    unfold.add_argument("dir", type=path, help=RUN_FOLDER_HELP)
    unfold.add_argument("--png", required=True, type=path, metavar="FILE", help="the annotated image (PNG)")
    unfold.add_argument(
        "--nrrd", type=path, metavar="FILE", help="also the values as a 2D NRRD (mm spacing, pixel->(U, V))"
    )
    unfold.add_argument(
        "--ct", nargs="?", const=RECORDED_CT, default=None, metavar="CT",
        help="the CT the run came from (a file or DICOM folder; alone: the path report.json records)",
    )  # fmt: skip
    unfold.add_argument("--pixel-mm", type=float, default=PIXEL_MM, help=f"pixel size [mm] (default {PIXEL_MM})")
    unfold.add_argument(
        "--depth-mm", type=float, default=DEPTH_MM,
        help=f"with --ct: depth into the wall the CT is sampled over, along the normal [mm] (default {DEPTH_MM})",
    )  # fmt: skip
    unfold.add_argument(
        "--projection", choices=("max", "mean"), default="max", help="with --ct: max or mean over the depth"
    )
    unfold.add_argument(
        "--window", nargs=2, type=float, default=None, metavar=("LEVEL", "WIDTH"),
        help="with --ct: display window in HU (default -200 1500, a CT colonography window)",
    )  # fmt: skip
    unfold.add_argument("--markers", type=path, metavar="FILE", help="markers JSON (LPS or U, V) to draw")


def run(args: argparse.Namespace) -> int:
    """Write the unfolded image (and its values) and name them in the run's report."""
    from ..outputs import dissection  # (heavy: VTK and SciPy)
    from ..runfolder import RunFolder  # (imported here: --help stays fast)
    from ..unfold import CT_WINDOW_HU, unfold  # (heavy: VTK and SciPy)

    targets = _check_arguments(args)
    markers = read_markers(args.markers) if args.markers is not None else []
    folder = RunFolder(args.dir)
    folder.surface()
    line = folder.centreline(RELIEF_NEEDS_CENTRELINE) if args.ct is None else None
    chart = folder.chart()
    ct = _read_ct(folder, args.ct) if args.ct is not None else None
    placed = place_markers(chart, markers) if markers else []
    image = unfold(chart, centreline=line, ct=ct, pixel_mm=args.pixel_mm, depth_mm=args.depth_mm,
                   projection=args.projection)  # fmt: skip
    what = f"CT, {image.projection} over {image.depth_mm:g} mm into the wall" if ct is not None else "relief"
    title = f"{args.dir.name or args.dir}: unfolded ({what}), {image.pixel_mm:g} mm / pixel"
    window = tuple(args.window) if args.window is not None else CT_WINDOW_HU
    rgb = dissection.compose_png(image, markers=placed, window=window, title=title)
    _write_both(args, rgb, image)
    written = {str(target): target for _, target in targets}
    record_later_outputs(args.dir, written, by="unfold")
    rows, columns = image.shape
    sys.stderr.write(f"wrote {args.png} ({columns} x {rows} pixels, {image.pixel_mm:g} mm / pixel, {what})\n")
    return 0


def _check_arguments(args: argparse.Namespace) -> list[tuple[str, Path]]:
    """The files to write, each with its option, once they and the options are found sound."""
    targets = [("--png", args.png), *([("--nrrd", args.nrrd)] if args.nrrd is not None else [])]
    if args.nrrd is not None and args.nrrd.suffix.lower() != ".nrrd":
        msg = f"--nrrd writes NRRD: give a FILE ending in .nrrd, got '{args.nrrd}'"
        raise InputError(msg)
    check_command_outputs(args.dir, [Output(target, flag) for flag, target in targets],
                          {"the CT": _ct_path(args), "the markers file": args.markers})  # fmt: skip
    if args.ct is None and (args.window is not None):
        msg = "--window is for the CT; give --ct"
        raise InputError(msg)
    if args.window is not None and not (np.all(np.isfinite(args.window)) and args.window[1] > 0):
        msg = f"--window needs a finite level and a positive width, got {args.window}"
        raise InputError(msg)
    return targets


def _ct_path(args: argparse.Namespace) -> Path | None:
    """The CT file ``--ct`` reads: the one given, or the one the run's report.json records."""
    from ..report import Report  # (imported here: --help stays fast)

    if args.ct is None:
        return None
    if args.ct != RECORDED_CT:
        return Path(args.ct)
    try:
        recorded = Report.read(args.dir).input.path
    except InputError:  # (the run folder is refused, with its reason, when it is read)
        return None
    return Path(recorded) if recorded else None


def _read_ct(folder, given: str):
    """The CT of ``--ct``: the file given, or the one report.json records; a different file than the
    run's (by checksum) is a warning."""
    image, warning = folder.ct(None if given == RECORDED_CT else given)
    if warning is not None:
        sys.stderr.write(f"warning: {warning}\n")
    return image


def _write_both(args: argparse.Namespace, rgb, image) -> None:
    """The PNG and, when asked, the NRRD: both files or neither."""
    from ..files import atomic_file  # (imported here: --help stays fast)
    from ..outputs import dissection  # (heavy: VTK and SciPy)
    from ..outputs.textures import write_png  # (imported here: --help stays fast)

    with contextlib.ExitStack() as stack:
        png = stack.enter_context(atomic_file(args.png))
        args.png.parent.mkdir(parents=True, exist_ok=True)
        write_png(rgb, png)
        if args.nrrd is not None:
            args.nrrd.parent.mkdir(parents=True, exist_ok=True)
            nrrd = stack.enter_context(atomic_file(args.nrrd))
            dissection.write_nrrd(image, nrrd)
