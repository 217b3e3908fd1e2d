"""The pipeline: one case request -> textured surface mesh, centreline and report.

:func:`run` is the one entry point: it loads the request's image
(:func:`ColonTextureLib.request.load`), segments a CT (2.1), then runs the stages (paper section
in brackets): prepare (component, endpoints, crop), surface (2.2), centreline (2.3), laplace and
correspondence (2.4), texture (2.5), quality; and builds the :class:`~ColonTextureLib.report.Report`
once, from what the stages returned. One progress callback ``progress(stage, fraction)`` is called
with 0 when a stage starts and 1 when it ends. :func:`texture_mask` and :func:`texture_ct` are
short forms of :func:`run` for arrays.

Examples
--------
>>> from ColonTextureLib.synthetic import phantoms
>>> from ColonTextureLib import pipeline
>>> tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
>>> result = pipeline.texture_mask(tube.mask, tube.geometry,
...                                rectum=tube.truth["rectum_lps"], caecum=tube.truth["caecum_lps"])
>>> result.surface.GetPointData().GetTCoords().GetName()
'TextureCoordinates'
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import threading
from dataclasses import dataclass, field

import numpy as np
import vtk
from scipy.spatial import cKDTree

from .arrays import (
    Threads,
    add_point_array,
    border_has_zero,
    boundary_voxels,
    component_counts,
    crop,
    fill_holes,
    flat_nonzero,
    label_components,
    nearest_voxel_within,
    polydata_points,
    polydata_triangles,
    worker_threads,
)
from .errors import CancelledError, InputError
from .evaluation import quality as quality_stage
from .geometry import ImageGeometry, downsample_mask
from .outputs.normal_map import BakeOptions, NormalMap
from .parameters import Parameters
from .progress import Progress, StageTimer
from .report import Report
from .request import CaseRequest, LoadedCase, load
from .stages import centreline as centreline_stage
from .stages import correspondence as correspondence_stage
from .stages import repair as repair_stage
from .stages import surface as surface_stage
from .stages import tcoords as tcoords_stage
from .stages import topology as topology_stage
from .stages.segmentation import SegmentationParameters, SegmentationResult, segment_colon

__all__ = ["CT_STAGES", "STAGES", "CaseRequest", "Parameters", "Result", "run", "texture_ct", "texture_mask"]

STAGES = ("prepare", "centreline", "laplace", "correspondence", "handles", "surface", "texture", "repair", "quality")
CT_STAGES = ("segment", *STAGES)
CROP_MARGIN_VOXELS = 3  # empty voxels kept round the lumen (the Laplace boundary layer needs one)
AUTO_COARSE_CENTRELINE_VOXELS = 3_000_000  # above this, the centreline is traced on a grid twice as coarse
AUTO_COARSE_SURFACE_VOXELS = 3_000_000  # above this, the surface is contoured on a grid twice as coarse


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
        The run's :class:`~ColonTextureLib.report.Report` (reads like the JSON mapping).
    lumen
        The selected, cropped lumen mask (``uint8``) and ``lumen_geometry`` its grid.
    segmentation, segmentation_geometry
        The CT front end's colon mask and the CT's grid (CT input only).
    normal_map
        The baked normal map, when :func:`run` was asked for one (``bake``).
    """

    surface: vtk.vtkPolyData
    centreline: centreline_stage.Centreline
    centreline_polydata: vtk.vtkPolyData
    report: Report
    lumen: np.ndarray
    lumen_geometry: ImageGeometry
    segmentation: np.ndarray | None = None
    segmentation_geometry: ImageGeometry | None = None
    normal_map: NormalMap | None = None


# --- the entry point -----------------------------------------------------------------------------------


