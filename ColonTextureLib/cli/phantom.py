"""``colontexture phantom``: write an analytic phantom (torus, tube, synthetic abdominal CT) and its truth."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from ..errors import InputError
from ..position import POSITIONS
from .common import path

COMMANDS = ("phantom",)


def add_parser(subparsers) -> None:
    """The ``phantom`` command's options: the kind, the file, and each kind's shape."""
    phantom = subparsers.add_parser("phantom", help="write an analytic phantom mask and its truth JSON")
    phantom.add_argument("kind", choices=("torus", "tube", "abdomen"))
    phantom.add_argument("--out", required=True, type=path, metavar="FILE", help="mask file (.nrrd, .nii.gz, .mha)")
    phantom.add_argument(
        "--spacing",
        nargs=3,
        type=float,
        default=(0.7, 0.7, 1.0),
        metavar=("SX", "SY", "SZ"),
        help="voxel size in mm (default 0.7 0.7 1.0)",
    )
    phantom.add_argument("--ring-radius", type=float, default=60.0, help="torus ring radius [mm] (default 60)")
    phantom.add_argument("--tube-radius", type=float, default=15.0, help="torus tube radius [mm] (default 15)")
    phantom.add_argument(
        "--radius-range",
        nargs=2,
        type=float,
        default=(10.0, 25.0),
        metavar=("MIN", "MAX"),
        help="colon-like tube radius range [mm] (default 10 25)",
    )
    phantom.add_argument(
        "--size",
        nargs=3,
        type=int,
        default=(512, 512, 450),
        metavar=("NX", "NY", "NZ"),
        help="abdomen grid size in voxels (default 512 512 450)",
    )
    phantom.add_argument(
        "--position",
        choices=POSITIONS,
        default="supine",
        help="abdomen patient position: where the tagged fluid pools (default supine)",
    )
    phantom.add_argument("--seed", type=int, default=0, help="abdomen noise and anatomy seed (default 0)")


def run(args: argparse.Namespace) -> int:
    """Write the phantom mask and its truth JSON (an abdomen: its CT, truth lumen and endpoints)."""
    from ..synthetic import phantoms  # (heavy: SciPy)

    name = args.out.name.lower()
    if not name.endswith((".nrrd", ".nii.gz", ".nii", ".mha", ".mhd", ".nhdr")):
        msg = f"--out must end in .nrrd, .nii.gz, .mha or .mhd, got '{args.out.name}'"
        raise InputError(msg)
    if min(args.spacing) <= 0:
        msg = "--spacing must be positive millimetres"
        raise InputError(msg)
    if args.kind == "abdomen":
        return _write_abdomen(args)
    try:
        if args.kind == "torus":
            phantom = phantoms.torus_phantom(
                spacing=tuple(args.spacing), ring_radius_mm=args.ring_radius, tube_radius_mm=args.tube_radius
            )
        else:
            phantom = phantoms.tube_phantom(spacing=tuple(args.spacing), radius_range_mm=tuple(args.radius_range))
    except ValueError as error:
        raise InputError(str(error)) from error
    mask_path, truth_path = phantoms.write_phantom(phantom, args.out)
    sys.stderr.write(f"wrote {mask_path} ({int(phantom.mask.sum())} lumen voxels) and {truth_path}\n")
    return 0


def _write_abdomen(args: argparse.Namespace) -> int:
    import SimpleITK as sitk  # (heavy: SimpleITK)

    from ..synthetic.ct_phantom import abdomen_phantom  # (heavy: SciPy)

    if min(args.size) < 32 or int(np.prod(args.size)) > 400_000_000:
        msg = "--size must be at least 32 voxels per axis and at most 400 million voxels in all"
        raise InputError(msg)
    phantom = abdomen_phantom(
        size=tuple(args.size), spacing=tuple(args.spacing), position=args.position, seed=args.seed
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    stem = args.out.name.split(".")[0]
    truth_path = args.out.with_name(stem + "_truth.nrrd")
    sitk.WriteImage(phantom.geometry.to_sitk(phantom.mask), str(args.out), True)
    sitk.WriteImage(phantom.geometry.to_sitk(phantom.truth["lumen_mask"]), str(truth_path), True)
    info = {k: v for k, v in phantom.truth.items() if k not in ("lumen_mask", "fluid_mask")}
    info["geometry"] = phantom.geometry.to_dict()
    json_path = args.out.with_name(stem + ".json")
    json_path.write_text(json.dumps(info, indent=1), encoding="utf-8")
    sys.stderr.write(f"wrote {args.out} (CT), {truth_path} (truth lumen) and {json_path} (endpoints)\n")
    return 0
