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

__all__ = ["HU", "abdomen_phantom"]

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
    rng = np.random.default_rng(seed)
    size = tuple(int(n) for n in size)
    spacing = tuple(float(s) for s in spacing)
    direction = np.eye(3) if direction is None else np.asarray(direction, dtype=float).reshape(3, 3)
    extent = np.asarray(size) * np.asarray(spacing)
    origin = direction @ (-(extent - np.asarray(spacing)) / 2.0)
    geometry = ImageGeometry((size[2], size[1], size[0]), spacing, tuple(origin), tuple(direction.reshape(-1)))
    gravity = gravity_lps(position)
    frame_points, frame_radius = colon_frame_centreline(1.0, 1.0)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(frame_points, axis=0), axis=1))])
    # haustral folds: indentations every ~28 mm outside the rectum and sigmoid
    control_arc = np.interp(np.arange(len(COLON_FRAME)), np.linspace(0, len(COLON_FRAME) - 1, len(arc)), arc)
    haustra = arc > control_arc[9]
    phase = rng.uniform(0, 2 * np.pi)
    folds = np.where(haustra, 0.12 * np.clip(np.cos(2 * np.pi * arc / 28.0 + phase), 0, None) ** 4, 0.0)
    radius = frame_radius * (1.0 - folds)
    tree = cKDTree(frame_points)

    pool_levels = []
    for pool in _POOLS[canonical(position)]:
        lo = np.searchsorted(arc, control_arc[pool.first])
        hi = np.searchsorted(arc, control_arc[pool.last])
        along = frame_points[lo:hi] @ gravity
        # a flat level: the pool's deepest cross-section filled to `depth` of its calibre
        deepest = int(np.argmax(along + radius[lo:hi]))
        level = along[deepest] + radius[lo + deepest] * (1 - 2 * pool.depth)
        pool_levels.append((lo, hi, level))

    hu = np.empty(geometry.shape, dtype=np.float32)
    _, ny, nx = geometry.shape
    yy, xx = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    for z in range(geometry.shape[0]):
        zyx = np.stack([np.full(yy.size, z), yy.ravel(), xx.ravel()], axis=1)
        hu[z] = _tissues(geometry.zyx_to_lps(zyx)).reshape(ny, nx)
    # colon: voxels near the frame, with partial volume from the distance to the wall and to the fluid level
    flat, signed, index, normal, points = _tube(geometry, tree, radius)
    if collapse is not None:
        start, length = collapse
        collapsed = (arc[index] >= start) & (arc[index] <= start + length)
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
    lumen.reshape(-1)[flat[signed < 0]] = 1  # the truth: voxel centre inside the wall
    fluid = np.zeros(geometry.shape, dtype=np.uint8)
    fluid.reshape(-1)[flat[(signed < 0) & (height > level)]] = 1
    if blur_mm > 0:
        hu = ndimage.gaussian_filter(hu, sigma=[blur_mm / s for s in geometry.spacing_zyx], output=np.float32)
    hu += rng.normal(0.0, noise_hu, size=hu.shape).astype(np.float32)
    ct = np.clip(np.rint(hu), -1024, 3071).astype(np.int16)
    truth = {
        "kind": "abdomen",
        "position": canonical(position),
        "gravity_lps": gravity.tolist(),
        "closed": False,
        "lumen_mask": lumen,
        "fluid_mask": fluid,
        "centreline_lps": frame_points.tolist(),
        "radius_mm": radius.tolist(),
        "rectum_lps": frame_points[int(np.searchsorted(arc, 15.0))].tolist(),
        "caecum_lps": frame_points[int(np.searchsorted(arc, arc[-1] - 20.0))].tolist(),
        "seed": seed,
    }
    return Phantom(ct, geometry, truth)
