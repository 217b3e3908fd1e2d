"""The ``colontexture`` command: a thin front end over :mod:`ColonTextureLib.pipeline`.

Exit status: 0 on success, 2 on bad input or arguments (one ``error: ...`` line on stderr),
1 on an unexpected failure. Nothing partial is ever left in an output folder.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from . import __version__
from .errors import CancelledError, InputError, out_of_memory_message
from .memory import restart_with_huge_pages
from .outputs import METHODS, USER_TEXTURES, VIEWS
from .position import POSITIONS


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad command line as one ``error:`` line and exit status 2."""

    def error(self, message: str):
        sys.stderr.write(f"error: {message} (see '{self.prog} --help')\n")
        raise SystemExit(2)


def _path(text: str) -> Path:
    """A file or folder argument; an empty one (``--out ""``) is refused rather than read as the current folder."""
    if not text.strip():
        msg = "an empty path; give a file or folder name"
        raise argparse.ArgumentTypeError(msg)
    return Path(text)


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


def _add_bake_options(parser: argparse.ArgumentParser) -> None:
    from .outputs import DEFAULT_MAX_SIZE, DEFAULT_TEXEL_MM, RAY_MM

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


def _bake_options(args: argparse.Namespace):
    from .outputs.normal_map import BakeOptions

    return BakeOptions(texel_mm=args.texel_mm, max_size=args.max_size, ray_mm=args.ray_mm)


