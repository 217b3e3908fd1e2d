"""Version gates: what the older Slicer releases' bundled packages lack, in one place.

ColonTexture runs in the Python of every supported 3D Slicer release, with the packages that
release bundles (``Testing/SlicerReleases/constraints-slicer-*.txt``): Slicer 5.8 bundles
Python 3.9, NumPy 1.26, SciPy 1.13.1 and VTK 9.2; Slicer 5.10 SciPy 1.13.1 and VTK 9.5;
Slicer 5.12 SciPy 1.17 and VTK 9.6. Each gate below names the last release that needs it: once
that release is no longer supported, the gate and the branch it guards can go.
"""

from __future__ import annotations

import numpy as np
import scipy
import vtk
from scipy import sparse
from scipy.sparse.linalg import spsolve

__all__ = [
    "SCIPY_COMPILED_TRIANGULAR",
    "SUPERLU_GSTRS",
    "VTK_DECIMATION_REGULARIZES",
    "VTK_RELEASES_GIL",
    "solve_unit_lower_by_blocks",
]

# VTK's Python wrappers release the GIL while a filter runs from VTK 9.3 on (Slicer 5.10's and 5.12's
# VTK do); Slicer 5.8's VTK 9.2 holds it, so a VTK thread would stall the main thread at some NumPy call
# until the filter ends, and a mesh that a cut made useless would cost its full time.
# Remove after Slicer 5.8.
VTK_RELEASES_GIL = (vtk.vtkVersion.GetVTKMajorVersion(), vtk.vtkVersion.GetVTKMinorVersion()) >= (9, 3)

# The quadric decimation's regularisation (against needle triangles) is there from VTK 9.3 on, not in
# Slicer 5.8's VTK 9.2, where the decimation runs unregularised. Remove after Slicer 5.8.
VTK_DECIMATION_REGULARIZES = hasattr(vtk.vtkQuadricDecimation, "RegularizeOn")

# SciPy's spsolve_triangular is compiled from SciPy 1.14 on; before (Slicer 5.8 and 5.10 bundle 1.13.1)
# it loops in Python, much slower than SuperLU on the triangular matrix in its own order
# (:func:`solve_unit_lower_by_blocks`). Remove after Slicer 5.10.
SCIPY_COMPILED_TRIANGULAR = tuple(int(p) for p in scipy.__version__.split(".")[:2]) >= (1, 14)

# The SuperLU triangular solve that spsolve_triangular calls from SciPy 1.14 on, read only where
# SCIPY_COMPILED_TRIANGULAR is true. It lives in a private SciPy module: None where a release moved it,
# and the public spsolve_triangular is used instead.
try:
    from scipy.sparse.linalg._dsolve import _superlu
except ImportError:  # pragma: no cover - SciPy moved it: the public call still works
    _superlu = None
SUPERLU_GSTRS = getattr(_superlu, "gstrs", None)


def solve_unit_lower_by_blocks(matrix, rhs: np.ndarray, block_rows: int) -> np.ndarray:
    """``matrix^-1 rhs`` for a unit lower-triangular ``matrix`` where :data:`SCIPY_COMPILED_TRIANGULAR`
    is False: SuperLU in the matrix's own order (no pivoting happens: the diagonal is 1 and no
    off-diagonal weight exceeds 1), ``block_rows`` rows at a time (its memory grows with the rows it
    holds), each block after moving the columns already solved to the right-hand side.
    Remove after Slicer 5.10, with :data:`SCIPY_COMPILED_TRIANGULAR`."""
    matrix = sparse.csr_matrix(matrix)
    solution = np.empty(rhs.shape)
    for start in range(0, matrix.shape[0], block_rows):
        stop = min(start + block_rows, matrix.shape[0])
        rows = matrix[start:stop]
        right = rhs[start:stop] - rows[:, :start] @ solution[:start] if start else rhs[start:stop]
        block = sparse.csc_matrix(rows[:, start:stop])
        solution[start:stop] = np.asarray(spsolve(block, right, permc_spec="NATURAL")).reshape(stop - start, -1)
    return solution
