"""Quality of a parameterisation, measured per triangle in the unwrapped chart.

The chart maps a vertex to ``(U * pi * r_mean, V * L)`` in millimetres: U around the colon
scaled by the mean radius, V along it scaled by the centreline length L. Within each triangle U
is unwrapped (and V too on a closed loop) so a triangle across the seam is measured as the
small triangle it is.

- folded triangle: signed chart area of the sign opposite to the majority;
- tear: an edge whose circular U difference x pi x local radius, or whose |dV| x L, exceeds
  three times its 3D length plus 1 mm;
- Sander et al. (2001) L2 and L-infinity stretch, mesh L2 normalised so that 1 is ideal;
- conformality K = Gamma / gamma (ratio of the chart Jacobian's singular values, 1 = conformal);
- normalised area distortion (3D area / chart area over the mesh-wide ratio, 1 = ideal).
"""

from __future__ import annotations

import numpy as np

from ..arrays import unique, unique_rows, wrap

__all__ = [
    "TEAR_FACTOR",
    "TEAR_SLACK_MM",
    "chart_coordinates",
    "chart_signed_areas",
    "circular_difference",
    "distortion_report",
    "folded_area_fraction",
    "folded_by_area",
    "folded_triangles",
    "local_radius",
    "mesh_edges",
    "parameterisation_quality",
    "signed_areas",
    "summary",
    "surface_topology",
    "tear_edges",
    "triangle_distortion",
]

TEAR_FACTOR = 3.0  # an edge is torn when its chart length exceeds 3 x its 3D length ...
TEAR_SLACK_MM = 1.0  # ... plus 1 mm


def circular_difference(a: np.ndarray, b: np.ndarray, period: float) -> np.ndarray:
    """``a - b`` wrapped into ``[-period/2, period/2)``."""
    return wrap(np.asarray(a) - np.asarray(b), period)


def chart_coordinates(
    triangles: np.ndarray, u: np.ndarray, v: np.ndarray, *, radius_mm: float, length_mm: float, closed: bool = False
) -> np.ndarray:
    """``(M, 3, 2)`` chart corners ``(U pi r, V L)`` of each triangle, unwrapped within the triangle.

    Parameters
    ----------
    triangles
        ``(M, 3)`` vertex indices.
    u, v
        Per-vertex U in [0, 2) and V in [0, 1].
    radius_mm
        Mean radius r (scales U).
    length_mm
        Centreline length L (scales V).
    closed
        V is periodic (unwrap it as well).
    """
    tu, tv = u[triangles], v[triangles]
    tu = tu[:, :1] + circular_difference(tu, tu[:, :1], 2.0)
    if closed:
        tv = tv[:, :1] + circular_difference(tv, tv[:, :1], 1.0)
    return np.stack([tu * np.pi * radius_mm, tv * length_mm], axis=-1)


