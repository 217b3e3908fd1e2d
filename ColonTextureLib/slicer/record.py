"""The run record kept with a textured colon model, so that export and dissection work after a scene reload.

A run leaves two things on the model, both saved with the scene: the centreline polyline with
its arrays, as a hidden model referenced from the colon model (:data:`CENTRELINE_REFERENCE`),
and the run's ``report.json`` as a model attribute (:data:`REPORT_ATTRIBUTE`).
"""

from __future__ import annotations

import json

from ..errors import InputError
from ..report import Report, json_default
from .coordinates import polydata_to_lps
from .scene import add_model

__all__ = [
    "CENTRELINE_REFERENCE",
    "REPORT_ATTRIBUTE",
    "centreline_of",
    "centreline_polydata_of",
    "keep_run_record",
    "run_report_of",
]

REPORT_ATTRIBUTE = "ColonTexture.Report"  # on the colon model: the run's report.json (saved with the scene)
CENTRELINE_REFERENCE = "colonTextureCentreline"  # colon model -> hidden model with the centreline polyline


def keep_run_record(scene, model, result, name: str) -> None:
    """Keep what export needs later with the model: the centreline polyline (LPS arrays) and the report.

    Parameters
    ----------
    scene
        The ``vtkMRMLScene``.
    model
        The colon model.
    result
        The run's :class:`~ColonTextureLib.pipeline.Result`.
    name
        The input's name, for the centreline model's name.
    """
    line = model.GetNodeReference(CENTRELINE_REFERENCE)
    line = add_model(scene, result.centreline_polydata, f"{name} centreline data", line)
    line.GetDisplayNode().SetVisibility(False)
    line.SetHideFromEditors(True)
    model.SetNodeReferenceID(CENTRELINE_REFERENCE, line.GetID())
    model.SetAttribute(REPORT_ATTRIBUTE, json.dumps(result.report.to_dict(), default=json_default))


def centreline_polydata_of(model_node):
    """The centreline polyline kept with the model, in LPS (as ``centreline.vtp``), or None."""
    line = model_node.GetNodeReference(CENTRELINE_REFERENCE) if model_node is not None else None
    if line is None or line.GetPolyData() is None:
        return None
    return polydata_to_lps(line.GetPolyData())


def centreline_of(model_node):
    """The run's :class:`~ColonTextureLib.stages.centreline.Centreline` (LPS) kept with a textured model.

    Raises
    ------
    InputError
        The model has no centreline (it was not made by a ColonTexture run).
    """
    from ..unfold import read_centreline  # (heavy: SciPy's k-d trees; Slicer's start-up stays light)

    polydata = centreline_polydata_of(model_node)
    if polydata is None:
        msg = f"'{model_node.GetName() if model_node else None}' has no centreline; run ColonTexture on it first"
        raise InputError(msg)
    return read_centreline(polydata)


def run_report_of(model_node):
    """The run's :class:`~ColonTextureLib.report.Report` kept with the model, or None."""
    record = model_node.GetAttribute(REPORT_ATTRIBUTE)
    if not record:
        return None
    return Report.from_dict(json.loads(record))
