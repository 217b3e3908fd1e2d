"""The surface of a cut lumen from the surface of the lumen before the cut (paper section 2.2).

A topology cut changes a few hundred voxels of a lumen whose surface is already meshed. Marching
cubes is local, and the smoothing reaches a few millimetres, so the new surface differs from the
old one only round the cut. :func:`patch_surface` meshes a box round each cut again (the same
contour, smoothing and decimation, on the cut lumen inside the box and a margin round it), keeps
the old surface outside the box and the new one inside it, and sews the two together along the
box: each hole the box leaves in the old surface is joined to the new surface's boundary loop
beside it by one strip of triangles. The result is taken only where it is one closed, consistently
oriented 2-manifold with no degenerate or folded triangle; where it is not (a box the surface
crosses in loops that do not pair, a cut too large to patch), the caller meshes the cut lumen
whole.
"""

from __future__ import annotations

import numpy as np
import vtk
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from vtk.util import numpy_support

from ..arrays import polydata_points, polydata_triangles, triangle_cells
from ..geometry import ImageGeometry
from .surface import mesh_defects, mesh_lumen

__all__ = ["patch_surface"]

PATCH_MARGIN_MM = 5.0  # the surface is replaced this far round the changed voxels (the smoothing's reach)
PATCH_CONTEXT_MM = 5.0  # and meshed with this much more lumen round it, whose surface is dropped
PATCH_MAX_SHARE = 0.15  # boxes over this share of the grid's voxels: the whole lumen is meshed again
SEAM_GAP_EDGES = 5.0  # a hole and the loop sewn to it lie within this many edge lengths (median) of each other
SEAM_MIN_COSINE = 0.2  # a seam triangle turned further than this from its neighbours' normals is a fold


def patch_surface(
    surface: vtk.vtkPolyData, before: np.ndarray, after: np.ndarray, geometry: ImageGeometry, **mesh_options
) -> tuple[vtk.vtkPolyData | None, dict]:
    """The surface of ``after`` made from ``surface``, the surface of ``before``, where they differ little.

    Parameters
    ----------
    surface
        :func:`~ColonTextureLib.stages.surface.mesh_lumen` of ``before`` (LPS mm, normals into the lumen).
    before, after
        ``[z, y, x]`` masks on ``geometry``: the lumen meshed, and the same lumen cut.
    geometry
        Grid of both masks.
    **mesh_options
        What ``surface`` was meshed with (:func:`~ColonTextureLib.stages.surface.mesh_lumen`'s
        keywords), for the boxes meshed again.

    Returns
    -------
    (vtk.vtkPolyData or None, dict)
        The patched surface (point ``Normals`` into the lumen), or None where it could not be made
        one closed 2-manifold (mesh ``after`` whole then); and what was done: ``boxes``,
        ``replaced_triangles``, and ``defects`` (:func:`~ColonTextureLib.stages.surface.mesh_defects`,
        all 0) or, where None, ``refused`` (why).
    """
    changed = np.argwhere(np.not_equal(before, after))
    if not len(changed):
        return surface, {"boxes": 0, "replaced_triangles": 0}
    boxes = _boxes(changed, geometry, before.shape)
    if sum(int(np.prod(hi - lo)) for lo, hi in boxes) > PATCH_MAX_SHARE * before.size:
        return None, {"boxes": len(boxes), "refused": "cut too large"}
    mesh = (
        polydata_points(surface),
        polydata_triangles(surface),
        numpy_support.vtk_to_numpy(surface.GetPointData().GetNormals()).astype(float),
    )
    replaced = 0
    upper = np.asarray(before.shape)
    for lo, hi in boxes:
        for grow in PATCH_GROW_VOXELS:  # (a box whose face runs along the surface: a larger one)
            sewn = _sewn_box(
                mesh, after, geometry, np.maximum(lo - grow, 0), np.minimum(hi + grow, upper), mesh_options
            )
            if sewn is not None:
                break
        else:
            return None, {"boxes": len(boxes), "refused": "the seam folds or its loops do not pair"}
        mesh, count = sewn
        replaced += count
    result, defects = _polydata(*mesh[:2])
    info = {"boxes": len(boxes), "replaced_triangles": replaced}
    if any(defects.values()):
        return None, {**info, "refused": "defects: " + ", ".join(f"{k} {v}" for k, v in defects.items() if v)}
    return result, {**info, "defects": defects}


PATCH_GROW_VOXELS = (0, 2, 4, 7)  # a box tried again this much larger where its seam cannot be sewn


