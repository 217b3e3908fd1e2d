"""Virtual dissection in the scene: the unfolded wall as a volume, markers kept on it and on the wall, the camera.

:class:`Dissection` lays a textured colon model's wall out flat (:func:`ColonTextureLib.unfold.unfold`)
as a one-slice volume above the colon, keeps two markups lists in step (a marker on the flat image
and its twin on the wall) and points a 3D view's camera at a wall point from the centreline. The
nodes are referenced from the colon model, so a model unfolded again keeps its image and markers.
"""

from __future__ import annotations

import numpy as np
import vtk
from vtk.util import numpy_support

from ..markers import Marker, place_markers
from .coordinates import LPS_TO_RAS, model_to_lps, volume_to_image, vtk_matrix
from .record import centreline_of

__all__ = [
    "UNFOLDED_GAP_MM",
    "UNFOLDED_MARKERS_REFERENCE",
    "UNFOLDED_REFERENCE",
    "WALL_MARKERS_REFERENCE",
    "Dissection",
]

UNFOLDED_REFERENCE = "colonTextureUnfolded"  # colon model -> the unfolded image's volume node
UNFOLDED_MARKERS_REFERENCE = "colonTextureUnfoldedMarkers"  # colon model -> the markers on that image
WALL_MARKERS_REFERENCE = "colonTextureWallMarkers"  # colon model -> their twins on the wall
UNFOLDED_GAP_MM = 100.0  # the unfolded image's plane lies this far above the colon (clear of its slices)


def _position(markups_node, index: int) -> np.ndarray:
    ras = [0.0, 0.0, 0.0]
    markups_node.GetNthControlPointPositionWorld(index, ras)
    return np.asarray(ras)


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
        A colon model textured by :func:`~ColonTextureLib.slicer.texturing.texture_colon` (its centreline
        is kept with it).
    ct_node
        Optional CT volume node the run came from: the image shows it sampled on the wall (else
        the relief).
    pixel_mm
        Pixel size of the unfolded image.
    """

    def __init__(self, scene, model_node, *, ct_node=None, pixel_mm: float = 0.5) -> None:
        from .. import unfold  # (heavy: SciPy's k-d trees; Slicer's start-up stays light)

        self.scene = scene
        self.model = model_node
        surface = model_to_lps(model_node)
        self.chart = unfold.wall_chart(surface)
        self.centreline = centreline_of(model_node)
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
        node.SetHideFromEditors(True)  # the unfolded wall, shown in the Red view: not an input to offer
        node.SetAndObserveImageData(data)
        node.SetIJKToRASMatrix(vtk_matrix(self._ijk_to_ras()))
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
        from ..unfold import uv_to_lps  # (heavy: SciPy's k-d trees; Slicer's start-up stays light)

        return uv_to_lps(self.chart, np.asarray(uv, dtype=float).reshape(-1, 2), nearest=True).points @ LPS_TO_RAS.T

    def wall_uv(self, ras) -> np.ndarray:
        """``(N, 2)`` (U, V) of the wall points closest to ``(N, 3)`` RAS points."""
        from ..unfold import lps_to_uv  # (heavy: SciPy's k-d trees; Slicer's start-up stays light)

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
        """The markers as placed now (names are the control points' labels), for
        :func:`~ColonTextureLib.markers.write_markers`."""
        points = [
            Marker(self.wall.GetNthControlPointLabel(i), lps=tuple(LPS_TO_RAS @ _position(self.wall, i)))
            for i in range(self.wall.GetNumberOfControlPoints())
        ]
        return place_markers(self.chart, points)

    def jump(self, camera_node, uv) -> None:
        """Point a 3D view's camera at the wall point of ``uv``: from the centreline, one mean radius
        before it, looking at it (what choosing a point in the flat view does)."""
        from ..unfold import camera_towards  # (heavy: SciPy's k-d trees; Slicer's start-up stays light)

        position, focal, up = camera_towards(self.chart, self.centreline, uv)
        camera_node.SetPosition(*(LPS_TO_RAS @ position))
        camera_node.SetFocalPoint(*(LPS_TO_RAS @ focal))
        camera_node.SetViewUp(*(LPS_TO_RAS @ up))

    def close(self) -> None:
        """Stop keeping the twins in step (the nodes stay in the scene)."""
        for node, tag in self._observers:
            node.RemoveObserver(tag)
        self._observers = []
