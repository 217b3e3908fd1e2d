"""The only place that converts between the library (LPS) and a Slicer scene (RAS). No Qt imports.

Functions take MRML nodes from a ``vtkMRMLScene`` (Slicer's, or one built from the ``slicer-core``
wheel) and return numpy arrays and :class:`~ColonTextureLib.geometry.ImageGeometry` in LPS, or
add result nodes in RAS. :func:`texture_colon` is what the module's Logic runs.

Display: Slicer's model display node shows one texture; the two-texture shading is asked for
by an attribute of the display node (:func:`set_shading`, saved with the scene) and put on
Slicer's own actor, in each 3D view, by a :class:`ShadingKeeper` that looks before every render
(so a new actor after a scene load or in a new view is shaded on its first frame). Slicer does
not save a display node's texture connection either; the texture volume is referenced from the
model (:data:`TEXTURE_REFERENCE`) and reconnected by the keeper or :func:`reattach_textures`. A
baked normal map (paper 2.2) is a 16-bit vector volume referenced from the model
(:data:`NORMAL_MAP_REFERENCE`); the keeper shades with it wherever the model has one.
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
    "CENTRELINE_REFERENCE",
    "LPS_TO_RAS",
    "NORMAL_MAP_REFERENCE",
    "REPORT_ATTRIBUTE",
    "SHADING_ATTRIBUTE",
    "TEXTURE_REFERENCE",
    "UNFOLDED_REFERENCE",
    "Dissection",
    "ShadingKeeper",
    "add_automatic_endpoints",
    "add_centreline_curve",
    "add_colon_segmentation",
    "add_model",
    "add_texture_volume",
    "attach_texture",
    "colon_segment_id",
    "export_run",
    "input_to_image",
    "keep_shading",
    "markups_points_lps",
    "model_to_lps",
    "normal_map_of",
    "reattach_textures",
    "segmentation_to_mask",
    "set_shading",
    "shading_of",
    "texture_colon",
    "volume_to_image",
]

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0])  # its own inverse
TEXTURE_REFERENCE = "colonTextureTexture"
SHADING_ATTRIBUTE = "ColonTexture.Shading"  # on a model display node: "METHOD TEXTURE"
REPORT_ATTRIBUTE = "ColonTexture.Report"  # on the colon model: the run's report.json (saved with the scene)
CENTRELINE_REFERENCE = "colonTextureCentreline"  # colon model -> hidden model with the centreline polyline
NORMAL_MAP_REFERENCE = "colonTextureNormalMap"  # colon model -> vector volume with the baked normal map (16 bit)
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
    import slicer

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
    ijk_to_ras = _matrix(matrix)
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
    volume.SetAndObserveImageData(_rgb_image(rgb))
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
    import slicer

    labelmap = scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode", "ColonTexture labelmap (temporary)")
    try:
        image = vtk.vtkImageData()
        image.SetDimensions(mask.shape[2], mask.shape[1], mask.shape[0])
        flat = np.ascontiguousarray(mask != 0, dtype=np.uint8).ravel()
        image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(flat, deep=True))
        labelmap.SetAndObserveImageData(image)
        matrix = vtk.vtkMatrix4x4()
        ijk_to_ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ geometry.affine()
        for i in range(4):
            for j in range(4):
                matrix.SetElement(i, j, ijk_to_ras[i, j])
        labelmap.SetIJKToRASMatrix(matrix)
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
    segmentation_node=None,
    segment_id: str | None = None,
    texture: str = "checker",
    bake_normal_map: bool = False,
    texel_mm: float | None = None,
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
    segmentation_node
        CT input: an existing segmentation node to fill with the colon the pipeline found (default:
        a new node "Colon"). It can be edited and given back as ``input_node``.
    segment_id
        Segmentation input: the segment to texture (default: :func:`colon_segment_id`'s choice).
    texture
        Texture on the model: ``checker``, ``mucosa`` or ``strips``; shown with the two-texture shading
        (:func:`set_shading`) in every 3D view a :class:`ShadingKeeper` watches, plain (strip 1) elsewhere.
    bake_normal_map
        Also bake the normal map (``colontexture run --bake-normal-map``): kept in the scene as a
        vector volume referenced from the model, and shaded with in every watched 3D view.
    texel_mm
        The normal map's texel size (default 0.25 mm).
    progress
        ``progress(stage, fraction)``.
    cancel
        ``cancel()`` returning True stops the run (:class:`~ColonTextureLib.errors.CancelledError`) before
        anything is added to the scene.

    Returns
    -------
    dict
        ``model``, ``curve``, ``texture`` nodes, ``segmentation`` (CT input, else None), the pipeline
        ``result`` and its ``report``.
    """
    from .outputs.normal_map import BakeOptions
    from .outputs.render import resources_dir
    from .outputs.textures import read_png
    from .pipeline import run

    array, geometry, mode = input_to_image(input_node, segment_id)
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
        ),
        bake=(BakeOptions() if texel_mm is None else BakeOptions(texel_mm=texel_mm)) if bake_normal_map else None,
    )
    model = add_model(scene, result.surface, f"{name} colon", model_node)
    curve = add_centreline_curve(scene, result.centreline_polydata, f"{name} centreline", curve_node=curve_node)
    image = read_png(resources_dir() / "Textures" / (f"{texture}.png" if texture != "strips" else "strips_strip1.png"))
    texture_volume = add_texture_volume(
        scene, image, f"{name} colon texture", model.GetNodeReference(TEXTURE_REFERENCE)
    )
    attach_texture(model, texture_volume)
    _keep_normal_map(scene, model, result.normal_map, name)
    set_shading(model, texture)
    _keep_run_record(scene, model, result, name)
    segmentation = None
    if result.segmentation is not None:
        segmentation = add_colon_segmentation(
            scene,
            result.segmentation,
            result.segmentation_geometry,
            reference=input_node,
            segmentation_node=segmentation_node,
        )
    return {
        "model": model,
        "curve": curve,
        "texture": texture_volume,
        "segmentation": segmentation,
        "result": result,
        "report": result.report,
    }


