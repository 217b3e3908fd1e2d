"""A synthetic CT colonography scan with its truth lumen mask (the CT front end's test phantom).

Body outline with subcutaneous fat and soft tissue, liver, spine and pelvis bone, contrast-filled
aorta and kidneys (above the fluid threshold, so they must not enter the colon mask), lungs at the
top, air outside the body, and an anatomically ordered colon (:data:`~ColonTextureLib.synthetic.phantoms.COLON_FRAME`)
with haustral folds, insufflated air and tagged-fluid pools whose levels are flat and
perpendicular to gravity in the dependent segments for the patient position. Partial volume
(each voxel near the wall or a fluid level mixes the two sides by how much of it lies on each),
a Gaussian blur and noise finish it. Deterministic for a given seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..geometry import ImageGeometry
from ..position import canonical, gravity_lps
from .phantoms import COLON_FRAME, Phantom, colon_frame_centreline

__all__ = ["COARSER_GRID", "CONTRAST_HU", "HU", "abdomen_phantom", "colon_mask_ct_phantom", "hard_abdomen_phantom"]

# Hounsfield units of the tissues
HU = {
    "air": -1000.0,
    "lung": -850.0,
    "fat": -100.0,
    "soft": 40.0,
    "liver": 60.0,
    "kidney": 230.0,
    "aorta": 280.0,
    "bone": 700.0,
    "marrow": 250.0,
    "fluid": 650.0,
}


@dataclass
class _Pool:
    """A fluid pool: the colon between two frame control points, filled to ``depth`` of its calibre."""

    first: int
    last: int
    depth: float


# dependent segments (frame control-point ranges) for each position
_POOLS = {
    "supine": [_Pool(1, 3, 0.35), _Pool(9, 11, 0.3), _Pool(19, 22, 0.35), _Pool(5, 6, 0.2)],
    "prone": [_Pool(14, 17, 0.35), _Pool(4, 6, 0.3)],
    "left-decubitus": [_Pool(9, 12, 0.3), _Pool(6, 8, 0.25)],
    "right-decubitus": [_Pool(19, 22, 0.3), _Pool(17, 18, 0.25)],
}


def _ellipse(points: np.ndarray, centre, semi) -> np.ndarray:
    return np.sum(((points - np.asarray(centre)) / np.asarray(semi)) ** 2, axis=1)


_BODY_CENTRE = (0.0, 10.0)


def _tissues(p: np.ndarray) -> np.ndarray:
    """HU of the body's tissues (everything but the colon) at LPS points ``p``."""
    value = np.full(len(p), HU["air"], dtype=np.float32)
    body = _ellipse(p[:, :2], _BODY_CENTRE, (165.0, 125.0)) <= 1.0
    inner = _ellipse(p[:, :2], _BODY_CENTRE, (150.0, 110.0)) <= 1.0
    value[body] = HU["fat"]
    value[inner] = HU["soft"]
    value[(_ellipse(p, (-70.0, 5.0, 150.0), (75.0, 65.0, 55.0)) <= 1.0) & inner] = HU["liver"]
    for side in (-1.0, 1.0):
        # lungs above the diaphragm, clear of the splenic and hepatic flexures
        value[(_ellipse(p, (side * 85.0, 25.0, 285.0), (58.0, 70.0, 100.0)) <= 1.0) & inner] = HU["lung"]
        # contrast-enhanced kidneys beside the spine
        value[_ellipse(p, (side * 52.0, 78.0, 80.0), (20.0, 17.0, 48.0)) <= 1.0] = HU["kidney"]
    lumbar = p[:, 2] > -60.0  # the lumbar spine ends above the sacrum
    value[(_ellipse(p[:, :2], (12.0, 48.0), (11.0, 11.0)) <= 1.0) & (p[:, 2] > -40.0)] = HU["aorta"]
    vertebra = _ellipse(p[:, :2], (0.0, 88.0), (20.0, 18.0))
    value[(vertebra <= 1.0) & lumbar] = HU["bone"]
    value[(vertebra <= 0.55) & lumbar] = HU["marrow"]
    value[(_ellipse(p[:, :2], (0.0, 118.0), (7.0, 11.0)) <= 1.0) & lumbar] = HU["bone"]
    for side in (-1.0, 1.0):
        outer = _ellipse(p, (side * 128.0, 95.0, -120.0), (20.0, 32.0, 45.0))
        value[(outer <= 1.0) & (_ellipse(p, (side * 128.0, 95.0, -120.0), (13.0, 25.0, 38.0)) > 1.0)] = HU["bone"]
    value[_ellipse(p, (0.0, 128.0, -150.0), (38.0, 10.0, 45.0)) <= 1.0] = HU["bone"]  # sacrum
    return value


