"""Normal maps: the fine surface detail that smoothing and decimation removed, baked back (paper 2.2).

The paper smooths and decimates the marching-cubes surface and restores "fine surface details
during simulation through the use of normal mapping". :func:`bake_normal_map` bakes that map: a
tangent-space normal map of the high-resolution lumen surface onto the final mesh, in a **unique
atlas** over (U, V) in which every point of the wall has its own texels.

Atlas
    ``width`` columns cover U in [0, 2) left to right (one texel is about ``texel_mm`` of wall at
    the mean circumference, ``2 pi MeanRadiusMM``); ``height`` rows cover V in [0, 1] top (rectum)
    to bottom (one texel about ``texel_mm`` of centreline). Texel ``(row i, column j)`` is centred
    at ``U = 2 (j + 1/2) / width``, ``V = (i + 1/2) / height``. Columns wrap (U is periodic); the
    rows of a closed loop wrap too.

Texels
    The unit normal of the high-resolution surface, as components along ``(T, B, N)``: the
    mesh's ``Tangents``, ``Bitangents`` and ``Normals`` (into the lumen) interpolated over the
    triangle and re-orthonormalised (Gram-Schmidt in the order N, T, B), so an engine that
    interpolates the exported frame the same way reconstructs ``n = r T + g B + b N``.

High-resolution surface
    The lumen mask's **constrained smooth surface** (an implicit surface, not a mesh): the mask's
    signed distance relaxed by biharmonic flow with every voxel kept on its own side of the
    surface (:func:`_constrained_field`), so the voxel staircase goes but nothing the mask says
    is lost and bumps are not rounded; or (``source_smoothing_mm``) the 0.5 level set of the mask
    smoothed by a Gaussian, which with no smoothing is the trilinear iso-surface marching cubes
    triangulates, staircase included (10-15 degrees of normal error on a 0.5 mm tube). What is
    left of the staircase is a few degrees of noise, which would make the map worse than the
    mesh where the wall has no relief, so a **detail gate** decides per texel: where the lumen
    smoothed at 2 voxels leans within 3 degrees of the lumen smoothed broadly (4 voxels, no
    staircase left) there is no relief to restore and the broad surface's normal is kept (better
    than the decimated mesh's on a plain wall); beyond 6 degrees the fine source's normal is
    taken; in between they are blended. The normal field is a function of position alone:
    :func:`source_surface` gives the same surface as a mesh with these normals (the render
    tests' full-resolution reference). Measured in ``benchmarks/bake.py``.

Rays
    From each texel's point on the final mesh, along the interpolated normal in both directions
    up to ``ray_mm``, sampled every ``ray_step_mm`` and refined by two secant steps: the crossing
    nearest the mesh where the field rises into the lumen is the hit, and the normal there is the
    field's gradient. A texel with no hit keeps the mesh's interpolated normal, ``(0, 0, 1)``;
    texels no triangle covers (outside the chart) take their nearest covered neighbour's value
    (padding, so filtering and mipmaps never pull in empty texels). The sampling is vectorised
    with SciPy's compiled ``ndimage.map_coordinates``: no dependency beyond Slicer's own packages.

File
    ``normal_map.png``: RGB, 16 bit, ``(c + 1) / 2`` mapped onto 0..65535.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import vtk
from scipy import ndimage, sparse
from vtk.util import numpy_support

from ..arrays import polydata_points, polydata_triangles, triangle_cells, unique, wrap
from ..errors import InputError
from ..fielddata import CENTRELINE_LENGTH_MM, MEAN_RADIUS_MM, field_value
from ..geometry import ImageGeometry
from ..parameters import DEFAULT_MAX_SIZE, DEFAULT_TEXEL_MM, RAY_MM

__all__ = [
    "DEFAULT_MAX_SIZE",
    "DEFAULT_TEXEL_MM",
    "DETAIL_GATE_DEG",
    "NORMAL_MAP_NAME",
    "RAY_MM",
    "BakeOptions",
    "NormalMap",
    "atlas_size",
    "bake_for_surface",
    "bake_normal_map",
    "decode",
    "encode",
    "fitted_texel_mm",
    "mesh_frames",
    "rasterise_atlas",
    "sample_normal_map",
    "source_surface",
]

NORMAL_MAP_NAME = "normal_map.png"
RAY_STEP_FRACTION = 0.5  # ray samples every half of the finest voxel spacing (finer than any crossing pair)
CONSTRAINED_ITERATIONS = 30  # biharmonic steps of the constrained source surface (benchmarks/bake.py)
CONSTRAINED_RATE = 0.01  # per step (explicit biharmonic flow on the 7-point Laplacian is stable below 1/72)
CONSTRAINED_CLIP_VOXELS = 5.0  # the signed distance's reach (beyond the band and the two layers it reads)
CONSTRAINED_BAND_VOXELS = 2.5  # voxels this near the surface move
COARSE_SMOOTHING_VOXELS = 2.0  # ... of the mid-scale surface that decides where there is relief to restore
BASE_SMOOTHING_VOXELS = 4.0  # ... of the broad surface whose normal serves where there is none (no staircase left)
DETAIL_GATE_DEG = (3.0, 6.0)  # mid-scale vs broad normal: below the first the broad normal, above the second the fine
BASE_FALLBACK_DEG = 30.0  # a broad normal this far from the mesh's is no wall's (a structure thinner than the blur)
GRADIENT_STEP_VOXELS = 0.25  # central differences of the cubic spline field
PAD_FRACTION = 0.25  # of the width, wrapped onto each side for the padding's nearest-texel search
_CHUNK = 131072  # texels per ray batch (bounds the sample arrays to ~100 MB)


@dataclass(frozen=True)
class BakeOptions:
    """What ``run --bake-normal-map`` and ``bake`` pass to :func:`bake_normal_map`.

    Attributes
    ----------
    texel_mm
        Wall per texel (mm); None: the default, or the coarser texel that fits ``max_size``.
    max_size
        Largest atlas side (texels).
    ray_mm
        Ray reach either side of the mesh (mm).
    """

    texel_mm: float | None = None
    max_size: int = DEFAULT_MAX_SIZE
    ray_mm: float = RAY_MM

    def __post_init__(self) -> None:
        if self.texel_mm is not None and not (np.isfinite(self.texel_mm) and self.texel_mm > 0):
            msg = f"--texel-mm must be a positive number of millimetres, got {self.texel_mm}"
            raise InputError(msg)
        if int(self.max_size) != self.max_size or not 16 <= self.max_size <= 65536:
            msg = f"--max-size must be a whole number of texels from 16 to 65536, got {self.max_size}"
            raise InputError(msg)
        if not (np.isfinite(self.ray_mm) and 0 < self.ray_mm <= 50):
            msg = f"--ray-mm must be a distance in (0, 50] mm, got {self.ray_mm}"
            raise InputError(msg)

    def bake(self, surface: vtk.vtkPolyData, lumen: np.ndarray, geometry: ImageGeometry, **options) -> NormalMap:
        """:func:`bake_normal_map` with these options."""
        return bake_normal_map(
            surface, lumen, geometry, texel_mm=self.texel_mm, max_size=int(self.max_size), ray_mm=self.ray_mm, **options
        )


@dataclass
class NormalMap:
    """A baked tangent-space normal map.

    Attributes
    ----------
    normals
        ``(height, width, 3)`` float32 unit vectors in (T, B, N) components, row 0 at V = 0.
    hit
        ``(height, width)`` bool: the texel's ray found the high-resolution surface.
    covered
        ``(height, width)`` bool: a mesh triangle covers the texel (the others are padding).
    record
        JSON-ready description for ``report.json`` (``normal_map``).
    """

    normals: np.ndarray
    hit: np.ndarray
    covered: np.ndarray
    record: dict = field(default_factory=dict)

    @property
    def width(self) -> int:
        return int(self.normals.shape[1])

    @property
    def height(self) -> int:
        return int(self.normals.shape[0])


def atlas_size(surface: vtk.vtkPolyData, texel_mm: float | None, max_size: int = DEFAULT_MAX_SIZE) -> tuple[int, int]:
    """``(width, height)`` of the unique atlas of a ``colon.vtp`` mesh at ``texel_mm``.

    ``texel_mm`` None: :func:`fitted_texel_mm` (the default texel, or the coarser one that fits).

    Raises
    ------
    InputError
        When ``texel_mm`` is not positive, or the atlas would exceed ``max_size`` (the message
        gives the texel size that fits).

    Examples
    --------
    >>> import vtk
    >>> from ColonTextureLib.arrays import add_point_array
    >>> mesh = vtk.vtkPolyData()
    >>> _ = add_point_array(mesh, "CentrelineLengthMM", [100.0], dtype=float, field=True)
    >>> _ = add_point_array(mesh, "MeanRadiusMM", [10.0], dtype=float, field=True)
    >>> atlas_size(mesh, 0.5)
    (126, 200)
    >>> atlas_size(mesh, None, max_size=64)
    (41, 64)
    """
    if texel_mm is None:
        texel_mm = fitted_texel_mm(surface, max_size)
    if not (np.isfinite(texel_mm) and texel_mm > 0):
        msg = f"--texel-mm must be a positive number of millimetres, got {texel_mm}"
        raise InputError(msg)
    circumference, length = _atlas_extent(surface)
    width = max(8, int(np.ceil(circumference / texel_mm)))
    height = max(8, int(np.ceil(length / texel_mm)))
    if max(width, height) > max_size:
        fits = np.ceil(100.0 * max(circumference, length) / max_size) / 100.0
        msg = (
            f"a normal map at {texel_mm} mm per texel would be {width} x {height} texels, over --max-size {max_size}; "
            f"use --texel-mm {fits:.2f} or more (or a larger --max-size)"
        )
        raise InputError(msg)
    return width, height


def _atlas_extent(surface: vtk.vtkPolyData) -> tuple[float, float]:
    """(mean circumference, centreline length) of a ``colon.vtp`` mesh (mm), from its field data."""
    length, radius = field_value(surface, CENTRELINE_LENGTH_MM), field_value(surface, MEAN_RADIUS_MM)
    if length is None or radius is None:
        msg = "the mesh has no CentrelineLengthMM / MeanRadiusMM field data (a colon.vtp written by 'colontexture run')"
        raise InputError(msg)
    return 2.0 * np.pi * radius, length


def fitted_texel_mm(
    surface: vtk.vtkPolyData, max_size: int = DEFAULT_MAX_SIZE, texel_mm: float = DEFAULT_TEXEL_MM
) -> float:
    """``texel_mm``, or the coarser texel (to 0.1 micrometre) at which the atlas fits ``max_size`` texels a side.

    Parameters
    ----------
    surface
        A ``colon.vtp`` mesh (``CentrelineLengthMM``, ``MeanRadiusMM``).
    max_size
        Largest atlas side (texels).
    texel_mm
        The finest texel wanted (mm).

    Returns
    -------
    float
        Wall per texel (mm).
    """
    fits = np.ceil(1e4 * max(_atlas_extent(surface)) / max_size) / 1e4
    return float(max(float(texel_mm), fits))


def _mesh_arrays(surface: vtk.vtkPolyData) -> dict[str, np.ndarray]:
    data = surface.GetPointData()
    names = ("Normals", "Tangents", "Bitangents")
    if data.GetTCoords() is None or any(data.GetArray(n) is None for n in names):
        msg = "the mesh needs TextureCoordinates, Normals, Tangents and Bitangents (a colon.vtp written by 'run')"
        raise InputError(msg)
    arrays = {n: numpy_support.vtk_to_numpy(data.GetArray(n)).astype(float) for n in names}
    arrays["points"] = numpy_support.vtk_to_numpy(surface.GetPoints().GetData()).astype(float)
    arrays["triangles"] = numpy_support.vtk_to_numpy(surface.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    arrays["uv"] = numpy_support.vtk_to_numpy(data.GetTCoords()).astype(float)
    return arrays


def _is_closed(triangles: np.ndarray, v: np.ndarray) -> bool:
    """A closed loop's V wraps: some triangles span more than half of V."""
    tv = v[triangles]
    return bool(np.any(tv.max(axis=1) - tv.min(axis=1) > 0.5))


