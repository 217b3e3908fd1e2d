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

import dataclasses
import functools
import threading
import time
from dataclasses import dataclass

import numpy as np
import vtk
from scipy.spatial import cKDTree
from vtk.util import numpy_support

from . import fielddata, warning_table
from .arrays import Threads, add_point_array, polydata_points, polydata_triangles, worker_threads
from .compat import VTK_RELEASES_GIL
from .concurrency import Background
from .errors import CancelledError, InputError
from .geometry import ImageGeometry, downsample_mask
from .memory import peak_resident_mb
from .parameters import Parameters
from .progress import Progress, StageTimer
from .report import Report
from .request import CaseRequest, LoadedCase, load
from .stages import centreline as centreline_stage
from .stages import conformal as conformal_stage
from .stages import correspondence as correspondence_stage
from .stages import prepare as prepare_stage
from .stages import quality as quality_stage
from .stages import remesh as remesh_stage
from .stages import repair as repair_stage
from .stages import surface as surface_stage
from .stages import tcoords as tcoords_stage
from .stages import topology as topology_stage
from .stages.normal_map import BakeOptions, NormalMap
from .stages.segmentation import SegmentationParameters, SegmentationResult, segment_colon

__all__ = ["CT_STAGES", "STAGES", "CaseRequest", "Parameters", "Result", "run", "texture_ct", "texture_mask"]

STAGES = ("prepare", "centreline", "laplace", "correspondence", "handles", "surface", "texture", "repair", "quality",
          "conformal")  # fmt: skip
CT_STAGES = ("segment", *STAGES)
AUTO_COARSE_CENTRELINE_VOXELS = 3_000_000  # above this, the centreline is traced on a grid twice as coarse
AUTO_COARSE_SURFACE_VOXELS = 3_000_000  # above this, the surface is contoured on a grid twice as coarse
_Background = Background  # (the name the tests of the background mesh read)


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
    prepared: prepare_stage.Prepared
    surface: vtk.vtkPolyData
    traced: _Traced
    counts: dict
    laplace: correspondence_stage.LaplaceSolution
    v_repeats: float
    quality: dict
    topology: dict
    repairs: dict
    meshing: dict  # the report's surface section: the grid contoured, its triangles, the decimation
    conformal: dict | None = None  # the report's conformal section (the second texture-coordinate set)
    extent: tuple[float, float] | None = None  # (:func:`_centreline_extent`; None for a closed loop)

    @property
    def centreline(self) -> centreline_stage.Centreline:
        return self.traced.centreline


@dataclass
class _Jobs:
    """The background jobs of one lumen's run (:class:`~ColonTextureLib.concurrency.Background`), held
    here for every stage to begin, wait on or replace; a failed or cancelled run cancels them all."""

    grid: ImageGeometry
    parameters: Parameters
    uncut: np.ndarray  # the prepared lumen, before any cut
    meshed: Background | None = None  # the surface of meshed_lumen, made beside the voxel stages
    meshed_lumen: np.ndarray | None = None
    patched_from: list = dataclasses.field(default_factory=list)  # the meshes a patched mesh is made from
    uncut_topology: Background | None = None  # the report's topology before the cuts
    texture: Background | None = None  # the surface voxels' U, V and their search tree
    radius: Background | None = None  # the mesh's mean radius
    measured: Background | None = None  # the map's quality
    harmonic: Background | None = None  # the conformal set's W, which needs no U
    extent: Background | None = None  # how far the centreline reaches (:func:`_centreline_extent`)

    def mesh(self, lumen: np.ndarray) -> None:
        """Begin meshing ``lumen`` in the background, in place of the mesh begun before (cancelled)."""
        if self.meshed is not None:
            self.meshed.cancel()
        self.meshed, self.meshed_lumen = _mesh_beside(lumen, self.grid, self.parameters), lumen

    def mesh_the_cut(self, cut_lumen: np.ndarray, *, patch: bool = False) -> None:
        """The cut lumen's mesh, begun as soon as it is cut, and beside it the topology before the cuts.
        With ``patch`` (a cut made late, when the mesh begun before is nearly made) that mesh goes on
        and the cut lumen's is made from it, meshed again only round the cuts
        (:mod:`~ColonTextureLib.stages.remesh`), where VTK runs beside the caller."""
        if not patch or self.meshed is None or not VTK_RELEASES_GIL:  # (else the lumen is meshed twice)
            self.mesh(cut_lumen)
        else:
            self.patched_from.append(self.meshed)
            abort = threading.Event()
            self.meshed = Background(
                _mesh_patched, self.meshed, self.meshed_lumen, cut_lumen, self.grid, self.parameters, abort,
                abort=abort, threaded=True,
            )  # fmt: skip
            self.meshed_lumen = cut_lumen
        self.count_uncut_topology()

    def count_uncut_topology(self) -> None:
        """Begin counting the topology of the lumen before any cut (the report's ``before_repair``),
        unless begun already."""
        if self.uncut_topology is None:  # (VTK work: in a thread only where VTK releases the GIL)
            self.uncut_topology = Background(_marching_cubes_topology, self.uncut, threaded=VTK_RELEASES_GIL)

    def cancel(self) -> None:
        """Stop every job begun (see :meth:`~ColonTextureLib.concurrency.Background.cancel`)."""
        jobs = (self.meshed, *self.patched_from, self.uncut_topology, self.texture, self.radius, self.measured,
                self.harmonic, self.extent)  # fmt: skip
        for job in jobs:
            if job is not None:
                job.cancel()


