"""Virtual dissection in the scene: the unfolded wall as a volume node, markers kept in
step between the flat image and the 3D wall, the camera sent to a point; on Slicer's real MRML."""

from __future__ import annotations

import numpy as np
import pytest

slicer = pytest.importorskip("slicer", reason="slicer-core (Slicer's MRML libraries as a wheel) is not installed")
vtk = pytest.importorskip("vtk")

from test_slicer import Scene, add_points, add_volume  # noqa: E402

from ColonTextureLib import mrml  # noqa: E402
from ColonTextureLib import unfold as unfolding  # noqa: E402
from ColonTextureLib.markers import Marker  # noqa: E402
from ColonTextureLib.mrml import UNFOLDED_REFERENCE, Dissection  # noqa: E402
from ColonTextureLib.synthetic import phantoms  # noqa: E402


@pytest.fixture(scope="module")
def dissected():
    tube = phantoms.tube_phantom(spacing=(1.0, 1.0, 1.2))
    world = Scene()
    volume = add_volume(world.scene, tube.mask, tube.geometry, "tube")
    points = add_points(world.scene, [tube.truth["rectum_lps"], tube.truth["caecum_lps"]])
    outputs = mrml.texture_colon(world.scene, volume, points, texture="checker")
    return world, outputs["model"], Dissection(world.scene, outputs["model"], pixel_mm=1.0)


def _position(node, index):
    ras = [0.0, 0.0, 0.0]
    node.GetNthControlPointPositionWorld(index, ras)
    return np.asarray(ras)


def test_the_unfolded_image_is_a_volume_node_with_its_scale(dissected):
    world, model, dissection = dissected
    volume = dissection.volume
    assert model.GetNodeReference(UNFOLDED_REFERENCE) is volume
    data = volume.GetImageData()
    rows, columns = dissection.image.shape
    assert data.GetDimensions() == (columns, rows, 1)
    assert volume.GetAttribute("colontexture_pixel_mm") == "1"
    spacing = volume.GetSpacing()
    assert spacing[0] == pytest.approx(1.0) and spacing[1] == pytest.approx(1.0)
    # pixel (row 0) is the rectum end, at the top of an axial view (the largest A)
    top, bottom = dissection.flat_ras([[0.5, 0.0], [0.5, 1.0]])
    assert top[1] > bottom[1] and top[2] == pytest.approx(bottom[2])
    slice_node = world.scene.AddNewNodeByClass("vtkMRMLSliceNode")
    composite = world.scene.AddNewNodeByClass("vtkMRMLSliceCompositeNode")
    dissection.show(slice_node, composite)
    assert composite.GetBackgroundVolumeID() == volume.GetID()
    assert slice_node.GetSliceOffset() == pytest.approx(top[2])


def test_a_point_on_the_flat_image_gets_its_wall_twin_and_back(dissected):
    _, _, dissection = dissected
    chart = dissection.chart
    uv = np.array([[0.37, 0.42]])
    dissection.flat.AddControlPointWorld(vtk.vtkVector3d(*dissection.flat_ras(uv)[0]), "polyp 1")
    assert dissection.wall.GetNumberOfControlPoints() == 1
    assert dissection.wall.GetNthControlPointLabel(0) == "polyp 1"
    wall = _position(dissection.wall, 0)
    expected = unfolding.uv_to_lps(chart, uv, nearest=True).points[0] @ mrml.LPS_TO_RAS.T
    assert np.linalg.norm(wall - expected) < 1e-6
    # moving the wall twin moves the flat one to the new wall point's (U, V)
    moved_uv = np.array([[1.21, 0.61]])
    target = unfolding.uv_to_lps(chart, moved_uv, nearest=True).points[0] @ mrml.LPS_TO_RAS.T
    dissection.wall.SetNthControlPointPositionWorld(0, *target)
    flat_uv = dissection.flat_uv(_position(dissection.flat, 0)[None])[0]
    assert np.allclose(flat_uv, moved_uv[0], atol=1e-3)
    # and removing one removes its twin
    dissection.flat.RemoveNthControlPoint(0)
    assert dissection.wall.GetNumberOfControlPoints() == 0


def test_markers_load_into_both_lists_and_come_back(dissected):
    _, _, dissection = dissected
    point = unfolding.uv_to_lps(dissection.chart, np.array([[0.8, 0.3]]), nearest=True).points[0]
    dissection.add_markers([Marker("landmark", uv=(0.25, 0.6)), Marker("polyp", lps=tuple(point))])
    assert dissection.flat.GetNumberOfControlPoints() == dissection.wall.GetNumberOfControlPoints() == 2
    placed = {m.name: m for m in dissection.markers()}
    assert np.allclose(placed["landmark"].uv, (0.25, 0.6), atol=1e-3)
    assert np.allclose(placed["polyp"].uv, (0.8, 0.3), atol=1e-3)
    dissection.flat.RemoveAllControlPoints()
    dissection.wall.RemoveAllControlPoints()


def test_the_camera_jumps_to_a_point_chosen_on_the_flat_image(dissected):
    world, _, dissection = dissected
    camera = world.scene.AddNewNodeByClass("vtkMRMLCameraNode")
    uv = (0.5, 0.5)
    dissection.jump(camera, uv)
    focal = np.asarray(camera.GetFocalPoint())
    wall = dissection.wall_ras(np.asarray([uv]))[0]
    assert np.linalg.norm(focal - wall) < 1e-6
    position = np.asarray(camera.GetPosition())
    line = dissection.centreline.points @ mrml.LPS_TO_RAS.T
    assert np.min(np.linalg.norm(line - position, axis=1)) < 1.0  # the camera stands on the centreline


def test_unfolding_a_model_again_keeps_its_image_and_markers(dissected):
    world, model, dissection = dissected
    dissection.add_markers([Marker("kept", uv=(0.5, 0.5))])
    dissection.close()
    again = Dissection(world.scene, model, pixel_mm=1.0)
    try:
        assert again.volume is dissection.volume and again.flat is dissection.flat and again.wall is dissection.wall
        assert again.flat.GetNthControlPointLabel(0) == "kept"
        again.flat.SetNthControlPointPositionWorld(0, *again.flat_ras(np.array([[0.6, 0.4]]))[0])
        assert np.allclose(again.wall_uv(_position(again.wall, 0)[None])[0], (0.6, 0.4), atol=1e-3)
    finally:
        again.close()
