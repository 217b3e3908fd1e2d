"""The only place that converts between the library (LPS) and a Slicer scene (RAS). No Qt imports.

Functions take MRML nodes from a ``vtkMRMLScene`` (Slicer's, or one built from the ``slicer-core``
wheel) and return numpy arrays and :class:`~ColonTextureLib.geometry.ImageGeometry` in LPS, or
add result nodes in RAS. :func:`texture_colon` is what the module's Logic runs.

Slicer does not save a model display node's texture connection in scenes; the texture volume
is referenced from the model (:data:`TEXTURE_REFERENCE`) and :func:`reattach_textures` reconnects
it after a scene is loaded.
"""

from __future__ import annotations

import numpy as np
import vtk
from vtk.util import numpy_support

from .arrays import looks_binary, polydata_points
from .errors import InputError
from .geometry import ImageGeometry
from .parameters import Parameters
from .request import CaseRequest
from .stages.segmentation import SegmentationParameters

__all__ = [
    "LPS_TO_RAS",
    "TEXTURE_REFERENCE",
    "add_centreline_curve",
    "add_model",
    "add_texture_volume",
    "attach_texture",
    "input_to_image",
    "markups_points_lps",
    "model_to_lps",
    "reattach_textures",
    "texture_colon",
    "volume_to_image",
]

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0])  # its own inverse
TEXTURE_REFERENCE = "colonTextureTexture"
_VECTOR_ARRAYS = ("Normals", "Tangents", "Bitangents", "Heading", "Up")


def _matrix(vtk_matrix: vtk.vtkMatrix4x4) -> np.ndarray:
    return np.array([[vtk_matrix.GetElement(i, j) for j in range(4)] for i in range(4)])


def _world_from_node(node) -> np.ndarray:
    """4 x 4 RAS-to-world matrix of a node's parent transforms (identity without any)."""
    parent = node.GetParentTransformNode()
    if parent is None:
        return np.eye(4)
    if not parent.IsTransformToWorldLinear():
        msg = f"'{node.GetName()}' is under a non-linear transform; harden it first"
        raise InputError(msg)
    matrix = vtk.vtkMatrix4x4()
    parent.GetMatrixTransformToWorld(matrix)
    return _matrix(matrix)


def _image_from_vtk(
    image_data: vtk.vtkImageData, ijk_to_ras: np.ndarray, name: str
) -> tuple[np.ndarray, ImageGeometry]:
    if image_data is None or image_data.GetPointData().GetScalars() is None:
        msg = f"'{name}' has no image data"
        raise InputError(msg)
    nx, ny, nz = image_data.GetDimensions()
    if image_data.GetNumberOfScalarComponents() != 1:
        msg = f"'{name}' has {image_data.GetNumberOfScalarComponents()} components; a scalar volume is needed"
        raise InputError(msg)
    array = numpy_support.vtk_to_numpy(image_data.GetPointData().GetScalars()).reshape(nz, ny, nx).copy()
    ijk_to_lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ ijk_to_ras
    spacing = np.linalg.norm(ijk_to_lps[:3, :3], axis=0)
    direction = ijk_to_lps[:3, :3] / spacing[None, :]
    geometry = ImageGeometry((nz, ny, nx), tuple(spacing), tuple(ijk_to_lps[:3, 3]), tuple(direction.reshape(-1)))
    return array, geometry


def volume_to_image(volume_node) -> tuple[np.ndarray, ImageGeometry]:
    """Voxels ``[z, y, x]`` and LPS geometry of a scalar (or label map) volume node, parent transforms applied."""
    matrix = vtk.vtkMatrix4x4()
    volume_node.GetIJKToRASMatrix(matrix)
    ijk_to_ras = _world_from_node(volume_node) @ _matrix(matrix)
    return _image_from_vtk(volume_node.GetImageData(), ijk_to_ras, volume_node.GetName())


