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

What the harmonic fill cannot remove is a V slope the geometry forces: on the inside of a bend
tighter than the lumen a short stretch of wall faces a long stretch of centreline. Later passes
replace V there by the closest map whose slope is within ``slope_limit`` (:func:`limit_slope`)
and fill again. Last, a pole that fell inside a triangle (U winds round it: a fold no solve can
remove) is given a vertex of its own by moving single vertices within their fans.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.sparse.linalg import splu

from ..arrays import Threads, unique, worker_threads, wrap
from . import quality

__all__ = ["MeshGraph", "defects", "edge_jumps", "limit_slope", "mean_value_weights", "mesh_graph", "repair_map"]


@dataclass(frozen=True)
class MeshGraph:
    """What the repair reads of the mesh alone, whatever its map (:func:`mesh_graph`).

    Attributes
    ----------
    edges
        Unique undirected edges ``(E, 2)``.
    adjacency
        ``N x N`` vertex adjacency (CSR, 1 on each edge, both ways).
    weights
        :func:`mean_value_weights` of the mesh.
    edge_length_mm
        The edges' lengths.
    by_triangle, by_edge
        ``N x M`` incidence (CSR): row ``i`` holds the triangles, the edges, with vertex ``i``.
    """

    edges: np.ndarray
    adjacency: sparse.csr_matrix
    weights: sparse.csr_matrix
    edge_length_mm: np.ndarray
    by_triangle: sparse.csr_matrix
    by_edge: sparse.csr_matrix

    @property
    def vertex_count(self) -> int:
        return int(self.adjacency.shape[0])


def mesh_graph(points: np.ndarray, triangles: np.ndarray) -> MeshGraph:
    """The mesh's edges, adjacency, mean-value weights, edge lengths and incidence, for :func:`repair_map`.

    They depend on the mesh only, so the pipeline builds them as soon as the mesh is made, on the
    core the voxel stages leave idle, and hands them to the repair.

    Examples
    --------
    >>> import numpy as np
    >>> points = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> graph = mesh_graph(points, np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]]))
    >>> len(graph.edges), graph.vertex_count
    (6, 4)
    """
    points, triangles = np.asarray(points, dtype=float), np.asarray(triangles)
    edges = quality.mesh_edges(triangles)
    n = len(points)
    adjacency = sparse.coo_matrix(
        (np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])), shape=(n, n)
    ).tocsr()
    return MeshGraph(
        edges=edges,
        adjacency=adjacency,
        weights=mean_value_weights(points, triangles),
        edge_length_mm=np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1),
        by_triangle=_incidence(n, triangles),
        by_edge=_incidence(n, edges),
    )


def edge_jumps(points, edges, u, v, radius_mm, *, length_mm: float, closed: bool = False, edge_length_mm=None):
    """Texture jump per millimetre of edge along V (``|dV| L / |e|``) and around U (``|dU| pi r / |e|``).

    An isometric map gives values near 1; ``radius_mm`` is each vertex's local in-plane radius;
    ``edge_length_mm`` the edges' lengths, when known.
    """
    a, b = edges[:, 0], edges[:, 1]
    if edge_length_mm is None:
        edge_length_mm = np.linalg.norm(points[a] - points[b], axis=1)
    length = np.maximum(edge_length_mm, 1e-9)
    dv = wrap(v[a] - v[b], 1.0) if closed else v[a] - v[b]
    along = np.abs(dv) * length_mm / length
    around = np.abs(wrap(u[a] - u[b], 2.0)) * np.pi * 0.5 * (radius_mm[a] + radius_mm[b]) / length
    return along, around


