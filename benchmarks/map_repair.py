"""The map repair alone (stages/repair.py) on the meshes and maps the pipeline hands it: the lumen
with 96 handles (synthetic/handles.py) and the shared colon (skipped without ../shared). Each
case's pipeline runs once without the map repair; its surface, its unrepaired U, V and its
centreline are then repaired three times, and the best time is kept.

    .venv/bin/python benchmarks/map_repair.py

Writes the ``map_repair`` table of docs/performance.md with COLONTEXTURE_BENCHMARK_DOCS=1.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from common import SHARED, publish, table

from ColonTextureLib import io, pipeline
from ColonTextureLib.arrays import polydata_triangles
from ColonTextureLib.stages import repair
from ColonTextureLib.synthetic.handles import handles_phantom

PHANTOM = {"radius_mm": 21.5, "limb_mm": 200.0, "limbs": 5, "per_kind": 24}
REPEATS = 3


def _cases():
    """``(name, mask, geometry, rectum, caecum)`` for each case whose data is here."""
    phantom = handles_phantom(**PHANTOM)
    yield (
        "8M-voxel lumen with 96 handles",
        phantom.mask,
        phantom.geometry,
        phantom.truth["rectum_lps"],
        phantom.truth["caecum_lps"],
    )
    colon = SHARED / "data" / "gca-edin-00090"
    if (colon / "mask.nrrd").is_file():
        path = json.loads((colon / "path.json").read_text())
        points, landmarks = np.asarray(path["points"]), path["landmarks"]
        mask, geometry = io.image_to_array(io.read_image(colon / "mask.nrrd"))
        yield "real colon mask", mask, geometry, points[0], points[(landmarks["ICVc"] + landmarks["AO"]) // 2]


def _row(name, mask, geometry, rectum, caecum) -> dict:
    from vtk.util import numpy_support

    result = pipeline.texture_mask(
        mask, geometry, rectum=rectum, caecum=caecum, parameters=pipeline.Parameters(map_repair=False)
    )
    points = numpy_support.vtk_to_numpy(result.surface.GetPoints().GetData()).astype(float)
    triangles = polydata_triangles(result.surface)
    uv = numpy_support.vtk_to_numpy(result.surface.GetPointData().GetTCoords()).astype(float)
    graph = repair.mesh_graph(points, triangles)  # (the pipeline builds it beside the voxel stages)
    seconds = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        _, _, stats = repair.repair_map(points, triangles, uv[:, 0], uv[:, 1], result.centreline, graph=graph)
        seconds.append(time.perf_counter() - start)
    return {
        "case": name,
        "vertices": len(points),
        "before": stats["before"]["vertices"],
        "rounds": len(stats["rounds"]),
        "passes": len({r["pass"] for r in stats["rounds"]}),
        "after": stats["after"]["vertices"],
        "best": f"{min(seconds):.2f}",
        "all": " / ".join(f"{s:.2f}" for s in seconds),
    }


def main() -> None:
    rows = [_row(*case) for case in _cases()]
    columns = [
        ("case", "case"),
        ("vertices", "vertices"),
        ("before", "defective vertices before"),
        ("passes", "passes"),
        ("rounds", "rounds"),
        ("after", "defective vertices after"),
        ("best", f"best of {REPEATS} s"),
        ("all", "each s"),
    ]
    publish("map_repair", table(rows, columns))


if __name__ == "__main__":
    main()
