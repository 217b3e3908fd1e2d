"""Map repair: remove the folds and tears left in the paper's (U, V) map, keeping it everywhere else.

The Laplace/Eulerian map of section 2.4-2.5 is continuous almost everywhere, but on real colons a
few places remain where it folds or jumps: watershed lines where the streamlines of neighbouring
wall voxels part for different stretches of the centreline, the caecal pole and the appendix. A
*defective region* is every vertex of a folded or degenerate chart triangle, of a torn edge
(:mod:`ColonTextureLib.evaluation.quality`'s definitions) or of a *steep* edge (texture jump per
millimetre ``|dV| L / |e|`` or ``|dU| pi r / |e|`` above ``detect_limit``), grown by ``rings``. Inside
a region, U and V are re-solved as a convex-combination (discrete harmonic, Floater's mean-value
weights) map with the surrounding vertices as Dirichlet boundary: V directly; U unwrapped about
the region's circular mean where its boundary does not wind round the colon, else as the angle of
``(cos pi U, sin pi U)`` solved component-wise. Defects left after a solve grow their region by
``grow_per_round`` more rings and are solved again, at most ``max_rounds`` times. Each connected
region's solve is kept only where it leaves fewer folded, degenerate and torn elements (then fewer
steep edges) round it than before, so the repair never makes the map worse anywhere (a region
round a cap's pole, where U is undefined, would otherwise fold more).
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

from ..arrays import wrap
from ..evaluation import quality

__all__ = ["defects", "edge_jumps", "mean_value_weights", "repair_map"]


def edge_jumps(points, edges, u, v, radius_mm, *, length_mm: float, closed: bool = False):
    """Texture jump per millimetre of edge along V (``|dV| L / |e|``) and around U (``|dU| pi r / |e|``).

    An isometric map gives values near 1; ``radius_mm`` is each vertex's local in-plane radius.
    """
    a, b = edges[:, 0], edges[:, 1]
    length = np.maximum(np.linalg.norm(points[a] - points[b], axis=1), 1e-9)
    dv = wrap(v[a] - v[b], 1.0) if closed else v[a] - v[b]
    along = np.abs(dv) * length_mm / length
    around = np.abs(wrap(u[a] - u[b], 2.0)) * np.pi * 0.5 * (radius_mm[a] + radius_mm[b]) / length
    return along, around


def defects(points, triangles, edges, u, v, centreline, *, jump_limit: float) -> dict:
    """Folded and degenerate chart triangles, torn and steep edges, and the vertices they touch."""
    closed = bool(centreline.closed)
    radius, distance = quality.local_radius(points, v, centreline)
    chart = quality.chart_coordinates(
        triangles, u, v, radius_mm=float(np.mean(distance)), length_mm=centreline.length, closed=closed
    )
    folded, degenerate, _ = quality.folded_triangles(chart)
    torn = quality.tear_edges(points, edges, u, v, radius, length_mm=centreline.length, closed=closed)
    along, around = edge_jumps(points, edges, u, v, radius, length_mm=centreline.length, closed=closed)
    steep = (along > jump_limit) | (around > jump_limit)
    broken_triangles, broken_edges = folded | degenerate, torn
    bad = _touched(len(points), triangles, edges, broken_triangles, broken_edges | steep)
    counts = {
        "folded": int(folded.sum()),
        "degenerate": int(degenerate.sum()),
        "torn": int(torn.sum()),
        "steep": int(steep.sum()),
        "vertices": int(bad.sum()),
    }
    return {
        "vertices": bad,
        "broken_triangles": broken_triangles,
        "broken_edges": broken_edges,
        "steep": steep,
        "along": along,
        "around": around,
        "radius": radius,
        "counts": counts,
    }


def _touched(count: int, triangles, edges, bad_triangles, bad_edges) -> np.ndarray:
    """Vertices of the given triangles and edges."""
    touched = np.zeros(count, dtype=bool)
    touched[triangles[bad_triangles].reshape(-1)] = True
    touched[edges[bad_edges].reshape(-1)] = True
    return touched


def mean_value_weights(points: np.ndarray, triangles: np.ndarray) -> sparse.csr_matrix:
    """Floater's mean-value weights ``W[i, j] = (tan(a/2) + tan(b/2)) / |x_i - x_j|`` (positive; zero diagonal)."""
    rows, cols, values = [], [], []
    corner = points[triangles]
    for k in range(3):
        i, j, m = k, (k + 1) % 3, (k + 2) % 3
        to_j, to_m = corner[:, j] - corner[:, i], corner[:, m] - corner[:, i]
        length_j, length_m = np.linalg.norm(to_j, axis=1), np.linalg.norm(to_m, axis=1)
        cosine = np.clip(np.sum(to_j * to_m, axis=1) / np.maximum(length_j * length_m, 1e-12), -1.0, 1.0)
        half = np.tan(0.5 * np.arccos(cosine))  # the angle at vertex i serves both of its edges
        rows += [triangles[:, i], triangles[:, i]]
        cols += [triangles[:, j], triangles[:, m]]
        values += [half / np.maximum(length_j, 1e-9), half / np.maximum(length_m, 1e-9)]
    n = len(points)
    return sparse.coo_matrix(
        (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsr()


def _grow(mask: np.ndarray, adjacency: sparse.csr_matrix, rings: int) -> np.ndarray:
    for _ in range(rings):
        mask = mask | (adjacency @ mask.astype(np.float64) > 0)
    return mask


def _harmonic(free: np.ndarray, weights: sparse.csr_matrix, values: np.ndarray) -> np.ndarray:
    """Each free vertex the weighted mean of its neighbours, the others fixed (``values`` is ``(N, k)``)."""
    index = np.flatnonzero(free)
    rows = weights[index]
    degree = np.asarray(rows.sum(axis=1)).reshape(-1)
    system = (sparse.diags(degree) - rows[:, index]).tocsc()
    out = values.copy()
    out[index] = np.asarray(spsolve(system, rows[:, ~free] @ values[~free])).reshape(len(index), -1)
    return out


def _solve_u(region, weights, adjacency, u):
    """U over a region: unwrapped about its boundary's circular mean where the boundary does not wind."""
    angle = _harmonic(region, weights, np.stack([np.cos(np.pi * u), np.sin(np.pi * u)], axis=1))
    solved = np.mod(np.arctan2(angle[:, 1], angle[:, 0]) / np.pi, 2.0)
    index = np.flatnonzero(region)
    count, label = connected_components(adjacency[index][:, index], directed=False)
    rim = np.flatnonzero((adjacency @ region.astype(float) > 0) & ~region)
    link = adjacency[rim][:, index].tocoo()
    rim_part = np.full(rim.size, -1)
    rim_part[link.row] = label[link.col]
    lifted, unwound = u.copy(), np.zeros(count, dtype=bool)
    for k in range(count):
        members = rim[rim_part == k]
        if members.size == 0:
            continue
        mean = np.arctan2(np.sin(np.pi * u[members]).mean(), np.cos(np.pi * u[members]).mean()) / np.pi
        offset = wrap(u[members] - mean, 2.0)
        if np.abs(offset).max() < 0.8:  # the rim stays within a sector: no winding
            unwound[k] = True
            lifted[members] = mean + offset
    if unwound.any():
        free = region.copy()
        free[index[~unwound[label]]] = False
        solved[free] = np.mod(_harmonic(free, weights, lifted[:, None])[free, 0], 2.0)
    return solved


def _better_parts(region, adjacency, triangles, edges, current: dict, trial: dict) -> np.ndarray:
    """Vertices of the region's connected parts whose trial solve leaves fewer defects round them."""
    index = np.flatnonzero(region)
    count, label = connected_components(adjacency[index][:, index], directed=False)
    part = np.full(region.size, -1)
    part[index] = label
    triangle_part = part[triangles].max(axis=1)  # the vertices of one triangle or edge lie in one part at most
    edge_part = part[edges].max(axis=1)

    def score(state: dict) -> np.ndarray:
        broken = np.bincount(triangle_part[state["broken_triangles"] & (triangle_part >= 0)], minlength=count)
        broken += np.bincount(edge_part[state["broken_edges"] & (edge_part >= 0)], minlength=count)
        steep = np.bincount(edge_part[state["steep"] & (edge_part >= 0)], minlength=count)
        return broken * (len(edges) + 1) + steep  # lexicographic: folds and tears first, then steep edges

    kept = score(trial) < score(current)
    return region & (part >= 0) & kept[np.maximum(part, 0)]


def repair_map(
    points: np.ndarray,
    triangles: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    centreline,
    *,
    jump_limit: float = 3.0,
    detect_limit: float | None = None,
    rings: int = 2,
    grow_per_round: int = 1,
    max_rounds: int = 8,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Re-solve U, V over the defective regions of a mesh.

    Parameters
    ----------
    points, triangles
        The mesh (LPS mm).
    u, v
        The paper's per-vertex U in [0, 2) and V in [0, 1].
    centreline
        The :class:`~ColonTextureLib.stages.centreline.Centreline` (length, local radius, ``closed``).
    jump_limit
        Largest texture jump per mm of edge counted as continuous.
    detect_limit
        Edges steeper than this seed a region (default ``0.8 * jump_limit``: the solved region's
        rim keeps a margin).
    rings, grow_per_round, max_rounds
        Region growth before the first solve and after each, and the number of solves.

    Returns
    -------
    u, v, stats
        The repaired map and a dict: defect counts ``before`` and ``after``, ``changed_vertices``,
        ``regions``, how far the changed vertices moved (``dv_mm``: ``|dV| L``, ``du_mm``:
        ``|dU| pi r``; median, p95, max) and the largest jumps per mm before and after.

    """
    closed = bool(centreline.closed)
    detect_limit = 0.8 * jump_limit if detect_limit is None else detect_limit
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    edges = quality.mesh_edges(triangles)
    n = len(points)
    adjacency = sparse.coo_matrix(
        (np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])), shape=(n, n)
    ).tocsr()
    weights = mean_value_weights(points, triangles)
    first = defects(points, triangles, edges, u, v, centreline, jump_limit=jump_limit)
    current = first
    new_u, new_v = u, v
    steeper = np.maximum(first["along"], first["around"]) > detect_limit
    seeds = _touched(n, triangles, edges, first["broken_triangles"], first["broken_edges"] | steeper)
    region = _grow(seeds, adjacency, rings)
    history = []
    for round_index in range(max_rounds):
        if not region.any():
            break
        solved_u = _solve_u(region, weights, adjacency, new_u)
        if closed:
            turn = _harmonic(region, weights, np.stack([np.cos(2 * np.pi * new_v), np.sin(2 * np.pi * new_v)], axis=1))
            solved_v = np.mod(np.arctan2(turn[:, 1], turn[:, 0]) / (2 * np.pi), 1.0)
        else:
            solved_v = np.clip(_harmonic(region, weights, new_v[:, None])[:, 0], 0.0, 1.0)
        trial = defects(points, triangles, edges, solved_u, solved_v, centreline, jump_limit=jump_limit)
        # each region on its own: its solve is kept only where it leaves fewer defects round it (a
        # region round a cap's pole, where U is undefined, can fold more than the paper's map did)
        better = _better_parts(region, adjacency, triangles, edges, current, trial)
        new_u = np.where(better, solved_u, new_u)
        new_v = np.where(better, solved_v, new_v)
        current = defects(points, triangles, edges, new_u, new_v, centreline, jump_limit=jump_limit)
        history.append({"region_vertices": int(region.sum()), "kept_vertices": int(better.sum()), **current["counts"]})
        if not current["vertices"].any():
            break
        region = _grow(current["vertices"], adjacency, rings + grow_per_round * (round_index + 1))
    final = current  # the defects of the map kept
    dv = np.abs(wrap(new_v - v, 1.0) if closed else new_v - v) * centreline.length
    du = np.abs(wrap(new_u - u, 2.0)) * np.pi * final["radius"]
    changed = (dv > 1e-6) | (du > 1e-6)
    stats = {
        "applied": True,
        "jump_limit": jump_limit,
        "before": first["counts"],
        "after": final["counts"],
        "rounds": history,
        "changed_vertices": int(changed.sum()),
        "regions": int(connected_components(adjacency[changed][:, changed], directed=False)[0]) if changed.any() else 0,
        "dv_mm": quality.summary(dv[changed]) if changed.any() else None,
        "du_mm": quality.summary(du[changed]) if changed.any() else None,
        "max_jump_per_mm_before": {"along": float(first["along"].max()), "around": float(first["around"].max())},
        "max_jump_per_mm_after": {"along": float(final["along"].max()), "around": float(final["around"].max())},
    }
    return new_u, new_v, stats
