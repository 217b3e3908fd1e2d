"""The textured colon in Slicer's own 3D view: rendered by slicer-core's displayable managers, off screen.

The view is Slicer's (``vtkMRMLThreeDViewDisplayableManagerFactory``: camera, view and model
displayable managers on a VTK renderer); the shading is put on the actor Slicer made by
:class:`ColonTextureLib.mrml.ShadingKeeper`. The seam is measured with the project's seam measure
(:mod:`ColonTextureLib.evaluation.seam`): the intensity change across the U = 0/2 band, against the
same pixels rendered with U shifted by one half (contrast 1 = no seam).
"""

from __future__ import annotations

import numpy as np
import pytest

slicer = pytest.importorskip("slicer", reason="slicer-core (Slicer's MRML libraries as a wheel) is not installed")
vtk = pytest.importorskip("vtk")

from slicer_harness import view as slicer_view  # noqa: E402
from test_slicer import Scene, add_points, add_volume  # noqa: E402
from vtk.util import numpy_support  # noqa: E402

from ColonTextureLib import mrml  # noqa: E402
from ColonTextureLib.evaluation import seam  # noqa: E402
from ColonTextureLib.synthetic import phantoms  # noqa: E402

SIZE = slicer_view.SIZE


def View(world: Scene) -> slicer_view.View:
    """A Slicer 3D view on the world's scene."""
    return slicer_view.View(world.scene, world.app)


def unlit(model) -> None:
    """Flat texture, as the seam measure wants (no shading gradient from the light)."""
    display = model.GetDisplayNode()
    display.SetAmbient(1.0)
    display.SetDiffuse(0.0)
    display.SetSpecular(0.0)


def seam_contrast(view: View, model, shifted, surface_ras, v0: float = 0.5) -> float:
    """The seam measure's paired contrast for the model as Slicer's view shows it."""
    camera = seam.seam_view(surface_ras, 0.0, v0)
    meter = seam.BandMeter(*seam.render_u_pass(surface_ras, size=SIZE, camera=camera))
    band = meter.in_band(0.0)
    assert band.sum() > 200, "the seam band is not in view"
    changes = []
    for shown, hidden in ((model, shifted), (shifted, model)):
        shown.GetDisplayNode().SetVisibility(True)
        hidden.GetDisplayNode().SetVisibility(False)
        changes.append(meter.change(view.render(camera))[band].mean())
    model.GetDisplayNode().SetVisibility(True)
    shifted.GetDisplayNode().SetVisibility(False)
    ratio = changes[0] / changes[1]
    return float(max(ratio, 1.0 / ratio))


@pytest.fixture(scope="module")
def shaded(tmp_path_factory):
    """A tube textured through MRML, with a twin whose U is shifted by one half (the seam on the far side)."""
    tube = phantoms.tube_phantom(spacing=(1.2, 1.2, 1.2))
    world = Scene()
    volume = add_volume(world.scene, tube.mask, tube.geometry, "tube")
    points = add_points(world.scene, [tube.truth["rectum_lps"], tube.truth["caecum_lps"]])
    outputs = mrml.texture_colon(world.scene, volume, points, texture="checker")
    model = outputs["model"]
    shifted = mrml.add_model(world.scene, seam.shift_u(outputs["result"].surface, 0.5), "shifted")
    for node in (model, shifted):
        unlit(node)
        mrml.set_shading(node, "noise")
    view = View(world)
    keeper = mrml.keep_shading(view.models)
    return world, view, keeper, model, shifted, tmp_path_factory.mktemp("display")


def test_the_keeper_shades_slicers_own_actor(shaded):
    _, view, keeper, model, _, _ = shaded
    view.render()
    actor = view.models.GetActorByID(model.GetDisplayNode().GetID())
    assert actor is not None and actor.GetProperty().GetTexture("texture1") is not None
    assert actor.GetProperty().GetTexture("texture2") is not None
    assert keeper.applied >= 1
    before = keeper.applied
    view.render()
    assert keeper.applied == before  # an actor that has it is left alone


def test_the_seam_is_invisible_in_slicers_view(shaded):
    _, view, _, model, shifted, _ = shaded
    surface_ras = model.GetPolyData()
    two_texture = seam_contrast(view, model, shifted, surface_ras)
    for node in (model, shifted):
        mrml.set_shading(node, "noise", method="naive")
    naive = seam_contrast(view, model, shifted, surface_ras)
    for node in (model, shifted):
        mrml.set_shading(node, "noise")
    print(f"seam contrast in Slicer's view: two-texture {two_texture:.2f}, naive {naive:.2f}")
    assert two_texture <= 1.2
    assert naive >= 1.35  # the measure sees a seam in this view when there is one