def _unwrapped_corners(triangles: np.ndarray, uv: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-triangle corner (U, V), U unwrapped to within a turn of the first corner (V too on a loop)."""
    tu = uv[:, 0][triangles]
    tu = tu[:, :1] + wrap(tu - tu[:, :1], 2.0)
    tv = uv[:, 1][triangles]
    if closed:
        tv = tv[:, :1] + wrap(tv - tv[:, :1], 1.0)
    return tu, tv


def rasterise_atlas(
    triangles: np.ndarray, uv: np.ndarray, width: int, height: int, *, closed: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which triangle covers each atlas texel centre, and where.

    Parameters
    ----------
    triangles
        ``(M, 3)`` vertex indices.
    uv
        ``(N, 2)`` per-vertex (U in [0, 2), V in [0, 1]).
    width, height
        Atlas size.
    closed
        V wraps (a closed loop).

    Returns
    -------
    texel, triangle, barycentric
        Flat texel indices (``row * width + column``, each once), the covering triangle and the
        ``(K, 3)`` barycentric coordinates of the texel centre in it.
    """
    tu, tv = _unwrapped_corners(triangles, uv, closed)
    x = 0.5 * tu * width - 0.5  # texel centres at integer x, y
    y = tv * height - 0.5
    x0, x1 = np.ceil(x.min(axis=1)).astype(np.int64), np.floor(x.max(axis=1)).astype(np.int64)
    y0, y1 = np.ceil(y.min(axis=1)).astype(np.int64), np.floor(y.max(axis=1)).astype(np.int64)
    if not closed:
        y0, y1 = np.maximum(y0, 0), np.minimum(y1, height - 1)
    nx, ny = np.maximum(x1 - x0 + 1, 0), np.maximum(y1 - y0 + 1, 0)
    count = nx * ny
    e1x, e1y = x[:, 1] - x[:, 0], y[:, 1] - y[:, 0]
    e2x, e2y = x[:, 2] - x[:, 0], y[:, 2] - y[:, 0]
    area = e1x * e2y - e2x * e1y
    usable = np.abs(area) > 1e-12
    texels, owners, weights = [], [], []
    order = np.flatnonzero(usable & (count > 0))
    budget = np.cumsum(count[order])
    starts = np.searchsorted(budget, np.arange(0, budget[-1] if budget.size else 0, 4 * _CHUNK), side="right")
    for lo, hi in zip(starts, [*starts[1:], order.size]):
        block = order[lo:hi]
        if block.size == 0:
            continue
        per = count[block]
        owner = np.repeat(block, per)
        local = np.arange(per.sum()) - np.repeat(np.cumsum(per) - per, per)
        column = x0[owner] + local % nx[owner]
        row = y0[owner] + local // nx[owner]
        px, py = column - x[owner, 0], row - y[owner, 0]
        b1 = (px * e2y[owner] - e2x[owner] * py) / area[owner]
        b2 = (e1x[owner] * py - px * e1y[owner]) / area[owner]
        b0 = 1.0 - b1 - b2
        inside = (b0 >= -1e-9) & (b1 >= -1e-9) & (b2 >= -1e-9)
        column, row = np.mod(column[inside], width), np.mod(row[inside], height)
        texels.append(row * width + column)
        owners.append(owner[inside])
        weights.append(np.stack([b0[inside], b1[inside], b2[inside]], axis=1))
    if not texels:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    texel, first = unique(np.concatenate(texels), return_index=True)  # a shared edge's texels once
    return texel, np.concatenate(owners)[first], np.clip(np.concatenate(weights)[first], 0.0, 1.0)


def mesh_frames(arrays: dict, triangle: np.ndarray, barycentric: np.ndarray):
    """Points and the re-orthonormalised frames (T, B, N) at barycentric positions in triangles.

    ``N`` is the interpolated ``Normals`` normalised; ``T`` the interpolated ``Tangents`` made
    orthogonal to N; ``B`` the interpolated ``Bitangents`` made orthogonal to both.
    """
    corners = arrays["triangles"][triangle]

    def interpolate(values: np.ndarray) -> np.ndarray:
        return np.einsum("kc,kcd->kd", barycentric, values[corners])

    def unit(vectors: np.ndarray) -> np.ndarray:
        return vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)

    n = unit(interpolate(arrays["Normals"]))
    t = interpolate(arrays["Tangents"])
    t = unit(t - np.sum(t * n, axis=1, keepdims=True) * n)
    b = interpolate(arrays["Bitangents"])
    b = unit(b - np.sum(b * n, axis=1, keepdims=True) * n - np.sum(b * t, axis=1, keepdims=True) * t)
    return interpolate(arrays["points"]), t, b, n