def _tube(geometry: ImageGeometry, tree: cKDTree, radius: np.ndarray, block: int = 4):
    """Voxels near the colon wall or inside it: flat indices, signed distance to the wall (mm, negative
    inside), the nearest frame sample, and the wall normal (only voxels near the frame are tested)."""
    shape = np.asarray(geometry.shape)
    reach = float(radius.max()) + 2.0 * max(geometry.spacing)
    half_diagonal = 0.5 * float(np.linalg.norm(block * np.asarray(geometry.spacing)))
    counts = -(-shape // block)
    blocks = np.stack(np.meshgrid(*[np.arange(n) for n in counts], indexing="ij"), axis=-1).reshape(-1, 3)
    distance, _ = tree.query(
        geometry.zyx_to_lps(blocks * block + (block - 1) / 2.0), distance_upper_bound=reach + half_diagonal, workers=-1
    )
    near = blocks[np.isfinite(distance)]
    offsets = np.stack(np.meshgrid(*[np.arange(block)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    chunk = max(1, 2_000_000 // len(offsets))
    parts = []
    for start in range(0, len(near), chunk):
        voxels = (near[start : start + chunk, None, :] * block + offsets[None, :, :]).reshape(-1, 3)
        voxels = voxels[np.all(voxels < shape[None, :], axis=1)]
        points = geometry.zyx_to_lps(voxels)
        d, index = tree.query(points, distance_upper_bound=reach, workers=-1)
        hit = np.isfinite(d)
        signed = d[hit] - radius[index[hit]]
        close = signed < 2.0 * max(geometry.spacing)
        voxels, points, index, d, signed = (
            voxels[hit][close],
            points[hit][close],
            index[hit][close],
            d[hit][close],
            signed[close],
        )
        normal = (points - tree.data[index]) / np.maximum(d, 1e-9)[:, None]
        parts.append((np.ravel_multi_index(tuple(voxels.T), geometry.shape), signed, index, normal, points))
    return tuple(np.concatenate([part[k] for part in parts]) for k in range(5))


def _scan(hu: np.ndarray, blur_mm: float, spacing_zyx, noise_hu: float, rng) -> np.ndarray:
    """The scanner's blur (Gaussian, standard deviation in mm) and noise on a HU volume, as ``int16``."""
    if blur_mm > 0:
        hu = ndimage.gaussian_filter(hu, sigma=[blur_mm / s for s in spacing_zyx], output=np.float32)
    hu += rng.normal(0.0, noise_hu, size=hu.shape).astype(np.float32)
    return np.clip(np.rint(hu), -1024, 3071).astype(np.int16)


def _extent_along(normal: np.ndarray, geometry: ImageGeometry) -> np.ndarray:
    """A voxel's width (mm) along unit directions (LPS): how fast partial volume changes across a wall."""
    along_axes = np.abs(normal @ geometry.direction_matrix)  # components along image x, y, z
    return np.maximum(along_axes @ np.asarray(geometry.spacing), 1e-6)


def abdomen_phantom(
    *,
    size=(512, 512, 450),
    spacing=(0.7, 0.7, 1.0),
    position: str = "supine",
    seed: int = 0,
    noise_hu: float = 20.0,
    blur_mm: float = 0.6,
    direction=None,
    collapse=None,
) -> Phantom:
    """Synthetic abdominal CT colonography scan.

    Parameters
    ----------
    size
        Grid size (nx, ny, nz); the field of view is ``size * spacing`` (the default covers
        358 x 358 x 450 mm). Smaller sizes at larger spacing give the same anatomy faster.
    spacing
        Voxel size (sx, sy, sz) in mm.
    position
        ``supine``, ``prone``, ``left-decubitus`` or ``right-decubitus``: where fluid pools.
    seed
        Seed of the noise and of the small anatomical variations.
    noise_hu
        Standard deviation of the image noise.
    blur_mm
        Gaussian partial-volume blur (standard deviation).
    direction
        Optional direction matrix (the anatomy stays in LPS).
    collapse
        Optional ``(start_mm, length_mm)`` along the colon from the rectum: a collapsed segment
        (soft tissue, no lumen) that splits the colon in two.

    Returns
    -------
    Phantom
        ``mask`` is the CT in HU (``int16``); ``truth`` holds ``lumen_mask`` (uint8 array, same grid),
        ``fluid_mask``, ``rectum_lps``, ``caecum_lps``, ``position`` and the colon centreline.
    """
    return _abdomen(size, spacing, position, seed, noise_hu, blur_mm, direction, collapse, hard=False)


# the abdomen phantoms' field of view on voxels coarser across gravity and along z (keywords of
# abdomen_phantom and hard_abdomen_phantom), where thin walls vanish into partial volume
COARSER_GRID = {"size": (205, 205, 180), "spacing": (1.75, 1.75, 2.5)}


def hard_abdomen_phantom(
    *,
    size=(256, 256, 225),
    spacing=(1.4, 1.4, 2.0),
    position: str = "supine",
    seed: int = 0,
    noise_hu: float = 20.0,
    blur_mm: float = 0.6,
    direction=None,
) -> Phantom:
    """:func:`abdomen_phantom` with tagged structures that touch the colon: the CT front end's
    adversarial phantom.

    Added to the anatomy, each placed against the colon (directly, with no wall, or across a wall
    of soft tissue 1-3 mm thick): a sacrum under the rectum (across a wall), a vertebral column
    the transverse colon crosses (directly; it runs to the top of the scan), an iliac blade beside
    the descending colon (across a wall), small-bowel loops with tagged contents (200-800 HU; one
    touching the caecum directly, the others across thin walls), contrast-filled vessels beside
    the descending and ascending colon, and in the supine scan a stretch of the descending colon
    drowned from wall to wall next to the iliac blade.

    Parameters are those of :func:`abdomen_phantom`.

    Returns
    -------
    Phantom
        As :func:`abdomen_phantom`'s, and in ``truth``: ``bone_mask``, ``bowel_mask`` (small-bowel
        contents), ``vessel_mask`` (the added structures) and ``contrast_mask`` (every voxel outside
        the lumen whose tissue is at or above the tagged range: added structures, kidneys, aorta,
        spine, pelvis).
    """
    return _abdomen(size, spacing, position, seed, noise_hu, blur_mm, direction, None, hard=True)


def _abdomen(size, spacing, position, seed, noise_hu, blur_mm, direction, collapse, *, hard: bool) -> Phantom:
    rng = np.random.default_rng(seed)
    size = tuple(int(n) for n in size)
    spacing = tuple(float(s) for s in spacing)
    direction = np.eye(3) if direction is None else np.asarray(direction, dtype=float).reshape(3, 3)
    extent = np.asarray(size) * np.asarray(spacing)
    origin = direction @ (-(extent - np.asarray(spacing)) / 2.0)
    geometry = ImageGeometry((size[2], size[1], size[0]), spacing, tuple(origin), tuple(direction.reshape(-1)))
    gravity = gravity_lps(position)
    frame = _haustral_frame(rng)
    pools = _HARD_POOLS if hard else _POOLS
    pool_levels = _pool_levels(frame, gravity, position, pools)
    hu = np.empty(geometry.shape, dtype=np.float32)
    _, ny, nx = geometry.shape
    yy, xx = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    for z in range(geometry.shape[0]):
        zyx = np.stack([np.full(yy.size, z), yy.ravel(), xx.ravel()], axis=1)
        hu[z] = _tissues(geometry.zyx_to_lps(zyx)).reshape(ny, nx)
    added = _touching_anatomy(hu, geometry, frame, rng) if hard else {}
    contrast = hu >= CONTRAST_FLOOR_HU if hard else None
    lumen, fluid = _paint_colon(hu, geometry, frame, gravity, pool_levels, collapse)
    ct = _scan(hu, blur_mm, geometry.spacing_zyx, noise_hu, rng)
    truth = _abdomen_truth(frame, position, gravity, lumen, fluid, seed)
    if hard:
        truth["kind"] = "hard-abdomen"
        truth.update({name: mask.astype(np.uint8) for name, mask in added.items()})
        truth["contrast_mask"] = (contrast & (lumen == 0)).astype(np.uint8)
    return Phantom(ct, geometry, truth)


def _abdomen_truth(frame, position, gravity, lumen, fluid, seed) -> dict:
    arc = frame.arc
    return {
        "kind": "abdomen",
        "position": canonical(position),
        "gravity_lps": gravity.tolist(),
        "closed": False,
        "lumen_mask": lumen,
        "fluid_mask": fluid,
        "centreline_lps": frame.points.tolist(),
        "radius_mm": frame.radius.tolist(),
        "rectum_lps": frame.points[int(np.searchsorted(arc, 15.0))].tolist(),
        "caecum_lps": frame.points[int(np.searchsorted(arc, arc[-1] - 20.0))].tolist(),
        "seed": seed,
    }


@dataclass
class _Frame:
    """The synthetic colon's centreline: points, arc length, the control points' arc, the radius."""

    points: np.ndarray
    arc: np.ndarray
    control_arc: np.ndarray
    radius: np.ndarray


def _haustral_frame(rng) -> _Frame:
    """The colon frame with haustral folds: indentations every ~28 mm outside the rectum and sigmoid."""
    frame_points, frame_radius = colon_frame_centreline(1.0, 1.0)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(frame_points, axis=0), axis=1))])
    control_arc = np.interp(np.arange(len(COLON_FRAME)), np.linspace(0, len(COLON_FRAME) - 1, len(arc)), arc)
    haustra = arc > control_arc[9]
    phase = rng.uniform(0, 2 * np.pi)
    folds = np.where(haustra, 0.12 * np.clip(np.cos(2 * np.pi * arc / 28.0 + phase), 0, None) ** 4, 0.0)
    return _Frame(frame_points, arc, control_arc, frame_radius * (1.0 - folds))


def _pool_levels(frame: _Frame, gravity: np.ndarray, position: str, pools=None) -> list[tuple[int, int, float]]:
    """``(first, last sample, level)`` of each pool: its deepest cross-section filled to its depth.

    A pool deeper than the lumen (depth > 1) drowns its stretch: it runs on either side until the
    lumen's lowest point rises above the level, so that it ends in a level against the air.
    """
    levels = []
    lowest = frame.points @ gravity + frame.radius
    for pool in (pools or _POOLS)[canonical(position)]:
        lo = np.searchsorted(frame.arc, frame.control_arc[pool.first])
        hi = np.searchsorted(frame.arc, frame.control_arc[pool.last])
        along = frame.points[lo:hi] @ gravity
        deepest = int(np.argmax(along + frame.radius[lo:hi]))
        level = along[deepest] + frame.radius[lo + deepest] * (1 - 2 * pool.depth)
        if pool.depth > 1.0:
            while lo > 0 and lowest[lo - 1] > level:
                lo -= 1
            while hi < len(lowest) and lowest[hi] > level:
                hi += 1
        levels.append((lo, hi, level))
    return levels


# the adversarial phantom's pools: supine drowns the descending colon beside the iliac blade
_HARD_POOLS = {**_POOLS, "supine": [_Pool(1, 3, 0.35), _Pool(9, 10, 1.08), _Pool(19, 22, 0.35), _Pool(5, 6, 0.2)]}
CONTRAST_FLOOR_HU = 200.0  # tissue at or above this is in the tagged range (the truth's contrast mask)


@dataclass
class _Touching:
    """A tagged structure placed against the colon at a frame control point (fractional)."""

    kind: str  # bone_mask, bowel_mask or vessel_mask
    control: float
    direction: tuple  # from the colon's axis towards the structure (LPS)
    wall_mm: float  # soft tissue kept between it and the lumen (0: they touch)
    shape: str  # ellipsoid, column, ring or tube
    size: tuple  # semi-axes (x, y, z) mm; a ring's (major radius, minor radius); a tube's (radius, half-length)
    hu: float


_TOUCHING = (
    _Touching("bone_mask", 1.0, (0, 1, 0), 1.5, "ellipsoid", (30.0, 9.0, 40.0), HU["bone"]),  # sacrum
    _Touching("bone_mask", 14.4, (0, 1, 0), 0.0, "column", (15.0, 13.0, 40.0), HU["bone"]),  # vertebral column
    _Touching("bone_mask", 9.5, (1, 0, 0), 2.0, "ellipsoid", (6.0, 25.0, 45.0), HU["bone"]),  # iliac blade
    _Touching("bowel_mask", 21.5, (1, -1, 0), 0.0, "ring", (18.0, 8.0), 500.0),
    _Touching("bowel_mask", 20.0, (1, 0, 0), 1.0, "ring", (16.0, 8.0), 800.0),
    _Touching("bowel_mask", 16.5, (0, 1, 0), 1.5, "ring", (16.0, 7.0), 400.0),
    _Touching("bowel_mask", 4.5, (-1, 0, 0), 2.5, "ring", (14.0, 7.0), 250.0),
    _Touching("vessel_mask", 10.5, (-1, 0, 0), 1.5, "tube", (4.0, 60.0), 300.0),
    _Touching("vessel_mask", 19.5, (0, 1, 0), 1.0, "tube", (4.0, 60.0), 320.0),
)


def _touching_anatomy(hu: np.ndarray, geometry: ImageGeometry, frame: _Frame, rng) -> dict:
    """Paint :data:`_TOUCHING` into ``hu`` (outside the colon and its wall): ``{kind: mask}``."""
    tree = cKDTree(frame.points)
    masks = {kind: np.zeros(geometry.shape, dtype=bool) for kind in ("bone_mask", "bowel_mask", "vessel_mask")}
    for item in _TOUCHING:
        sample = int(
            np.searchsorted(frame.arc, np.interp(item.control, np.arange(len(frame.control_arc)), frame.control_arc))
        )
        sample = min(sample, len(frame.arc) - 1)
        centre, radius = frame.points[sample], float(frame.radius[sample])
        tangent = frame.points[min(sample + 3, len(frame.arc) - 1)] - frame.points[max(sample - 3, 0)]
        tangent /= np.linalg.norm(tangent)
        u = np.asarray(item.direction, dtype=float)
        u -= (u @ tangent) * tangent  # square to the colon's axis
        u /= np.linalg.norm(u)
        voxels, points = _box_points(geometry, centre, radius, item)
        inside = _inside(points, centre, radius, u, tangent, item)
        voxels, points = voxels[inside], points[inside]
        distance, index = tree.query(points, workers=-1)
        clear = distance - frame.radius[index] > item.wall_mm
        voxels = tuple(voxels[clear].T)
        value = item.hu * (1.0 + 0.05 * rng.standard_normal())
        if item.shape == "column":  # cortical shell, marrow inside
            core = _inside(points[clear], centre, radius, u, tangent, item, scale=0.7)
            hu[voxels] = np.where(core, HU["marrow"], value)
        else:
            hu[voxels] = value
        masks[item.kind][voxels] = True
    return masks


def _box_points(geometry: ImageGeometry, centre, radius: float, item: _Touching):
    """The grid's voxels (and their LPS points) within the structure's reach of ``centre``."""
    size = item.size
    extent = {"ring": 2.0 * (size[0] + size[1]), "tube": size[0] + size[1], "column": 2.0 * max(size[:2])}
    reach = radius + item.wall_mm + extent.get(item.shape, 1.8 * max(size))
    corners = np.array([[dx, dy, dz] for dx in (-1, 1) for dy in (-1, 1) for dz in (-1, 1)]) * reach + centre
    if item.shape == "column":  # from below the contact to the top of the scan
        corners[:, 2] = np.where(corners[:, 2] > centre[2], 1e4, centre[2] - item.size[2])
    zyx = geometry.lps_to_zyx(corners)
    lower = np.clip(np.floor(zyx.min(axis=0)).astype(int), 0, geometry.shape)
    upper = np.clip(np.ceil(zyx.max(axis=0)).astype(int) + 1, 0, geometry.shape)
    grid = np.stack(np.meshgrid(*[np.arange(lo, hi) for lo, hi in zip(lower, upper)], indexing="ij"), axis=-1)
    voxels = grid.reshape(-1, 3)
    return voxels, geometry.zyx_to_lps(voxels)


def _inside(points, centre, radius: float, u, tangent, item: _Touching, scale: float = 1.0) -> np.ndarray:
    """Whether LPS ``points`` lie in the structure (its near side reaching into the colon's wall)."""
    size = np.asarray(item.size, dtype=float)
    if item.shape == "ellipsoid":
        middle = centre + u * (radius + item.wall_mm + 0.7 * float(np.abs(u) @ size))
        return _ellipse(points, middle, size * scale) <= 1.0
    if item.shape == "column":  # along z, elliptic in x and y
        middle = centre + u * (radius + item.wall_mm + 0.7 * float(np.abs(u[:2]) @ size[:2]))
        return (_ellipse(points[:, :2], middle[:2], size[:2] * scale) <= 1.0) & (points[:, 2] >= centre[2] - size[2])
    if item.shape == "ring":  # a loop in the plane of u and the colon's axis
        major, minor = size
        middle = centre + u * (radius + item.wall_mm + major + 0.6 * minor)
        q = points - middle
        a, b = q @ u, q @ tangent
        c = np.linalg.norm(q - np.outer(a, u) - np.outer(b, tangent), axis=1)
        return np.hypot(np.hypot(a, b) - major, c) <= minor
    # a straight tube along the colon's axis
    tube_radius, half_length = size
    middle = centre + u * (radius + item.wall_mm + 0.6 * tube_radius)
    q = points - middle
    along = q @ tangent
    return (np.linalg.norm(q - np.outer(along, tangent), axis=1) <= tube_radius) & (np.abs(along) <= half_length)


def _paint_colon(hu: np.ndarray, geometry: ImageGeometry, frame: _Frame, gravity, pool_levels, collapse):
    """The colon into ``hu``: voxels near the frame, with partial volume from the distance to the wall
    and to the fluid level. Returns the truth ``(lumen, fluid)`` masks (voxel centre inside the wall)."""
    flat, signed, index, normal, points = _tube(geometry, cKDTree(frame.points), frame.radius)
    if collapse is not None:
        start, length = collapse
        collapsed = (frame.arc[index] >= start) & (frame.arc[index] <= start + length)
        flat, signed, index, normal, points = (a[~collapsed] for a in (flat, signed, index, normal, points))
    inside_fraction = np.clip(0.5 - signed / _extent_along(normal, geometry), 0.0, 1.0)
    height = points @ gravity
    level = np.full(flat.size, np.inf)
    for lo, hi, pool_level in pool_levels:
        level[(index >= lo) & (index < hi)] = pool_level
    fluid_fraction = np.clip(
        0.5 + (height - level) / _extent_along(np.tile(gravity, (flat.size, 1)), geometry), 0.0, 1.0
    )
    content = HU["air"] * (1.0 - fluid_fraction) + HU["fluid"] * fluid_fraction
    tissue = hu.reshape(-1)[flat]
    hu.reshape(-1)[flat] = (tissue * (1.0 - inside_fraction) + content * inside_fraction).astype(np.float32)
    lumen = np.zeros(geometry.shape, dtype=np.uint8)
    lumen.reshape(-1)[flat[signed < 0]] = 1
    fluid = np.zeros(geometry.shape, dtype=np.uint8)
    fluid.reshape(-1)[flat[(signed < 0) & (height > level)]] = 1
    return lumen, fluid


@dataclass
class _PoolSpec:
    """A fluid pool of the mask-based phantom: where (fraction of the midline), how deep, how tagged."""

    where: float  # along the reference midline, 0 = rectum, 1 = caecum
    depth_mm: float  # level below the lumen's lowest point there (a large depth drowns the stretch)
    tagging_hu: float


CONTRAST_HU = {"vessel": 300.0, "kidney": 230.0, "bladder": 450.0, "bone": 700.0}


def _ellipsoid(lps: np.ndarray, index, semi_mm, spacing_zyx) -> np.ndarray:
    """The voxels of the grid whose centres (``lps``) lie in the axis-aligned ellipsoid of
    semi-axes ``semi_mm`` round voxel ``index``'s centre, tested only in the box that can hold it."""
    reach = np.ceil(float(np.max(semi_mm)) / np.asarray(spacing_zyx)).astype(int) + 1
    box = tuple(slice(max(int(i) - r, 0), int(i) + r + 1) for i, r in zip(index, reach))
    inside = np.zeros(lps.shape[:-1], dtype=bool)
    inside[box] = (_ellipse(lps[box].reshape(-1, 3), lps[tuple(index)], semi_mm) <= 1.0).reshape(inside[box].shape)
    return inside


def _smooth_field(rng, shape, spacing_zyx, correlation_mm: float) -> np.ndarray:
    """Unit-variance Gaussian random field correlated over ``correlation_mm``."""
    field = ndimage.gaussian_filter(
        rng.normal(size=shape).astype(np.float32), sigma=[correlation_mm / s for s in spacing_zyx], output=np.float32
    )
    return field / max(float(field.std()), 1e-6)


def colon_mask_ct_phantom(
    lumen: np.ndarray,
    lumen_geometry: ImageGeometry,
    midline_lps: np.ndarray,
    *,
    position: str = "supine",
    seed: int = 0,
    noise_hu: float = 40.0,
    blur_fwhm_mm: float = 1.5,
    tilt_deg: float = 3.0,
    margin_mm: float = 25.0,
    pools: int = 9,
    stool_lumps: int = 12,
) -> Phantom:
    """A CT colonography scan built round a real colon segmentation, with hard tagged fluid.

    The lumen of ``lumen`` (a real colon's mask) is air, except for tagged-fluid pools that fill
    each chosen stretch to a flat level (the connected lumen below it: a level above a sagging
    stretch's top drowns it, with air on both sides): ordinary pools, thin layers (2-3 mm),
    pools at the rectum and the caecum, and pools under haustral folds wherever the real colon
    has them. The levels are perpendicular to a gravity tilted ``tilt_deg`` from the nominal
    ``position`` (a patient not quite supine); tagging is weak for some pools (+200 to +300 HU)
    and heterogeneous (a smooth random field); tagged stool lumps sit on the dependent wall. Round
    the colon: fat and soft tissue, outside air, a contrast-filled vessel, kidneys, a bladder and
    bone, all at least 4 mm from the lumen (they must stay out of the result). Blur (FWHM) and
    noise of low-dose CT finish it.

    Truth convention: the lumen (air, fluid and stool) is ``lumen`` itself, on the CT grid (a
    voxel is lumen when its centre is inside); tagged stool and fluid are lumen.

    Parameters
    ----------
    lumen, lumen_geometry
        The colon mask and its grid; the CT's grid is this one widened by ``margin_mm``.
    midline_lps
        ``(N, 3)`` points from the rectum to the caecum along the colon (where pools are put).
    position
        Nominal patient position (the one a reader would be told).
    seed
        Seed of every random choice.
    noise_hu, blur_fwhm_mm
        Image noise (standard deviation) and blur (full width at half maximum).
    tilt_deg
        Angle between the true gravity (the fluid levels) and the nominal position's.
    margin_mm
        Body round the colon's bounding box.
    pools, stool_lumps
        Counts.

    Returns
    -------
    Phantom
        ``mask`` is the CT (``int16`` HU); ``truth`` holds ``lumen_mask``, ``fluid_mask``,
        ``contrast_mask`` (the structures that must stay out), ``pools`` (one record each:
        ``label`` in ``pool_labels``, volume in mL, tagging HU, kind), ``pool_labels``,
        ``rectum_lps``, ``caecum_lps``, ``position``.
    """
    rng = np.random.default_rng(seed)
    spacing = np.asarray(lumen_geometry.spacing_zyx)
    mask, lumen_fraction, geometry = _smooth_lumen(lumen, lumen_geometry, margin_mm)
    shape = mask.shape
    zyx = np.indices(shape, dtype=np.float32).reshape(3, -1).T
    lps = geometry.zyx_to_lps(zyx).reshape(*shape, 3).astype(np.float32)
    del zyx
    gravity = _tilted_gravity(position, tilt_deg, rng)
    height = lps @ gravity.astype(np.float32)  # larger is lower (dependent)
    hu, contrast = _body_and_contrast(lps, mask, spacing, margin_mm, rng)
    midline = np.asarray(midline_lps, dtype=float)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(midline, axis=0), axis=1))])
    pools_found = _fluid_pools(mask, lps, height, midline, arc, geometry, pools, rng)
    content, stool = _lumen_content(mask, lps, height, gravity, geometry, lumen_fraction, pools_found, stool_lumps, rng)
    del lps, height
    hu = hu * (1.0 - lumen_fraction) + content * lumen_fraction
    del content, lumen_fraction
    ct = _scan(hu, blur_fwhm_mm / 2.3548, spacing, noise_hu, rng)
    truth = {
        "kind": "colon-mask-ct",
        "position": canonical(position),
        "gravity_lps": gravity.tolist(),
        "closed": False,
        "lumen_mask": mask.astype(np.uint8),
        "fluid_mask": ((pools_found.labels > 0) | stool).astype(np.uint8),
        "pool_labels": pools_found.labels,
        "contrast_mask": contrast.astype(np.uint8),
        "pools": pools_found.records,
        "rectum_lps": midline[int(np.searchsorted(arc, 15.0))].tolist(),
        "caecum_lps": midline[int(np.searchsorted(arc, arc[-1] - 20.0))].tolist(),
        "seed": seed,
        "noise_hu": noise_hu,
        "blur_fwhm_mm": blur_fwhm_mm,
    }
    return Phantom(ct, geometry, truth)


