"""``colontexture demo``: a synthetic CT colonography scan, textured and rendered, in one folder."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .common import path, print_warnings, summary_line
from .progress import progress
from .session import signalled

COMMANDS = ("demo",)

DEMO_SIZE, DEMO_SPACING = (288, 288, 256), (1.25, 1.25, 1.75)  # the default field of view, coarser
DEMO_FILES = ("ct.nrrd", "colon.png", "colon_two_texture.png", "endoscopic.png")


def add_parser(subparsers) -> None:
    """The ``demo`` command's options."""
    demo = subparsers.add_parser(
        "demo", help="build a synthetic CT colonography scan, run the whole pipeline, render it"
    )
    demo.add_argument(
        "--out",
        type=path,
        default=Path("colontexture-demo"),
        metavar="DIR",
        help="output folder (default ./colontexture-demo)",
    )
    demo.add_argument("--quiet", action="store_true", help="no progress output")


def run(args: argparse.Namespace) -> int:
    """Build the scan, run the pipeline on it and write the run folder with its CT and three renderings."""
    import SimpleITK as sitk  # (heavy: SimpleITK; --help stays fast)

    from ..outputs.render import render_png  # (heavy: VTK rendering)
    from ..pipeline import run as run_pipeline  # (heavy: the pipeline's VTK, SciPy and ITK)
    from ..request import CaseRequest  # (heavy: the request loads VTK and SciPy)
    from ..runfolder import (  # (imported here: --help stays fast)
        RUN_FILES,
        atomic_output_dir,
        prepare_output_folder,
        previous_outputs,
    )
    from ..runner import write_run  # (heavy: VTK and SciPy)
    from ..synthetic.ct_phantom import abdomen_phantom  # (heavy: SciPy)

    start = time.perf_counter()
    prepare_output_folder(args.out, [*RUN_FILES, "segmentation.nrrd", *DEMO_FILES])
    if not args.quiet:
        sys.stderr.write(
            f"building a synthetic CT colonography scan ({DEMO_SIZE[0]} x {DEMO_SIZE[1]} x {DEMO_SIZE[2]}, "
            f"{DEMO_SPACING[0]} x {DEMO_SPACING[1]} x {DEMO_SPACING[2]} mm, supine)...\n"
        )
    phantom = abdomen_phantom(size=DEMO_SIZE, spacing=DEMO_SPACING)
    result = run_pipeline(
        CaseRequest(
            phantom.mask,
            phantom.geometry,
            mode="ct",
            rectum=phantom.truth["rectum_lps"],
            caecum=phantom.truth["caecum_lps"],
            description="built-in synthetic CT colonography scan",
            progress=progress(not args.quiet),
            cancel=signalled,
        )
    )
    with atomic_output_dir(args.out, previous=previous_outputs) as staging:
        files = {"ct.nrrd": staging / "ct.nrrd"}
        sitk.WriteImage(phantom.geometry.to_sitk(phantom.mask), str(files["ct.nrrd"]), True)
        for name, options in (
            ("colon.png", {"texture": "checker", "method": "mirrored", "view": "outside"}),
            ("colon_two_texture.png", {"texture": "mucosa", "method": "two-texture"}),
            (
                "endoscopic.png",
                {"texture": "mucosa", "method": "two-texture", "view": "endoscopic", "v": 0.55,
                 "centreline": result.centreline_polydata},
            ),
        ):  # fmt: skip
            files[name] = render_png(result.surface, staging / name, **options)
        report = write_run(result, staging, extra=files)
    print_warnings(report)
    if not args.quiet:
        sys.stderr.write(
            f"wrote {args.out}/: ct.nrrd, segmentation.nrrd, colon.vtp, centreline.vtp, report.json, "
            f"colon.png (checkerboard on U1, V), colon_two_texture.png, endoscopic.png\n"
        )
        summary_line("the demo", report, time.perf_counter() - start)
    return 0
