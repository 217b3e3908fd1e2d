"""The whole run against one plain SciPy conjugate-gradient solve of the same Laplace system.

The complex-colons target is 20 s for 8 M lumen voxels with 20 and more handles, which on the
machine that set it was about 0.35 of one plain conjugate-gradient solve of the lumen's Laplace
system. That ratio moves far less with the machine's speed than either time does, so this script
measures both in one process, back to back: the pipeline on a case of ``benchmarks/core.py``
(its stage times summed, as there), then SciPy's ``cg`` on the very system the pipeline's Laplace
stage solved (float64, from zero, to the same relative residual 1e-6; building the matrix is not
counted).

    .venv/bin/python benchmarks/plain_cg.py                 # the lumen with handles, the real colon at 0.4 mm
    .venv/bin/python benchmarks/plain_cg.py --rounds 2      # each case twice, in turn
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

from common import SHARED, publish, run_child, table, timed
from core import CASES

DEFAULT_CASES = ("8M-voxel lumen with 96 handles", "real colon at 0.4 mm")
TARGET_RATIO = 0.35

# the pipeline's Laplace system, kept as its stage hands it over
CAPTURE = """
from ColonTextureLib.stages import correspondence as _correspondence
_captured = {}
_solve_laplace = _correspondence.solve_laplace
def _capture(domain, geometry, **options):
    _captured['problem'] = (domain, geometry)
    return _solve_laplace(domain, geometry, **options)
_correspondence.solve_laplace = _capture
"""

PLAIN_CG = """
import time
import numpy as np
from scipy.sparse.linalg import cg
from ColonTextureLib.stages import laplace as _laplace
_domain, _geometry = _captured.pop('problem')
_matrix, _rhs = _laplace.laplace_system(_domain, _geometry, dtype=np.float64)
_iterations = [0]
def _count(_):
    _iterations[0] += 1
_start = time.perf_counter()
_, _info = cg(_matrix, _rhs, rtol=1e-6, maxiter=100000, callback=_count)
RESULT = {'voxels': r.report['counts']['lumen_voxels'], 'end_to_end_s': end_to_end_s,
          'laplace_iterations': r.report['laplace']['iterations'], 'cg_s': time.perf_counter() - _start,
          'cg_iterations': _iterations[0], 'cg_converged': _info == 0}
"""


def main(selected: list[str], rounds: int) -> None:
    rows = []
    for round_number in range(1, rounds + 1):
        for name in selected:
            if "real" in name and not (SHARED / "data" / "gca-edin-00090").is_dir():
                print(f"skipping {name}: ../shared is absent")
                continue
            result = run_child(CAPTURE + timed(CASES[name]) + PLAIN_CG)
            ratio = result["end_to_end_s"] / result["cg_s"]
            rows.append({"case": name, "round": round_number, **result, "ratio": ratio})
            print(f"{name}: {result['end_to_end_s']:.1f} s against {result['cg_s']:.1f} s ({ratio:.2f})", flush=True)
    columns = [
        ("case", "case"),
        ("round", "round"),
        ("voxels", "lumen voxels"),
        ("end_to_end_s", "pipeline s"),
        ("laplace_iterations", "multigrid fine iterations"),
        ("cg_s", "plain CG s"),
        ("cg_iterations", "plain CG iterations"),
        ("ratio", "pipeline / plain CG"),
    ]
    publish("plain_cg", table(rows, columns) + f"\n\nTarget: pipeline / plain CG ≤ {TARGET_RATIO}.")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cases", nargs="*", help="cases of benchmarks/core.py (default: the complex-colons targets)")
    parser.add_argument("--rounds", type=int, default=1, help="run every case this many times, in turn")
    arguments = parser.parse_args()
    chosen = [name for name in CASES if any(s in name for s in arguments.cases)] if arguments.cases else DEFAULT_CASES
    main(list(chosen), arguments.rounds)