def segmentation_to_mask(segmentation_node, segment_id: str | None = None) -> tuple[np.ndarray, ImageGeometry]:
    """Binary mask of one segment (default: the first) in LPS, from its binary labelmap."""
    import slicer

    segmentation = segmentation_node.GetSegmentation()
    if segmentation.GetNumberOfSegments() == 0:
        msg = f"segmentation '{segmentation_node.GetName()}' has no segments"
        raise InputError(msg)
    segment_id = segment_id or segmentation.GetNthSegmentID(0)
    if not segmentation.ContainsRepresentation("Binary labelmap"):
        segmentation_node.CreateBinaryLabelmapRepresentation()
    labelmap = slicer.vtkOrientedImageData()
    slicer.vtkSlicerSegmentationsModuleLogic.GetSegmentBinaryLabelmapRepresentation(
        segmentation_node, segment_id, labelmap, True
    )
    matrix = vtk.vtkMatrix4x4()
    labelmap.GetImageToWorldMatrix(matrix)
    extent = labelmap.GetExtent()
    image = vtk.vtkImageData()
    image.DeepCopy(labelmap)
    image.SetOrigin(0, 0, 0)
    image.SetSpacing(1, 1, 1)
    ijk_to_ras = _matrix(matrix)
    ijk_to_ras[:3, 3] += ijk_to_ras[:3, :3] @ np.array(extent[::2], dtype=float)  # extent may not start at 0
    array, geometry = _image_from_vtk(image, ijk_to_ras, segmentation_node.GetName())
    return (array != 0).astype(np.uint8), geometry


def input_to_image(node) -> tuple[np.ndarray, ImageGeometry, str]:
    """The module's input: ``(array, geometry, mode)`` with mode ``"ct"`` (scalar volume) or ``"mask"``."""
    if node is None:
        msg = "select an input CT volume or a colon segmentation"
        raise InputError(msg)
    if node.IsA("vtkMRMLSegmentationNode"):
        array, geometry = segmentation_to_mask(node)
        return array, geometry, "mask"
    array, geometry = volume_to_image(node)
    is_label = node.IsA("vtkMRMLLabelMapVolumeNode") or looks_binary(array)
    return array, geometry, ("mask" if is_label else "ct")


def markups_points_lps(markups_node) -> list[np.ndarray]:
    """World positions of a markups node's control points, in LPS."""
    if markups_node is None:
        return []
    points = []
    for i in range(markups_node.GetNumberOfControlPoints()):
        ras = [0.0, 0.0, 0.0]
        markups_node.GetNthControlPointPositionWorld(i, ras)
        points.append(LPS_TO_RAS @ np.asarray(ras))
    return points


def _to_ras(polydata: vtk.vtkPolyData) -> vtk.vtkPolyData:
    """A copy with points and vector arrays mirrored from LPS to RAS (a rotation: winding is kept)."""
    copy = vtk.vtkPolyData()
    copy.DeepCopy(polydata)
    points = numpy_support.vtk_to_numpy(copy.GetPoints().GetData())
    copy.GetPoints().SetData(numpy_support.numpy_to_vtk(points @ LPS_TO_RAS.T, deep=True))
    data = copy.GetPointData()
    for name in _VECTOR_ARRAYS:
        array = data.GetArray(name)
        if array is not None and array.GetNumberOfComponents() == 3:
            values = numpy_support.vtk_to_numpy(array) @ LPS_TO_RAS.T
            array.DeepCopy(numpy_support.numpy_to_vtk(np.ascontiguousarray(values), deep=True))
            array.SetName(name)
    return copy


def add_model(scene, polydata_lps: vtk.vtkPolyData, name: str, model_node=None):
    """A model node (RAS) for an LPS polydata, with display and storage nodes (storage writes LPS)."""
    if model_node is None:
        model_node = scene.AddNewNodeByClass("vtkMRMLModelNode", name)
    model_node.SetAndObservePolyData(_to_ras(polydata_lps))
    if model_node.GetDisplayNode() is None:
        model_node.CreateDefaultDisplayNodes()
    if model_node.GetStorageNode() is None:
        storage = scene.AddNewNodeByClass("vtkMRMLModelStorageNode")
        model_node.SetAndObserveStorageNodeID(storage.GetID())
    model_node.GetStorageNode().SetCoordinateSystem(model_node.GetStorageNode().CoordinateSystemLPS)
    display = model_node.GetDisplayNode()
    display.SetScalarVisibility(False)
    display.SetBackfaceCulling(False)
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


def add_texture_volume(scene, rgb: np.ndarray, name: str):
    """An RGB vector volume node holding a texture image (``(H, W, 3)`` uint8, row 0 at the top)."""
    image = vtk.vtkImageData()
    image.SetDimensions(rgb.shape[1], rgb.shape[0], 1)
    scalars = numpy_support.numpy_to_vtk(np.ascontiguousarray(rgb[::-1]).reshape(-1, rgb.shape[2]), deep=True)
    image.GetPointData().SetScalars(scalars)
    volume = scene.AddNewNodeByClass("vtkMRMLVectorVolumeNode", name)
    volume.SetAndObserveImageData(image)
    return volume


