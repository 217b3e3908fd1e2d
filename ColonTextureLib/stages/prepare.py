"""The prepare stage: the lumen the later stages work on, from the input mask.

:func:`prepare_lumen` checks the mask's values, keeps the lumen component that holds the given
endpoints (or the largest), snaps the endpoints to it, crops it with a margin and fills its holes.
Its :class:`Prepared` carries the report's ``endpoints``, ``components`` and ``warnings``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .. import warning_table
from ..arrays import (
    border_has_zero,
    boundary_voxels,
    component_counts,
    crop,
    fill_holes,
    flat_nonzero,
    label_components,
    nearest_voxel_within,
)
from ..errors import InputError
from ..geometry import ImageGeometry
from ..parameters import Parameters

__all__ = ["CROP_MARGIN_VOXELS", "Prepared", "prepare_lumen"]

CROP_MARGIN_VOXELS = 3  # empty voxels kept round the lumen (the Laplace boundary layer needs one)


@dataclass
class Prepared:
    """The prepared lumen and what the report says of it.

    Attributes
    ----------
    lumen
        The kept component, cropped, holes filled (``uint8``, 0/1).
    geometry
        Its grid.
    voxels
        The given endpoints: name (``"rectum"``, ``"caecum"``) -> voxel on the cropped grid.
    endpoints
        The report's ``endpoints`` section.
    components
        The report's ``components`` section.
    warnings
        What looked wrong about the mask (the report's ``warnings``).
    """

    lumen: np.ndarray
    geometry: ImageGeometry
    voxels: dict
    endpoints: dict
    components: dict
    warnings: list = field(default_factory=list)


def prepare_lumen(
    mask: np.ndarray, geometry: ImageGeometry, rectum, caecum, parameters: Parameters, *, label: int | None = None
) -> Prepared:
    """The lumen component holding the endpoints (or the largest), cropped with a margin, holes filled.

    Parameters
    ----------
    mask
        ``[z, y, x]`` mask on ``geometry``'s grid (nonzero, or ``label``, is the lumen). Only read: a
        ``uint8`` or ``bool`` mask is not copied.
    geometry
        The grid of ``mask``.
    rectum, caecum
        Given endpoints in LPS mm, or None. Each snaps to the nearest lumen voxel within
        ``parameters.endpoint_snap_mm``; both must lie in one component, which is the one kept.
    parameters
        Reads ``fill_holes`` and ``endpoint_snap_mm``.
    label
        One value of a label map to take as the lumen (None: every nonzero voxel).

    Returns
    -------
    Prepared
        The kept component cropped to its box with :data:`CROP_MARGIN_VOXELS` empty voxels round
        it, its holes filled where ``parameters.fill_holes``.

    Raises
    ------
    InputError
        For a mask that is not a 3D volume, holds NaN, looks like a CT, is empty or full, lacks
        ``label``; for an endpoint that is not finite or too far from the lumen; for endpoints in
        different components.
    """
    mask = np.asarray(mask)
    lumen = _check_mask_values(mask, label)
    # a lumen of one part, the usual case, is only counted: no label grid (four bytes a voxel of the box)
    parts, background_parts = component_counts(lumen, background=parameters.fill_holes)
    labels, count = (None, 1) if parts == 1 else label_components(lumen)
    # then its holes are the box's (the window below holds the lumen with a margin): none where the
    # background is one part that reaches the border
    no_holes = labels is None and background_parts == 1 and border_has_zero(lumen)
    chosen, endpoints = _endpoint_voxels(lumen, geometry, rectum, caecum, parameters.endpoint_snap_mm)
    component_of = {name: 1 if labels is None else int(labels[tuple(v)]) for name, v in chosen.items()}
    if len(set(component_of.values())) > 1:
        gap, where = _component_gap(labels, component_of["rectum"], component_of["caecum"], geometry)
        msg = (
            f"the rectum and caecum points lie in different parts of the lumen, {gap:.1f} mm apart at their "
            f"closest (near LPS {where[0]:.1f}, {where[1]:.1f}, {where[2]:.1f}); join the segmentation there "
            "or put both points in one part"
        )
        raise InputError(msg)
    # the lumen's voxels only (a small part of the box): their labels, the sizes, and the kept part's box
    flat = flat_nonzero(lumen)
    if labels is None:
        sizes, keep, kept = np.array([flat.size]), 1, flat
    else:
        del lumen
        flat_labels = labels.reshape(-1)[flat]
        sizes = np.bincount(flat_labels, minlength=count + 1)[1:]
        keep = next(iter(component_of.values())) if component_of else int(np.argmax(sizes)) + 1
        kept = flat[flat_labels == keep]  # (in grid order: the first and last voxels bound z)
        del flat_labels
    warnings = _mask_warnings(mask, label, sizes, keep)
    del flat
    row, plane = mask.shape[2], mask.shape[1] * mask.shape[2]
    y, x = (kept // row) % mask.shape[1], kept % row
    lower = np.array([kept[0] // plane, y.min(), x.min()], dtype=np.int64) - CROP_MARGIN_VOXELS
    upper = np.array([kept[-1] // plane, y.max(), x.max()], dtype=np.int64) + 1 + CROP_MARGIN_VOXELS
    del kept, y, x
    if labels is None:  # (the lumen's window, as bool)
        cropped = crop(lumen, lower, upper, nonzero=True)
        del lumen
    else:  # (the part kept, its window compared straight in)
        cropped = crop(labels, lower, upper, equal_to=keep)
        del labels
    filled = 0
    if parameters.fill_holes and not no_holes:  # (the window holds every voxel of the part kept, and only those)
        cropped = fill_holes(cropped, in_place=True)
        filled = int(np.count_nonzero(cropped)) - int(sizes[keep - 1])
    components = {
        "count": int(count),
        "kept_voxels": int(sizes[keep - 1]),
        "discarded_voxels": int(sizes.sum() - sizes[keep - 1]),
        "holes_filled_voxels": filled,
    }
    voxels = {name: v - lower for name, v in chosen.items()}
    # (a new bool array: its uint8 view is the 0/1 lumen, no copy)
    return Prepared(cropped.view(np.uint8), geometry.crop(lower, upper), voxels, endpoints, components, warnings)


def _snap_to_lumen(
    point_lps, lumen: np.ndarray, geometry: ImageGeometry, snap_mm: float, name: str
) -> tuple[np.ndarray, float]:
    """Voxel of the lumen at (or nearest to, within ``snap_mm``) a point; and how far it moved."""
    point = np.asarray(point_lps, dtype=float).reshape(3)
    if not np.all(np.isfinite(point)):
        msg = f"the {name} point must be three finite numbers (LPS mm), got {list(point_lps)}"
        raise InputError(msg)
    found = nearest_voxel_within(point, lumen, geometry, snap_mm)
    if found is not None:
        return found
    voxels = boundary_voxels(lumen)
    nearest = float(np.min(np.linalg.norm(geometry.zyx_to_lps(voxels) - point, axis=1))) if voxels.size else np.inf
    where = f"{nearest:.1f} mm from the nearest lumen voxel" if np.isfinite(nearest) else "not near any lumen voxel"
    msg = (
        f"the {name} point ({point[0]:.1f}, {point[1]:.1f}, {point[2]:.1f}) LPS mm is {where}, more than the "
        f"{snap_mm:g} mm allowed; place it inside the colon (coordinates are LPS millimetres)"
    )
    raise InputError(msg)


def _component_gap(labels: np.ndarray, a: int, b: int, geometry: ImageGeometry) -> tuple[float, np.ndarray]:
    """Closest approach (mm) between two labelled components, and the midpoint there (LPS)."""
    first = geometry.zyx_to_lps(boundary_voxels(labels == a))
    second = geometry.zyx_to_lps(boundary_voxels(labels == b))
    distance, index = cKDTree(second).query(first, workers=-1)
    best = int(np.argmin(distance))
    return float(distance[best]), 0.5 * (first[best] + second[index[best]])


def _check_mask_values(mask: np.ndarray, label: int | None = None) -> np.ndarray:
    """The lumen of a valid mask: nonzero where it is (or equals ``label``); the caller's own array
    where it is ``uint8`` or ``bool`` and no label is given, so only read it."""
    if mask.ndim != 3 or min(mask.shape) < 2:
        msg = f"the mask must be a 3D volume, got shape {mask.shape}"
        raise InputError(msg)
    if np.issubdtype(mask.dtype, np.floating) and not np.all(np.isfinite(mask)):
        msg = "the mask has NaN or infinite voxels"
        raise InputError(msg)
    unsigned = mask.dtype == bool or np.issubdtype(mask.dtype, np.unsignedinteger)
    low = 0 if unsigned else mask.min()  # (a pass over the box only where a value can be negative)
    if low < -100:
        msg = (
            f"the mask has values down to {low:g}: it looks like a CT, not a segmentation; "
            "run without --mask to segment the CT"
        )
        raise InputError(msg)
    if label is None and mask.dtype in (np.uint8, np.bool_):
        lumen = mask  # (every reader takes nonzero as the lumen: no boolean copy of the box)
    else:
        lumen = mask != 0 if label is None else mask == label
    count = int(np.count_nonzero(lumen))
    if count == 0 and label is not None:
        shown = ", ".join(f"{v:g}" for v in _label_values(mask)[:10]) or "none"
        msg = f"the mask has no voxel of label {label} (its nonzero values: {shown}); give one of them to --label"
        raise InputError(msg)
    if count == 0:
        msg = "the mask is empty (no nonzero voxel): nothing to texture"
        raise InputError(msg)
    if count == lumen.size:
        msg = "the mask is nonzero everywhere, so it has no lumen boundary (inverted mask?)"
        raise InputError(msg)
    return lumen


def _label_values(mask: np.ndarray) -> list:
    """The distinct nonzero values of a mask (a label map holds several)."""
    if mask.dtype == bool:
        return [1] if mask.any() else []
    if np.issubdtype(mask.dtype, np.integer) and mask.min() >= 0:
        high = int(mask.max())
        if high <= 1:  # a binary mask, the common case: no pass over the values
            return [1] if high == 1 else []
        if high < 1 << 16:  # counted over the nonzero voxels only (linear, not a sort)
            return [int(v) for v in np.flatnonzero(np.bincount(mask[mask != 0]))]
    return [v.item() for v in np.unique(mask) if v != 0]


def _mask_warnings(mask: np.ndarray, label: int | None, sizes: np.ndarray, keep: int) -> list[dict]:
    """Warnings about a mask that textures, but maybe not as meant."""
    warnings = []
    values = _label_values(mask) if label is None else []
    if len(values) > 1:
        shown = ", ".join(f"{v:g}" for v in values[:8]) + (", ..." if len(values) > 8 else "")
        warnings.append(warning_table.make("several-labels", count=len(values), shown=shown))
    total = int(sizes.sum())
    kept = int(sizes[keep - 1])
    if kept < warning_table.WARNINGS["small-part-kept"].threshold * total:
        percent = 100 * kept / total
        warnings.append(warning_table.make("small-part-kept", percent=percent, total=total, parts=len(sizes)))
    else:
        others = np.delete(sizes, keep - 1)
        second = int(others.max()) if others.size else 0
        if second > warning_table.WARNINGS["second-part-left"].threshold * kept:
            warnings.append(warning_table.make("second-part-left", voxels=second, percent=100 * second / kept))
    return warnings


def _endpoint_voxels(lumen, geometry, rectum, caecum, snap_mm) -> tuple[dict, dict]:
    """The given endpoints' lumen voxels, and their report entries."""
    voxels: dict[str, np.ndarray] = {}
    endpoints: dict[str, dict] = {}
    for name, point in (("rectum", rectum), ("caecum", caecum)):
        if point is None:
            continue
        voxel, moved = _snap_to_lumen(point, lumen, geometry, snap_mm, name)
        voxels[name] = voxel
        endpoints[name] = {"requested_lps": [float(x) for x in point], "snapped_mm": round(moved, 3), "source": "given"}
    return voxels, endpoints