def _constrained_field(lumen: np.ndarray) -> np.ndarray:
    """The lumen's constrained smooth surface as a field: 1 deep in the lumen, 0 outside, the surface at 0.5.

    A signed distance (chessboard, in voxels, clipped to :data:`CONSTRAINED_CLIP_VOXELS`; the
    staircase at the voxel faces) relaxed by :data:`CONSTRAINED_ITERATIONS` steps of biharmonic
    flow, which flattens the staircase but leaves planes and spheres (whose fields' fourth
    derivatives vanish) alone, so it neither shrinks bumps nor moves a curved wall; after each
    step every voxel is put back on its own side (a lumen voxel's field is not below the
    surface's, a wall voxel's not above), so the surface never leaves what the mask says.
    Only voxels within :data:`CONSTRAINED_BAND_VOXELS` of the surface move (the others cannot
    reach it in so few steps).
    """
    pad = int(CONSTRAINED_CLIP_VOXELS) + 1  # the padding's outer layer stays clipped: no step leaves the array
    inside = np.pad(np.asarray(lumen) != 0, pad)
    phi = ndimage.distance_transform_cdt(inside, metric="chessboard").astype(np.float32)
    phi -= ndimage.distance_transform_cdt(~inside, metric="chessboard")  # (each is 0 on the other side)
    phi -= np.where(inside, np.float32(0.5), np.float32(-0.5))  # the surface half way between voxel centres
    np.clip(phi, -CONSTRAINED_CLIP_VOXELS, CONSTRAINED_CLIP_VOXELS, out=phi)
    shape = phi.shape
    phi, inside = phi.ravel(), inside.ravel()
    # the band, packed: the voxels that move, those whose Laplacian they need (one more voxel out),
    # and those that Laplacian reads (one more): neighbour tables into the packed values stay in cache
    reach = np.abs(phi)
    packed = np.flatnonzero(reach <= CONSTRAINED_BAND_VOXELS + 2.0)
    where = np.full(phi.size, -1, np.int32)  # (the clipped values beyond the band never change)
    where[packed] = np.arange(packed.size, dtype=np.int32)
    strides = np.array([shape[1] * shape[2], shape[2], 1], np.int64)
    steps = np.concatenate([strides, -strides])
    ring = np.flatnonzero(reach[packed] <= CONSTRAINED_BAND_VOXELS + 1.0)
    moving = np.flatnonzero(reach[packed] <= CONSTRAINED_BAND_VOXELS)

    def laplace_rows(at: np.ndarray):
        """The 7-point Laplacian at packed voxels ``at``, as a sparse matrix over the packed values."""
        neighbours = np.stack([where[packed[at] + step] for step in steps], axis=1)
        columns = np.concatenate([at[:, None], neighbours], axis=1)
        weights = np.tile(np.array([-6.0, 1, 1, 1, 1, 1, 1], np.float32), (at.size, 1))
        rows = np.repeat(np.arange(at.size, dtype=np.int64), 7)
        return sparse.csr_matrix((weights.ravel(), (rows, columns.ravel())), shape=(at.size, packed.size))

    ring_laplace, moving_laplace = laplace_rows(ring), laplace_rows(moving)
    lumen_side = inside[packed[moving]]
    values = phi[packed]
    laplacian = np.zeros_like(values)
    for _ in range(CONSTRAINED_ITERATIONS):
        laplacian[ring] = ring_laplace @ values
        moved = values[moving] - np.float32(CONSTRAINED_RATE) * (moving_laplace @ laplacian)
        values[moving] = np.where(lumen_side, np.maximum(moved, 0.0), np.minimum(moved, 0.0))
    phi[packed] = values
    field_ = 0.5 + phi.reshape(shape)[pad:-pad, pad:-pad, pad:-pad] / (2.0 * CONSTRAINED_CLIP_VOXELS)
    return np.ascontiguousarray(field_, dtype=np.float32)


