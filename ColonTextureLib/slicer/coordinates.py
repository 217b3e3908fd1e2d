"""The one place that converts between the library's LPS and a Slicer scene's RAS (x and y negated).

The readers take MRML nodes (volumes, segmentations, markups, models) and give numpy arrays,
:class:`~ColonTextureLib.geometry.ImageGeometry` and polydata in LPS, parent transforms applied;
the writers' helpers (:func:`polydata_to_ras`, :func:`ijk_to_ras_matrix`) give what a node takes
in RAS. The mirror :data:`LPS_TO_RAS` is a rotation (winding is kept) and its own inverse.
"""

from __future__ import annotations

import numpy as np
import vtk
from vtk.util import numpy_support

from ..arrays import looks_binary
from ..errors import InputError
from ..geometry import ImageGeometry

__all__ = [
    "LPS_TO_RAS",
    "colon_segment_id",
    "ijk_to_ras_matrix",
    "input_to_image",
    "markups_points_lps",
    "model_to_lps",
    "numpy_matrix",
    "polydata_to_lps",
    "polydata_to_ras",
    "segmentation_to_mask",
    "volume_to_image",
    "vtk_matrix",
]

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0])  # its own inverse
_LPS_TO_RAS_4 = np.diag([-1.0, -1.0, 1.0, 1.0])  # the same mirror on homogeneous coordinates
_VECTOR_ARRAYS = ("Normals", "Tangents", "Bitangents", "Heading", "Up")


def numpy_matrix(matrix: vtk.vtkMatrix4x4) -> np.ndarray:
    """A ``vtkMatrix4x4`` as a 4 x 4 array."""
    return np.array([[matrix.GetElement(i, j) for j in range(4)] for i in range(4)])


def vtk_matrix(array: np.ndarray) -> vtk.vtkMatrix4x4:
    """A 4 x 4 array as a ``vtkMatrix4x4``."""
    matrix = vtk.vtkMatrix4x4()
    for i in range(4):
        for j in range(4):
            matrix.SetElement(i, j, array[i, j])
    return matrix


def ijk_to_ras_matrix(geometry: ImageGeometry) -> vtk.vtkMatrix4x4:
    """The IJK-to-RAS matrix a volume node takes for an image on the LPS grid ``geometry``."""
    return vtk_matrix(_LPS_TO_RAS_4 @ geometry.affine())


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
    return numpy_matrix(matrix)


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
    ijk_to_lps = _LPS_TO_RAS_4 @ ijk_to_ras
    spacing = np.linalg.norm(ijk_to_lps[:3, :3], axis=0)
    direction = ijk_to_lps[:3, :3] / spacing[None, :]
    geometry = ImageGeometry((nz, ny, nx), tuple(spacing), tuple(ijk_to_lps[:3, 3]), tuple(direction.reshape(-1)))
    return array, geometry


def volume_to_image(volume_node) -> tuple[np.ndarray, ImageGeometry]:
    """Voxels ``[z, y, x]`` and LPS geometry of a scalar (or label map) volume node, parent transforms applied."""
    matrix = vtk.vtkMatrix4x4()
    volume_node.GetIJKToRASMatrix(matrix)
    ijk_to_ras = _world_from_node(volume_node) @ numpy_matrix(matrix)
    return _image_from_vtk(volume_node.GetImageData(), ijk_to_ras, volume_node.GetName())


