"""Paper section 2.2: surface mesh of the binary lumen.

Marching cubes (VTK's flying edges) on the mask, windowed-sinc smoothing, quadric decimation
(regularised, so that flat terraces do not turn into needles), a light relaxation, and normals
that point into the lumen (the simulator's camera is inside the colon).

A large lumen can be contoured on a grid twice as coarse instead (``grid_factor=2``): the mask's
2 x 2 x 2 blocks averaged, contoured at one half. That contour has about a quarter of the full
grid's triangles, the count the default decimation (0.75) keeps, so the decimation, most of the
stage's time, has little or nothing left to remove. It is taken only where it has the full grid
contour's number of parts and genus. Where it has not, the usual cause is a wall a voxel or two
thick between two stretches (a block holding lumen on both sides of it is more than half full, so
the coarse grid joins them): the blocks that hold a thin part of the wall are then held outside and
the coarse contour tried again; only where that fails too is the full grid's contour decimated.
"""

from __future__ import annotations

import threading

import numpy as np
import vtk
from vtk.util import numpy_support

from ..arrays import polydata_points, polydata_triangles, unique_rows
from ..compat import VTK_DECIMATION_REGULARIZES
from ..errors import CancelledError
from ..geometry import ImageGeometry, block_counts
from .quality import surface_topology
from .topology import thin_background

__all__ = ["coarse_marching_cubes", "marching_cubes", "mesh_lumen", "numpy_to_vtk_image"]


def numpy_to_vtk_image(array: np.ndarray) -> vtk.vtkImageData:
    """Wrap a ``[z, y, x]`` array as ``vtkImageData`` in index space (unit spacing, zero origin)."""
    image = vtk.vtkImageData()
    image.SetDimensions(array.shape[2], array.shape[1], array.shape[0])
    scalars = numpy_support.numpy_to_vtk(np.ascontiguousarray(array).ravel(), deep=True)
    image.GetPointData().SetScalars(scalars)
    return image


def _transform_points(polydata: vtk.vtkPolyData, geometry: ImageGeometry, shift_zyx) -> None:
    """Map index-space points (x, y, z order, shifted) to LPS mm in place."""
    ijk = polydata_points(polydata)
    zyx = ijk[:, ::-1] + np.asarray(shift_zyx, dtype=float)[None, :]
    lps = geometry.zyx_to_lps(zyx)
    polydata.GetPoints().SetData(numpy_support.numpy_to_vtk(lps, deep=True))


def marching_cubes(mask: np.ndarray) -> vtk.vtkPolyData:
    """The mask's iso-surface at 0.5 (flying edges) in index space, the grid padded so it closes at the border."""
    return _flying_edges(np.pad((np.asarray(mask) != 0).astype(np.uint8), 1), 0.5)


def _flying_edges(volume: np.ndarray, value: float) -> vtk.vtkPolyData:
    """The iso-surface of ``volume`` at ``value``, in its index space (x, y, z), triangles only."""
    contour = vtk.vtkFlyingEdges3D()
    contour.SetInputData(numpy_to_vtk_image(volume))
    contour.SetValue(0, value)
    contour.ComputeNormalsOff()
    contour.ComputeGradientsOff()
    contour.ComputeScalarsOff()
    contour.Update()
    surface = vtk.vtkPolyData()
    surface.ShallowCopy(contour.GetOutput())  # (its arrays are counted references: no copy needed)
    return surface


