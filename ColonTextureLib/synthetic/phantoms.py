"""Analytic phantoms with known centrelines (paper Fig. 6): a torus and a colon-like tube.

Each phantom is a binary lumen mask on an (optionally anisotropic) grid plus its analytic
truth: the centreline as dense LPS samples, the radius along it, and the endpoints. The
abdominal CT phantom of the CT front end lives in :mod:`ColonTextureLib.synthetic.ct_phantom`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import ImageGeometry

__all__ = [
    "Phantom",
    "colon_frame_phantom",
    "curve_tube_mask",
    "grid_around",
    "torus_phantom",
    "tube_centreline",
    "tube_phantom",
    "write_phantom",
]

DEFAULT_SPACING = (0.7, 0.7, 1.0)


@dataclass
class Phantom:
    """A phantom lumen mask with its analytic truth.

    Attributes
    ----------
    mask
        ``uint8`` array ``[z, y, x]``, 1 inside the lumen.
    geometry
        Grid of ``mask`` in LPS mm.
    truth
        JSON-ready dict: ``kind``, ``closed``, ``centreline_lps`` (dense samples, mm),
        ``radius_mm`` per sample, ``rectum_lps``/``caecum_lps`` (open curves) and kind-specific
        parameters.
    """

    mask: np.ndarray
    geometry: ImageGeometry
    truth: dict = field(default_factory=dict)


def grid_around(points: np.ndarray, pad_mm: float, spacing, direction=None) -> ImageGeometry:
    """Axis-aligned grid (in the image frame) that covers ``points`` plus ``pad_mm``."""
    spacing = np.asarray(spacing, dtype=float)
    direction = np.eye(3) if direction is None else np.asarray(direction, dtype=float).reshape(3, 3)
    local = points @ direction  # coordinates along the image axes
    lower = local.min(axis=0) - pad_mm
    upper = local.max(axis=0) + pad_mm
    size_xyz = np.ceil((upper - lower) / spacing).astype(int) + 1
    origin = direction @ lower
    return ImageGeometry(
        (size_xyz[2], size_xyz[1], size_xyz[0]), tuple(spacing), tuple(origin), tuple(direction.reshape(-1))
    )


def _voxel_centres(geometry: ImageGeometry, z: int) -> np.ndarray:
    """LPS centres of every voxel in slice ``z``, shape ``(ny * nx, 3)``."""
    _, ny, nx = geometry.shape
    yy, xx = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    zyx = np.stack([np.full(yy.size, z), yy.ravel(), xx.ravel()], axis=1)
    return geometry.zyx_to_lps(zyx)


def curve_tube_mask(
    curve_lps: np.ndarray, radius_mm: np.ndarray, geometry: ImageGeometry, *, block: int = 4
) -> np.ndarray:
    """Voxelise a tube of varying radius around a densely sampled curve.

    A voxel is inside when its centre lies within ``radius_mm`` of the nearest curve sample,
    so the ends are closed by round caps. Only blocks of ``block**3`` voxels near the curve are
    tested voxel by voxel.

    Parameters
    ----------
    curve_lps
        ``(N, 3)`` curve samples in LPS mm, spaced well below the voxel size.
    radius_mm
        ``(N,)`` tube radius at each sample.
    geometry
        The grid to fill.
    block
        Edge of the coarse blocks (voxels) used to skip empty space.

    Returns
    -------
    numpy.ndarray
        ``uint8`` mask ``[z, y, x]``.
    """
    tree = cKDTree(curve_lps)
    shape = np.asarray(geometry.shape)
    reach = float(np.max(radius_mm))
    half_diagonal = 0.5 * float(np.linalg.norm(block * np.asarray(geometry.spacing)))
    counts = -(-shape // block)
    blocks = np.stack(np.meshgrid(*[np.arange(n) for n in counts], indexing="ij"), axis=-1).reshape(-1, 3)
    block_centres = geometry.zyx_to_lps(blocks * block + (block - 1) / 2.0)
    distance, _ = tree.query(block_centres, distance_upper_bound=reach + half_diagonal, workers=-1)
    near = blocks[np.isfinite(distance)]
    offsets = np.stack(np.meshgrid(*[np.arange(block)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    mask = np.zeros(geometry.shape, dtype=np.uint8)
    chunk = max(1, 2_000_000 // len(offsets))
    for start in range(0, len(near), chunk):
        voxels = (near[start : start + chunk, None, :] * block + offsets[None, :, :]).reshape(-1, 3)
        voxels = voxels[np.all(voxels < shape[None, :], axis=1)]
        d, index = tree.query(geometry.zyx_to_lps(voxels), distance_upper_bound=reach, workers=-1)
        hit = np.isfinite(d)
        inside = np.zeros(len(voxels), dtype=bool)
        inside[hit] = d[hit] < radius_mm[index[hit]]
        mask[tuple(voxels[inside].T)] = 1
    return mask


def _open_tube(points: np.ndarray, radius: np.ndarray, geometry: ImageGeometry, kind: str, **extra) -> Phantom:
    """The phantom of an open tube round ``points`` with its truth (curve, radius, length, ends)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    truth = {
        "kind": kind,
        "closed": False,
        "centreline_lps": points.tolist(),
        "radius_mm": radius.tolist(),
        "length_mm": float(arc[-1]),
        "rectum_lps": points[0].tolist(),
        "caecum_lps": points[-1].tolist(),
        **extra,
    }
    return Phantom(curve_tube_mask(points, radius, geometry), geometry, truth)