def colon_segment_id(segmentation_node, segment_id: str | None = None) -> str:
    """The segment to texture: ``segment_id`` if given, else the one named like "colon", else the only one.

    Parameters
    ----------
    segmentation_node
        A ``vtkMRMLSegmentationNode``.
    segment_id
        A segment ID chosen by the user (``None`` or empty: choose automatically).

    Returns
    -------
    str
        The segment ID.

    Raises
    ------
    InputError
        No segments, an unknown ID, or several segments none (or more than one) of which is named like
        "colon"; the message lists the segments.
    """
    segmentation = segmentation_node.GetSegmentation()
    ids = [segmentation.GetNthSegmentID(i) for i in range(segmentation.GetNumberOfSegments())]
    names = {i: segmentation.GetSegment(i).GetName() for i in ids}
    listed = ", ".join(f"'{names[i]}'" for i in ids)
    if not ids:
        msg = f"segmentation '{segmentation_node.GetName()}' has no segments"
        raise InputError(msg)
    if segment_id:
        if segment_id not in names:
            msg = f"segmentation '{segmentation_node.GetName()}' has no segment '{segment_id}' (it has {listed})"
            raise InputError(msg)
        return segment_id
    colon = [i for i in ids if "colon" in (names[i] or "").lower()]
    if len(colon) == 1:
        return colon[0]
    if len(ids) == 1:
        return ids[0]
    msg = (
        f"segmentation '{segmentation_node.GetName()}' has {len(ids)} segments ({listed}) and "
        f"{'several' if colon else 'none'} named like 'colon': choose the colon segment"
    )
    raise InputError(msg)


def segmentation_to_mask(segmentation_node, segment_id: str | None = None) -> tuple[np.ndarray, ImageGeometry]:
    """Binary mask of one segment in LPS, from its binary labelmap.

    Parameters
    ----------
    segmentation_node
        A ``vtkMRMLSegmentationNode``.
    segment_id
        The segment (default: :func:`colon_segment_id`'s choice).

    Returns
    -------
    tuple
        ``(mask [z, y, x] uint8, ImageGeometry)``.
    """
    import slicer  # Slicer's own package (an absolute import), not this subpackage

    segment_id = colon_segment_id(segmentation_node, segment_id)
    segmentation = segmentation_node.GetSegmentation()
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
    ijk_to_ras = numpy_matrix(matrix)
    ijk_to_ras[:3, 3] += ijk_to_ras[:3, :3] @ np.array(extent[::2], dtype=float)  # extent may not start at 0
    array, geometry = _image_from_vtk(image, ijk_to_ras, segmentation_node.GetName())
    return (array != 0).astype(np.uint8), geometry


def input_to_image(node, segment_id: str | None = None) -> tuple[np.ndarray, ImageGeometry, str]:
    """The module's input: ``(array, geometry, mode)`` with mode ``"ct"`` (scalar volume) or ``"mask"``.

    ``segment_id`` picks the segment of a segmentation node (see :func:`colon_segment_id`).
    """
    if node is None:
        msg = "select an input CT volume or a colon segmentation"
        raise InputError(msg)
    if node.IsA("vtkMRMLSegmentationNode"):
        array, geometry = segmentation_to_mask(node, segment_id)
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


def _mirrored(polydata: vtk.vtkPolyData) -> vtk.vtkPolyData:
    """A copy with points and vector arrays mirrored by :data:`LPS_TO_RAS` (a rotation: winding is kept)."""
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


def polydata_to_ras(polydata_lps: vtk.vtkPolyData) -> vtk.vtkPolyData:
    """A copy of an LPS polydata in RAS, its points and vector arrays (``Normals``, ``Tangents``, ...) mirrored."""
    return _mirrored(polydata_lps)


def polydata_to_lps(polydata_ras: vtk.vtkPolyData) -> vtk.vtkPolyData:
    """A copy of a scene's RAS polydata in LPS (the same mirror as :func:`polydata_to_ras`: it is its own inverse)."""
    return _mirrored(polydata_ras)


def model_to_lps(model_node) -> vtk.vtkPolyData:
    """The model's polydata back in LPS (as ``colontexture run`` writes it), for export."""
    if model_node is None or model_node.GetPolyData() is None:
        msg = "select a textured colon model"
        raise InputError(msg)
    polydata = polydata_to_lps(model_node.GetPolyData())
    data = polydata.GetPointData()
    if data.GetArray("TextureCoordinates") is None:
        msg = f"'{model_node.GetName()}' has no TextureCoordinates; run ColonTexture on it first"
        raise InputError(msg)
    data.SetActiveTCoords("TextureCoordinates")
    return polydata
