"""Phantoms with fine analytic surface relief (bumps and dimples) for normal-map baking (paper 2.2).

The paper's smoothing and decimation remove small surface details that normal mapping restores.
These phantoms carry such details with an analytic surface, so the normal that a renderer should
show at any point of the wall is known exactly: a straight tube and a torus whose wall radius
is ``r(theta, s) = r0 - sum_k h_k exp(-d_k^2 / (2 sigma_k^2))``, with ``theta`` the angle round the
axis, ``s`` the arc length along it (mm), ``d_k`` the distance (mm, in the unrolled wall) to bump
``k``, ``h_k`` its height (positive: a polyp standing into the lumen; negative: a dimple) and
``sigma_k`` its width (``width_mm`` is the full width at half height).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..arrays import wrap
from ..geometry import ImageGeometry
from .phantoms import Phantom, grid_around

__all__ = ["Bump", "bumpy_torus_phantom", "bumpy_tube_phantom", "random_bumps", "relief_normals"]

FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))
WALL_BAND_MM = 4.0  # voxels farther than this from the plain wall need no bump sum (bumps are lower)


@dataclass(frozen=True)
class Bump:
    """One Gaussian bump of the wall.

    Attributes
    ----------
    theta
        Angle round the axis (radians).
    s_mm
        Position along the axis (mm).
    height_mm
        Height into the lumen (mm; negative: a dimple).
    width_mm
        Full width at half height (mm).
    """

    theta: float
    s_mm: float
    height_mm: float
    width_mm: float

    @property
    def sigma_mm(self) -> float:
        return self.width_mm / FWHM_PER_SIGMA


def random_bumps(
    count: int, length_mm: float, *, heights_mm=(1.0, 3.0), widths_mm=(1.5, 3.0), end_margin_mm: float = 6.0, seed=0
) -> list[Bump]:
    """``count`` bumps and dimples (alternating) at random places, heights and widths."""
    rng = np.random.default_rng(seed)
    bumps = []
    for k in range(count):
        sign = 1.0 if k % 2 == 0 else -1.0
        bumps.append(
            Bump(
                float(rng.uniform(0.0, 2.0 * np.pi)),
                float(rng.uniform(end_margin_mm, length_mm - end_margin_mm)),
                sign * float(rng.uniform(*heights_mm)),
                float(rng.uniform(*widths_mm)),
            )
        )
    return bumps


def _relief(theta: np.ndarray, s: np.ndarray, r0: float, bumps, s_period: float | None):
    """Wall radius and its derivatives ``(r, dr/dtheta, dr/ds)`` at angles ``theta`` and positions ``s``."""
    r = np.full(np.shape(theta), float(r0))
    r_theta = np.zeros_like(r)
    r_s = np.zeros_like(r)
    for bump in bumps:
        d_theta = wrap(theta - bump.theta, 2.0 * np.pi)
        d_s = s - bump.s_mm if s_period is None else wrap(s - bump.s_mm, s_period)
        sigma2 = bump.sigma_mm**2
        g = bump.height_mm * np.exp(-((r0 * d_theta) ** 2 + d_s**2) / (2.0 * sigma2))
        r -= g
        r_theta += g * r0**2 * d_theta / sigma2
        r_s += g * d_s / sigma2
    return r, r_theta, r_s


def _tube_coordinates(points: np.ndarray, truth: dict):
    """(rho, theta, s) of LPS points about a straight tube's axis (+z from its rectum end)."""
    p = np.asarray(points, float) - np.asarray(truth["axis_origin_lps"])
    return np.hypot(p[:, 0], p[:, 1]), np.arctan2(p[:, 1], p[:, 0]), p[:, 2]


