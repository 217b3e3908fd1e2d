"""The conformal set (U', W) against the paper's map and against the unwrappers that are installed.

One metric code for every method: each method's UV scaled to the 3D area; per-triangle singular
values of the Jacobian (Sander et al. 2001): L2 stretch, area distortion and conformality; a
triangle folded when its UV area has the opposite sign to the majority. The triangles nearest each
pole holding 5 % of the area are left out of the conformal set's measure (and of the others', for a
like comparison), as the conformal map cannot be regular at the poles.

Cases: the curved tube phantom (0.7 x 0.7 x 1.0 mm) and the shared real colon (its reference end
points). Methods: the paper's (U pi r, V L), the conformal (U', W), and, where their Python packages
import (kept out of the package's dependencies), xatlas with its defaults and libigl's LSCM with the
mesh cut open at the U wrap. Blender's unwrappers need ``bpy`` and are measured only where it imports.

    pip install --target /tmp/extra xatlas libigl   # then remove /tmp/extra/numpy* and /tmp/extra/scipy*
    PYTHONPATH=/tmp/extra .venv/bin/python benchmarks/conformal.py
"""

from __future__ import annotations

import importlib
import os
import sys
import time

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

sys.path.insert(0, os.path.dirname(__file__))
from common import phantom_and_real_results, publish, table
from vtk.util import numpy_support

from ColonTextureLib import fielddata
from ColonTextureLib.outputs.export import split_along_cut
from ColonTextureLib.stages import conformal as conformal_stage
from ColonTextureLib.stages import quality


def _mesh(surface):
    points = numpy_support.vtk_to_numpy(surface.GetPoints().GetData()).astype(float)
    triangles = numpy_support.vtk_to_numpy(surface.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    uv = numpy_support.vtk_to_numpy(surface.GetPointData().GetTCoords()).astype(float)
    return points, triangles, uv


def _measure(points, triangles, chart, keep, charts=None) -> dict:
    """The metrics over the triangles ``keep``; a triangle is folded against its own chart's majority
    (``charts``: each triangle's chart, one chart when None)."""
    per = quality.triangle_distortion(points, triangles, chart)
    signed = quality.signed_areas(chart)
    charts = np.zeros(len(triangles), np.int64) if charts is None else charts
    majority = np.sign(np.bincount(charts, weights=signed))[charts]
    folded = int(np.sum((np.sign(signed) != majority) & (signed != 0) & keep))
    scale = np.sqrt(np.nansum(per["area_chart"]) / np.nansum(per["area_3d"]))
    area = per["area_ratio"] * scale**2
    area = np.maximum(area, 1.0 / area)
    row = {"folded": folded}
    for key, values in (("l2", per["l2"] * scale), ("area", area), ("conformality", per["conformality"])):
        finite = values[keep & np.isfinite(values)]
        row[key] = f"{np.median(finite):.2f} / {np.percentile(finite, 95):.2f}"
    return row


def _paper_chart(surface, triangles, uv):
    radius = fielddata.field_value(surface, fielddata.MEAN_RADIUS_MM)
    length = fielddata.field_value(surface, fielddata.CENTRELINE_LENGTH_MM)
    return quality.chart_coordinates(triangles, uv[:, 0], uv[:, 1], radius_mm=radius, length_mm=length)


def _others(points, triangles, uv):
    """``(method, chart or None, seconds, note)`` for the unwrappers that import here."""
    found = []
    try:
        xatlas = importlib.import_module("xatlas")
    except ImportError:
        found.append(("xatlas", None, None, "not installed (pip install xatlas)"))
    else:
        began = time.perf_counter()
        mapping, faces, coords = xatlas.parametrize(points.astype(np.float32), triangles.astype(np.uint32))
        seconds = time.perf_counter() - began
        charts = _charts(faces, len(coords))
        found.append((f"xatlas {importlib.import_module('importlib.metadata').version('xatlas')}",
                      (points[mapping], faces, coords, charts), seconds, f"{charts.max() + 1} charts"))  # fmt: skip
    try:
        igl = importlib.import_module("igl")
    except ImportError:
        found.append(("libigl LSCM", None, None, "not installed (pip install libigl)"))
    else:
        source, corners, _ = split_along_cut(triangles, uv[:, 0])  # (one chart: the mesh cut at the U wrap)
        ends = np.array([np.argmin(uv[source, 1]), np.argmax(uv[source, 1])])
        began = time.perf_counter()
        result = igl.lscm(points[source], corners.astype(np.int64), ends, np.array([[0.0, 0.0], [1.0, 0.0]]))
        seconds = time.perf_counter() - began
        coords = result[0] if isinstance(result, tuple) else result  # (libigl 2.6: the UV and the system matrix)
        version = importlib.import_module("importlib.metadata").version("libigl")
        found.append((f"libigl {version} LSCM", (points[source], corners, coords, None), seconds,
                      "the U wrap, cut open (its two sides do not match)"))  # fmt: skip
    try:
        importlib.import_module("bpy")
    except ImportError:
        found.append(("Blender", None, None, "bpy not installed (pip install bpy)"))
    return found


def _charts(faces: np.ndarray, count: int) -> np.ndarray:
    """Each face's connected piece of a UV mesh (xatlas's charts)."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    graph = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(count, count))
    return csgraph.connected_components(graph, directed=False)[1][faces[:, 0]]


def main() -> None:
    rows = []
    for name, result in phantom_and_real_results():
        points, triangles, uv = _mesh(result.surface)
        section = result.report.conformal
        mapped = conformal_stage.ConformalMap(
            *np.asarray(numpy_support.vtk_to_numpy(result.surface.GetPointData().GetArray(
                conformal_stage.CONFORMAL_ARRAY)), float).T, section["repeats"],
            (int(np.argmin(uv[:, 1])), int(np.argmax(uv[:, 1]))), float("nan"),
        )  # fmt: skip
        area = quality.triangle_distortion(points, triangles, _paper_chart(result.surface, triangles, uv))["area_3d"]
        band = conformal_stage.pole_band(points, triangles, mapped.poles, area)
        total = sum(result.report.timings_s.values())
        share = f"{100 * result.report.timings_s['conformal'] / total:.1f} % of the run"
        for method, chart, seconds, extra in (
            ("paper (U pi r, V L)", _paper_chart(result.surface, triangles, uv), total, {}),
            ("conformal (U', W)", conformal_stage.chart(triangles, mapped), result.report.timings_s["conformal"],
             {"share": share}),
        ):  # fmt: skip
            rows.append({"case": name, "method": method, "seconds": f"{seconds:.2f}", "seams": "the U wrap only",
                         **_measure(points, triangles, chart, ~band), **extra})  # fmt: skip
        for method, found, seconds, note in _others(points, triangles, uv):
            row = {"case": name, "method": method, "seams": note}
            if found is not None:
                mesh_points, faces, coords, charts = found
                row.update(seconds=f"{seconds:.2f}", **_measure(mesh_points, faces, coords[faces],
                                                                np.ones(len(faces), bool), charts))  # fmt: skip
            rows.append(row)
    columns = [("case", "case"), ("method", "method"), ("seconds", "time (s)"), ("seams", "seams"),
               ("folded", "folded"), ("l2", "L2 median / p95"), ("area", "area median / p95"),
               ("conformality", "conformality median / p95"), ("share", "conformal stage")]  # fmt: skip
    publish("conformal", table(rows, columns))


if __name__ == "__main__":
    main()