def signed_areas(chart: np.ndarray) -> np.ndarray:
    e1 = chart[:, 1] - chart[:, 0]
    e2 = chart[:, 2] - chart[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def chart_signed_areas(
    triangles: np.ndarray, u: np.ndarray, v: np.ndarray, *, radius_mm: float, length_mm: float, closed: bool = False
) -> np.ndarray:
    """``signed_areas(chart_coordinates(...))`` to the last digit, without the ``(M, 3, 2)`` chart
    (the map repair measures its folds dozens of times)."""
    corner_u = [u[triangles[:, k]] for k in range(3)]
    corner_v = [v[triangles[:, k]] for k in range(3)]
    # chart_coordinates' unwrapping about corner 0 (which it leaves as it is) and its scaling
    x = [corner_u[0] * np.pi * radius_mm] + [
        (corner_u[0] + circular_difference(c, corner_u[0], 2.0)) * np.pi * radius_mm for c in corner_u[1:]
    ]
    if closed:
        corner_v[1:] = [corner_v[0] + circular_difference(c, corner_v[0], 1.0) for c in corner_v[1:]]
    y = [c * length_mm for c in corner_v]
    return 0.5 * ((x[1] - x[0]) * (y[2] - y[0]) - (y[1] - y[0]) * (x[2] - x[0]))


def folded_triangles(chart: np.ndarray, *, relative_tolerance: float = 1e-9) -> tuple[np.ndarray, np.ndarray, int]:
    """Folded and degenerate triangles of a chart.

    Returns
    -------
    folded, degenerate, majority_sign
        Boolean masks (folded: non-degenerate with the minority sign; degenerate: chart area
        within ``relative_tolerance`` of the mean absolute area) and the majority sign (+1/-1).
    """
    return folded_by_area(signed_areas(chart), relative_tolerance=relative_tolerance)


def folded_by_area(area: np.ndarray, *, relative_tolerance: float = 1e-9) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`folded_triangles` from the triangles' signed chart areas."""
    size = np.abs(area)
    scale = float(np.mean(size)) if area.size else 0.0
    limit = relative_tolerance * max(scale, 1e-300)
    degenerate = size <= limit
    # (a non-degenerate area of either sign is one beyond the limit: no masks combined)
    positive, negative = int(np.count_nonzero(area > limit)), int(np.count_nonzero(area < -limit))
    majority = 1 if positive >= negative else -1
    folded = area < -limit if majority == 1 else area > limit
    return folded, degenerate, majority


def folded_area_fraction(chart: np.ndarray, folded: np.ndarray) -> float:
    """The folded triangles' share of the chart's area (a few large folds hide more texture than many small)."""
    area = np.abs(signed_areas(chart))
    return float(area[folded].sum() / area.sum()) if area.size and area.sum() > 0 else 0.0


def mesh_edges(triangles: np.ndarray) -> np.ndarray:
    """Unique undirected edges ``(E, 2)`` of a triangle mesh."""
    return unique_rows(_triangle_edges(triangles))


def _triangle_edges(triangles: np.ndarray) -> np.ndarray:
    """Every triangle's three edges ``(3 T, 2)``, each as (smaller, larger) vertex (a row-wise sort
    of pairs is many times slower than a minimum and a maximum)."""
    triangles = np.asarray(triangles).reshape(-1, 3)
    following = np.roll(triangles, -1, axis=1)
    edges = np.empty((len(triangles), 3, 2), dtype=triangles.dtype)
    np.minimum(triangles, following, out=edges[:, :, 0])
    np.maximum(triangles, following, out=edges[:, :, 1])
    return edges.reshape(-1, 2)


def tear_edges(
    points: np.ndarray,
    edges: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    local_radius_mm: np.ndarray,
    *,
    length_mm: float,
    closed: bool = False,
    edge_length_mm: np.ndarray | None = None,
) -> np.ndarray:
    """Mask of torn edges.

    An edge tears when ``|dU|_circular * pi * r_local`` or ``|dV| * L`` exceeds
    ``TEAR_FACTOR * |edge| + TEAR_SLACK_MM``. On a closed loop dV is circular, which excepts the
    edges that cross the V wrap. ``local_radius_mm`` is each vertex's distance from the
    centreline measured in the plane normal to the heading, so edges round a cap's pole,
    where U legitimately spans every value, are measured at their true small circumference.
    ``edge_length_mm`` (the edges' 3D lengths) may be given when the same mesh is measured often.
    """
    a, b = edges[:, 0], edges[:, 1]
    length3d = np.linalg.norm(points[a] - points[b], axis=1) if edge_length_mm is None else edge_length_mm
    limit = TEAR_FACTOR * length3d + TEAR_SLACK_MM
    radius = 0.5 * (local_radius_mm[a] + local_radius_mm[b])
    around = np.abs(circular_difference(u[a], u[b], 2.0)) * np.pi * radius
    along = np.abs(circular_difference(v[a], v[b], 1.0) if closed else v[a] - v[b]) * length_mm
    return (around > limit) | (along > limit)


def triangle_distortion(points: np.ndarray, triangles: np.ndarray, chart: np.ndarray) -> dict[str, np.ndarray]:
    """Per-triangle stretch, conformality and area distortion of the chart map.

    Follows Sander et al. (2001): ``S`` maps chart coordinates to the surface; its Jacobian
    columns ``S_s``, ``S_t`` give ``a = S_s.S_s``, ``b = S_s.S_t``, ``c = S_t.S_t`` and the
    singular values ``Gamma >= gamma``. L2 stretch is ``sqrt((a + c) / 2)``, L-infinity stretch
    ``Gamma``, conformality ``K = Gamma / gamma``.

    Returns
    -------
    dict
        ``area_3d``, ``area_chart`` (absolute), ``l2``, ``linf``, ``conformality`` and
        ``area_ratio`` (``area_3d / area_chart``) per triangle; NaN for degenerate triangles.
    """
    q1, q2, q3 = (points[triangles[:, k]] for k in range(3))
    s1, s2, s3 = (chart[:, k, 0] for k in range(3))
    t1, t2, t3 = (chart[:, k, 1] for k in range(3))
    twice_area = (s2 - s1) * (t3 - t1) - (s3 - s1) * (t2 - t1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / twice_area
        ss = (q1 * (t2 - t3)[:, None] + q2 * (t3 - t1)[:, None] + q3 * (t1 - t2)[:, None]) * inv[:, None]
        st = (q1 * (s3 - s2)[:, None] + q2 * (s1 - s3)[:, None] + q3 * (s2 - s1)[:, None]) * inv[:, None]
        a = np.sum(ss * ss, axis=1)
        b = np.sum(ss * st, axis=1)
        c = np.sum(st * st, axis=1)
        root = np.sqrt((a - c) ** 2 + 4.0 * b * b)
        big = np.sqrt(np.maximum(0.5 * (a + c + root), 0.0))
        small = np.sqrt(np.maximum(0.5 * (a + c - root), 0.0))
        area3d = 0.5 * np.linalg.norm(np.cross(q2 - q1, q3 - q1), axis=1)
        area_chart = 0.5 * np.abs(twice_area)
        result = {
            "area_3d": area3d,
            "area_chart": area_chart,
            "l2": np.sqrt(0.5 * (a + c)),
            "linf": big,
            "conformality": big / small,
            "area_ratio": area3d / area_chart,
        }
    bad = ~np.isfinite(inv) | (area_chart <= 0)
    for key in ("l2", "linf", "conformality", "area_ratio"):
        result[key] = np.where(bad, np.nan, result[key])
    return result


def summary(values: np.ndarray) -> dict[str, float]:
    """Median, 95th and 99th percentile and maximum of the finite values."""
    finite = np.asarray(values, dtype=float)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return {"median": float("nan"), "p95": float("nan"), "p99": float("nan"), "max": float("nan")}
    p50, p95, p99 = np.percentile(finite, [50, 95, 99])
    return {"median": float(p50), "p95": float(p95), "p99": float(p99), "max": float(finite.max())}


def distortion_report(points: np.ndarray, triangles: np.ndarray, chart: np.ndarray) -> dict:
    """Mesh-level stretch, conformality and area-distortion statistics (numbers for ``report.json``)."""
    per = triangle_distortion(points, triangles, chart)
    valid = np.isfinite(per["l2"])
    area3d = per["area_3d"][valid]
    area_chart = per["area_chart"][valid]
    scale = np.sqrt(np.sum(area_chart) / np.sum(area3d)) if valid.any() else float("nan")
    # Sander's mesh norms, made scale-free: 1 for a map that is isometric up to one uniform scale
    l2_mesh = (
        float(np.sqrt(np.sum(per["l2"][valid] ** 2 * area3d) / np.sum(area3d)) * scale) if valid.any() else float("nan")
    )
    linf_mesh = float(np.nanmax(per["linf"]) * scale) if valid.any() else float("nan")
    area_distortion = per["area_ratio"] / (np.sum(area3d) / np.sum(area_chart)) if valid.any() else per["area_ratio"]
    conformality = per["conformality"]
    return {
        "stretch_l2_mesh": l2_mesh,
        "stretch_linf_mesh": linf_mesh,
        "stretch_l2": summary(per["l2"] * scale),
        "conformality": summary(conformality),
        "conformality_above_2_fraction": float(np.mean(conformality[np.isfinite(conformality)] > 2.0))
        if np.isfinite(conformality).any()
        else float("nan"),
        "area_distortion": summary(area_distortion),
    }


def local_radius(points: np.ndarray, v: np.ndarray, centreline) -> tuple[np.ndarray, np.ndarray]:
    """Each vertex's distance from its centreline point (at ``V * L``): in the normal plane, and in 3D."""
    position, heading, _ = centreline.frame_at(np.asarray(v) * centreline.length)
    offset = points - position
    radial = offset - np.sum(offset * heading, axis=1, keepdims=True) * heading
    return np.linalg.norm(radial, axis=1), np.linalg.norm(offset, axis=1)


def parameterisation_quality(
    points: np.ndarray, triangles: np.ndarray, u: np.ndarray, v: np.ndarray, centreline, *, edges=None
) -> dict:
    """Folds, tears and distortion of a (U, V) parameterisation of a mesh (numbers for ``report.json``).

    Parameters
    ----------
    points, triangles
        The mesh.
    u, v
        Per-vertex U in [0, 2) and V in [0, 1].
    centreline
        The :class:`~ColonTextureLib.stages.centreline.Centreline` (its length L scales V; its frame gives
        each vertex's local radius for the tear test).
    edges
        The mesh's :func:`mesh_edges`, when already known.
    """
    radius_in_plane, distance = local_radius(points, v, centreline)
    mean_radius = float(np.mean(distance))
    chart = chart_coordinates(
        triangles, u, v, radius_mm=mean_radius, length_mm=centreline.length, closed=centreline.closed
    )
    folded, degenerate, majority = folded_triangles(chart)
    edges = mesh_edges(triangles) if edges is None else edges
    torn = tear_edges(points, edges, u, v, radius_in_plane, length_mm=centreline.length, closed=centreline.closed)
    report = {
        "folded_triangles": int(np.count_nonzero(folded)),
        "folded_fraction": float(np.mean(folded)) if folded.size else 0.0,
        "folded_area_fraction": folded_area_fraction(chart, folded),
        "degenerate_triangles": int(np.count_nonzero(degenerate)),
        "chart_orientation": majority,
        "tears": int(np.count_nonzero(torn)),
        "mean_radius_mm": round(mean_radius, 3),
    }
    report.update(distortion_report(points, triangles, chart))
    return report


def surface_topology(triangles: np.ndarray, vertex_count: int | None = None) -> dict:
    """Components, Euler characteristic, genus, boundary and non-manifold edges of a triangle mesh.

    Genus is ``(2 C - chi - B) / 2`` with C components and B boundary loops: 0 for a closed
    tube, 1 for a torus (or a colon whose walls touch once), 0 for a tube open at both ends.
    Vertices that no triangle uses are not counted.

    Examples
    --------
    >>> tetrahedron = np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]])
    >>> surface_topology(tetrahedron)["genus"]
    0.0
    """
    from scipy import sparse  # (heavy: SciPy's sparse graphs, only for this count)
    from scipy.sparse.csgraph import connected_components  # (heavy: SciPy's sparse graphs, only for this count)

    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    count = int(vertex_count if vertex_count is not None else (triangles.max() + 1 if triangles.size else 0))
    used = np.flatnonzero(np.bincount(triangles.reshape(-1), minlength=count))
    edges, multiplicity = unique_rows(_triangle_edges(triangles), return_counts=True)
    graph = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(count, count))
    _, labels = connected_components(graph, directed=False)
    components = int(unique(labels[used]).size)
    boundary = edges[multiplicity == 1]
    loops = 0
    if boundary.size:
        loop_graph = sparse.coo_matrix((np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])), shape=(count, count))
        _, loop_labels = connected_components(loop_graph, directed=False)
        loops = int(unique(loop_labels[unique(boundary)]).size)
    euler = int(used.size - len(edges) + len(triangles))
    return {
        "components": components,
        "euler_characteristic": euler,
        "genus": float((2 * components - euler - loops) / 2.0),
        "boundary_edges": int(np.count_nonzero(multiplicity == 1)),
        "boundary_loops": loops,
        "non_manifold_edges": int(np.count_nonzero(multiplicity > 2)),
    }
