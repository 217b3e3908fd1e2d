"""Paper section 2.5: U, V texture coordinates.

For each surface voxel X_0 with centreline point X_c = phi_0(X_0) (eq. 5), V is the normalised
arc length of X_c on the spline (eq. 6-8) and U in [0, 2) is the angle of N = X_0 - X_c around
the heading, measured from the propagated up-vector (eq. 9-10). Vertex values come from
inverse-distance weighting of the surface voxels within a cut-off; U (and V on a closed loop)
is averaged as an angle, so no average ever crosses the U = 0/2 seam. U1 and U2 are the
mirrored and rotated coordinates of the two-texture method (eq. 11-12).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from vtk.util import numpy_support

from ..arrays import Threads, worker_threads, wrap
from .centreline import Centreline

__all__ = [
    "VertexTCoords",
    "attach_tangents",
    "attach_tcoords",
    "interpolate_to_vertices",
    "mirrored_u",
    "rotated_u",
    "tangent_frames",
    "u_from_frame",
    "voxel_tcoords",
]


def u_from_frame(offset: np.ndarray, heading: np.ndarray, up: np.ndarray) -> np.ndarray:
    """U in [0, 2) of offsets ``N = X_0 - X_c`` in the local frame (eq. 9-10).

    ``B = acos(Y . N) / pi`` with ``U = B`` where ``(Y x N) . Z > 0`` and ``2 - B`` otherwise:
    the angle from the up-vector Y, counter-clockwise about the heading Z, over pi. N is first
    projected onto the plane normal to Z, which equals eq. 9 when N lies in that plane and
    keeps U an exact angle when it does not.
    """
    cosine = np.sum(offset * up, axis=1)
    sine = np.sum(np.cross(up, offset) * heading, axis=1)
    return np.mod(np.arctan2(sine, cosine) / np.pi, 2.0)


def voxel_tcoords(
    surface_lps: np.ndarray,
    centreline_lps: np.ndarray,
    centreline: Centreline,
    *,
    arc_length_mm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """U and V of surface voxels from their correspondences (eq. 5-10).

    Parameters
    ----------
    surface_lps
        ``(N, 3)`` surface voxel centres X_0.
    centreline_lps
        ``(N, 3)`` their correspondences ``phi_0(X_0)``.
    centreline
        The spline ``f_c`` with its frame.
    arc_length_mm
        ``centreline.locate(centreline_lps)`` where a caller already has it (NaN where unresolved).

    Returns
    -------
    U, V
        U in [0, 2), V in [0, 1] (``[0, 1)`` on a loop); NaN where the correspondence is unresolved.
    """
    u = np.full(len(surface_lps), np.nan)
    v = np.full(len(surface_lps), np.nan)
    known = np.isfinite(centreline_lps).all(axis=1)  # unresolved correspondences stay NaN
    s = centreline.locate(centreline_lps[known]) if arc_length_mm is None else arc_length_mm[known]
    position, heading, up = centreline.frame_at(s)
    u[known] = u_from_frame(surface_lps[known] - position, heading, up)
    v[known] = np.mod(s / centreline.length, 1.0) if centreline.closed else s / centreline.length
    return u, v


@dataclass
class VertexTCoords:
    """Texture coordinates interpolated onto mesh vertices.

    Attributes
    ----------
    u, v
        Per-vertex U in [0, 2) and V in [0, 1].
    filled_by_nearest
        Vertices with no surface voxel inside the cut-off, which took the nearest voxel's values.
    """

    u: np.ndarray
    v: np.ndarray
    filled_by_nearest: int


def _circular_mean(values: np.ndarray, weights: np.ndarray, period: float) -> np.ndarray:
    angle = values * (2.0 * np.pi / period)
    c = np.sum(weights * np.cos(angle), axis=1)
    s = np.sum(weights * np.sin(angle), axis=1)
    return np.mod(np.arctan2(s, c) * (period / (2.0 * np.pi)), period)


def interpolate_to_vertices(
    vertices_lps: np.ndarray,
    voxel_lps: np.ndarray,
    voxel_u: np.ndarray,
    voxel_v: np.ndarray,
    *,
    cutoff_mm: float = 2.0,
    neighbours: int = 16,
    power: float = 2.0,
    closed: bool = False,
    method: str = "linear",
    tree: cKDTree | None = None,
) -> VertexTCoords:
    """Inverse-distance interpolation of voxel U, V onto vertices within ``cutoff_mm``.

    Parameters
    ----------
    vertices_lps
        ``(M, 3)`` mesh vertices.
    voxel_lps, voxel_u, voxel_v
        Surface voxel centres and their U, V (voxels with non-finite values are ignored).
    cutoff_mm
        Only voxels closer than this contribute.
    neighbours
        At most this many nearest voxels contribute.
    power
        Inverse-distance exponent.
    closed
        V is periodic (a closed loop): average it as an angle too.
    method
        ``"idw"``: the inverse-distance weighted (circular) mean, as in the paper.
        ``"linear"``: an inverse-distance weighted least-squares fit of an affine function,
        evaluated at the vertex. It removes the first-order bias of the plain mean where the
        voxels lie unevenly round a vertex, which keeps thin triangles from folding; it is
        clipped to the range of the neighbours' values, and falls back to ``"idw"`` where fewer
        than 6 voxels are in reach.
    tree
        A ``cKDTree`` of the voxels whose U and V are finite, when already built (a caller builds
        it beside :func:`voxel_tcoords`); it is used only if it holds exactly those voxels.

    Returns
    -------
    VertexTCoords
    """
    if cutoff_mm <= 0:
        msg = f"cutoff_mm must be positive, got {cutoff_mm}"
        raise ValueError(msg)
    if method not in ("linear", "idw"):
        msg = f"unknown interpolation method {method!r} (use 'linear' or 'idw')"
        raise ValueError(msg)
    good = np.isfinite(voxel_u) & np.isfinite(voxel_v)
    voxel_lps, voxel_u, voxel_v = voxel_lps[good], voxel_u[good], voxel_v[good]
    if voxel_lps.shape[0] == 0:
        msg = "no surface voxel has texture coordinates"
        raise ValueError(msg)
    if tree is None or tree.n != len(voxel_lps) or not np.array_equal(tree.data, voxel_lps):
        tree = cKDTree(voxel_lps)
    k = min(neighbours, len(voxel_lps))
    vertices_lps = np.asarray(vertices_lps, dtype=float).reshape(-1, 3)
    starts = range(0, len(vertices_lps), INTERPOLATION_BLOCK_VERTICES)

    def block(start: int) -> tuple[np.ndarray, np.ndarray, int]:  # (every vertex on its own: any split)
        rows = vertices_lps[start : start + INTERPOLATION_BLOCK_VERTICES]
        return _interpolate_block(rows, tree, voxel_lps, voxel_u, voxel_v, k, cutoff_mm, power, closed, method)

    with Threads(worker_threads()) as threads:
        parts = threads.map(lambda n: block(starts[n]), len(starts))
    if not parts:
        return VertexTCoords(np.zeros(0), np.zeros(0), 0)
    u, v, empty = (list(column) for column in zip(*parts))
    return VertexTCoords(np.concatenate(u), np.concatenate(v), int(sum(empty)))


INTERPOLATION_BLOCK_VERTICES = 32_768  # vertices interpolated at a time by a thread (temporaries of 16 neighbours)


def _interpolate_block(vertices_lps, tree, voxel_lps, voxel_u, voxel_v, k, cutoff_mm, power, closed, method):
    """:func:`interpolate_to_vertices` for some of the vertices: their U, V and how many had no voxel in reach."""
    distance, index = tree.query(vertices_lps, k=k, distance_upper_bound=cutoff_mm, workers=1)
    distance = distance.reshape(len(vertices_lps), k)
    index = index.reshape(len(vertices_lps), k)
    hit = np.isfinite(distance)
    empty = ~hit.any(axis=1)
    if np.any(empty):
        _, nearest = tree.query(vertices_lps[empty], k=1, workers=1)
        distance[empty, 0] = 0.0
        index[empty, 0] = nearest
        hit[empty, 0] = True
    index = np.where(hit, index, 0)
    weights = np.where(hit, 1.0 / np.maximum(distance, 1e-6) ** power, 0.0)
    u = _circular_mean(voxel_u[index], weights, 2.0)
    v = (
        _circular_mean(voxel_v[index], weights, 1.0)
        if closed
        else np.sum(weights * voxel_v[index], axis=1) / np.sum(weights, axis=1)
    )
    if method == "linear":
        offsets = voxel_lps[index] - vertices_lps[:, None, :]
        fit = hit.sum(axis=1) >= 6
        u, v = _local_linear(
            [voxel_u[index], voxel_v[index]], [u, v], offsets, weights, fit, periods=[2.0, 1.0 if closed else None]
        )
    if not closed:
        v = np.clip(v, 0.0, 1.0)
    return u, v, int(np.count_nonzero(empty))


def _local_linear(
    values: list[np.ndarray],
    centres: list[np.ndarray],
    offsets: np.ndarray,
    weights: np.ndarray,
    fit: np.ndarray,
    *,
    periods: list[float | None],
) -> list[np.ndarray]:
    """Weighted least-squares affine fits ``value ~ a + g . offset`` evaluated at the vertex (``a``),
    one for each of ``values`` (U and V: the same neighbours and weights, so one normal matrix).

    Periodic values are unwrapped about ``centre`` (their circular mean) first. A small ridge on
    ``g`` keeps the fit well-posed where the voxels are nearly coplanar.
    """
    weights, offsets = weights[fit], offsets[fit]  # (only the vertices fitted)
    fitted = [
        value[fit] if period is None else centre[fit, None] + wrap(value[fit] - centre[fit, None], period)
        for value, centre, period in zip(values, centres, periods)
    ]
    design = np.concatenate([np.ones((*offsets.shape[:2], 1)), offsets], axis=2)
    weighted = np.swapaxes(design * weights[..., None], 1, 2)  # (m, 4, k)
    normal = weighted @ design
    ridge = 1e-2 * weights.sum(axis=1)  # mm^2 x total weight
    normal[:, 1:, 1:] += ridge[:, None, None] * np.eye(3)[None]
    rhs = weighted @ np.stack(fitted, axis=2)  # (m, 4, len(values))
    solved = np.linalg.solve(normal, rhs)[:, 0, :]
    results = []
    for j, (value, centre, period) in enumerate(zip(fitted, centres, periods)):
        lower = np.where(weights > 0, value, np.inf).min(axis=1)
        upper = np.where(weights > 0, value, -np.inf).max(axis=1)
        result = centre.copy()
        result[fit] = np.clip(solved[:, j], lower, upper)
        results.append(result if period is None else np.mod(result, period))
    return results


def mirrored_u(u: np.ndarray) -> np.ndarray:
    """U1 of eq. 11: U mirrored from [0, 2) into [0, 1, 0]."""
    u = np.asarray(u, dtype=float)
    return np.where(u < 1.0, u, 2.0 - u)


def rotated_u(u: np.ndarray) -> np.ndarray:
    """U2 of eq. 12: U rotated by half a turn of the mirrored range (90 degrees of texture)."""
    u = np.asarray(u, dtype=float)
    return np.where(u <= 0.5, u + 0.5, np.where(u < 1.5, 1.5 - u, u - 1.5))


def attach_tcoords(polydata, u: np.ndarray, v: np.ndarray) -> None:
    """Store U, V as the active TCoords ``TextureCoordinates`` and add the ``U1``, ``U2`` point arrays.

    Parameters
    ----------
    polydata
        ``vtkPolyData`` whose points the values belong to (modified in place).
    u, v
        Per-point U in [0, 2) and V in [0, 1].
    """
    data = polydata.GetPointData()
    tcoords = numpy_support.numpy_to_vtk(np.ascontiguousarray(np.stack([u, v], axis=1), dtype=np.float32), deep=True)
    tcoords.SetName("TextureCoordinates")
    data.SetTCoords(tcoords)
    for name, values in (("U1", mirrored_u(u)), ("U2", rotated_u(u))):
        array = numpy_support.numpy_to_vtk(np.ascontiguousarray(values, dtype=np.float32), deep=True)
        array.SetName(name)
        data.AddArray(array)


def tangent_frames(
    points: np.ndarray, triangles: np.ndarray, normals: np.ndarray, u: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex unit tangents along increasing U and bitangents along increasing V (normal mapping).

    Each triangle's ``dP/dU`` and ``dP/dV`` come from its (seam-unwrapped) U, V; they are summed at
    the vertices, projected onto the plane normal to the vertex normal and normalised.

    Returns
    -------
    tangents, bitangents
        ``(N, 3)`` unit arrays. A vertex with no usable triangle (all its chart triangles
        degenerate) gets a unit tangent perpendicular to its normal and the bitangent
        ``normal x tangent``, so engines never see a zero-length frame.
    """
    tu = u[triangles]
    tu = tu[:, :1] + wrap(tu - tu[:, :1], 2.0)
    tv = v[triangles]
    p0, p1, p2 = (points[triangles[:, k]] for k in range(3))
    e1, e2 = p1 - p0, p2 - p0
    du1, du2 = tu[:, 1] - tu[:, 0], tu[:, 2] - tu[:, 0]
    dv1, dv2 = tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]
    determinant = du1 * dv2 - du2 * dv1
    usable = np.abs(determinant) > 1e-12
    inverse = np.where(usable, 1.0 / np.where(usable, determinant, 1.0), 0.0)[:, None]
    along_u = (e1 * dv2[:, None] - e2 * dv1[:, None]) * inverse
    along_v = (e2 * du1[:, None] - e1 * du2[:, None]) * inverse
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)[:, None]
    corners = triangles.T.reshape(-1)  # corner 0 of every triangle, then corner 1, then corner 2

    def accumulate(per_triangle: np.ndarray) -> np.ndarray:
        # weight each triangle by its area, with its derivative normalised, so tiny or steep ones do not dominate
        length = np.linalg.norm(per_triangle, axis=1, keepdims=True)
        unit = np.where(length > 0, per_triangle / np.maximum(length, 1e-300), 0.0) * area
        # the corners' sums by one bincount a component, in np.add.at's order (corner 0 of every
        # triangle, then corner 1, then 2): the same sums, several times faster
        total = np.empty_like(points)
        for j in range(3):
            total[:, j] = np.bincount(corners, weights=np.tile(unit[:, j], 3), minlength=len(points))
        total -= np.sum(total * normals, axis=1, keepdims=True) * normals
        norm = np.linalg.norm(total, axis=1, keepdims=True)
        return np.where(norm > 0, total / np.maximum(norm, 1e-300), 0.0)

    tangents, bitangents = accumulate(along_u), accumulate(along_v)
    lost = np.linalg.norm(tangents, axis=1) < 0.5
    if lost.any():
        axis = np.eye(3)[np.argmin(np.abs(normals[lost]), axis=1)]  # the axis least along the normal
        fallback = np.cross(normals[lost], axis)
        tangents[lost] = fallback / np.linalg.norm(fallback, axis=1, keepdims=True)
    lost = np.linalg.norm(bitangents, axis=1) < 0.5
    if lost.any():
        fallback = np.cross(normals[lost], tangents[lost])
        bitangents[lost] = fallback / np.maximum(np.linalg.norm(fallback, axis=1, keepdims=True), 1e-300)
    return tangents, bitangents


def attach_tangents(polydata) -> None:
    """Add ``Tangents`` (along increasing U, also the active tangents) and ``Bitangents`` (along V)."""
    data = polydata.GetPointData()
    points = numpy_support.vtk_to_numpy(polydata.GetPoints().GetData()).astype(float)
    polys = numpy_support.vtk_to_numpy(polydata.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    normals = numpy_support.vtk_to_numpy(data.GetNormals()).astype(float)
    uv = numpy_support.vtk_to_numpy(data.GetTCoords()).astype(float)
    tangents, bitangents = tangent_frames(points, polys, normals, uv[:, 0], uv[:, 1])
    for name, values in (("Tangents", tangents), ("Bitangents", bitangents)):
        array = numpy_support.numpy_to_vtk(np.ascontiguousarray(values, dtype=np.float32), deep=True)
        array.SetName(name)
        if name == "Tangents":
            data.SetTangents(array)
        else:
            data.AddArray(array)