class _LumenField:
    """The lumen mask smoothed by a Gaussian: 1 deep in the lumen, 0 outside; the surface is its 0.5 level."""

    def __init__(
        self, lumen: np.ndarray, geometry: ImageGeometry, smoothing_mm: float | None, *, cubic: bool = True
    ) -> None:
        self.geometry = geometry
        if smoothing_mm is None:  # the constrained surface
            self.values = _constrained_field(lumen)
        else:
            sigma = smoothing_mm / np.asarray(geometry.spacing_zyx)
            values = (np.asarray(lumen) != 0).astype(np.float32)
            smoothed = smoothing_mm > 0
            self.values = ndimage.gaussian_filter(values, sigma, mode="constant", cval=0.0) if smoothed else values
        # cubic B-spline coefficients: the refined crossing and its gradient are smooth (trilinear ones are not)
        self.order = 3 if cubic else 1
        self.coefficients = (
            ndimage.spline_filter(self.values, order=3, output=np.float32, mode="mirror") if cubic else self.values
        )
        # LPS gradient = direction @ (d/di / spacing), taken per zyx index axis
        self.to_lps = geometry.direction_matrix[:, ::-1] / np.asarray(geometry.spacing_zyx)[None, :]

    def to_index(self, points: np.ndarray, directions: np.ndarray | None = None):
        """Continuous ``[z, y, x]`` indices of LPS points (and of LPS directions, without the origin)."""
        zyx = self.geometry.lps_to_zyx(points)
        if directions is None:
            return zyx
        return zyx, (np.asarray(directions) @ self.geometry.direction_matrix / np.asarray(self.geometry.spacing))[
            :, ::-1
        ]

    def sample(self, zyx: np.ndarray, *, cubic: bool = False) -> np.ndarray:
        """Field values at ``(3, ...)`` index coordinates (trilinear, or the cubic spline)."""
        if cubic:
            return ndimage.map_coordinates(self.coefficients, zyx, order=self.order, mode="mirror", prefilter=False)
        return ndimage.map_coordinates(self.values, zyx, order=1, mode="constant", cval=0.0, prefilter=False)

    def gradient(self, zyx: np.ndarray) -> np.ndarray:
        """``(N, 3)`` LPS gradient of the (cubic spline) field at ``(3, N)`` index coordinates, by central
        differences along each index axis."""
        index_gradient = np.empty((zyx.shape[1], 3))
        for axis in range(3):
            step = np.zeros((3, 1))
            step[axis] = GRADIENT_STEP_VOXELS
            ahead, behind = (self.sample(zyx + sign * step, cubic=True) for sign in (1.0, -1.0))
            index_gradient[:, axis] = (ahead - behind) / (2.0 * GRADIENT_STEP_VOXELS)
        return index_gradient @ self.to_lps.T


