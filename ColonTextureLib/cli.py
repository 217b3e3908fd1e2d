"""The ``colontexture`` command: a thin front end over :mod:`ColonTextureLib.pipeline`.

Exit status: 0 on success, 2 on bad input or arguments (one ``error: ...`` line on stderr),
1 on an unexpected failure. Nothing partial is ever left in an output folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .errors import InputError

OUTPUT_FILES = ("colon.vtp", "centreline.vtp", "report.json")


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad command line as one ``error:`` line and exit status 2."""

    def error(self, message: str):
        sys.stderr.write(f"error: {message} (see '{self.prog} --help')\n")
        raise SystemExit(2)


def _point(name: str):
    return {"nargs": 3, "type": float, "metavar": ("X", "Y", "Z"), "help": f"{name} point in LPS millimetres"}


def _add_parameters(parser: argparse.ArgumentParser) -> None:
    from .pipeline import Parameters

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


def _parameters_from(args: argparse.Namespace):
    from .pipeline import Parameters

    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(Parameters) if getattr(args, f.name) is not None}
    return Parameters(**given)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="colontexture", description="Seam-free texture coordinates for colon surface meshes.")
    parser.add_argument("--version", action="version", version=f"colontexture {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = commands.add_parser(
        "run",
        help="texture a colon segmentation (--mask) or a CT colonography scan",
        description="Texture a colon: writes colon.vtp, centreline.vtp and report.json to DIR.",
    )
    run.add_argument("input", help="image file readable by SimpleITK (.nrrd, .nii.gz, .mha, ...) or a DICOM folder")
    run.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    run.add_argument("--mask", action="store_true", help="the input is a binary colon mask (nonzero = lumen)")
    run.add_argument("--rectum", **_point("rectum"))
    run.add_argument("--caecum", **_point("caecum"))
    run.add_argument("--closed", action="store_true", help="the lumen is a closed loop (torus phantom)")
    run.add_argument("--quiet", action="store_true", help="no progress output")
    run.add_argument("--report-html", action="store_true", help="also write the visual QC report DIR/report.html")
    _add_parameters(run)

    phantom = commands.add_parser("phantom", help="write an analytic phantom mask and its truth JSON")
    phantom.add_argument("kind", choices=("torus", "tube"))
    phantom.add_argument("--out", required=True, type=Path, metavar="FILE", help="mask file (.nrrd, .nii.gz, .mha)")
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

    demo = commands.add_parser("demo", help="run the whole pipeline on a built-in phantom and render a picture")
    demo.add_argument(
        "--out",
        type=Path,
        default=Path("colontexture-demo"),
        metavar="DIR",
        help="output folder (default ./colontexture-demo)",
    )
    demo.add_argument("--quiet", action="store_true", help="no progress output")
    render = commands.add_parser(
        "render",
        help="render a run's colon.vtp off screen to a PNG",
        description="Render DIR/colon.vtp with the two-texture shading (or another method).",
    )
    render.add_argument("dir", type=Path, help="a folder written by 'colontexture run'")
    render.add_argument("--png", required=True, type=Path, metavar="FILE", help="output PNG")
    render.add_argument(
        "--method",
        default="two-texture",
        choices=("two-texture", "single", "mirrored", "naive"),
        help="shading: the paper's two textures, the seam-free single texture, or a baseline",
    )
    render.add_argument("--texture", default="mucosa", choices=("mucosa", "checker", "strips"))
    render.add_argument("--view", default="outside", choices=("outside", "endoscopic"))
    render.add_argument("--v", type=float, default=0.3, help="endoscopic camera position along the colon, 0..1")
    render.add_argument("--size", nargs=2, type=int, default=(800, 600), metavar=("W", "H"))

    report = commands.add_parser("report", help="write the visual quality report DIR/report.html of a run")
    report.add_argument("dir", type=Path, help="a folder written by 'colontexture run'")

    export = commands.add_parser("export", help="write simulator files (glTF binary, OBJ) from a run's colon.vtp")
    export.add_argument("dir", type=Path, help="a folder written by 'colontexture run'")
    export.add_argument("--glb", type=Path, metavar="FILE", help="glTF 2.0 binary with both texture-coordinate sets")
    export.add_argument("--obj", type=Path, metavar="FILE", help="OBJ + MTL with one UV set (repeating texture)")
    export.add_argument("--texture", default="mucosa", choices=("mucosa", "checker", "strips"))
    export.add_argument("--repeats", type=float, default=None, help="texture repeats along V (default: from the mesh)")
    return parser