def _add_segmentation_parameters(parser: argparse.ArgumentParser) -> None:
    from .stages.segmentation import SegmentationParameters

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
    from .stages.segmentation import SegmentationParameters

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
    run.add_argument("--out", required=True, type=_path, metavar="DIR", help="output folder")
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
    _add_bake_options(run)
    _add_parameters(run)
    _add_segmentation_parameters(run)

    phantom = commands.add_parser("phantom", help="write an analytic phantom mask and its truth JSON")
    phantom.add_argument("kind", choices=("torus", "tube", "abdomen"))
    phantom.add_argument("--out", required=True, type=_path, metavar="FILE", help="mask file (.nrrd, .nii.gz, .mha)")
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

    demo = commands.add_parser("demo", help="build a synthetic CT colonography scan, run the whole pipeline, render it")
    demo.add_argument(
        "--out",
        type=_path,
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
    render.add_argument("dir", type=_path, help="a folder written by 'colontexture run'")
    render.add_argument("--png", required=True, type=_path, metavar="FILE", help="output PNG")
    render.add_argument(
        "--method",
        default="two-texture",
        choices=METHODS,
        help="shading: the paper's two textures, the seam-free single texture, or a baseline",
    )
    render.add_argument("--texture", default="mucosa", choices=USER_TEXTURES)
    render.add_argument("--view", default="outside", choices=VIEWS)
    render.add_argument("--v", type=float, default=0.3, help="endoscopic camera position along the colon, 0..1")
    render.add_argument("--size", nargs=2, type=int, default=(800, 600), metavar=("W", "H"))
    render.add_argument(
        "--normal-map", action="store_true", help="shade with the run's baked DIR/normal_map.png (see 'bake')"
    )

    bake = commands.add_parser(
        "bake",
        help="bake a run's normal map DIR/normal_map.png (the detail smoothing and decimation removed)",
        description=(
            "Bake the tangent-space normal map of the lumen's full-resolution surface onto DIR/colon.vtp, in a "
            "unique atlas over (U, V): DIR/normal_map.png, recorded in DIR/report.json as normal_map."
        ),
    )
    bake.add_argument("dir", type=_path, help="a folder written by 'colontexture run'")
    _add_bake_options(bake)

    report = commands.add_parser("report", help="write the visual quality report DIR/report.html of a run")
    report.add_argument("dir", type=_path, help="a folder written by 'colontexture run'")

    batch = commands.add_parser(
        "batch",
        help="texture many cases on a local or remote Dask cluster (resumable, with a summary)",
        description=(
            "Run every case of a manifest CSV (columns id, input, mode, rectum, caecum, seeds, parameters) or every "
            "image file / DICOM folder in a folder. Each case writes ROOT/<id>/ as 'colontexture run' does; "
            "ROOT/summary.csv and ROOT/summary.json list every case. Exit status 0 if every case succeeded, "
            "1 if some failed, 2 for bad arguments."
        ),
    )
    batch.add_argument("manifest", help="manifest CSV, or a folder of inputs (one case per file or DICOM folder)")
    batch.add_argument("--out", required=True, type=_path, metavar="ROOT", help="output root folder")
    batch.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="local worker processes (default: as many as cores and memory allow for the largest case)",
    )
    batch.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="submit to an existing Dask scheduler (tcp://HOST:PORT) instead of starting a local cluster",
    )
    batch.add_argument("--force", action="store_true", help="recompute cases whose outputs are up to date")
    batch.add_argument("--quiet", action="store_true", help="no progress bar")

    from .markers import MARKER_RADIUS_MM

    export = commands.add_parser("export", help="write simulator files (glTF binary, OBJ) from a run's colon.vtp")
    export.add_argument("dir", type=_path, help="a folder written by 'colontexture run'")
    export.add_argument("--glb", type=_path, metavar="FILE", help="glTF 2.0 binary with both texture-coordinate sets")
    export.add_argument("--obj", type=_path, metavar="FILE", help="OBJ + MTL with one UV set (repeating texture)")
    export.add_argument("--texture", default="mucosa", choices=USER_TEXTURES)
    export.add_argument("--repeats", type=float, default=None, help="texture repeats along V (default: from the mesh)")
    export.add_argument(
        "--normal-map",
        action="store_true",
        help="glTF: add the run's DIR/normal_map.png as normalTexture on its own UV set (TEXCOORD_2; see README)",
    )
    export.add_argument(
        "--markers", type=_path, metavar="FILE",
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
    _add_unfold_and_locate(commands)
    for command in commands.choices.values():
        command.add_argument(
            "--verbose", action="store_true", help="also print what the libraries (VTK, ITK, GDCM) said on the way"
        )
    return parser


# --- unfold and locate (issue 13: virtual dissection and the inverse map) ----------------------------------

_RECORDED_CT = "<recorded>"  # --ct given without a file: the CT path the run's report.json records


def _add_unfold_and_locate(commands) -> None:
    from .unfold import DEPTH_MM, PIXEL_MM

    unfold = commands.add_parser(
        "unfold",
        help="the virtual dissection: the colon wall unfolded into one image at a fixed scale",
        description=(
            "Unfold a run's colon wall into one image: columns around the colon (one column is --pixel-mm of wall "
            "at the mean circumference), rows along the centreline (one row is --pixel-mm), rectum at the top, "
            "the local stretch in a side strip. With --ct, the CT sampled on the wall; without, the wall's relief "
            "lit from the centreline."
        ),
    )
    unfold.add_argument("dir", type=_path, help="a folder written by 'colontexture run'")
    unfold.add_argument("--png", required=True, type=_path, metavar="FILE", help="the annotated image (PNG)")
    unfold.add_argument(
        "--nrrd", type=_path, metavar="FILE", help="also the values as a 2D NRRD (mm spacing, pixel->(U, V))"
    )
    unfold.add_argument(
        "--ct", nargs="?", const=_RECORDED_CT, default=None, metavar="CT",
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
    unfold.add_argument("--markers", type=_path, metavar="FILE", help="markers JSON (LPS or U, V) to draw")

    locate = commands.add_parser(
        "locate",
        help="carry points between (U, V) and the wall in LPS; one JSON object per query",
        description=(
            "Print where a point lies: one JSON object on one line with uv ([U, V]), lps ([x, y, z] on the wall), "
            "distance_mm (from the given point to the wall; 0 for --uv) and arc_length_mm (V x the centreline "
            "length). --csv reads many queries (columns u,v or x,y,z; an optional name column) and writes CSV."
        ),
    )
    locate.add_argument("dir", type=_path, help="a folder written by 'colontexture run'")
    query = locate.add_mutually_exclusive_group(required=True)
    query.add_argument("--uv", nargs=2, type=float, metavar=("U", "V"), help="texture coordinates (U in [0, 2))")
    query.add_argument("--lps", nargs=3, type=float, metavar=("X", "Y", "Z"), help="a point in LPS millimetres")
    query.add_argument("--csv", type=_path, metavar="FILE", help="CSV of queries: columns u,v or x,y,z")


def _read_chart(folder: Path, *, centreline: bool = False):
    """The run's wall chart, and its centreline when asked (the relief is lit from it)."""
    from .io import read_polydata
    from .unfold import wall_chart

    surface, _ = _read_run(folder)
    if not centreline:
        return wall_chart(surface), None
    if not (folder / "centreline.vtp").is_file():
        msg = f"'{folder}' has no centreline.vtp, which the relief is lit from; give --ct, or run the case again"
        raise InputError(msg)
    return wall_chart(surface), read_polydata(folder / "centreline.vtp")


def _check_uv(chart, uv: np.ndarray, where: str = "--uv") -> None:
    if not np.all(np.isfinite(uv)):
        msg = f"{where}: U and V must be finite numbers"
        raise InputError(msg)
    if not chart.closed and np.any((uv[:, 1] < 0.0) | (uv[:, 1] > 1.0)):
        low, high = chart.v_range
        msg = f"{where}: V must be between 0 and 1 (0 at the rectum; this colon's wall spans {low:.4f} to {high:.4f})"
        raise InputError(msg)


def _locate_uv(chart, uv: np.ndarray):
    """Wall points of (U, V) queries (the chart's nearest where none covers) and notes on folds and caps."""
    from .unfold import uv_to_lps

    wall = uv_to_lps(chart, uv, nearest=True)
    notes = []
    for k in np.flatnonzero(wall.covering != 1):
        u, v = uv[k]
        if wall.covering[k] == 0:
            notes.append(f"no wall point has (U, V) = ({u:g}, {v:g}) exactly (beyond a cap's pole); took the nearest")
        else:
            notes.append(
                f"(U, V) = ({u:g}, {v:g}) is covered by {wall.covering[k]} triangles (a residual fold); took triangle "
                f"{wall.triangle_ids[k]}"
            )
    return wall.points, notes


def _located(chart, queries: np.ndarray, kind: str):
    """Rows of (uv, lps, distance, arc length) for (U, V) or LPS queries, and notes."""
    from .unfold import closest_wall_points

    if kind == "uv":
        _check_uv(chart, queries)
        uv = queries.copy()
        uv[:, 0] = np.mod(uv[:, 0], 2.0)
        if chart.closed:
            uv[:, 1] = np.mod(uv[:, 1], 1.0)
        points, notes = _locate_uv(chart, uv)
        distance = np.zeros(len(uv))
    else:
        if not np.all(np.isfinite(queries)):
            msg = "the LPS coordinates must be finite numbers"
            raise InputError(msg)
        closest = closest_wall_points(chart, queries)
        uv, points, distance = chart.uv_at(closest.triangle_ids, closest.barycentric), closest.points, closest[3]
        notes = []
    return uv, points, distance, uv[:, 1] * chart.length_mm, notes


def _read_query_csv(path: Path) -> tuple[list[str] | None, np.ndarray, str]:
    import csv

    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as error:
        msg = f"cannot read the CSV '{path}': {getattr(error, 'strerror', None) or error}"
        raise InputError(msg) from error
    reader = csv.reader(text.splitlines())
    header = [name.strip().lower() for name in next(reader, [])]
    kind = "uv" if {"u", "v"} <= set(header) else "lps" if {"x", "y", "z"} <= set(header) else None
    if kind is None:
        msg = f"the CSV '{path}' needs a header row with columns u,v or x,y,z (found {','.join(header) or 'none'})"
        raise InputError(msg)
    columns = [header.index(c) for c in (("u", "v") if kind == "uv" else ("x", "y", "z"))]
    names = [] if "name" in header else None
    values = []
    for line, row in enumerate(reader, start=2):
        if not any(cell.strip() for cell in row):
            continue
        try:
            values.append([float(row[c]) for c in columns])
        except (ValueError, IndexError):
            msg = f"the CSV '{path}' line {line}: expected numbers in columns {','.join(header[c] for c in columns)}"
            raise InputError(msg) from None
        if names is not None:
            names.append(row[header.index("name")] if header.index("name") < len(row) else "")
    if not values:
        msg = f"the CSV '{path}' holds no queries"
        raise InputError(msg)
    return names, np.asarray(values, dtype=float), kind


def _cmd_locate(args: argparse.Namespace) -> int:
    import csv
    import json

    if args.csv is not None:
        names, queries, kind = _read_query_csv(args.csv)
    else:
        names, queries, kind = None, np.asarray([args.uv if args.uv is not None else args.lps], dtype=float), (
            "uv" if args.uv is not None else "lps"
        )
    chart, _ = _read_chart(args.dir)
    uv, points, distance, arc, notes = _located(chart, queries, kind)
    for note in notes[:20]:
        sys.stderr.write(f"warning: {note}\n")
    if args.csv is None:
        record = {
            "uv": [round(float(c), 7) for c in uv[0]],
            "lps": [round(float(c), 4) for c in points[0]],
            "distance_mm": round(float(distance[0]), 4),
            "arc_length_mm": round(float(arc[0]), 4),
        }
        sys.stdout.write(json.dumps(record) + "\n")
        return 0
    writer = csv.writer(sys.stdout, lineterminator="\n")
    writer.writerow([*(["name"] if names is not None else []), "u", "v", "x", "y", "z", "distance_mm", "arc_length_mm"])
    for k in range(len(uv)):
        writer.writerow([
            *([names[k]] if names is not None else []), f"{uv[k, 0]:.7f}", f"{uv[k, 1]:.7f}",
            *(f"{c:.4f}" for c in points[k]), f"{distance[k]:.4f}", f"{arc[k]:.4f}",
        ])  # fmt: skip
    return 0


def _unfold_ct(args: argparse.Namespace):
    """The CT of ``unfold --ct``: the file given, or the one report.json records; a different file than the
    run's (by checksum) is a warning."""
    from .io import input_sha256, read_image
    from .report import Report

    report = Report.read(args.dir)
    path = args.ct
    if path == _RECORDED_CT:
        if report.input.mode != "ct" or not report.input.path:
            msg = f"'{args.dir}' is not a CT run (its report.json records no CT); give the CT: --ct FILE"
            raise InputError(msg)
        path = report.input.path
        if not Path(path).exists():
            msg = f"the CT the run came from, '{path}', is no longer there; give it: --ct FILE"
            raise InputError(msg)
    image = read_image(path)
    if report.input.sha256 and input_sha256(path) != report.input.sha256:
        sys.stderr.write(f"warning: '{path}' is not the file the run came from (its sha256 differs)\n")
    return image


def _cmd_unfold(args: argparse.Namespace) -> int:
    from .io import atomic_file
    from .markers import place_markers, read_markers
    from .outputs import dissection
    from .runfolder import check_output_file
    from .unfold import CT_WINDOW_HU, unfold

    targets = [("--png", args.png), *([("--nrrd", args.nrrd)] if args.nrrd is not None else [])]
    for flag, path in targets:
        check_output_file(path, flag)
    if args.nrrd is not None and Path(args.nrrd).resolve() == Path(args.png).resolve():
        msg = "--png and --nrrd name the same file"
        raise InputError(msg)
    if args.ct is None and (args.window is not None):
        msg = "--window is for the CT; give --ct"
        raise InputError(msg)
    if args.window is not None and not (np.all(np.isfinite(args.window)) and args.window[1] > 0):
        msg = f"--window needs a finite level and a positive width, got {args.window}"
        raise InputError(msg)
    markers = read_markers(args.markers) if args.markers is not None else []
    chart, line = _read_chart(args.dir, centreline=args.ct is None)
    ct = _unfold_ct(args) if args.ct is not None else None
    placed = place_markers(chart, markers) if markers else []
    image = unfold(chart, centreline=line, ct=ct, pixel_mm=args.pixel_mm, depth_mm=args.depth_mm,
                   projection=args.projection)  # fmt: skip
    what = (
        f"CT, {image.projection} over {image.depth_mm:g} mm into the wall" if ct is not None else "relief"
    )
    title = f"{args.dir.name or args.dir}: unfolded ({what}), {image.pixel_mm:g} mm / pixel"
    window = tuple(args.window) if args.window is not None else CT_WINDOW_HU
    rgb = dissection.compose_png(image, markers=placed, window=window, title=title)
    from .outputs.textures import write_png

    with contextlib.ExitStack() as stack:  # both files or neither
        png = stack.enter_context(atomic_file(args.png))
        args.png.parent.mkdir(parents=True, exist_ok=True)
        write_png(rgb, png)
        if args.nrrd is not None:
            args.nrrd.parent.mkdir(parents=True, exist_ok=True)
            nrrd = stack.enter_context(atomic_file(args.nrrd))
            dissection.write_nrrd(image, nrrd)
    written = {str(path): path for _, path in targets}
    _record_outputs(args.dir, written, by="unfold")
    rows, columns = image.shape
    sys.stderr.write(f"wrote {args.png} ({columns} x {rows} pixels, {image.pixel_mm:g} mm / pixel, {what})\n")
    return 0


def _read_run(folder: Path, *, centreline: bool = False):
    """A complete run folder's surface (and centreline); an incomplete one is refused."""
    from .io import read_polydata
    from .runfolder import read_complete_run

    read_complete_run(folder)
    colon = folder / "colon.vtp"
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
    from .outputs.render import render_png
    from .runfolder import check_output_file

    if not 0.0 <= args.v <= 1.0:
        msg = f"--v must be between 0 and 1, got {args.v}"
        raise InputError(msg)
    if min(args.size) < 16 or max(args.size) > 8192:
        msg = f"--size must be between 16 and 8192 pixels, got {args.size}"
        raise InputError(msg)
    check_output_file(args.png, "--png")
    surface, line = _read_run(args.dir, centreline=args.view == "endoscopic")
    normals = _run_normal_map(args.dir) if args.normal_map else None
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
        normal_map=normals,
    )
    return 0


def _run_normal_map(folder: Path):
    """The normal map a run folder's report names (baked for its colon.vtp)."""
    from .io import input_sha256
    from .outputs.normal_map import NORMAL_MAP_NAME, read_normal_map
    from .report import Report

    report = Report.read(folder)
    record = report.outputs.get(NORMAL_MAP_NAME)
    path = folder / NORMAL_MAP_NAME
    if report.normal_map is None or not isinstance(record, dict) or not path.is_file():
        msg = f"'{folder}' has no baked normal map; run 'colontexture bake {folder}' first"
        raise InputError(msg)
    if input_sha256(path) != record.get("sha256"):
        msg = f"'{path}' is not the file its report.json names (changed since); run 'colontexture bake' again"
        raise InputError(msg)
    return read_normal_map(path)


def _cmd_bake(args: argparse.Namespace) -> int:
    from .report import Report
    from .runner import bake_run_folder

    options = _bake_options(args)
    start = time.perf_counter()
    path = bake_run_folder(args.dir, options)
    record = Report.read(args.dir).normal_map
    sys.stderr.write(
        f"wrote {path}: {record['width']} x {record['height']} texels at {record['texel_mm']} mm, "
        f"{100 * record['hit_fraction']:.2f} % hit the full-resolution surface ({time.perf_counter() - start:.1f} s)\n"
    )
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from .evaluation.qc import write_qc_report
    from .report import Report
    from .runfolder import record_outputs

    _read_run(args.dir, centreline=True)
    report = Report.read(args.dir)
    files = write_qc_report(args.dir, report=report)
    record_outputs(args.dir, {path.name: path for path in files}, by="report")
    sys.stderr.write(f"wrote {files[0]}\n")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .markers import MARKER_RADIUS_MM
    from .outputs.export import write_obj
    from .runfolder import check_output_file

    if args.glb is None and args.obj is None:
        msg = "say what to write: --glb FILE and/or --obj FILE"
        raise InputError(msg)
    if args.repeats is not None and not (np.isfinite(args.repeats) and args.repeats > 0):
        msg = f"--repeats must be a positive finite number, got {args.repeats}"
        raise InputError(msg)
    if args.normal_map and args.glb is None:
        msg = "--normal-map goes into the glTF (--glb FILE); OBJ has one UV set and gets no normal map"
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
    atlas_png = args.glb.with_name(f"{args.glb.stem}_markers.png") if args.markers is not None else None
    for flag, path in (("--glb", args.glb), ("--obj", args.obj), ("--markers (its atlas)", atlas_png)):
        if path is not None:
            check_output_file(path, flag)
    markers = _read_export_markers(args.markers) if args.markers is not None else None
    surface, _ = _read_run(args.dir)
    normals = _run_normal_map(args.dir) if args.normal_map else None
    atlas = _export_marker_atlas(args, surface, markers, normals) if markers is not None else None
    written = {}
    if args.glb is not None:
        args.glb.parent.mkdir(parents=True, exist_ok=True)
        written.update(_write_glb_set(args, surface, normals, atlas, atlas_png))
    if args.obj is not None:
        args.obj.parent.mkdir(parents=True, exist_ok=True)
        for path in write_obj(surface, args.obj, texture=args.texture, v_repeats=args.repeats):
            written[str(path)] = path
    _record_outputs(args.dir, written, by="export")
    return 0


def _read_export_markers(path: Path):
    from .markers import read_markers

    markers = read_markers(path)
    if not markers:
        msg = f"the markers file '{path}' holds no markers"
        raise InputError(msg)
    return markers


def _export_marker_atlas(args: argparse.Namespace, surface, markers, normals):
    """The markers painted into an atlas the size of the run's baked normal map, or of a default bake."""
    from .outputs.export import marker_atlas_size, paint_markers
    from .report import Report

    if normals is not None:
        height, width = normals.shape[:2]
    else:
        baked = Report.read(args.dir).normal_map
        if isinstance(baked, dict) and baked.get("width") and baked.get("height"):
            width, height = int(baked["width"]), int(baked["height"])
        else:
            width, height = marker_atlas_size(surface)
    return paint_markers(surface, markers, width=width, height=height, radius_mm=args.marker_radius_mm)


def _write_glb_set(args: argparse.Namespace, surface, normals, atlas, atlas_png: Path | None) -> dict:
    """The glTF and, with markers, its marker atlas PNG: both or neither."""
    from .io import atomic_file
    from .outputs.export import write_glb, write_marker_atlas

    with contextlib.ExitStack() as stack:
        glb = stack.enter_context(atomic_file(args.glb))
        write_glb(
            surface, glb, texture=args.texture, v_repeats=args.repeats, normal_map=normals, markers=atlas,
            markers_emissive=args.markers_emissive,
        )  # fmt: skip
        if atlas is not None:
            write_marker_atlas(atlas, stack.enter_context(atomic_file(atlas_png)))
    return {str(args.glb): args.glb, **({str(atlas_png): atlas_png} if atlas is not None else {})}


def _record_outputs(folder: Path, files: dict, *, by: str) -> None:
    """Name files a later command wrote in the run's report (a run folder from before reports named outputs
    is left as it is)."""
    from .runfolder import record_outputs

    try:
        record_outputs(folder, files, by=by)
    except (InputError, OSError) as error:  # a read-only or older run folder: the export itself succeeded
        sys.stderr.write(f"note: the files were written, but {folder}/report.json could not name them ({error})\n")


class _StageProgress:
    """A bar per stage on a terminal: stage name, bar and elapsed time (nothing when piped).

    On a terminal too narrow for a bar (or reporting no width), one plain line per finished stage.
    The stage list is the CT one when the first stage is ``segment`` (a run decides its mode as it loads).
    """

    def __init__(self, enabled: bool) -> None:
        import shutil

        self.enabled = enabled and sys.stderr.isatty()
        self.stages: list[str] = []
        self.bar = None
        self.started = 0.0
        self.plain = shutil.get_terminal_size(fallback=(0, 0)).columns < 40

    def _label(self, stage: str) -> str:
        index = self.stages.index(stage) + 1 if stage in self.stages else 0
        return f"[{index}/{len(self.stages)}] {stage:<14}"

    def __call__(self, stage: str, fraction: float) -> None:
        if not self.enabled:
            return
        if not self.stages:
            from .pipeline import CT_STAGES, STAGES

            self.stages = list(CT_STAGES if stage == CT_STAGES[0] else STAGES)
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


def _progress(enabled: bool) -> _StageProgress:
    bar = _StageProgress(enabled)
    _PROGRESS.append(bar)
    return bar


def _cmd_run(args: argparse.Namespace) -> int:
    from .request import CaseRequest
    from .runner import run_to_folder

    start = time.perf_counter()
    bake = _bake_options(args) if args.bake_normal_map else None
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
        progress=_progress(not args.quiet),
        cancel=_signalled,
    )
    report = run_to_folder(request, args.out, report_html=args.report_html, bake=bake)
    _print_warnings(report)
    if not args.quiet:
        _summary_line(f"{args.out}/colon.vtp", report, time.perf_counter() - start)
    return 0