def _cast(field_: _LumenField, origins: np.ndarray, directions: np.ndarray, reach: float, step: float):
    """Signed distance along each ray to the nearest rising 0.5 crossing within ``reach`` (NaN: none).

    Returns the distances and the ``(3, N)`` index coordinates of the hits.
    """
    offsets = np.arange(-reach, reach + 0.5 * step, step)
    start, heading = field_.to_index(origins, directions)
    samples = start.T[:, :, None] + heading.T[:, :, None] * offsets[None, None, :]  # (3, rays, offsets)
    f = field_.sample(samples.reshape(3, -1)).reshape(len(origins), len(offsets)) - 0.5
    del samples
    rising = (f[:, :-1] < 0.0) & (f[:, 1:] >= 0.0)  # from the wall side into the lumen, along the normal
    middle = 0.5 * (offsets[:-1] + offsets[1:])
    distance = np.where(rising, np.abs(middle)[None, :], np.inf)
    k = np.argmin(distance, axis=1)
    found = np.isfinite(distance[np.arange(len(k)), k])
    rows = np.flatnonzero(found)
    k = k[found]
    lo, hi = offsets[k], offsets[k + 1]
    start, heading = start[rows].T, heading[rows].T
    f_lo = field_.sample(start + lo * heading, cubic=True) - 0.5
    f_hi = field_.sample(start + hi * heading, cubic=True) - 0.5
    for _ in range(2):  # regula falsi on the cubic field, the bracket kept
        t = lo + (hi - lo) * f_lo / np.where(f_lo == f_hi, -1.0, f_lo - f_hi)
        f_t = field_.sample(start + t * heading, cubic=True) - 0.5
        below = f_t < 0.0
        lo, f_lo = np.where(below, t, lo), np.where(below, f_t, f_lo)
        hi, f_hi = np.where(below, hi, t), np.where(below, f_hi, f_t)
    t = lo + (hi - lo) * f_lo / np.where(f_lo == f_hi, -1.0, f_lo - f_hi)
    hit_t = np.full(len(origins), np.nan)
    hit_t[rows] = t
    return hit_t, start + t * heading


