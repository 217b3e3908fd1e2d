"""Paper section 2.2: surface mesh of the binary lumen.

Marching cubes (VTK's flying edges) on the mask, windowed-sinc smoothing, quadric decimation
(regularised, so that flat terraces do not turn into needles), a light relaxation, and normals
that point into the lumen (the simulator's camera is inside the colon).
"""

from __future__ import annotations

import threading

import numpy as np
import vtk
from vtk.util import numpy_support

from ..arrays import polydata_points
from ..errors import CancelledError
from ..geometry import ImageGeometry

__all__ = ["marching_cubes", "mesh_lumen", "numpy_to_vtk_image"]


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
    padded = np.pad((np.asarray(mask) != 0).astype(np.uint8), 1)
    contour = vtk.vtkFlyingEdges3D()
    contour.SetInputData(numpy_to_vtk_image(padded))
    contour.SetValue(0, 0.5)
    contour.ComputeNormalsOff()
    contour.ComputeGradientsOff()
    contour.ComputeScalarsOff()
    contour.Update()
    surface = vtk.vtkPolyData()
    surface.DeepCopy(contour.GetOutput())
    return surface


def mesh_lumen(
    mask: np.ndarray,
    geometry: ImageGeometry,
    *,
    smoothing_iterations: int = 20,
    smoothing_passband: float = 0.01,
    decimation_target_reduction: float = 0.75,
    decimation_regularization: float = 0.05,
    relaxation_iterations: int = 10,
    abort: threading.Event | None = None,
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
        Fraction of triangles removed by ``vtkQuadricDecimation`` (0 keeps all).
    decimation_regularization
        Weight of the decimation's regularisation term, which keeps flat regions (the terraces
        of coarse slices) from collapsing into needle triangles; 0 disables it.
    relaxation_iterations
        Light windowed-sinc iterations after decimation that even out triangle shapes.
    abort
        When set (from another thread), :class:`~ColonTextureLib.errors.CancelledError` is raised
        as the running VTK filter ends (no Python callback runs inside the filters: from a
        background thread each would take the GIL from the voxel stages).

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
    if not 0.0 <= decimation_target_reduction < 1.0:
        msg = f"decimation_target_reduction must be in [0, 1), got {decimation_target_reduction}"
        raise ValueError(msg)
    if not 0.0 < smoothing_passband < 2.0:
        msg = f"smoothing_passband must be in (0, 2), got {smoothing_passband}"
        raise ValueError(msg)
    if abort is None:
        abort = threading.Event()

    def check() -> None:
        if abort.is_set():
            msg = "meshing was cancelled"
            raise CancelledError(msg)

    surface = marching_cubes(mask)
    check()
    if surface.GetNumberOfPoints() == 0:
        msg = "the lumen mask produced an empty surface"
        raise ValueError(msg)
    # physical space before smoothing so anisotropic voxels are smoothed isotropically in mm
    _transform_points(surface, geometry, (-1.0, -1.0, -1.0))

    if smoothing_iterations > 0:
        surface = _windowed_sinc(surface, smoothing_iterations, smoothing_passband)
        check()
    if decimation_target_reduction > 0:
        surface = _decimate(surface, decimation_target_reduction, decimation_regularization)
        check()
    if relaxation_iterations > 0:
        surface = _windowed_sinc(surface, relaxation_iterations, RELAXATION_PASSBAND)
        check()
    surface = _largest_with_inward_normals(surface)
    check()
    return surface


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
    if regularization > 0 and hasattr(decimate, "RegularizeOn"):  # VTK >= 9.3 (not Slicer 5.8's 9.2)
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