def _print_warnings(report) -> None:
    """A run's warnings (also in its report.json), one ``warning:`` line each, even with --quiet."""
    for line in report.warnings:
        sys.stderr.write(f"warning: {line}\n")


def _summary_line(what: str, report, seconds: float) -> None:
    q = report.quality
    sys.stderr.write(
        f"wrote {what}: {report.counts['triangles']} triangles, centreline {report.centreline_length_mm:.0f} mm, "
        f"{q['folded_triangles']} folded, {q['tears']} tears ({seconds:.1f} s)\n"
    )


def _cmd_phantom(args: argparse.Namespace) -> int:
    from .synthetic import phantoms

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

    from .synthetic.ct_phantom import abdomen_phantom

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


DEMO_SIZE, DEMO_SPACING = (288, 288, 256), (1.25, 1.25, 1.75)  # the default field of view, coarser
DEMO_FILES = ("ct.nrrd", "colon.png", "colon_two_texture.png", "endoscopic.png")


def _cmd_demo(args: argparse.Namespace) -> int:
    import SimpleITK as sitk

    from .outputs.render import render_png
    from .pipeline import run
    from .request import CaseRequest
    from .runfolder import RUN_FILES, atomic_output_dir, prepare_output_folder, previous_outputs
    from .runner import write_run
    from .synthetic.ct_phantom import abdomen_phantom

    start = time.perf_counter()
    prepare_output_folder(args.out, [*RUN_FILES, "segmentation.nrrd", *DEMO_FILES])
    if not args.quiet:
        sys.stderr.write(
            f"building a synthetic CT colonography scan ({DEMO_SIZE[0]} x {DEMO_SIZE[1]} x {DEMO_SIZE[2]}, "
            f"{DEMO_SPACING[0]} x {DEMO_SPACING[1]} x {DEMO_SPACING[2]} mm, supine)...\n"
        )
    phantom = abdomen_phantom(size=DEMO_SIZE, spacing=DEMO_SPACING)
    result = run(
        CaseRequest(
            phantom.mask,
            phantom.geometry,
            mode="ct",
            rectum=phantom.truth["rectum_lps"],
            caecum=phantom.truth["caecum_lps"],
            description="built-in synthetic CT colonography scan",
            progress=_progress(not args.quiet),
            cancel=_signalled,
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
    _print_warnings(report)
    if not args.quiet:
        sys.stderr.write(
            f"wrote {args.out}/: ct.nrrd, segmentation.nrrd, colon.vtp, centreline.vtp, report.json, "
            f"colon.png (checkerboard on U1, V), colon_two_texture.png, endoscopic.png\n"
        )
        _summary_line("the demo", report, time.perf_counter() - start)
    return 0


def _cmd_batch(args: argparse.Namespace) -> int:
    from .batch import read_cases, run_batch

    if args.workers is not None and args.workers < 1:
        msg = "--workers must be at least 1"
        raise InputError(msg)
    if args.scheduler and args.workers:
        msg = "--workers is for the local cluster; a --scheduler's cluster has its own workers"
        raise InputError(msg)
    if args.out.exists() and not args.out.is_dir():
        msg = f"--out '{args.out}' exists and is not a folder"
        raise InputError(msg)
    read_cases(args.manifest)  # a bad manifest is a bad argument: exit 2 before any cluster starts
    records = run_batch(
        args.manifest,
        args.out,
        workers=args.workers,
        scheduler=args.scheduler,
        force=args.force,
        progress=not args.quiet and sys.stderr.isatty(),
    )
    counts = {status: sum(r["status"] == status for r in records) for status in ("done", "skipped", "failed")}
    if not args.quiet:
        sys.stderr.write(
            f"{len(records)} cases: {counts['done']} done, {counts['skipped']} skipped, {counts['failed']} failed; "
            f"see {args.out}/summary.csv\n"
        )
        for record in records:
            if record["status"] == "failed":
                sys.stderr.write(f"  {record['id']}: {record['error']}\n")
    return 1 if counts["failed"] else 0


def entry() -> int:
    """The ``colontexture`` command: :func:`main` in a process whose ``malloc`` uses huge pages
    (:func:`~ColonTextureLib.memory.restart_with_huge_pages`; the same results, less time)."""
    restart_with_huge_pages()
    return main()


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
        "batch": _cmd_batch,
        "unfold": _cmd_unfold,
        "locate": _cmd_locate,
        "bake": _cmd_bake,
    }
    _SIGNALLED.clear()
    handled = (signal.SIGINT, signal.SIGTERM)
    previous = {signum: signal.signal(signum, _interrupt) for signum in handled} if _main_thread() else {}
    try:
        with _library_output_captured(verbose=getattr(args, "verbose", False)):
            return handlers[args.command](args)
    except InputError as error:
        _clear_progress()
        sys.stderr.write(f"error: {error}\n")
        return 2
    except MemoryError as error:
        _clear_progress()
        sys.stderr.write(f"error: {out_of_memory_message(error)}\n")
        return 2
    except (KeyboardInterrupt, CancelledError) as interruption:
        _clear_progress()
        signum = _SIGNALLED[0] if _SIGNALLED else signal.SIGINT
        if isinstance(interruption, CancelledError) and not _SIGNALLED:
            sys.stderr.write(f"error: unexpected failure (cancelled: {interruption}); please report it\n")
            return 1
        sys.stderr.write(f"error: {'terminated' if signum == signal.SIGTERM else 'interrupted'}\n")
        return 128 + signum
    except Exception as error:
        _clear_progress()
        sys.stderr.write(f"error: unexpected failure ({type(error).__name__}: {error}); please report it\n")
        return 1
    finally:
        _PROGRESS.clear()
        for signum, handler in previous.items():
            signal.signal(signum, handler)


@contextlib.contextmanager
def _library_output_captured(*, verbose: bool) -> Iterator[None]:
    """Keep what the libraries print (VTK, ITK, GDCM and MetaIO on the native stderr, Python warnings)
    off the terminal, so an error stays one line; ``verbose`` prints it after the command.

    The native stderr (file descriptor 2) goes to a temporary file; Python's ``sys.stderr``, when it
    is that descriptor, is moved to a copy of the real one, so the command's own lines still show.
    """
    import tempfile
    import warnings

    notes: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    original = sys.stderr
    with tempfile.TemporaryFile() as capture, warnings.catch_warnings():
        os.dup2(capture.fileno(), 2)
        try:
            if original.fileno() == 2:
                sys.stderr = open(os.dup(saved), "w", buffering=1, errors="backslashreplace")  # noqa: SIM115
        except (AttributeError, OSError, ValueError):  # (a test's captured stream has no descriptor)
            pass
        warnings.showwarning = lambda message, category, *rest, **kw: notes.append(f"{category.__name__}: {message}")
        try:
            yield
        finally:
            if sys.stderr is not original:
                sys.stderr.close()
                sys.stderr = original
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            native = capture.read().decode(errors="replace").strip()
            if verbose and (native or notes):
                details = "\n".join([*notes, native]).strip()
                sys.stderr.write(f"library output (--verbose):\n{details}\n")


_SIGNALLED: list[int] = []  # SIGINT or SIGTERM received during this command


def _interrupt(signum, frame) -> None:
    """SIGINT and SIGTERM: stop and clean up (staging folders go), as Ctrl-C does.

    The interruption is raised where the program is; where that is inside a library's callback
    (VTK and ITK swallow exceptions there), the run's cancel check (:func:`_signalled`) stops it
    at the next check.
    """
    _SIGNALLED.append(signum)
    raise KeyboardInterrupt


def _signalled() -> bool:
    """The cancel callback of the command's runs: True once SIGINT or SIGTERM arrived."""
    return bool(_SIGNALLED)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _clear_progress() -> None:
    for bar in _PROGRESS:
        bar.abort()


if __name__ == "__main__":
    raise SystemExit(entry())
