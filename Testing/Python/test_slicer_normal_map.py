"""The baked normal map in Slicer: kept with the model, shaded in Slicer's own 3D view, exported (slicer-core)."""

from __future__ import annotations

import json

import numpy as np
import pytest

slicer = pytest.importorskip("slicer", reason="slicer-core (Slicer's MRML libraries as a wheel) is not installed")
vtk = pytest.importorskip("vtk")

from test_export import read_glb  # noqa: E402
from test_slicer import Scene, add_points, add_volume  # noqa: E402
from test_slicer_display import View  # noqa: E402

from ColonTextureLib import mrml  # noqa: E402
from ColonTextureLib.outputs import normal_map as nm  # noqa: E402
from ColonTextureLib.synthetic import relief  # noqa: E402


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    tube = relief.bumpy_tube_phantom(spacing=(0.5, 0.5, 0.5))
    world = Scene()
    volume = add_volume(world.scene, tube.mask, tube.geometry, "bumpy")
    points = add_points(world.scene, [tube.truth["rectum_lps"], tube.truth["caecum_lps"]])
    outputs = mrml.texture_colon(world.scene, volume, points, texture="mucosa", bake_normal_map=True)
    return world, outputs, tmp_path_factory.mktemp("slicer-normal-map")


def test_the_map_is_kept_with_the_model(baked):
    _, outputs, _ = baked
    model, result = outputs["model"], outputs["result"]
    volume = model.GetNodeReference(mrml.NORMAL_MAP_REFERENCE)
    assert volume is not None and volume.GetImageData().GetScalarType() == vtk.VTK_UNSIGNED_SHORT
    kept = mrml.normal_map_of(model)
    assert kept.shape == result.normal_map.normals.shape
    assert np.abs(kept - result.normal_map.normals).max() <= 1.0 / 65535 + 1e-6
    assert json.loads(model.GetAttribute(mrml.REPORT_ATTRIBUTE))["normal_map"]["width"] == result.normal_map.width


def test_slicers_view_shades_with_the_map(baked):
    from ColonTextureLib.evaluation.seam import seam_view

    world, outputs, _ = baked
    model = outputs["model"]
    view = View(world)
    keeper = mrml.keep_shading(view.models)
    camera = seam_view(model.GetPolyData(), 0.4, 0.5, field_mm=30)
    mapped = view.render(camera).astype(float)
    actor = view.models.GetActorByID(model.GetDisplayNode().GetID())
    assert actor.GetProperty().GetTexture("normalMap") is not None and keeper.applied >= 1
    # the same model without its map (the reference dropped): Slicer's view shades it plainly
    volume_id = model.GetNodeReferenceID(mrml.NORMAL_MAP_REFERENCE)
    model.RemoveNodeReferenceIDs(mrml.NORMAL_MAP_REFERENCE)
    model.GetDisplayNode().Modified()
    plain = view.render(camera).astype(float)
    model.SetNodeReferenceID(mrml.NORMAL_MAP_REFERENCE, volume_id)
    model.GetDisplayNode().Modified()
    again = view.render(camera).astype(float)
    lit = mapped.sum(axis=2) > 30
    print(f"\nSlicer view: |with map - without| {np.abs(mapped - plain)[lit].mean():.2f}, "
          f"|with map - with map again| {np.abs(mapped - again)[lit].mean():.2f}")  # fmt: skip
    assert lit.mean() > 0.3
    assert np.abs(mapped - plain)[lit].mean() > 1.0  # the relief shows
    assert np.abs(mapped - again)[lit].mean() < 0.5  # and it is the map, back as it was


def test_export_writes_the_map_and_a_glb_that_carries_it(baked):
    _, outputs, folder = baked
    written = mrml.export_run(outputs["model"], folder / "export", ("vtp", "glb"))
    names = {path.name for path in written}
    assert {"colon.vtp", "colon.glb", "normal_map.png", "report.json"} <= names
    document, _ = read_glb(folder / "export" / "colon.glb")
    assert document["materials"][0]["normalTexture"]["texCoord"] == 2
    report = json.loads((folder / "export" / "report.json").read_text())
    assert "normal_map.png" in report["outputs"]
    exported = nm.read_normal_map(folder / "export" / "normal_map.png")
    assert np.abs(exported - mrml.normal_map_of(outputs["model"])).max() < 1e-4