def attach_texture(model_node, texture_volume) -> None:
    """Show ``texture_volume`` on the model and reference it from the model (saved with the scene)."""
    model_node.GetDisplayNode().SetTextureImageDataConnection(texture_volume.GetImageDataConnection())
    model_node.SetNodeReferenceID(TEXTURE_REFERENCE, texture_volume.GetID())


def reattach_textures(scene) -> int:
    """Reconnect referenced textures after a scene load (Slicer does not save the connection)."""
    count = 0
    for i in range(scene.GetNumberOfNodesByClass("vtkMRMLModelNode")):
        model = scene.GetNthNodeByClass(i, "vtkMRMLModelNode")
        texture = model.GetNodeReference(TEXTURE_REFERENCE)
        if texture is not None and model.GetDisplayNode() is not None:
            model.GetDisplayNode().SetTextureImageDataConnection(texture.GetImageDataConnection())
            count += 1
    return count


def texture_colon(
    scene,
    input_node,
    points_node=None,
    *,
    position: str = "supine",
    parameters=None,
    segmentation_parameters=None,
    model_node=None,
    curve_node=None,
    texture: str = "checker",
    progress=None,
    cancel=None,
) -> dict:
    """Run the pipeline on scene nodes and put the results in the scene (what the module's Logic does).

    Parameters
    ----------
    scene
        The ``vtkMRMLScene``.
    input_node
        A CT (scalar volume), a label map volume or a segmentation node.
    points_node
        Markups: control point 1 is the rectum, 2 the caecum, further points are seeds (CT only).
    position
        Patient position for CT input.
    parameters, segmentation_parameters
        Pipeline parameters (defaults if omitted).
    model_node, curve_node
        Existing output nodes to fill (new ones are made otherwise).
    texture
        Texture shown on the model display node: ``checker``, ``mucosa`` or ``strips`` (strip 1).
    progress
        ``progress(stage, fraction)``.
    cancel
        ``cancel()`` returning True stops the run (:class:`~ColonTextureLib.errors.CancelledError`) before
        anything is added to the scene.

    Returns
    -------
    dict
        ``model``, ``curve``, ``texture`` nodes, the pipeline ``result`` and its ``report``.
    """
    from .outputs.render import resources_dir
    from .outputs.textures import read_png
    from .pipeline import run

    array, geometry, mode = input_to_image(input_node)
    points = markups_points_lps(points_node)
    name = input_node.GetName()
    result = run(
        CaseRequest(
            array,
            geometry,
            mode=mode,
            rectum=points[0] if len(points) > 0 else None,
            caecum=points[1] if len(points) > 1 else None,
            seeds=points[2:] if mode == "ct" else (),
            position=position,
            parameters=parameters or Parameters(),
            segmentation_parameters=segmentation_parameters or SegmentationParameters(),
            node=name,
            progress=progress,
            cancel=cancel,
        )
    )
    model = add_model(scene, result.surface, f"{name} colon", model_node)
    curve = add_centreline_curve(scene, result.centreline_polydata, f"{name} centreline", curve_node=curve_node)
    image = read_png(resources_dir() / "Textures" / (f"{texture}.png" if texture != "strips" else "strips_strip1.png"))
    texture_volume = model.GetNodeReference(TEXTURE_REFERENCE) or add_texture_volume(
        scene, image, f"{name} colon texture"
    )
    attach_texture(model, texture_volume)
    return {"model": model, "curve": curve, "texture": texture_volume, "result": result, "report": result.report}


def model_to_lps(model_node) -> vtk.vtkPolyData:
    """The model's polydata back in LPS (as ``colontexture run`` writes it), for export."""
    if model_node is None or model_node.GetPolyData() is None:
        msg = "select a textured colon model"
        raise InputError(msg)
    polydata = _to_ras(model_node.GetPolyData())  # the mirror is its own inverse
    data = polydata.GetPointData()
    if data.GetArray("TextureCoordinates") is None:
        msg = f"'{model_node.GetName()}' has no TextureCoordinates; run ColonTexture on it first"
        raise InputError(msg)
    data.SetActiveTCoords("TextureCoordinates")
    return polydata
