"""Paper section 2.1: the colon lumen (air and tagged fluid) from a CT colonography scan.

1. Outside air (connected to the image border, on a coarse grid so a rectal tube does not join
   it to the colon) and lung-density air components are set aside.
2. Curvature anisotropic diffusion (ITK) smooths the CT, restricted to the box round the colon
   air candidates (the filter dominates the run time otherwise), with a time step stable for the
   voxel spacing.
3. Thresholds give air (<= -800 HU) and tagged fluid (>= +200 HU).
4. The vertical filter merges the partial-volume layer between air above and fluid below: along
   gravity (from the patient position and the direction cosines, not the array axes), a voxel
   lying within ``interface_gap_mm`` below air and above fluid joins the lumen.
5. The colon is the labelled component holding the rectum, caecum and seed points (or the
   largest air-holding one inside the body); fluid joins only where it lies in that lumen like a
   pool, a drowned stretch or a lump, and only its part that is plausibly colon content (split at
   walls' HU valleys; a level under the air; not at the border, far from or much larger than the
   air it touches), so bone, bowel loops, contrast-filled vessels and kidneys stay out.
   The lumen then takes its partial-volume skin (the voxels between its air and its fluid, and
   those past the level halfway from the wall to the lumen's content beside them) and enclosed
   holes are filled.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from ..arrays import (
    Threads,
    boundary_voxels,
    dilate,
    erode,
    fill_holes,
    in_labels,
    label_components,
    looks_binary,
    nearest_voxel_within,
    unique,
    worker_threads,
)
from ..errors import CancelledError, InputError
from ..geometry import ImageGeometry, downsample_mask
from ..parameters import SegmentationParameters
from ..position import canonical, gravity_lps
from ..progress import StageTimer

__all__ = ["SegmentationParameters", "SegmentationResult", "segment_colon", "stable_time_step"]


@dataclass
class SegmentationResult:
    """The colon mask on the CT grid and what was found on the way."""

    mask: np.ndarray
    report: dict


def stable_time_step(spacing) -> float:
    """A time step of ITK's 3D curvature anisotropic diffusion that is stable for the voxel spacing.

    ITK's stability bound is ``min spacing / 2^(N+1)`` (N = 3: ``EstimateOptimalTimeStep``), but
    the curvature filter itself warns above ``0.5 / 2^N`` whatever the spacing; 90 % of the smaller
    of the two satisfies both.
    """
    return 0.9 * min(float(min(spacing)), 1.0) / 16.0


def _checked_ct(ct) -> np.ndarray:
    """``ct`` as an array, refused unless it is a 3D CT in HU."""
    ct = np.asarray(ct)
    if ct.ndim != 3:
        msg = f"the CT must be a 3D volume, got shape {ct.shape}"
        raise InputError(msg)
    _check_ct(ct)
    return ct


def _check_ct(ct: np.ndarray) -> None:
    low, high = float(ct.min()), float(ct.max())
    if looks_binary(ct):
        values = np.unique(ct[:: max(1, ct.shape[0] // 16)])
        msg = "the input holds only the values {} - it looks like a binary mask; add --mask".format(
            ", ".join(f"{v:g}" for v in values)
        )
        raise InputError(msg)
    if low > -500 or high < 0:
        msg = (
            f"the CT values run from {low:g} to {high:g}: not Hounsfield units of an abdominal CT "
            "(air is about -1000 HU); check the rescale or pass a mask with --mask"
        )
        raise InputError(msg)


def _diffuse(image: sitk.Image, geometry: ImageGeometry, parameters: SegmentationParameters, report) -> sitk.Image:
    """ITK's curvature anisotropic diffusion, reporting (and honouring cancel) after every iteration."""
    diffusion = sitk.CurvatureAnisotropicDiffusionImageFilter()
    diffusion.SetTimeStep(stable_time_step(geometry.spacing))
    diffusion.SetConductanceParameter(parameters.diffusion_conductance)
    diffusion.SetNumberOfIterations(parameters.diffusion_iterations)
    stopped: list[BaseException] = []

    def iteration() -> None:
        try:
            report(diffusion.GetProgress())
        except CancelledError as error:
            stopped.append(error)
            diffusion.Abort()

    diffusion.AddCommand(sitk.sitkIterationEvent, iteration)
    try:
        return diffusion.Execute(image)
    except RuntimeError:
        if stopped:
            raise stopped[0] from None
        raise