def _sewn_box(mesh, after, geometry, lo, hi, mesh_options):
    """``mesh`` (points, triangles, normals) with its triangles in the box replaced by the cut lumen's
    surface there, sewn along the box; and how many triangles were replaced. None where it cannot be sewn."""
    points, triangles, normals = mesh
    inner = _inside(geometry.lps_to_zyx(points), lo, hi)[triangles].any(axis=1)
    patch = _patch(after, geometry, lo, hi, mesh_options)
    if patch is None or not inner.any():
        return None
    patch_points, patch_triangles, patch_normals = patch
    n = len(points) + len(patch_points)
    points, normals = np.concatenate([points, patch_points]), np.concatenate([normals, patch_normals])
    kept, rim = triangles[~inner], patch_triangles + len(mesh[0])
    holes, rims = _holes(kept, triangles[inner], n), _loops(rim, n)
    if not holes or rims is None or len(holes) != len(rims):
        return None
    pairs = _paired(holes, rims, points)
    if pairs is None:
        return None
    seam = [_zipper(hole, rims[k][::-1], points, normals) for hole, k in zip(holes, pairs)]
    if any(strip is None for strip in seam):
        return None
    joined = np.concatenate([kept, rim, *seam])
    used, compact = np.unique(joined, return_inverse=True)
    return (points[used], compact.reshape(joined.shape).astype(np.int64), normals[used]), int(inner.sum())


def _boxes(changed: np.ndarray, geometry: ImageGeometry, shape) -> list[tuple[np.ndarray, np.ndarray]]:
    """Voxel boxes ``[lo, hi)`` round the clusters of changed voxels, grown by :data:`PATCH_MARGIN_MM`
    and merged where they overlap."""
    margin = np.ceil(PATCH_MARGIN_MM / np.asarray(geometry.spacing_zyx)).astype(int) + 1
    cells = changed // margin
    keys, cluster_of = np.unique(cells, axis=0, return_inverse=True)
    cluster_of = cluster_of.reshape(-1)
    tree = cKDTree(keys)
    pairs = tree.query_pairs(1.0, p=np.inf, output_type="ndarray")
    graph = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(keys),) * 2)
    _, label = connected_components(graph, directed=False)
    label = label[cluster_of]
    boxes = []
    for k in range(label.max() + 1):
        members = changed[label == k]
        boxes.append((members.min(axis=0) - margin, members.max(axis=0) + 1 + margin))
    merged = True
    while merged:  # (boxes grown into each other: one box)
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                (a_lo, a_hi), (b_lo, b_hi) = boxes[i], boxes[j]
                if np.all(a_lo < b_hi) and np.all(b_lo < a_hi):
                    boxes[i] = (np.minimum(a_lo, b_lo), np.maximum(a_hi, b_hi))
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    upper = np.asarray(shape)
    return [(np.maximum(lo, 0), np.minimum(hi, upper)) for lo, hi in boxes]


def _inside(zyx: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Points (voxel index coordinates) within the box's voxels ``[lo, hi)`` (their cells' faces)."""
    return np.all((zyx > lo - 0.5) & (zyx < hi - 0.5), axis=1)


def _patch(after: np.ndarray, geometry: ImageGeometry, lo, hi, mesh_options):
    """The cut lumen's surface inside the box, meshed with :data:`PATCH_CONTEXT_MM` round it:
    ``(points, triangles, normals)``, the triangles whose corners are all inside the box; None where none are."""
    context = np.ceil(PATCH_CONTEXT_MM / np.asarray(geometry.spacing_zyx)).astype(int) + 1
    outer_lo = np.maximum(lo - context, 0)
    outer_lo -= outer_lo % 2  # (the coarse contour's 2 x 2 x 2 blocks fall where the whole grid's do)
    outer_hi = np.minimum(hi + context, after.shape)
    region = after[tuple(slice(a, b) for a, b in zip(outer_lo, outer_hi))]
    if not region.any():
        return None
    mesh = mesh_lumen(region, geometry.crop(outer_lo, outer_hi), largest_part=False, **mesh_options)
    points, triangles = polydata_points(mesh), polydata_triangles(mesh)
    inside = triangles[_inside(geometry.lps_to_zyx(points), lo, hi)[triangles].all(axis=1)]
    inside = inside[_reach_the_rim(inside, len(points))]
    if not len(inside):
        return None
    normals = numpy_support.vtk_to_numpy(mesh.GetPointData().GetNormals()).astype(float)
    return points, inside, normals


def _reach_the_rim(triangles: np.ndarray, n: int) -> np.ndarray:
    """The triangles of the parts that reach the box's rim (a boundary edge); a part closed inside the
    box is a cavity's shell or a piece cut off, which meshing the lumen whole leaves out too."""
    directed, boundary = _boundary_edges(triangles, n)
    graph = sparse.coo_matrix((np.ones(len(directed)), (directed[:, 0], directed[:, 1])), shape=(n, n))
    _, part = connected_components(graph, directed=False)
    open_parts = np.unique(part[directed[boundary, 0]])
    return np.isin(part[triangles[:, 0]], open_parts)


