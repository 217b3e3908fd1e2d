"""``colontexture locate``: carry points between (U, V) and the wall in LPS, one query or a CSV of them."""

from __future__ import annotations

import argparse
import io
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..markers import check_near_wall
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
        queries = _read_query_csv(args.csv)
    else:
        given = args.uv if args.uv is not None else args.lps
        queries = _Queries(None, np.asarray([given], dtype=float), "uv" if args.uv is not None else "lps",
                           ["--uv" if args.uv is not None else "--lps"])  # fmt: skip
    chart = RunFolder(args.dir).chart()
    uv, points, distance, arc, notes = _located(chart, queries)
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
    names = queries.names
    writer = csv.writer(sys.stdout, lineterminator="\n")
    writer.writerow([*(["name"] if names is not None else []), "u", "v", "x", "y", "z", "distance_mm", "arc_length_mm"])
    for k in range(len(uv)):
        writer.writerow([
            *([names[k]] if names is not None else []), f"{uv[k, 0]:.7f}", f"{uv[k, 1]:.7f}",
            *(f"{c:.4f}" for c in points[k]), f"{distance[k]:.4f}", f"{arc[k]:.4f}",
        ])  # fmt: skip
    return 0


@dataclass
class _Queries:
    """What to locate: names (None without a name column), values, kind (uv or lps), and where each came from."""

    names: list[str] | None
    values: np.ndarray
    kind: str
    where: list[str]  # "--uv", "--lps" or "the CSV 'F' line N": the start of each row's error message


def _check_uv(chart, queries: _Queries) -> None:
    values = queries.values
    finite = np.isfinite(values).all(axis=1)
    in_range = chart.closed | ((values[:, 1] >= 0.0) & (values[:, 1] <= 1.0))
    bad = np.flatnonzero(~(finite & in_range))
    if bad.size == 0:
        return
    k = bad[0]  # (the first bad row, with what is wrong with it)
    if not finite[k]:
        msg = f"{queries.where[k]}: U and V must be finite numbers"
        raise InputError(msg)
    low, high = chart.v_range
    msg = (f"{queries.where[k]}: V must be between 0 and 1 (0 at the rectum; this colon's wall spans "
           f"{low:.4f} to {high:.4f})")  # fmt: skip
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


def _located(chart, queries: _Queries):
    """Rows of (uv, lps, distance, arc length) for (U, V) or LPS queries, and notes."""
    from ..unfold import closest_wall_points  # (heavy: VTK and SciPy)

    if queries.kind == "uv":
        _check_uv(chart, queries)
        uv = queries.values.copy()
        uv[:, 0] = np.mod(uv[:, 0], 2.0)
        if chart.closed:
            uv[:, 1] = np.mod(uv[:, 1], 1.0)
        points, notes = _locate_uv(chart, uv)
        distance = np.zeros(len(uv))
    else:
        bad = np.flatnonzero(~np.isfinite(queries.values).all(axis=1))
        if bad.size:
            msg = f"{queries.where[bad[0]]}: the LPS coordinates must be finite numbers"
            raise InputError(msg)
        check_near_wall(chart.points, queries.values, queries.where)
        closest = closest_wall_points(chart, queries.values)
        uv, points, distance = chart.uv_at(closest.triangle_ids, closest.barycentric), closest.points, closest[3]
        notes = []
    return uv, points, distance, uv[:, 1] * chart.length_mm, notes


def _read_query_csv(file: Path) -> _Queries:
    """The queries of ``--csv``: quoted cells kept whole (a name may hold commas or line breaks)."""
    import csv  # (imported here: --help stays fast)

    try:
        text = file.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as error:
        msg = f"cannot read the CSV '{file}': {getattr(error, 'strerror', None) or error}"
        raise InputError(msg) from error
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        rows = list(_numbered_rows(reader))
    except csv.Error as error:
        msg = f"the CSV '{file}' line {reader.line_num}: {error}"
        raise InputError(msg) from None
    header = [name.strip().lower() for name in rows[0][1]] if rows else []
    kind = "uv" if {"u", "v"} <= set(header) else "lps" if {"x", "y", "z"} <= set(header) else None
    if kind is None:
        msg = f"the CSV '{file}' needs a header row with columns u,v or x,y,z (found {','.join(header) or 'none'})"
        raise InputError(msg)
    columns = [header.index(c) for c in (("u", "v") if kind == "uv" else ("x", "y", "z"))]
    name_column = header.index("name") if "name" in header else None
    names, values, where = ([] if name_column is not None else None), [], []
    for line, row in rows[1:]:
        if not any(cell.strip() for cell in row):
            continue
        values.append([_number(row, c, header[c], f"the CSV '{file}' line {line}") for c in columns])
        where.append(f"the CSV '{file}' line {line}")
        if names is not None:
            names.append(row[name_column] if name_column < len(row) else "")
    if not values:
        msg = f"the CSV '{file}' holds no queries"
        raise InputError(msg)
    return _Queries(names, np.asarray(values, dtype=float), kind, where)


def _numbered_rows(reader):
    """``(line, row)`` for each record, ``line`` the one it starts on (a quoted cell may span lines)."""
    start = 1
    for row in reader:
        yield start, row
        start = reader.line_num + 1


def _number(row: list[str], column: int, name: str, where: str) -> float:
    cell = row[column].strip() if column < len(row) else ""
    try:
        return float(cell)
    except ValueError:
        msg = f"{where}, column '{name}': expected a number, got {cell[:40]!r}"
        raise InputError(msg) from None