@dataclass
class _LumenRun:
    """What the stages after prepare share: the request's settings, the lumen, the jobs beside them."""

    parameters: Parameters
    closed: bool
    repair_handles: bool
    prepared: prepare_stage.Prepared
    jobs: _Jobs
    timer: StageTimer
    local: topology_stage.LocalRepair | None = None  # the handles repaired on the mask before the centreline
    local_seconds: float = 0.0  # what that took (counted in the handles stage's time)


def _repair_local_handles(prepared, parameters: Parameters, jobs: _Jobs, *, closed: bool):
    """Strands, fold holes, pinholes and thin contacts cut or filled on the prepared lumen, and the
    seconds it took (the handles stage's time includes them). Where the lumen has handles, the
    topology before the repairs is counted beside the search (which leaves the second core idle)."""
    if parameters.keep_handles:
        return None, 0.0
    start = time.perf_counter()
    euler = topology_stage.euler_characteristic(prepared.lumen)
    if 1 - euler > int(closed):  # (one part: its genus; see repair_local_handles)
        jobs.count_uncut_topology()
    local = topology_stage.repair_local_handles(
        prepared.lumen, prepared.geometry, cut_far=not closed, target_genus=int(closed), euler=euler
    )
    if local.repairs:
        prepared.lumen = local.lumen
    return local, time.perf_counter() - start


@dataclass
class _Corresponded:
    """What the laplace, correspondence and handles stages give the later ones."""

    lumen: np.ndarray  # the lumen as finally cut
    correspondence: correspondence_stage.Correspondence
    laplace: correspondence_stage.LaplaceSolution
    handles: _HandleRepair
    centreline_voxels: int


def _texture_lumen(mask: np.ndarray, geometry: ImageGeometry, request: CaseRequest, timer: StageTimer) -> _Textured:
    """The stages on a lumen mask, prepare to quality, with the mesh and other jobs beside them."""
    parameters = request.parameters
    with timer("prepare"):
        prepared = prepare_stage.prepare_lumen(
            mask, geometry, request.rectum, request.caecum, parameters, label=request.label
        )
    jobs = _Jobs(prepared.geometry, parameters, prepared.lumen)
    try:
        local, local_seconds = _repair_local_handles(prepared, parameters, jobs, closed=request.closed)
        # the surface of this lumen, meshed on the second core while the centreline and Laplace run on
        # the first; it is the surface when no cut changes the lumen, else the cut lumen is meshed again
        jobs.mesh(prepared.lumen)
        state = _LumenRun(parameters, request.closed, not parameters.keep_handles, prepared, jobs, timer, local,
                          local_seconds)  # fmt: skip
        return _stages_after_prepare(state)
    except BaseException:  # a failed or cancelled run: stop the jobs beside it before the error (see Background)
        jobs.cancel()
        raise


