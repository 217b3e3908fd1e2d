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


def _add_segmentation_parameters(parser: argparse.ArgumentParser) -> None:
    from .segmentation import SegmentationParameters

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


def _segmentation_parameters_from(args: argparse.Namespace):
    from .segmentation import SegmentationParameters

    given = {
        f.name: getattr(args, "seg_" + f.name)
        for f in dataclasses.fields(SegmentationParameters)
        if getattr(args, "seg_" + f.name) is not None
    }
    return SegmentationParameters(**given)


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
        choices=("supine", "prone", "left-decubitus", "right-decubitus"),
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
    run.add_argument("--quiet", action="store_true", help="no progress output")
    run.add_argument("--report-html", action="store_true", help="also write the visual QC report DIR/report.html")
    _add_parameters(run)
    _add_segmentation_parameters(run)

    phantom = commands.add_parser("phantom", help="write an analytic phantom mask and its truth JSON")
    phantom.add_argument("kind", choices=("torus", "tube", "abdomen"))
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

    demo = commands.add_parser("demo", help="build a synthetic CT colonography scan, run the whole pipeline, render it")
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
    """A bar per stage on a terminal: stage name, bar and elapsed time (nothing when piped).

    On a terminal too narrow for a bar (or reporting no width), one plain line per finished stage.
    """

    def __init__(self, enabled: bool, stages) -> None:
        import shutil

        self.enabled = enabled and sys.stderr.isatty()
        self.stages = list(stages)
        self.bar = None
        self.started = 0.0
        self.plain = shutil.get_terminal_size(fallback=(0, 0)).columns < 40

    def _label(self, stage: str) -> str:
        index = self.stages.index(stage) + 1 if stage in self.stages else 0
        return f"[{index}/{len(self.stages)}] {stage:<14}"

    def __call__(self, stage: str, fraction: float) -> None:
        if not self.enabled:
            return
        if self.plain:
            if fraction <= 0.0:
                self.started = time.perf_counter()
            elif fraction >= 1.0:
                sys.stderr.write(f"{self._label(stage)} done in {time.perf_counter() - self.started:.1f} s\n")
            return
        from tqdm import tqdm

        if fraction <= 0.0:
            self.bar = tqdm(
                total=1.0,
                desc=self._label(stage),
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


# processing needs about this many bytes per input voxel (measured peaks, with headroom; benchmarks/)
BYTES_PER_VOXEL = {"ct": 40.0, "mask": 45.0}


def _cmd_run(args: argparse.Namespace) -> int:
    from .io import (
        atomic_output_dir,
        check_memory,
        crop_to_roi,
        image_information,
        image_to_array,
        input_sha256,
        read_image,
    )
    from .pipeline import CT_STAGES, STAGES, texture_ct, texture_mask

    if args.out.exists() and not args.out.is_dir():
        msg = f"--out '{args.out}' exists and is not a folder"
        raise InputError(msg)
    parameters = _parameters_from(args)
    segmentation_parameters = None if args.mask else _segmentation_parameters_from(args)
    header = image_information(args.input)
    if header["size"] is not None and args.roi is None:
        check_memory(int(np.prod(header["size"])), BYTES_PER_VOXEL["mask" if args.mask else "ct"], f"'{args.input}'")
    image = read_image(args.input)
    if args.roi is not None:
        image = crop_to_roi(image, args.roi)
        check_memory(int(np.prod(image.GetSize())), BYTES_PER_VOXEL["mask" if args.mask else "ct"], "the --roi box")
    array, geometry = image_to_array(image)
    start = time.perf_counter()
    if args.mask:
        if args.seed:
            msg = "--seed is for CT input; with --mask the lumen is given"
            raise InputError(msg)
        progress = _progress(not args.quiet, STAGES)
        result = texture_mask(
            array,
            geometry,
            rectum=args.rectum,
            caecum=args.caecum,
            closed=args.closed,
            parameters=parameters,
            progress=progress,
        )
        mode, position = "mask", None
    else:
        if args.closed:
            msg = "--closed needs a mask (--mask); CT input is an open colon"
            raise InputError(msg)
        from .ct_phantom import DICOM_POSITIONS

        dicom_position = (
            image.GetMetaData("0018|5100").strip() if image.HasMetaDataKey("0018|5100") else header.get("position", "")
        )
        position = args.position or DICOM_POSITIONS.get(dicom_position.upper(), "supine")
        progress = _progress(not args.quiet, CT_STAGES)
        result = texture_ct(
            array,
            geometry,
            rectum=args.rectum,
            caecum=args.caecum,
            seeds=args.seed,
            position=position,
            parameters=parameters,
            segmentation_parameters=segmentation_parameters,
            progress=progress,
        )
        result.report["segmentation"]["position_source"] = (
            "--position"
            if args.position
            else ("DICOM Patient Position" if dicom_position in DICOM_POSITIONS else "default (supine)")
        )
        mode = "ct"
    result.report["input"].update(
        {
            "path": str(Path(args.input).absolute()),
            "sha256": input_sha256(args.input),
            "mode": mode,
            "roi_lps": args.roi,
        }
    )
    with atomic_output_dir(args.out) as staging:
        _write_outputs(result, staging)
        if result.segmentation is not None:
            import SimpleITK as sitk

            sitk.WriteImage(
                geometry.to_sitk(result.segmentation.astype(np.uint8)), str(staging / "segmentation.nrrd"), True
            )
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
    import json

    import SimpleITK as sitk

    from .ct_phantom import abdomen_phantom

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
    json_path.write_text(json.dumps(info, indent=1))
    sys.stderr.write(f"wrote {args.out} (CT), {truth_path} (truth lumen) and {json_path} (endpoints)\n")
    return 0


DEMO_SIZE, DEMO_SPACING = (288, 288, 256), (1.25, 1.25, 1.75)  # the default field of view, coarser


def _cmd_demo(args: argparse.Namespace) -> int:
    import SimpleITK as sitk

    from .ct_phantom import abdomen_phantom
    from .io import atomic_output_dir
    from .pipeline import CT_STAGES, texture_ct
    from .render import render_png

    start = time.perf_counter()
    if not args.quiet:
        sys.stderr.write(
            f"building a synthetic CT colonography scan ({DEMO_SIZE[0]} x {DEMO_SIZE[1]} x {DEMO_SIZE[2]}, "
            f"{DEMO_SPACING[0]} x {DEMO_SPACING[1]} x {DEMO_SPACING[2]} mm, supine)...\n"
        )
    phantom = abdomen_phantom(size=DEMO_SIZE, spacing=DEMO_SPACING)
    progress = _progress(not args.quiet, CT_STAGES)
    result = texture_ct(
        phantom.mask,
        phantom.geometry,
        rectum=phantom.truth["rectum_lps"],
        caecum=phantom.truth["caecum_lps"],
        progress=progress,
    )
    result.report["input"].update({"path": "built-in synthetic CT colonography scan", "mode": "ct"})
    with atomic_output_dir(args.out) as staging:
        sitk.WriteImage(phantom.geometry.to_sitk(phantom.mask), str(staging / "ct.nrrd"), True)
        sitk.WriteImage(phantom.geometry.to_sitk(result.segmentation), str(staging / "segmentation.nrrd"), True)
        _write_outputs(result, staging)
        render_png(result.surface, staging / "colon.png", texture="checker", method="mirrored", view="outside")
        render_png(result.surface, staging / "colon_two_texture.png", texture="mucosa", method="two-texture")
        render_png(
            result.surface,
            staging / "endoscopic.png",
            texture="mucosa",
            method="two-texture",
            view="endoscopic",
            v=0.55,
            centreline=result.centreline_polydata,
        )
    if not args.quiet:
        q = result.report["quality"]
        sys.stderr.write(
            f"wrote {args.out}/: ct.nrrd, segmentation.nrrd, colon.vtp, centreline.vtp, report.json, "
            f"colon.png (checkerboard on U1, V), colon_two_texture.png, endoscopic.png\n"
            f"colon {result.report['centreline_length_mm']:.0f} mm, "
            f"{result.report['counts']['triangles']} triangles, {q['folded_triangles']} folded, "
            f"{q['tears']} tears, {time.perf_counter() - start:.0f} s\n"
        )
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
