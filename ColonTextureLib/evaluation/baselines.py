"""Baselines the Laplace parameterisation is compared with, on the same mesh and centreline.

``closest_point``
    Each vertex takes V from its nearest centreline point and U from the angle in that point's
    frame: what centreline angular/abscissa metrics (VMTK) and many atlas tools do. Where the
    colon bends tighter than its radius, or segments lie close, nearest points jump.
``harmonic``
    A mesh-based harmonic longitudinal coordinate: the end caps are cut off, and if what remains
    is a topological cylinder (Euler characteristic 0, two boundary loops) V solves the
    cotangent Laplace equation on the surface between V = 0 on the rectum loop and 1 on the
    caecum loop, rescaled to the arc length the body spans; U is the angle in the centreline
    frame at that V. On other topologies it is not applicable, and the reason says why.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from ..arrays import unique, unique_rows
from ..stages.correspondence import require_pyamg
from ..stages.quality import mesh_edges
from ..stages.tcoords import u_from_frame

__all__ = ["HarmonicResult", "NotApplicableError", "closest_point_tcoords", "harmonic_tcoords"]


class NotApplicableError(ValueError):
    """The baseline cannot be computed on this mesh (the message says why)."""


def closest_point_tcoords(points: np.ndarray, centreline) -> tuple[np.ndarray, np.ndarray]:
    """U, V of each vertex from its nearest centreline point."""
    s = centreline.locate(points)
    position, heading, up = centreline.frame_at(s)
    u = u_from_frame(points - position, heading, up)
    v = s / centreline.length
    return u, (np.mod(v, 1.0) if centreline.closed else v)


@dataclass
class HarmonicResult:
    """The harmonic baseline on the body of the mesh (end caps cut off).

    Attributes
    ----------
    keep
        Mask of the original vertices that remain.
    triangles
        Triangles of the cut mesh, indexing the original vertices.
    u, v
        Per original vertex (NaN on the cut caps).
    """

    keep: np.ndarray
    triangles: np.ndarray
    u: np.ndarray
    v: np.ndarray


def _cotangent_laplacian(points: np.ndarray, triangles: np.ndarray) -> sparse.csr_array:
    rows, cols, values = [], [], []
    for k in range(3):
        i, j, o = triangles[:, (k + 1) % 3], triangles[:, (k + 2) % 3], triangles[:, k]
        a, b = points[i] - points[o], points[j] - points[o]
        cot = np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(np.cross(a, b), axis=1), 1e-12)
        rows += [i, j]
        cols += [j, i]
        values += [0.5 * cot, 0.5 * cot]
    count = len(points)
    weights = sparse.csr_array(
        (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(count, count)
    )
    return sparse.diags_array(np.asarray(weights.sum(axis=1)).ravel()) - weights


def _boundary_loops(triangles: np.ndarray, count: int) -> list[np.ndarray]:
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    distinct, uses = unique_rows(edges, return_counts=True)
    boundary = distinct[uses == 1]
    if boundary.size == 0:
        return []
    graph = sparse.coo_array((np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])), shape=(count, count))
    _, labels = connected_components(graph, directed=False)
    vertices = unique(boundary)
    return [vertices[labels[vertices] == label] for label in unique(labels[vertices])]


def harmonic_tcoords(points: np.ndarray, triangles: np.ndarray, centreline) -> HarmonicResult:
    """The harmonic longitudinal baseline (see the module notes).

    Raises
    ------
    NotApplicableError
        For a closed loop, or when the surface without its caps is not a cylinder.
    """
    if centreline.closed:
        msg = "not applicable: a closed loop has no ends to cut, so its surface is never a cylinder"
        raise NotApplicableError(msg)
    s = centreline.locate(points)
    position, _, _ = centreline.frame_at(s)
    distance = np.linalg.norm(points - position, axis=1)
    length = centreline.length
    # cut each cap one local radius (+1 mm) from its end of the centreline
    cut_start = float(np.median(distance[s < min(10.0, 0.1 * length)])) + 1.0
    cut_end = float(np.median(distance[s > length - min(10.0, 0.1 * length)])) + 1.0
    keep = (s > cut_start) & (s < length - cut_end)
    kept_triangles = triangles[np.all(keep[triangles], axis=1)]
    count = len(points)
    graph = sparse.coo_array(
        (
            np.ones(3 * len(kept_triangles)),
            (kept_triangles.reshape(-1), np.roll(kept_triangles, 1, axis=1).reshape(-1)),
        ),
        shape=(count, count),
    )
    _, labels = connected_components(graph, directed=False)
    used = unique(kept_triangles)
    if used.size == 0:
        msg = "not applicable: nothing is left after cutting the end caps"
        raise NotApplicableError(msg)
    largest = np.bincount(labels[used]).argmax()
    kept_triangles = kept_triangles[labels[kept_triangles[:, 0]] == largest]
    used = unique(kept_triangles)
    edges = mesh_edges(kept_triangles)
    euler = len(used) - len(edges) + len(kept_triangles)
    loops = _boundary_loops(kept_triangles, count)
    if euler != 0 or len(loops) != 2:
        handles = (2 - len(loops) - euler) // 2
        detail = f"{handles} handle(s)" if handles > 0 else f"{len(loops)} boundary loops"
        msg = (
            f"not applicable: without its end caps the surface has Euler characteristic {euler} and "
            f"{len(loops)} boundary loops ({detail}), not a cylinder (0 and 2)"
        )
        raise NotApplicableError(msg)
    start_loop, end_loop = sorted(loops, key=lambda loop: float(np.mean(s[loop])))
    laplacian = _cotangent_laplacian(points, kept_triangles)
    fixed = np.zeros(count, dtype=bool)
    fixed[start_loop] = fixed[end_loop] = True
    value = np.zeros(count)
    value[end_loop] = 1.0
    free = np.setdiff1d(used, np.flatnonzero(fixed))
    system = laplacian[free][:, free].tocsr()
    rhs = -(laplacian[free][:, np.flatnonzero(fixed)] @ value[fixed])
    solver = require_pyamg().smoothed_aggregation_solver(system, symmetry="symmetric")
    value[free] = solver.solve(rhs, tol=1e-10, accel="cg", maxiter=500)
    inside = np.zeros(count, dtype=bool)
    inside[used] = True
    first, last = float(np.mean(s[start_loop])), float(np.mean(s[end_loop]))
    arc = first + value * (last - first)  # the harmonic coordinate spread over the arc the body spans
    u = np.full(count, np.nan)
    v = np.full(count, np.nan)
    position, heading, up = centreline.frame_at(arc[inside])
    u[inside] = u_from_frame(points[inside] - position, heading, up)
    v[inside] = arc[inside] / length
    return HarmonicResult(inside, kept_triangles, u, v)