def _stages_after_prepare(state: _LumenRun) -> _Textured:
    """Centreline to quality on the prepared lumen."""
    traced = _centreline_stage(state)
    corresponded = _correspondence_stages(state, traced)
    correspondence = corresponded.correspondence
    # the surface voxels' U, V (eq. 5-10) and their search tree need no mesh: made while a cut
    # lumen's mesh is still being made (at once where the mesh is ready: the run waits on them,
    # so at its own priority)
    state.jobs.texture = Background(_voxel_tcoords, correspondence, traced.centreline, threaded=True, low=False)
    mesh = _surface_stage(state, corresponded.lumen)
    if not state.closed:  # (the report's warnings read it at the end: found on the time the other stages leave)
        state.jobs.extent = Background(_centreline_extent, mesh.points, traced.centreline, corresponded.lumen,
                                       state.prepared.geometry, threaded=True)  # fmt: skip
    with state.timer("texture"):
        textures = state.jobs.texture.result()
        vertex = _vertex_tcoords(mesh.points, correspondence, textures, state.parameters, state.closed)
    if not state.closed:  # (the conformal set's W needs only the poles, which the map repair leaves: found beside it)
        poles = conformal_stage.poles_of(vertex.v.astype(np.float32))  # (as colon.vtp stores V)
        state.jobs.harmonic = Background(conformal_stage.harmonic_coordinate, mesh.points, mesh.triangles, poles,
                                         threaded=True, low=False)  # fmt: skip
    map_repair, v_repeats = _repair_stage(state, mesh, vertex, traced.centreline)
    quality, topology, repairs = _quality_stage(state, mesh, vertex, corresponded, map_repair, traced.centreline)
    conformal = _conformal_stage(state, mesh)
    surface = mesh.surface
    counts = {
        "lumen_voxels": int(np.count_nonzero(corresponded.lumen)),
        "surface_voxels": int(correspondence.surface_flat.size),
        "centreline_voxels": corresponded.centreline_voxels,
        "vertices": int(surface.GetNumberOfPoints()),
        "triangles": int(surface.GetNumberOfPolys()),
    }
    prepared, laplace = state.prepared, corresponded.laplace
    extent = None if state.jobs.extent is None else state.jobs.extent.result()
    return _Textured(prepared, surface, traced, counts, laplace, v_repeats, quality, topology, repairs, mesh.meshing,
                     conformal, extent)  # fmt: skip


def _conformal_stage(state: _LumenRun, mesh: _Meshed) -> dict:
    """The conformal set (U', W) on the textured surface (:mod:`~ColonTextureLib.stages.conformal`) and
    the report's section on it; a closed loop (or a wall the map cannot be made on) goes without."""
    if state.closed:
        return {"omitted": "a closed loop: the map is for a tube between two ends"}
    with state.timer("conformal"):
        uv = numpy_support.vtk_to_numpy(mesh.surface.GetPointData().GetTCoords()).astype(float)
        try:
            harmonic = state.jobs.harmonic.result() if state.jobs.harmonic is not None else None
            state.jobs.harmonic = None
            mapped = conformal_stage.conformal_map(mesh.points, mesh.triangles, uv[:, 0], uv[:, 1], harmonic=harmonic)
        except ValueError as error:
            return {"omitted": str(error)}
        add_point_array(mesh.surface, conformal_stage.CONFORMAL_ARRAY, np.column_stack([mapped.u, mapped.w]),
                        dtype=np.float32)  # fmt: skip
        add_point_array(mesh.surface, fielddata.CONFORMAL_REPEATS, [mapped.repeats], dtype=float, field=True)
        measured = conformal_stage.conformal_quality(mesh.points, mesh.triangles, mapped)
    return {"repeats": round(mapped.repeats, 4), **measured}


def _centreline_stage(state: _LumenRun) -> _Traced:
    """The centreline stage; where its shortcut cuts changed the lumen, the cut lumen is meshed instead."""
    prepared, jobs = state.prepared, state.jobs
    with state.timer("centreline"):
        traced = _trace_centreline(prepared, state.closed, state.parameters, cut_shortcuts=state.repair_handles)
        if prepared.lumen is not jobs.meshed_lumen:  # (the shortcut cuts' lumen)
            jobs.mesh_the_cut(prepared.lumen)
    return traced