def _torus_coordinates(points: np.ndarray, truth: dict):
    """(rho, theta, s, phi, planar radius) of LPS points about a torus's ring (s = ring radius x phi)."""
    p = np.asarray(points, float) - np.asarray(truth["centre_lps"])
    planar = np.hypot(p[:, 0], p[:, 1])
    q = planar - truth["ring_radius_mm"]
    phi = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2.0 * np.pi)
    return np.hypot(q, p[:, 2]), np.arctan2(p[:, 2], q), truth["ring_radius_mm"] * phi, phi, planar


def _bumps_of(truth: dict) -> list[Bump]:
    return [Bump(**b) for b in truth["bumps"]]


def relief_normals(points: np.ndarray, truth: dict) -> np.ndarray:
    """Analytic unit wall normals (into the lumen) at the angle and axial position of ``points``.

    The normal is that of the analytic surface at the same ``(theta, s)`` as each point (which
    need not lie exactly on it): what a renderer should show there.
    """
    bumps = _bumps_of(truth)
    r0 = truth["wall_radius_mm"]
    if truth["kind"] == "bumpy-tube":
        _, theta, s = _tube_coordinates(points, truth)
        r, r_theta, r_s = _relief(theta, s, r0, bumps, None)
        e_rho = np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=1)
        e_theta = np.stack([-np.sin(theta), np.cos(theta), np.zeros_like(theta)], axis=1)
        e_s = np.broadcast_to([0.0, 0.0, 1.0], e_rho.shape)
        metric_s = np.ones_like(theta)  # d(arc along the wall)/ds
    else:
        _, theta, s, phi, _ = _torus_coordinates(points, truth)
        r, r_theta, r_s = _relief(theta, s, r0, bumps, 2.0 * np.pi * truth["ring_radius_mm"])
        radial = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
        up = np.broadcast_to([0.0, 0.0, 1.0], radial.shape)
        e_rho = np.cos(theta)[:, None] * radial + np.sin(theta)[:, None] * up
        e_theta = -np.sin(theta)[:, None] * radial + np.cos(theta)[:, None] * up
        e_s = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], axis=1)
        # at the wall point (radius r from the ring), s = R phi advances (R + r cos theta) / R mm per mm
        metric_s = (truth["ring_radius_mm"] + r * np.cos(theta)) / truth["ring_radius_mm"]
    # F = rho - r(theta, s) < 0 inside; the normal into the lumen is -grad F
    gradient = e_rho - (r_theta / r)[:, None] * e_theta - (r_s / metric_s)[:, None] * e_s
    normals = -gradient
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _voxelise(geometry: ImageGeometry, inside_of) -> np.ndarray:
    """Mask of the voxel centres ``inside_of(points)`` says are in the lumen, slice by slice."""
    mask = np.zeros(geometry.shape, dtype=np.uint8)
    _, ny, nx = geometry.shape
    yy, xx = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    for z in range(geometry.shape[0]):
        zyx = np.stack([np.full(yy.size, z), yy.ravel(), xx.ravel()], axis=1)
        mask[z] = inside_of(geometry.zyx_to_lps(zyx)).reshape(ny, nx)
    return mask