def _keep_normal_map(scene, model, normal_map, name: str) -> None:
    """Keep a baked normal map with the model (a hidden 16-bit vector volume), or drop an old one."""
    from .outputs.normal_map import encode

    volume = model.GetNodeReference(NORMAL_MAP_REFERENCE)
    if normal_map is None:
        if volume is not None:
            model.RemoveNodeReferenceIDs(NORMAL_MAP_REFERENCE)
            scene.RemoveNode(volume)
        return
    volume = add_texture_volume(scene, encode(normal_map.normals), f"{name} colon normal map", volume)
    volume.SetHideFromEditors(True)
    model.SetNodeReferenceID(NORMAL_MAP_REFERENCE, volume.GetID())


def normal_map_of(model_node) -> np.ndarray | None:
    """The model's baked normal map as ``(height, width, 3)`` (T, B, N) components, or None."""
    from .outputs.normal_map import decode

    volume = model_node.GetNodeReference(NORMAL_MAP_REFERENCE) if model_node is not None else None
    image = volume.GetImageData() if volume is not None else None
    if image is None:
        return None
    width, height, _ = image.GetDimensions()
    pixels = numpy_support.vtk_to_numpy(image.GetPointData().GetScalars()).reshape(height, width, -1)
    return decode(pixels[::-1].copy())


# --- display: the two-texture shading on Slicer's own actors, kept across scene loads and new views ----------


def set_shading(model_node, texture: str = "mucosa", method: str = "two-texture") -> None:
    """Ask for ``method`` shading with ``texture`` on the model (a display node attribute, saved with the scene).

    Every :class:`ShadingKeeper` applies it to the actor of that display node in its view, now and
    whenever Slicer makes a new actor (a scene load, a new 3D view, a layout change).

    Parameters
    ----------
    model_node
        A textured colon model (``TextureCoordinates``).
    texture
        A texture name (:data:`~ColonTextureLib.outputs.render.TEXTURE_CHOICES`).
    method
        A shading method (:data:`~ColonTextureLib.outputs.METHODS`).
    """
    from .outputs import METHODS, TEXTURE_NAMES

    if method not in METHODS or texture not in TEXTURE_NAMES:
        msg = f"shading needs a method in {METHODS} and a texture in {TEXTURE_NAMES}, got {method!r}, {texture!r}"
        raise InputError(msg)
    display = model_node.GetDisplayNode()
    if display is None:
        msg = f"'{model_node.GetName()}' has no display node"
        raise InputError(msg)
    display.SetAttribute(SHADING_ATTRIBUTE, f"{method} {texture}")  # a modified display node: views render