def defects(points, triangles, edges, u, v, centreline, *, jump_limit: float, cache: dict | None = None) -> dict:
    """Folded and degenerate chart triangles, torn and steep edges, and the vertices they touch.

    ``cache`` (a dict kept by the caller across calls on one mesh) holds the edge lengths, the
    last call's local radii and its per-element measures, so that only the vertices whose (U, V)
    changed, and their triangles and edges, are measured again. The folds' chart is then scaled by
    the first call's mean radius: a triangle's fold (the sign of its chart area) and its degeneracy
    (its area against the mean area) do not depend on the scale.
    """
    closed = bool(centreline.closed)
    radius, distance, edge_length = _measures(points, edges, v, centreline, cache)
    scale = {"length_mm": centreline.length, "closed": closed}
    measured = None if cache is None else cache.get("elements")
    if measured is None:
        measured = {"radius_mm": float(np.mean(distance))}

        def areas():
            return quality.chart_signed_areas(triangles, u, v, radius_mm=measured["radius_mm"], **scale)

        with Threads(worker_threads()) as threads:  # the triangles' areas, the torn edges and the edges' jumps
            measured["area"], measured["torn"], (measured["along"], measured["around"]) = threads.call(
                areas,
                lambda: quality.tear_edges(points, edges, u, v, radius, edge_length_mm=edge_length, **scale),
                lambda: edge_jumps(points, edges, u, v, radius, edge_length_mm=edge_length, **scale),
            )
        if cache is not None and "incident" not in cache:
            cache["incident"] = _incidence(len(points), triangles), _incidence(len(points), edges)
    else:
        moved = np.flatnonzero((measured["u"] != u) | (measured["v"] != v))  # (NaN: always measured)
        # copies: the earlier calls' results stay as they were
        measured = {key: np.copy(value) for key, value in measured.items() if key not in ("u", "v")}
        by_triangle, by_edge = cache["incident"]
        near = unique(by_triangle[moved].indices)
        measured["area"][near] = quality.chart_signed_areas(
            triangles[near], u, v, radius_mm=float(measured["radius_mm"]), **scale
        )
        near = unique(by_edge[moved].indices)
        near_edges, near_length = edges[near], edge_length[near]
        measured["torn"][near] = quality.tear_edges(
            points, near_edges, u, v, radius, edge_length_mm=near_length, **scale
        )
        measured["along"][near], measured["around"][near] = edge_jumps(
            points, near_edges, u, v, radius, edge_length_mm=near_length, **scale
        )
    if cache is not None:
        cache["elements"] = {**measured, "u": np.array(u, dtype=float), "v": np.array(v, dtype=float)}
    folded, degenerate = quality.folded_by_area(measured["area"])[:2]
    torn, along, around = measured["torn"], measured["along"], measured["around"]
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


def _incidence(count: int, elements: np.ndarray) -> sparse.csr_matrix:
    """``count x len(elements)`` CSR: row ``i`` holds the elements (triangles or edges) with vertex ``i``."""
    width = elements.shape[1]
    columns = np.repeat(np.arange(len(elements)), width)
    entries = np.ones(columns.size, dtype=bool)
    return sparse.csr_matrix((entries, (elements.reshape(-1), columns)), shape=(count, len(elements)))


def _measures(points, edges, v, centreline, cache: dict | None):
    """Local radii (in-plane and 3D) of the vertices at their V, and the edge lengths; see :func:`defects`."""
    if cache is None:
        return (*quality.local_radius(points, v, centreline), None)
    if "edge_length" not in cache:
        cache["edge_length"] = np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1)
    if "v" in cache and cache["v"].shape == v.shape:
        changed = np.flatnonzero(cache["v"] != v)
        radius, distance = cache["radius"].copy(), cache["distance"].copy()
        if changed.size:
            radius[changed], distance[changed] = quality.local_radius(points[changed], v[changed], centreline)
    else:
        radius, distance = quality.local_radius(points, v, centreline)
    cache.update(v=np.array(v, dtype=float), radius=radius, distance=distance)
    return radius, distance, cache["edge_length"]