def _correspondence_stages(state: _LumenRun, traced: _Traced) -> _Corresponded:
    """The laplace, correspondence and handles stages (2.4): the surface voxels' centreline points on
    the lumen as the handle repair leaves it (its cut lumen is meshed as soon as it is cut)."""
    parameters, prepared, timer = state.parameters, state.prepared, state.timer
    grid, lumen = prepared.geometry, prepared.lumen
    search = _contacts_possible(state, traced)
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
            domain, grid, laplace, centre_lps, keep_nodes=search
        )

    with timer("handles"):
        handles = _HandleRepair(list(traced.cuts), traced.detached_voxels, state.local)
        if search:
            lumen, correspondence = _cut_contacts(
                prepared, traced, domain, correspondence, centre_lps, handles, parameters,
                on_cut=functools.partial(state.jobs.mesh_the_cut, patch=True),
            )  # fmt: skip
            prepared.lumen = lumen
        del domain
    timer.timings["handles"] = round(timer.timings["handles"] + state.local_seconds, 3)
    return _Corresponded(lumen, correspondence, laplace, handles, int(centre_flat.size))


def _contacts_possible(state: _LumenRun, traced: _Traced) -> bool:
    """Whether the correspondence is searched for contacts: not where the mask's repair counted the
    lumen down to its target genus (one part, its cavities filled: a contact between two stretches
    would be a handle) and no shortcut cut changed it since."""
    if not state.repair_handles:
        return False
    local = state.local
    at_target = local is not None and local.handles_left <= 0 and state.parameters.fill_holes
    return not at_target or bool(traced.cuts)


def _surface_stage(state: _LumenRun, lumen: np.ndarray) -> _Meshed:
    """The surface stage: the background mesh where it is of ``lumen`` (else ``lumen`` meshed here)."""
    jobs = state.jobs
    with state.timer("surface"):
        if lumen is jobs.meshed_lumen:
            mesh = jobs.meshed.result()
        else:
            jobs.meshed.cancel()
            mesh = _mesh_analysed(lumen, jobs.grid, state.parameters)
    jobs.meshed = None
    return mesh


def _repair_stage(state: _LumenRun, mesh: _Meshed, vertex, centreline: centreline_stage.Centreline):
    """The repair stage: the map repaired, attached to the surface with its tangents and field data.

    Returns the map repair's report (None without it) and the texture's V repeats; the map's quality
    is measured beside it (``state.jobs.measured``)."""
    parameters, jobs = state.parameters, state.jobs
    points, triangles, u, v = mesh.points, mesh.triangles, vertex.u, vertex.v
    with state.timer("repair"):
        # the mesh's mean radius needs no map: measured on the core the repair (one thread) leaves idle
        jobs.radius = Background(_mean_radius, points, centreline, threaded=True, low=False)
        map_repair = None
        if parameters.map_repair:
            u, v, map_repair = repair_stage.repair_map(
                points, triangles, u, v, centreline, jump_limit=parameters.repair_jump_limit, graph=mesh.graph
            )
        # the map's quality measured beside its tangent frames (both only read the map)
        edges = None if mesh.graph is None else mesh.graph.edges
        jobs.measured = Background(_quality, points, triangles, u, v, centreline, edges, threaded=True, low=False)
        tcoords_stage.attach_tcoords(mesh.surface, u, v)
        tcoords_stage.attach_tangents(mesh.surface)
        v_repeats = _attach_field_data(mesh.surface, centreline, jobs.radius.result())
    return map_repair, v_repeats


def _quality_stage(
    state: _LumenRun, mesh: _Meshed, vertex, corresponded: _Corresponded, map_repair, centreline
) -> tuple[dict, dict, dict]:
    """The quality stage: the report's quality, topology and repairs sections."""
    jobs = state.jobs
    with state.timer("quality"):
        quality = jobs.measured.result()
        quality["filled_by_nearest"] = vertex.filled_by_nearest
        quality["unresolved_surface_voxels"] = corresponded.correspondence.unresolved
        after = mesh.topology
        before, found = after, None if jobs.uncut_topology is None else jobs.uncut_topology.result()
        # the surface the mask had before the cuts (its marching-cubes mesh: same topology)
        if corresponded.handles.cuts or (state.local is not None and state.local.repairs):
            before = _marching_cubes_topology(jobs.uncut) if found is None else found
        topology = {**after, "before_repair": before, "target_genus": 1.0 if state.closed else 0.0}
        repairs = {
            "handles": _handle_report(corresponded.handles, centreline, state.repair_handles),
            "map": map_repair if map_repair is not None else {"applied": False},
        }
    return quality, topology, repairs