def run(request: CaseRequest, *, bake: BakeOptions | None = None) -> Result:
    """Texture one case: everything the request says, nothing more.

    ``bake`` also bakes the normal map of the lumen onto the mesh (stage ``normal map``, paper 2.2;
    :func:`ColonTextureLib.outputs.normal_map.bake_normal_map`), recorded in the report as ``normal_map``.

    Raises
    ------
    InputError
        For input the user can fix (unreadable or empty image, points far outside the lumen,
        points in different components, a lumen too thin to follow, options that do not fit).
    CancelledError
        When ``request.cancel`` returned True at a check.
    """
    if not isinstance(request, CaseRequest):
        msg = f"run() takes a CaseRequest, e.g. CaseRequest('colon.nrrd', mode='mask'), got {type(request).__name__}"
        raise TypeError(msg)
    timer = StageTimer(request.progress, request.cancel)
    case = load(request)
    segmented = None
    mask = case.array
    if case.mode == "ct":
        with timer("segment"):
            segmented = segment_colon(
                case.array,
                case.geometry,
                rectum=request.rectum,
                caecum=request.caecum,
                seeds=request.seeds,
                position=case.position,
                parameters=request.segmentation_parameters,
                progress=request.progress,
                cancel=request.cancel,
            )
        mask = segmented.mask
    textured = _texture_lumen(mask, case.geometry, request, timer)
    baked = None
    if bake is not None:
        with timer("normal map"):
            baked = bake.bake(textured.surface, textured.prepared.lumen, textured.prepared.geometry)
    report = _build_report(case, request, textured, segmented, timer.timings, timer.peak_rss_mb)
    if baked is not None:
        report = dataclasses.replace(report, normal_map={**baked.record, "by": "run"})
    return Result(
        textured.surface,
        textured.centreline,
        textured.centreline.to_polydata(),
        report,
        textured.prepared.lumen,
        textured.prepared.geometry,
        None if segmented is None else segmented.mask,
        None if segmented is None else case.geometry,
        baked,
    )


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
    """Textured colon surface from a binary lumen mask (:func:`run` with ``mode="mask"``).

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
    """
    return run(
        CaseRequest(
            mask, geometry, mode="mask", rectum=rectum, caecum=caecum, closed=closed,
            parameters=parameters or Parameters(), progress=progress,
        )
    )  # fmt: skip


def texture_ct(
    ct,
    geometry: ImageGeometry | None = None,
    *,
    rectum=None,
    caecum=None,
    seeds=(),
    position: str | None = None,
    parameters: Parameters | None = None,
    segmentation_parameters: SegmentationParameters | None = None,
    progress: Progress | None = None,
) -> Result:
    """Textured colon surface from a CT colonography scan (:func:`run` with ``mode="ct"``).

    Parameters
    ----------
    ct
        ``[z, y, x]`` CT in HU with ``geometry``, or a 3D SimpleITK image.
    geometry
        Grid of ``ct`` (omit for a SimpleITK image).
    rectum, caecum, seeds
        Points in LPS mm inside the colon (see :func:`ColonTextureLib.stages.segmentation.segment_colon`).
    position
        Patient position (gravity for the vertical filter); default: the image's DICOM Patient
        Position, else supine.
    parameters, segmentation_parameters
        :class:`Parameters` and :class:`~ColonTextureLib.stages.segmentation.SegmentationParameters`.
    progress
        ``progress(stage, fraction)``, with the stages of :data:`CT_STAGES`.

    Returns
    -------
    Result
        With ``segmentation`` (the colon mask on the CT grid) and the segmentation report under
        ``report["segmentation"]``.
    """
    return run(
        CaseRequest(
            ct, geometry, mode="ct", rectum=rectum, caecum=caecum, seeds=seeds, position=position,
            parameters=parameters or Parameters(),
            segmentation_parameters=segmentation_parameters or SegmentationParameters(), progress=progress,
        )
    )  # fmt: skip


# --- the stages on a lumen mask ------------------------------------------------------------------------


@dataclass
class _Prepared:
    lumen: np.ndarray  # the kept component, cropped, holes filled (uint8)
    geometry: ImageGeometry  # its grid
    voxels: dict  # given endpoints: name -> voxel on the cropped grid
    endpoints: dict  # the report's endpoints section
    components: dict  # the report's components section
    warnings: list = field(default_factory=list)  # what looked wrong about the mask (report.json: warnings)


@dataclass
class _Traced:
    centreline: centreline_stage.Centreline
    grid_factor: int
    extension: dict
    surface_distance: np.ndarray | None  # the distance map on the lumen grid, when traced there
    cuts: list  # the contacts the first path went through, cut before the last trace
    end_voxels: list  # rectum and caecum voxels on the lumen grid (they must stay connected)
    detached_voxels: int = 0  # lumen the shortcut cuts separated from the ends (dropped)


@dataclass
class _Textured:
    prepared: _Prepared
    surface: vtk.vtkPolyData
    traced: _Traced
    counts: dict
    laplace: correspondence_stage.LaplaceSolution
    v_repeats: float
    quality: dict
    topology: dict
    repairs: dict
    meshing: dict  # the report's surface section: the grid contoured, its triangles, the decimation

    @property
    def centreline(self) -> centreline_stage.Centreline:
        return self.traced.centreline