def limit_slope(
    points: np.ndarray, edges: np.ndarray, v: np.ndarray, *, slope_limit: float, length_mm: float
) -> np.ndarray:
    """The V closest to ``v`` (in the max norm) whose jump per mm of edge ``|dV| L / |e|`` is at most ``slope_limit``.

    It is the mean of the two envelopes ``min_y (v_y + c d(x, y))`` and ``max_y (v_y - c d(x, y))``
    (``c = slope_limit / L``, ``d`` the edge-length distance on the mesh), each ``c``-Lipschitz and
    computed by one multi-source Dijkstra pass. V is unchanged wherever no vertex within reach rises
    or falls faster than the limit; a stretch of wall that faces a longer stretch of centreline (the
    inner side of a bend tighter than the lumen) gets a V ramp spread over it instead of a jump.

    Parameters
    ----------
    points, edges
        The mesh's vertices (mm) and unique edges ``(E, 2)``.
    v
        Per-vertex V in [0, 1].
    slope_limit
        Largest ``|dV| L`` per mm of edge (1 is the slope of an isometric map).
    length_mm
        The centreline length L.

    Returns
    -------
    numpy.ndarray
        The limited V, within ``[v.min(), v.max()]``.

    Examples
    --------
    >>> import numpy as np
    >>> points = np.c_[np.arange(11.0), np.zeros(11), np.zeros(11)]  # a path of 1 mm edges
    >>> edges = np.c_[np.arange(10), np.arange(1, 11)]
    >>> v = np.where(points[:, 0] < 5.5, 0.0, 0.1)  # a 10 mm jump of V (L = 100 mm) across one edge
    >>> limit_slope(points, edges, v, slope_limit=2.0, length_mm=100.0).round(3)
    array([0.  , 0.  , 0.01, 0.02, 0.03, 0.04, 0.06, 0.07, 0.08, 0.09, 0.1 ])
    """
    n = len(v)
    step = (
        slope_limit / length_mm * np.maximum(np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1), 1e-12)
    )
    rows = np.r_[edges[:, 0], edges[:, 1], np.full(n, n)]
    cols = np.r_[edges[:, 1], edges[:, 0], np.arange(n)]
    # a source vertex n reaches every vertex at the cost of its value: its row (columns 0 .. n-1 in
    # order) is the one part of the graph that differs between the two envelopes
    graph = sparse.csr_matrix((np.r_[step, step, np.ones(n)], (rows, cols)), shape=(n + 1, n + 1))
    source = slice(int(graph.indptr[n]), int(graph.indptr[n + 1]))

    def lower_envelope(values: np.ndarray) -> np.ndarray:
        base = values.min() - 1.0  # (the costs shifted positive: Dijkstra reads a stored zero as no edge)
        graph.data[source] = values - base
        return dijkstra(graph, directed=True, indices=n)[:n] + base

    return 0.5 * (lower_envelope(v) - lower_envelope(-v))


def _touched(count: int, triangles, edges, bad_triangles, bad_edges) -> np.ndarray:
    """Vertices of the given triangles and edges."""
    touched = np.zeros(count, dtype=bool)  # (by index: a boolean row mask of the (M, 3) array is slower)
    touched[triangles[np.flatnonzero(bad_triangles)].reshape(-1)] = True
    touched[edges[np.flatnonzero(bad_edges)].reshape(-1)] = True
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
    """``mask`` and every vertex within ``rings`` edges of it, ring by ring from the last ring's new
    vertices only (the regions are a few thousand of the mesh's vertices: no product over all)."""
    mask = mask.copy()
    frontier = np.flatnonzero(mask)
    for _ in range(rings):
        if frontier.size == 0:
            break
        neighbours = adjacency[frontier].indices
        frontier = unique(neighbours[~mask[neighbours]])
        mask[frontier] = True
    return mask


class _Harmonic:
    """Each free vertex the weighted mean of its neighbours, the others fixed: the region's system
    factorised once, then solved for any values (``(N, k)``; U's angle and V share one factorisation).

    Only the free vertices and the fixed ones they read (``rim``) enter: :meth:`solve` takes the
    values at ``rim`` and gives those at ``index`` (no pass over the whole mesh a round).
    """

    def __init__(self, free: np.ndarray, weights: sparse.csr_matrix) -> None:
        self.free, self.index = free, np.flatnonzero(free)
        rows = weights[self.index]
        degree = np.asarray(rows.sum(axis=1)).reshape(-1)
        try:
            self.factor = splu((sparse.diags(degree) - rows[:, self.index]).tocsc())
        except RuntimeError:  # singular: a part with no fixed vertex round it (spsolve's NaN, as before)
            self.factor = None
        read = unique(rows.indices)
        self.rim = read[~free[read]]
        # (the rows' entries on the rim in their own order: the products summed as over all fixed columns)
        self.coupling = rows[:, self.rim]

    def solve(self, rim_values: np.ndarray) -> np.ndarray:
        """The free vertices' values (``(len(index), k)``) from the rim's (``(len(rim), k)``)."""
        if self.factor is None:
            return np.full((self.index.size, rim_values.shape[1]), np.nan)
        right = np.asarray(self.coupling @ rim_values)
        return self.factor.solve(right).reshape(self.index.size, -1)


