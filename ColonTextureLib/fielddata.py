"""The field data a run stores with the colon mesh (``colon.vtp``): one name for each value, one reader.

The pipeline writes three one-value arrays into the mesh's field data; the renderers, the
exporters, the normal-map baker and the virtual dissection read them back from the mesh, so a
``colon.vtp`` written by ``colontexture run`` (or kept in a Slicer scene) carries its own scale:

:data:`CENTRELINE_LENGTH_MM`
    The centreline's length L (mm): the chart's scale along V.
:data:`MEAN_RADIUS_MM`
    The colon's mean radius r (mm): the chart's scale around U (the mean circumference is 2 pi r).
:data:`V_REPEATS`
    How often a texture repeats along V so that its texels are about square.

Examples
--------
>>> import vtk
>>> from ColonTextureLib.arrays import add_point_array
>>> mesh = vtk.vtkPolyData()
>>> _ = add_point_array(mesh, MEAN_RADIUS_MM, [10.0], dtype=float, field=True)
>>> field_value(mesh, MEAN_RADIUS_MM), field_value(mesh, V_REPEATS), field_value(mesh, V_REPEATS, 1.0)
(10.0, None, 1.0)
"""

from __future__ import annotations

import vtk

__all__ = ["CENTRELINE_LENGTH_MM", "CONFORMAL_REPEATS", "FIELD_NAMES", "MEAN_RADIUS_MM", "V_REPEATS", "field_value"]

CENTRELINE_LENGTH_MM = "CentrelineLengthMM"
MEAN_RADIUS_MM = "MeanRadiusMM"
V_REPEATS = "VRepeats"
CONFORMAL_REPEATS = "ConformalRepeats"  # W at the caecum pole: how many W units (square tiles along) the colon has
FIELD_NAMES = (CENTRELINE_LENGTH_MM, MEAN_RADIUS_MM, V_REPEATS)


def field_value(polydata: vtk.vtkPolyData, name: str, default: float | None = None) -> float | None:
    """The first value of the field-data array ``name``, or ``default`` when the mesh has none.

    Parameters
    ----------
    polydata
        A mesh (``colon.vtp``).
    name
        A field-data name (:data:`FIELD_NAMES`).
    default
        What a mesh without that array, or with an empty one, gives.

    Returns
    -------
    float or None
    """
    array = polydata.GetFieldData().GetArray(name)
    if array is None or array.GetNumberOfTuples() == 0:
        return default
    return float(array.GetTuple1(0))