def shading_of(display_node) -> tuple[str, str] | None:
    """``(method, texture)`` a display node asks for (:func:`set_shading`), or None."""
    value = display_node.GetAttribute(SHADING_ATTRIBUTE) if display_node is not None else None
    if not value:
        return None
    method, _, texture = value.partition(" ")
    return method, texture


_SAMPLERS = ("texture1", "texture2", "colonTexture", "normalMap")  # the property textures apply_shading binds
_MARKER = "colontextureCopied"  # on a backface property: its copied textures hold their references
_SPARE_REFERENCES = 16  # per shading texture, against property copies between two renders


class ShadingKeeper:
    """Keeps the requested shading on the model actors of one 3D view.

    It observes the view's renderer and, before every render, gives each model display node that
    asks for shading (:func:`set_shading`) and has an actor in this view that shading, unless that
    actor already has it. A new actor (scene load, new view) is therefore shaded on its first
    frame, with or without the module open; a texture reference saved with the scene is
    reconnected on the way (:func:`reattach_textures`).

    Parameters
    ----------
    displayable_manager
        The view's ``vtkMRMLModelDisplayableManager``.
    """

    def __init__(self, displayable_manager) -> None:
        self.manager = displayable_manager
        self.renderer = displayable_manager.GetRenderer()
        self.applied = 0  # how many times shading was (re)applied, for tests and logs
        self.retired: list = []  # textures replaced by a later shading, kept until close()
        self._marker = vtk.vtkTexture()
        self._signatures: dict[str, tuple] = {}
        self._observer = self.renderer.AddObserver(vtk.vtkCommand.StartEvent, self._before_render)

    def _before_render(self, caller=None, event=None) -> None:
        try:
            self.update()
        except Exception:
            import logging

            logging.exception("ColonTexture: could not apply the two-texture shading")

    def update(self) -> int:
        """Shade the actors that need it now; returns how many were (re)shaded.

        Runs at the start of every render of the view (the renderer's StartEvent), when the
        displayable manager's actors are current. Textures an earlier shading bound are kept
        alive (:attr:`retired`): freeing a texture in the middle of a render crashes VTK.
        """
        from .outputs.render import apply_shading, v_repeats_of

        scene = self.manager.GetMRMLScene()
        if scene is None:
            return 0
        count = 0
        props = self.renderer.GetViewProps()
        # the renderer's own props: the manager's ID -> actor map can hold an actor already deleted
        for actor in [props.GetItemAsObject(i) for i in range(props.GetNumberOfItems())]:
            if actor is None or not actor.IsA("vtkActor"):
                continue
            display = scene.GetNodeByID(self.manager.GetIDByActor(actor) or "")
            if display is None or not display.IsA("vtkMRMLModelDisplayNode"):
                continue
            wanted = shading_of(display)
            model = display.GetDisplayableNode()
            if wanted is None or model is None or model.GetPolyData() is None:
                continue
            texture = model.GetNodeReference(TEXTURE_REFERENCE)
            if texture is not None and display.GetTextureImageDataConnection() is None:
                display.SetTextureImageDataConnection(texture.GetImageDataConnection())
            polydata = model.GetPolyData()
            if polydata.GetPointData().GetTCoords() is None:
                continue
            key = actor.GetAddressAsString("vtkObject")
            relief = model.GetNodeReference(NORMAL_MAP_REFERENCE)
            relief_image = relief.GetImageData() if relief is not None else None
            signature = (*wanted, v_repeats_of(polydata), relief_image.GetMTime() if relief_image else None)
            bound = [actor.GetProperty().GetTexture(n) for n in _SAMPLERS]
            if self._signatures.get(key) != signature or all(t is None for t in bound):
                self.retired.extend(t for t in bound if t is not None)
                mapped = normal_map_of(model) if relief_image is not None else None
                apply_shading(actor, polydata, method=wanted[0], texture=wanted[1], normal_map=mapped)
                for name in _SAMPLERS:
                    texture = actor.GetProperty().GetTexture(name)
                    if texture is not None and texture not in bound:
                        for _ in range(_SPARE_REFERENCES):
                            texture.Register(None)
                self._signatures[key] = signature
                count += 1
            self._legitimise_backface_copies(actor)
        self.applied += count
        return count

    def _legitimise_backface_copies(self, actor) -> None:
        """Work around VTK's ``vtkProperty::DeepCopy``, which copies named textures without a reference.

        Slicer's model displayable manager deep-copies the actor's property into its backface
        property on every display update; the copy's later removal then releases a reference it
        never took, and the shading's textures are freed while in use (a crash). After each such
        copy (detected by a marker texture the copy removes) the copied textures get the
        reference the copy should have taken; spare references cover several copies between
        two renders.
        """
        back = actor.GetBackfaceProperty()
        if back is None or back.GetTexture(_MARKER) is not None:
            return
        for name in _SAMPLERS:
            texture = back.GetTexture(name)
            if texture is not None:
                texture.Register(back)
        back.SetTexture(_MARKER, self._marker)

    def close(self) -> None:
        """Stop watching the view."""
        if self._observer is not None:
            self.renderer.RemoveObserver(self._observer)
            self._observer = None