def bumpy_tube_phantom(
    *,
    spacing=(0.5, 0.5, 0.5),
    radius_mm: float = 8.0,
    length_mm: float = 50.0,
    bumps: list[Bump] | None = None,
    margin_mm: float = 4.0,
) -> Phantom:
    """A straight tube along +z (patient superior) with flat ends and Gaussian bumps and dimples.

    Parameters
    ----------
    spacing
        Voxel size (sx, sy, sz) in mm.
    radius_mm, length_mm
        Plain wall radius and tube length.
    bumps
        The relief (default: 12 bumps and dimples, 1-3 mm high, 1.5-3 mm wide, :func:`random_bumps`).
    margin_mm
        Empty border round the tube.

    Returns
    -------
    Phantom
        ``truth`` holds ``kind`` ``"bumpy-tube"``, ``axis_origin_lps``, ``wall_radius_mm``,
        ``bumps`` and the endpoints; :func:`relief_normals` gives the analytic normals.

    Examples
    --------
    >>> p = bumpy_tube_phantom(spacing=(1.0, 1.0, 1.0), length_mm=20.0, bumps=[Bump(0.0, 10.0, 2.0, 3.0)])
    >>> int(p.mask.sum()) > 0
    True
    """
    bumps = random_bumps(12, length_mm) if bumps is None else list(bumps)
    extent = radius_mm + max([0.0, *(-b.height_mm for b in bumps)])
    corners = np.array([[sx, sy, sz] for sx in (-extent, extent) for sy in (-extent, extent) for sz in (0, length_mm)])
    geometry = grid_around(corners, margin_mm, spacing)
    truth = {
        "kind": "bumpy-tube",
        "closed": False,
        "axis_origin_lps": [0.0, 0.0, 0.0],
        "wall_radius_mm": float(radius_mm),
        "length_mm": float(length_mm),
        "bumps": [b.__dict__ for b in bumps],
        "rectum_lps": [0.0, 0.0, 1.0],
        "caecum_lps": [0.0, 0.0, float(length_mm) - 1.0],
    }

    def inside(points: np.ndarray) -> np.ndarray:
        rho, theta, s = _tube_coordinates(points, truth)
        result = (rho < radius_mm - WALL_BAND_MM) & (s > 0) & (s < length_mm)
        band = (np.abs(rho - radius_mm) <= WALL_BAND_MM) & (s > 0) & (s < length_mm)
        result[band] = rho[band] < _relief(theta[band], s[band], radius_mm, bumps, None)[0]
        return result

    return Phantom(_voxelise(geometry, inside), geometry, truth)


def bumpy_torus_phantom(
    *,
    spacing=(0.5, 0.5, 0.5),
    ring_radius_mm: float = 30.0,
    tube_radius_mm: float = 8.0,
    bumps: list[Bump] | None = None,
    margin_mm: float = 4.0,
) -> Phantom:
    """A torus round the superior axis whose wall carries Gaussian bumps and dimples.

    ``s`` runs round the ring (``ring_radius_mm`` x the toroidal angle) and ``theta`` round the
    tube (the poloidal angle). Default relief: 60 bumps and dimples, 1-3 mm high and 1.5-3 mm wide.

    Examples
    --------
    >>> p = bumpy_torus_phantom(spacing=(1.0, 1.0, 1.0), bumps=[])
    >>> p.truth["closed"]
    True
    """
    if tube_radius_mm >= ring_radius_mm:
        msg = "tube radius must be smaller than ring radius"
        raise ValueError(msg)
    circumference = 2.0 * np.pi * ring_radius_mm
    bumps = random_bumps(60, circumference, end_margin_mm=0.0) if bumps is None else list(bumps)
    extent = ring_radius_mm + tube_radius_mm + max([0.0, *(-b.height_mm for b in bumps)])
    height = tube_radius_mm + max([0.0, *(-b.height_mm for b in bumps)])
    corners = np.array(
        [[sx, sy, sz] for sx in (-extent, extent) for sy in (-extent, extent) for sz in (-height, height)]
    )
    geometry = grid_around(corners, margin_mm, spacing)
    truth = {
        "kind": "bumpy-torus",
        "closed": True,
        "centre_lps": [0.0, 0.0, 0.0],
        "ring_radius_mm": float(ring_radius_mm),
        "wall_radius_mm": float(tube_radius_mm),
        "bumps": [b.__dict__ for b in bumps],
    }

    def inside(points: np.ndarray) -> np.ndarray:
        rho, theta, s, _, _ = _torus_coordinates(points, truth)
        result = rho < tube_radius_mm - WALL_BAND_MM
        band = np.abs(rho - tube_radius_mm) <= WALL_BAND_MM
        result[band] = rho[band] < _relief(theta[band], s[band], tube_radius_mm, bumps, circumference)[0]
        return result

    return Phantom(_voxelise(geometry, inside), geometry, truth)