def _read_run(folder: Path, *, centreline: bool = False):
    from .io import read_polydata

    colon = folder / "colon.vtp"
    if not colon.is_file():
        msg = f"'{folder}' has no colon.vtp; give a folder written by 'colontexture run'"
        raise InputError(msg)
    surface = read_polydata(colon)
    if surface.GetPointData().GetTCoords() is None:
        msg = f"'{colon}' has no texture coordinates"
        raise InputError(msg)
    if not centreline:
        return surface, None
    line = folder / "centreline.vtp"
    if not line.is_file():
        msg = f"'{folder}' has no centreline.vtp, which the endoscopic view needs"
        raise InputError(msg)
    return surface, read_polydata(line)


def _cmd_render(args: argparse.Namespace) -> int:
    from .render import render_png

    if not 0.0 <= args.v <= 1.0:
        msg = f"--v must be between 0 and 1, got {args.v}"
        raise InputError(msg)
    if min(args.size) < 16 or max(args.size) > 8192:
        msg = f"--size must be between 16 and 8192 pixels, got {args.size}"
        raise InputError(msg)
    surface, line = _read_run(args.dir, centreline=args.view == "endoscopic")
    args.png.parent.mkdir(parents=True, exist_ok=True)
    render_png(
        surface,
        args.png,
        method=args.method,
        texture=args.texture,
        view=args.view,
        v=args.v,
        size=tuple(args.size),
        centreline=line,
    )
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from .qc import write_qc_report

    _read_run(args.dir, centreline=True)
    if not (args.dir / "report.json").is_file():
        msg = f"'{args.dir}' has no report.json"
        raise InputError(msg)
    path = write_qc_report(args.dir)
    sys.stderr.write(f"wrote {path}\n")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .export import write_glb, write_obj

    if args.glb is None and args.obj is None:
        msg = "say what to write: --glb FILE and/or --obj FILE"
        raise InputError(msg)
    if args.repeats is not None and args.repeats <= 0:
        msg = "--repeats must be positive"
        raise InputError(msg)
    surface, _ = _read_run(args.dir)
    if args.glb is not None:
        args.glb.parent.mkdir(parents=True, exist_ok=True)
        write_glb(surface, args.glb, texture=args.texture, v_repeats=args.repeats)
    if args.obj is not None:
        args.obj.parent.mkdir(parents=True, exist_ok=True)
        write_obj(surface, args.obj, texture=args.texture, v_repeats=args.repeats)
    return 0


class _StageProgress:
    """A bar per stage on a terminal: stage name, bar and elapsed time (nothing when piped)."""

    def __init__(self, enabled: bool, stages) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self.stages = list(stages)
        self.bar = None

    def __call__(self, stage: str, fraction: float) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        if fraction <= 0.0:
            index = self.stages.index(stage) + 1 if stage in self.stages else 0
            self.bar = tqdm(
                total=1.0,
                desc=f"[{index}/{len(self.stages)}] {stage:<14}",
                file=sys.stderr,
                leave=True,
                bar_format="{desc} |{bar:24}| {elapsed}",
                ncols=60,
                mininterval=0.2,
            )
        elif self.bar is not None:
            self.bar.update(min(fraction, 1.0) - self.bar.n)
            if fraction >= 1.0:
                self.bar.close()
                self.bar = None

    def abort(self) -> None:
        """Clear the bar of a stage that failed, so the error line stands alone."""
        if self.bar is not None:
            self.bar.leave = False
            self.bar.close()
            self.bar = None


_PROGRESS: list[_StageProgress] = []


def _progress(enabled: bool, stages) -> _StageProgress:
    bar = _StageProgress(enabled, stages)
    _PROGRESS.append(bar)
    return bar


def _write_outputs(result, folder: Path) -> None:
    from .io import write_json, write_polydata

    write_polydata(result.surface, folder / "colon.vtp")
    write_polydata(result.centreline_polydata, folder / "centreline.vtp")
    write_json(result.report, folder / "report.json")