_KEEPERS: dict[str, ShadingKeeper] = {}


def keep_shading(displayable_manager) -> ShadingKeeper:
    """The one :class:`ShadingKeeper` of a view's model displayable manager (made on first call)."""
    key = displayable_manager.GetAddressAsString("vtkObject")
    keeper = _KEEPERS.get(key)
    if keeper is None or keeper.manager is not displayable_manager:
        keeper = _KEEPERS[key] = ShadingKeeper(displayable_manager)
    return keeper


def add_automatic_endpoints(scene, input_node, points_node=None, *, segment_id=None, position=None):
    """Place the two geodesically farthest lumen points as control points 1 (rectum) and 2 (caecum).

    The more inferior one is the rectum, as ``colontexture run`` decides without endpoints. The
    user checks and moves them; further control points (seeds) are kept.

    Parameters
    ----------
    scene
        The ``vtkMRMLScene``.
    input_node
        A label map or segmentation (for a CT, the "Colon" segmentation a first run made).
    points_node
        Markups fiducial node to fill (default: a new "ColonPoints").
    segment_id
        The segment of a segmentation (see :func:`colon_segment_id`).
    position
        Unused (the lumen is given); accepted so the module passes its parameters alike.

    Returns
    -------
    vtkMRMLMarkupsFiducialNode
    """
    from .stages.centreline import distance_map, farthest_points

    array, geometry, mode = input_to_image(input_node, segment_id)
    if mode != "mask":
        msg = "automatic endpoints need the colon: run once, then choose the 'Colon' segmentation as input"
        raise InputError(msg)
    lumen = array != 0
    if not lumen.any():
        msg = f"'{input_node.GetName()}' is empty"
        raise InputError(msg)
    first, second = farthest_points(lumen, distance_map(lumen, geometry), geometry)
    ends = geometry.zyx_to_lps(np.stack([first, second]).astype(float))
    rectum, caecum = (ends[0], ends[1]) if ends[0][2] <= ends[1][2] else (ends[1], ends[0])
    if points_node is None:
        points_node = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "ColonPoints")
    seeds = markups_points_lps(points_node)[2:]
    points_node.RemoveAllControlPoints()
    for label, lps in (("rectum", rectum), ("caecum", caecum), *((f"seed {i + 1}", p) for i, p in enumerate(seeds))):
        index = points_node.AddControlPoint(vtk.vtkVector3d(*(LPS_TO_RAS @ np.asarray(lps, float))))
        points_node.SetNthControlPointLabel(index, label)
    return points_node


def _keep_run_record(scene, model, result, name: str) -> None:
    """What export needs later, in the scene: the centreline polyline (LPS arrays) and the report."""
    import json

    from .report import json_default

    line = model.GetNodeReference(CENTRELINE_REFERENCE)
    line = add_model(scene, result.centreline_polydata, f"{name} centreline data", line)
    line.GetDisplayNode().SetVisibility(False)
    line.SetHideFromEditors(True)
    model.SetNodeReferenceID(CENTRELINE_REFERENCE, line.GetID())
    model.SetAttribute(REPORT_ATTRIBUTE, json.dumps(result.report.to_dict(), default=json_default))