def _mesh(
    lumen: np.ndarray, grid: ImageGeometry, parameters: Parameters, abort: threading.Event | None = None
) -> tuple[vtk.vtkPolyData, dict]:
    """The lumen's surface and how it was made (the report's ``surface`` section)."""
    factor = parameters.surface_grid or (2 if np.count_nonzero(lumen) > AUTO_COARSE_SURFACE_VOXELS else 1)
    details: dict = {}
    surface = surface_stage.mesh_lumen(
        lumen, grid, **_mesh_options(parameters), grid_factor=factor, abort=abort, details=details
    )
    return surface, {"grid_factor_requested": factor, **details, "patch": None}


def _mesh_options(parameters: Parameters) -> dict:
    """The request's settings of :func:`~ColonTextureLib.stages.surface.mesh_lumen`."""
    return {
        "smoothing_iterations": parameters.smoothing_iterations,
        "smoothing_passband": parameters.smoothing_passband,
        "decimation_target_reduction": parameters.decimation,
        "decimation_regularization": parameters.decimation_regularization,
        "relaxation_iterations": parameters.relaxation_iterations,
    }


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
    """:func:`_mesh`, then the mesh's graph for the map repair and its topology (made in the background
    with the mesh, they are ready long before the repair, which would otherwise wait on the graph)."""
    surface, meshing = _mesh(lumen, grid, parameters, abort)
    if abort is not None and abort.is_set():  # (a cut made this mesh useless: no graph for it)
        msg = "meshing was cancelled"
        raise CancelledError(msg)
    points, triangles = polydata_points(surface), polydata_triangles(surface)
    graph = repair_stage.mesh_graph(points, triangles) if parameters.map_repair else None
    topology = quality_stage.surface_topology(triangles, surface.GetNumberOfPoints())
    return _Meshed(surface, meshing, points, triangles, graph, topology)


def _mesh_patched(
    uncut: Background, before: np.ndarray, after: np.ndarray, grid: ImageGeometry, parameters: Parameters,
    abort: threading.Event,
) -> _Meshed:  # fmt: skip
    """The surface of ``after`` from ``uncut``'s mesh of ``before``, meshed again round the cuts only
    (:func:`~ColonTextureLib.stages.remesh.patch_surface`), else ``after`` meshed whole; the report's
    ``surface.patch`` says which."""
    meshed = uncut.result()
    if abort.is_set():
        msg = "meshing was cancelled"
        raise CancelledError(msg)
    options = {**_mesh_options(parameters), "grid_factor": meshed.meshing["grid_factor"]}
    try:
        surface, patch = remesh_stage.patch_surface(meshed.surface, before, after, grid, **options)
    except (ValueError, IndexError, RuntimeError) as error:  # (a shortcut failing: the lumen meshed whole)
        surface, patch = None, {"refused": f"{type(error).__name__}: {error}"}
    if surface is None:
        whole = _mesh_analysed(after, grid, parameters, abort)
        whole.meshing["patch"] = patch
        return whole
    meshing = {**meshed.meshing, "defects": patch.pop("defects", meshed.meshing.get("defects")), "patch": patch}
    points, triangles = polydata_points(surface), polydata_triangles(surface)
    graph = repair_stage.mesh_graph(points, triangles) if parameters.map_repair else None
    topology = quality_stage.surface_topology(triangles, surface.GetNumberOfPoints())
    return _Meshed(surface, meshing, points, triangles, graph, topology)


def _mesh_beside(lumen: np.ndarray, grid: ImageGeometry, parameters: Parameters) -> Background:
    """:func:`_mesh_analysed` in the background (VTK work: in a thread only where VTK releases the GIL),
    stopped by :meth:`~ColonTextureLib.concurrency.Background.cancel`."""
    abort = threading.Event()
    return Background(_mesh_analysed, lumen, grid, parameters, abort, abort=abort, threaded=VTK_RELEASES_GIL)