def _solve_u(region, adjacency, u, harmonic: _Harmonic, weights, angle: np.ndarray):
    """U over a region from ``angle`` (the region's harmonic (cos, sin) of pi U, a row a vertex of
    ``harmonic.index``): unwrapped about its boundary's circular mean where the boundary does not wind."""
    index = harmonic.index
    solved = u.copy()  # (outside the region U stays as it is)
    solved[index] = np.mod(np.arctan2(angle[:, 1], angle[:, 0]) / np.pi, 2.0)
    count, label = connected_components(adjacency[index][:, index], directed=False)
    rim = harmonic.rim  # (the region's fixed neighbours: the weights' pattern is the mesh's edges)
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
        # the parts are not coupled (the system is block diagonal): the region's factorisation solves
        # the unwound parts from their lifted rims, whatever the other parts' rows give; where it is
        # singular (a part with no rim at all, never unwound), the unwound parts' own system
        free = unwound[label]
        if harmonic.factor is None and not unwound.all():
            own = region.copy()
            own[index[~free]] = False
            harmonic, index, free = _Harmonic(own, weights), index[free], np.ones(free.sum(), dtype=bool)
        values = np.mod(harmonic.solve(lifted[harmonic.rim][:, None])[:, 0], 2.0)
        solved[index[free]] = values[free]
    return solved


def _better_parts(region, adjacency, triangles, edges, incident, current: dict, trial: dict) -> np.ndarray:
    """Vertices of the region's connected parts whose trial solve leaves fewer defects round them."""
    index = np.flatnonzero(region)
    count, label = connected_components(adjacency[index][:, index], directed=False)
    part = np.full(region.size, -1)
    part[index] = label
    # the triangles and edges with a vertex in the region (the others are in no part); the vertices of
    # one triangle or edge lie in one part at most (column by column: NumPy's max along a row of 3 is slow)
    by_triangle, by_edge = incident
    near_triangles, near_edges = unique(by_triangle[index].indices), unique(by_edge[index].indices)
    corners, ends = triangles[near_triangles], edges[near_edges]
    triangle_part = np.maximum(np.maximum(part[corners[:, 0]], part[corners[:, 1]]), part[corners[:, 2]])
    edge_part = np.maximum(part[ends[:, 0]], part[ends[:, 1]])

    def score(state: dict) -> np.ndarray:
        broken = np.bincount(triangle_part[state["broken_triangles"][near_triangles]], minlength=count)
        broken += np.bincount(edge_part[state["broken_edges"][near_edges]], minlength=count)
        steep = np.bincount(edge_part[state["steep"][near_edges]], minlength=count)
        return broken * (len(edges) + 1) + steep  # lexicographic: folds and tears first, then steep edges

    kept = score(trial) < score(current)
    return region & (part >= 0) & kept[np.maximum(part, 0)]


def _harmonic_rounds(points, triangles, edges, adjacency, weights, centreline, u, v, current, *, settings):
    """Harmonic re-solves of the defective regions, grown round by round, each region kept only where better."""
    closed = bool(centreline.closed)
    jump_limit, rings, cache = settings["jump_limit"], settings["rings"], settings["cache"]
    steeper = np.maximum(current["along"], current["around"]) > settings["detect_limit"]
    seeds = _touched(len(points), triangles, edges, current["broken_triangles"], current["broken_edges"] | steeper)
    region = _grow(seeds, adjacency, rings)
    history = []
    for round_index in range(settings["max_rounds"]):
        if not region.any():
            break
        harmonic = _Harmonic(region, weights)
        # U's angle (cos, sin of pi U) and V (periodic: cos, sin of 2 pi V) in one solve, from the rim
        rim_u, rim_v = u[harmonic.rim], v[harmonic.rim]
        v_columns = [np.cos(2 * np.pi * rim_v), np.sin(2 * np.pi * rim_v)] if closed else [rim_v]
        solved = harmonic.solve(np.stack([np.cos(np.pi * rim_u), np.sin(np.pi * rim_u), *v_columns], axis=1))
        # (outside the region U and V stay exactly as they are: the trial differs from the map only in
        # the region, which is all that defects() measures again)
        solved_u = _solve_u(region, adjacency, u, harmonic, weights, solved[:, :2])
        solved_v = v.copy()
        if closed:
            solved_v[harmonic.index] = np.mod(np.arctan2(solved[:, 3], solved[:, 2]) / (2 * np.pi), 1.0)
        else:
            solved_v[harmonic.index] = np.clip(solved[:, 2], 0.0, 1.0)
        del harmonic, solved
        trial = defects(points, triangles, edges, solved_u, solved_v, centreline, jump_limit=jump_limit, cache=cache)
        # each region on its own: its solve is kept only where it leaves fewer defects round it (a
        # region round a cap's pole, where U is undefined, can fold more than the paper's map did)
        better = _better_parts(region, adjacency, triangles, edges, cache["incident"], current, trial)
        if better.any():  # (none kept: the map, and so its defects, as they were)
            u = np.where(better, solved_u, u)
            v = np.where(better, solved_v, v)
            current = defects(points, triangles, edges, u, v, centreline, jump_limit=jump_limit, cache=cache)
        history.append({"region_vertices": int(region.sum()), "kept_vertices": int(better.sum()), **current["counts"]})
        if not current["vertices"].any():
            break
        region = _grow(current["vertices"], adjacency, rings + settings["grow_per_round"] * (round_index + 1))
    return u, v, current, history