def coarse_marching_cubes(mask: np.ndarray, *, keep_walls: bool = False) -> vtk.vtkPolyData:
    """The iso-surface at one half of the mask's 2 x 2 x 2 block means, in :func:`marching_cubes`' index space.

    Block ``b`` (voxels ``2 b`` and ``2 b + 1`` on each axis; on an odd axis the last block has
    only its first voxel) is centred on fine index ``2 b + 0.5``; the points are given in the
    padded fine grid's index space, as :func:`marching_cubes` gives them. The block mean is the
    fraction of the block inside the lumen, so the contour at one half is the full grid's
    boundary sampled at twice the spacing, without the aliasing of taking every second voxel. A
    block exactly half full counts as inside (:data:`COARSE_CONTOUR_LEVEL`).

    With ``keep_walls``, a block holding background that a closing by a 3 x 3 x 3 cube fills (a
    wall or strand one or two voxels thick) is held outside (:data:`WALL_BLOCK_VALUE`), so the
    coarse contour does not join the stretches on its two sides.

    Examples
    --------
    >>> m = np.zeros((20, 20, 20), np.uint8); m[4:16, 4:16, 4:16] = 1
    >>> coarse_marching_cubes(m).GetNumberOfPolys() < marching_cubes(m).GetNumberOfPolys()
    True
    """
    block = block_counts(mask)  # each 2 x 2 x 2 block's lumen voxels (0-8)
    if keep_walls:
        block = _walls_held_outside(mask, block)
    surface = _flying_edges(np.pad(block, 1), COARSE_CONTOUR_LEVEL)
    del block
    if surface.GetNumberOfPoints():
        # coarse index c (padded by 1) is block c - 1, centred on fine index 2 (c - 1) + 0.5, which is
        # 2 c - 0.5 in the fine grid padded by 1 (marching_cubes' index space)
        points = 2.0 * polydata_points(surface) - 0.5
        surface.GetPoints().SetData(numpy_support.numpy_to_vtk(points, deep=True))
    return surface


# Half of a block's 8 voxels, less a little: a block exactly half full is inside (as in the Laplace
# solve's coarser grids), and no vertex sits exactly on the level (a half-full vertex on it would put
# the crossings of all its edges on one point: zero-area triangles that cleaning merges into
# non-manifold edges). The crossing moves by at most 1/64 of a coarse cell, next to such vertices.
COARSE_CONTOUR_LEVEL = 4.0 - 1.0 / 64.0
# A thin wall's block, held outside: with lumen blocks (8) on both sides the contour crosses a fifth
# of a coarse cell from its centre on each, so the wall's two sides stay about a fine voxel apart,
# as the full grid's contour has them.
WALL_BLOCK_VALUE = 3.0


def _walls_held_outside(mask: np.ndarray, block: np.ndarray) -> np.ndarray:
    """``block`` as ``float32``, its blocks that hold thin background (:func:`thin_background`) at most
    :data:`WALL_BLOCK_VALUE`."""
    walls = thin_background(mask, 1)
    held = block_counts(walls) > 0
    del walls
    values = block.astype(np.float32)
    values[held] = np.minimum(values[held], WALL_BLOCK_VALUE)
    return values