def export_run(model_node, folder, formats=("vtp", "glb", "obj"), *, texture: str = "mucosa") -> list:
    """Write what ``colontexture run`` and ``export`` write, from a textured model in the scene.

    Parameters
    ----------
    model_node
        A model made by :func:`texture_colon` (this session's, or one loaded with a scene).
    folder
        Output folder (made if missing).
    formats
        Any of ``"vtp"`` (``colon.vtp`` and ``centreline.vtp``, LPS), ``"glb"``, ``"obj"``. A model with a
        baked normal map also writes ``normal_map.png``, and its glTF carries it (``normalTexture``).
    texture
        Texture embedded in the glTF / OBJ.

    Returns
    -------
    list of Path
        The files written; ``report.json`` (the run's report, naming every file) is last.
    """
    import json
    from pathlib import Path

    from .io import write_polydata
    from .report import Report

    if not folder:
        msg = "choose an export folder"
        raise InputError(msg)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    polydata = model_to_lps(model_node)
    files: dict[str, Path] = {}
    if "vtp" in formats:
        files["colon.vtp"] = Path(write_polydata(polydata, folder / "colon.vtp"))
        line = model_node.GetNodeReference(CENTRELINE_REFERENCE)
        if line is not None and line.GetPolyData() is not None:
            files["centreline.vtp"] = Path(write_polydata(_to_ras(line.GetPolyData()), folder / "centreline.vtp"))
    relief = normal_map_of(model_node)
    if relief is not None:
        from .outputs.normal_map import NORMAL_MAP_NAME, write_normal_map

        files[NORMAL_MAP_NAME] = Path(write_normal_map(relief, folder / NORMAL_MAP_NAME))
    if "glb" in formats:
        from .outputs.export import write_glb

        files["colon.glb"] = Path(write_glb(polydata, folder / "colon.glb", texture=texture, normal_map=relief))
    if "obj" in formats:
        from .outputs.export import write_obj

        for path in write_obj(polydata, folder / "colon.obj", texture=texture):
            files[Path(path).name] = Path(path)
    record = model_node.GetAttribute(REPORT_ATTRIBUTE)
    written = list(files.values())
    if record:
        report = Report.from_dict(json.loads(record)).with_outputs(files, by="slicer", base=folder)
        written.append(Path(report.write(folder)))
    return written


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


# --- virtual dissection in the scene (issue 13): the unfolded wall as a volume, marker twins, the camera ----

UNFOLDED_REFERENCE = "colonTextureUnfolded"  # colon model -> the unfolded image's volume node
UNFOLDED_MARKERS_REFERENCE = "colonTextureUnfoldedMarkers"  # colon model -> the markers on that image
WALL_MARKERS_REFERENCE = "colonTextureWallMarkers"  # colon model -> their twins on the wall
UNFOLDED_GAP_MM = 100.0  # the unfolded image's plane lies this far above the colon (clear of its slices)


def _position(markups_node, index: int) -> np.ndarray:
    ras = [0.0, 0.0, 0.0]
    markups_node.GetNthControlPointPositionWorld(index, ras)
    return np.asarray(ras)


def _centreline_of(model_node):
    """The run's centreline (LPS) kept with a textured model."""
    from .unfold import read_centreline

    line = model_node.GetNodeReference(CENTRELINE_REFERENCE) if model_node is not None else None
    if line is None or line.GetPolyData() is None:
        msg = f"'{model_node.GetName() if model_node else None}' has no centreline; run ColonTexture on it first"
        raise InputError(msg)
    return read_centreline(_to_ras(line.GetPolyData()))