def _smooth_lumen(lumen: np.ndarray, lumen_geometry: ImageGeometry, margin_mm: float):
    """A smooth wall: the mask's staircase blurred (1 mm) is the occupancy, its half level the truth,
    and the partial volume of a voxel rises with the occupancy across about one voxel.
    ``(mask, lumen fraction, the grid widened by margin_mm)``."""
    spacing = np.asarray(lumen_geometry.spacing_zyx)
    pad = np.ceil(margin_mm / spacing).astype(int)
    occupancy = ndimage.gaussian_filter(
        np.pad(np.asarray(lumen) != 0, [(p, p) for p in pad]).astype(np.float32),
        sigma=[1.0 / s for s in spacing],
        output=np.float32,
    )
    mask = occupancy > 0.5
    lumen_fraction = np.clip(0.5 + (occupancy - 0.5) * 2.5, 0.0, 1.0)
    del occupancy
    return mask, lumen_fraction, lumen_geometry.crop(-pad, np.asarray(lumen.shape) + pad)


def _tilted_gravity(position: str, tilt_deg: float, rng) -> np.ndarray:
    """True gravity: the nominal position's tilted by ``tilt_deg`` about a random axis normal to it."""
    nominal = gravity_lps(position)
    axis = np.cross(nominal, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    angle = np.radians(tilt_deg)
    return nominal * np.cos(angle) + np.cross(axis, nominal) * np.sin(angle)


def _body_and_contrast(lps: np.ndarray, mask: np.ndarray, spacing, margin_mm: float, rng):
    """The body's HU round the colon, and the contrast structures placed in it: ``(hu, contrast)``.

    The body is a rounded box (superellipse, power 6) round the colon along z, wide enough that the
    whole colon lies in its soft tissue, with fat under the skin. Contrast structures (kidneys, a
    bladder, a vessel along z, a vertebral column behind the colon) stay at least 4 mm from the
    lumen, so they never touch it.
    """
    shape = mask.shape
    colon = lps[mask]
    centre = colon.mean(axis=0)
    semi = 0.5 * (np.ptp(colon, axis=0)[:2]) + margin_mm * 0.8

    def superellipse(points: np.ndarray) -> np.ndarray:
        return np.abs((points[..., 0] - centre[0]) / semi[0]) ** 6 + np.abs((points[..., 1] - centre[1]) / semi[1]) ** 6

    semi = semi * max(1.0, float(superellipse(colon).max()) / 0.6) ** (1.0 / 6.0)
    radial = superellipse(lps)
    hu = np.full(shape, HU["air"], dtype=np.float32)
    hu[radial <= 1.0] = HU["fat"]
    hu[radial <= 0.85] = HU["soft"]
    clearance = ndimage.distance_transform_edt(~mask, sampling=spacing) >= 4.0
    contrast = np.zeros(shape, dtype=bool)
    low, high = colon.min(axis=0), colon.max(axis=0)
    del colon
    allowed = clearance & (radial <= 0.85)
    free = np.argwhere(clearance & (radial <= 0.7))
    del clearance, radial

    def place(kind: str, inside: np.ndarray) -> None:
        region = inside & allowed
        hu[region] = CONTRAST_HU[kind] + 20.0 * _smooth_field(rng, shape, spacing, 3.0)[region]
        contrast[region] = True

    mid = 0.5 * (low + high)
    organs = (("kidney", (22.0, 18.0, 45.0)), ("kidney", (22.0, 18.0, 45.0)), ("bladder", (35.0, 30.0, 25.0)))
    for kind, size_mm in organs:  # centred on a random free point, clipped by the clearance
        index = free[rng.integers(len(free))]
        place(kind, _ellipsoid(lps, index, np.asarray(size_mm), spacing))
    vessel_x, vessel_y = mid[0] + rng.uniform(-20, 20), mid[1] + rng.uniform(-10, 10)
    place("vessel", np.hypot(lps[..., 0] - vessel_x, lps[..., 1] - vessel_y) <= 8.0)
    place("bone", np.hypot((lps[..., 0] - mid[0]) / 20.0, (lps[..., 1] - high[1] - 5.0) / 18.0) <= 1.0)
    return hu, contrast


@dataclass
class _Pools:
    """The fluid pools of the mask-based phantom: a label grid, a record and a level (height) each."""

    labels: np.ndarray
    records: list
    levels: list
    distance_to_wall: np.ndarray


_POOL_KINDS = ("rectum", "caecum", "thin", "thin", "weak", "drowned", "ordinary", "ordinary", "ordinary")


def _fluid_pools(mask, lps, height, midline, arc, geometry: ImageGeometry, pools: int, rng) -> _Pools:
    """Fluid pools along the midline, each the connected lumen below a flat level (at most 60 mL)."""
    spacing = np.asarray(geometry.spacing_zyx)
    distance_to_wall = ndimage.distance_transform_edt(mask, sampling=spacing)
    kinds = list(_POOL_KINDS)
    kinds = (kinds * (pools // len(kinds) + 1))[:pools]
    found = _Pools(np.zeros(mask.shape, dtype=np.int16), [], [], distance_to_wall)
    lumen_points = np.argwhere(mask)
    near_index = cKDTree(midline).query(lps[mask], workers=-1)[1]
    for k, kind in enumerate(kinds):
        where = {"rectum": 0.02, "caecum": 0.97}.get(kind, rng.uniform(0.08, 0.92))
        target = int(np.searchsorted(arc, where * arc[-1]))
        # the stretch's lumen within 20 mm of the midline point there; its lowest voxel
        stretch = np.abs(arc[near_index] - arc[target]) < 20.0
        if not stretch.any():
            continue
        candidates = lumen_points[stretch]
        candidates = candidates[found.labels[tuple(candidates.T)] == 0]  # not in an earlier pool
        if not len(candidates):
            continue
        _add_pool(found, k + 1, kind, candidates, mask, height, geometry, rng)
    return found


def _add_pool(found: _Pools, label: int, kind: str, candidates, mask, height, geometry: ImageGeometry, rng) -> None:
    """One pool of ``kind`` filled from the lowest of ``candidates`` up to its depth (shallower if too big)."""
    deepest = candidates[np.argmax(height[tuple(candidates.T)])]
    lowest = float(height[tuple(deepest)])
    depth = {
        "thin": rng.uniform(2.0, 3.0),
        "drowned": 60.0,
        "rectum": rng.uniform(6.0, 12.0),
        "caecum": rng.uniform(8.0, 15.0),
    }.get(kind, rng.uniform(5.0, 14.0))
    tagging = rng.uniform(200.0, 300.0) if kind in ("weak", "thin") or rng.random() < 0.3 else rng.uniform(400, 800)
    # the connected lumen below the level, bounded (no more than 60 mL: a stretch, not the colon)
    for _ in range(10):
        below = mask & (height >= lowest - depth) & (found.labels == 0)
        labels, _ = ndimage.label(below)
        pool = labels == labels[tuple(deepest)]
        volume_ml = pool.sum() * geometry.voxel_volume_mm3 / 1000.0
        if volume_ml <= 60.0:
            break
        depth *= 0.7
    if not pool.any() or volume_ml > 60.0:
        return
    found.labels[pool] = label
    found.records.append(
        {"label": label, "kind": kind, "volume_ml": round(float(volume_ml), 2), "tagging_hu": round(tagging, 1)}
    )
    found.levels.append(lowest - depth)


def _lumen_content(mask, lps, height, gravity, geometry, lumen_fraction, pools: _Pools, stool_lumps: int, rng):
    """What fills the lumen, ``(content HU, stool mask)``: air, each pool's fluid mixed with the air
    above its level by how much of the voxel lies below it, and tagged stool lumps on the wall."""
    shape = mask.shape
    spacing = np.asarray(geometry.spacing_zyx)
    content = np.full(shape, HU["air"], dtype=np.float32)
    texture = _smooth_field(rng, shape, spacing, 4.0)
    across_level = float(_extent_along(gravity[None, :], geometry)[0])
    for record, level in zip(pools.records, pools.levels):
        pool = pools.labels == record["label"]
        zone = ndimage.binary_dilation(pool, iterations=2) & (lumen_fraction > 0) & ((pools.labels == 0) | pool)
        below = np.clip(0.5 + (height[zone] - level) / across_level, 0.0, 1.0)
        fluid_hu = record["tagging_hu"] * (1.0 + 0.15 * texture[zone])
        content[zone] = HU["air"] * (1.0 - below) + fluid_hu * below
    del texture
    wall = np.argwhere(mask & (pools.distance_to_wall < 2.0) & (pools.labels == 0))
    stool = np.zeros(shape, dtype=bool)
    for _ in range(stool_lumps):
        if not len(wall):
            break
        index = wall[rng.integers(len(wall))]
        radius = np.float32(rng.uniform(2.0, 4.0))  # (a float32 radius: the lumps' test stays in float32)
        stool |= _ellipsoid(lps, index, radius, spacing) & mask
    content[stool] = rng.uniform(300.0, 600.0)
    return content, stool
