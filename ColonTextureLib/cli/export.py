"""``colontexture export``: simulator and viewer files (glTF binary, OBJ, VTK's .vtp) from a run's colon.vtp,
with its normal map and markers."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..markers import MARKER_RADIUS_MM, read_markers
from ..outputs import USER_TEXTURES
from ..targets import Output
from .common import RUN_FOLDER_HELP, check_command_outputs, path, record_later_outputs

COMMANDS = ("export",)
MAX_REPEATS = 10000.0  # texture repeats along V: far more than any texture resolves (float texture coordinates)


def add_parser(subparsers) -> None:
    """The ``export`` command's options: the files, the texture, the normal map and the markers."""
    export = subparsers.add_parser(
        "export", help="write simulator and viewer files (glTF binary, OBJ, VTK .vtp) from a run's colon.vtp"
    )
    export.add_argument("dir", type=path, help=RUN_FOLDER_HELP)
    export.add_argument("--glb", type=path, metavar="FILE", help="glTF 2.0 binary with both texture-coordinate sets")
    export.add_argument("--obj", type=path, metavar="FILE", help="OBJ + MTL with one UV set (repeating texture)")
    export.add_argument(
        "--vtp", type=path, metavar="FILE",
        help="VTK polydata for pyvista, ParaView and Slicer: split along the cut, with the tiled texture's TCoords "
        "(the texture written beside it), NormalMapTCoords and Tangents for VTK's own normal mapping (see README)",
    )  # fmt: skip
    export.add_argument("--texture", default="mucosa", choices=USER_TEXTURES)
    export.add_argument(
        "--uv", choices=("paper", "conformal"), default="paper",
        help="the tiled texture's coordinates: paper (U, V x repeats: the paper's map) or conformal (U', W: "
        "square tiles everywhere, the colon.vtp's TextureCoordinatesConformal); the normal map keeps its own set",
    )  # fmt: skip
    export.add_argument("--repeats", type=float, default=None, help="texture repeats along V (default: from the mesh)")
    export.add_argument(
        "--normal-map",
        action="store_true",
        help="glTF: add the run's DIR/normal_map.png as normalTexture on its own UV set (TEXCOORD_2; see README); "
        "VTP: write <name>_normal_map.png beside it, the map VTK's normal mapping decodes",
    )
    export.add_argument(
        "--markers", type=path, metavar="FILE",
        help="glTF: markers JSON (LPS or U, V) painted as discs into a marker atlas on TEXCOORD_2 (embedded, and "
        "written beside the glTF as <name>_markers.png) and listed in the glTF's extras and as nodes (see README)",
    )  # fmt: skip
    export.add_argument(
        "--marker-radius-mm", type=float, default=MARKER_RADIUS_MM,
        help=f"with --markers: the discs' radius on the wall [mm] (default {MARKER_RADIUS_MM:g})",
    )  # fmt: skip
    export.add_argument(
        "--markers-emissive", action="store_true",
        help="with --markers: also make the marker atlas the material's emissiveTexture, so any viewer shows them",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Write the files asked for, and name them in the run's report."""
    from ..outputs.export import write_obj, write_vtp  # (heavy: VTK)
    from ..runfolder import RunFolder  # (imported here: --help stays fast)
    from ..stages.conformal import CONFORMAL_ARRAY  # (heavy: SciPy)

    _check_arguments(args)
    atlas_png = args.glb.with_name(f"{args.glb.stem}_markers.png") if args.markers is not None else None
    check_command_outputs(args.dir, _outputs(args, atlas_png), {"the markers file": args.markers})
    markers = _read_export_markers(args.markers) if args.markers is not None else None
    folder = RunFolder(args.dir)
    surface = folder.surface()
    if args.uv == "conformal" and surface.GetPointData().GetArray(CONFORMAL_ARRAY) is None:
        msg = f"'{args.dir}' has no conformal set ({CONFORMAL_ARRAY}: a closed loop, or run before there was one)"
        raise InputError(msg)
    normals = folder.normal_map() if args.normal_map else None
    atlas = _export_marker_atlas(args, folder, markers, normals) if markers is not None else None
    written = {}
    if args.glb is not None:
        args.glb.parent.mkdir(parents=True, exist_ok=True)
        written.update(_write_glb_set(args, surface, normals, atlas, atlas_png))
    if args.obj is not None:
        args.obj.parent.mkdir(parents=True, exist_ok=True)
        for file in write_obj(surface, args.obj, texture=args.texture, v_repeats=args.repeats, uv=args.uv):
            written[str(file)] = file
    if args.vtp is not None:
        args.vtp.parent.mkdir(parents=True, exist_ok=True)
        files = write_vtp(surface, args.vtp, texture=args.texture, v_repeats=args.repeats, normal_map=normals,
                          uv=args.uv)  # fmt: skip
        written.update({str(file): file for file in files})
    record_later_outputs(args.dir, written, by="export")
    return 0


def _check_arguments(args: argparse.Namespace) -> None:
    """Refuse options that contradict each other, or are out of range, before anything is read."""
    if args.glb is None and args.obj is None and args.vtp is None:
        msg = "say what to write: --glb FILE, --obj FILE and/or --vtp FILE"
        raise InputError(msg)
    if args.vtp is not None and args.vtp.suffix.lower() != ".vtp":
        msg = f"--vtp writes VTK XML polydata: give a FILE ending in .vtp, got '{args.vtp}'"
        raise InputError(msg)
    if args.repeats is not None and args.uv == "conformal":
        msg = "--repeats scales the paper's V; the conformal set's W has square tiles already: leave --repeats out"
        raise InputError(msg)
    if args.repeats is not None and not (np.isfinite(args.repeats) and 0 < args.repeats <= MAX_REPEATS):
        msg = f"--repeats must be in (0, {MAX_REPEATS:g}], got {args.repeats}"
        raise InputError(msg)
    if args.normal_map and args.glb is None and args.vtp is None:
        msg = "--normal-map goes with the glTF (--glb FILE) or the VTP (--vtp FILE); OBJ has one UV set and gets none"
        raise InputError(msg)
    if args.markers is None and (args.markers_emissive or args.marker_radius_mm != MARKER_RADIUS_MM):
        msg = "--markers-emissive and --marker-radius-mm are for the markers; give --markers FILE"
        raise InputError(msg)
    if args.markers is not None and args.glb is None:
        msg = "--markers go into the glTF (--glb FILE); OBJ has one UV set, which repeats, and gets no marker atlas"
        raise InputError(msg)
    if not (np.isfinite(args.marker_radius_mm) and 0.0 < args.marker_radius_mm <= 100.0):
        msg = f"--marker-radius-mm must be in (0, 100] mm, got {args.marker_radius_mm}"
        raise InputError(msg)


def _outputs(args: argparse.Namespace, atlas_png: Path | None) -> list[Output]:
    """Every file the export writes: the files named and the side files beside them (the marker atlas;
    the OBJ's MTL and texture; the VTP's texture and, with ``--normal-map``, its map)."""
    files = []
    if args.glb is not None:
        files.append(Output(args.glb, "--glb"))
        if atlas_png is not None:
            files.append(Output(atlas_png, "the marker atlas beside --glb", named=False))
    if args.obj is not None:
        files += [Output(args.obj, "--obj"), Output(args.obj.with_suffix(".mtl"), "the MTL beside --obj", named=False),
                  Output(args.obj.with_name(f"{args.obj.stem}_{args.texture}.png"), "the texture beside --obj",
                         named=False, content=args.texture)]  # fmt: skip
    if args.vtp is not None:
        files += [Output(args.vtp, "--vtp"),
                  Output(args.vtp.with_name(f"{args.vtp.stem}_{args.texture}.png"), "the texture beside --vtp",
                         named=False, content=args.texture)]  # fmt: skip
        if args.normal_map:
            files.append(Output(args.vtp.with_name(f"{args.vtp.stem}_normal_map.png"), "the normal map beside --vtp",
                                named=False))  # fmt: skip
    return files


def _read_export_markers(file: Path):
    markers = read_markers(file)
    if not markers:
        msg = f"the markers file '{file}' holds no markers"
        raise InputError(msg)
    return markers


def _export_marker_atlas(args: argparse.Namespace, folder, markers, normals):
    """The markers painted into an atlas the size of the run's baked normal map, or of a default bake."""
    from ..outputs.export import marker_atlas_size, paint_markers  # (heavy: VTK and SciPy)

    surface = folder.surface()
    if normals is not None:
        height, width = normals.shape[:2]
    else:
        baked = folder.report.normal_map
        if isinstance(baked, dict) and baked.get("width") and baked.get("height"):
            width, height = int(baked["width"]), int(baked["height"])
        else:
            width, height = marker_atlas_size(surface)
    return paint_markers(surface, markers, width=width, height=height, radius_mm=args.marker_radius_mm)


def _write_glb_set(args: argparse.Namespace, surface, normals, atlas, atlas_png: Path | None) -> dict:
    """The glTF and, with markers, its marker atlas PNG: both or neither."""
    from ..files import atomic_file  # (imported here: --help stays fast)
    from ..outputs.export import write_glb, write_marker_atlas  # (heavy: VTK and SciPy)

    with contextlib.ExitStack() as stack:
        glb = stack.enter_context(atomic_file(args.glb))
        write_glb(
            surface, glb, texture=args.texture, v_repeats=args.repeats, normal_map=normals, markers=atlas,
            markers_emissive=args.markers_emissive, uv=args.uv,
        )  # fmt: skip
        if atlas is not None:
            write_marker_atlas(atlas, stack.enter_context(atomic_file(atlas_png)))
    return {str(args.glb): args.glb, **({str(atlas_png): atlas_png} if atlas is not None else {})}