def _outside_and_body(ct: np.ndarray, geometry: ImageGeometry, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Outside air (border-connected on a grid of ~2.5 mm cells, so a rectal tube does not connect it to
    the colon) and the body (everything else)."""
    factor = max(1, round(2.5 / min(geometry.spacing)))
    loose = ct < threshold
    coarse, _ = downsample_mask(loose, geometry, factor=factor)
    labels, _ = ndimage.label(coarse)
    border = unique(
        np.concatenate([labels[[0, -1]].ravel(), labels[:, [0, -1]].ravel(), labels[:, :, [0, -1]].ravel()])
    )
    outside_coarse = np.isin(labels, border[border > 0])
    outside_coarse = ndimage.binary_dilation(outside_coarse)  # reach the partial-volume skin
    outside = np.repeat(np.repeat(np.repeat(outside_coarse, factor, 0), factor, 1), factor, 2)
    outside = outside[: ct.shape[0], : ct.shape[1], : ct.shape[2]] & loose
    return outside, ~outside


def _gravity_axis(geometry: ImageGeometry, gravity_lps: np.ndarray) -> tuple[int, int, float]:
    """Array axis (0=z, 1=y, 2=x) closest to gravity, the sign of gravity along it, and |cos| of the angle."""
    along_image_axes = geometry.direction_matrix.T @ gravity_lps  # gravity in image x, y, z
    image_axis = int(np.argmax(np.abs(along_image_axes)))
    return 2 - image_axis, int(np.sign(along_image_axes[image_axis])), float(abs(along_image_axes[image_axis]))


def vertical_filter(air: np.ndarray, fluid: np.ndarray, axis: int, sign: int, gap_voxels: int) -> np.ndarray:
    """Voxels of the air-fluid partial-volume layer: neither air nor fluid, with the nearest air above
    and the nearest fluid below both within ``gap_voxels`` and at most ``gap_voxels + 1`` apart.

    "Above" is against gravity: gravity points along ``sign`` times array ``axis``.
    """
    if gap_voxels <= 0:
        return np.zeros_like(air)
    a = np.moveaxis(air, axis, 0)
    f = np.moveaxis(fluid, axis, 0)
    if sign < 0:  # make gravity point to increasing index
        a, f = a[::-1], f[::-1]
    # air j voxels above and fluid l below with j + l <= gap + 1 (the nearest ones, at most the gap
    # each), by shifted boolean passes: no whole-grid integer scans
    near_fluid = np.zeros_like(f)  # fluid within m voxels below
    layer = np.zeros_like(a)
    for m in range(1, gap_voxels + 1):
        near_fluid[:-m] |= f[m:]
        j = gap_voxels + 1 - m
        layer[j:] |= a[:-j] & near_fluid[j:]
    layer &= ~a
    layer &= ~f
    if sign < 0:
        layer = layer[::-1]
    return np.moveaxis(layer, 0, axis)


def _check_point(point, geometry: ImageGeometry, body: np.ndarray, name: str) -> None:
    """A point must lie in the CT and inside the body."""
    point = np.asarray(point, dtype=float).reshape(3)
    voxel = np.rint(geometry.lps_to_zyx(point[None, :])[0]).astype(int)
    where = f"the {name} point ({point[0]:.1f}, {point[1]:.1f}, {point[2]:.1f}) LPS mm"
    if np.any(voxel < 0) or np.any(voxel >= np.asarray(body.shape)):
        msg = f"{where} is outside the CT; coordinates are LPS millimetres"
        raise InputError(msg)
    if not body[tuple(voxel)]:
        msg = f"{where} lies outside the body; place it inside the colon (coordinates are LPS millimetres)"
        raise InputError(msg)


def _snap(
    point, candidates: np.ndarray, geometry: ImageGeometry, snap_mm: float, name: str, body: np.ndarray
) -> tuple[int, ...]:
    point = np.asarray(point, dtype=float).reshape(3)
    found = nearest_voxel_within(point, candidates, geometry, snap_mm)
    if found is not None:
        return tuple(found[0])
    msg = (
        f"the {name} point ({point[0]:.1f}, {point[1]:.1f}, {point[2]:.1f}) LPS mm is not within {snap_mm:g} mm of "
        "air or tagged fluid; place it inside the colon lumen"
    )
    raise InputError(msg)


def segment_colon(
    ct: np.ndarray,
    geometry: ImageGeometry,
    *,
    rectum=None,
    caecum=None,
    seeds: Sequence = (),
    position: str = "supine",
    parameters: SegmentationParameters | None = None,
    progress: Callable[[str, float], None] | None = None,
    cancel: Callable[[], bool] | None = None,
) -> SegmentationResult:
    """Colon lumen mask (air + tagged fluid) from a CT in HU.

    Parameters
    ----------
    ct
        ``[z, y, x]`` CT in Hounsfield units.
    geometry
        Its grid.
    rectum, caecum, seeds
        Points (LPS mm) inside the colon; the components holding them are kept. Without any,
        the largest air-holding component inside the body (not lung) is.
    position
        Patient position (``supine``, ``prone``, ``left-decubitus``, ``right-decubitus`` or a DICOM
        code such as ``HFS``): gravity's direction for the vertical filter.
    parameters
        :class:`SegmentationParameters`.
    progress
        ``progress("segment", fraction)`` after each step (the caller's stage timer reports 0 and 1).
    cancel
        Checked before each step; True raises :class:`~ColonTextureLib.errors.CancelledError`.

    Returns
    -------
    SegmentationResult

    Raises
    ------
    InputError
        For a non-CT input, points outside the body or far from any lumen, or no colon found.
    """
    parameters = parameters or SegmentationParameters()
    ct = _checked_ct(ct)
    step = StageTimer(progress, cancel, parent="segment")

    gravity = gravity_lps(position)
    axis, sign, alignment = _gravity_axis(geometry, gravity)

    with step("outside_and_lungs", 0.1):
        outside, body = _outside_and_body(ct, geometry, parameters.body_threshold_hu)
        gas, lung, lung_count = _bowel_gas(ct, geometry, body, parameters)
    points = [(name, p) for name, p in (("rectum", rectum), ("caecum", caecum)) if p is not None]
    points += [(f"seed {k + 1}", p) for k, p in enumerate(seeds)]
    for name, point in points:
        _check_point(point, geometry, body, name)
    if not gas.any():
        msg = f"no air inside the body below {parameters.air_threshold_hu:g} HU: is this a CT colonography scan?"
        raise InputError(msg)

    with step("crop", 0.15):
        lower, upper = _gas_box(gas, geometry, margin_mm=DIFFUSION_MARGIN_MM)
        box = tuple(slice(lo, hi) for lo, hi in zip(lower, upper))
        crop_geometry = geometry.crop(lower, upper)

    with step("diffusion", 0.6):
        image = crop_geometry.to_sitk(ct[box].astype(np.float32))
        if parameters.diffusion_iterations > 0:
            image = _diffuse(image, geometry, parameters, step.within("segment", 0.15, 0.6))
        smooth = sitk.GetArrayFromImage(image)
        del image

    with step("thresholds_and_vertical_filter", 0.7):
        found = _thresholds(smooth, body[box] & ~lung[box], geometry, axis, sign, parameters)

    with step("select", 0.85):
        gravity_ = _Gravity(axis, sign, found.gap)
        faces = [(lo == 0, hi == n) for lo, hi, n in zip(lower, upper, ct.shape)]  # the box's faces on the image's
        selection = _select_colon(found, gravity_, crop_geometry, body[box], points, parameters, smooth, faces)
        keep = fill_holes(selection.mask)

    mask = np.zeros(ct.shape, dtype=np.uint8)
    mask[box] = keep
    counts = _counts(found, selection, lung_count, outside, mask)
    report = {
        "parameters": parameters.to_dict(),
        "position": canonical(position),
        "gravity_lps": gravity.tolist(),
        "gravity_array_axis": "zyx"[axis],
        "gravity_axis_cosine": round(alignment, 4),
        "diffusion_time_step": stable_time_step(geometry.spacing),
        "diffusion_box_zyx": [list(map(int, lower)), list(map(int, upper))],
        "counts": counts,
        "bridges": [_bridge_record(a, b, crop_geometry) for a, b in selection.bridges],
        "pools": selection.pools,
        "timings_s": step.timings,
    }
    return SegmentationResult(mask, report)


def _counts(found, selection, lung_count: int, outside: np.ndarray, mask: np.ndarray) -> dict:
    return {
        "air_voxels": int(found.air.sum()),
        "fluid_voxels": int((found.fluid_labels > 0).sum()),
        "interface_voxels": int(found.layer.sum()),
        "selected_air_components": selection.air_components,
        "fluid_regions_kept": selection.fluid_kept,
        "fluid_regions_rejected": selection.fluid_rejected,
        "lung_components": lung_count,
        "outside_air_voxels": int(outside.sum()),
        "colon_voxels": int(mask.sum()),
    }


@dataclass
class _Thresholded:
    air: np.ndarray
    fluid_labels: np.ndarray
    layer: np.ndarray  # the air-fluid layer the vertical filter merges
    gap: int  # the vertical filter's reach in voxels


def _thresholds(smooth, inside, geometry: ImageGeometry, axis: int, sign: int, parameters) -> _Thresholded:
    """Air, tagged fluid regions, and the air-fluid layer between them (the vertical filter)."""
    air = (smooth <= parameters.air_threshold_hu) & inside
    fluid_labels = _fluid_regions((smooth >= parameters.fluid_low_hu) & inside, smooth >= parameters.fluid_threshold_hu)
    gap = int(np.floor(parameters.interface_gap_mm / geometry.spacing_zyx[axis]))
    layer = vertical_filter(air, fluid_labels > 0, axis, sign, gap) & inside
    return _Thresholded(air, fluid_labels, layer, gap)


DIFFUSION_MARGIN_MM = 30.0  # the diffusion runs on the box round the bowel gas plus this
LUNG_MIN_VOLUME_MM3 = 50_000.0  # a gas component this large whose mean is above lung_mean_hu is lung


def _bowel_gas(ct: np.ndarray, geometry: ImageGeometry, body: np.ndarray, parameters: SegmentationParameters):
    """Air inside the body that is not lung: ``(gas, lung, lung components)``."""
    air_raw = (ct <= parameters.air_threshold_hu) & body
    labels, count = label_components(air_raw)
    which = labels[air_raw]  # the air voxels only: no float64 copy of the CT
    sums = np.bincount(which, weights=ct[air_raw].astype(np.float64), minlength=count + 1)[1:]
    sizes = np.bincount(which, minlength=count + 1)[1:]
    means = sums / np.maximum(sizes, 1)
    is_lung = (means > parameters.lung_mean_hu) & (sizes * geometry.voxel_volume_mm3 > LUNG_MIN_VOLUME_MM3)
    lung_labels = np.flatnonzero(is_lung) + 1
    lung = in_labels(labels, lung_labels, count)
    if lung.any():
        lung = dilate(lung, 2)
    return air_raw & ~lung, lung, int(lung_labels.size)


def _gas_box(gas: np.ndarray, geometry: ImageGeometry, *, margin_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper (exclusive) voxel corners of the box round the gas, widened by ``margin_mm``."""
    margin = np.ceil(margin_mm / np.asarray(geometry.spacing_zyx)).astype(int)
    where = [np.flatnonzero(gas.any(axis=tuple(a for a in range(3) if a != k))) for k in range(3)]
    lower = np.maximum([w[0] for w in where] - margin, 0)
    upper = np.minimum([w[-1] + 1 for w in where] + margin, gas.shape)
    return lower, upper


def _bridge_record(start: np.ndarray, end: np.ndarray, geometry: ImageGeometry) -> dict:
    a, b = geometry.zyx_to_lps(np.stack([start, end]))
    return {
        "from_lps": a.round(2).tolist(),
        "to_lps": b.round(2).tolist(),
        "length_mm": round(float(np.linalg.norm(b - a)), 2),
    }


@dataclass
class _Gravity:
    axis: int  # array axis closest to gravity (0 = z, 1 = y, 2 = x)
    sign: int  # gravity points along sign * axis
    gap: int  # the vertical filter's reach in voxels


@dataclass
class _Selection:
    mask: np.ndarray
    air_components: int
    bridges: list
    fluid_kept: int
    fluid_rejected: int
    pools: list


FLUID_GROWTH_VOXELS = 8  # how far a tagged region grows out of its bright core, in voxels


def _fluid_regions(low: np.ndarray, core: np.ndarray) -> np.ndarray:
    """Tagged-fluid regions, labelled ``1..n``: each connected ``core`` component grown through
    ``low`` voxels (its partial-volume rim, the weaker parts of a heterogeneous pool) up to
    ``FLUID_GROWTH_VOXELS``, without joining another.

    Cores grow, not the ``low`` region: through blur and noise the rims of two bright structures
    a few millimetres apart (a rectal pool and the sacrum) touch, and the pool would be judged,
    and kept, together with the bone.
    """
    labels = label_components(core & low)[0].astype(np.int32)  # (grown in place below)
    flat = labels.reshape(-1)
    # only the free voxels (low, unlabelled) can change: each round they take the largest label among
    # their six face neighbours, read before any is written (the whole-grid passes' answer, without them)
    free = np.flatnonzero(low & (labels == 0))
    zyx = np.unravel_index(free, labels.shape)
    strides = (labels.shape[1] * labels.shape[2], labels.shape[2], 1)
    for _ in range(FLUID_GROWTH_VOXELS):
        if free.size == 0:
            break
        grown = np.zeros(free.size, dtype=np.int32)
        for axis in range(3):
            for side, inside in ((-1, zyx[axis] > 0), (1, zyx[axis] < labels.shape[axis] - 1)):
                # a neighbour beyond the grid reads the voxel itself, which is free: label 0
                np.maximum(grown, flat[np.where(inside, free + side * strides[axis], free)], out=grown)
        taken = grown > 0
        if not taken.any():
            break
        flat[free[taken]] = grown[taken]
        left = ~taken
        free, zyx = free[left], tuple(c[left] for c in zyx)
    return labels


EDGE_WINDOW_MM = 4.0  # half-width of the neighbourhood whose fluid sets a pool's local edge
MAX_CHAIN_ROUNDS = 8  # air - fluid - air ... links followed from the chosen air
POOL_REPORT_MIN_ML = 0.5  # fluid regions touching the colon are listed in report.json from this volume


def _select_colon(found, gravity: _Gravity, geometry, body, points, parameters, smooth, box_faces=None) -> _Selection:
    """The colon: air components (with the merged layer) holding the points, or the largest; plus the
    fluid regions that lie in it like pools; and the air resting on those, link by link; joined
    across collapsed segments.

    A fluid region touching the colon's air joins it when at least ``fluid_level_fraction`` of
    its top surface has that air above it (a pool under an open lumen), or of its contact with
    that air (a stretch drowned from wall to wall, with air on either side, or a pool whose top
    is partly under a fold: the air meets it from above), or of its surface (a tagged lump
    standing in the air). Contrast in vessels, kidneys and bone meets the colon's air, if at all,
    from the side through the wall. A joined region keeps the voxels above ``fluid_edge_fraction``
    of the way from the wall to the fluid near it (partial volume: a weakly tagged pool's edge is
    not a strong one's).
    """
    air, fluid_labels = found.air, found.fluid_labels
    gaseous = air | found.layer
    air_labels, air_count = label_components(gaseous)
    chain = _Chain(air_labels, air_count, gaseous, fluid_labels, int(fluid_labels.max()))
    voxels = _seed_components(chain, air, points, geometry, body, parameters)
    judge = _Judge(gravity, geometry, smooth, parameters, _image_faces(box_faces, air.shape))
    decided = _chain_fluid(chain, gravity, parameters, judge)
    del air_labels
    colon_air = chain.colon_air()
    chain.air_labels = None
    pooled = _pool_edges(chain, colon_air, smooth, geometry, parameters)
    keep = colon_air | pooled
    skin = _partial_volume_skin(keep, colon_air, pooled, smooth, body, gravity.axis, parameters)
    skin &= ~_refused_structures(chain, geometry)
    keep |= skin
    for label in chain.kept:
        decided.setdefault(label, {"rule": "holds a point"})
    pools = _pool_records(chain, decided, smooth, geometry)
    keep, bridges = _join_parts(keep, voxels, geometry, parameters)
    rejected = sum(1 for label in decided if label not in chain.kept)
    return _Selection(keep, len(chain.chosen_air), bridges, len(chain.kept), rejected, pools)


def _refused_structures(chain: _Chain, geometry: ImageGeometry) -> np.ndarray:
    """The voxels of the fluid regions not joined that are larger than a lump (bone, bowel, a vessel
    against the wall): not the lumen's skin. Smaller ones (a weak pool's fragments) may be."""
    labels = chain.fluid_labels
    sizes = np.bincount(labels.reshape(-1), minlength=chain.fluid_count + 1) * geometry.voxel_volume_mm3 / 1000.0
    large = {int(label) for label in np.flatnonzero(sizes > LUMP_MAX_ML) if label} - chain.kept
    return in_labels(labels, large, chain.fluid_count)


@dataclass
class _Chain:
    """What the selection grows: the air components and fluid regions chosen so far."""

    air_labels: np.ndarray | None
    air_count: int
    gaseous: np.ndarray
    fluid_labels: np.ndarray
    fluid_count: int
    chosen_air: set = field(default_factory=set)
    kept: set = field(default_factory=set)  # fluid regions joined
    _colon_air: np.ndarray | None = None

    def colon_air(self) -> np.ndarray:
        if self._colon_air is None:
            self._colon_air = in_labels(self.air_labels, self.chosen_air, self.air_count)
        return self._colon_air

    def choose_air(self, labels) -> None:
        self.chosen_air.update(labels)
        self._colon_air = None


def _seed_components(chain: _Chain, air, points, geometry, body, parameters) -> list:
    """The air components (and fluid regions) holding the points, or the largest air component: the
    points' voxels."""
    candidates = chain.gaseous | (chain.fluid_labels > 0)
    voxels = []
    for name, point in points:
        voxel = _snap(point, candidates, geometry, parameters.point_snap_mm, name, body)
        voxels.append(voxel)
        if chain.air_labels[voxel]:
            chain.chosen_air.add(int(chain.air_labels[voxel]))
        else:  # a point in fluid: that fluid region, and the air resting on it
            region = chain.fluid_labels == chain.fluid_labels[voxel]
            chain.kept.add(int(chain.fluid_labels[voxel]))
            touching = unique(chain.air_labels[dilate(region) & chain.gaseous])
            chain.chosen_air.update(int(t) for t in touching if t)
    if not points:
        sizes = np.bincount(chain.air_labels[air].reshape(-1))  # by air volume: dense tissue must not win
        sizes[0] = 0
        if sizes.size < 2 or sizes.max() == 0:
            msg = "no air-holding lumen was found inside the body"
            raise InputError(msg)
        chain.chosen_air = {int(np.argmax(sizes))}
    return voxels


def _fluid_rule(top: float, contact: float, surface: float, met: bool, parameters) -> str | None:
    """Why a fluid region touching the colon's air joins it (None: it does not)."""
    if met and top >= parameters.fluid_level_fraction:
        return "air on top"
    if met and contact >= parameters.fluid_level_fraction:
        return "air above the contact"
    if surface >= parameters.fluid_level_fraction:
        return "surrounded by air"
    return None


LEVEL_SPREAD_MM = 1.5  # a pool's contact with the air lies within this of a plane (its level), beyond a voxel
LEVEL_TILT_DEG = 4.0  # and that plane within this of the grid's horizontal (the scanner's, where the grid is)
TOP_SHARE_MIN = 0.3  # a pool (or a drowned stretch, at its two levels) has the air above this share of its top
DEEP_TOP_MM = 10.0  # what covers a pool where the air does not (its ceiling) lies at most about this below its level
DEEP_TOP_MAX = 0.2  # a region with more of its top that deep under tissue is not a pool (unless drowned)
CUT_MIN_ML = 0.2  # a piece of a joining region's rest smaller than this stays with it (its rim's crumbs)
LUMP_MAX_ML = 1.0  # a tagged region this small standing in the air is a lump: it needs no level
FAR_FROM_AIR_MM = 50.0  # colon content lies within this of the colon's air
FAR_SHARE = 0.25  # a region with more than this share of its voxels further from the air is not colon content
AIR_REACH_MM = 30.0  # the air stretch a region touches: the colon's air within this of it
LARGEST_AIR_RATIO = 4.0  # colon content is at most this many times the air stretch it touches
SPLIT_CORE_FRACTION = 0.7  # a region splits at cores this share of the way from wall_hu to its content
SPLIT_GROW_FRACTION = 0.5  # and the cores grow through voxels this share of the way


@dataclass
class _Judge:
    """What :func:`_judge_region` needs besides the chain."""

    gravity: _Gravity
    geometry: ImageGeometry
    smooth: np.ndarray
    parameters: SegmentationParameters
    faces: np.ndarray  # the grid's faces that are the image's: (axis, low/high) booleans


def _image_faces(box_faces, shape) -> np.ndarray:
    if box_faces is None:  # (a caller without the crop: the grid is the image)
        return np.ones((len(shape), 2), dtype=bool)
    return np.asarray(box_faces, dtype=bool).reshape(len(shape), 2)


def _judge_region(chain: _Chain, label: int, rule: str, colon_air, judge: _Judge, decided: dict) -> str | None:
    """Why fluid region ``label``, which the rule would join, is refused (None: it joins, perhaps cut).

    Only its parts that are plausibly colon content may join. The region is split at the HU
    valleys of walls (:func:`_split_at_walls`); each part that meets the colon's air is judged
    (:func:`_refusal`): it is refused when it is not a lump and its contact with the air is not a
    level, when it reaches the image's border, when much of it lies far from the colon's air, or
    when it is much larger than the air stretch it touches. The accepted parts (with their rim)
    join; the rest of the region is cut away (relabelled and recorded in ``decided``).
    """
    box = _label_box(chain.fluid_labels, label, judge, margin_mm=AIR_REACH_MM)
    region = chain.fluid_labels[box] == label
    air = colon_air[box]
    gravity = judge.gravity
    # any bowel gas above counts (the chain takes the air resting on a pool after the pool)
    above = _shift_against_gravity(chain.gaseous[box], gravity.axis, -gravity.sign, max(gravity.gap, 1))
    parts, count = _split_at_walls(region, air, above, judge.smooth[box], judge.parameters)
    if count == 0:
        return _refusal(region, air, above, box, rule, judge, decided[label])
    meeting = unique(parts[dilate(air, 2, cube=True) & (parts > 0)])
    accepted, reasons = np.zeros_like(region), []
    for part in (int(m) for m in meeting):
        piece = parts == part
        why = _refusal(piece, air, above, box, rule, judge, decided[label] if count == 1 else {})
        if why is None:
            accepted |= piece
        else:
            reasons.append((np.count_nonzero(piece), why))
    if not accepted.any():
        return max(reasons)[1] if reasons else "no part of it meets the colon's air"
    accepted |= dilate(accepted) & region & (parts == 0)  # the accepted parts' rim, one voxel deep
    rest = region & ~accepted
    pieces, count = label_components(rest)
    sizes = np.bincount(pieces.reshape(-1), minlength=count + 1) * judge.geometry.voxel_volume_mm3 / 1000.0
    crumbs = np.flatnonzero(sizes < CUT_MIN_ML)  # the rim's crumbs by the part stay (label 0 is outside rest)
    rest &= ~(in_labels(pieces, crumbs, count) & dilate(accepted, 2, cube=True))
    _cut_away(chain, box, rest, label, decided, judge.geometry)
    return None


def _refusal(region, air, above, box, rule: str, judge: _Judge, record: dict) -> str | None:
    """Why ``region`` (meeting the colon's air) is not colon content (None: it may be)."""
    volume_ml = np.count_nonzero(region) * judge.geometry.voxel_volume_mm3 / 1000.0
    if rule != "surrounded by air" and volume_ml > LUMP_MAX_ML:
        gravity = judge.gravity
        # its top: no voxel of it above within the vertical filter's reach (noise's holes are no top)
        top = region & ~_shift_against_gravity(region, gravity.axis, -gravity.sign, max(gravity.gap, 1))
        contact = top & above
        share = np.count_nonzero(contact) / max(np.count_nonzero(top), 1)
        record["air_on_top_of_part"] = round(float(share), 3)
        if _drowned_levels(contact, box, judge):
            record["drowned_levels"] = True  # (its levels at each end: they need not lie in one plane)
            return _implausible(region, air, box, judge, volume_ml, drowned=True)
        if share < TOP_SHARE_MIN:  # what lies under the air behind a wall meets it with a small patch
            return f"only {100 * share:.0f} % of its top has the colon's air above: it lies beyond the wall"
        deep = _deep_top_share(top, contact, judge)
        record["top_deep_below_level"] = round(deep, 3)
        if deep > DEEP_TOP_MAX:
            return (
                f"{100 * deep:.0f} % of its top lies under tissue more than {DEEP_TOP_MM:g} mm below where it meets "
                "the air: its own wall curves away, beyond the colon's"
            )
        level = _level_fit(contact, box, judge)
        if level is not None:
            spread, rise, flat_within, rise_within = level
            record["level_spread_mm"], record["level_rise_mm"] = round(spread, 2), round(rise, 2)
            if spread > flat_within:
                return f"no level: its contact with the air is not flat ({spread:.1f} mm from a plane)"
            if rise > rise_within:
                return f"no level: its contact with the air is flat but tilted ({rise:.1f} mm rise across it)"
        else:
            record["level_spread_mm"] = None
    return _implausible(region, air, box, judge, volume_ml)


def _deep_top_share(top: np.ndarray, contact: np.ndarray, judge: _Judge) -> float:
    """The share of a region's top (``top``) that has no air above it and lies more than
    :data:`DEEP_TOP_MM` below its contact with the air (``contact``, the median height).

    Fluid cannot stand above its level, and the wall over a pool's covered part (the ceiling of a
    stretch it nearly fills, a fold hanging into it) lies close under the level; a loop or bone
    beyond the wall whose side meets the air with a patch as flat as a level has its own round top
    falling away from that patch. (A drowned stretch's ceiling falls too: it has two levels and is
    judged by them.)
    """
    gravity = judge.gravity
    step = judge.geometry.spacing_zyx[gravity.axis] * gravity.sign  # (mm down per voxel along the axis)
    level = float(np.median(np.nonzero(contact)[gravity.axis])) * step
    covered = np.nonzero(top & ~contact)[gravity.axis] * step
    return float(np.count_nonzero(covered - level > DEEP_TOP_MM)) / max(np.count_nonzero(top), 1)


def _label_box(labels: np.ndarray, label: int, judge: _Judge, *, margin_mm: float) -> tuple[slice, ...]:
    """The bounding box of ``label``'s voxels grown by ``margin_mm`` (clipped to the grid)."""
    where = np.nonzero(labels == label)
    window = [2 * int(np.ceil(margin_mm / s)) + 1 for s in judge.geometry.spacing_zyx]
    return _box_around(where, window, labels.shape)


def _split_at_walls(region, air, above, smooth, parameters) -> tuple[np.ndarray, int]:
    """``region`` split at the HU valleys of walls: labelled parts and their count (voxels of the
    region in none, 0, are its partial-volume rim).

    The cores lie ``SPLIT_CORE_FRACTION`` of the way from ``wall_hu`` to the content next to the
    air (below the level's partial volume: the pool's fluid, not the bone or bowel beyond its
    wall) and grow through the voxels ``SPLIT_GROW_FRACTION`` of the way, so that they do not
    cross a wall's valley.
    """
    near = dilate(air, 3, cube=True) & region & ~above & erode(region)
    value = float(np.median(smooth[near] if np.count_nonzero(near) >= 8 else smooth[region]))
    wall = parameters.wall_hu
    core = region & (smooth >= max(parameters.fluid_threshold_hu, wall + SPLIT_CORE_FRACTION * (value - wall)))
    low = region & (smooth >= max(parameters.fluid_low_hu, wall + SPLIT_GROW_FRACTION * (value - wall)))
    parts = _fluid_regions(low, core)
    return parts, int(parts.max())


def _cut_away(chain: _Chain, box, rest: np.ndarray, label: int, decided: dict, geometry: ImageGeometry) -> None:
    """Give the voxels ``rest`` of region ``label`` a label of their own, recorded as cut away."""
    if not rest.any():
        return
    chain.fluid_count += 1
    new = chain.fluid_count
    chain.fluid_labels[box][rest] = new
    volume_ml = np.count_nonzero(rest) * geometry.voxel_volume_mm3 / 1000.0
    reason = "beyond a wall from the part that meets the colon's air"
    decided[new] = {"rule": f"cut from a region that joined; refused: {reason}", "reason": reason}
    decided[label]["cut_ml"] = round(float(decided[label].get("cut_ml", 0.0) + volume_ml), 2)


def _level_fit(contact: np.ndarray, box, judge: _Judge) -> tuple[float, float, float, float] | None:
    """How the contact voxels lie about their best-fitting plane across gravity, and what a level
    allows: ``(spread, rise, allowed spread, allowed rise)`` in mm (None: too few voxels to tell).
    ``spread`` is the 80th percentile of their distance from it, which a level keeps within
    :data:`LEVEL_SPREAD_MM` and half a voxel; ``rise`` how far the plane climbs across the
    contact's extent, which a level keeps within :data:`LEVEL_TILT_DEG` of the scanner's horizontal
    (the grid's gravity axis) and a voxel along gravity: a loop or bone pressed flat against the
    colon from the side meets its air with a plane too, but not a level one."""
    where = np.nonzero(contact)
    if where[0].size < 12:
        return None
    spacing = np.asarray(judge.geometry.spacing_zyx)
    mm = np.stack([(w + b.start) * s for w, b, s in zip(where, box, spacing)], axis=1)
    axis = judge.gravity.axis
    height = mm[:, axis]
    across = np.delete(mm, axis, axis=1)
    design = np.column_stack([across - across.mean(axis=0), np.ones(len(height))])
    fit, *_ = np.linalg.lstsq(design, height, rcond=None)
    spread = float(np.percentile(np.abs(height - design @ fit), 80))
    extent = float(np.max(np.ptp(across, axis=0)))
    rise = float(np.hypot(fit[0], fit[1])) * extent
    flat_within = LEVEL_SPREAD_MM + 0.5 * float(spacing.max())
    return spread, rise, flat_within, float(np.tan(np.radians(LEVEL_TILT_DEG)) * extent + spacing[axis])


def _drowned_levels(contact: np.ndarray, box, judge: _Judge) -> bool:
    """Whether a region's contact with the air is the two (or more) levels of a drowned stretch: separate
    patches of at least :data:`DROWNED_LEVEL_MIN_VOXELS`, each a level (:func:`_level_fit`), two of
    them :data:`DROWNED_LEVELS_APART_MM` or more apart. What lies beyond the wall meets the air where
    the colon crosses it, with one patch that follows the wall's curve."""
    patches, count = ndimage.label(contact, structure=np.ones((3, 3, 3)))
    if count < 2:
        return False
    spacing = np.asarray(judge.geometry.spacing_zyx)
    centres = []
    for k, found in enumerate(ndimage.find_objects(patches), start=1):
        patch = np.zeros_like(contact)
        patch[found] = patches[found] == k
        if np.count_nonzero(patch) < DROWNED_LEVEL_MIN_VOXELS:
            continue
        level = _level_fit(patch, box, judge)
        if level is None or level[0] > level[2] or level[1] > level[3]:
            return False
        centres.append(np.mean(np.nonzero(patch), axis=1) * spacing)
    if len(centres) < 2:
        return False
    apart = np.linalg.norm(np.asarray(centres)[:, None] - np.asarray(centres)[None], axis=-1)
    return bool(apart.max() >= DROWNED_LEVELS_APART_MM)


DROWNED_LEVEL_MIN_VOXELS = 12  # a patch this small tells no plane
DROWNED_LEVELS_APART_MM = 30.0  # a drowned stretch's levels lie at its two ends, this far apart or more


def _implausible(region, air, box, judge: _Judge, volume_ml: float, *, drowned: bool = False) -> str | None:
    """Why a region meeting the colon's air is not colon content by its extent (None: it may be); a
    drowned stretch (``drowned``) may run far from the air at its ends and hold more fluid than that
    air, so only the image border counts against it."""
    touches = []
    for axis in range(region.ndim):
        for side, at in ((0, 0), (1, -1)):
            grid_face = (box[axis].start == 0) if side == 0 else (box[axis].stop == judge.smooth.shape[axis])
            if grid_face and judge.faces[axis, side]:
                touches.append(np.take(region, at, axis=axis).any())
    if any(touches):
        return "reaches the image border"
    spacing = judge.geometry.spacing_zyx
    if drowned:
        return None
    if air.any():
        far = ndimage.distance_transform_edt(~air, sampling=spacing)[region] > FAR_FROM_AIR_MM
        if far.mean() > FAR_SHARE:
            return f"{100 * far.mean():.0f} % of it lies more than {FAR_FROM_AIR_MM:g} mm from the colon's air"
    near_region = ndimage.distance_transform_edt(~region, sampling=spacing) <= AIR_REACH_MM
    air_ml = np.count_nonzero(air & near_region) * judge.geometry.voxel_volume_mm3 / 1000.0
    if volume_ml > LARGEST_AIR_RATIO * max(air_ml, 1e-9):
        return f"{volume_ml:.0f} mL, larger than {LARGEST_AIR_RATIO:g} times the {air_ml:.0f} mL of air it touches"
    return None


def _chain_fluid(chain: _Chain, gravity: _Gravity, parameters, judge: _Judge) -> dict:
    """Fluid regions join the colon's air by the rules (the part of them :func:`_judge_region`
    finds plausible), then the air resting on them, link by link: ``{fluid label: what was decided}``."""
    decided = {}
    reach = max(gravity.gap, 1)
    fluid = chain.fluid_labels > 0
    for _ in range(MAX_CHAIN_ROUNDS):
        colon_air = chain.colon_air()
        near_air = dilate(colon_air, cube=True)
        # a tagged lump standing in the air is parted from it by its partial-volume skin: it may be
        # one voxel further, and then only the surface rule can take it (a vessel behind the wall
        # has little of its surface there)
        around_air = dilate(near_air, cube=True)
        touching = unique(chain.fluid_labels[around_air & fluid])
        touching = [int(t) for t in touching if t and t not in decided and t not in chain.kept]
        if not touching:
            break
        shares = _air_shares(
            chain.fluid_labels, chain.fluid_count, colon_air, near_air, around_air, gravity.axis, gravity.sign, reach
        )
        for label in touching:
            top, contact, surface, met = (float(share[label]) for share in shares)
            rule = _fluid_rule(top, contact, surface, met, parameters)
            decided[label] = {
                "air_on_top": round(top, 3),
                "air_above_contact": round(contact, 3),
                "air_round_surface": round(surface, 3),
                "rule": rule or "meets the air from the side",
            }
            if rule:
                refused = _judge_region(chain, label, rule, colon_air, judge, decided)
                if refused:
                    decided[label].update(rule=f"{rule}; refused: {refused}", reason=refused)
                else:
                    chain.kept.add(label)
        # the air resting on the pools just joined (beyond a drowned stretch, between two pools)
        pooled = in_labels(chain.fluid_labels, chain.kept, chain.fluid_count)
        above = _shift_against_gravity(pooled, gravity.axis, gravity.sign, reach)
        resting = unique(chain.air_labels[above & chain.gaseous & ~colon_air])
        resting = [int(t) for t in resting if t]
        if resting:
            chain.choose_air(resting)
    return decided


def _pool_edges(chain: _Chain, colon_air, smooth, geometry, parameters) -> np.ndarray:
    """The joined fluid's voxels inside its edge against the wall (or beside the colon's air)."""
    joined = in_labels(chain.fluid_labels, chain.kept, chain.fluid_count)
    # the edge against the wall lies halfway between the wall and the fluid nearby (tagging varies
    # within and between pools); against the air the vertical filter's level decides, not this
    interior = erode(joined, 2)
    window = [max(3, 2 * round(EDGE_WINDOW_MM / s) + 1) for s in geometry.spacing_zyx]
    # only the joined voxels need an edge, so the window means are taken over their bounding box
    # (grown by half a window: every window stays inside it, the means are those of the whole grid)
    where = np.nonzero(joined)
    box = _box_around(where, window, joined.shape)
    inside = tuple(w - b.start for w, b in zip(where, box))
    with Threads(worker_threads()) as threads:  # the two window means side by side
        weight, local = threads.call(
            lambda: ndimage.uniform_filter(interior[box].astype(np.float32), size=window)[inside],
            lambda: ndimage.uniform_filter(np.where(interior[box], smooth[box], 0.0).astype(np.float32), size=window)[
                inside
            ],
        )
    value = smooth[where]
    # no pool interior nearby (a thin layer): a joined voxel is its own level
    nearby = weight > 0.5 / np.prod(window)  # an interior voxel in the window (not rounding)
    local = np.where(nearby, local / np.maximum(weight, 1e-6), value)
    edge = parameters.wall_hu + parameters.fluid_edge_fraction * (local - parameters.wall_hu)
    by_air = dilate(colon_air, 2)
    pooled = np.zeros_like(joined)
    pooled[where] = (value >= edge) | by_air[where]
    return pooled


def _pool_records(chain: _Chain, decided: dict, smooth, geometry) -> list:
    """The report's record of each fluid region decided on (the larger ones), largest first."""
    volume_ml = geometry.voxel_volume_mm3 / 1000.0
    labels, count = chain.fluid_labels, chain.fluid_count
    sizes = np.bincount(labels[labels > 0], minlength=count + 1)  # (the fluid's voxels only)
    listed = [label for label in decided if sizes[label] * volume_ml >= POOL_REPORT_MIN_ML]
    centres = _centres(labels, count, listed)[listed] if listed else []
    pools = []
    for label, centre in zip(listed, centres):
        region = labels == label
        pools.append({
            "volume_ml": round(float(sizes[label] * volume_ml), 2),
            "joined": label in chain.kept,
            **decided[label],
            "median_hu": round(float(np.median(smooth[region])), 1),
            "centre_lps": [round(float(x), 1) for x in geometry.zyx_to_lps(np.asarray([centre]))[0]],
        })  # fmt: skip
    pools.sort(key=lambda pool: -pool["volume_ml"])
    return pools


def _join_parts(keep: np.ndarray, voxels: list, geometry, parameters):
    """The parts holding the points, bridged across collapsed segments: ``(mask, bridges)``."""
    labels, count = label_components(keep)
    parts = sorted({int(labels[v]) for v in voxels if labels[v]})
    bridges = _bridge(labels, parts, geometry, parameters) if len(parts) > 1 else []
    for start, end in bridges:
        keep |= _tube_between(start, end, parameters.bridge_radius_mm, geometry, keep.shape)
    if voxels:
        if bridges:  # (without a bridge the components are those just labelled)
            labels, count = label_components(keep)
        keep = in_labels(labels, {int(labels[v]) for v in voxels if labels[v]}, count)
    return keep, bridges


SKIN_REACH_VOXELS = 2  # the partial-volume skin of the lumen: how far it reaches out, in voxels
SKIN_CONTENT_VOXELS = 4  # half-width of the same-height window whose lumen gives a skin voxel its content


def _sandwiched_at(where: tuple, first: np.ndarray, second: np.ndarray, reach: int) -> np.ndarray:
    """At the voxels ``where`` (``np.nonzero``'s form): ``first`` within ``reach`` voxels on one side and
    ``second`` within it on the opposite side, along any of the 13 grid directions (the vertical
    filter, in every direction). Beyond the grid counts as neither."""
    # padded by reach with neither: every step lands on the grid, no bounds check
    grid = tuple(int(n) + 2 * reach for n in np.shape(first))
    first, second = (np.pad(np.asarray(mask, dtype=bool), reach).reshape(-1) for mask in (first, second))
    base = np.ravel_multi_index(tuple(w + reach for w in where), grid)
    strides = np.array([grid[1] * grid[2], grid[2], 1])

    def at(offset) -> tuple[np.ndarray, np.ndarray]:
        flat = base + int(np.dot(offset, strides))
        return first[flat], second[flat]

    out = np.zeros(base.size, dtype=bool)
    for direction in (d for d in np.ndindex(3, 3, 3) if d > (1, 1, 1)):
        step = np.asarray(direction) - 1
        ahead_a, ahead_b, behind_a, behind_b = (np.zeros_like(out) for _ in range(4))
        for k in range(1, reach + 1):
            a, b = at(k * step)
            ahead_a |= a
            ahead_b |= b
            a, b = at(-k * step)
            behind_a |= a
            behind_b |= b
        out |= (ahead_a & behind_b) | (ahead_b & behind_a)
    return out


def _box_around(where: tuple, window, shape) -> tuple[slice, ...]:
    """The bounding box of the voxels ``where`` (``np.nonzero``'s form), grown by half ``window`` and clipped."""
    if where[0].size == 0:
        return tuple(slice(0, 0) for _ in shape)
    return tuple(
        slice(max(int(w.min()) - size // 2, 0), min(int(w.max()) + size // 2 + 1, n))
        for w, size, n in zip(where, window, shape)
    )


def _partial_volume_skin(keep, colon_air, pooled, smooth, body, gravity_axis: int, parameters) -> np.ndarray:
    """The lumen's partial-volume voxels within ``SKIN_REACH_VOXELS`` round ``keep``.

    Two kinds: the voxels between its air and its fluid along some grid direction (the skin of a
    tagged lump standing in the air, a meniscus off the vertical), which are lumen whatever their
    value; and the voxels against the wall whose value lies on the lumen's side of the level
    between ``wall_hu`` and the lumen's content next to them (``air_edge_fraction`` of the way
    where that content is darker than the wall, ``fluid_edge_fraction`` where brighter). The
    content is measured, not assumed: the mean of the kept voxels a layer in, at the same height,
    because air and fluid lie in layers and a voxel at a pool's level meets the level's mix.
    """
    reach = SKIN_REACH_VOXELS
    band = dilate(keep, reach, cube=True) & ~keep & body
    if not band.any():
        return band
    box = _box_around(np.nonzero(band), [2 * reach + 1] * 3, band.shape)
    skin = np.zeros_like(keep)
    core = erode(keep[box], cube=True)
    content = np.where(core, smooth[box], 0.0).astype(np.float32)
    core = core.astype(np.float32)
    where = np.nonzero(band[box])  # only the band's voxels need a level: no full-box float temporaries
    between = _sandwiched_at(where, colon_air[box], pooled[box], reach)
    value = smooth[box][where]
    flat = [2 * SKIN_CONTENT_VOXELS + 1] * 3
    flat[gravity_axis] = 1  # at the same height; where the wall is level (a roof, a floor) none is
    lumen_hu = np.full(value.shape, np.nan, dtype=np.float32)
    sizes = (flat, [2 * reach + 1] * 3)
    with Threads(worker_threads()) as threads:  # the four window means, two at a time
        means = threads.map(lambda k: ndimage.uniform_filter((core, content)[k % 2], size=sizes[k // 2])[where], 4)
    for size, count, total in zip(sizes, means[0::2], means[1::2]):
        fresh = np.isnan(lumen_hu) & (count > 0.5 / np.prod(size))  # a kept voxel in the window (not rounding)
        lumen_hu[fresh] = total[fresh] / count[fresh]
    measured = ~np.isnan(lumen_hu)
    brighter = measured & (lumen_hu > parameters.wall_hu)
    fraction = np.where(brighter, parameters.fluid_edge_fraction, parameters.air_edge_fraction)
    level = parameters.wall_hu + fraction * (lumen_hu - parameters.wall_hu)
    on_lumen_side = measured & np.where(brighter, value > level, value < level)
    skin_box = np.zeros(band[box].shape, dtype=bool)
    skin_box[where] = between | on_lumen_side
    skin[box] = skin_box
    return skin


def _centres(labels: np.ndarray, count: int, wanted) -> np.ndarray:
    """``(count + 1, 3)`` mean voxel index (z, y, x) of each label (row 0 unused), measured for the
    ``wanted`` labels only (the others read 0; the tagged bone would be most of the voxels)."""
    flat = np.flatnonzero(in_labels(labels, wanted, count))
    which = labels.reshape(-1)[flat]
    sizes = np.maximum(np.bincount(which, minlength=count + 1), 1)
    axes = np.unravel_index(flat, labels.shape)
    return np.stack([np.bincount(which, weights=axis, minlength=count + 1) / sizes for axis in axes], axis=1)


def _shift_against_gravity(mask: np.ndarray, axis: int, sign: int, reach: int) -> np.ndarray:
    """Voxels with a ``mask`` voxel within ``reach`` below them (along gravity)."""
    moved = np.moveaxis(mask, axis, 0)
    if sign < 0:
        moved = moved[::-1]
    out = np.zeros_like(moved)
    for k in range(1, reach + 1):
        out[:-k] |= moved[k:]
    if sign < 0:
        out = out[::-1]
    return np.moveaxis(out, 0, axis)


def _air_shares(fluid_labels, count: int, colon_air, near_air, around_air, axis: int, sign: int, reach: int):
    """Per fluid region: the shares of its top surface and of its contact with the colon's air that
    have that air within ``reach`` voxels above, the share of its surface within two voxels of that
    air, and whether it meets the air (a voxel next to it)."""
    fluid = fluid_labels > 0

    def along(k: int) -> tuple:  # index of the slab k voxels below (k > 0) or above (k < 0), along gravity
        k *= sign
        return tuple((slice(k, None) if k > 0 else slice(None, k)) if i == axis else slice(None) for i in range(3))

    above = np.zeros(fluid.shape, dtype=bool)  # the colon's air within reach above
    for k in range(1, reach + 1):
        above[along(k)] |= colon_air[along(-k)]
    top = np.zeros(fluid.shape, dtype=bool)  # fluid with no fluid right above (the top voxel of the grid: none)
    top[along(1)] = fluid[along(1)] & ~fluid[along(-1)]
    surface = fluid & ~erode(fluid)
    contact = near_air & fluid

    def share(where: np.ndarray, of: np.ndarray) -> np.ndarray:
        total = np.bincount(fluid_labels[of], minlength=count + 1).astype(float)
        return np.bincount(fluid_labels[of & where], minlength=count + 1) / np.maximum(total, 1.0)

    met = np.bincount(fluid_labels[contact], minlength=count + 1) > 0
    return share(above, top), share(above, contact), share(around_air, surface), met


def _boundary_points(labels: np.ndarray, label: int, geometry: ImageGeometry) -> tuple[np.ndarray, np.ndarray]:
    voxels = boundary_voxels(labels == label)
    return voxels, geometry.zyx_to_lps(voxels)


def _bridge(
    labels: np.ndarray, parts: list[int], geometry: ImageGeometry, parameters: SegmentationParameters
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Join separate colon parts (a collapsed segment) by their shortest gaps, nearest part first."""
    from scipy.spatial import cKDTree  # (heavy: SciPy's k-d trees; Slicer loads this module at start-up)

    joined_voxels, joined_points = _boundary_points(labels, parts[0], geometry)
    remaining = parts[1:]
    bridges = []
    while remaining:
        tree = cKDTree(joined_points)
        best = None
        for part in remaining:
            voxels, points = _boundary_points(labels, part, geometry)
            distance, index = tree.query(points, workers=-1)
            k = int(np.argmin(distance))
            if best is None or distance[k] < best[0]:
                best = (float(distance[k]), part, voxels[k], joined_voxels[index[k]], voxels, points)
        gap, part, start, end, voxels, points = best
        if gap > parameters.max_bridge_mm:
            where = geometry.zyx_to_lps(np.stack([start, end])).mean(axis=0)
            msg = (
                f"the colon parts holding the given points are {gap:.1f} mm apart (near LPS {where[0]:.1f}, "
                f"{where[1]:.1f}, {where[2]:.1f}), more than the {parameters.max_bridge_mm:g} mm bridged; "
                "check the points or segment the collapsed segment by hand"
            )
            raise InputError(msg)
        bridges.append((start, end))
        joined_voxels = np.vstack([joined_voxels, voxels])
        joined_points = np.vstack([joined_points, points])
        remaining.remove(part)
    return bridges


def _tube_between(start: np.ndarray, end: np.ndarray, radius_mm: float, geometry: ImageGeometry, shape) -> np.ndarray:
    """Voxels within ``radius_mm`` of the segment from voxel ``start`` to voxel ``end``."""
    a, b = geometry.zyx_to_lps(np.stack([start, end]))
    reach = np.ceil((radius_mm + 1.0) / np.asarray(geometry.spacing_zyx)).astype(int)
    lower = np.maximum(np.minimum(start, end) - reach, 0)
    upper = np.minimum(np.maximum(start, end) + reach + 1, shape)
    grid = np.stack(np.meshgrid(*[np.arange(lo, hi) for lo, hi in zip(lower, upper)], indexing="ij"), axis=-1).reshape(
        -1, 3
    )
    points = geometry.zyx_to_lps(grid)
    axis = b - a
    t = np.clip(((points - a) @ axis) / max(float(axis @ axis), 1e-9), 0.0, 1.0)
    near = np.linalg.norm(points - (a + t[:, None] * axis), axis=1) <= radius_mm
    tube = np.zeros(shape, dtype=bool)
    tube[tuple(grid[near].T)] = True
    return tube
