"""Between the library (LPS) and a Slicer scene (RAS): the names scripts and the module's Logic import.

Functions take MRML nodes from a ``vtkMRMLScene`` (Slicer's, or one built from the ``slicer-core``
wheel) and return numpy arrays and :class:`~ColonTextureLib.geometry.ImageGeometry` in LPS, or
add result nodes in RAS. :func:`texture_colon` is what the module's Logic runs.

Display: Slicer's model display node shows one texture; the two-texture shading is asked for
by an attribute of the display node (:func:`set_shading`, saved with the scene) and put on
Slicer's own actor, in each 3D view, by a :class:`ShadingKeeper` that looks before every render
while the scene holds a shaded model (so a new actor after a scene load or in a new view is
shaded on its first frame). Slicer does
not save a display node's texture connection either; the texture volume is referenced from the
model (:data:`TEXTURE_REFERENCE`) and reconnected by the keeper or :func:`reattach_textures`. A
baked normal map (paper 2.2) is a 16-bit vector volume referenced from the model
(:data:`NORMAL_MAP_REFERENCE`); the keeper shades with it wherever the model has one.

This module holds no code: it re-exports the public names of the subpackage
:mod:`ColonTextureLib.slicer`, where each role has its module (``coordinates``, the one place
that converts between LPS and RAS; ``scene``; ``shading``; ``record``; ``texturing``; ``export``;
``dissection``), so that ``from ColonTextureLib import mrml`` and ``mrml.texture_colon(...)`` keep
working.
"""

from __future__ import annotations

from .slicer.coordinates import (
    LPS_TO_RAS,
    colon_segment_id,
    input_to_image,
    markups_points_lps,
    model_to_lps,
    segmentation_to_mask,
    volume_to_image,
)
from .slicer.dissection import (
    UNFOLDED_GAP_MM,
    UNFOLDED_MARKERS_REFERENCE,
    UNFOLDED_REFERENCE,
    WALL_MARKERS_REFERENCE,
    Dissection,
)
from .slicer.export import export_run
from .slicer.record import CENTRELINE_REFERENCE, REPORT_ATTRIBUTE
from .slicer.scene import add_centreline_curve, add_colon_segmentation, add_model, add_texture_volume
from .slicer.shading import (
    NORMAL_MAP_REFERENCE,
    SHADING_ATTRIBUTE,
    TEXTURE_REFERENCE,
    ShadingKeeper,
    attach_texture,
    keep_shading,
    normal_map_of,
    reattach_textures,
    set_shading,
    shading_of,
)
from .slicer.texturing import add_automatic_endpoints, texture_colon

__all__ = [
    "CENTRELINE_REFERENCE",
    "LPS_TO_RAS",
    "NORMAL_MAP_REFERENCE",
    "REPORT_ATTRIBUTE",
    "SHADING_ATTRIBUTE",
    "TEXTURE_REFERENCE",
    "UNFOLDED_GAP_MM",
    "UNFOLDED_MARKERS_REFERENCE",
    "UNFOLDED_REFERENCE",
    "WALL_MARKERS_REFERENCE",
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