def test_a_new_run_updates_the_texture_image(shaded, tmp_path):
    tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
    world = Scene()
    volume = add_volume(world.scene, tube.mask, tube.geometry, "tube")
    first = mrml.texture_colon(world.scene, volume, None, texture="checker")
    checker = numpy_support.vtk_to_numpy(first["texture"].GetImageData().GetPointData().GetScalars()).copy()
    again = mrml.texture_colon(world.scene, volume, None, texture="mucosa", model_node=first["model"])
    assert again["texture"] is first["texture"]  # the same node, refilled
    mucosa = numpy_support.vtk_to_numpy(again["texture"].GetImageData().GetPointData().GetScalars())
    assert checker.shape != mucosa.shape or not np.array_equal(checker, mucosa)
    assert mrml.shading_of(again["model"].GetDisplayNode()) == ("two-texture", "mucosa")
    assert world.scene.GetNumberOfNodesByClass("vtkMRMLVectorVolumeNode") == 1


def test_shading_comes_back_after_mrb_load_in_a_fresh_view(shaded):
    world, view, _, model, shifted, folder = shaded
    camera = seam.seam_view(model.GetPolyData(), 0.0, 0.5)
    original = view.render(camera)
    bundle = folder / "bundle"
    bundle.mkdir()
    assert world.app.SaveSceneToSlicerDataBundleDirectory(str(bundle), None)
    mrb = folder / "colon.mrb"
    assert world.app.Zip(str(mrb), str(bundle))

    loaded = Scene()
    fresh = View(loaded)  # Slicer's views exist before a scene is loaded; the keeper watches from start-up
    keeper = mrml.keep_shading(fresh.models)
    unpacked = folder / "unpacked"
    unpacked.mkdir()
    assert loaded.app.OpenSlicerDataBundle(str(mrb), str(unpacked))
    model_again = loaded.scene.GetFirstNodeByName(model.GetName())
    shifted_again = loaded.scene.GetFirstNodeByName(shifted.GetName())
    assert mrml.shading_of(model_again.GetDisplayNode()) == ("two-texture", "noise")
    fresh.window.Render()  # the first frame after the load is already shaded
    actor = fresh.models.GetActorByID(model_again.GetDisplayNode().GetID())
    assert actor.GetProperty().GetTexture("texture1") is not None and keeper.applied >= 1
    image = fresh.render(camera)
    assert model_again.GetDisplayNode().GetTextureImageDataConnection() is not None  # reconnected by the keeper
    foreground = original.max(axis=2) > 0
    assert foreground.mean() > 0.3
    difference = np.abs(image.astype(float) - original.astype(float))[foreground].mean()
    assert difference < 2.0, f"the loaded scene renders differently (mean difference {difference:.1f} / 255)"
    assert seam_contrast(fresh, model_again, shifted_again, model_again.GetPolyData()) <= 1.2


def test_without_a_keeper_slicer_shows_the_plain_seamed_texture(shaded):
    """What the keeper fixes: a view nobody watches draws the display node's single texture at U / 2."""
    world, _, _, model, _, _ = shaded
    bare = View(world)
    bare.render()
    actor = bare.models.GetActorByID(model.GetDisplayNode().GetID())
    assert actor is not None and actor.GetProperty().GetTexture("texture1") is None


def test_the_keeper_does_no_work_at_render_time_without_a_shaded_model():
    world = Scene()
    view = View(world)
    keeper = mrml.keep_shading(view.models)
    for _ in range(3):
        view.render()
    assert keeper.renders_seen == 0, "the keeper ran Python before renders of a scene without a ColonTexture model"
    tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
    volume = add_volume(world.scene, tube.mask, tube.geometry, "tube")
    points = add_points(world.scene, [tube.truth["rectum_lps"], tube.truth["caecum_lps"]])
    outputs = mrml.texture_colon(world.scene, volume, points, texture="checker")  # asks for the shading
    view.render()
    assert keeper.renders_seen > 0 and keeper.applied > 0
    world.scene.RemoveNode(outputs["model"])
    view.render()
    seen = keeper.renders_seen
    for _ in range(3):
        view.render()
    assert keeper.renders_seen == seen, "the keeper kept working after the last shaded model went"
    keeper.close()


VTK_DEEPCOPY_PROBE = """
import vtk
texture = vtk.vtkTexture(); prop = vtk.vtkProperty(); prop.SetTexture("t", texture)
before = texture.GetReferenceCount()
copy = vtk.vtkProperty(); copy.DeepCopy(prop)
copied = texture.GetReferenceCount()
del copy
print(before, copied, texture.GetReferenceCount(), flush=True)
"""


def test_why_the_keeper_holds_spare_references_vtks_deepcopy_takes_none():
    """``vtkProperty::DeepCopy`` copies named textures without taking a reference, and releasing the
    copy releases one it never took: the original's count drops (the process then crashes on exit).
    Slicer's model displayable manager deep-copies the shaded property into its backface property,
    so the keeper gives each copied texture the reference the copy should have taken, and holds spare
    ones for copies between two renders. When this test fails, VTK is fixed and they can go."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", VTK_DEEPCOPY_PROBE], capture_output=True, text=True)
    before, copied, released = map(int, done.stdout.split())
    assert copied == before, "the copy now takes a reference: VTK's DeepCopy is fixed"
    assert released == before - 1