def _texture_lumen(mask: np.ndarray, geometry: ImageGeometry, request: CaseRequest, timer: StageTimer) -> _Textured:
    parameters, closed = request.parameters, request.closed
    repair_handles = not parameters.keep_handles
    with timer("prepare"):
        prepared = _prepare(mask, geometry, request.rectum, request.caecum, parameters, label=request.label)
        grid = prepared.geometry
        uncut = prepared.lumen
    # the surface of this lumen, meshed on the second core while the centreline and Laplace run on
    # the first; it is the surface when no cut changes the lumen, else the cut lumen is meshed again
    meshed = _mesh_beside(uncut, grid, parameters)
    uncut_topology = texture = radius = measured = None  # (begun beside the other stages when needed)

    def cut_made() -> None:  # the report's topology before the cuts, found beside the cut lumen's mesh
        nonlocal uncut_topology
        if uncut_topology is None:
            uncut_topology = _Background(_marching_cubes_topology, uncut)

    try:
        with timer("centreline"):
            traced = _trace_centreline(prepared, closed, parameters, cut_shortcuts=repair_handles)
            lumen = prepared.lumen  # the shortcut cuts' lumen
            if lumen is not uncut:
                meshed.cancel()
                meshed = _mesh_beside(lumen, grid, parameters)
                cut_made()
        meshed_lumen = lumen

        def mesh_the_cut(cut_lumen: np.ndarray) -> None:  # the cut lumen's mesh, begun as soon as it is cut
            nonlocal meshed, meshed_lumen
            meshed.cancel()
            meshed, meshed_lumen = _mesh_beside(cut_lumen, grid, parameters), cut_lumen
            cut_made()

        with timer("laplace"):
            centre_flat, centre_lps = correspondence_stage.voxelise_centreline(traced.centreline, lumen, grid)
            domain = correspondence_stage.build_domain(lumen, centre_flat)
            laplace = correspondence_stage.solve_laplace(
                domain,
                grid,
                tolerance=parameters.laplace_tolerance,
                solver=parameters.laplace_solver,
                surface_distance=traced.surface_distance,
                report=timer.within("laplace"),
            )
            traced.surface_distance = None

        with timer("correspondence"):
            correspondence = correspondence_stage.eulerian_correspondence(
                domain, grid, laplace, centre_lps, keep_nodes=repair_handles
            )

        with timer("handles"):
            handles = _HandleRepair(list(traced.cuts), traced.detached_voxels)
            if repair_handles:
                lumen, correspondence = _cut_contacts(
                    prepared, traced, domain, correspondence, centre_lps, handles, parameters, on_cut=mesh_the_cut
                )
                prepared.lumen = lumen
            del domain
        # the surface voxels' U, V (eq. 5-10) and their search tree need no mesh: made while a cut
        # lumen's mesh is still being made (at once where the mesh is ready: the run waits on them,
        # so at its own priority)
        texture = _Background(_voxel_tcoords, correspondence, traced.centreline, threaded=True, low=False)

        with timer("surface"):
            if lumen is meshed_lumen:
                mesh = meshed.result()
            else:
                meshed.cancel()
                mesh = _mesh_analysed(lumen, grid, parameters)
            surface, meshing, points, triangles = mesh.surface, mesh.meshing, mesh.points, mesh.triangles
        meshed = None

        with timer("texture"):
            vertex = _vertex_tcoords(points, correspondence, texture.result(), parameters, closed)
            u, v = vertex.u, vertex.v

        with timer("repair"):
            # the mesh's mean radius needs no map: measured on the core the repair (one thread) leaves idle
            radius = _Background(_mean_radius, points, traced.centreline, threaded=True, low=False)
            map_repair = None
            if parameters.map_repair:
                u, v, map_repair = repair_stage.repair_map(
                    points, triangles, u, v, traced.centreline,
                    jump_limit=parameters.repair_jump_limit, graph=mesh.graph,
                )  # fmt: skip
            # the map's quality measured beside its tangent frames (both only read the map)
            edges = None if mesh.graph is None else mesh.graph.edges
            map_now = (points, triangles, u, v, traced.centreline, edges)
            measured = _Background(_quality, *map_now, threaded=True, low=False)
            tcoords_stage.attach_tcoords(surface, u, v)
            tcoords_stage.attach_tangents(surface)
            v_repeats = _attach_field_data(surface, traced.centreline, radius.result())

        with timer("quality"):
            quality = measured.result()
            quality["filled_by_nearest"] = vertex.filled_by_nearest
            quality["unresolved_surface_voxels"] = correspondence.unresolved
            after = mesh.topology
            before, found = after, None if uncut_topology is None else uncut_topology.result()
            if handles.cuts:  # the surface the mask had before the cuts (its marching-cubes mesh: same topology)
                before = _marching_cubes_topology(uncut) if found is None else found
            topology = {**after, "before_repair": before, "target_genus": 1.0 if closed else 0.0}
            repairs = {
                "handles": _handle_report(handles, traced.centreline, repair_handles),
                "map": map_repair if map_repair is not None else {"applied": False},
            }

    except BaseException:  # a failed or cancelled run: stop the jobs beside it before the error (see _Background)
        for job in (meshed, uncut_topology, texture, radius, measured):
            if job is not None:
                job.cancel()
        raise

    counts = {
        "lumen_voxels": int(np.count_nonzero(lumen)),
        "surface_voxels": int(correspondence.surface_flat.size),
        "centreline_voxels": int(centre_flat.size),
        "vertices": int(surface.GetNumberOfPoints()),
        "triangles": int(surface.GetNumberOfPolys()),
    }
    return _Textured(prepared, surface, traced, counts, laplace, v_repeats, quality, topology, repairs, meshing)