def bake_normal_map(
    surface: vtk.vtkPolyData,
    lumen: np.ndarray,
    geometry: ImageGeometry,
    *,
    texel_mm: float | None = None,
    max_size: int = DEFAULT_MAX_SIZE,
    ray_mm: float = RAY_MM,
    source_smoothing_mm: float | None = None,
    source: str = "the lumen mask",
    detail_gate_deg: tuple[float, float] | None = DETAIL_GATE_DEG,
) -> NormalMap:
    """Bake the tangent-space normal map of the high-resolution lumen surface onto a ``colon.vtp`` mesh.

    Parameters
    ----------
    surface
        The final mesh with ``TextureCoordinates``, ``Normals``, ``Tangents``, ``Bitangents`` and
        the ``CentrelineLengthMM`` / ``MeanRadiusMM`` field data (``pipeline.Result.surface``).
    lumen
        ``[z, y, x]`` lumen mask the mesh was made from (nonzero inside), on ``geometry``.
    geometry
        Grid of ``lumen`` (LPS mm).
    texel_mm
        Wall per texel (mm) at the mean circumference and along the centreline; None: the default
        texel, or the coarser one at which the atlas fits ``max_size`` (:func:`fitted_texel_mm`).
    max_size
        Largest atlas side in texels; a larger atlas at a given ``texel_mm`` is refused with the
        texel size that fits.
    ray_mm
        How far rays reach either side of the mesh (mm).
    source_smoothing_mm
        None (default): the constrained smooth surface of the mask (:func:`_constrained_field`);
        a number: the mask smoothed by a Gaussian of that sigma (mm) instead, 0 the unsmoothed
        (trilinear, marching-cubes) surface.
    source
        Where the lumen came from, for the record.
    detail_gate_deg
        (low, high) degrees of the detail gate (:func:`_gate_detail`); None bakes the fine
        source's normal everywhere.

    Returns
    -------
    NormalMap

    Examples
    --------
    >>> from ColonTextureLib import pipeline
    >>> from ColonTextureLib.synthetic import phantoms
    >>> tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
    >>> result = pipeline.texture_mask(tube.mask, tube.geometry)
    >>> baked = bake_normal_map(result.surface, result.lumen, result.lumen_geometry, texel_mm=1.0)
    >>> baked.record["hit_fraction"] > 0.99
    True
    """
    if not (np.isfinite(ray_mm) and ray_mm > 0):
        msg = f"the ray distance must be a positive number of millimetres, got {ray_mm}"
        raise InputError(msg)
    if texel_mm is None:
        texel_mm = fitted_texel_mm(surface, max_size)
    width, height = atlas_size(surface, texel_mm, max_size)
    arrays = _mesh_arrays(surface)
    closed = _is_closed(arrays["triangles"], arrays["uv"][:, 1])
    finest = float(min(geometry.spacing))
    smoothing = None if source_smoothing_mm is None else float(source_smoothing_mm)
    step = RAY_STEP_FRACTION * finest
    lumen_field, gate_fields = _source_fields(lumen, geometry, smoothing, gated=detail_gate_deg is not None)
    coarse, base = COARSE_SMOOTHING_VOXELS * finest, BASE_SMOOTHING_VOXELS * finest
    texel, triangle, barycentric = rasterise_atlas(arrays["triangles"], arrays["uv"], width, height, closed=closed)
    rays = _Rays(lumen_field, gate_fields, detail_gate_deg, ray_mm, step)
    tangent_space, hits = _bake_texels(arrays, triangle, barycentric, rays)
    normals, hit, covered = _fill_atlas(texel, tangent_space, hits, width, height)
    record = {
        "file": NORMAL_MAP_NAME,
        "width": width,
        "height": height,
        "texel_mm": float(texel_mm),
        "bits": 16,
        "covered_texels": int(texel.size),
        "hit_texels": int(hits.sum()),
        "hit_fraction": round(float(hits.mean()) if hits.size else 0.0, 6),
        "no_hit_texels": int(hits.size - hits.sum()),
        "source_surface": _source_words(source, smoothing),
        "source_smoothing_mm": None if smoothing is None else round(smoothing, 4),
        "detail_gate": None
        if gate_fields is None
        else {
            "coarse_smoothing_mm": round(coarse, 4),
            "base_smoothing_mm": round(base, 4),
            "degrees": [float(d) for d in detail_gate_deg],
        },
        "ray_mm": float(ray_mm),
        "ray_step_mm": round(step, 4),
        "frame": "components along the mesh's Tangents, Bitangents, Normals (into the lumen), re-orthonormalised",
        "closed": closed,
    }
    return NormalMap(normals, hit, covered, record)


@dataclass
class _Rays:
    """What a texel's ray reads: the source field (and the gate's), how far and in what steps."""

    lumen_field: object
    gate_fields: object
    detail_gate_deg: tuple[float, float] | None
    ray_mm: float
    step: float


def _bake_texels(arrays: dict, triangle: np.ndarray, barycentric: np.ndarray, rays: _Rays):
    """Each covered texel's normal in its tangent frame (``(K, 3)``, +z where no ray hit) and whether it hit."""
    tangent_space = np.zeros((triangle.size, 3), np.float32)
    tangent_space[:, 2] = 1.0
    hits = np.zeros(triangle.size, bool)
    for start in range(0, triangle.size, _CHUNK):
        part = slice(start, start + _CHUNK)
        points, t, b, n = mesh_frames(arrays, triangle[part], barycentric[part])
        distance, hit_zyx = _cast(rays.lumen_field, points, n, rays.ray_mm, rays.step)
        found = np.isfinite(distance)
        gradient = rays.lumen_field.gradient(hit_zyx)
        length = np.linalg.norm(gradient, axis=1)
        good = length > 1e-9
        found[np.flatnonzero(found)[~good]] = False
        normal = gradient[good] / length[good, None]
        if rays.gate_fields is not None:
            normal = _gate_detail(normal, hit_zyx[:, good], rays.gate_fields, n[found], rays.detail_gate_deg)
        frame = np.stack([t[found], b[found], n[found]], axis=1)  # (K, 3 axes, 3 components)
        baked = np.einsum("kad,kd->ka", frame, normal)
        # a surface facing away from the mesh normal is the far side of a fold the ray reached: no hit
        facing = baked[:, 2] > 0.0
        found[np.flatnonzero(found)[~facing]] = False
        tangent_space[part][found] = baked[facing]
        hits[part] = found
    return tangent_space, hits


def _source_words(source: str, smoothing: float | None) -> str:
    """The source surface in words, for ``report.json``."""
    if smoothing is None:
        return (
            f"0.5 level set of the constrained smooth surface of {source} (its signed distance relaxed by "
            f"{CONSTRAINED_ITERATIONS} biharmonic steps, every voxel kept on its own side: the voxel staircase "
            "removed, the detail kept; before the mesh's smoothing and decimation)"
        )
    kind = "unsmoothed: the marching-cubes surface" if smoothing == 0 else "the voxel staircase removed"
    return (
        f"0.5 level set of {source} smoothed by a Gaussian of sigma {smoothing:.3f} mm "
        f"({kind}; before the mesh's smoothing and decimation)"
    )


