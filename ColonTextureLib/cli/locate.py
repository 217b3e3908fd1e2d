"""``colontexture locate``: carry points between (U, V) and the wall in LPS, one query or a CSV of them."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import RUN_FOLDER_HELP, path

COMMANDS = ("locate",)


def add_parser(subparsers) -> None:
    """The ``locate`` command's options: one of a (U, V) query, an LPS query or a CSV of queries."""
    locate = subparsers.add_parser(
        "locate",
        help="carry points between (U, V) and the wall in LPS; one JSON object per query",
        description=(
            "Print where a point lies: one JSON object on one line with uv ([U, V]), lps ([x, y, z] on the wall), "
            "distance_mm (from the given point to the wall; 0 for --uv) and arc_length_mm (V x the centreline "
            "length). --csv reads many queries (columns u,v or x,y,z; an optional name column) and writes CSV."
        ),
    )
    locate.add_argument("dir", type=path, help=RUN_FOLDER_HELP)
    query = locate.add_mutually_exclusive_group(required=True)
    query.add_argument("--uv", nargs=2, type=float, metavar=("U", "V"), help="texture coordinates (U in [0, 2))")
    query.add_argument("--lps", nargs=3, type=float, metavar=("X", "Y", "Z"), help="a point in LPS millimetres")
    query.add_argument("--csv", type=path, metavar="FILE", help="CSV of queries: columns u,v or x,y,z")


def run(args: argparse.Namespace) -> int:
    """Print each query's wall point: one JSON line, or CSV rows for ``--csv``."""
    import csv  # (imported here: --help stays fast)

    from ..runfolder import RunFolder  # (imported here: --help stays fast)

    if args.csv is not None:
        names, queries, kind = _read_query_csv(args.csv)
    else:
        names, queries, kind = (
            None,
            np.asarray([args.uv if args.uv is not None else args.lps], dtype=float),
            ("uv" if args.uv is not None else "lps"),
        )
    chart = RunFolder(args.dir).chart()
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
    from ..unfold import uv_to_lps  # (heavy: VTK and SciPy)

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
    from ..unfold import closest_wall_points  # (heavy: VTK and SciPy)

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


def _read_query_csv(file: Path) -> tuple[list[str] | None, np.ndarray, str]:
    """The queries of ``--csv``: their names (None without a name column), values and kind (uv or lps)."""
    import csv  # (imported here: --help stays fast)

    try:
        text = file.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as error:
        msg = f"cannot read the CSV '{file}': {getattr(error, 'strerror', None) or error}"
        raise InputError(msg) from error
    reader = csv.reader(text.splitlines())
    header = [name.strip().lower() for name in next(reader, [])]
    kind = "uv" if {"u", "v"} <= set(header) else "lps" if {"x", "y", "z"} <= set(header) else None
    if kind is None:
        msg = f"the CSV '{file}' needs a header row with columns u,v or x,y,z (found {','.join(header) or 'none'})"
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
            msg = f"the CSV '{file}' line {line}: expected numbers in columns {','.join(header[c] for c in columns)}"
            raise InputError(msg) from None
        if names is not None:
            names.append(row[header.index("name")] if header.index("name") < len(row) else "")
    if not values:
        msg = f"the CSV '{file}' holds no queries"
        raise InputError(msg)
    return names, np.asarray(values, dtype=float), kind