def mesh_lumen(
    mask: np.ndarray,
    geometry: ImageGeometry,
    *,
    smoothing_iterations: int = 20,
    smoothing_passband: float = 0.01,
    decimation_target_reduction: float = 0.75,
    decimation_regularization: float = 0.05,
    relaxation_iterations: int = 10,
    grid_factor: int = 1,
    largest_part: bool = True,
    abort: threading.Event | None = None,
    details: dict | None = None,
) -> vtk.vtkPolyData:
    """Closed triangle surface of a binary lumen in LPS mm, normals pointing into the lumen.

    Parameters
    ----------
    mask
        ``[z, y, x]`` array, nonzero inside the lumen (one component).
    geometry
        Grid of ``mask``.
    smoothing_iterations
        Windowed-sinc smoothing iterations (0 disables smoothing).
    smoothing_passband
        Windowed-sinc pass band (0 < band < 2; smaller smooths more). 0.01 removes the
        voxel staircase while keeping folds of a few millimetres.
    decimation_target_reduction
        Fraction of the full grid's marching-cubes triangles that the decimation removes (0 keeps
        all). On a coarser grid (``grid_factor``) the decimation removes only what is left above
        that count.
    decimation_regularization
        Weight of the decimation's regularisation term, which keeps flat regions (the terraces
        of coarse slices) from collapsing into needle triangles; 0 disables it.
    relaxation_iterations
        Light windowed-sinc iterations after decimation that even out triangle shapes.
    grid_factor
        1: contour the mask's grid; 2: contour its 2 x 2 x 2 block means
        (:func:`coarse_marching_cubes`), where that contour has the full grid contour's number of
        parts and genus and at least 0.9 of the triangles the decimation keeps (a decimation of
        about 0.75 or more); else the full grid's is used. The smoothing pass band is then scaled
        by 4 (edges twice as long: the same low-pass in millimetres), at most to 1.
    largest_part
        Keep only the largest connected surface (cavities of the mask would add inner shells);
        False keeps every part (a box of a larger lumen, :mod:`~ColonTextureLib.stages.remesh`).
    abort
        When set (from another thread), :class:`~ColonTextureLib.errors.CancelledError` is raised
        as the running VTK filter ends (no Python callback runs inside the filters: from a
        background thread each would take the GIL from the voxel stages).
    details
        When given, filled with ``grid_factor`` (the grid contoured), ``walls_held`` (whether the
        coarse contour held thin walls outside), ``contour_triangles`` and ``decimation`` (the
        fraction of the contour's triangles removed).

    Returns
    -------
    vtk.vtkPolyData
        Triangles with point ``Normals`` facing the lumen, no other arrays.

    Examples
    --------
    >>> import numpy as np
    >>> m = np.zeros((20, 20, 20), np.uint8); m[5:15, 5:15, 5:15] = 1
    >>> surface = mesh_lumen(m, ImageGeometry(m.shape), decimation_target_reduction=0.5)
    >>> surface.GetNumberOfPolys() > 0
    True
    """
    _check_mesh_arguments(decimation_target_reduction, smoothing_passband, grid_factor)
    abort = threading.Event() if abort is None else abort

    def check() -> None:
        if abort.is_set():
            msg = "meshing was cancelled"
            raise CancelledError(msg)

    surface, reduction, passband, used_factor, walls_held = _contour(
        mask, decimation_target_reduction, smoothing_passband, grid_factor, check
    )
    if details is not None:
        details.update(grid_factor=used_factor, walls_held=walls_held,
                       contour_triangles=int(surface.GetNumberOfPolys()),
                       decimation=round(float(reduction), 4))  # fmt: skip
    # physical space before smoothing so anisotropic voxels are smoothed isotropically in mm
    _transform_points(surface, geometry, (-1.0, -1.0, -1.0))

    if smoothing_iterations > 0:
        surface = _windowed_sinc(surface, smoothing_iterations, passband)
        check()
    smoothed = surface
    if reduction > 0:
        surface = _decimate(surface, reduction, decimation_regularization)
        check()
    surface = _finish(surface, relaxation_iterations, largest_part)
    check()
    surface, defects, repair = _checked(surface, smoothed, reduction, relaxation_iterations, largest_part, check)
    if details is not None:
        details.update(defects=defects, mesh_repair=repair)
    return surface


def _checked(surface, smoothed, reduction: float, relaxation_iterations: int, largest: bool, check):
    """The finished surface's defects (:func:`mesh_defects`) and, where the quadric decimation pinched
    it (an edge of three triangles, a bowtie vertex), the smoothed contour decimated again by edge
    collapses that keep the topology, kept where it has fewer: ``(surface, defects, repair or None)``."""
    defects = mesh_defects(surface)
    if reduction <= 0 or not any(defects.values()):
        return surface, defects, None
    repaired = _finish(_decimate_keeping_topology(smoothed, reduction), relaxation_iterations, largest)
    check()
    again = mesh_defects(repaired)
    if sum(again.values()) < sum(defects.values()):
        return repaired, again, "topology-preserving decimation"
    return surface, defects, None


def _finish(surface: vtk.vtkPolyData, relaxation_iterations: int, largest: bool = True) -> vtk.vtkPolyData:
    """The relaxation, then the largest part (or every part) with normals into the lumen, no degenerate triangle."""
    if relaxation_iterations > 0:
        surface = _windowed_sinc(surface, relaxation_iterations, RELAXATION_PASSBAND)
    return _without_degenerate(_with_inward_normals(surface, largest))


