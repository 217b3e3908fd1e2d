"""Paper section 2.2: surface mesh of the binary lumen.

Marching cubes (VTK's flying edges) on the mask, windowed-sinc smoothing, quadric decimation
(regularised, so that flat terraces do not turn into needles), a light relaxation, and normals
that point into the lumen (the simulator's camera is inside the colon).

A large lumen can be contoured on a grid twice as coarse instead (``grid_factor=2``): the mask's
2 x 2 x 2 blocks averaged, contoured at one half. That contour has about a quarter of the full
grid's triangles, the count the default decimation (0.75) keeps, so the decimation, most of the
stage's time, has little or nothing left to remove. It is taken only where it has the full grid
contour's number of parts and genus; else the full grid's contour is decimated.
"""

from __future__ import annotations

import threading

import numpy as np
import vtk
from vtk.util import numpy_support

from ..arrays import polydata_points, polydata_triangles
from ..compat import VTK_DECIMATION_REGULARIZES
from ..errors import CancelledError
from ..geometry import ImageGeometry, block_counts
from .quality import surface_topology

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
    surface.DeepCopy(contour.GetOutput())
    return surface


def coarse_marching_cubes(mask: np.ndarray) -> vtk.vtkPolyData:
    """The iso-surface at one half of the mask's 2 x 2 x 2 block means, in :func:`marching_cubes`' index space.

    Block ``b`` (voxels ``2 b`` and ``2 b + 1`` on each axis; on an odd axis the last block has
    only its first voxel) is centred on fine index ``2 b + 0.5``; the points are given in the
    padded fine grid's index space, as :func:`marching_cubes` gives them. The block mean is the
    fraction of the block inside the lumen, so the contour at one half is the full grid's
    boundary sampled at twice the spacing, without the aliasing of taking every second voxel. A
    block exactly half full counts as inside (:data:`COARSE_CONTOUR_LEVEL`).

    Examples
    --------
    >>> m = np.zeros((20, 20, 20), np.uint8); m[4:16, 4:16, 4:16] = 1
    >>> coarse_marching_cubes(m).GetNumberOfPolys() < marching_cubes(m).GetNumberOfPolys()
    True
    """
    block = block_counts(mask)  # each 2 x 2 x 2 block's lumen voxels (0-8)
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
    abort
        When set (from another thread), :class:`~ColonTextureLib.errors.CancelledError` is raised
        as the running VTK filter ends (no Python callback runs inside the filters: from a
        background thread each would take the GIL from the voxel stages).
    details
        When given, filled with ``grid_factor`` (the grid contoured), ``contour_triangles`` and
        ``decimation`` (the fraction of the contour's triangles removed).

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

    surface, reduction, passband, used_factor = _contour(
        mask, decimation_target_reduction, smoothing_passband, grid_factor, check
    )
    if details is not None:
        details.update(grid_factor=used_factor, contour_triangles=int(surface.GetNumberOfPolys()),
                       decimation=round(float(reduction), 4))  # fmt: skip
    # physical space before smoothing so anisotropic voxels are smoothed isotropically in mm
    _transform_points(surface, geometry, (-1.0, -1.0, -1.0))

    if smoothing_iterations > 0:
        surface = _windowed_sinc(surface, smoothing_iterations, passband)
        check()
    if reduction > 0:
        surface = _decimate(surface, reduction, decimation_regularization)
        check()
    if relaxation_iterations > 0:
        surface = _windowed_sinc(surface, relaxation_iterations, RELAXATION_PASSBAND)
        check()
    surface = _largest_with_inward_normals(surface)
    check()
    return surface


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
    ``(surface, decimation still to do, smoothing pass band, grid factor used)``."""
    surface = marching_cubes(mask)
    check()
    if surface.GetNumberOfPoints() == 0:
        msg = "the lumen mask produced an empty surface"
        raise ValueError(msg)
    kept = (1.0 - reduction) * surface.GetNumberOfPolys()  # triangles the decimation keeps
    used_factor = 1
    if grid_factor > 1:
        coarse = coarse_marching_cubes(mask)
        check()
        if _coarse_contour_serves(coarse, surface, kept):
            surface, used_factor = coarse, grid_factor
            reduction = 1.0 - kept / surface.GetNumberOfPolys()
            if reduction < MINIMUM_DECIMATION:  # the contour is at the count already
                reduction = 0.0
            # edges grid_factor times as long: the same low-pass in mm takes a band grid_factor^2 as wide
            passband = min(passband * grid_factor**2, MAXIMUM_COARSE_PASSBAND)
        del coarse
        check()
    return surface, reduction, passband, used_factor


MINIMUM_DECIMATION = 0.05  # a coarse contour within 5 % of the count to keep is not decimated (the pass costs seconds)
COARSE_TRIANGLE_SHORTFALL = 0.9  # a coarse contour with fewer than this share of the triangles to keep is not used
MAXIMUM_COARSE_PASSBAND = 1.0  # the scaled smoothing pass band stays a low-pass (the band must be below 2)


def _coarse_contour_serves(coarse: vtk.vtkPolyData, full: vtk.vtkPolyData, kept: float) -> bool:
    """Whether the coarse contour can stand for the full grid's: the same number of parts and the same
    Euler characteristic (so the same genus: a coarser grid can join walls a voxel or two apart, a
    handle the repair cut, or lose a part a voxel thin), no non-manifold edge, and at least
    :data:`COARSE_TRIANGLE_SHORTFALL` of the triangles the decimation is to keep (a decimation below
    about 0.75 asks for more triangles than the coarse grid has)."""
    if coarse.GetNumberOfPolys() < COARSE_TRIANGLE_SHORTFALL * kept:
        return False
    mine = surface_topology(polydata_triangles(coarse), coarse.GetNumberOfPoints())
    theirs = surface_topology(polydata_triangles(full), full.GetNumberOfPoints())
    same = all(mine[key] == theirs[key] for key in ("components", "euler_characteristic"))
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


def _largest_with_inward_normals(surface: vtk.vtkPolyData) -> vtk.vtkPolyData:
    """The largest connected surface (cavities of the mask would add inner shells), with point normals
    made consistent and then flipped: the camera sits inside the lumen."""
    clean = vtk.vtkCleanPolyData()
    clean.SetInputData(surface)
    clean.PointMergingOn()
    connectivity = vtk.vtkPolyDataConnectivityFilter()
    connectivity.SetInputConnection(clean.GetOutputPort())
    connectivity.SetExtractionModeToLargestRegion()
    normals = vtk.vtkPolyDataNormals()
    normals.SetInputConnection(connectivity.GetOutputPort())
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
    result.DeepCopy(clean_again.GetOutput())
    return result
