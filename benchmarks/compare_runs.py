"""How far two runs' texture coordinates are apart, vertex by vertex, in chart millimetres.

The accuracy bound for speed work: on the shared real colon the vertices' U and V stay
within 0.1 mm (median, in chart millimetres: U x pi x mean radius, V x centreline length) of the
result before the speed-up. Give two run folders (or two ``colon.vtp`` files) of the same case:

    .venv/bin/python benchmarks/compare_runs.py BEFORE/colon.vtp AFTER/colon.vtp

Vertices are paired by position (the nearest vertex of the other mesh), so two meshes of one lumen
compare even when their vertex order differs; the table also says how far the paired vertices are.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from vtk.util import numpy_support

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from ColonTextureLib import io
from ColonTextureLib.arrays import polydata_points, wrap
from ColonTextureLib.fielddata import CENTRELINE_LENGTH_MM, MEAN_RADIUS_MM, field_value


def _read(path: str):
    path = Path(path)
    surface = io.read_polydata(path / "colon.vtp" if path.is_dir() else path)
    length = float(field_value(surface, CENTRELINE_LENGTH_MM))
    radius = float(field_value(surface, MEAN_RADIUS_MM))
    tcoords = numpy_support.vtk_to_numpy(surface.GetPointData().GetTCoords())
    return polydata_points(surface), tcoords, length, radius


def compare(before: str, after: str) -> dict:
    """Median, 99th percentile and maximum of |dU| and |dV| (chart mm) over the vertices of ``after``."""
    points_a, uv_a, length, radius = _read(before)
    points_b, uv_b, _, _ = _read(after)
    distance, nearest = cKDTree(points_a).query(points_b)
    du = np.abs(wrap(uv_b[:, 0] - uv_a[nearest, 0], 2.0)) * np.pi * radius
    dv = np.abs(uv_b[:, 1] - uv_a[nearest, 1]) * length
    row = {"vertices": (len(points_a), len(points_b)), "paired_mm": float(np.median(distance))}
    for name, values in (("du_mm", du), ("dv_mm", dv)):
        row[name] = {k: float(f(values)) for k, f in (("median", np.median), ("p99", lambda x: np.percentile(x, 99)),
                                                     ("max", np.max))}  # fmt: skip
    return row


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    result = compare(sys.argv[1], sys.argv[2])
    print(f"vertices {result['vertices'][0]} / {result['vertices'][1]}, paired within {result['paired_mm']:.4f} mm "
          "(median)")  # fmt: skip
    print("| | median mm | p99 mm | max mm |\n|---|---|---|---|")
    for name in ("du_mm", "dv_mm"):
        r = result[name]
        print(f"| {name[:2].upper()} | {r['median']:.4f} | {r['p99']:.4f} | {r['max']:.4f} |")