def torus_phantom(
    *,
    spacing=DEFAULT_SPACING,
    ring_radius_mm: float = 60.0,
    tube_radius_mm: float = 15.0,
    centre_lps=(0.0, 0.0, 0.0),
    margin_mm: float = 5.0,
    direction=None,
) -> Phantom:
    """Solid torus lumen whose ring lies in the axial (x, y) plane around the superior axis.

    The truth is a closed loop; ``toroidal_angle`` and ``poloidal_angle`` (in
    :func:`torus_angles`) are the analytic V and U references.

    Parameters
    ----------
    spacing
        Voxel size (sx, sy, sz) in mm.
    ring_radius_mm, tube_radius_mm
        Torus radii R and r in mm.
    centre_lps
        Torus centre.
    margin_mm
        Empty border around the torus.
    direction
        Optional direction matrix of the grid (the torus itself stays in LPS).

    Examples
    --------
    >>> p = torus_phantom(spacing=(2.0, 2.0, 2.0))
    >>> p.truth["closed"]
    True
    """
    if tube_radius_mm >= ring_radius_mm:
        msg = "tube radius must be smaller than ring radius"
        raise ValueError(msg)
    centre = np.asarray(centre_lps, dtype=float)
    extent = ring_radius_mm + tube_radius_mm
    corners = centre + np.array(
        [
            [sx, sy, sz]
            for sx in (-extent, extent)
            for sy in (-extent, extent)
            for sz in (-tube_radius_mm, tube_radius_mm)
        ]
    )
    geometry = grid_around(corners, margin_mm, spacing, direction)
    mask = np.zeros(geometry.shape, dtype=np.uint8)
    for z in range(geometry.shape[0]):
        p = _voxel_centres(geometry, z) - centre
        rho = np.hypot(p[:, 0], p[:, 1])
        mask[z] = ((rho - ring_radius_mm) ** 2 + p[:, 2] ** 2 < tube_radius_mm**2).reshape(geometry.shape[1:])
    angle = np.linspace(0.0, 2.0 * np.pi, 2048, endpoint=False)
    loop = centre + ring_radius_mm * np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], axis=1)
    truth = {
        "kind": "torus",
        "closed": True,
        "centre_lps": centre.tolist(),
        "axis_lps": [0.0, 0.0, 1.0],
        "ring_radius_mm": ring_radius_mm,
        "tube_radius_mm": tube_radius_mm,
        "centreline_lps": loop.tolist(),
        "radius_mm": [tube_radius_mm] * len(loop),
    }
    return Phantom(mask, geometry, truth)


