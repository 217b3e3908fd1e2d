"""Our Laplace correspondences against two baselines on the same mesh and centreline.

- closest point: each vertex takes V from its nearest centreline point and U from its direction
  in that point's frame (what one would do without the PDE);
- harmonic: a cotangent-Laplacian harmonic map of the mesh to a cylinder with the two end
  loops fixed (only defined for a surface with the topology of an open tube).

Cases: the curved tube phantom (0.7 x 0.7 x 1.0 mm), the torus phantom and the real colon
mask. Folded triangles, tears, Sander's L2 stretch (1 = isometric up to scale) and the
median conformality (1 = angle-preserving).

    .venv/bin/python benchmarks/baselines.py
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from common import phantom_and_real_results, table

from ColonTextureLib.arrays import polydata_points, polydata_triangles
from ColonTextureLib.evaluation import baselines, quality


def row(case: str, method: str, q: dict, seconds: float) -> dict:
    return {
        "case": case,
        "method": method,
        "seconds": seconds,
        "folded": q["folded_triangles"],
        "folded_pct": 100 * q["folded_fraction"],
        "tears": q["tears"],
        "stretch": q["stretch_l2_mesh"],
        "conformality": q["conformality"]["median"],
    }


def main() -> None:
    rows = []
    for name, result in phantom_and_real_results(torus=True):
        points, triangles = polydata_points(result.surface), polydata_triangles(result.surface)
        centreline = result.centreline
        timings = result.report["timings_s"]
        ours = timings["laplace"] + timings["correspondence"] + timings["texture"]
        rows.append(row(name, "Laplace (ours)", result.report["quality"], ours))
        start = time.perf_counter()
        u, v = baselines.closest_point_tcoords(points, centreline)
        seconds = time.perf_counter() - start
        q = quality.parameterisation_quality(points, triangles, u, v, centreline)
        rows.append(row(name, "closest point", q, seconds))
        start = time.perf_counter()
        try:
            harmonic = baselines.harmonic_tcoords(points, triangles, centreline)
        except baselines.NotApplicableError as error:
            rows.append({"case": name, "method": "harmonic", "folded": str(error)})
        else:
            seconds = time.perf_counter() - start
            q = quality.parameterisation_quality(
                points, harmonic.triangles, np.nan_to_num(harmonic.u), np.nan_to_num(harmonic.v), centreline
            )
            rows.append(row(name, "harmonic", q, seconds))
        print(f"{name}: done", flush=True)
    print("\nParameterisation quality on the same mesh and centreline (time: the U, V step only; ours is Laplace +")
    print("correspondence + vertex interpolation)\n")
    columns = [
        ("case", "case"),
        ("method", "method"),
        ("folded", "folded triangles"),
        ("folded_pct", "folded %"),
        ("tears", "tears"),
        ("stretch", "L2 stretch"),
        ("conformality", "median conformality"),
        ("seconds", "time [s]"),
    ]
    print(table(rows, columns))


if __name__ == "__main__":
    main()