def mesh_defects(surface: vtk.vtkPolyData) -> dict:
    """What keeps a triangle mesh from being one closed, consistently oriented 2-manifold.

    Returns
    -------
    dict
        ``boundary_edges`` (edges of one triangle), ``non_manifold_edges`` (of three or more),
        ``non_manifold_vertices`` (vertices whose triangles form more than one fan),
        ``degenerate_triangles`` (a repeated vertex, or no area), ``misoriented_edges`` (edges that
        both of their triangles run the same way) and ``extra_components`` (parts beyond the first).

    Examples
    --------
    >>> sphere = vtk.vtkSphereSource(); sphere.Update()
    >>> sorted(set(mesh_defects(sphere.GetOutput()).values()))
    [0]
    """
    from scipy import sparse  # (reason: SciPy's sparse graphs, only for the fans and the parts)
    from scipy.sparse.csgraph import connected_components  # (reason: as above)

    triangles = polydata_triangles(surface)
    points = polydata_points(surface)
    n = max(surface.GetNumberOfPoints(), 1)
    directed = triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = np.minimum(directed[:, 0], directed[:, 1]) * n + np.maximum(directed[:, 0], directed[:, 1])
    order = np.argsort(key, kind="stable")
    ordered = key[order]
    first = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]]) if len(ordered) else np.zeros(0, np.intp)
    counts = np.diff(np.r_[first, len(ordered)])
    del ordered
    pair = counts == 2
    a, b = order[first[pair]], order[first[pair] + 1]
    misoriented = int(np.count_nonzero(directed[a, 0] == directed[b, 0]))
    # corners (triangle, vertex) joined across each two-triangle edge, at both of its vertices: a
    # vertex of one fan has its corners in one part
    face_a, face_b = a // 3, b // 3
    corner_id = np.arange(3 * len(triangles)).reshape(-1, 3)
    rows, cols = [], []
    for end in (0, 1):
        vertex = directed[a, end]
        ca = corner_id[face_a, np.argmax(triangles[face_a] == vertex[:, None], axis=1)]
        cb = corner_id[face_b, np.argmax(triangles[face_b] == vertex[:, None], axis=1)]
        rows.append(ca)
        cols.append(cb)
    graph = sparse.coo_matrix(
        (np.ones(sum(len(r) for r in rows)), (np.concatenate(rows), np.concatenate(cols))),
        shape=(corner_id.size,) * 2,
    )
    _, fan = connected_components(graph, directed=False)
    fans = unique_rows(np.stack([triangles.reshape(-1), fan], axis=1))[:, 0]
    non_manifold_vertices = int(np.count_nonzero(np.bincount(fans, minlength=n) > 1))
    vertex_graph = sparse.coo_matrix((np.ones(len(directed)), (directed[:, 0], directed[:, 1])), shape=(n, n))
    used = np.flatnonzero(np.bincount(triangles.reshape(-1), minlength=n))
    parts = int(np.count_nonzero(np.bincount(connected_components(vertex_graph, directed=False)[1][used])))
    return {
        "boundary_edges": int(np.count_nonzero(counts == 1)),
        "non_manifold_edges": int(np.count_nonzero(counts > 2)),
        "non_manifold_vertices": non_manifold_vertices,
        "degenerate_triangles": int(np.count_nonzero(_degenerate(triangles, points))),
        "misoriented_edges": misoriented,
        "extra_components": max(parts - 1, 0),
    }