def _mesh(
    lumen: np.ndarray, grid: ImageGeometry, parameters: Parameters, abort: threading.Event | None = None
) -> tuple[vtk.vtkPolyData, dict]:
    """The lumen's surface and how it was made (the report's ``surface`` section)."""
    factor = parameters.surface_grid or (2 if np.count_nonzero(lumen) > AUTO_COARSE_SURFACE_VOXELS else 1)
    details: dict = {}
    surface = surface_stage.mesh_lumen(
        lumen,
        grid,
        smoothing_iterations=parameters.smoothing_iterations,
        smoothing_passband=parameters.smoothing_passband,
        decimation_target_reduction=parameters.decimation,
        decimation_regularization=parameters.decimation_regularization,
        relaxation_iterations=parameters.relaxation_iterations,
        grid_factor=factor,
        abort=abort,
        details=details,
    )
    return surface, {"grid_factor_requested": factor, **details}


@dataclass
class _Meshed:
    """The lumen's surface and what the later stages read of the mesh alone."""

    surface: vtk.vtkPolyData
    meshing: dict  # the report's surface section
    points: np.ndarray
    triangles: np.ndarray
    graph: repair_stage.MeshGraph | None  # (with the map repair only)
    topology: dict  # quality_stage.surface_topology of the mesh


def _mesh_analysed(
    lumen: np.ndarray, grid: ImageGeometry, parameters: Parameters, abort: threading.Event | None = None
) -> _Meshed:
    """:func:`_mesh`, then the mesh's graph for the map repair and its topology (in the background,
    they are ready long before the repair: 0.8 s of it on a 439 k-triangle colon)."""
    surface, meshing = _mesh(lumen, grid, parameters, abort)
    if abort is not None and abort.is_set():  # (a cut made this mesh useless: no graph for it)
        msg = "meshing was cancelled"
        raise CancelledError(msg)
    points, triangles = polydata_points(surface), polydata_triangles(surface)
    graph = repair_stage.mesh_graph(points, triangles) if parameters.map_repair else None
    topology = quality_stage.surface_topology(triangles, surface.GetNumberOfPoints())
    return _Meshed(surface, meshing, points, triangles, graph, topology)


def _mesh_beside(lumen: np.ndarray, grid: ImageGeometry, parameters: Parameters) -> _Background:
    """:func:`_mesh_analysed` in the background, stopped by :meth:`_Background.cancel`."""
    abort = threading.Event()
    return _Background(_mesh_analysed, lumen, grid, parameters, abort, abort=abort)


# VTK's Python wrappers release the GIL while a filter runs from VTK 9.3 on (measured: Slicer 5.10's
# 9.5 and 5.12's 9.6 do; 5.8's 9.2 holds it, so a VTK thread would stall the main thread at some
# NumPy call until the filter ends, and a mesh that a cut made useless would cost its full time)
VTK_RELEASES_GIL = (vtk.vtkVersion.GetVTKMajorVersion(), vtk.vtkVersion.GetVTKMinorVersion()) >= (9, 3)


BACKGROUND_NICE = 10  # niceness of the background thread (Linux): it takes the cores the voxel stages leave


