"""How tight the Laplace solve must be: correspondences at several tolerances against a tight reference.

For the curved tube phantom (0.7 x 0.7 x 1.0 mm) and the real colon mask, the lumen and
centreline of one pipeline run are kept; Laplace's equation is then solved at each tolerance
(float32, as the pipeline does) by the default multigrid-preconditioned conjugate gradients and by
plain conjugate gradients from the cascadic initial guess (``--laplace-solver cg``), and the
Eulerian correspondence computed. Each is compared with a float64 solve to 1e-9: the distance
between corresponding centreline points X_c at the surface voxels (mm; the error in V times the
length), and how many surface voxels jump by more than JUMP_MM: those sit where streamlines from
neighbouring wall points part for different stretches of the centreline (contacts, deep folds),
so any change in the potential can send them either way.

    .venv/bin/python benchmarks/laplace_tolerance.py
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from common import phantom_and_real_results, publish, table

from ColonTextureLib.stages import correspondence as co

TOLERANCES = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)
SOLVERS = ("multigrid", "cg")
REFERENCE = 1e-9
JUMP_MM = 5.0  # a move this large is a different stretch of the centreline, not an error


def main() -> None:
    rows = []
    for name, result in phantom_and_real_results():
        lumen, geometry = result.lumen, result.lumen_geometry
        centre_flat, centre_lps = co.voxelise_centreline(result.centreline, lumen, geometry)
        domain = co.build_domain(lumen, centre_flat)
        reference = co.solve_laplace(domain, geometry, tolerance=REFERENCE, dtype=np.float64, max_iterations=20000)
        truth = co.eulerian_correspondence(domain, geometry, reference, centre_lps).centreline_lps
        for solver, tolerance in ((solver, tolerance) for solver in SOLVERS for tolerance in TOLERANCES):
            start = time.perf_counter()
            laplace = co.solve_laplace(domain, geometry, tolerance=tolerance, solver=solver)
            seconds = time.perf_counter() - start
            found = co.eulerian_correspondence(domain, geometry, laplace, centre_lps).centreline_lps
            distance = np.linalg.norm(found - truth, axis=1)
            distance = distance[np.isfinite(distance)]
            rows.append(
                {
                    "case": name,
                    "unknowns": domain.n_unknown,
                    "solver": solver,
                    "tolerance": f"{tolerance:.0e}",
                    "iterations": laplace.iterations,
                    "solve_s": seconds,
                    "median_mm": float(np.median(distance)),
                    "mean_mm": float(distance.mean()),
                    "p99_mm": float(np.percentile(distance, 99)),
                    "max_mm": float(distance.max()),
                    "jumps": int((distance > JUMP_MM).sum()),
                    "jumps_pct": 100 * float((distance > JUMP_MM).mean()),
                }
            )
            print(f"{name} {solver} {tolerance:.0e}: {seconds:.2f} s, max {distance.max():.3f} mm", flush=True)
    print(f"\nCorrespondence X_c at the surface voxels against a float64 solve to {REFERENCE:.0e}\n")
    columns = [
        ("case", "case"),
        ("unknowns", "unknowns"),
        ("solver", "solver"),
        ("tolerance", "tolerance"),
        ("iterations", "iterations"),
        ("solve_s", "solve [s]"),
        ("median_mm", "median |dX_c| [mm]"),
        ("mean_mm", "mean [mm]"),
        ("p99_mm", "p99 [mm]"),
        ("max_mm", "max [mm]"),
        ("jumps", f"voxels > {JUMP_MM:g} mm"),
        ("jumps_pct", "%"),
    ]
    publish("laplace", table(rows, columns))


if __name__ == "__main__":
    main()
