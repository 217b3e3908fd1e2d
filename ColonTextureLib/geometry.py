"""Image geometry: the small object that ties a numpy volume to LPS millimetres.

Numpy volumes are indexed ``[z, y, x]`` (SimpleITK's ``GetArrayFromImage`` order). Physical
points are LPS millimetres, as in ITK and in Slicer's files::

    point_lps = origin + direction @ (spacing * [i, j, k])      # i = x index, j = y, k = z

where ``direction`` is ITK's direction matrix (its columns are the image axes in LPS).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import SimpleITK as sitk

__all__ = ["ImageGeometry", "downsample_mask"]


def _as_vector(values, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=float).reshape(-1)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        msg = f"{name} must be three finite numbers, got {values!r}"
        raise ValueError(msg)
    return array


@dataclass(frozen=True)
class ImageGeometry:
    """Grid of a 3D image in LPS millimetres.

    Parameters
    ----------
    shape
        Array shape ``(nz, ny, nx)``.
    spacing
        Voxel size ``(sx, sy, sz)`` in mm, ITK order (x first).
    origin
        LPS position of voxel ``[0, 0, 0]`` in mm.
    direction
        3 x 3 direction cosine matrix (columns are the x, y, z image axes in LPS).

    Examples
    --------
    >>> g = ImageGeometry((10, 20, 30), spacing=(0.7, 0.7, 1.0))
    >>> g.zyx_to_lps([[1, 0, 0]])
    array([[0., 0., 1.]])
    """

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: tuple[float, ...] = field(default=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))

    def __post_init__(self) -> None:
        shape = tuple(int(n) for n in self.shape)
        if len(shape) != 3 or min(shape) < 1:
            msg = f"shape must be three positive sizes (nz, ny, nx), got {self.shape!r}"
            raise ValueError(msg)
        spacing = _as_vector(self.spacing, "spacing")
        if np.any(spacing <= 0):
            msg = f"spacing must be positive millimetres, got {tuple(spacing)}"
            raise ValueError(msg)
        origin = _as_vector(self.origin, "origin")
        direction = np.asarray(self.direction, dtype=float).reshape(3, 3)
        if not np.allclose(direction.T @ direction, np.eye(3), atol=1e-4):
            msg = "direction must be an orthonormal 3 x 3 matrix"
            raise ValueError(msg)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "spacing", tuple(float(s) for s in spacing))
        object.__setattr__(self, "origin", tuple(float(o) for o in origin))
        object.__setattr__(self, "direction", tuple(float(d) for d in direction.reshape(-1)))

    # --- matrices -------------------------------------------------------------------------
    @property
    def direction_matrix(self) -> np.ndarray:
        """3 x 3 direction cosines (columns: image x, y, z axes in LPS)."""
        return np.asarray(self.direction).reshape(3, 3)

    @property
    def spacing_zyx(self) -> tuple[float, float, float]:
        """Spacing in array-axis order ``(sz, sy, sx)``, as ``scipy.ndimage`` expects."""
        return (self.spacing[2], self.spacing[1], self.spacing[0])

    @property
    def voxel_volume_mm3(self) -> float:
        return float(np.prod(self.spacing))

    def affine(self) -> np.ndarray:
        """4 x 4 matrix mapping homogeneous ``(i, j, k, 1)`` (x index first) to LPS mm."""
        matrix = np.eye(4)
        matrix[:3, :3] = self.direction_matrix * np.asarray(self.spacing)[None, :]
        matrix[:3, 3] = self.origin
        return matrix

    # --- point mapping --------------------------------------------------------------------
    def zyx_to_lps(self, zyx) -> np.ndarray:
        """Map ``(N, 3)`` continuous ``[z, y, x]`` indices to ``(N, 3)`` LPS points in mm."""
        zyx = np.asarray(zyx, dtype=float).reshape(-1, 3)
        ijk = zyx[:, ::-1]
        return ijk @ (self.direction_matrix * np.asarray(self.spacing)[None, :]).T + np.asarray(self.origin)

    def lps_to_zyx(self, points) -> np.ndarray:
        """Map ``(N, 3)`` LPS points in mm to continuous ``[z, y, x]`` indices."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        ijk = (points - np.asarray(self.origin)) @ self.direction_matrix / np.asarray(self.spacing)[None, :]
        return ijk[:, ::-1]

    def contains_zyx(self, zyx) -> np.ndarray:
        """Whether rounded ``[z, y, x]`` indices fall inside the grid."""
        index = np.rint(np.asarray(zyx, dtype=float).reshape(-1, 3)).astype(np.int64)
        return np.all((index >= 0) & (index < np.asarray(self.shape)[None, :]), axis=1)

    # --- derived grids --------------------------------------------------------------------
    def crop(self, lower_zyx, upper_zyx) -> ImageGeometry:
        """Geometry of the sub-grid ``[lower, upper)`` (``[z, y, x]`` voxel indices; may extend outside)."""
        lower = np.asarray(lower_zyx, dtype=int)
        upper = np.asarray(upper_zyx, dtype=int)
        origin = self.zyx_to_lps(lower[None, :])[0]
        return ImageGeometry(tuple(int(n) for n in upper - lower), self.spacing, tuple(origin), self.direction)

    def axis_of_world(self, world_axis: int) -> tuple[int, float]:
        """The array axis (0=z, 1=y, 2=x) most aligned with an LPS axis, and the sign of that alignment."""
        column = np.abs(self.direction_matrix[world_axis, :])  # contribution of image x, y, z to world axis
        image_axis = int(np.argmax(column))
        sign = float(np.sign(self.direction_matrix[world_axis, image_axis]))
        return 2 - image_axis, sign

    # --- SimpleITK bridge -----------------------------------------------------------------
    @classmethod
    def from_sitk(cls, image: sitk.Image) -> ImageGeometry:
        """Geometry of a 3D SimpleITK image."""
        if image.GetDimension() != 3:
            msg = f"expected a 3D image, got {image.GetDimension()}D"
            raise ValueError(msg)
        size = image.GetSize()
        return cls((size[2], size[1], size[0]), image.GetSpacing(), image.GetOrigin(), image.GetDirection())

    def to_sitk(self, array: np.ndarray) -> sitk.Image:
        """Wrap a ``[z, y, x]`` array of this geometry's shape as a SimpleITK image."""
        import SimpleITK as sitk  # (heavy: SimpleITK; geometry loads at start-up without it)

        if tuple(array.shape) != self.shape:
            msg = f"array shape {array.shape} does not match geometry shape {self.shape}"
            raise ValueError(msg)
        image = sitk.GetImageFromArray(array)
        image.SetSpacing(self.spacing)
        image.SetOrigin(self.origin)
        image.SetDirection(self.direction)
        return image

    def to_dict(self) -> dict:
        return {
            "shape_zyx": list(self.shape),
            "spacing": list(self.spacing),
            "origin": list(self.origin),
            "direction": list(self.direction),
        }


