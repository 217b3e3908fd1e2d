"""What the module's Logic runs: the pipeline on scene nodes, its results put back in the scene.

:func:`texture_colon` reads the input and the control points (LPS), runs
:func:`ColonTextureLib.pipeline.run` and fills the output nodes: the textured colon model with
its shading and run record, the centreline curve and, for a CT, the colon segmentation.
:func:`add_automatic_endpoints` places the rectum and caecum points on a lumen for the user to check.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import vtk

from ..errors import InputError
from ..parameters import Parameters
from ..request import CaseRequest
from ..stages.segmentation import SegmentationParameters
from .coordinates import LPS_TO_RAS, input_to_image, markups_points_lps
from .record import keep_run_record
from .scene import add_centreline_curve, add_colon_segmentation, add_model, add_texture_volume
from .shading import TEXTURE_REFERENCE, attach_texture, keep_normal_map, set_shading

__all__ = ["Outputs", "add_automatic_endpoints", "add_results", "texture_colon"]


@dataclass(frozen=True)
class Outputs:
    """The existing output nodes a run refills (None: a new node is made)."""

    model: Any = None
    curve: Any = None
    segmentation: Any = None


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
        Segmentation input: the segment to texture (default:
        :func:`~ColonTextureLib.slicer.coordinates.colon_segment_id`'s choice).
    texture
        Texture on the model: ``checker``, ``mucosa`` or ``strips``; shown with the two-texture shading
        (:func:`~ColonTextureLib.slicer.shading.set_shading`) in every 3D view a
        :class:`~ColonTextureLib.slicer.shading.ShadingKeeper` watches, plain (strip 1) elsewhere.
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
    from ..pipeline import run  # (heavy: the whole pipeline; Slicer's start-up stays light)

    request = _case_request(
        input_node,
        points_node,
        segment_id=segment_id,
        position=position,
        parameters=parameters,
        segmentation_parameters=segmentation_parameters,
        progress=progress,
        cancel=cancel,
    )
    result = run(request, bake=_bake_options(bake_normal_map, texel_mm))
    outputs = Outputs(model=model_node, curve=curve_node, segmentation=segmentation_node)
    return add_results(scene, input_node, result, outputs, texture)


def _case_request(
    input_node,
    points_node,
    *,
    segment_id: str | None,
    position: str,
    parameters,
    segmentation_parameters,
    progress,
    cancel,
) -> CaseRequest:
    """The pipeline's request for the input node and the control points (rectum, caecum, then seeds)."""
    array, geometry, mode = input_to_image(input_node, segment_id)
    points = markups_points_lps(points_node)
    return CaseRequest(
        array,
        geometry,
        mode=mode,
        rectum=points[0] if len(points) > 0 else None,
        caecum=points[1] if len(points) > 1 else None,
        seeds=points[2:] if mode == "ct" else (),
        position=position,
        parameters=parameters or Parameters(),
        segmentation_parameters=segmentation_parameters or SegmentationParameters(),
        node=input_node.GetName(),
        progress=progress,
        cancel=cancel,
    )


def _bake_options(bake_normal_map: bool, texel_mm: float | None):
    """The normal-map bake the run is asked for (None: no bake)."""
    from ..outputs.normal_map import BakeOptions  # (heavy: SciPy's sparse matrices; Slicer's start-up stays light)

    if not bake_normal_map:
        return None
    return BakeOptions() if texel_mm is None else BakeOptions(texel_mm=texel_mm)


def add_results(scene, input_node, result, outputs=None, texture: str = "checker") -> dict:
    """Fill (or make) the output nodes from a pipeline result (or a run folder read back by
    :func:`~ColonTextureLib.slicer.background.run_result`); :func:`texture_colon`'s return value.

    ``outputs``: the existing ``model``, ``curve`` and ``segmentation`` nodes to refill (an
    :class:`Outputs`; None makes new ones).
    """
    outputs = outputs or Outputs()
    name = input_node.GetName()
    model = add_model(scene, result.surface, f"{name} colon", outputs.model)
    curve = add_centreline_curve(scene, result.centreline_polydata, f"{name} centreline", curve_node=outputs.curve)
    texture_volume = _add_texture(scene, model, texture, name)
    keep_normal_map(scene, model, result.normal_map, name)
    set_shading(model, texture)
    keep_run_record(scene, model, result, name)
    segmentation = None
    if result.segmentation is not None:
        segmentation = add_colon_segmentation(
            scene,
            result.segmentation,
            result.segmentation_geometry,
            reference=input_node,
            segmentation_node=outputs.segmentation,
        )
    return {
        "model": model,
        "curve": curve,
        "texture": texture_volume,
        "segmentation": segmentation,
        "result": result,
        "report": result.report,
    }


def _add_texture(scene, model, texture: str, name: str):
    """The texture's image as a vector volume shown on the model (the model's own one refilled on a re-run)."""
    from ..outputs.render import resources_dir  # (imported here: Slicer's start-up stays light)
    from ..outputs.textures import read_png  # (imported here: Slicer's start-up stays light)

    image = read_png(resources_dir() / "Textures" / (f"{texture}.png" if texture != "strips" else "strips_strip1.png"))
    texture_volume = add_texture_volume(
        scene, image, f"{name} colon texture", model.GetNodeReference(TEXTURE_REFERENCE)
    )
    attach_texture(model, texture_volume)
    return texture_volume


ENDPOINT_PADDING_VOXELS = 2


def add_automatic_endpoints(scene, input_node, points_node=None, *, segment_id=None, position=None):
    """Place the colon's two ends (:func:`~ColonTextureLib.stages.centreline.automatic_endpoints`) as control
    points 1 (rectum) and 2 (caecum).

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
        The segment of a segmentation (see :func:`~ColonTextureLib.slicer.coordinates.colon_segment_id`).
    position
        Unused (the lumen is given); accepted so the module passes its parameters alike.

    Returns
    -------
    vtkMRMLMarkupsFiducialNode
    """
    from ..stages.centreline import automatic_endpoints  # (heavy: SciPy; Slicer's start-up stays light)

    array, geometry, mode = input_to_image(input_node, segment_id)
    if mode != "mask":
        msg = "automatic endpoints need the colon: run once, then choose the 'Colon' segmentation as input"
        raise InputError(msg)
    lumen = array != 0
    if not lumen.any():
        msg = f"'{input_node.GetName()}' is empty"
        raise InputError(msg)
    pad = np.full(3, ENDPOINT_PADDING_VOXELS)  # a segment's labelmap is cropped to its box: give it a background
    lumen, geometry = np.pad(lumen, ENDPOINT_PADDING_VOXELS), geometry.crop(-pad, np.asarray(lumen.shape) + pad)
    first, second = automatic_endpoints(lumen, geometry)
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
