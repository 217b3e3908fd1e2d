"""Result nodes in a Slicer scene: the colon model, the centreline curve, texture volumes, the colon segmentation.

Each function takes LPS data (a polydata, points, an image on an LPS grid) and makes a node in
RAS through :mod:`~ColonTextureLib.slicer.coordinates`, or refills an existing node (a re-run
keeps the user's nodes, their names and where they are shown).
"""

from __future__ import annotations

import numpy as np
import vtk
from vtk.util import numpy_support

from ..arrays import polydata_points
from ..geometry import ImageGeometry
from .coordinates import LPS_TO_RAS, ijk_to_ras_matrix, polydata_to_ras

__all__ = ["add_centreline_curve", "add_colon_segmentation", "add_model", "add_texture_volume"]


def add_model(scene, polydata_lps: vtk.vtkPolyData, name: str, model_node=None):
    """A model node (RAS) for an LPS polydata, with display and storage nodes (storage writes LPS)."""
    if model_node is None:
        model_node = scene.AddNewNodeByClass("vtkMRMLModelNode", name)
    model_node.SetAndObservePolyData(polydata_to_ras(polydata_lps))
    if model_node.GetDisplayNode() is None:
        model_node.CreateDefaultDisplayNodes()
    if model_node.GetStorageNode() is None:
        storage = scene.AddNewNodeByClass("vtkMRMLModelStorageNode")
        model_node.SetAndObserveStorageNodeID(storage.GetID())
    model_node.GetStorageNode().SetCoordinateSystem(model_node.GetStorageNode().CoordinateSystemLPS)
    display = model_node.GetDisplayNode()
    display.SetScalarVisibility(False)
    display.SetBackfaceCulling(False)
    display.SetColor(1.0, 1.0, 1.0)  # the texture's own colours
    return model_node


def add_centreline_curve(
    scene, centreline_lps: vtk.vtkPolyData, name: str, *, control_spacing_mm: float = 10.0, curve_node=None
):
    """A markups curve (RAS) through the centreline, a control point every ``control_spacing_mm``."""
    points = polydata_points(centreline_lps)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    keep = np.unique(
        np.concatenate([np.searchsorted(arc, np.arange(0.0, arc[-1], control_spacing_mm)), [len(points) - 1]])
    )
    if curve_node is None:
        curve_node = scene.AddNewNodeByClass("vtkMRMLMarkupsCurveNode", name)
    curve_node.RemoveAllControlPoints()
    array = vtk.vtkPoints()
    array.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(points[keep] @ LPS_TO_RAS.T), deep=True))
    curve_node.SetControlPointPositionsWorld(array)
    return curve_node


def _rgb_image(rgb: np.ndarray) -> vtk.vtkImageData:
    image = vtk.vtkImageData()
    image.SetDimensions(rgb.shape[1], rgb.shape[0], 1)
    scalars = numpy_support.numpy_to_vtk(np.ascontiguousarray(rgb[::-1]).reshape(-1, rgb.shape[2]), deep=True)
    image.GetPointData().SetScalars(scalars)
    return image


def add_texture_volume(scene, rgb: np.ndarray, name: str, volume_node=None):
    """An RGB vector volume node holding a texture image (``(H, W, 3)`` uint8, row 0 at the top).

    Parameters
    ----------
    scene
        The ``vtkMRMLScene``.
    rgb
        The image.
    name
        Name of a new node.
    volume_node
        An existing vector volume to refill instead (a re-run with another texture).

    Returns
    -------
    vtkMRMLVectorVolumeNode
    """
    volume = volume_node if volume_node is not None else scene.AddNewNodeByClass("vtkMRMLVectorVolumeNode", name)
    volume.SetHideFromEditors(True)  # the model's texture, not an input: out of every node selector
    volume.SetAndObserveImageData(_rgb_image(rgb))
    return volume


def _fill_labelmap(labelmap, mask: np.ndarray, geometry: ImageGeometry) -> None:
    """Put a ``[z, y, x]`` mask on its LPS grid into a label map volume node."""
    image = vtk.vtkImageData()
    image.SetDimensions(mask.shape[2], mask.shape[1], mask.shape[0])
    flat = np.ascontiguousarray(mask != 0, dtype=np.uint8).ravel()
    image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(flat, deep=True))
    labelmap.SetAndObserveImageData(image)
    labelmap.SetIJKToRASMatrix(ijk_to_ras_matrix(geometry))


def add_colon_segmentation(scene, mask: np.ndarray, geometry: ImageGeometry, *, reference=None, segmentation_node=None):
    """The CT's colon mask as a segmentation node (segment "colon") a user can edit and run again from.

    Parameters
    ----------
    scene
        The ``vtkMRMLScene``.
    mask
        ``[z, y, x]`` colon mask.
    geometry
        Its LPS grid.
    reference
        The CT volume node: the segmentation's reference geometry (Segment Editor edits on its grid).
    segmentation_node
        An existing segmentation node to refill (default: a new node "Colon").

    Returns
    -------
    vtkMRMLSegmentationNode
    """
    import slicer  # Slicer's own package (an absolute import), not this subpackage

    labelmap = scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode", "ColonTexture labelmap (temporary)")
    labelmap.SetHideFromEditors(True)
    try:
        _fill_labelmap(labelmap, mask, geometry)
        if segmentation_node is None:
            segmentation_node = scene.AddNewNodeByClass("vtkMRMLSegmentationNode", "Colon")
        segmentation_node.GetSegmentation().RemoveAllSegments()
        if reference is not None:
            segmentation_node.SetReferenceImageGeometryParameterFromVolumeNode(reference)
        if not slicer.vtkSlicerSegmentationsModuleLogic.ImportLabelmapToSegmentationNode(labelmap, segmentation_node):
            msg = "could not turn the colon mask into a segmentation"
            raise RuntimeError(msg)
    finally:
        scene.RemoveNode(labelmap)
    segmentation = segmentation_node.GetSegmentation()
    segment = segmentation.GetSegment(segmentation.GetNthSegmentID(0))
    segment.SetName("colon")
    segment.SetColor(0.85, 0.55, 0.45)
    if segmentation_node.GetDisplayNode() is None:
        segmentation_node.CreateDefaultDisplayNodes()
    return segmentation_node