def _cmd_run(args: argparse.Namespace) -> int:
    from .io import atomic_output_dir, image_to_array, input_sha256, read_image
    from .pipeline import STAGES, texture_mask

    if args.out.exists() and not args.out.is_dir():
        msg = f"--out '{args.out}' exists and is not a folder"
        raise InputError(msg)
    parameters = _parameters_from(args)
    image = read_image(args.input)
    array, geometry = image_to_array(image)
    if not args.mask:
        values = np.unique(array[:: max(1, array.shape[0] // 8)])
        if values.size <= 2 and values.min() >= 0:
            msg = "the input holds only the values {} - it looks like a binary mask; add --mask".format(
                ", ".join(f"{v:g}" for v in values)
            )
            raise InputError(msg)
        msg = "CT input is not supported yet; pass a binary colon mask with --mask"
        raise InputError(msg)
    progress = _progress(not args.quiet, STAGES)
    start = time.perf_counter()
    result = texture_mask(
        array,
        geometry,
        rectum=args.rectum,
        caecum=args.caecum,
        closed=args.closed,
        parameters=parameters,
        progress=progress,
    )
    result.report["input"].update(
        {"path": str(Path(args.input).absolute()), "sha256": input_sha256(args.input), "mode": "mask"}
    )
    with atomic_output_dir(args.out) as staging:
        _write_outputs(result, staging)
        if args.report_html:
            from .qc import write_qc_report

            write_qc_report(staging, lumen=result.lumen, lumen_geometry=result.lumen_geometry)
    if not args.quiet:
        q = result.report["quality"]
        sys.stderr.write(
            f"wrote {args.out}/colon.vtp: {result.report['counts']['triangles']} triangles, "
            f"centreline {result.report['centreline_length_mm']:.0f} mm, {q['folded_triangles']} folded, "
            f"{q['tears']} tears ({time.perf_counter() - start:.1f} s)\n"
        )
    return 0


def _cmd_phantom(args: argparse.Namespace) -> int:
    from . import phantoms

    name = args.out.name.lower()
    if not name.endswith((".nrrd", ".nii.gz", ".nii", ".mha", ".mhd", ".nhdr")):
        msg = f"--out must end in .nrrd, .nii.gz, .mha or .mhd, got '{args.out.name}'"
        raise InputError(msg)
    if min(args.spacing) <= 0:
        msg = "--spacing must be positive millimetres"
        raise InputError(msg)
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


def _cmd_demo(args: argparse.Namespace) -> int:
    from . import phantoms
    from .io import atomic_output_dir
    from .pipeline import STAGES, texture_mask
    from .render import render_png

    if not args.quiet:
        sys.stderr.write("building the colon-like tube phantom (0.7 x 0.7 x 1.0 mm)...\n")
    tube = phantoms.tube_phantom()
    progress = _progress(not args.quiet, STAGES)
    result = texture_mask(
        tube.mask, tube.geometry, rectum=tube.truth["rectum_lps"], caecum=tube.truth["caecum_lps"], progress=progress
    )
    result.report["input"].update({"path": "built-in colon-like tube phantom", "mode": "mask"})
    with atomic_output_dir(args.out) as staging:
        phantoms.write_phantom(tube, staging / "phantom.nrrd")
        _write_outputs(result, staging)
        render_png(result.surface, staging / "colon.png", texture="checker", method="mirrored", view="outside")
    if not args.quiet:
        sys.stderr.write(f"wrote {args.out}/colon.vtp, centreline.vtp, report.json and colon.png\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handlers = {
        "run": _cmd_run,
        "phantom": _cmd_phantom,
        "demo": _cmd_demo,
        "render": _cmd_render,
        "export": _cmd_export,
        "report": _cmd_report,
    }
    try:
        return handlers[args.command](args)
    except InputError as error:
        _clear_progress()
        sys.stderr.write(f"error: {error}\n")
        return 2
    except KeyboardInterrupt:
        _clear_progress()
        sys.stderr.write("error: interrupted\n")
        return 130
    except Exception as error:
        _clear_progress()
        sys.stderr.write(f"error: unexpected failure ({type(error).__name__}: {error}); please report it\n")
        return 1
    finally:
        _PROGRESS.clear()


def _clear_progress() -> None:
    for bar in _PROGRESS:
        bar.abort()


if __name__ == "__main__":
    raise SystemExit(main())