@dataclass
class _HandleRepair:
    cuts: list
    detached_voxels: int
    local: topology_stage.LocalRepair | None = None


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
    cuts, made = [], []
    for found in handles.cuts:
        cut = {k: value for k, value in found.items() if k != "flat"}  # (the voxels go with the repair's record)
        if "s_mm" in cut:
            cut["v"] = [round(s / centreline.length, 4) for s in cut["s_mm"]]
        cuts.append(cut)
        if "voxels" in cut:
            made.append({"kind": cut["kind"], "repair": "cut", "_flat": found.get("flat"),
                         **{k: cut[k] for k in ("voxels", "position_lps", "s_mm", "v") if k in cut}})  # fmt: skip
    local = [] if handles.local is None else [_local_record(r, centreline) for r in handles.local.repairs]
    repairs = sorted(local + made, key=lambda r: min(r.get("v") or [0.0]))
    return {
        "applied": applied,
        "repairs": repairs,
        "counts": {kind: sum(r["kind"] == kind for r in repairs) for kind in HANDLE_KINDS},
        "cuts": cuts,
        "removed_voxels": int(sum(r["voxels"] for r in repairs if r["repair"] == "cut")),
        "added_voxels": int(sum(r["voxels"] for r in repairs if r["repair"] == "fill")),
        "refused": int(sum(c.get("refused", 0) for c in cuts)),
        "detached_voxels": handles.detached_voxels,
    }


HANDLE_KINDS = ("strand", "pinhole", "contact", "shortcut")
ADJACENT_RADII = (
    5.0  # a cut whose two sides lie within this many lumen radii along the centreline joins adjacent stretches
)


def _local_record(repair: dict, centreline: centreline_stage.Centreline) -> dict:
    """A handle the mask's repair made, classified by where its sides lie along the centreline: a fill
    is a strand (or fold bridge); a cut whose sides lie close along it a pinhole (between adjacent
    stretches, or through a fold), else a contact between distant stretches."""
    position = np.asarray(repair["position_lps"], dtype=float)
    if repair["repair"] == "fill":
        s = centreline.locate(position[None, :])
        kind, s_mm = "strand", [round(float(s[0]), 2)]
    else:
        s_mm = topology_stage.two_sides(centreline.locate(np.asarray(repair["sides_lps"], dtype=float)))
        radius = float(np.min(np.linalg.norm(centreline.points - position, axis=1)))
        apart = abs(s_mm[1] - s_mm[0]) if np.isfinite(s_mm).all() else 0.0
        if centreline.closed:
            apart = min(apart, centreline.length - apart)
        kind = "contact" if apart > ADJACENT_RADII * max(radius, 1.0) else "pinhole"
    return {
        "kind": kind,
        "repair": repair["repair"],
        "voxels": repair["voxels"],
        "position_lps": repair["position_lps"],
        "s_mm": s_mm,
        "v": [round(s / centreline.length, 4) for s in s_mm],
        "_flat": repair["flat"],  # (on the lumen's grid: _input_voxels puts them on the input's)
    }


def _input_voxels(repairs: dict, lumen_grid: ImageGeometry, input_grid: ImageGeometry) -> dict:
    """The repairs with each mask repair's voxels as flat indices of the input grid (``input_voxels``,
    C order over ``[z, y, x]``), which the bake replays on the input mask (``runfolder.replay_repairs``)."""
    handles = dict(repairs["handles"])
    listed = []
    for repair in handles.get("repairs", []):
        repair = dict(repair)
        flat = repair.pop("_flat", None)
        if flat is not None:
            zyx = np.stack(np.unravel_index(np.asarray(flat), lumen_grid.shape), axis=1)
            index = np.rint(input_grid.lps_to_zyx(lumen_grid.zyx_to_lps(zyx))).astype(np.int64)
            repair["input_voxels"] = np.ravel_multi_index(tuple(index.T), input_grid.shape).tolist()
        listed.append(repair)
    handles["repairs"] = listed
    return {**repairs, "handles": handles}


def _with_total(peak_rss_mb: dict) -> dict:
    """The stages' sampled peaks and ``total``, the operating system's peak for the process tree
    (never below a stage's: the sampler reads the same resident memory)."""
    total = peak_resident_mb()
    if total is None:
        return dict(peak_rss_mb)
    return {**peak_rss_mb, "total": max([total, *peak_rss_mb.values()])}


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
        conformal=textured.conformal,
        topology=textured.topology,
        repairs=_input_voxels(textured.repairs, textured.prepared.geometry, case.geometry),
        timings_s=dict(timings),
        peak_rss_mb=_with_total(peak_rss_mb),
        segmentation=segmentation,
        warnings=[
            *textured.prepared.warnings,
            *_centreline_warnings(textured, request.closed),
            *_quality_warnings(textured.quality, textured.surface.GetNumberOfPolys()),
            *_surface_warnings(textured),
        ],
        request=request.fingerprint(case.source.sha256, case.mode),
    )