def _boundary_edges(triangles: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The directed edges of an oriented triangle set (three per triangle, in its order) and which of
    them are on its boundary (no triangle runs the edge the other way)."""
    directed = triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    return directed, ~np.isin(directed[:, 1] * n + directed[:, 0], directed[:, 0] * n + directed[:, 1])


SEAM_MIN_SHAPE = 1e-3  # twice a seam triangle's area over its longest edge squared: below this a sliver


def _holes(kept: np.ndarray, removed: np.ndarray, n: int) -> list[np.ndarray] | None:
    """:func:`_loops` of the kept triangles, looked for only among those that touch a removed one: an
    edge of the holes joins two corners of removed triangles, and both its triangles touch them."""
    corner = np.zeros(n, bool)
    corner[removed.ravel()] = True
    near = kept[corner[kept].any(axis=1)]
    return _loops(near, n, ends=corner)


def _loops(triangles: np.ndarray, n: int, ends: np.ndarray | None = None) -> list[np.ndarray] | None:
    """The boundary loops of an oriented triangle set, each in the order of its triangles' edges;
    None where a boundary vertex has two boundary edges leaving it (the loops are not simple)."""
    directed, on_boundary = _boundary_edges(triangles, n)
    boundary = directed[on_boundary]
    if ends is not None:  # (only edges between two of these vertices)
        boundary = boundary[ends[boundary[:, 0]] & ends[boundary[:, 1]]]
    if not len(boundary):
        return []
    if len(np.unique(boundary[:, 0])) != len(boundary):
        return None
    following = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist()))
    loops = []
    while following:
        start, loop = next(iter(following)), []
        vertex = start
        while vertex in following:
            loop.append(vertex)
            vertex = following.pop(vertex)
        if vertex != start:
            return None
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def _paired(holes, rims, points) -> list[int] | None:
    """For each hole of the old surface, the patch rim beside it (one each), or None where the
    nearest rim is not one each, or lies further than :data:`SEAM_GAP_EDGES` edge lengths away."""
    rim_vertices = np.concatenate(rims)
    rim_of = np.repeat(np.arange(len(rims)), [len(r) for r in rims])
    tree = cKDTree(points[rim_vertices])
    edge = np.median(np.concatenate([np.linalg.norm(points[h] - points[np.roll(h, -1)], axis=1) for h in holes]))
    pairs = []
    for hole in holes:
        distance, nearest = tree.query(points[hole])
        chosen = np.bincount(rim_of[nearest], minlength=len(rims))
        k = int(np.argmax(chosen))
        if chosen[k] < 0.9 * len(hole) or np.median(distance) > SEAM_GAP_EDGES * edge:
            return None
        pairs.append(k)
    return pairs if len(set(pairs)) == len(pairs) else None


def _zipper(a: np.ndarray, b: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray | None:
    """One strip of triangles between loop ``a`` (a hole's edges, in its triangles' order) and loop
    ``b`` running beside it the same way, or None where every strip folds.

    The strip is the cheapest monotone path through the grid of rungs ``(a[i], b[j])`` (contour
    tiling, after Fuchs, Kedem and Uselton 1977): each step adds the triangle along ``a`` or along
    ``b``, costs its new rung's length, and a folded or sliver triangle (:func:`_folded`) costs more
    than any path without one. It starts at the rung from ``a[0]`` to each of the
    :data:`SEAM_STARTS` nearest rim vertices in turn."""
    nearest = np.argsort(np.linalg.norm(points[b] - points[a[0]], axis=1))[:SEAM_STARTS]
    for j0 in nearest:
        rolled = np.roll(b, -int(j0))
        steps = _cheapest_steps(a, rolled, points, normals)
        strip = _strip(a, rolled, steps)
        if not _folded(strip, points, normals).any():
            return strip
    return None


SEAM_STARTS = 3  # rim vertices nearest the hole's first vertex tried as the strip's first rung
SEAM_FOLD_COST = 1e6  # mm: a folded seam triangle costs more than any rung lengths summed


def _cheapest_steps(a: np.ndarray, b: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The steps (True: along ``a``) of the cheapest strip from rung ``(a[0], b[0])`` round to it again."""
    na, nb = len(a), len(b)
    i, j = np.meshgrid(np.arange(na + 1), np.arange(nb + 1), indexing="ij")
    ai, ai1, bj, bj1 = a[i % na], a[(i + 1) % na], b[j % nb], b[(j + 1) % nb]
    # stepping along a from (i, j) to (i + 1, j) adds (a[i+1], a[i], b[j]) and the rung a[i+1]-b[j]
    cost_a = np.linalg.norm(points[ai1] - points[bj], axis=-1)
    cost_a += SEAM_FOLD_COST * _folded(np.stack([ai1, ai, bj], -1).reshape(-1, 3), points, normals).reshape(i.shape)
    cost_b = np.linalg.norm(points[bj1] - points[ai], axis=-1)
    cost_b += SEAM_FOLD_COST * _folded(np.stack([bj, bj1, ai], -1).reshape(-1, 3), points, normals).reshape(i.shape)
    total = np.full((na + 1, nb + 1), np.inf)
    came_along_a = np.zeros((na + 1, nb + 1), bool)
    for row in range(na + 1):
        # a row's cell is reached from the row below (a step along a) or from its left neighbour
        # (along b): a min-plus prefix scan, the minimum of (arrival from below - b's costs so far)
        arrive = total[row - 1] + cost_a[row - 1] if row else np.r_[0.0, np.full(nb, np.inf)]
        so_far = np.concatenate([[0.0], np.cumsum(cost_b[row, :-1])])
        best = np.minimum.accumulate(arrive - so_far)
        total[row] = so_far + best
        came_along_a[row] = arrive - so_far <= best
    steps, row, col = [], na, nb
    while row or col:
        step_a = bool(came_along_a[row, col])
        steps.append(step_a)
        row, col = (row - 1, col) if step_a else (row, col - 1)
    return np.asarray(steps[::-1])


def _strip(a: np.ndarray, b: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """The strip's triangles from its steps (True: along ``a``; False: along ``b``)."""
    i = np.concatenate([[0], np.cumsum(steps)[:-1]])
    j = np.arange(len(steps)) - i
    ai, ai1 = a[i % len(a)], a[(i + 1) % len(a)]
    bj, bj1 = b[j % len(b)], b[(j + 1) % len(b)]
    along_a = np.stack([ai1, ai, bj], axis=1)  # (the hole's edge met the other way round)
    along_b = np.stack([bj, bj1, ai], axis=1)
    return np.where(steps[:, None], along_a, along_b).astype(np.int64)


def _folded(seam: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Seam triangles that face away from their corners' normals (further than :data:`SEAM_MIN_COSINE`)
    or are slivers (:data:`SEAM_MIN_SHAPE`)."""
    first, second, third = (points[seam[:, k]] for k in range(3))
    cross = np.cross(second - first, third - first)
    area2 = np.linalg.norm(cross, axis=1)
    edges = ((first, second), (second, third), (third, first))
    longest2 = np.max([np.sum((q - p) ** 2, axis=1) for p, q in edges], axis=0)
    corner = normals[seam].sum(axis=1)
    corner /= np.maximum(np.linalg.norm(corner, axis=1), 1e-12)[:, None]
    facing = np.einsum("ij,ij->i", cross, corner) / np.maximum(area2, 1e-300)
    return (area2 <= SEAM_MIN_SHAPE * longest2) | (facing <= SEAM_MIN_COSINE)


def _polydata(points: np.ndarray, triangles: np.ndarray):
    """The joined surface with point normals from its triangles' order (into the lumen, as the old
    surface's: each the sum of its triangles' unit normals, as VTK's), and its
    :func:`~ColonTextureLib.stages.surface.mesh_defects`."""
    polydata = vtk.vtkPolyData()
    polydata.SetPoints(vtk.vtkPoints())
    polydata.GetPoints().SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(points), deep=True))
    polydata.SetPolys(triangle_cells(triangles))
    first, second, third = (points[triangles[:, k]] for k in range(3))
    facing = np.cross(second - first, third - first)
    facing /= np.maximum(np.linalg.norm(facing, axis=1), 1e-300)[:, None]
    summed = np.zeros_like(points)
    for k in range(3):
        np.add.at(summed, triangles[:, k], facing)
    summed /= np.maximum(np.linalg.norm(summed, axis=1), 1e-300)[:, None]
    normals = numpy_support.numpy_to_vtk(summed.astype(np.float32), deep=True)
    normals.SetName("Normals")
    polydata.GetPointData().SetNormals(normals)
    return polydata, mesh_defects(polydata)
