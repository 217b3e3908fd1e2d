"""The pipeline: colon lumen mask -> textured surface mesh, centreline and report.

Stages (paper section in brackets): prepare (component, endpoints, crop), surface (2.2),
centreline (2.3), laplace and correspondence (2.4), texture (2.5), quality. One progress
callback ``progress(stage, fraction)`` is called with 0 when a stage starts and 1 when it ends.

Examples
--------
>>> from ColonTextureLib import phantoms, pipeline
>>> tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
>>> result = pipeline.texture_mask(tube.mask, tube.geometry,
...                                rectum=tube.truth["rectum_lps"], caecum=tube.truth["caecum_lps"])
>>> result.surface.GetPointData().GetTCoords().GetName()
'TextureCoordinates'
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import vtk
from scipy import ndimage
from scipy.spatial import cKDTree

from . import __version__
from . import centreline as centreline_stage
from . import correspondence as correspondence_stage
from . import quality as quality_stage
from . import surface as surface_stage
from . import tcoords as tcoords_stage
from .errors import InputError
from .geometry import ImageGeometry, downsample_mask
from .surface import polydata_points, polydata_triangles

__all__ = ["CT_STAGES", "STAGES", "Parameters", "Result", "texture_ct", "texture_mask"]

STAGES = ("prepare", "surface", "centreline", "laplace", "correspondence", "texture", "quality")
CT_STAGES = ("segment", *STAGES)
CROP_MARGIN_VOXELS = 3  # empty voxels kept round the lumen (the Laplace boundary layer needs one)
AUTO_COARSE_CENTRELINE_VOXELS = 4_000_000  # above this, the centreline is traced on a grid twice as coarse

Progress = Callable[[str, float], None]


def _param(default, help_text: str, unit: str = "", choices: Sequence[str] | None = None):
    return field(default=default, metadata={"help": help_text, "unit": unit, "choices": choices})


@dataclass
class Parameters:
    """Every number that shapes the result, with its unit. All are recorded in ``report.json``."""

    smoothing_iterations: int = _param(20, "windowed-sinc smoothing iterations of the marching-cubes surface (0: none)")
    smoothing_passband: float = _param(0.01, "windowed-sinc pass band, 0 < band < 2 (smaller smooths more)")
    decimation: float = _param(0.75, "fraction of triangles removed by quadric decimation, 0 <= d < 1")
    decimation_regularization: float = _param(
        0.05, "quadric decimation regularisation against needle triangles (0: off)"
    )
    relaxation_iterations: int = _param(10, "light smoothing iterations after decimation that even out triangles")
    centreline_grid: int = _param(
        0, "trace the centreline on a grid this many times coarser (0: 2 above 4 million lumen voxels, else 1)"
    )
    speed_power: float = _param(
        2.0, "fast-marching speed is the distance map to this power (1: the paper's plain distance)"
    )
    backtracking: str = _param(
        "max-distance",
        "back propagation rule: 'max-distance' (paper) or 'steepest-descent'",
        choices=("max-distance", "steepest-descent"),
    )
    centreline_smoothing_mm: float = _param(10.0, "moving-average window along the voxel centreline", "mm")
    spline_control_spacing_mm: float = _param(5.0, "spacing of the Catmull-Rom control points", "mm")
    centreline_sample_spacing_mm: float = _param(0.25, "arc-length spacing of the sampled spline", "mm")
    extend_ends: bool = _param(
        True, "continue the centreline straight from the rectum and caecum points to the end walls"
    )
    endpoint_snap_mm: float = _param(
        10.0, "an endpoint outside the lumen moves to the nearest lumen voxel within this", "mm"
    )
    laplace_tolerance: float = _param(1e-4, "relative residual at which the Laplace solve stops")
    laplace_solver: str = _param(
        "cg", "Laplace solver: 'cg' (cascadic conjugate gradients) or 'amg' (pyamg)", choices=("cg", "amg")
    )
    interpolation_cutoff_mm: float = _param(2.0, "surface voxels within this distance of a vertex give it U, V", "mm")
    interpolation_neighbours: int = _param(16, "at most this many surface voxels per vertex")
    interpolation_power: float = _param(2.0, "inverse-distance weighting exponent")
    interpolation: str = _param(
        "linear",
        "vertex interpolation: 'linear' (weighted local affine fit) or 'idw' (weighted mean)",
        choices=("linear", "idw"),
    )
    fill_holes: bool = _param(True, "fill cavities enclosed by the lumen before meshing")

    def __post_init__(self) -> None:
        checks = [
            (self.smoothing_iterations >= 0, "smoothing_iterations must be >= 0"),
            (0.0 < self.smoothing_passband < 2.0, "smoothing_passband must be in (0, 2)"),
            (0.0 <= self.decimation < 1.0, "decimation must be in [0, 1)"),
            (
                self.backtracking in ("max-distance", "steepest-descent"),
                "backtracking must be 'max-distance' or 'steepest-descent'",
            ),
            (self.speed_power > 0, "speed_power must be > 0"),
            (self.centreline_grid in (0, 1, 2, 3, 4), "centreline_grid must be 0 (auto) or 1 to 4"),
            (self.centreline_smoothing_mm >= 0, "centreline_smoothing_mm must be >= 0"),
            (self.spline_control_spacing_mm > 0, "spline_control_spacing_mm must be > 0"),
            (self.centreline_sample_spacing_mm > 0, "centreline_sample_spacing_mm must be > 0"),
            (self.endpoint_snap_mm >= 0, "endpoint_snap_mm must be >= 0"),
            (0.0 < self.laplace_tolerance < 1.0, "laplace_tolerance must be in (0, 1)"),
            (self.laplace_solver in ("cg", "amg"), "laplace_solver must be 'cg' or 'amg'"),
            (self.interpolation_cutoff_mm > 0, "interpolation_cutoff_mm must be > 0"),
            (self.interpolation_neighbours >= 1, "interpolation_neighbours must be >= 1"),
            (self.interpolation_power >= 0, "interpolation_power must be >= 0"),
            (self.interpolation in ("linear", "idw"), "interpolation must be 'linear' or 'idw'"),
            (self.decimation_regularization >= 0, "decimation_regularization must be >= 0"),
            (self.relaxation_iterations >= 0, "relaxation_iterations must be >= 0"),
        ]
        for ok, message in checks:
            if not ok:
                raise InputError(message)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> Parameters:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            msg = f"unknown parameter(s): {', '.join(unknown)}"
            raise InputError(msg)
        return cls(**values)


@dataclass
class Result:
    """What the pipeline returns.

    Attributes
    ----------
    surface
        Decimated surface in LPS mm with active TCoords ``TextureCoordinates`` (U in [0, 2),
        V in [0, 1]) and point arrays ``U1``, ``U2``, ``Normals`` (into the lumen), ``Tangents``
        (along increasing U) and ``Bitangents`` (along increasing V).
    centreline
        The spline ``f_c`` with its frame.
    centreline_polydata
        ``centreline`` as a polyline with ``ArcLength``, ``V``, ``Heading``, ``Up``.
    report
        JSON-ready dict: geometry, parameters, endpoints, counts, timings, quality.
    lumen
        The selected, cropped lumen mask (``uint8``) and ``lumen_geometry`` its grid.
    """

    surface: vtk.vtkPolyData
    centreline: centreline_stage.Centreline
    centreline_polydata: vtk.vtkPolyData
    report: dict
    lumen: np.ndarray
    lumen_geometry: ImageGeometry
    segmentation: np.ndarray | None = None  # the CT front end's colon mask on the CT grid


class _Stages:
    """Times the stages and forwards them to the progress callback."""

    def __init__(self, progress: Progress | None) -> None:
        self.progress = progress
        self.timings: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        if self.progress:
            self.progress(name, 0.0)
        start = time.perf_counter()
        yield
        self.timings[name] = round(time.perf_counter() - start, 3)
        if self.progress:
            self.progress(name, 1.0)


# --- prepare -------------------------------------------------------------------------------------------
def _snap_to_lumen(
    point_lps, lumen: np.ndarray, geometry: ImageGeometry, snap_mm: float, name: str
) -> tuple[np.ndarray, float]:
    """Voxel of the lumen at (or nearest to, within ``snap_mm``) a point; and how far it moved."""
    point = np.asarray(point_lps, dtype=float).reshape(3)
    if not np.all(np.isfinite(point)):
        msg = f"the {name} point must be three finite numbers (LPS mm), got {list(point_lps)}"
        raise InputError(msg)
    centre = geometry.lps_to_zyx(point[None, :])[0]
    voxel = np.rint(centre).astype(int)
    shape = np.asarray(lumen.shape)
    if np.all((voxel >= 0) & (voxel < shape)) and lumen[tuple(voxel)]:
        return voxel, 0.0
    reach = np.ceil(snap_mm / np.asarray(geometry.spacing_zyx)).astype(int) + 1
    lower = np.clip(voxel - reach, 0, shape)
    upper = np.clip(voxel + reach + 1, 0, shape)
    window = lumen[lower[0] : upper[0], lower[1] : upper[1], lower[2] : upper[2]]
    candidates = np.argwhere(window) + lower
    if candidates.size:
        distance = np.linalg.norm(geometry.zyx_to_lps(candidates) - point, axis=1)
        best = int(np.argmin(distance))
        if distance[best] <= snap_mm:
            return candidates[best], float(distance[best])
    nearest = _nearest_lumen_distance(point, lumen, geometry)
    where = f"{nearest:.1f} mm from the nearest lumen voxel" if np.isfinite(nearest) else "not near any lumen voxel"
    msg = (
        f"the {name} point ({point[0]:.1f}, {point[1]:.1f}, {point[2]:.1f}) LPS mm is {where}, more than the "
        f"{snap_mm:g} mm allowed; place it inside the colon (coordinates are LPS millimetres)"
    )
    raise InputError(msg)


def _nearest_lumen_distance(point: np.ndarray, lumen: np.ndarray, geometry: ImageGeometry) -> float:
    boundary = lumen & ~ndimage.binary_erosion(lumen)
    voxels = np.argwhere(boundary)
    if voxels.size == 0:
        return float("inf")
    return float(np.min(np.linalg.norm(geometry.zyx_to_lps(voxels) - point, axis=1)))


def _component_gap(labels: np.ndarray, a: int, b: int, geometry: ImageGeometry) -> tuple[float, np.ndarray]:
    """Closest approach (mm) between two labelled components, and the midpoint there (LPS)."""

    def boundary(label: int) -> np.ndarray:
        part = labels == label
        return np.argwhere(part & ~ndimage.binary_erosion(part))

    first, second = geometry.zyx_to_lps(boundary(a)), geometry.zyx_to_lps(boundary(b))
    distance, index = cKDTree(second).query(first, workers=-1)
    best = int(np.argmin(distance))
    return float(distance[best]), 0.5 * (first[best] + second[index[best]])


def _crop(array: np.ndarray, lower, upper) -> np.ndarray:
    """``array[lower:upper]`` with zeros where the window leaves the array."""
    lower, upper = np.asarray(lower), np.asarray(upper)
    shape = np.asarray(array.shape)
    source_lo, source_hi = np.maximum(lower, 0), np.minimum(upper, shape)
    out = np.zeros(tuple(upper - lower), dtype=array.dtype)
    target_lo = source_lo - lower
    target_hi = target_lo + (source_hi - source_lo)
    out[target_lo[0] : target_hi[0], target_lo[1] : target_hi[1], target_lo[2] : target_hi[2]] = array[
        source_lo[0] : source_hi[0], source_lo[1] : source_hi[1], source_lo[2] : source_hi[2]
    ]
    return out


def _check_mask_values(mask: np.ndarray) -> np.ndarray:
    if mask.ndim != 3 or min(mask.shape) < 2:
        msg = f"the mask must be a 3D volume, got shape {mask.shape}"
        raise InputError(msg)
    if np.issubdtype(mask.dtype, np.floating) and not np.all(np.isfinite(mask)):
        msg = "the mask has NaN or infinite voxels"
        raise InputError(msg)
    low = mask.min()
    if low < -100:
        msg = (
            f"the mask has values down to {low:g}: it looks like a CT, not a segmentation; "
            "run without --mask to segment the CT"
        )
        raise InputError(msg)
    lumen = mask != 0
    count = int(np.count_nonzero(lumen))
    if count == 0:
        msg = "the mask is empty (no nonzero voxel): nothing to texture"
        raise InputError(msg)
    if count == lumen.size:
        msg = "the mask is nonzero everywhere, so it has no lumen boundary (inverted mask?)"
        raise InputError(msg)
    return lumen


def _prepare(mask: np.ndarray, geometry: ImageGeometry, rectum, caecum, closed: bool, parameters: Parameters) -> dict:
    lumen = _check_mask_values(np.asarray(mask))
    labels, count = ndimage.label(lumen)
    endpoints: dict[str, dict] = {}
    chosen: dict[str, np.ndarray] = {}
    for name, point in (("rectum", rectum), ("caecum", caecum)):
        if point is None:
            continue
        voxel, moved = _snap_to_lumen(point, lumen, geometry, parameters.endpoint_snap_mm, name)
        chosen[name] = voxel
        endpoints[name] = {"requested_lps": [float(x) for x in point], "snapped_mm": round(moved, 3), "source": "given"}
    component_of = {name: int(labels[tuple(v)]) for name, v in chosen.items()}
    if len(set(component_of.values())) > 1:
        gap, where = _component_gap(labels, component_of["rectum"], component_of["caecum"], geometry)
        msg = (
            f"the rectum and caecum points lie in different parts of the lumen, {gap:.1f} mm apart at their "
            f"closest (near LPS {where[0]:.1f}, {where[1]:.1f}, {where[2]:.1f}); join the segmentation there "
            "or put both points in one part"
        )
        raise InputError(msg)
    sizes = np.bincount(labels.reshape(-1))[1:]
    keep = next(iter(component_of.values())) if component_of else int(np.argmax(sizes)) + 1
    component = labels == keep
    del labels
    nonzero = (
        np.nonzero(component.any(axis=(1, 2)))[0],
        np.nonzero(component.any(axis=(0, 2)))[0],
        np.nonzero(component.any(axis=(0, 1)))[0],
    )
    lower = np.array([n[0] for n in nonzero]) - CROP_MARGIN_VOXELS
    upper = np.array([n[-1] + 1 for n in nonzero]) + CROP_MARGIN_VOXELS
    cropped = _crop(component, lower, upper)
    del component
    filled = 0
    if parameters.fill_holes:
        # ITK's face-connected hole filling: same result as scipy's binary_fill_holes, four times faster
        import SimpleITK as sitk

        solid = (
            sitk.GetArrayFromImage(
                sitk.BinaryFillhole(sitk.GetImageFromArray(cropped.astype(np.uint8)), fullyConnected=False)
            )
            != 0
        )
        filled = int(np.count_nonzero(solid) - np.count_nonzero(cropped))
        cropped = solid
    crop_geometry = geometry.crop(lower, upper)
    return {
        "lumen": cropped.astype(np.uint8),
        "geometry": crop_geometry,
        "voxels": {name: v - lower for name, v in chosen.items()},
        "endpoints": endpoints,
        "components": {
            "count": int(count),
            "kept_voxels": int(sizes[keep - 1]),
            "discarded_voxels": int(sizes.sum() - sizes[keep - 1]),
            "holes_filled_voxels": filled,
        },
    }


# --- the pipeline --------------------------------------------------------------------------------------


def _voxels_and_geometry(image, geometry: ImageGeometry | None, what: str) -> tuple[np.ndarray, ImageGeometry]:
    """``[z, y, x]`` voxels and geometry of a numpy array with its geometry, or of a SimpleITK image."""
    if geometry is None:
        import SimpleITK as sitk

        if not isinstance(image, sitk.Image):
            msg = f"give the geometry of a numpy {what} (or pass a SimpleITK image)"
            raise TypeError(msg)
        return sitk.GetArrayFromImage(image), ImageGeometry.from_sitk(image)
    return np.asarray(image), geometry


def texture_mask(
    mask,
    geometry: ImageGeometry | None = None,
    *,
    rectum=None,
    caecum=None,
    closed: bool = False,
    parameters: Parameters | None = None,
    progress: Progress | None = None,
) -> Result:
    """Textured colon surface from a binary lumen mask.

    Parameters
    ----------
    mask
        ``[z, y, x]`` numpy array (nonzero = lumen) with ``geometry``, or a 3D SimpleITK image.
    geometry
        Grid of ``mask`` (omit for a SimpleITK image).
    rectum, caecum
        Endpoints in LPS mm. A point outside the lumen snaps to the nearest lumen voxel within
        ``parameters.endpoint_snap_mm``. A missing endpoint is the lumen point geodesically
        farthest from the other; with neither, the two mutually farthest points are used and
        the more inferior one is the rectum.
    closed
        The lumen is a loop (torus): the centreline is closed and found without endpoints;
        ``rectum``, if given, places V = 0.
    parameters
        Stage parameters (defaults if omitted).
    progress
        ``progress(stage, fraction)`` callback.

    Returns
    -------
    Result

    Raises
    ------
    InputError
        For input the user can fix: an empty or full mask, points far outside the lumen,
        points in different components, a lumen too thin to follow.
    """
    parameters = parameters or Parameters()
    mask, geometry = _voxels_and_geometry(mask, geometry, "mask")
    if tuple(mask.shape) != geometry.shape:
        msg = f"mask shape {mask.shape} does not match geometry shape {geometry.shape}"
        raise ValueError(msg)
    stage = _Stages(progress)

    with stage("prepare"):
        prepared = _prepare(mask, geometry, rectum, caecum, closed, parameters)
        lumen, grid = prepared["lumen"], prepared["geometry"]

    with stage("surface"):
        surface = surface_stage.mesh_lumen(
            lumen,
            grid,
            smoothing_iterations=parameters.smoothing_iterations,
            smoothing_passband=parameters.smoothing_passband,
            decimation_target_reduction=parameters.decimation,
            decimation_regularization=parameters.decimation_regularization,
            relaxation_iterations=parameters.relaxation_iterations,
        )

    with stage("centreline"):
        factor = parameters.centreline_grid or (2 if np.count_nonzero(lumen) > AUTO_COARSE_CENTRELINE_VOXELS else 1)
        path_lps, voxels, distance, distance_grid = _centreline_path(
            lumen, grid, prepared["voxels"], prepared["endpoints"], closed, parameters, factor
        )
        extension = {"rectum_mm": 0.0, "caecum_mm": 0.0}
        if parameters.extend_ends and not closed:
            path_lps, head, tail = centreline_stage.extend_to_walls(path_lps, distance, distance_grid)
            extension = {"rectum_mm": round(head, 2), "caecum_mm": round(tail, 2)}
        endpoints = prepared["endpoints"]
        for name, point in voxels.items():
            endpoints.setdefault(name, {"source": "given"})["used_lps"] = [round(float(x), 3) for x in point]
        start = voxels.get("rectum") if closed else None
        centreline = centreline_stage.build_centreline(
            path_lps,
            closed=closed,
            smoothing_window_mm=parameters.centreline_smoothing_mm,
            control_spacing_mm=parameters.spline_control_spacing_mm,
            sample_spacing_mm=parameters.centreline_sample_spacing_mm,
            start_lps=start,
        )
        surface_distance = distance if factor == 1 else None

    with stage("laplace"):
        centre_flat, centre_lps = correspondence_stage.voxelise_centreline(centreline, lumen, grid)
        domain = correspondence_stage.build_domain(lumen, centre_flat)
        laplace = correspondence_stage.solve_laplace(
            domain,
            grid,
            tolerance=parameters.laplace_tolerance,
            solver=parameters.laplace_solver,
            surface_distance=surface_distance,
        )
        del distance, surface_distance

    with stage("correspondence"):
        correspondence = correspondence_stage.eulerian_correspondence(domain, grid, laplace, centre_lps)
        del domain

    with stage("texture"):
        voxel_u, voxel_v = tcoords_stage.voxel_tcoords(
            correspondence.surface_lps, correspondence.centreline_lps, centreline
        )
        points = polydata_points(surface)
        vertex = tcoords_stage.interpolate_to_vertices(
            points,
            correspondence.surface_lps,
            voxel_u,
            voxel_v,
            cutoff_mm=parameters.interpolation_cutoff_mm,
            neighbours=parameters.interpolation_neighbours,
            power=parameters.interpolation_power,
            closed=closed,
            method=parameters.interpolation,
        )
        tcoords_stage.attach_tcoords(surface, vertex.u, vertex.v)
        tcoords_stage.attach_tangents(surface)
        v_repeats = _attach_field_data(surface, points, centreline)

    with stage("quality"):
        quality = quality_stage.parameterisation_quality(
            points, polydata_triangles(surface), vertex.u, vertex.v, centreline
        )
        quality["filled_by_nearest"] = vertex.filled_by_nearest
        quality["unresolved_surface_voxels"] = correspondence.unresolved

    report = {
        "colontexture_version": __version__,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "input": {
            "size": list(geometry.shape[::-1]),
            "spacing": list(geometry.spacing),
            "origin": list(geometry.origin),
            "direction": list(geometry.direction),
        },
        "parameters": parameters.to_dict(),
        "closed": bool(closed),
        "endpoints": endpoints,
        "components": prepared["components"],
        "counts": {
            "lumen_voxels": int(np.count_nonzero(lumen)),
            "surface_voxels": int(correspondence.surface_flat.size),
            "centreline_voxels": int(centre_flat.size),
            "vertices": int(surface.GetNumberOfPoints()),
            "triangles": int(surface.GetNumberOfPolys()),
        },
        "centreline_length_mm": round(float(centreline.length), 3),
        "centreline_grid_factor": factor,
        "centreline_extension": extension,
        "texture_v_repeats": v_repeats,
        "centreline_holonomy_deg": round(float(np.degrees(centreline.holonomy)), 4),
        "laplace": {
            "iterations": laplace.iterations,
            "relative_residual": laplace.relative_residual,
            "grid_unknowns": list(laplace.levels),
        },
        "quality": quality,
        "timings_s": stage.timings,
    }
    return Result(surface, centreline, centreline.to_polydata(), report, lumen, grid)


def _centreline_path(
    lumen: np.ndarray,
    grid: ImageGeometry,
    voxels: dict,
    endpoints: dict,
    closed: bool,
    parameters: Parameters,
    factor: int,
):
    """Voxel centreline (LPS) found on the lumen grid, or on one ``factor`` times coarser.

    Returns the path, the endpoints used (LPS), the distance map and the grid it was computed on.
    """
    if factor > 1:
        work, work_grid = downsample_mask(lumen, grid, factor=factor, pad=1)
        voxels = {
            name: _nearest_inside(work, np.rint(work_grid.lps_to_zyx(grid.zyx_to_lps(v[None, :]))[0]).astype(int))
            for name, v in voxels.items()
        }
    else:
        work, work_grid = lumen != 0, grid
    distance = centreline_stage.distance_map(work, work_grid)
    thickest = float(distance.max())
    if thickest < 1.5 * max(grid.spacing):
        msg = (
            f"the lumen is at most {2 * thickest:.1f} mm across; a colon needs to be several voxels "
            f"({max(grid.spacing):.2f} mm) wide"
        )
        raise InputError(msg)
    if closed:
        path = centreline_stage.closed_loop_path(
            work, distance, work_grid, rule=parameters.backtracking, speed_power=parameters.speed_power
        )
    else:
        voxels = _open_endpoints(work, distance, work_grid, voxels, endpoints)
        path = centreline_stage.open_path(
            work,
            distance,
            work_grid,
            voxels["rectum"],
            voxels["caecum"],
            rule=parameters.backtracking,
            speed_power=parameters.speed_power,
        )
    used = {name: work_grid.zyx_to_lps(np.asarray(v)[None, :])[0] for name, v in voxels.items()}
    return work_grid.zyx_to_lps(path), used, distance, work_grid


def _nearest_inside(mask: np.ndarray, voxel: np.ndarray, reach: int = 2) -> np.ndarray:
    """``voxel`` if inside ``mask``, else the nearest inside voxel within ``reach`` voxels."""
    shape = np.asarray(mask.shape)
    voxel = np.clip(voxel, 0, shape - 1)
    if mask[tuple(voxel)]:
        return voxel
    lower, upper = np.maximum(voxel - reach, 0), np.minimum(voxel + reach + 1, shape)
    candidates = np.argwhere(mask[lower[0] : upper[0], lower[1] : upper[1], lower[2] : upper[2]]) + lower
    if candidates.size == 0:
        msg = "an endpoint lies in a part of the lumen too thin to follow"
        raise InputError(msg)
    return candidates[np.argmin(np.linalg.norm(candidates - voxel, axis=1))]


def _open_endpoints(
    inside: np.ndarray, distance: np.ndarray, grid: ImageGeometry, voxels: dict, endpoints: dict
) -> dict:
    """Fill in missing open-curve endpoints with geodesically farthest lumen points."""
    speed = inside.astype(np.float32)
    if "rectum" in voxels and "caecum" in voxels:
        return voxels
    if voxels:
        ((given, voxel),) = voxels.items()
        times = centreline_stage.arrival_times(speed, grid, [voxel])
        far = np.asarray(
            np.unravel_index(int(np.argmax(np.where(times < centreline_stage.UNREACHED, times, -1))), times.shape)
        )
        other = "caecum" if given == "rectum" else "rectum"
        endpoints[other] = {"source": "automatic (geodesically farthest from the " + given + ")"}
        return {given: voxel, other: far}
    first, second = centreline_stage.farthest_points(inside, distance, grid)
    z_first, z_second = grid.zyx_to_lps(np.stack([first, second]))[:, 2]
    rectum, caecum = (first, second) if z_first <= z_second else (second, first)  # LPS z: larger is superior
    endpoints["rectum"] = {"source": "automatic (more inferior of the two geodesically farthest points)"}
    endpoints["caecum"] = {"source": "automatic (other geodesically farthest point)"}
    return {"rectum": rectum, "caecum": caecum}


def _attach_field_data(surface: vtk.vtkPolyData, points: np.ndarray, centreline: centreline_stage.Centreline) -> float:
    """Store ``CentrelineLengthMM``, ``MeanRadiusMM`` and ``VRepeats`` with the mesh.

    ``VRepeats`` is how often a texture repeats along V so that its texels are about square: the
    texture's width spans half the circumference (U1 from 0 to 1), so one repeat is
    ``pi * r_mean`` long. Renderers and exporters read it from the mesh.
    """
    from vtk.util import numpy_support

    _, nearest = centreline._tree.query(points, workers=-1)
    mean_radius = float(np.mean(np.linalg.norm(points - centreline.points[nearest], axis=1)))
    v_repeats = float(max(1, round(centreline.length / (np.pi * max(mean_radius, 1e-6)))))
    for name, value in (
        ("CentrelineLengthMM", centreline.length),
        ("MeanRadiusMM", mean_radius),
        ("VRepeats", v_repeats),
    ):
        array = numpy_support.numpy_to_vtk(np.array([value], dtype=float), deep=True)
        array.SetName(name)
        surface.GetFieldData().AddArray(array)
    return v_repeats


def texture_ct(
    ct,
    geometry: ImageGeometry | None = None,
    *,
    rectum=None,
    caecum=None,
    seeds=(),
    position: str = "supine",
    parameters: Parameters | None = None,
    segmentation_parameters=None,
    progress: Progress | None = None,
) -> Result:
    """Textured colon surface from a CT colonography scan (section 2.1 then the mask pipeline).

    Parameters
    ----------
    ct
        ``[z, y, x]`` CT in HU with ``geometry``, or a 3D SimpleITK image.
    geometry
        Grid of ``ct`` (omit for a SimpleITK image).
    rectum, caecum, seeds
        Points in LPS mm inside the colon (see :func:`ColonTextureLib.segmentation.segment_colon`).
    position
        Patient position (gravity for the vertical filter).
    parameters, segmentation_parameters
        :class:`Parameters` and :class:`~ColonTextureLib.segmentation.SegmentationParameters`.
    progress
        ``progress(stage, fraction)``, with the stages of :data:`CT_STAGES`.

    Returns
    -------
    Result
        With ``segmentation`` (the colon mask on the CT grid) and the segmentation report under
        ``report["segmentation"]``.
    """
    from .segmentation import segment_colon

    ct, geometry = _voxels_and_geometry(ct, geometry, "CT")
    if progress:
        progress("segment", 0.0)
    start = time.perf_counter()
    segmented = segment_colon(
        ct,
        geometry,
        rectum=rectum,
        caecum=caecum,
        seeds=seeds,
        position=position,
        parameters=segmentation_parameters,
        progress=progress,
    )
    elapsed = round(time.perf_counter() - start, 3)
    result = texture_mask(
        segmented.mask, geometry, rectum=rectum, caecum=caecum, parameters=parameters, progress=progress
    )
    result.segmentation = segmented.mask
    result.report["segmentation"] = segmented.report
    result.report["timings_s"] = {"segment": elapsed, **result.report["timings_s"]}
    return result