# --- centreline (2.3) ----------------------------------------------------------------------------------


MAX_SHORTCUT_ROUNDS = 3  # times the centreline is traced again after cutting a contact it went through


def _trace_centreline(
    prepared: prepare_stage.Prepared, closed: bool, parameters: Parameters, *, cut_shortcuts: bool
) -> _Traced:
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


LOOP_END_FRACTION = 0.15  # a handle cut joining the first and the last this much of the centreline closes a loop


def _centreline_warnings(textured: _Textured, closed: bool) -> list[dict]:
    """Warnings about a centreline that does not follow the whole lumen (endpoints too close, a loop run open)."""
    centreline = textured.centreline
    if closed or textured.extent is None:
        return []
    beyond, diameter = textured.extent
    joins_ends = [
        cut
        for cut in textured.repairs["handles"]["cuts"]
        if len(cut.get("v", [])) == 2 and min(cut["v"]) < LOOP_END_FRACTION and max(cut["v"]) > 1 - LOOP_END_FRACTION
    ]
    if joins_ends and textured.topology["before_repair"].get("genus") == 1:
        return [warning_table.make("loop-run-open")]
    if beyond > warning_table.WARNINGS["surface-beyond-ends"].threshold:
        ends = [np.asarray(textured.prepared.endpoints[name].get("used_lps", np.nan)) for name in ("rectum", "caecum")]
        apart = float(np.linalg.norm(ends[0] - ends[1]))
        return [warning_table.make("surface-beyond-ends", length=centreline.length, percent=100 * beyond, apart=apart)]
    if centreline.length < warning_table.WARNINGS["short-centreline"].threshold * diameter:
        return [warning_table.make("short-centreline", length=centreline.length, diameter=diameter)]
    return []


def _centreline_extent(points: np.ndarray, centreline, lumen: np.ndarray, geometry: ImageGeometry) -> tuple:
    """The share of the surface whose nearest centreline sample is an end one, and the lumen's longest
    geodesic (mm): what :func:`_centreline_warnings` compares the centreline with."""
    nearest = centreline.nearest_sample(points)
    beyond = float(np.mean((nearest == 0) | (nearest == len(centreline.points) - 1)))
    return beyond, centreline_stage.geodesic_diameter_mm(lumen, geometry)


def _quality_warnings(quality: dict, triangles: int) -> list[dict]:
    """A warning when the map folds or tears on more than a small share of the mesh (the repairs leave
    far less on a colon they can handle: more means wrong endpoints or a segmentation to check); a
    milder one when it folds or tears at all (a nearly perfect map, not a perfect one)."""
    edges = 1.5 * max(triangles, 1)  # a closed triangle mesh has 3/2 edges per triangle
    folded, tears = quality.get("folded_triangles", 0), quality.get("tears", 0)
    limit = warning_table.WARNINGS["map-defects"].threshold
    if folded > limit * max(triangles, 1) or tears > limit * edges:
        return [
            warning_table.make(
                "map-defects", folded=folded, folded_percent=100 * folded / max(triangles, 1), tears=tears,
                tears_percent=100 * tears / edges,
            )
        ]  # fmt: skip
    if folded or tears:
        return [warning_table.make("map-defects-left", folded=folded, tears=tears)]
    return []


def _surface_warnings(textured: _Textured) -> list[dict]:
    """Warnings for what the repairs left: handles (genus above the target), refused cuts, mesh defects."""
    warnings = []
    topology, handles = textured.topology, textured.repairs["handles"]
    left = topology.get("genus", 0.0) - topology.get("target_genus", 0.0)
    if left > 0:
        warnings.append(
            warning_table.make("handles-left", left=left, genus=topology["genus"], target=topology["target_genus"])
        )
    if handles.get("refused"):
        warnings.append(warning_table.make("cut-refused", refused=handles["refused"]))
    defects = {name: count for name, count in textured.meshing.get("defects", {}).items() if count}
    if defects:
        listed = ", ".join(f"{count} {name.replace('_', ' ')}" for name, count in defects.items())
        warnings.append(warning_table.make("mesh-defects", defects=listed))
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
        (fielddata.CENTRELINE_LENGTH_MM, centreline.length),
        (fielddata.MEAN_RADIUS_MM, mean_radius),
        (fielddata.V_REPEATS, v_repeats),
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