def _source_fields(lumen: np.ndarray, geometry: ImageGeometry, smoothing_mm: float | None, *, gated: bool):
    """The fine source field and (when ``gated``) the mid-scale and broad fields of the detail gate."""
    finest = float(min(geometry.spacing))
    # wall beyond the grid's edge: the fields there are those of a lumen that ends (the spline's mirrored
    # edge then mirrors a constant), so a run's tight lumen grid and 'bake DIR''s wider one give one map
    pad = int(CONSTRAINED_CLIP_VOXELS) + 1
    lumen = np.pad(np.asarray(lumen) != 0, pad)
    geometry = geometry.crop([-pad] * 3, np.asarray(lumen.shape) - pad)
    fine = _LumenField(lumen, geometry, smoothing_mm)
    if not gated:
        return fine, None
    return fine, tuple(
        _LumenField(lumen, geometry, voxels * finest, cubic=False)
        for voxels in (COARSE_SMOOTHING_VOXELS, BASE_SMOOTHING_VOXELS)
    )


def source_surface(
    lumen: np.ndarray,
    geometry: ImageGeometry,
    *,
    source_smoothing_mm: float | None = None,
    detail_gate_deg: tuple[float, float] | None = DETAIL_GATE_DEG,
) -> vtk.vtkPolyData:
    """The full-resolution surface a bake reads, as a mesh with the normals the bake gives it.

    Flying edges on the fine source field (its 0.5 level set, triangles about half a voxel;
    by default the constrained smooth surface), each vertex with the normal
    :func:`bake_normal_map` takes where a ray hits there (the fine field's gradient, gated against
    the broad surface), triangles facing into the lumen as ``colon.vtp``'s. What a renderer of
    the full-resolution surface shows, to compare the normal-mapped decimated mesh with.

    Parameters
    ----------
    lumen, geometry
        ``[z, y, x]`` lumen mask (nonzero inside) and its grid (LPS mm).
    source_smoothing_mm, detail_gate_deg
        As :func:`bake_normal_map`'s.

    Returns
    -------
    vtk.vtkPolyData
        Triangles in LPS mm with point ``Normals`` (unit, into the lumen).
    """
    smoothing = None if source_smoothing_mm is None else float(source_smoothing_mm)
    fine, gate_fields = _source_fields(lumen, geometry, smoothing, gated=detail_gate_deg is not None)
    image = vtk.vtkImageData()
    image.SetDimensions(*fine.values.shape[::-1])
    image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(fine.values.ravel(), deep=True))
    contour = vtk.vtkFlyingEdges3D()
    contour.SetInputData(image)
    contour.SetValue(0, 0.5)
    contour.ComputeNormalsOff()
    contour.ComputeGradientsOff()
    contour.Update()
    mesh = contour.GetOutput()
    xyz = numpy_support.vtk_to_numpy(mesh.GetPoints().GetData()).astype(float)
    zyx = np.ascontiguousarray(xyz[:, ::-1].T)
    normals = _unit(fine.gradient(zyx))
    if gate_fields is not None:
        normals = _gate_detail(normals, zyx, gate_fields, normals, detail_gate_deg)
    mesh.GetPoints().SetData(numpy_support.numpy_to_vtk(fine.geometry.zyx_to_lps(zyx.T), deep=True))
    triangles = polydata_triangles(mesh).astype(np.int64)
    corners = polydata_points(mesh)[triangles]
    facing = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    backwards = np.sum(facing * normals[triangles[:, 0]], axis=1) < 0
    triangles[backwards] = triangles[backwards][:, ::-1]  # front faces into the lumen, as colon.vtp's
    mesh.SetPolys(triangle_cells(triangles))
    array = numpy_support.numpy_to_vtk(normals, deep=True)
    array.SetName("Normals")
    mesh.GetPointData().SetNormals(array)
    return mesh


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)


def _gate_detail(
    normal: np.ndarray, zyx: np.ndarray, fields: tuple[_LumenField, _LumenField], mesh_normal: np.ndarray, gate_deg
) -> np.ndarray:
    """The fine source's normal where the wall has relief, the broad surface's where it has none.

    Parameters
    ----------
    normal
        ``(K, 3)`` unit normals of the fine source at the hits.
    zyx
        ``(3, K)`` index coordinates of the hits.
    fields
        The mid-scale and the broad lumen fields (:data:`COARSE_SMOOTHING_VOXELS`,
        :data:`BASE_SMOOTHING_VOXELS`).
    mesh_normal
        ``(K, 3)`` the mesh's interpolated normals (only where the broad normal is unusable).
    gate_deg
        (low, high) degrees between the mid-scale and the broad normals.

    Returns
    -------
    np.ndarray
        ``(K, 3)`` unit normals.

    What is left of the voxel staircase after the fine source's light smoothing is a few degrees
    of noise, and the decimated mesh's normal is a degree or two off on a plain wall too; the
    broad surface (4 voxels of smoothing) has neither, so it serves where there is no relief.
    Relief is where the mid-scale surface (2 voxels, no staircase left) leans more than
    ``gate_deg[0]`` from the broad one; beyond ``gate_deg[1]`` the fine normal is taken whole, in
    between they are blended. Everything here is a function of the position alone, so the normal
    field does not depend on the mesh baked onto (but where the broad surface is no wall's).
    """
    mid, broad = (_unit(f.gradient(zyx)) for f in fields)
    fallback = np.sum(broad * mesh_normal, axis=1) < np.cos(np.radians(BASE_FALLBACK_DEG))
    broad[fallback] = mesh_normal[fallback]
    low, high = np.radians(gate_deg[0]), np.radians(gate_deg[1])
    angle = np.arccos(np.clip(np.sum(mid * broad, axis=1), -1.0, 1.0))
    weight = np.clip((angle - low) / (high - low), 0.0, 1.0)[:, None]
    return _unit((1.0 - weight) * broad + weight * normal)