def block_counts(mask: np.ndarray) -> np.ndarray:
    """The nonzero voxels of each 2 x 2 x 2 block of ``mask`` (``uint8``, 0-8; zero-extended on odd axes).

    Block ``k`` covers voxels ``2 k`` and ``2 k + 1`` on every axis. Pairwise sums along x, then y,
    then z, in arrays of half the size and smaller: no grid-sized copy of the mask (allocating and
    filling a boolean and a padded copy of a large box costs more than the sums).

    Examples
    --------
    >>> block_counts(np.ones((3, 2, 2), np.uint8))[:, 0, 0].tolist()
    [8, 4]
    """
    block = _pair_sums(np.asarray(mask), 2, nonzero=True)
    block = _pair_sums(block, 1)
    return _pair_sums(block, 0)


def block_sums(values: np.ndarray) -> np.ndarray:
    """The sum over each 2 x 2 x 2 block of a ``uint8`` grid (zero-extended on odd axes; the caller
    keeps each block's sum within ``uint8``), by :func:`block_counts`' pairwise sums.

    Examples
    --------
    >>> block_sums(np.full((3, 2, 2), 3, np.uint8))[:, 0, 0].tolist()
    [24, 12]
    """
    return _pair_sums(_pair_sums(_pair_sums(np.asarray(values), 2), 1), 0)


def _pair_sums(values: np.ndarray, axis: int, *, nonzero: bool = False) -> np.ndarray:
    """Sums of voxels ``2 b`` and ``2 b + 1`` along ``axis`` (uint8; the last alone on an odd axis);
    ``nonzero``: of ``values != 0``."""
    count = values.shape[axis]

    def part(start: int) -> np.ndarray:
        index = [slice(None)] * values.ndim
        index[axis] = slice(start, None, 2)
        return values[tuple(index)]

    total = (part(0) != 0).view(np.uint8) if nonzero else part(0).copy()
    index = [slice(None)] * values.ndim
    index[axis] = slice(0, count // 2)
    total[tuple(index)] += (part(1) != 0) if nonzero else part(1)
    return total


def downsample_mask(
    mask: np.ndarray, geometry: ImageGeometry, *, factor: int = 2, pad: int = 0
) -> tuple[np.ndarray, ImageGeometry]:
    """Block-downsample a binary mask: a coarse voxel is inside when at least half its fine voxels are.

    Coarse voxel ``k`` covers fine voxels ``factor*k .. factor*k + factor - 1`` (the array is
    zero-extended to a multiple of ``factor``); ``pad`` adds empty coarse voxels round it.

    Returns
    -------
    mask, geometry
        ``bool`` coarse mask and its grid (spacing times ``factor``, same direction).
    """
    if factor == 2:
        return _padded_coarse(block_counts(mask) >= 4, geometry, factor, pad)
    inside = np.asarray(mask) != 0
    shape = [n + (-n % factor) for n in inside.shape]
    padded = np.zeros(shape, dtype=bool)
    padded[: inside.shape[0], : inside.shape[1], : inside.shape[2]] = inside
    # the block counts by strided sums along one axis at a time: NumPy 1.26 (Slicer 5.8) reduces a
    # large reshaped view over three axes at once hundreds of times slower (the same integers)
    count = padded.view(np.uint8) if factor**3 < 256 else padded.astype(np.uint16)
    for axis in range(3):
        count = sum(count[(slice(None),) * axis + (slice(k, None, factor),)] for k in range(factor))
    return _padded_coarse(count.astype(np.int32) * 2 >= factor**3, geometry, factor, pad)


def _padded_coarse(coarse: np.ndarray, geometry: ImageGeometry, factor: int, pad: int):
    """:func:`downsample_mask`'s coarse mask with ``pad`` empty voxels round it, and its grid."""
    if pad:
        coarse = np.pad(coarse, pad)
    centre = 0.5 * (factor - 1) - pad * factor
    origin = geometry.zyx_to_lps(np.array([[centre, centre, centre]]))[0]
    grid = ImageGeometry(coarse.shape, tuple(factor * np.asarray(geometry.spacing)), tuple(origin), geometry.direction)
    return coarse, grid