def _limit_steep_parts(points, edges, adjacency, v, steep, slope_limit, length_mm, spread_limit_mm):
    """:func:`limit_slope` kept only on the connected stretches of changed wall that hold a steep edge
    and move V by at most ``spread_limit_mm`` (a jump of hundreds of millimetres is a handle or a
    contact: spreading it would smear a long stretch of the map)."""
    limited = limit_slope(points, edges, v, slope_limit=slope_limit, length_mm=length_mm)
    shift = np.abs(limited - v) * length_mm
    changed = shift > 1e-9
    index = np.flatnonzero(changed)
    if index.size == 0:
        return v
    _, label = connected_components(adjacency[index][:, index], directed=False)
    part = np.full(len(v), -1)
    part[index] = label
    wanted = np.unique(part[edges[steep]][part[edges[steep]] >= 0])
    largest = np.zeros(label.max() + 1)
    np.maximum.at(largest, label, shift[index])
    wanted = wanted[largest[wanted] <= spread_limit_mm]
    keep = changed & np.isin(part, wanted)
    return np.where(keep, limited, v)


def _settle_vertices(points, triangles, edges, u, v, centreline, state, *, jump_limit, sweeps: int = 3, cache=None):
    """Move single vertices of the folded and degenerate triangles left to the best place in their fan.

    A vertex's (U, V) decides the chart orientation of its incident triangles only, so each is
    tried at 72 angles round the colon (a cap's pole, where U is undefined, needs any of them) and
    25 values of V across its neighbours' range; the place that leaves the fewest broken (then
    steep) elements among its triangles and edges is kept, the nearest such place on ties.
    """
    closed = bool(centreline.closed)
    mean_radius = float(np.mean(quality.local_radius(points, v, centreline)[1]))
    length = centreline.length
    chart = quality.chart_coordinates(triangles, u, v, radius_mm=mean_radius, length_mm=length, closed=closed)
    _, _, majority = quality.folded_triangles(chart)
    tolerance = 1e-9 * float(np.mean(np.abs(quality.signed_areas(chart))))  # as folded_triangles' degenerate
    u, v = u.copy(), v.copy()
    # the triangles of each vertex (the mesh graph's incidence, when the cache holds it)
    incident = cache["incident"][0] if cache and "incident" in cache else _incidence(len(points), triangles)
    angles = np.linspace(0.0, 2.0, 72, endpoint=False)
    radius = state["radius"]
    for _ in range(sweeps):
        moved = False
        for vertex in np.unique(triangles[state["broken_triangles"]]):
            fan = triangles[incident[vertex].indices]
            ring = np.unique(fan[fan != vertex])
            low, high = v[ring].min(), v[ring].max()
            spread = max(high - low, 1e-6)
            values_v = np.unique(np.clip(np.r_[np.linspace(low - spread, high + spread, 25), v[vertex]], 0.0, 1.0))
            values_u = np.r_[u[vertex], angles]
            cand_u, cand_v = np.meshgrid(values_u, values_v, indexing="ij")
            cand_u, cand_v = cand_u.reshape(-1), cand_v.reshape(-1)
            # chart corners of the fan for every candidate: the vertex's own corner replaced
            corner_u = np.broadcast_to(u[fan], (cand_u.size, *fan.shape)).copy()
            corner_v = np.broadcast_to(v[fan], (cand_u.size, *fan.shape)).copy()
            own = fan == vertex
            corner_u[:, own] = cand_u[:, None]
            corner_v[:, own] = cand_v[:, None]
            corner_u = corner_u[..., :1] + wrap(corner_u - corner_u[..., :1], 2.0)
            if closed:
                corner_v = corner_v[..., :1] + wrap(corner_v - corner_v[..., :1], 1.0)
            cu, cv = corner_u * np.pi * mean_radius, corner_v * length
            area = 0.5 * (
                (cu[..., 1] - cu[..., 0]) * (cv[..., 2] - cv[..., 0])
                - (cv[..., 1] - cv[..., 0]) * (cu[..., 2] - cu[..., 0])
            )
            broken = (area * majority <= tolerance).sum(axis=1)  # folded or degenerate
            # the vertex's own edges: torn or steep
            step = np.maximum(np.linalg.norm(points[ring] - points[vertex], axis=1), 1e-9)
            dv = np.abs(wrap(cand_v[:, None] - v[ring], 1.0) if closed else cand_v[:, None] - v[ring]) * length
            du = np.abs(wrap(cand_u[:, None] - u[ring], 2.0)) * np.pi * 0.5 * (radius[vertex] + radius[ring])
            limit = quality.TEAR_FACTOR * step + quality.TEAR_SLACK_MM
            broken = broken + ((du > limit) | (dv > limit)).sum(axis=1)
            steep = ((du / step > jump_limit) | (dv / step > jump_limit)).sum(axis=1)
            shift = np.hypot(wrap(cand_u - u[vertex], 2.0) * np.pi * radius[vertex], (cand_v - v[vertex]) * length)
            best = np.lexsort((shift, steep, broken))[0]
            now = int(np.searchsorted(values_v, v[vertex]))  # values_u[0] is the vertex's own U
            if (broken[best], steep[best]) < (broken[now], steep[now]):
                u[vertex], v[vertex] = cand_u[best], cand_v[best]
                moved = True
        state = defects(points, triangles, edges, u, v, centreline, jump_limit=jump_limit, cache=cache)
        if not moved or not state["broken_triangles"].any():
            break
    return u, v, state