def torus_angles(points_lps, truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """Analytic toroidal angle (along the ring) and poloidal angle (around the tube) in radians.

    The toroidal angle increases counter-clockwise seen from superior (about +z, the loop
    orientation the pipeline uses); the poloidal angle increases counter-clockwise about the
    heading (eq. 10), measured from the outward radial direction. Both in [0, 2 pi).
    """
    p = np.asarray(points_lps, dtype=float) - np.asarray(truth["centre_lps"])
    toroidal = np.arctan2(p[:, 1], p[:, 0])
    radial = np.stack([np.cos(toroidal), np.sin(toroidal), np.zeros_like(toroidal)], axis=1)
    offset = p - truth["ring_radius_mm"] * radial
    # counter-clockwise about the heading e_theta turns e_r towards e_theta x e_r = -e_z
    poloidal = np.arctan2(-offset[:, 2], np.sum(offset * radial, axis=1))
    return np.mod(toroidal, 2 * np.pi), np.mod(poloidal, 2 * np.pi)


def tube_centreline(
    samples: int = 4000,
    *,
    semi_axes_mm=(80.0, 50.0),
    rise_mm_per_rad: float = 20.0,
    turn_rad: float = 1.6 * np.pi,
    radius_range_mm=(10.0, 25.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Colon-like analytic curve: an elliptic helix (curvature and torsion) with varying radius.

    Returns ``(points, radius)``: ``(samples, 3)`` LPS points (mm, relative to the tube centre)
    and the tube radius at each, ``r(s) = mid - half * cos(3 pi s / L)``, from the narrow end
    (rectum, 10 mm) through wide and narrow segments to the wide end (caecum, 25 mm).
    """
    t = np.linspace(0.0, turn_rad, samples)
    a, b = semi_axes_mm
    points = np.stack([a * np.cos(t), b * np.sin(t), rise_mm_per_rad * t], axis=1)
    points -= points.mean(axis=0)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    low, high = radius_range_mm
    radius = 0.5 * (low + high) - 0.5 * (high - low) * np.cos(3.0 * np.pi * arc / arc[-1])
    return points, radius


def tube_phantom(
    *,
    spacing=DEFAULT_SPACING,
    radius_range_mm=(10.0, 25.0),
    centre_lps=(0.0, 0.0, 0.0),
    margin_mm: float = 5.0,
    direction=None,
    **curve,
) -> Phantom:
    """Colon-like curved tube of varying radius with round ends (paper Fig. 6a).

    Parameters
    ----------
    spacing
        Voxel size (sx, sy, sz) in mm.
    radius_range_mm
        Smallest and largest tube radius.
    centre_lps
        Where the curve's centroid is placed.
    margin_mm
        Empty border around the tube.
    direction
        Optional direction matrix of the grid.
    **curve
        Passed to :func:`tube_centreline`.

    Examples
    --------
    >>> p = tube_phantom(spacing=(2.0, 2.0, 2.0))
    >>> p.mask.dtype
    dtype('uint8')
    """
    points, radius = tube_centreline(radius_range_mm=radius_range_mm, **curve)
    points = points + np.asarray(centre_lps, dtype=float)
    geometry = grid_around(points, float(radius.max()) + margin_mm, spacing, direction)
    return _open_tube(points, radius, geometry, "tube")


# An anatomically ordered colon frame in LPS mm (x: patient left, y: posterior, z: superior)
# with a lumen radius at each control point: the rectum along the sacrum, the sigmoid loop
# swinging anteriorly, the descending colon up the left flank, the splenic flexure, the
# transverse colon sagging anteriorly, the hepatic flexure, the ascending colon down the right
# flank and the caecum in the right iliac fossa. It fits a 36 cm wide abdomen; segments keep
# at least 15 mm apart at every scale used here.
COLON_FRAME = np.array(
    [
        [0.0, 62.0, -178.0, 18.0],
        [2.0, 76.0, -140.0, 24.0],
        [4.0, 70.0, -102.0, 22.0],  # rectum
        [-10.0, 32.0, -72.0, 17.0],
        [-26.0, -6.0, -56.0, 17.0],
        [4.0, -38.0, -40.0, 17.0],  # sigmoid
        [46.0, -40.0, -56.0, 17.0],
        [76.0, -6.0, -82.0, 17.0],
        [92.0, 30.0, -62.0, 18.0],
        [104.0, 46.0, -16.0, 20.0],
        [108.0, 46.0, 42.0, 21.0],
        [102.0, 40.0, 98.0, 22.0],  # descending
        [88.0, 22.0, 140.0, 24.0],
        [60.0, -14.0, 134.0, 25.0],  # splenic flexure
        [28.0, -56.0, 92.0, 27.0],
        [-2.0, -66.0, 62.0, 27.0],
        [-36.0, -56.0, 80.0, 27.0],  # transverse
        [-76.0, -16.0, 116.0, 28.0],
        [-102.0, 20.0, 104.0, 29.0],  # hepatic flexure
        [-108.0, 40.0, 50.0, 30.0],
        [-104.0, 40.0, -8.0, 32.0],  # ascending
        [-96.0, 24.0, -56.0, 35.0],
        [-86.0, 8.0, -92.0, 30.0],  # caecum, pole
    ]
)
COLON_SEGMENTS = (
    "rectum",
    "rectum",
    "rectum",
    "sigmoid",
    "sigmoid",
    "sigmoid",
    "sigmoid",
    "sigmoid",
    "sigmoid",
    "descending",
    "descending",
    "descending",
    "splenic flexure",
    "splenic flexure",
    "transverse",
    "transverse",
    "transverse",
    "hepatic flexure",
    "hepatic flexure",
    "ascending",
    "ascending",
    "caecum",
    "caecum",
)


def _catmull_rom(control: np.ndarray, samples_per_segment: int = 200) -> np.ndarray:
    """Uniform Catmull-Rom curve through control points (end tangents by reflection)."""
    padded = np.vstack([2 * control[0] - control[1], control, 2 * control[-1] - control[-2]])
    t = np.linspace(0.0, 1.0, samples_per_segment, endpoint=False)[:, None]
    pieces = []
    for i in range(1, len(padded) - 2):
        p0, p1, p2, p3 = padded[i - 1], padded[i], padded[i + 1], padded[i + 2]
        pieces.append(
            0.5
            * ((2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3)
        )
    pieces.append(control[-1][None, :])
    return np.vstack(pieces)


def colon_frame_centreline(
    scale: float = 1.0, radius_scale: float = 1.0, *, smoothing_mm: float = 35.0, step_mm: float = 0.25
) -> tuple[np.ndarray, np.ndarray]:
    """Dense LPS samples of :data:`COLON_FRAME` (positions scaled about the origin) and the radius at each.

    The Catmull-Rom curve through the control points is smoothed along its length (Gaussian,
    ``smoothing_mm``; the end points stay) so that no bend is much tighter than the lumen is wide.
    """
    frame = np.column_stack([COLON_FRAME[:, :3] * scale, COLON_FRAME[:, 3] * radius_scale])
    dense = _catmull_rom(frame, 200)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense[:, :3], axis=0), axis=1))])
    s = np.arange(0.0, arc[-1], step_mm)
    samples = np.stack([np.interp(s, arc, dense[:, k]) for k in range(4)], axis=1)
    if smoothing_mm > 0:
        from scipy.ndimage import gaussian_filter1d  # (heavy: SciPy's ndimage, only to smooth the centreline)

        sigma = smoothing_mm / step_mm
        pad = min(int(4 * sigma), len(samples) - 2)
        # odd reflection about each end keeps the end points and their direction
        extended = np.vstack(
            [2 * samples[0] - samples[pad:0:-1], samples, 2 * samples[-1] - samples[-2 : -pad - 2 : -1]]
        )
        samples = gaussian_filter1d(extended, sigma, axis=0)[pad:-pad]
    return samples[:, :3], samples[:, 3]


def colon_frame_phantom(
    *, spacing=(0.8, 0.8, 0.7), scale: float = 1.1, radius_scale: float = 1.25, margin_mm: float = 5.0
) -> Phantom:
    """Large insufflated-colon-like lumen: a tube of anatomical calibre along :data:`COLON_FRAME`.

    With the defaults it is 1.1 m long, about 30 x 22 x 41 cm, and holds about 8 million voxels at
    0.8 x 0.8 x 0.7 mm, the size of an insufflated CT colonography colon; the benchmarks use it.
    """
    points, radius = colon_frame_centreline(scale, radius_scale)
    geometry = grid_around(points, float(radius.max()) + margin_mm, spacing)
    return _open_tube(points, radius, geometry, "colon-frame")


def write_phantom(phantom: Phantom, path: str | Path) -> tuple[Path, Path]:
    """Write the mask (any SimpleITK format, by extension) and ``<stem>.json`` with the truth."""
    import SimpleITK as sitk  # (heavy: SimpleITK, only to write the mask)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sitk.WriteImage(phantom.geometry.to_sitk(phantom.mask), str(path), useCompression=True)
    name = path.name
    for suffix in (".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd", ".nii"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
            break
    truth_path = path.with_name(name + ".json")
    truth = dict(phantom.truth)
    truth["geometry"] = phantom.geometry.to_dict()
    truth_path.write_text(json.dumps(truth, indent=1), encoding="utf-8")
    return path, truth_path


def touching_limbs_phantom(
    *,
    spacing=DEFAULT_SPACING,
    limb_gap_mm: float = 19.0,
    height_mm: float = 80.0,
    radius_mm: float = 8.0,
    bulge_mm: float = 2.5,
    patch_mm=(25.0, 45.0),
    margin_mm: float = 5.0,
) -> Phantom:
    """A U-shaped colon-like tube whose two limbs touch over a patch: a handle in the mask.

    Two straight vertical limbs ``limb_gap_mm`` apart (centre to centre) joined by a half circle
    at the top; over ``patch_mm`` (heights along the limbs) both limbs swell by ``bulge_mm`` so
    that they overlap by ``2 (radius + bulge) - gap`` there, as two stretches of a real colon
    that touch in a segmentation. The rectum is the bottom of the first limb, the caecum the
    bottom of the second; the truth curve is the U (the path through the limbs and the bend,
    not through the contact).

    Examples
    --------
    >>> p = touching_limbs_phantom(spacing=(1.5, 1.5, 1.5))
    >>> round(p.truth["overlap_mm"], 1)
    2.0
    """
    step = 0.05
    half = 0.5 * limb_gap_mm
    z = np.arange(0.0, height_mm, step)
    first = np.stack([np.full(z.size, -half), np.zeros(z.size), z], axis=1)
    angle = np.arange(np.pi, 0.0, -step / half)
    bend = np.stack([half * np.cos(angle), np.zeros(angle.size), height_mm + half * np.sin(angle)], axis=1)
    second = np.stack([np.full(z.size, half), np.zeros(z.size), z[::-1]], axis=1)
    points = np.concatenate([first, bend, second])
    height = points[:, 2]
    edge = 0.75  # mm: how sharply the bulge rises
    swell = 1.0 / (1.0 + np.exp(-(height - patch_mm[0]) / edge)) / (1.0 + np.exp((height - patch_mm[1]) / edge))
    swell[first.shape[0] : first.shape[0] + bend.shape[0]] = 0.0
    radius = radius_mm + bulge_mm * swell
    geometry = grid_around(points, float(radius.max()) + margin_mm, spacing)
    overlap = 2.0 * (radius_mm + bulge_mm) - limb_gap_mm
    return _open_tube(
        points, radius, geometry, "touching-limbs", limb_gap_mm=limb_gap_mm, patch_mm=list(patch_mm), overlap_mm=overlap
    )


def haustra_phantom(
    *,
    spacing=DEFAULT_SPACING,
    fold_depth: float = 0.7,
    fold_period_mm: float = 25.0,
    fold_width: float = 0.06,
    radius_range_mm=(14.0, 20.0),
    margin_mm: float = 5.0,
) -> Phantom:
    """The curved colon-like tube with deep haustra-like folds: sharp ring ridges every ``fold_period_mm``.

    Each fold narrows the lumen to ``1 - fold_depth`` of its radius over a Gaussian of relative
    width ``fold_width`` of the period, so the wall between two folds is a deep pouch, where
    Laplace streamlines of neighbouring wall points part most easily.

    Examples
    --------
    >>> p = haustra_phantom(spacing=(2.0, 2.0, 2.0))
    >>> p.truth["kind"]
    'haustra'
    """
    points, radius = tube_centreline(radius_range_mm=radius_range_mm)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    phase = np.mod(arc, fold_period_mm) / fold_period_mm
    radius = radius * (1.0 - fold_depth * np.exp(-0.5 * ((phase - 0.5) / fold_width) ** 2))
    geometry = grid_around(points, float(radius.max()) + margin_mm, spacing)
    return _open_tube(points, radius, geometry, "haustra", fold_depth=fold_depth, fold_period_mm=fold_period_mm)