def _yield_to_the_caller() -> None:
    """Lower the calling thread's priority (Linux: a thread is a task of its own there), so a background
    stage takes only the CPU the voxel stages' threads leave idle, and all of it when they wait for it."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError):  # not permitted here: the thread keeps the caller's priority
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), BACKGROUND_NICE)


class _Background:
    """``function(*args)`` in a thread of its own; :meth:`result` waits for it and re-raises its error.

    VTK's filters release the GIL, so a VTK stage runs on the second core beside NumPy and SciPy
    work on the first. Not a daemon: a thread still inside VTK when the interpreter shuts down
    corrupts the heap (a failed run's exit aborted), so a run that fails or is cancelled calls
    :meth:`cancel`, which sets ``abort`` (the mesh stops as its running filter ends) and waits.
    Where VTK holds the GIL (:data:`VTK_RELEASES_GIL`), nothing runs until :meth:`result`, which
    then calls ``function`` itself, and :meth:`cancel` drops the call unmade. ``threaded=True``
    runs it in a thread whatever VTK does (NumPy and SciPy work); ``low`` runs the thread at
    :data:`BACKGROUND_NICE` (``False`` for work the caller will soon wait on).
    """

    def __init__(
        self, function, *args, abort: threading.Event | None = None, threaded: bool | None = None, low: bool = True
    ) -> None:
        self._value = None
        self._error: BaseException | None = None
        self._call = None
        self._abort = abort
        if not (VTK_RELEASES_GIL if threaded is None else threaded):
            self._call, self._thread = (function, args), None
            return

        def target() -> None:
            if low:  # (at the lower priority: it takes the cores the caller's work leaves)
                _yield_to_the_caller()
            try:
                self._value = function(*args)
            except BaseException as error:  # handed to the caller by result()
                self._error = error

        self._thread = threading.Thread(target=target, name=f"colontexture-{function.__name__}")
        self._thread.start()

    def cancel(self) -> None:
        """Stop the call (at its next check of ``abort``) and wait for it, discarding its result and any error."""
        if self._abort is not None:
            self._abort.set()
        if self._thread is not None:
            self._thread.join()
        self._value = self._error = self._call = None

    def result(self):
        if self._call is not None:
            function, args = self._call
            self._call = None
            return function(*args)
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value


@dataclass
class _HandleRepair:
    cuts: list
    detached_voxels: int


def _cut_contacts(
    prepared, traced, domain, correspondence, centre_lps, handles: _HandleRepair, parameters, *, on_cut=None
):
    """Cut where the correspondence jumps between distant stretches; the cut lumen's surface correspondence.
    ``on_cut(lumen)`` is called with the cut lumen before its correspondence is looked up."""
    centreline, grid = traced.centreline, prepared.geometry
    known = np.isfinite(correspondence.centreline_lps).all(axis=1)
    phi = correspondence.centreline_lps[known]
    arc_length = np.full(known.size, np.nan)
    arc_length[known] = centreline.locate(phi)
    profile = topology_stage.radius_profile(
        arc_length[known], np.linalg.norm(correspondence.surface_lps[known] - phi, axis=1), centreline.length
    )
    n = domain.n_unknown
    numbered = domain.code  # (numbered again here if the correspondence released it: not on each thread)

    def index_of(flat: np.ndarray) -> np.ndarray:
        """Position in the voxel list below (unknowns, then centreline voxels) from the domain's codes."""
        code = numbered[flat]
        np.putmask(code, code >= n, -1)  # S
        centre = np.flatnonzero(code <= -2)  # C: -2 - k is voxel n + k
        code[centre] = n - 2 - code[centre]
        return code

    flat, s_mm = topology_stage.find_contacts(
        domain.shape,
        np.concatenate([domain.node_flat[:n], domain.centre_flat]),
        # (float32, the nodes' own precision: the centreline voxels' points rounded to it, 1e-5 mm)
        np.concatenate([correspondence.node_phi[:n], centre_lps.astype(np.float32)]),
        centreline,
        profile,
        radius_factor=parameters.contact_radius_factor,
        min_jump_mm=parameters.contact_min_jump_mm,
        index_of=index_of,
    )
    if flat.size == 0:
        correspondence.node_phi = None
        correspondence.arc_length_mm = arc_length  # (the texture stage's V)
        return prepared.lumen, correspondence
    cut = topology_stage.apply_cuts(prepared.lumen, flat, s_mm, grid, list(traced.end_voxels))
    if on_cut is not None and cut.lumen is not prepared.lumen:
        on_cut(cut.lumen)
    handles.cuts += cut.cuts
    handles.detached_voxels += cut.detached_voxels
    within = correspondence_stage.surface_correspondence_within(cut.lumen, domain, correspondence, centre_lps, grid)
    return cut.lumen, within


def _handle_report(handles: _HandleRepair, centreline, applied: bool) -> dict:
    cuts = []
    for cut in handles.cuts:
        if "s_mm" in cut:
            cut = {**cut, "v": [round(s / centreline.length, 4) for s in cut["s_mm"]]}
        cuts.append(cut)
    return {
        "applied": applied,
        "cuts": cuts,
        "removed_voxels": int(sum(c.get("voxels", 0) for c in handles.cuts)),
        "detached_voxels": handles.detached_voxels,
    }


def _build_report(
    case: LoadedCase,
    request: CaseRequest,
    textured: _Textured,
    segmented: SegmentationResult | None,
    timings: dict,
    peak_rss_mb: dict,
) -> Report:
    """The run's report, in one place, from what the stages returned."""
    centreline, laplace = textured.centreline, textured.laplace
    segmentation = None
    if segmented is not None:
        segmentation = {
            **segmented.report,
            "position_source": case.position_source,
            "seeds_lps": [list(map(float, s)) for s in request.seeds],
        }
    return Report(
        input=case.source,
        parameters=request.parameters.to_dict(),
        closed=request.closed,
        endpoints=textured.prepared.endpoints,
        components=textured.prepared.components,
        counts=textured.counts,
        centreline_length_mm=round(float(centreline.length), 3),
        centreline_grid_factor=textured.traced.grid_factor,
        centreline_extension=textured.traced.extension,
        texture_v_repeats=textured.v_repeats,
        centreline_holonomy_deg=round(float(np.degrees(centreline.holonomy)), 4),
        laplace={
            "iterations": laplace.iterations,
            "relative_residual": laplace.relative_residual,
            "grid_unknowns": list(laplace.levels),
        },
        surface=textured.meshing,
        quality=textured.quality,
        topology=textured.topology,
        repairs=textured.repairs,
        timings_s=dict(timings),
        peak_rss_mb=dict(peak_rss_mb),
        segmentation=segmentation,
        warnings=[*textured.prepared.warnings, *_centreline_warnings(textured, request.closed)],
        request=request.fingerprint(case.source.sha256, case.mode),
    )


# --- prepare -------------------------------------------------------------------------------------------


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


def _mask_warnings(mask: np.ndarray, label: int | None, sizes: np.ndarray, keep: int) -> list[str]:
    """Warnings about a mask that textures, but maybe not as meant."""
    warnings = []
    values = _label_values(mask) if label is None else []
    if len(values) > 1:
        shown = ", ".join(f"{v:g}" for v in values[:8]) + (", ..." if len(values) > 8 else "")
        warnings.append(
            f"the mask holds {len(values)} label values ({shown}); all nonzero voxels were taken as the lumen: "
            "give --label N to texture one label"
        )
    total = int(sizes.sum())
    if sizes[keep - 1] < 0.5 * total:
        warnings.append(
            f"the part of the lumen textured holds only {100 * sizes[keep - 1] / total:.0f} % of the mask's "
            f"{total} lumen voxels ({len(sizes)} separate parts, the rest discarded); check the segmentation, "
            "or put --rectum and --caecum in the part to texture"
        )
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


def _prepare(
    mask: np.ndarray, geometry: ImageGeometry, rectum, caecum, parameters: Parameters, *, label: int | None = None
) -> _Prepared:
    """The lumen component holding the endpoints (or the largest), cropped with a margin, holes filled.

    ``label`` selects one value of a label map as the lumen (None: every nonzero voxel).
    """
    mask = np.asarray(mask)
    lumen = _check_mask_values(mask, label)
    # a lumen of one part, the usual case, is only counted: no label grid (0.9 GB on a 219 M-voxel box)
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
    # the lumen's voxels only (a tenth of the box or less): their labels, the sizes, and the kept part's box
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
    return _Prepared(cropped.view(np.uint8), geometry.crop(lower, upper), voxels, endpoints, components, warnings)


# --- centreline (2.3) ----------------------------------------------------------------------------------


MAX_SHORTCUT_ROUNDS = 3  # times the centreline is traced again after cutting a contact it went through


def _trace_centreline(prepared: _Prepared, closed: bool, parameters: Parameters, *, cut_shortcuts: bool) -> _Traced:
    """Fast marching, back propagation and the spline, with the ends extended to the end walls.

    With ``cut_shortcuts`` (handle repair), a contact the voxel path went through is cut from
    ``prepared.lumen`` and the path is traced again (:func:`~ColonTextureLib.stages.topology.shortcut_cuts`).
    """
    grid = prepared.geometry
    cuts: list[dict] = []
    detached = 0
    for attempt in range(MAX_SHORTCUT_ROUNDS + 1):
        lumen = prepared.lumen
        factor = parameters.centreline_grid or (2 if np.count_nonzero(lumen) > AUTO_COARSE_CENTRELINE_VOXELS else 1)
        path_lps, voxels, distance, distance_grid = _centreline_path(
            lumen, grid, prepared.voxels, prepared.endpoints, closed, parameters, factor
        )
        ends = [_nearest_inside(lumen, np.rint(grid.lps_to_zyx(p[None, :])[0]).astype(int)) for p in voxels.values()]
        if not cut_shortcuts or closed or attempt == MAX_SHORTCUT_ROUNDS:
            break  # (the last path is always traced on the lumen as it now is)
        necks = topology_stage.necks_along_path(distance, path_lps, distance_grid)
        cut = topology_stage.shortcut_cuts(lumen, grid, necks, ends) if necks else None
        if cut is None or not cut.cuts:
            break
        cuts += cut.cuts
        detached += cut.detached_voxels
        prepared.lumen = cut.lumen
    if not closed:  # onto the distance ridge: the minimal path cuts the inside of bends
        path_lps = centreline_stage.recentre(path_lps, distance, distance_grid)
    extension = {"rectum_mm": 0.0, "caecum_mm": 0.0}
    if parameters.extend_ends and not closed:
        path_lps, head, tail = centreline_stage.extend_to_walls(path_lps, distance, distance_grid)
        extension = {"rectum_mm": round(head, 2), "caecum_mm": round(tail, 2)}
    for name, point in voxels.items():
        prepared.endpoints.setdefault(name, {"source": "given"})["used_lps"] = [round(float(x), 3) for x in point]
    centreline = centreline_stage.build_centreline(
        path_lps,
        closed=closed,
        smoothing_window_mm=parameters.centreline_smoothing_mm,
        control_spacing_mm=parameters.spline_control_spacing_mm,
        sample_spacing_mm=parameters.centreline_sample_spacing_mm,
        start_lps=voxels.get("rectum") if closed else None,
    )
    for cut in cuts:  # the stretches a shortcut cut separates: where its neck lies on the new centreline
        cut["s_mm"] = _two_arcs_near(centreline, np.asarray(cut["position_lps"]), 2.0 * cut["neck_mm"] + 5.0)
    return _Traced(centreline, factor, extension, distance if factor == 1 else None, cuts, ends, detached)


def _two_arcs_near(centreline: centreline_stage.Centreline, point: np.ndarray, reach_mm: float) -> list[float]:
    """The arc lengths of the two stretches of the centreline nearest a point (the two sides of a contact)."""
    near = np.flatnonzero(np.linalg.norm(centreline.points - point, axis=1) <= max(reach_mm, 3 * centreline.step))
    s = centreline.arc_length[near] if near.size else centreline.locate(point[None, :])
    return topology_stage.two_sides(np.repeat(s, 2) if s.size == 1 else s)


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
        if np.array_equal(voxels["rectum"], voxels["caecum"]):
            msg = (
                "the rectum and caecum points are the same place (the same lumen voxel); place them at the colon's "
                "two ends, or leave them out to find the ends automatically"
            )
            raise InputError(msg)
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
    if "rectum" in voxels and "caecum" in voxels:
        return voxels
    speed = inside.astype(np.float32)
    if voxels:
        ((given, voxel),) = voxels.items()
        times = centreline_stage.arrival_times(speed, grid, [voxel])
        far = np.asarray(centreline_stage.farthest_reached(times))
        other = "caecum" if given == "rectum" else "rectum"
        endpoints[other] = {"source": "automatic (geodesically farthest from the " + given + ")"}
        return {given: voxel, other: far}
    first, second = centreline_stage.farthest_points(inside, distance, grid)
    z_first, z_second = grid.zyx_to_lps(np.stack([first, second]))[:, 2]
    rectum, caecum = (first, second) if z_first <= z_second else (second, first)  # LPS z: larger is superior
    endpoints["rectum"] = {"source": "automatic (more inferior of the two geodesically farthest points)"}
    endpoints["caecum"] = {"source": "automatic (other geodesically farthest point)"}
    return {"rectum": rectum, "caecum": caecum}


BEYOND_ENDS_WARNING = 0.25  # of the surface beyond the centreline's ends (a whole tube: its two end caps, ~5 %)
LOOP_END_FRACTION = 0.15  # a handle cut joining the first and the last this much of the centreline closes a loop


def _centreline_warnings(textured: _Textured, closed: bool) -> list[str]:
    """Warnings about a centreline that does not follow the whole lumen (endpoints too close, a loop run open)."""
    centreline = textured.centreline
    if closed:
        return []
    points = polydata_points(textured.surface)
    nearest = centreline.nearest_sample(points)
    beyond = float(np.mean((nearest == 0) | (nearest == len(centreline.points) - 1)))
    warnings = []
    joins_ends = [
        cut
        for cut in textured.repairs["handles"]["cuts"]
        if len(cut.get("v", [])) == 2 and min(cut["v"]) < LOOP_END_FRACTION and max(cut["v"]) > 1 - LOOP_END_FRACTION
    ]
    if joins_ends and textured.topology["before_repair"].get("genus") == 1:
        warnings.append(
            "the lumen looks like a closed loop (one handle, joining the centreline's two ends, was cut to open it); "
            "if it is one, run with --closed"
        )
    elif beyond > BEYOND_ENDS_WARNING:
        ends = [np.asarray(textured.prepared.endpoints[name].get("used_lps", np.nan)) for name in ("rectum", "caecum")]
        warnings.append(
            f"the centreline is {centreline.length:.0f} mm long but {100 * beyond:.0f} % of the surface lies beyond "
            f"its ends (rectum and caecum {np.linalg.norm(ends[0] - ends[1]):.0f} mm apart): it follows only part "
            "of the lumen; place --rectum and --caecum at the colon's two ends"
        )
    return warnings


def _quality(points, triangles, u, v, centreline, edges) -> dict:
    """:func:`~ColonTextureLib.evaluation.quality.parameterisation_quality` of the final map."""
    return quality_stage.parameterisation_quality(points, triangles, u, v, centreline, edges=edges)


def _mean_radius(points: np.ndarray, centreline: centreline_stage.Centreline) -> float:
    """The mesh vertices' mean distance (mm) to their nearest sample of the centreline."""
    nearest = centreline.nearest_sample(points)
    return float(np.mean(np.linalg.norm(points - centreline.points[nearest], axis=1)))


def _attach_field_data(surface: vtk.vtkPolyData, centreline: centreline_stage.Centreline, mean_radius: float) -> float:
    """Store ``CentrelineLengthMM``, ``MeanRadiusMM`` (:func:`_mean_radius`) and ``VRepeats`` with the mesh.

    ``VRepeats`` is how often a texture repeats along V so that its texels are about square: the
    texture's width spans half the circumference (U1 from 0 to 1), so one repeat is
    ``pi * r_mean`` long. Renderers and exporters read it from the mesh.
    """
    v_repeats = float(max(1, round(centreline.length / (np.pi * max(mean_radius, 1e-6)))))
    for name, value in (
        ("CentrelineLengthMM", centreline.length),
        ("MeanRadiusMM", mean_radius),
        ("VRepeats", v_repeats),
    ):
        add_point_array(surface, name, [value], dtype=float, field=True)
    return v_repeats


# --- texture (2.5) -------------------------------------------------------------------------------------


def _marching_cubes_topology(lumen: np.ndarray) -> dict:
    """The topology of a lumen's marching-cubes surface."""
    return quality_stage.surface_topology(polydata_triangles(surface_stage.marching_cubes(lumen)))


def _voxel_tcoords(correspondence, centreline) -> tuple[np.ndarray, np.ndarray, cKDTree]:
    """U, V of the surface voxels (eq. 5-10), and the search tree of those with a correspondence
    (the ones U, V are finite at; interpolate_to_vertices checks it), side by side."""
    known = np.isfinite(correspondence.centreline_lps).all(axis=1)
    with Threads(worker_threads()) as threads:
        (voxel_u, voxel_v), tree = threads.call(
            lambda: tcoords_stage.voxel_tcoords(
                correspondence.surface_lps, correspondence.centreline_lps, centreline,
                arc_length_mm=correspondence.arc_length_mm,
            ),
            lambda: cKDTree(correspondence.surface_lps[known]),
        )  # fmt: skip
    return voxel_u, voxel_v, tree


def _vertex_tcoords(points, correspondence, voxels, parameters: Parameters, closed: bool):
    """The surface voxels' U, V (``voxels``: :func:`_voxel_tcoords`) interpolated onto the mesh vertices."""
    voxel_u, voxel_v, tree = voxels
    return tcoords_stage.interpolate_to_vertices(
        points,
        correspondence.surface_lps,
        voxel_u,
        voxel_v,
        cutoff_mm=parameters.interpolation_cutoff_mm,
        neighbours=parameters.interpolation_neighbours,
        power=parameters.interpolation_power,
        closed=closed,
        method=parameters.interpolation,
        tree=tree,
    )