def _fill_atlas(texel, tangent_space, hits, width: int, height: int):
    """The atlas images; texels outside the chart take the nearest covered texel (columns wrapped)."""
    normals = np.zeros((height * width, 3), np.float32)
    normals[:, 2] = 1.0
    normals[texel] = tangent_space
    covered = np.zeros(height * width, bool)
    covered[texel] = True
    hit = np.zeros(height * width, bool)
    hit[texel] = hits
    normals, covered, hit = (
        normals.reshape(height, width, 3),
        covered.reshape(height, width),
        hit.reshape(height, width),
    )
    if covered.any() and not covered.all():
        pad = max(1, int(PAD_FRACTION * width))
        wrapped = np.concatenate([covered[:, -pad:], covered, covered[:, :pad]], axis=1)
        _, (rows, columns) = ndimage.distance_transform_edt(~wrapped, return_indices=True)
        rows, columns = rows[:, pad:-pad], np.mod(columns[:, pad:-pad] - pad, width)
        normals = normals[rows, columns]
    return normals, hit, covered


def encode(normals: np.ndarray, *, bits: int = 16) -> np.ndarray:
    """Unit (T, B, N) components in [-1, 1] onto the full integer range (uint16 or uint8)."""
    top = (1 << bits) - 1
    dtype = np.uint16 if bits == 16 else np.uint8
    return np.rint((np.clip(normals, -1.0, 1.0) + 1.0) * 0.5 * top).astype(dtype)


def decode(image: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode`: float32 components in [-1, 1] (not renormalised)."""
    top = 65535.0 if image.dtype == np.uint16 else 255.0
    return (image.astype(np.float32) / top) * 2.0 - 1.0


def sample_normal_map(
    surface: vtk.vtkPolyData, normals: np.ndarray, triangle: np.ndarray, barycentric: np.ndarray
) -> np.ndarray:
    """World (LPS) normals that the map and the exported frame give at points inside triangles.

    Bilinear sampling at the point's (U, V) (interpolated with U unwrapped in the triangle),
    columns wrapping, then ``n = r T + g B + b N`` in the frame of :func:`mesh_frames`,
    normalised: what a renderer that uses ``colon.vtp``'s frame computes.
    """
    arrays = _mesh_arrays(surface)
    height, width = normals.shape[:2]
    closed = _is_closed(arrays["triangles"], arrays["uv"][:, 1])
    tu, tv = _unwrapped_corners(arrays["triangles"][triangle], arrays["uv"], closed)
    u = np.mod(np.sum(barycentric * tu, axis=1), 2.0)
    v = np.sum(barycentric * tv, axis=1)
    v = np.mod(v, 1.0) if closed else v
    x, y = 0.5 * u * width - 0.5, v * height - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]

    def texel(row, column):
        row = np.mod(row, height) if closed else np.clip(row, 0, height - 1)
        return normals[row, np.mod(column, width)]

    c = (
        texel(y0, x0) * (1 - fx) * (1 - fy)
        + texel(y0, x0 + 1) * fx * (1 - fy)
        + texel(y0 + 1, x0) * (1 - fx) * fy
        + texel(y0 + 1, x0 + 1) * fx * fy
    )
    _, t, b, n = mesh_frames(arrays, triangle, barycentric)
    world = c[:, :1] * t + c[:, 1:2] * b + c[:, 2:3] * n
    return world / np.linalg.norm(world, axis=1, keepdims=True)


def _crop_to_surface(lumen: np.ndarray, geometry: ImageGeometry, surface: vtk.vtkPolyData, margin_mm: float):
    """The lumen's grid cut down to the mesh's bounding box plus ``margin_mm`` (what the rays can reach)."""
    points = numpy_support.vtk_to_numpy(surface.GetPoints().GetData()).astype(float)
    zyx = geometry.lps_to_zyx(points)
    margin = np.ceil(margin_mm / np.asarray(geometry.spacing_zyx)).astype(int)
    lower = np.maximum(np.floor(zyx.min(axis=0)).astype(int) - margin, 0)
    upper = np.minimum(np.ceil(zyx.max(axis=0)).astype(int) + margin + 1, lumen.shape)
    window = tuple(slice(a, b) for a, b in zip(lower, upper))
    return lumen[window], geometry.crop(lower, upper)


def bake_for_surface(
    surface: vtk.vtkPolyData, lumen: np.ndarray, geometry: ImageGeometry, options: BakeOptions, *, source: str
) -> NormalMap:
    """Bake ``surface``'s normal map from a whole lumen grid, cut first to what the rays can reach."""
    margin = options.ray_mm + 4.0 * BASE_SMOOTHING_VOXELS * max(geometry.spacing) + 2.0 * max(geometry.spacing)
    lumen, geometry = _crop_to_surface(lumen, geometry, surface, margin)
    return options.bake(surface, lumen, geometry, source=source)