SPREAD_LIMIT_MM = 40.0  # the inside of the shared colon's tightest bends needs 22 mm


def _score(state: dict) -> tuple[int, int]:
    counts = state["counts"]
    return counts["folded"] + counts["degenerate"] + counts["torn"], counts["steep"]


def repair_map(
    points: np.ndarray,
    triangles: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    centreline,
    *,
    jump_limit: float = 3.0,
    detect_limit: float | None = None,
    slope_limit: float | None = None,
    spread_limit_mm: float = SPREAD_LIMIT_MM,
    passes: int = 3,
    rings: int = 2,
    grow_per_round: int = 1,
    max_rounds: int = 8,
    graph: MeshGraph | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Re-solve U, V over the defective regions of a mesh.

    The first pass re-solves the defective regions harmonically, round by round; each later pass
    first limits the slope of V where edges are still steep (:func:`limit_slope`, open colons
    only: a closed loop's V is circular) and then solves again. A pass is kept only if it leaves
    fewer folded, degenerate and torn elements (then fewer steep edges) than the map before it.
    Last, single vertices of the triangles still folded are moved within their fans (a cap's
    pole, where U is undefined, mostly).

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
    slope_limit
        Largest V jump per mm of edge left by the slope limit (default ``2/3 * jump_limit``: the
        harmonic solves that follow may steepen V a little at their rims).
    spread_limit_mm
        A stretch of wall whose slope limit would move V further than this (mm) is left to the
        harmonic solves: its jump is a handle or contact, not the inside of a bend.
    passes
        Slope limit + harmonic rounds, repeated while they improve the map.
    rings, grow_per_round, max_rounds
        Region growth before the first solve and after each, and the number of solves per pass.
    graph
        The mesh's :func:`mesh_graph`, when already built (else it is built here).

    Returns
    -------
    u, v, stats
        The repaired map and a dict: defect counts ``before`` and ``after``, ``changed_vertices``,
        ``regions``, how far the changed vertices moved (``dv_mm``: ``|dV| L``, ``du_mm``:
        ``|dU| pi r``; median, p95, max) and the largest jumps per mm before and after.

    """
    closed = bool(centreline.closed)
    settings = {
        "jump_limit": jump_limit,
        "detect_limit": 0.8 * jump_limit if detect_limit is None else detect_limit,
        "rings": rings,
        "grow_per_round": grow_per_round,
        "max_rounds": max_rounds,
        "cache": {},  # edge lengths and local radii of this mesh, measured again only where V changes
    }
    slope_limit = 2.0 / 3.0 * jump_limit if slope_limit is None else slope_limit
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    graph = _graph_of(points, triangles, graph)
    edges, adjacency = graph.edges, graph.adjacency
    cache = settings["cache"]
    cache.update(edge_length=graph.edge_length_mm, incident=(graph.by_triangle, graph.by_edge))
    first = defects(points, triangles, edges, u, v, centreline, jump_limit=jump_limit, cache=cache)
    limits = {"slope_limit": slope_limit, "spread_limit_mm": spread_limit_mm, "passes": passes}
    current, new_u, new_v, history = _repair_passes(
        points, triangles, graph, centreline, (u, v, first), settings, limits
    )
    if current["broken_triangles"].any():
        new_u, new_v, current = _settle_vertices(
            points, triangles, edges, new_u, new_v, centreline, current, jump_limit=jump_limit, cache=cache
        )
    stats = _repair_stats((u, v), (new_u, new_v), first, current, centreline, adjacency, history)
    stats.update(jump_limit=jump_limit, slope_limit=None if closed else slope_limit)
    return new_u, new_v, stats


def _repair_passes(points, triangles, graph: MeshGraph, centreline, start, settings: dict, limits: dict):
    """The repair's passes, each kept only if it improves the map: ``(defects, u, v, rounds)``.

    The first pass re-solves the defects harmonically from their rims (a defect is mostly an island
    of wrong values: spreading it would move the right values round it); later passes spread the V
    slope that stays too steep (the inside of bends tighter than the lumen).
    """
    edges, adjacency, weights = graph.edges, graph.adjacency, graph.weights
    new_u, new_v, current = start
    jump_limit, cache = settings["jump_limit"], settings["cache"]
    history = []
    for pass_index in range(limits["passes"]):
        if not current["vertices"].any():
            break
        trial_v = new_v
        if pass_index > 0 and not current["steep"].any():
            break  # (a later pass spreads steep slopes: without one it would retry the last pass's regions)
        if not centreline.closed and pass_index > 0:
            trial_v = _limit_steep_parts(
                points,
                edges,
                adjacency,
                new_v,
                current["steep"],
                limits["slope_limit"],
                centreline.length,
                limits["spread_limit_mm"],
            )
        limited = defects(points, triangles, edges, new_u, trial_v, centreline, jump_limit=jump_limit, cache=cache)
        trial_u, trial_v, trial, rounds = _harmonic_rounds(
            points, triangles, edges, adjacency, weights, centreline, new_u, trial_v, limited, settings=settings
        )
        history += [{"pass": pass_index, **entry} for entry in rounds]
        if _score(trial) >= _score(current):
            break
        current, new_u, new_v = trial, trial_u, trial_v
    return current, new_u, new_v, history


def _graph_of(points: np.ndarray, triangles: np.ndarray, graph: MeshGraph | None) -> MeshGraph:
    """The mesh's graph: ``graph`` when it is this mesh's, else built here."""
    if graph is None:
        return mesh_graph(points, triangles)
    if graph.vertex_count != len(points) or graph.by_triangle.shape[1] != len(triangles):
        msg = f"the mesh graph is of another mesh ({graph.vertex_count} vertices, {len(points)} given)"
        raise ValueError(msg)
    return graph


def _repair_stats(old, new, first: dict, final: dict, centreline, adjacency, history: list) -> dict:
    """What the repair changed: the defects before and after, the changed vertices and how far they moved."""
    (u, v), (new_u, new_v) = old, new
    closed = bool(centreline.closed)
    dv = np.abs(wrap(new_v - v, 1.0) if closed else new_v - v) * centreline.length
    du = np.abs(wrap(new_u - u, 2.0)) * np.pi * final["radius"]
    changed = (dv > 1e-6) | (du > 1e-6)
    return {
        "applied": True,
        "jump_limit": None,
        "slope_limit": None,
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