class Dissection:
    """A textured colon model's wall laid out flat in the scene, with markers kept in both places.

    The unfolded image (:func:`ColonTextureLib.unfold.unfold`) becomes a scalar volume one slice
    thick, in a plane of constant S ``UNFOLDED_GAP_MM`` above the colon, oriented for an axial slice
    view: columns run to the screen's right (around the colon, U from 0), rows down (along it, the
    rectum at the top). Two markups point lists hold the markers: ``flat`` on that plane and
    ``wall`` on the colon's wall; point ``i`` of one is point ``i`` of the other, and moving,
    adding or removing one moves, adds or removes its twin (the flat point's (U, V) through the
    chart to the wall, the wall point's closest wall point to its (U, V)).

    Parameters
    ----------
    scene
        The ``vtkMRMLScene``.
    model_node
        A colon model textured by :func:`texture_colon` (its centreline is kept with it).
    ct_node
        Optional CT volume node the run came from: the image shows it sampled on the wall (else
        the relief).
    pixel_mm
        Pixel size of the unfolded image.
    """

    def __init__(self, scene, model_node, *, ct_node=None, pixel_mm: float = 0.5) -> None:
        from . import unfold

        self.scene = scene
        self.model = model_node
        surface = model_to_lps(model_node)
        self.chart = unfold.wall_chart(surface)
        self.centreline = _centreline_of(model_node)
        ct = volume_to_image(ct_node) if ct_node is not None else None
        self.image = unfold.unfold(self.chart, centreline=self.centreline, ct=ct, pixel_mm=pixel_mm)
        name = model_node.GetName()
        self.volume = self._add_volume(model_node.GetNodeReference(UNFOLDED_REFERENCE), f"{name} unfolded")
        model_node.SetNodeReferenceID(UNFOLDED_REFERENCE, self.volume.GetID())
        # a model unfolded again keeps its image node and its markers (the same chart, the same grid)
        self.flat = self._markers(UNFOLDED_MARKERS_REFERENCE, f"{name} markers (unfolded)")
        self.wall = self._markers(WALL_MARKERS_REFERENCE, f"{name} markers (wall)")
        self._busy = False
        self._observers = []
        for node in (self.flat, self.wall):
            for event in (
                node.PointPositionDefinedEvent,
                node.PointModifiedEvent,
                node.PointRemovedEvent,
            ):
                self._observers.append((node, node.AddObserver(event, self._changed)))

    def _markers(self, reference: str, name: str):
        node = self.model.GetNodeReference(reference)
        if node is None:
            node = self.scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", name)
            self.model.SetNodeReferenceID(reference, node.GetID())
        return node

    # the image's grid: pixel (row, column) <-> RAS
    def _ijk_to_ras(self) -> np.ndarray:
        pixel = self.image.pixel_mm
        bounds = self.model.GetPolyData().GetBounds()
        matrix = np.eye(4)
        matrix[:3, 0] = (-pixel, 0.0, 0.0)  # i, the column: to the screen's right (towards patient left, -R)
        matrix[:3, 1] = (0.0, -pixel, 0.0)  # j, the row: down the screen (posterior)
        matrix[:3, 2] = (0.0, 0.0, pixel)
        matrix[:3, 3] = (bounds[0] + 0.5 * (bounds[1] - bounds[0]), bounds[3], bounds[5] + UNFOLDED_GAP_MM)
        return matrix

    def _add_volume(self, node, name: str):
        rows, columns = self.image.shape
        data = vtk.vtkImageData()
        data.SetDimensions(columns, rows, 1)
        data.GetPointData().SetScalars(
            numpy_support.numpy_to_vtk(np.ascontiguousarray(self.image.values, dtype=np.float32).ravel(), deep=True)
        )
        if node is None:
            node = self.scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", name)
        node.SetAndObserveImageData(data)
        matrix = vtk.vtkMatrix4x4()
        ijk_to_ras = self._ijk_to_ras()
        for i in range(4):
            for j in range(4):
                matrix.SetElement(i, j, ijk_to_ras[i, j])
        node.SetIJKToRASMatrix(matrix)
        for key, value in self.image.key_values().items():
            node.SetAttribute(key, value)
        if node.GetDisplayNode() is None:
            node.CreateDefaultDisplayNodes()
        display = node.GetDisplayNode()
        display.SetAutoWindowLevel(False)
        if self.image.content == "relief":
            display.SetWindowLevel(1.0, 0.5)
        else:
            display.SetWindowLevel(1500.0, -200.0)  # a CT colonography window, as `colontexture unfold`
        return node

    def flat_ras(self, uv) -> np.ndarray:
        """``(N, 3)`` RAS points on the unfolded image's plane of ``(N, 2)`` (U, V)."""
        rows_columns = self.image.uv_to_pixel(uv)
        count = len(rows_columns)
        ijk = np.column_stack([rows_columns[:, 1], rows_columns[:, 0], np.zeros(count), np.ones(count)])
        return (ijk @ self._ijk_to_ras().T)[:, :3]

    def flat_uv(self, ras) -> np.ndarray:
        """``(N, 2)`` (U, V) of ``(N, 3)`` RAS points on (or projected onto) the image's plane."""
        ras = np.asarray(ras, dtype=float).reshape(-1, 3)
        ijk = (np.column_stack([ras, np.ones(len(ras))]) @ np.linalg.inv(self._ijk_to_ras()).T)[:, :3]
        return self.image.pixel_to_uv(np.column_stack([ijk[:, 1], ijk[:, 0]]))

    def wall_ras(self, uv) -> np.ndarray:
        """``(N, 3)`` RAS wall points of ``(N, 2)`` (U, V)."""
        from .unfold import uv_to_lps

        return uv_to_lps(self.chart, np.asarray(uv, dtype=float).reshape(-1, 2), nearest=True).points @ LPS_TO_RAS.T

    def wall_uv(self, ras) -> np.ndarray:
        """``(N, 2)`` (U, V) of the wall points closest to ``(N, 3)`` RAS points."""
        from .unfold import lps_to_uv

        return lps_to_uv(self.chart, np.asarray(ras, dtype=float).reshape(-1, 3) @ LPS_TO_RAS.T).uv

    def _changed(self, caller, event) -> None:
        if self._busy:
            return
        self._busy = True
        try:
            source, target = (self.flat, self.wall) if caller is self.flat else (self.wall, self.flat)
            to_uv = self.flat_uv if source is self.flat else self.wall_uv
            to_ras = self.wall_ras if source is self.flat else self.flat_ras
            count = source.GetNumberOfControlPoints()
            defined = [i for i in range(count) if source.GetNthControlPointPositionStatus(i) == source.PositionDefined]
            if target.GetNumberOfControlPoints() > count:  # a point was removed: which one is not said
                target.RemoveAllControlPoints()
            if defined:
                twins = to_ras(to_uv(np.asarray([_position(source, i) for i in defined])))
                for i, point in zip(defined, twins):
                    label = source.GetNthControlPointLabel(i)
                    if i < target.GetNumberOfControlPoints():
                        target.SetNthControlPointPositionWorld(i, *point)
                        target.SetNthControlPointLabel(i, label)
                    else:
                        target.AddControlPointWorld(vtk.vtkVector3d(*point), label)
        finally:
            self._busy = False

    def show(self, slice_node, composite_node) -> None:
        """Show the unfolded image in a slice view (axial, at its plane; the caller fits the view)."""
        slice_node.SetOrientationToAxial()
        slice_node.SetSliceOffset(float(self._ijk_to_ras()[2, 3]))
        composite_node.SetBackgroundVolumeID(self.volume.GetID())

    def add_markers(self, markers) -> None:
        """Put markers (:class:`~ColonTextureLib.markers.Marker`, in LPS or (U, V)) in both lists."""
        from .markers import place_markers

        placed = place_markers(self.chart, markers)
        self._busy = True
        try:
            for marker in placed:
                uv = np.asarray([marker.uv])
                self.wall.AddControlPointWorld(vtk.vtkVector3d(*self.wall_ras(uv)[0]), marker.name)
                self.flat.AddControlPointWorld(vtk.vtkVector3d(*self.flat_ras(uv)[0]), marker.name)
        finally:
            self._busy = False

    def markers(self) -> list:
        """The markers as placed now (names are the control points' labels), for :func:`write_markers`."""
        from .markers import Marker, place_markers

        points = [
            Marker(self.wall.GetNthControlPointLabel(i), lps=tuple(LPS_TO_RAS @ _position(self.wall, i)))
            for i in range(self.wall.GetNumberOfControlPoints())
        ]
        return place_markers(self.chart, points)

    def jump(self, camera_node, uv) -> None:
        """Point a 3D view's camera at the wall point of ``uv``: from the centreline, one mean radius
        before it, looking at it (what choosing a point in the flat view does)."""
        from .unfold import camera_towards

        position, focal, up = camera_towards(self.chart, self.centreline, uv)
        camera_node.SetPosition(*(LPS_TO_RAS @ position))
        camera_node.SetFocalPoint(*(LPS_TO_RAS @ focal))
        camera_node.SetViewUp(*(LPS_TO_RAS @ up))

    def close(self) -> None:
        """Stop keeping the twins in step (the nodes stay in the scene)."""
        for node, tag in self._observers:
            node.RemoveObserver(tag)
        self._observers = []