def _degenerate(triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Triangles with a repeated vertex or (next to nothing of) no area."""
    repeated = (
        (triangles[:, 0] == triangles[:, 1])
        | (triangles[:, 1] == triangles[:, 2])
        | (triangles[:, 0] == triangles[:, 2])
    )
    if not len(triangles):
        return repeated
    first, second, third = (points[triangles[:, k]] for k in range(3))
    along, across, last = second - first, third - first, third - second
    area2 = np.linalg.norm(np.cross(along, across), axis=1)
    longest2 = np.maximum(np.maximum(_squared(across), _squared(along)), _squared(last))
    return repeated | (area2 <= DEGENERATE_AREA_RATIO * longest2)


def _squared(vectors: np.ndarray) -> np.ndarray:
    """Squared lengths of ``(N, 3)`` vectors, summed x, y, z in that order."""
    return (vectors[:, 0] * vectors[:, 0] + vectors[:, 1] * vectors[:, 1]) + vectors[:, 2] * vectors[:, 2]


DEGENERATE_AREA_RATIO = (
    1e-6  # twice the area over the longest edge squared: below this a triangle is a sliver of nothing
)


def _without_degenerate(surface: vtk.vtkPolyData) -> vtk.vtkPolyData:
    """``surface`` with its degenerate triangles (:func:`_degenerate`) removed where there are any."""
    bad = _degenerate(polydata_triangles(surface), polydata_points(surface))
    if not bad.any():
        return surface
    keep = numpy_support.numpy_to_vtkIdTypeArray(np.flatnonzero(~bad).astype(np.int64), deep=True)
    selection = vtk.vtkSelectionNode()
    selection.SetFieldType(vtk.vtkSelectionNode.CELL)
    selection.SetContentType(vtk.vtkSelectionNode.INDICES)
    selection.SetSelectionList(keep)
    chosen = vtk.vtkSelection()
    chosen.AddNode(selection)
    extract = vtk.vtkExtractSelection()
    extract.SetInputData(0, surface)
    extract.SetInputData(1, chosen)
    geometry = vtk.vtkGeometryFilter()
    geometry.SetInputConnection(extract.GetOutputPort())
    clean = vtk.vtkCleanPolyData()
    clean.SetInputConnection(geometry.GetOutputPort())
    clean.Update()
    result = vtk.vtkPolyData()
    result.ShallowCopy(clean.GetOutput())
    return result


def _decimate_keeping_topology(surface: vtk.vtkPolyData, reduction: float) -> vtk.vtkPolyData:
    """Edge-collapse decimation that never changes the surface's topology (no split, no hole)."""
    triangles = vtk.vtkTriangleFilter()
    triangles.SetInputData(surface)
    decimate = vtk.vtkDecimatePro()
    decimate.SetInputConnection(triangles.GetOutputPort())
    decimate.SetTargetReduction(float(reduction))
    decimate.PreserveTopologyOn()
    decimate.SplittingOff()
    decimate.BoundaryVertexDeletionOff()
    decimate.SetMaximumError(vtk.VTK_DOUBLE_MAX)
    decimate.Update()
    return decimate.GetOutput()


def _check_mesh_arguments(reduction: float, passband: float, grid_factor: int) -> None:
    if not 0.0 <= reduction < 1.0:
        msg = f"decimation_target_reduction must be in [0, 1), got {reduction}"
        raise ValueError(msg)
    if not 0.0 < passband < 2.0:
        msg = f"smoothing_passband must be in (0, 2), got {passband}"
        raise ValueError(msg)
    if grid_factor not in (1, 2):
        msg = f"grid_factor must be 1 or 2, got {grid_factor}"
        raise ValueError(msg)


def _contour(mask: np.ndarray, reduction: float, passband: float, grid_factor: int, check):
    """The lumen's contour on the full grid, or on the coarser one where it serves:
    ``(surface, decimation still to do, smoothing pass band, grid factor used, walls held)``."""
    surface = marching_cubes(mask)
    check()
    if surface.GetNumberOfPoints() == 0:
        msg = "the lumen mask produced an empty surface"
        raise ValueError(msg)
    kept = (1.0 - reduction) * surface.GetNumberOfPolys()  # triangles the decimation keeps
    used_factor, walls_held = 1, False
    if grid_factor > 1:
        coarse, walls_held = _serving_coarse_contour(mask, surface, kept, check)
        if coarse is not None:
            surface, used_factor = coarse, grid_factor
            reduction = 1.0 - kept / surface.GetNumberOfPolys()
            if reduction < MINIMUM_DECIMATION:  # the contour is at the count already
                reduction = 0.0
            # edges grid_factor times as long: the same low-pass in mm takes a band grid_factor^2 as wide
            passband = min(passband * grid_factor**2, MAXIMUM_COARSE_PASSBAND)
        del coarse
    return surface, reduction, passband, used_factor, walls_held


def _serving_coarse_contour(mask: np.ndarray, full: vtk.vtkPolyData, kept: float, check):
    """The coarse contour, or where it does not serve (:func:`_coarse_contour_serves`) the one with
    thin walls held outside, or None where neither does: ``(contour or None, walls held)``."""
    full_topology: dict = {}  # (counted once, for the first attempt that needs it)
    for keep_walls in (False, True):
        coarse = coarse_marching_cubes(mask, keep_walls=keep_walls)
        check()
        if _coarse_contour_serves(coarse, full, kept, full_topology):
            return coarse, keep_walls
        del coarse
    return None, False


MINIMUM_DECIMATION = 0.05  # a coarse contour within 5 % of the count to keep is not decimated (the pass costs seconds)
COARSE_TRIANGLE_SHORTFALL = 0.9  # a coarse contour with fewer than this share of the triangles to keep is not used
MAXIMUM_COARSE_PASSBAND = 1.0  # the scaled smoothing pass band stays a low-pass (the band must be below 2)


def _coarse_contour_serves(coarse: vtk.vtkPolyData, full: vtk.vtkPolyData, kept: float, full_topology: dict) -> bool:
    """Whether the coarse contour can stand for the full grid's: the same number of parts and the same
    Euler characteristic (so the same genus: a coarser grid can join walls a voxel or two apart, a
    handle the repair cut, or lose a part a voxel thin), no non-manifold edge, and at least
    :data:`COARSE_TRIANGLE_SHORTFALL` of the triangles the decimation is to keep (a decimation below
    about 0.75 asks for more triangles than the coarse grid has). ``full_topology`` caches the full
    grid contour's :func:`surface_topology` between attempts (filled here where empty)."""
    if coarse.GetNumberOfPolys() < COARSE_TRIANGLE_SHORTFALL * kept:
        return False
    mine = surface_topology(polydata_triangles(coarse), coarse.GetNumberOfPoints())
    if not full_topology:
        full_topology.update(surface_topology(polydata_triangles(full), full.GetNumberOfPoints()))
    same = all(mine[key] == full_topology[key] for key in ("components", "euler_characteristic"))
    return same and mine["non_manifold_edges"] == 0


RELAXATION_PASSBAND = 0.1  # light: it evens out triangle shapes after decimation, no more


def _windowed_sinc(surface: vtk.vtkPolyData, iterations: int, passband: float) -> vtk.vtkPolyData:
    """Windowed-sinc smoothing (Taubin's non-shrinking low-pass filter), non-manifold points included."""
    smoother = vtk.vtkWindowedSincPolyDataFilter()
    smoother.SetInputData(surface)
    smoother.SetNumberOfIterations(int(iterations))
    smoother.SetPassBand(float(passband))
    smoother.BoundarySmoothingOff()
    smoother.FeatureEdgeSmoothingOff()
    smoother.NonManifoldSmoothingOn()
    smoother.NormalizeCoordinatesOn()
    smoother.Update()
    return smoother.GetOutput()


def _decimate(surface: vtk.vtkPolyData, reduction: float, regularization: float) -> vtk.vtkPolyData:
    """Quadric decimation keeping the volume; regularised against needle triangles where VTK can."""
    triangles = vtk.vtkTriangleFilter()
    triangles.SetInputData(surface)
    decimate = vtk.vtkQuadricDecimation()
    decimate.SetInputConnection(triangles.GetOutputPort())
    decimate.SetTargetReduction(float(reduction))
    decimate.VolumePreservationOn()
    if regularization > 0 and VTK_DECIMATION_REGULARIZES:
        decimate.RegularizeOn()
        decimate.SetRegularization(float(regularization))
    decimate.Update()
    return decimate.GetOutput()


def _with_inward_normals(surface: vtk.vtkPolyData, largest: bool = True) -> vtk.vtkPolyData:
    """The largest connected surface (cavities of the mask would add inner shells), or every part,
    with point normals made consistent and then flipped: the camera sits inside the lumen."""
    clean = vtk.vtkCleanPolyData()
    clean.SetInputData(surface)
    clean.PointMergingOn()
    normals = vtk.vtkPolyDataNormals()
    if largest:
        connectivity = vtk.vtkPolyDataConnectivityFilter()
        connectivity.SetInputConnection(clean.GetOutputPort())
        connectivity.SetExtractionModeToLargestRegion()
        normals.SetInputConnection(connectivity.GetOutputPort())
    else:
        normals.SetInputConnection(clean.GetOutputPort())
    normals.ComputePointNormalsOn()
    normals.ComputeCellNormalsOff()
    normals.SplittingOff()
    normals.ConsistencyOn()
    normals.AutoOrientNormalsOn()
    normals.FlipNormalsOn()
    clean_again = vtk.vtkCleanPolyData()
    clean_again.SetInputConnection(normals.GetOutputPort())
    clean_again.Update()
    result = vtk.vtkPolyData()
    result.ShallowCopy(clean_again.GetOutput())
    return result
