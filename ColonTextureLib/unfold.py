"""Virtual dissection and the inverse map: points carried between (U, V), the wall in 3D and the unfolded image.

The **chart** of a textured colon places each vertex at ``(x, y) = (U * pi * r_mean, V * L)`` in
millimetres (as :mod:`ColonTextureLib.evaluation.quality` measures it): U around the colon scaled
by the mean radius, V along it scaled by the centreline length. It is a cylinder: x is periodic
with period ``2 pi r_mean`` (U wraps at 0/2), and so is y on a closed loop. A triangle is
unwrapped about its first corner, so one that straddles the wrap is the small triangle it is.

At each end cap of an open colon U turns once round a **pole**, where it has no value. A pole on a
vertex (U winds once round its fan) or inside a triangle (U winds once round the triangle's edges;
the pole is where the interpolated ``exp(i pi U)`` vanishes) is mapped as a fan: each piece
``(pole, a, b)`` covers the chart's strip between the pole's V and the edge ``ab``, so the caps are
covered without the wide, wrong triangles a plain interpolation would give.

- :func:`uv_to_lps` finds the wall point whose (U, V) is given: the chart triangle covering it and
  the barycentric point inside. Where residual folds make several triangles cover a (U, V), one is
  taken (a triangle of the chart's majority orientation, the one the point lies deepest in) and
  :attr:`WallPoints.covering` says how many there were.
- :func:`lps_to_uv` finds the closest wall point of each query and its interpolated (U, V).
- :func:`unfold` makes the virtual dissection: a 2D image at one fixed scale (columns around, rows
  along, rectum at the top) of the CT sampled on the wall, or of the wall's relief.

Build a :class:`WallChart` once with :func:`wall_chart` for many queries; every function also
takes the surface itself.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import vtk
from scipy import ndimage
from scipy.spatial import cKDTree
from vtk.util import numpy_support

from .arrays import polydata_points, polydata_triangles, wrap
from .errors import InputError
from .fielddata import CENTRELINE_LENGTH_MM, MEAN_RADIUS_MM, field_value
from .geometry import ImageGeometry
from .parameters import DEPTH_MM, PIXEL_MM

__all__ = [
    "CT_WINDOW_HU",
    "DEPTH_MM",
    "PIXEL_MM",
    "ClosestPoints",
    "UnfoldedImage",
    "WallChart",
    "WallPoints",
    "WallUV",
    "arc_length_mm",
    "camera_towards",
    "closest_wall_points",
    "lps_to_uv",
    "read_centreline",
    "unfold",
    "uv_to_lps",
    "wall_chart",
]

SAMPLE_STEP_MM = 0.25  # spacing of the CT samples along the normal
CT_WINDOW_HU = (-200.0, 1500.0)  # CT colonography window (level, width): air black, wall grey, tag and bone white
BIN_EDGES = 0.5  # chart bins are this many median chart edges wide (few candidates per query)
INSIDE_TOLERANCE = 1e-9  # barycentric slack that counts a query on an edge as inside
CLOSEST_TOLERANCE_MM = 1e-6  # the closest point search may miss a triangle at most this much closer (a tie)
FIRST_CANDIDATES = 2  # the closest point search tests this many nearest triangles first ...
LATER_ROUND_FACTOR = 8  # ... then this many times more in each later round
POLE_WINDING = 1.0  # |winding of U| (in units of U) above which a vertex or triangle holds a pole (one turn is 2)


class WallPoints(NamedTuple):
    """Points on the wall with the triangle and barycentric coordinates that give them.

    Attributes
    ----------
    points
        ``(N, 3)`` LPS mm; NaN where no wall point has the (U, V) asked (see ``covering``).
    triangle_ids
        ``(N,)`` index of the triangle taken (-1 where none).
    barycentric
        ``(N, 3)`` weights of that triangle's corners (they sum to 1).
    covering
        ``(N,)`` how many chart triangles cover the (U, V): 1 normally, more where residual folds
        overlap (one of them was taken), 0 where none does (a (U, V) beyond the pole of a cap; with
        ``nearest=True`` the chart's nearest vertex was taken there).
    """

    points: np.ndarray
    triangle_ids: np.ndarray
    barycentric: np.ndarray
    covering: np.ndarray


@dataclass(frozen=True, eq=False)
class WallChart:
    """A textured colon surface indexed for queries both ways (build it with :func:`wall_chart`).

    Attributes
    ----------
    points, triangles, uv, normals
        The mesh: ``(N, 3)`` LPS vertices, ``(M, 3)`` triangles, ``(N, 2)`` (U, V), ``(N, 3)`` unit
        normals into the lumen (None when the mesh has none).
    closed
        V is periodic (a closed loop).
    length_mm, mean_radius_mm
        Centreline length L and mean radius r of the chart's scale.
    """

    points: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    normals: np.ndarray | None
    closed: bool
    length_mm: float
    mean_radius_mm: float
    _index: dict = field(default_factory=dict, repr=False)

    @property
    def u_scale_mm(self) -> float:
        """Chart millimetres per unit of U (``pi r_mean``)."""
        return float(np.pi * self.mean_radius_mm)

    @property
    def v_range(self) -> tuple[float, float]:
        """Smallest and largest V of the wall."""
        return float(self.uv[:, 1].min()), float(self.uv[:, 1].max())

    def interpolate(self, values: np.ndarray, triangle_ids: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
        """Per-vertex ``values`` (``(N,)`` or ``(N, k)``) at points given by triangle and barycentric weights."""
        corners = values[self.triangles[np.maximum(triangle_ids, 0)]]
        weights = barycentric if corners.ndim == 2 else barycentric[:, :, None]
        out = np.sum(corners * weights, axis=1).astype(float)
        out[triangle_ids < 0] = np.nan
        return out

    def uv_at(self, triangle_ids: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
        """(U, V) at points inside triangles: U interpolated as an angle, fans at the poles undone."""
        return _uv_at(self, np.asarray(triangle_ids), np.asarray(barycentric, dtype=float))

    def normals_at(self, triangle_ids: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
        """Unit normals into the lumen at points inside triangles (interpolated, or the faces' own)."""
        if self.normals is not None:
            normal = self.interpolate(self.normals, triangle_ids, barycentric)
        else:
            a, b, c = (self.points[self.triangles[np.maximum(triangle_ids, 0), k]] for k in range(3))
            normal = np.cross(b - a, c - a)
        return normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)


def wall_chart(
    surface: vtk.vtkPolyData | WallChart,
    *,
    closed: bool | None = None,
    length_mm: float | None = None,
    mean_radius_mm: float | None = None,
) -> WallChart:
    """Index a textured colon surface (``colon.vtp``) for :func:`uv_to_lps` and :func:`lps_to_uv`.

    Parameters
    ----------
    surface
        Triangle mesh in LPS mm with texture coordinates (U in [0, 2), V in [0, 1]) and the field
        data ``CentrelineLengthMM`` and ``MeanRadiusMM`` that every run writes (a chart is returned
        as it is).
    closed
        V is periodic; default: decided from the mesh (an edge whose V differs by more than a half
        crosses a closed loop's V wrap).
    length_mm, mean_radius_mm
        The chart's scale, for a mesh without that field data.

    Returns
    -------
    WallChart

    Raises
    ------
    InputError
        A mesh without texture coordinates, triangles or the chart's scale.

    Examples
    --------
    >>> from ColonTextureLib import io  # doctest: +SKIP
    >>> chart = wall_chart(io.read_polydata("case1/colon.vtp"))  # doctest: +SKIP
    >>> chart.v_range  # doctest: +SKIP
    (0.0011, 0.9989)
    """
    if isinstance(surface, WallChart):
        return surface
    tcoords = surface.GetPointData().GetTCoords()
    if tcoords is None or tcoords.GetNumberOfComponents() != 2:
        msg = "the surface has no (U, V) texture coordinates; give a colon.vtp written by 'colontexture run'"
        raise InputError(msg)
    try:
        triangles = polydata_triangles(surface)
    except ValueError as error:
        raise InputError(f"the surface is not a triangle mesh: {error}") from error
    if len(triangles) == 0:
        msg = "the surface has no triangles"
        raise InputError(msg)
    length = length_mm if length_mm is not None else field_value(surface, CENTRELINE_LENGTH_MM)
    radius = mean_radius_mm if mean_radius_mm is not None else field_value(surface, MEAN_RADIUS_MM)
    if not (length and radius and length > 0 and radius > 0 and np.isfinite(length + radius)):
        msg = (
            "the surface lacks the field data CentrelineLengthMM and MeanRadiusMM of a colontexture run; "
            "give length_mm and mean_radius_mm"
        )
        raise InputError(msg)
    uv = numpy_support.vtk_to_numpy(tcoords).astype(float)
    if not np.all(np.isfinite(uv)):
        msg = "the surface's texture coordinates hold NaN or infinite values"
        raise InputError(msg)
    normals_array = surface.GetPointData().GetNormals() or surface.GetPointData().GetArray("Normals")
    normals = None if normals_array is None else numpy_support.vtk_to_numpy(normals_array).astype(float)
    if closed is None:
        v = uv[:, 1]
        closed = bool(np.any(np.abs(v[triangles] - v[np.roll(triangles, 1, axis=1)]) > 0.5))
    chart = WallChart(polydata_points(surface), triangles, uv, normals, bool(closed), float(length), float(radius))
    _build_index(chart)
    return chart


# --- the chart's index ------------------------------------------------------------------------------------


def _chart_xy(chart: WallChart) -> np.ndarray:
    return np.column_stack([chart.uv[:, 0] * chart.u_scale_mm, chart.uv[:, 1] * chart.length_mm])


def _periods(chart: WallChart) -> tuple[float, float | None]:
    return 2.0 * chart.u_scale_mm, (chart.length_mm if chart.closed else None)


def _unwrap_about(values: np.ndarray, reference: np.ndarray, period: float | None) -> np.ndarray:
    return values if period is None else reference + wrap(values - reference, period)


def _build_index(chart: WallChart) -> None:
    """Chart elements (plain triangles and pole-fan pieces) binned on a grid, and the 3D search tree."""
    xy = _chart_xy(chart)
    period_x, period_y = _periods(chart)
    tri = chart.triangles
    corner = xy[tri]  # (M, 3, 2)
    corner[:, :, 0] = _unwrap_about(corner[:, :, 0], corner[:, :1, 0], period_x)
    corner[:, :, 1] = _unwrap_about(corner[:, :, 1], corner[:, :1, 1], period_y)
    # poles: U winds once round a triangle's edges, or round a vertex's fan
    u = chart.uv[:, 0]
    edge_du = np.stack([wrap(u[tri[:, (k + 1) % 3]] - u[tri[:, k]], 2.0) for k in range(3)], axis=1)
    triangle_winding = edge_du.sum(axis=1)
    pole_triangles = np.flatnonzero(np.abs(triangle_winding) > POLE_WINDING)
    vertex_winding = np.zeros(len(chart.points))
    for k in range(3):  # the edge opposite each corner, in the triangle's orientation
        np.add.at(vertex_winding, tri[:, k], edge_du[:, (k + 1) % 3])
    in_pole_triangle = np.zeros(len(chart.points), dtype=bool)
    in_pole_triangle[tri[pole_triangles].ravel()] = True
    pole_vertices = np.flatnonzero((np.abs(vertex_winding) > POLE_WINDING) & ~in_pole_triangle)
    fan_triangles = np.flatnonzero(np.isin(tri, pole_vertices).any(axis=1))

    e1, e2 = corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    scale = float(np.median(np.abs(det))) if len(det) else 1.0
    regular = np.ones(len(tri), dtype=bool)
    regular[pole_triangles] = False
    regular[fan_triangles] = False
    regular &= np.abs(det) > 1e-12 * max(scale, 1e-300)
    majority = 1.0 if np.count_nonzero(det[regular] > 0) >= np.count_nonzero(det[regular] < 0) else -1.0

    pieces = _fan_pieces(chart, xy, pole_vertices, fan_triangles, pole_triangles)
    regular_ids = np.flatnonzero(regular)
    piece_first = np.zeros(len(tri), dtype=np.int64)
    piece_first[pieces["triangle"][::-1]] = np.arange(len(pieces["triangle"]))[::-1]  # (pieces come by triangle)
    inverse = np.zeros((len(tri), 2, 2))
    ok = regular_ids
    inverse[ok, 0, 0], inverse[ok, 0, 1] = e2[ok, 1] / det[ok], -e2[ok, 0] / det[ok]
    inverse[ok, 1, 0], inverse[ok, 1, 1] = -e1[ok, 1] / det[ok], e1[ok, 0] / det[ok]

    # element bounding boxes: regular triangles first, then the fan pieces
    lo = np.concatenate([corner[regular_ids].min(axis=1), pieces["lo"]])
    hi = np.concatenate([corner[regular_ids].max(axis=1), pieces["hi"]])
    edges = np.concatenate([e1, e2, corner[:, 2] - corner[:, 1]])
    bin_mm = BIN_EDGES * max(float(np.median(np.linalg.norm(edges, axis=1))), 1e-6)
    y0 = 0.0 if chart.closed else float(xy[:, 1].min()) - bin_mm
    nx = max(1, int(np.ceil(period_x / bin_mm)))
    ny = max(1, int(np.ceil((period_y if chart.closed else float(xy[:, 1].max()) + bin_mm - y0) / bin_mm)))
    bin_x, bin_y = period_x / nx, (period_y / ny if chart.closed else bin_mm)
    ix0, ix1 = np.floor(lo[:, 0] / bin_x).astype(np.int64), np.floor(hi[:, 0] / bin_x).astype(np.int64)
    iy0, iy1 = np.floor((lo[:, 1] - y0) / bin_y).astype(np.int64), np.floor((hi[:, 1] - y0) / bin_y).astype(np.int64)
    if not chart.closed:
        iy0, iy1 = np.clip(iy0, 0, ny - 1), np.clip(iy1, 0, ny - 1)
    span_x, span_y = np.minimum(ix1 - ix0 + 1, nx), iy1 - iy0 + 1
    if chart.closed:
        span_y = np.minimum(span_y, ny)
    count = span_x * span_y
    element = np.repeat(np.arange(len(lo)), count)
    offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    bx = np.mod(ix0[element] + offset % span_x[element], nx)
    by = iy0[element] + offset // span_x[element]
    by = np.mod(by, ny) if chart.closed else by
    key = by * nx + bx
    order = np.argsort(key, kind="stable")
    starts = np.searchsorted(key[order], np.arange(nx * ny + 1))

    chart._index.update(
        corner=corner,
        inverse=inverse,
        majority=majority,
        regular_ids=regular_ids,
        pieces=pieces,
        bins=(nx, ny, bin_x, bin_y, y0),
        bin_elements=element[order],
        bin_starts=starts,
        oriented=np.sign(det) == majority,
        pole_triangles=pole_triangles,
        pole_vertices=pole_vertices,
        piece_first=piece_first,
        piece_count=np.bincount(pieces["triangle"], minlength=len(tri)),
    )


def _fan_pieces(chart, xy, pole_vertices, fan_triangles, pole_triangles) -> dict:
    """The pole fans' pieces ``(pole, a, b)``: the triangle, the pole's barycentric weights in it,
    the corners a and b, and the chart coordinates (x of a and b unwrapped together, y of a, b, pole)."""
    tri = chart.triangles
    period_x, period_y = _periods(chart)
    rows = []  # (triangle, corner of a, corner of b, pole weights)
    is_pole = np.zeros(len(chart.points), dtype=bool)
    is_pole[pole_vertices] = True
    for t in fan_triangles:
        corners = np.flatnonzero(is_pole[tri[t]])
        k = int(corners[0])  # (a triangle with two pole vertices is rare: the first is its pole)
        weights = np.zeros(3)
        weights[k] = 1.0
        rows.append((t, (k + 1) % 3, (k + 2) % 3, weights))
    for t in pole_triangles:
        phase = np.exp(1j * np.pi * chart.uv[tri[t], 0])
        # sum w_k exp(i pi U_k) = 0 with w_0 = 1 - w_1 - w_2: two real equations for w_1, w_2
        a = np.array([[(phase[1] - phase[0]).real, (phase[2] - phase[0]).real],
                      [(phase[1] - phase[0]).imag, (phase[2] - phase[0]).imag]])  # fmt: skip
        try:
            w12 = np.linalg.solve(a, -np.array([phase[0].real, phase[0].imag]))
        except np.linalg.LinAlgError:
            w12 = np.array([1.0, 1.0]) / 3.0
        weights = np.clip(np.array([1.0 - w12.sum(), w12[0], w12[1]]), 0.0, 1.0)
        weights /= weights.sum()
        for k in range(3):
            rows.append((t, k, (k + 1) % 3, weights))
    if not rows:
        empty = np.zeros((0, 2))
        return {"triangle": np.zeros(0, dtype=np.int64), "a": np.zeros(0, dtype=np.int64),
                "b": np.zeros(0, dtype=np.int64), "pole": np.zeros((0, 3)), "xa": np.zeros(0), "xb": np.zeros(0),
                "ya": np.zeros(0), "yb": np.zeros(0), "yp": np.zeros(0), "lo": empty, "hi": empty}  # fmt: skip
    triangle = np.array([r[0] for r in rows], dtype=np.int64)
    ka = np.array([r[1] for r in rows], dtype=np.int64)
    kb = np.array([r[2] for r in rows], dtype=np.int64)
    pole = np.array([r[3] for r in rows])
    va, vb = tri[triangle, ka], tri[triangle, kb]
    xa, xb = xy[va, 0], xy[vb, 0]
    xb = xa + wrap(xb - xa, period_x)
    ya, yb = xy[va, 1], _unwrap_about(xy[vb, 1], xy[va, 1], period_y)
    corner_y = _unwrap_about(xy[tri[triangle], 1], xy[va, 1][:, None], period_y)
    yp = np.sum(pole * corner_y, axis=1)
    lo = np.column_stack([np.minimum(xa, xb), np.minimum.reduce([ya, yb, yp])])
    hi = np.column_stack([np.maximum(xa, xb), np.maximum.reduce([ya, yb, yp])])
    return {"triangle": triangle, "a": ka, "b": kb, "pole": pole, "xa": xa, "xb": xb, "ya": ya, "yb": yb,
            "yp": yp, "lo": lo, "hi": hi}  # fmt: skip


def _uv_at(chart: WallChart, triangle_ids: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
    """(U, V) of barycentric points: U unwrapped within the triangle; in a pole fan, the fan map inverted."""
    tri = chart.triangles[np.maximum(triangle_ids, 0)]
    u, v = chart.uv[tri, 0], chart.uv[tri, 1]
    u = u[:, :1] + wrap(u - u[:, :1], 2.0)
    if chart.closed:
        v = v[:, :1] + wrap(v - v[:, :1], 1.0)
    out = np.column_stack([np.sum(u * barycentric, axis=1), np.sum(v * barycentric, axis=1)])
    pieces = chart._index["pieces"]
    if len(pieces["triangle"]):
        out = _fan_uv(chart, triangle_ids, barycentric, out, pieces)
    out[:, 0] = np.mod(out[:, 0], 2.0)
    if chart.closed:
        out[:, 1] = np.mod(out[:, 1], 1.0)
    out[triangle_ids < 0] = np.nan
    return out


def _fan_uv(chart, triangle_ids, barycentric, out, pieces) -> np.ndarray:
    """Inside a pole fan's triangle, (U, V) by the fan map: the point ``(1 - s) pole + s ((1 - t) a + t b)``
    has U from a to b by t and V from the pole's to the edge's by s (of a pole triangle's three pieces,
    the one whose s and t fit)."""
    first, count = chart._index["piece_first"], chart._index["piece_count"]
    query = np.flatnonzero((triangle_ids >= 0) & (count[np.maximum(triangle_ids, 0)] > 0))
    if not query.size:
        return out
    n = count[triangle_ids[query]]
    pair_query = np.repeat(query, n)
    piece = np.repeat(first[triangle_ids[query]], n) + np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    w = barycentric[pair_query]
    pole = pieces["pole"][piece]
    ka, kb = pieces["a"][piece], pieces["b"][piece]
    kc = 3 - ka - kb
    rows = np.arange(len(piece))
    pole_c = pole[rows, kc]
    s = np.where(pole_c > 1e-12, 1.0 - w[rows, kc] / np.maximum(pole_c, 1e-12), w[rows, ka] + w[rows, kb])
    rest = w - (1.0 - s)[:, None] * pole
    rest_a, rest_b = rest[rows, ka], rest[rows, kb]
    t = rest_b / np.where(np.abs(rest_a + rest_b) > 1e-300, rest_a + rest_b, 1.0)
    misfit = np.maximum(-rest_a, 0) + np.maximum(-rest_b, 0) + np.maximum(-s, 0) + np.maximum(s - 1, 0)
    order = np.lexsort((misfit, pair_query))
    pick = order[np.r_[True, pair_query[order][1:] != pair_query[order][:-1]]]
    index, s, t = piece[pick], s[pick], np.clip(t[pick], 0.0, 1.0)
    x = pieces["xa"][index] + t * (pieces["xb"][index] - pieces["xa"][index])
    yq = pieces["ya"][index] + t * (pieces["yb"][index] - pieces["ya"][index])
    y = pieces["yp"][index] + s * (yq - pieces["yp"][index])
    out[pair_query[pick]] = np.column_stack([x / chart.u_scale_mm, y / chart.length_mm])
    return out


# --- (U, V) -> the wall -------------------------------------------------------------------------------------


def uv_to_lps(surface: vtk.vtkPolyData | WallChart, uv, *, nearest: bool = False, chunk: int = 200_000) -> WallPoints:
    """The wall points whose texture coordinate is ``uv``, found through the chart.

    Parameters
    ----------
    surface
        The textured surface (``colon.vtp``) or its :class:`WallChart`.
    uv
        ``(N, 2)`` (U, V); U is taken modulo 2 (and V modulo 1 on a closed loop).
    nearest
        Where no triangle covers a (U, V) (beyond a cap's pole, outside [0, 1]), take the chart's
        nearest vertex instead of NaN (``covering`` stays 0 there).
    chunk
        Queries handled at once (bounds the memory).

    Returns
    -------
    WallPoints
        ``points`` (LPS mm), ``triangle_ids``, ``barycentric`` and ``covering`` (how many chart
        triangles cover each (U, V); one of several is taken: of the chart's majority orientation,
        the one the point lies deepest in).

    Examples
    --------
    >>> chart = wall_chart(io.read_polydata("case1/colon.vtp"))  # doctest: +SKIP
    >>> points, triangles, weights, covering = uv_to_lps(chart, [[0.5, 0.3]])  # doctest: +SKIP
    """
    chart = wall_chart(surface)
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    n = len(uv)
    triangle_ids = np.full(n, -1, dtype=np.int64)
    barycentric = np.full((n, 3), np.nan)
    covering = np.zeros(n, dtype=np.int64)
    finite = np.all(np.isfinite(uv), axis=1)
    for start in range(0, n, chunk):
        rows = np.arange(start, min(start + chunk, n))
        rows = rows[finite[rows]]
        t, w, c = _cover(chart, uv[rows])
        triangle_ids[rows], barycentric[rows], covering[rows] = t, w, c
    if nearest:
        missing = np.flatnonzero((triangle_ids < 0) & finite)
        if missing.size:
            triangle_ids[missing], barycentric[missing] = _nearest_vertex(chart, uv[missing])
    points = chart.interpolate(chart.points, triangle_ids, np.nan_to_num(barycentric))
    return WallPoints(points, triangle_ids, barycentric, covering)


def _query_xy(chart: WallChart, uv: np.ndarray) -> np.ndarray:
    x = np.mod(uv[:, 0], 2.0) * chart.u_scale_mm
    y = (np.mod(uv[:, 1], 1.0) if chart.closed else uv[:, 1]) * chart.length_mm
    return np.column_stack([x, y])


def _cover(chart: WallChart, uv: np.ndarray):
    """Triangle, barycentric weights and covering count of chart points (one chunk)."""
    index = chart._index
    nx, ny, bin_x, bin_y, y0 = index["bins"]
    xy = _query_xy(chart, uv)
    ix = np.clip(np.floor(xy[:, 0] / bin_x).astype(np.int64), 0, nx - 1)
    iy = np.floor((xy[:, 1] - y0) / bin_y).astype(np.int64)
    iy = np.mod(iy, ny) if chart.closed else iy
    valid = (iy >= 0) & (iy < ny)
    key = np.where(valid, iy * nx + ix, 0)
    starts, stops = index["bin_starts"][key], index["bin_starts"][key + 1]
    count = np.where(valid, stops - starts, 0)
    query = np.repeat(np.arange(len(uv)), count)
    slot = np.repeat(starts, count) + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    element = index["bin_elements"][slot]
    n_regular = len(index["regular_ids"])
    triangle = np.empty(len(element), dtype=np.int64)
    weights = np.empty((len(element), 3))
    depth = np.empty(len(element))
    oriented = np.ones(len(element), dtype=bool)
    plain = element < n_regular
    t, w = _regular_weights(chart, index["regular_ids"][element[plain]], xy[query[plain]])
    triangle[plain], weights[plain], depth[plain] = t, w, w.min(axis=1)
    oriented[plain] = index["oriented"][t]
    fan = ~plain
    t, w, d = _fan_weights(chart, element[fan] - n_regular, xy[query[fan]])
    triangle[fan], weights[fan], depth[fan] = t, w, d
    inside = depth >= -INSIDE_TOLERANCE
    query, triangle, weights, depth, oriented = (a[inside] for a in (query, triangle, weights, depth, oriented))
    covering = np.bincount(query, minlength=len(uv))
    # the pick: majority orientation first, then the deepest inside
    order = np.lexsort((-depth, ~oriented, query))
    first = order[np.r_[True, query[order][1:] != query[order][:-1]]] if len(order) else order
    out_t = np.full(len(uv), -1, dtype=np.int64)
    out_w = np.full((len(uv), 3), np.nan)
    out_t[query[first]] = triangle[first]
    out_w[query[first]] = weights[first]
    return out_t, out_w, covering


def _regular_weights(chart: WallChart, triangles: np.ndarray, xy: np.ndarray):
    index = chart._index
    period_x, period_y = _periods(chart)
    corner = index["corner"][triangles]
    x = _unwrap_about(xy[:, 0], corner[:, 0, 0], period_x)
    y = _unwrap_about(xy[:, 1], corner[:, 0, 1], period_y)
    d = np.column_stack([x - corner[:, 0, 0], y - corner[:, 0, 1]])
    inverse = index["inverse"][triangles]
    w1 = inverse[:, 0, 0] * d[:, 0] + inverse[:, 0, 1] * d[:, 1]
    w2 = inverse[:, 1, 0] * d[:, 0] + inverse[:, 1, 1] * d[:, 1]
    return triangles, np.column_stack([1.0 - w1 - w2, w1, w2])


def _fan_weights(chart: WallChart, pieces_index: np.ndarray, xy: np.ndarray):
    """Fan pieces: ``t`` along the edge ab by x, ``s`` from the pole to the edge by y; weights in the triangle."""
    p = chart._index["pieces"]
    period_x, period_y = _periods(chart)
    xa, xb, ya, yb, yp = (p[k][pieces_index] for k in ("xa", "xb", "ya", "yb", "yp"))
    x = _unwrap_about(xy[:, 0], xa, period_x)
    y = _unwrap_about(xy[:, 1], ya, period_y)
    width = xb - xa
    t = (x - xa) / np.where(np.abs(width) > 1e-12, width, np.nan)
    yq = ya + t * (yb - ya)
    height = yq - yp
    s = (y - yp) / np.where(np.abs(height) > 1e-12, height, np.nan)
    pole = p["pole"][pieces_index]
    rows = np.arange(len(pieces_index))
    weights = (1.0 - s)[:, None] * pole
    weights[rows, p["a"][pieces_index]] += s * (1.0 - t)
    weights[rows, p["b"][pieces_index]] += s * t
    depth = np.nan_to_num(np.minimum.reduce([t, 1.0 - t, s, 1.0 - s]), nan=-1.0)
    return p["triangle"][pieces_index], np.nan_to_num(weights), depth


def _nearest_vertex(chart: WallChart, uv: np.ndarray):
    """The chart's nearest vertex to each (U, V) (periodic in U), as a triangle corner."""
    tree = chart._index.get("vertex_tree")
    xy = _chart_xy(chart)
    period_x, _ = _periods(chart)
    if tree is None:
        shift = np.array([period_x, 0.0])
        tree = cKDTree(np.vstack([xy - shift, xy, xy + shift]))
        chart._index["vertex_tree"] = tree
    _, hit = tree.query(_query_xy(chart, uv), workers=-1)
    vertex = hit % len(xy)
    first = chart._index.get("vertex_triangle")
    if first is None:
        first = np.full(len(xy), -1, dtype=np.int64)
        first[chart.triangles[::-1].ravel()] = np.repeat(np.arange(len(chart.triangles))[::-1], 3)
        chart._index["vertex_triangle"] = first
    triangles = first[vertex]
    weights = (chart.triangles[triangles] == vertex[:, None]).astype(float)
    return triangles, weights


# --- the wall -> (U, V) -----------------------------------------------------------------------------------


class WallUV(NamedTuple):
    """(U, V) of the wall points closest to queries, and how far each query was from the wall."""

    uv: np.ndarray
    distance_mm: np.ndarray


def lps_to_uv(surface: vtk.vtkPolyData | WallChart, points) -> WallUV:
    """(U, V) of the wall point closest to each LPS point, and the distance to it.

    Parameters
    ----------
    surface
        The textured surface (``colon.vtp``) or its :class:`WallChart`.
    points
        ``(N, 3)`` LPS mm.

    Returns
    -------
    WallUV
        ``uv`` ``(N, 2)`` and ``distance_mm`` ``(N,)`` (0 on the wall).

    Examples
    --------
    >>> uv, distance = lps_to_uv(chart, [[12.0, -40.5, 103.2]])  # doctest: +SKIP
    """
    chart = wall_chart(surface)
    closest = closest_wall_points(chart, points)
    return WallUV(chart.uv_at(closest.triangle_ids, closest.barycentric), closest.distance_mm)


class ClosestPoints(NamedTuple):
    """The closest wall points: position, triangle, barycentric weights, distance (mm)."""

    points: np.ndarray
    triangle_ids: np.ndarray
    barycentric: np.ndarray
    distance_mm: np.ndarray


def _search_tree(chart: WallChart):
    """A tree of representative points: every point of a triangle lies within ``reach`` of one of its own.

    Triangles larger than the usual are represented by the centroids of a subdivision, so the
    reach stays that of the usual triangle and a query needs few candidates.
    """
    if "search" in chart._index:
        return chart._index["search"]
    corner = chart.points[chart.triangles]
    centroid = corner.mean(axis=1)
    radius = np.linalg.norm(corner - centroid[:, None], axis=2).max(axis=1)
    reach = max(float(np.percentile(radius, 90)), 1e-6)
    representatives, owners = [centroid[radius <= reach]], [np.flatnonzero(radius <= reach)]
    big = np.flatnonzero(radius > reach)
    if big.size:
        n = np.ceil(radius[big] / reach).astype(int)
        for level in np.unique(n):  # barycentric grid of level x level sub-triangles' centroids
            ids = big[n == level]
            i, j = np.meshgrid(np.arange(level), np.arange(level), indexing="ij")
            keep = i + j < level
            a = np.column_stack([i[keep] + 1 / 3, j[keep] + 1 / 3]) / level
            b = np.column_stack([i[keep & (i + j < level - 1)] + 2 / 3, j[keep & (i + j < level - 1)] + 2 / 3]) / level
            w = np.vstack([a, b])
            w = np.column_stack([1 - w.sum(axis=1), w])
            pts = np.einsum("sk,tkd->tsd", w, corner[ids]).reshape(-1, 3)
            representatives.append(pts)
            owners.append(np.repeat(ids, len(w)))
    tree = cKDTree(np.vstack(representatives))
    normal = np.cross(corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    chart._index["face_normals"] = np.where(length > 0, normal / np.maximum(length, 1e-300), 0.0)  # 0: always tested
    chart._index["search"] = (tree, np.concatenate(owners), reach * 1.0001)
    return chart._index["search"]


def closest_wall_points(surface: vtk.vtkPolyData | WallChart, points, *, chunk: int = 100_000) -> ClosestPoints:
    """The exact closest point on the mesh to each query (vectorised; the candidates grow until the
    nearest not yet tested must be farther than the best found).

    Parameters
    ----------
    surface
        The textured surface or its :class:`WallChart`.
    points
        ``(N, 3)`` LPS mm.
    chunk
        Queries handled at once (bounds the memory).

    Returns
    -------
    ClosestPoints
    """
    chart = wall_chart(surface)
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if not np.all(np.isfinite(points)):
        msg = "the points hold NaN or infinite coordinates"
        raise InputError(msg)
    tree, owner, reach = _search_tree(chart)
    n = len(points)
    best_t = np.zeros(n, dtype=np.int64)
    best_w = np.zeros((n, 3))
    best_d = np.full(n, np.inf)
    for start in range(0, n, chunk):
        rows = np.arange(start, min(start + chunk, n))
        tested, k = 0, FIRST_CANDIDATES
        while rows.size:
            k = min(k, tree.n)
            # a triangle can only be closer than the best so far when one of its representatives lies within
            # the best plus the reach: later rounds ask the tree for those only (the rest come back infinite)
            distance, candidate = _bounded_query(tree, points[rows], k, None if tested == 0 else best_d[rows] + reach)
            if tested == 0:  # the first round: every candidate, as a dense block
                query, triangle = np.repeat(rows, k), owner[candidate.ravel()]
            else:  # later rounds: the new candidates whose two lower bounds (representative less the reach,
                # the triangle's plane) are below the best so far
                r, c = np.nonzero(distance[:, tested:] - reach < best_d[rows][:, None] - CLOSEST_TOLERANCE_MM)
                query, triangle = rows[r], owner[candidate[r, c + tested]]
                plane = np.abs(np.einsum("ij,ij->i", points[query] - chart.points[chart.triangles[triangle, 0]],
                                         chart._index["face_normals"][triangle]))  # fmt: skip
                keep = plane < best_d[query] - CLOSEST_TOLERANCE_MM
                query, triangle = query[keep], triangle[keep]
            w, d = _closest_on_triangles(chart, triangle, points[query])
            if tested == 0:
                pick = np.argmin(d.reshape(len(rows), k), axis=1)
                first = np.arange(len(rows)) * k + pick
            else:
                order = np.lexsort((d, query))
                first = order[np.r_[True, query[order][1:] != query[order][:-1]]] if len(order) else order
            q, d, t, w = query[first], d[first], triangle[first], w[first]
            better = d < best_d[q]
            best_d[q[better]], best_t[q[better]], best_w[q[better]] = d[better], t[better], w[better]
            # exact once no untested triangle can be closer: every representative within the best plus the
            # reach has been tested (the k-th is beyond that)
            beyond = np.maximum(distance[:, -1] - reach, 0.0)
            rows = rows[(beyond < best_d[rows] - CLOSEST_TOLERANCE_MM) & (k < tree.n)]
            tested, k = k, k * LATER_ROUND_FACTOR
    closest = chart.interpolate(chart.points, best_t, best_w)
    return ClosestPoints(closest, best_t, best_w, best_d)


def _bounded_query(tree: cKDTree, points: np.ndarray, k: int, bounds: np.ndarray | None, groups: int = 4):
    """The k nearest representatives (``(n, k)`` distances and indices), only those within each point's
    bound (the rest infinite): the points go to the tree in groups of similar bound."""
    if bounds is None or len(points) < 4 * groups:
        bound = np.inf if bounds is None else float(np.max(bounds))
        distance, index = tree.query(points, k=k, workers=-1, distance_upper_bound=bound)
        return distance.reshape(len(points), k), index.reshape(len(points), k)
    distance = np.empty((len(points), k))
    index = np.empty((len(points), k), dtype=np.int64)
    order = np.argsort(bounds)
    for part in np.array_split(order, groups):
        d, i = tree.query(points[part], k=k, workers=-1, distance_upper_bound=float(bounds[part[-1]]))
        distance[part], index[part] = d.reshape(len(part), k), i.reshape(len(part), k)
    return distance, index


def _closest_on_triangles(chart: WallChart, triangles: np.ndarray, p: np.ndarray):
    """Barycentric weights of the closest point of each triangle to each point, and the distance
    (Ericson, Real-Time Collision Detection 5.1.5, by Voronoi region, vectorised)."""
    corner = chart.points[chart.triangles[triangles]]
    a, b, c = corner[:, 0], corner[:, 1], corner[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denominator = va + vb + vc
        v = np.where(denominator != 0, vb / denominator, 1 / 3)
        w = np.where(denominator != 0, vc / denominator, 1 / 3)
        weights = np.column_stack([1 - v - w, v, w])  # inside the face
        edge_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        weights[edge_bc] = np.column_stack([np.zeros_like(t), 1 - t, t])[edge_bc]
        edge_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t = d2 / (d2 - d6)
        weights[edge_ac] = np.column_stack([1 - t, np.zeros_like(t), t])[edge_ac]
        edge_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t = d1 / (d1 - d3)
        weights[edge_ab] = np.column_stack([1 - t, t, np.zeros_like(t)])[edge_ab]
    weights[(d6 >= 0) & (d5 <= d6)] = (0.0, 0.0, 1.0)
    weights[(d3 >= 0) & (d4 <= d3)] = (0.0, 1.0, 0.0)
    weights[(d1 <= 0) & (d2 <= 0)] = (1.0, 0.0, 0.0)
    weights = np.nan_to_num(weights, nan=1 / 3)
    foot = a + weights[:, 1:2] * ab + weights[:, 2:3] * ac
    return weights, np.linalg.norm(p - foot, axis=1)


def arc_length_mm(chart: WallChart, uv) -> np.ndarray:
    """Distance along the centreline from the rectum end of the wall points with these (U, V): V x L."""
    return np.asarray(uv, dtype=float).reshape(-1, 2)[:, 1] * chart.length_mm


# --- the centreline of a run --------------------------------------------------------------------------------


def read_centreline(polydata: vtk.vtkPolyData):
    """A run's ``centreline.vtp`` (points, ``ArcLength``, ``Heading``, ``Up``) as a
    :class:`~ColonTextureLib.stages.centreline.Centreline`.

    Raises
    ------
    InputError
        A polyline without those arrays.
    """
    from .stages.centreline import Centreline  # (heavy: the centreline stage loads SimpleITK)

    data = polydata.GetPointData()
    arrays = {name: data.GetArray(name) for name in ("ArcLength", "Heading", "Up")}
    missing = [name for name, array in arrays.items() if array is None]
    if missing or polydata.GetNumberOfPoints() < 2:
        msg = f"the centreline lacks {', '.join(missing) or 'points'}; give a centreline.vtp written by a run"
        raise InputError(msg)
    points = polydata_points(polydata)
    arc = numpy_support.vtk_to_numpy(arrays["ArcLength"]).astype(float)
    closed = False
    lines = polydata.GetLines()
    if lines is not None and lines.GetNumberOfCells() == 1:
        ids = numpy_support.vtk_to_numpy(lines.GetConnectivityArray())
        closed = len(ids) > 2 and ids[0] == ids[-1]
    length = float(arc[-1] + np.linalg.norm(points[0] - points[-1])) if closed else float(arc[-1])
    heading = numpy_support.vtk_to_numpy(arrays["Heading"]).astype(float)
    up = numpy_support.vtk_to_numpy(arrays["Up"]).astype(float)
    return Centreline(points, arc, heading, up, closed, length)


def camera_towards(chart: WallChart, centreline, uv, *, back_mm: float | None = None):
    """An endoscope's camera looking at the wall point of ``uv`` from the centreline.

    The camera stands on the centreline ``back_mm`` (default: one mean radius) before the point's
    arc length (towards the rectum), looks at the wall point, with the centreline's heading up.
    This is what a 3D view jumps to when a point is chosen in the unfolded image.

    Parameters
    ----------
    chart
        The wall (:func:`wall_chart`).
    centreline
        The run's :class:`~ColonTextureLib.stages.centreline.Centreline` (:func:`read_centreline`).
    uv
        One (U, V).
    back_mm
        How far before the point the camera stands.

    Returns
    -------
    position, focal_point, view_up
        LPS mm (the view-up a unit vector).
    """
    back = chart.mean_radius_mm if back_mm is None else float(back_mm)
    wall = uv_to_lps(chart, np.asarray(uv, dtype=float).reshape(1, 2), nearest=True)
    s = float(np.asarray(uv, dtype=float).reshape(2)[1]) * centreline.length
    s = s - back if centreline.closed else max(s - back, 0.0)
    position, heading, _ = centreline.frame_at(s)
    return position[0], wall.points[0], heading[0]


# --- the unfolded image (virtual dissection) --------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class UnfoldedImage:
    """The colon wall laid out flat at one fixed scale.

    Pixel ``(row, column)`` has its centre at ``x = (column + 0.5) * pixel_mm`` (mm around the colon at
    the mean circumference, from U = 0) and ``y = (row + 0.5) * pixel_mm`` (mm along the centreline
    from V = 0, the rectum, in row 0), so ``U = x / u_scale_mm`` and ``V = y / v_scale_mm``.

    Attributes
    ----------
    values
        ``(rows, columns)`` float32: the CT in HU (``content`` ``ct-max`` / ``ct-mean``) or the relief's
        shading in [0, 1] (``relief``).
    content
        What the values are.
    pixel_mm, u_scale_mm, v_scale_mm
        The scale: pixel size, mm per unit of U (pi r_mean) and of V (the centreline length).
    points
        ``(rows, columns, 3)`` float32 LPS wall point of each pixel.
    covered
        ``(rows, columns)`` whether a chart triangle covers the pixel's (U, V) (else the chart's nearest
        vertex, beyond a cap's pole, was taken).
    stretch_around, stretch_along
        ``(rows,)`` local stretch of the wall against the image's scale, per row: mm of wall per mm of
        image around (the row's circumference over the mean) and along.
    depth_mm, projection
        For CT content: the depth into the wall the CT was projected over, and how (max or mean).
    closed
        A closed loop (V wraps).
    """

    values: np.ndarray
    content: str
    pixel_mm: float
    u_scale_mm: float
    v_scale_mm: float
    points: np.ndarray
    covered: np.ndarray
    stretch_around: np.ndarray
    stretch_along: np.ndarray
    depth_mm: float | None = None
    projection: str | None = None
    closed: bool = False

    @property
    def shape(self) -> tuple[int, int]:
        return self.values.shape

    def uv_to_physical(self, uv) -> np.ndarray:
        """``(N, 2)`` (U, V) -> ``(N, 2)`` image mm (x around, y along)."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        return np.column_stack([np.mod(uv[:, 0], 2.0) * self.u_scale_mm, uv[:, 1] * self.v_scale_mm])

    def physical_to_uv(self, xy) -> np.ndarray:
        """``(N, 2)`` image mm (x around, y along) -> ``(N, 2)`` (U, V)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        return np.column_stack([np.mod(xy[:, 0] / self.u_scale_mm, 2.0), xy[:, 1] / self.v_scale_mm])

    def uv_to_pixel(self, uv) -> np.ndarray:
        """``(N, 2)`` (U, V) -> ``(N, 2)`` continuous (row, column), pixel centres at whole numbers."""
        xy = self.uv_to_physical(uv)
        return np.column_stack([xy[:, 1] / self.pixel_mm - 0.5, xy[:, 0] / self.pixel_mm - 0.5])

    def pixel_to_uv(self, rows_columns) -> np.ndarray:
        """``(N, 2)`` (row, column) -> ``(N, 2)`` (U, V)."""
        rc = np.asarray(rows_columns, dtype=float).reshape(-1, 2)
        return self.physical_to_uv(np.column_stack([(rc[:, 1] + 0.5), (rc[:, 0] + 0.5)]) * self.pixel_mm)

    def key_values(self) -> dict[str, str]:
        """The header fields of the NRRD: the map from pixel to (U, V) and what the pixels hold."""
        fields = {
            "colontexture_content": self.content,
            "colontexture_pixel_mm": f"{self.pixel_mm:.9g}",
            "colontexture_u_scale_mm": f"{self.u_scale_mm:.9g}",
            "colontexture_v_scale_mm": f"{self.v_scale_mm:.9g}",
            "colontexture_pixel_to_uv": (
                "U = x / colontexture_u_scale_mm (mod 2), V = y / colontexture_v_scale_mm, where (x, y) are the "
                "pixel centre's physical coordinates in mm: x around the colon at the mean circumference from "
                "U = 0, y along the centreline from the rectum (V = 0)"
            ),
            "colontexture_closed": "true" if self.closed else "false",
        }
        if self.depth_mm is not None:
            fields["colontexture_ct_depth_mm"] = f"{self.depth_mm:.9g}"
            fields["colontexture_ct_projection"] = str(self.projection)
        return fields


def _pixel_uv(chart: WallChart, pixel_mm: float) -> tuple[np.ndarray, int, int]:
    columns = int(np.ceil(2.0 * chart.u_scale_mm / pixel_mm - 1e-9))
    rows = int(np.ceil(chart.length_mm / pixel_mm - 1e-9))
    x = (np.arange(columns) + 0.5) * pixel_mm
    y = (np.arange(rows) + 0.5) * pixel_mm
    uu, vv = np.meshgrid(x / chart.u_scale_mm, y / chart.length_mm)
    return np.column_stack([np.mod(uu.ravel(), 2.0), vv.ravel()]), rows, columns


def _stretch(points: np.ndarray, pixel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Per row: mean 3D step between neighbouring pixels around and along, over the pixel size."""
    around = np.linalg.norm(np.diff(points, axis=1), axis=2) / pixel_mm
    along = np.linalg.norm(np.diff(points, axis=0), axis=2) / pixel_mm
    with np.errstate(invalid="ignore"):
        row_around = np.nanmedian(around, axis=1) if around.size else np.ones(points.shape[0])
        row_along = np.nanmedian(along, axis=1) if along.size else np.ones(points.shape[0])
    row_along = np.append(row_along, row_along[-1:]) if len(row_along) else np.ones(points.shape[0])
    return row_around.astype(np.float32), row_along.astype(np.float32)


def unfold(
    surface: vtk.vtkPolyData | WallChart,
    *,
    centreline=None,
    ct=None,
    pixel_mm: float = PIXEL_MM,
    depth_mm: float = DEPTH_MM,
    projection: str = "max",
    max_pixels: int = 40_000_000,
) -> UnfoldedImage:
    """The virtual dissection: the wall laid out flat, columns around the colon, rows along it.

    One column is ``pixel_mm`` of wall at the mean circumference (U x pi x r_mean) and one row
    ``pixel_mm`` along the centreline (V x L), rectum in row 0; where the wall is wider or narrower
    than the mean, or longer than the centreline, :attr:`UnfoldedImage.stretch_around` and
    ``stretch_along`` say by how much.

    Parameters
    ----------
    surface
        The textured surface (``colon.vtp``) or its :class:`WallChart`.
    centreline
        The run's centreline (``vtkPolyData`` of ``centreline.vtp`` or a ``Centreline``); the relief
        is lit from it.
    ct
        The CT the run came from (a SimpleITK image, or ``(array [z, y, x], ImageGeometry)``): each pixel
        shows the CT sampled on the wall along the normal, from the wall ``depth_mm`` into it, projected by
        ``projection``. Without it, the relief: the wall shaded by a light on the centreline one mean
        radius before the pixel's place (towards the rectum), so folds and polyps stand out.
    pixel_mm
        Pixel size in mm.
    depth_mm
        CT only: how deep into the wall to sample (mm).
    projection
        CT only: ``max`` (tagged residue, calcium and bright markers stand out) or ``mean``.
    max_pixels
        Refuse an image larger than this (a too-small ``pixel_mm``).

    Returns
    -------
    UnfoldedImage

    Raises
    ------
    InputError
        Bad parameters, or a CT that does not cover the wall.

    Examples
    --------
    >>> colon, line = io.read_polydata("case1/colon.vtp"), io.read_polydata("case1/centreline.vtp")  # doctest: +SKIP
    >>> image = unfold(colon, centreline=line)  # doctest: +SKIP
    >>> image.values.shape  # doctest: +SKIP
    (2104, 240)
    """
    chart = wall_chart(surface)
    if not (np.isfinite(pixel_mm) and 0.05 <= pixel_mm <= 20.0):
        msg = f"the pixel size must be between 0.05 and 20 mm, got {pixel_mm}"
        raise InputError(msg)
    if not (np.isfinite(depth_mm) and 0.0 <= depth_mm <= 30.0):
        msg = f"the depth into the wall must be between 0 and 30 mm, got {depth_mm}"
        raise InputError(msg)
    if projection not in ("max", "mean"):
        msg = f"the projection must be 'max' or 'mean', got {projection!r}"
        raise InputError(msg)
    columns = int(np.ceil(2.0 * chart.u_scale_mm / pixel_mm))
    rows = int(np.ceil(chart.length_mm / pixel_mm))
    if rows * columns > max_pixels:
        msg = (
            f"an unfolded image of {columns} x {rows} pixels at {pixel_mm} mm is too large; choose a larger pixel size"
        )
        raise InputError(msg)
    uv, rows, columns = _pixel_uv(chart, pixel_mm)
    wall = uv_to_lps(chart, uv, nearest=True)
    points = wall.points
    normals = chart.normals_at(wall.triangle_ids, wall.barycentric)
    if ct is not None:
        values = _ct_on_wall(ct, points, normals, depth_mm, projection)
        content = f"ct-{projection}"
    else:
        if centreline is None:
            msg = "the relief is lit from the centreline: give centreline= (or a CT)"
            raise InputError(msg)
        values = _relief(chart, centreline, points, normals, uv[:, 1])
        content = "relief"
    grid = points.reshape(rows, columns, 3)
    around, along = _stretch(grid, pixel_mm)
    return UnfoldedImage(
        values=values.reshape(rows, columns).astype(np.float32),
        content=content,
        pixel_mm=float(pixel_mm),
        u_scale_mm=chart.u_scale_mm,
        v_scale_mm=chart.length_mm,
        points=grid.astype(np.float32),
        covered=(wall.covering > 0).reshape(rows, columns),
        stretch_around=around,
        stretch_along=along,
        depth_mm=float(depth_mm) if ct is not None else None,
        projection=projection if ct is not None else None,
        closed=chart.closed,
    )


AMBIENT = 0.15  # relief: the share of light every pixel gets


def _relief(chart: WallChart, centreline, points: np.ndarray, normals: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Lambert shading of the wall by a light on the centreline one mean radius before each point."""
    if isinstance(centreline, vtk.vtkPolyData):
        centreline = read_centreline(centreline)
    s = v * centreline.length - chart.mean_radius_mm
    s = np.mod(s, centreline.length) if centreline.closed else np.clip(s, 0.0, centreline.length)
    light, _, _ = centreline.frame_at(s)
    direction = light - points
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-9)
    lambert = np.clip(np.einsum("ij,ij->i", normals, direction), 0.0, 1.0)
    return AMBIENT + (1.0 - AMBIENT) * lambert


def _ct_on_wall(ct, points: np.ndarray, normals: np.ndarray, depth_mm: float, projection: str) -> np.ndarray:
    """The CT sampled (trilinear) from the wall into it along the normal, max or mean over the depth."""
    if isinstance(ct, tuple):
        array, geometry = ct
    else:
        from .io import image_to_array  # (heavy: SimpleITK, only for a CT image)

        array, geometry = image_to_array(ct)
    if array.ndim != 3:
        msg = f"the CT must be a 3D image, got {array.ndim} dimensions"
        raise InputError(msg)
    geometry = geometry if isinstance(geometry, ImageGeometry) else ImageGeometry(**geometry)
    depths = np.linspace(0.0, depth_mm, max(2, int(np.ceil(depth_mm / SAMPLE_STEP_MM)) + 1))
    out = np.empty(len(points), dtype=np.float32)
    outside = 0
    background = float(np.min(array))  # (a pixel whose samples all lie outside the CT)
    # in index space: the sample at depth d is the wall point's index less d times the normal's index step
    # (normals point into the lumen, the samples go into the wall)
    step = (geometry.direction_matrix.T @ np.eye(3) / np.asarray(geometry.spacing)[:, None])[::-1]  # LPS -> zyx
    chunk = max(1, 2_000_000 // len(depths))
    for start in range(0, len(points), chunk):
        p, n = points[start : start + chunk], normals[start : start + chunk]
        origin, direction = geometry.lps_to_zyx(p), n @ step.T
        zyx = origin[:, None, :] - depths[None, :, None] * direction[:, None, :]
        values = ndimage.map_coordinates(
            array, zyx.reshape(-1, 3).T, order=1, mode="constant", cval=np.nan, output=np.float32
        ).reshape(len(p), len(depths))
        missing = np.isnan(values).all(axis=1)
        outside += int(np.count_nonzero(missing))
        with warnings.catch_warnings():  # (a pixel whose samples all lie outside the CT is an all-NaN slice)
            warnings.simplefilter("ignore", RuntimeWarning)
            projected = np.nanmax(values, axis=1) if projection == "max" else np.nanmean(values, axis=1)
        out[start : start + chunk] = np.where(missing, background, projected)
    if outside > 0.5 * len(points):
        msg = (
            f"the CT does not cover the colon ({100.0 * outside / len(points):.0f} % of the wall lies outside it); "
            "give the CT this run came from"
        )
        raise InputError(msg)
    return out
