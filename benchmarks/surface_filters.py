"""Each filter of the surface stage timed on the full-grid contour of the 8M-voxel lumen with handles
(synthetic/handles.py, its handles repaired on the mask first; its thin walls keep the coarse
contour from being used), in the stage's order and with the decimation before the smoothing.

    .venv/bin/python benchmarks/surface_filters.py

Writes the ``surface_filters`` table of docs/performance.md with COLONTEXTURE_BENCHMARK_DOCS=1.
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from common import publish, table

from ColonTextureLib.stages import surface, topology
from ColonTextureLib.synthetic.handles import handles_phantom

PHANTOM = {"radius_mm": 21.5, "limb_mm": 200.0, "limbs": 5, "per_kind": 24}


def _timed(rows: list, order: str, name: str, function, *args):
    start = time.perf_counter()
    result = function(*args)
    rows.append({"order": order, "filter": name, "s": time.perf_counter() - start,
                 "triangles": result.GetNumberOfPolys()})  # fmt: skip
    return result


def main() -> None:
    phantom = handles_phantom(**PHANTOM)
    lumen = topology.repair_local_handles(phantom.mask, phantom.geometry).lumen
    rows: list[dict] = []
    contour = _timed(rows, "stage", "flying edges", surface.marching_cubes, lumen)
    surface._transform_points(contour, phantom.geometry, (-1.0, -1.0, -1.0))
    for order in ("stage", "decimate first"):
        mesh = contour
        steps = [("smoothing", surface._windowed_sinc, 20, 0.01), ("quadric decimation", surface._decimate, 0.75, 0.05)]
        for name, function, *arguments in steps if order == "stage" else steps[::-1]:
            mesh = _timed(rows, order, name, function, mesh, *arguments)
        mesh = _timed(rows, order, "relaxation", surface._windowed_sinc, mesh, 10, surface.RELAXATION_PASSBAND)
        mesh = _timed(rows, order, "normals and cleaning", surface._largest_with_inward_normals, mesh)
        _timed(rows, order, "defect check", lambda m: (surface.mesh_defects(m), m)[1], mesh)
        defects = surface.mesh_defects(mesh)
        rows.append({"order": order, "filter": "defects left", "s": float("nan"), "triangles": sum(defects.values())})
    columns = [("order", "order"), ("filter", "filter"), ("s", "s"), ("triangles", "triangles out")]
    publish("surface_filters", table(rows, columns))


if __name__ == "__main__":
    main()
