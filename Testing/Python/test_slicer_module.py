"""``ColonTexture/ColonTexture.py`` loaded and driven as Slicer does, under each supported release's own layers.

The harness (:mod:`slicer_harness`) puts Slicer 5.8.1's, 5.10.0's or 5.12.0's ``ScriptedLoadableModule``,
``parameterNodeWrapper`` and ``i18n`` (read in place from ``../shared/slicer-python``) over
``slicer-core``'s real MRML, with stand-ins only for Qt, CTK, the qMRML widgets and ``slicer.app``.
Each test is what a user does in the panel: open it, choose inputs, Apply, Export, Cancel, close the
scene, save and reload it, run the module's own self-test.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

slicer = pytest.importorskip("slicer", reason="slicer-core (Slicer's MRML libraries as a wheel) is not installed")
vtk = pytest.importorskip("vtk")

from conftest import REAL_COLON, REPO, SHARED  # noqa: E402

LAYERS = SHARED / "slicer-python"
MODULE = REPO / "ColonTexture" / "ColonTexture.py"

if not LAYERS.is_dir():
    pytest.skip(
        f"Slicer's Python layers not found at {LAYERS} (needs ../shared beside the repository)", allow_module_level=True
    )

from slicer_harness import RELEASES, SlicerApplication, ctk, qt  # noqa: E402

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0])
# VTKObservationMixin's warning: an observer removed twice means the panel's bookkeeping is off
pytestmark = pytest.mark.filterwarnings("error:does not have observer")


@pytest.fixture(params=RELEASES)
def app(request):
    with SlicerApplication(request.param, LAYERS) as application:
        application.load_module(MODULE)
        application.startup_completed()
        yield application
        assert application.slot_errors() == [], "a slot raised:\n" + "\n".join(application.slot_errors())


@pytest.fixture(scope="module")
def tube():
    from ColonTextureLib.synthetic import phantoms

    return phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))


def add_labelmap(app, array: np.ndarray, geometry, name: str):
    ijk_to_ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ geometry.affine()
    return slicer.util.addVolumeFromArray(
        array.astype(np.uint8), ijkToRAS=ijk_to_ras, name=name, nodeClassName="vtkMRMLLabelMapVolumeNode"
    )


def add_points(points_lps, name: str = "ColonPoints"):
    node = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", name)
    for point in points_lps:
        node.AddControlPoint(vtk.vtkVector3d(*(LPS_TO_RAS @ np.asarray(point, float))))
    return node


def tube_inputs(app, tube):
    volume = add_labelmap(app, tube.mask, tube.geometry, "tube")
    points = add_points([tube.truth["rectum_lps"], tube.truth["caecum_lps"]])
    return volume, points


def apply(app, widget) -> float:
    """Press Apply and run the event loop until the run has ended; the longest turn of the loop (s)."""
    assert widget.ui.applyButton.enabled, widget.ui.applyButton.toolTip
    widget.ui.applyButton.click()
    return app.app.run_until(lambda: not widget._running)


def test_the_module_registers_as_slicer_lists_it(app):
    module = app.modules["ColonTexture"]
    assert module.title == "Colon Texture"
    assert module.categories == ["Surface Models"]
    assert module.helpText and module.acknowledgementText and module.contributors
    assert Path(module.icon.path).name == "ColonTexture.png" and Path(module.icon.path).is_file()
    assert slicer.modules.colontexture is module
    assert callable(slicer.selfTests["ColonTexture"])


def test_the_panel_opens_with_a_parameter_node_bound_to_its_widgets(app):
    widget = app.open_module("ColonTexture")
    node = widget._parameterNode
    assert node is not None, "the panel has no parameter node"
    assert node.parameterNode.GetAttribute("ModuleName") == "ColonTexture"
    ui = widget.ui
    assert type(ui.decimationSlider) is ctk.ctkSliderWidget and type(ui.positionComboBox) is qt.QComboBox
    # the defaults reach the widgets, and the wrapper's ranges and choices replace the .ui's
    assert ui.decimationSlider.value == pytest.approx(node.decimation)
    assert ui.decimationSlider.maximum == pytest.approx(0.95)
    assert ui.smoothingSpinBox.value == node.smoothingIterations
    assert ui.positionComboBox.currentText == node.position == "supine"
    assert ui.textureComboBox.itemText(0) == "mucosa" and ui.textureComboBox.count() >= 2
    assert ui.extendEndsCheckBox.checked is True and ui.bakeNormalMapCheckBox.checked is False
    # the GUI writes the node ...
    ui.decimationSlider.value = 0.5
    ui.positionComboBox.currentText = "prone"
    ui.bakeNormalMapCheckBox.checked = True
    ui.smoothingSpinBox.value = 7
    assert (node.decimation, node.position, node.bakeNormalMap, node.smoothingIterations) == (0.5, "prone", True, 7)
    # ... and the node writes the GUI
    node.interpolationCutoffMm = 3.5
    node.texture = "checker"
    node.extendEnds = False
    assert ui.cutoffSlider.value == pytest.approx(3.5)
    assert ui.textureComboBox.currentText == "checker" and ui.extendEndsCheckBox.checked is False


# the panel's numeric fields, their widgets and the library parameters they set
LIBRARY_FIELDS = {
    "decimation": ("decimationSlider", "decimation"),
    "interpolationCutoffMm": ("cutoffSlider", "interpolation_cutoff_mm"),
    "smoothingIterations": ("smoothingSpinBox", "smoothing_iterations"),
    "laplaceTolerance": ("toleranceSpinBox", "laplace_tolerance"),
    "airThresholdHu": ("airThresholdSlider", "air_threshold_hu"),
    "fluidThresholdHu": ("fluidThresholdSlider", "fluid_threshold_hu"),
}


def test_the_panels_defaults_and_ranges_are_the_librarys(app):
    from ColonTextureLib.parameters import default, gui_range

    widget = app.open_module("ColonTexture")
    node = widget._parameterNode
    for field, (name, library) in LIBRARY_FIELDS.items():
        control = getattr(widget.ui, name)
        assert getattr(node, field) == pytest.approx(default(library)), field
        assert (control.minimum, control.maximum) == pytest.approx(gui_range(library)), field
        assert control.value == pytest.approx(default(library)), field
    assert node.extendEnds is default("extend_ends")
    import inspect

    process = inspect.signature(app.modules["ColonTexture"].python_module.ColonTextureLogic.process).parameters
    for field in (*LIBRARY_FIELDS, "extendEnds"):
        assert process[field].default is None, f"the Logic's {field} default is not the library's"


def test_every_node_field_writes_none_and_a_node_and_reads_them_back(app):
    widget = app.open_module("ColonTexture")
    node = widget._parameterNode
    kinds = {
        "inputNode": ("vtkMRMLLabelMapVolumeNode", "vtkMRMLScalarVolumeNode", "vtkMRMLSegmentationNode"),
        "pointsNode": ("vtkMRMLMarkupsFiducialNode",),
        "outputModel": ("vtkMRMLModelNode",),
        "outputCentreline": ("vtkMRMLMarkupsCurveNode",),
        "outputSegmentation": ("vtkMRMLSegmentationNode",),
    }
    for field, classes in kinds.items():
        for kind in classes:
            value = slicer.mrmlScene.AddNewNodeByClass(kind)
            setattr(node, field, value)
            assert getattr(node, field) is value, (field, kind)
            setattr(node, field, None)
            assert getattr(node, field) is None, field


def test_apply_waits_for_an_input_and_the_selector_offers_it(app, tube):
    widget = app.open_module("ColonTexture")
    assert not widget.ui.applyButton.enabled
    volume, _ = tube_inputs(app, tube)
    # the input selector lists no "None": the first volume is chosen, as in Slicer
    assert widget.ui.inputSelector.currentNode() is volume
    assert widget._parameterNode.inputNode is volume
    assert widget.ui.applyButton.enabled
    slicer.mrmlScene.RemoveNode(volume)
    assert widget._parameterNode.inputNode is None and not widget.ui.applyButton.enabled


def test_apply_textures_the_phantom_and_export_writes_the_run(app, tube, tmp_path):
    widget = app.open_module("ColonTexture")
    _, points = tube_inputs(app, tube)
    widget.ui.pointsSelector.setCurrentNode(points)
    widget._parameterNode.texture = "checker"
    apply(app, widget)
    node = widget._parameterNode
    model = node.outputModel
    assert model is not None and widget.ui.outputModelSelector.currentNode() is model
    polydata = model.GetPolyData()
    assert polydata.GetPointData().GetTCoords() is not None and polydata.GetNumberOfPoints() > 1000
    assert node.outputCentreline.GetNumberOfControlPoints() > 10
    assert widget.ui.statusLabel.text.startswith("Done")
    assert app.app.cursor_overrides == 0 and qt.QProgressDialog.opened == []
    assert widget.ui.exportButton.enabled and widget.ui.unfoldButton.enabled and widget.ui.applyButton.enabled

    widget.ui.exportDirectory.currentPath = str(tmp_path)
    widget.ui.exportObjCheckBox.checked = True
    widget.ui.exportButton.click()
    for name in ("colon.vtp", "centreline.vtp", "colon.glb", "colon.obj", "report.json"):
        assert (tmp_path / name).is_file() and (tmp_path / name).stat().st_size > 0, name
    assert "colon.vtp" in widget.ui.statusLabel.text
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["counts"]["vertices"] == polydata.GetNumberOfPoints()


def test_progress_of_a_mask_input_reaches_the_end(app, tube):
    widget = app.open_module("ColonTexture")
    tube_inputs(app, tube)
    dialogs = []
    app.app.process_events_hooks.append(
        lambda: dialogs.extend(d for d in qt.QProgressDialog.opened if d not in dialogs)
    )
    apply(app, widget)
    (dialog,) = dialogs
    assert dialog.values[-1] == dialog.maximum, (dialog.values[-5:], dialog.maximum)
    assert not any("segment" in label for label in dialog.labels)


def test_a_run_with_warnings_does_not_say_done_and_lists_them(app, tube):
    widget = app.open_module("ColonTexture")
    volume = add_labelmap(app, tube.mask, tube.geometry, "tube")
    midline = np.asarray(tube.truth["centreline_lps"])
    close_together = add_points([midline[int(0.45 * len(midline))], midline[int(0.55 * len(midline))]])
    widget.ui.inputSelector.setCurrentNode(volume)
    widget.ui.pointsSelector.setCurrentNode(close_together)
    apply(app, widget)
    report = widget._parameterNode.outputModel.GetAttribute("ColonTexture.Report")
    warnings = json.loads(report)["warnings"]
    text = widget.ui.statusLabel.text
    assert warnings and not text.startswith("Done"), text
    assert text.startswith(f"Finished with {len(warnings)} warning(s)")
    for warning in warnings:
        assert warning["message"] in text


def test_cancel_stops_the_run_and_leaves_the_scene_as_it_was(app, tube):
    widget = app.open_module("ColonTexture")
    tube_inputs(app, tube)
    before = slicer.mrmlScene.GetNumberOfNodes()
    pressed = []

    def press_cancel_during_the_centreline():
        for dialog in qt.QProgressDialog.opened:
            if "centreline" in dialog.labelText and not dialog.wasCanceled:
                dialog.cancel()
                pressed.append(dialog.labelText)

    app.app.process_events_hooks.append(press_cancel_during_the_centreline)
    apply(app, widget)
    assert pressed, "no progress reached the centreline stage"
    assert widget.ui.statusLabel.text.startswith("Cancelled")
    assert slicer.mrmlScene.GetNumberOfNodes() == before
    assert widget._parameterNode.outputModel is None and widget.ui.applyButton.enabled
    assert qt.QProgressDialog.opened == [] and app.app.cursor_overrides == 0


def test_progress_arrives_during_the_run(app, tube):
    widget = app.open_module("ColonTexture")
    tube_inputs(app, tube)
    seen = []
    app.app.process_events_hooks.append(lambda: seen.extend((d.labelText, d.value) for d in qt.QProgressDialog.opened))
    apply(app, widget)
    stages = [label for label, _ in seen]
    assert any("centreline" in label for label in stages) and any("texture" in label for label in stages)
    values = [value for _, value in seen]
    assert values == sorted(values), "progress went backwards"


def test_closing_the_scene_gives_a_fresh_parameter_node_and_the_panel_still_works(app, tube):
    widget = app.open_module("ColonTexture")
    tube_inputs(app, tube)
    widget._parameterNode.decimation = 0.5
    app.close_scene()  # the singleton parameter node stays, reset, as in Slicer
    node = widget._parameterNode
    assert node is not None and node.parameterNode.GetAttribute("ModuleName") == "ColonTexture"
    assert node.decimation == pytest.approx(0.75) and widget.ui.decimationSlider.value == pytest.approx(0.75)
    assert node.inputNode is None and not widget.ui.applyButton.enabled
    tube_inputs(app, tube)
    assert widget.ui.applyButton.enabled
    widget.ui.decimationSlider.value = 0.6
    assert node.decimation == pytest.approx(0.6)


def test_leaving_and_entering_the_module_keeps_the_parameters_and_one_binding(app, tube):
    widget = app.open_module("ColonTexture")
    volume, points = tube_inputs(app, tube)
    values = _set_non_defaults(widget, volume, points)
    for _ in range(2):
        app.leave_module("ColonTexture")
        app.open_module("ColonTexture")
    _check_restored(widget, values)
    # one binding: a change in the GUI is written once, to the node the panel shows
    writes = []
    widget._parameterNode.parameterNode.AddObserver(vtk.vtkCommand.ModifiedEvent, lambda *a: writes.append(1))
    widget.ui.smoothingSpinBox.value = 33
    assert widget._parameterNode.smoothingIterations == 33 and len(writes) == 1


def test_internal_volumes_stay_out_of_the_input_selector(app, tube):
    widget = app.open_module("ColonTexture")
    volume, points = tube_inputs(app, tube)
    widget.ui.pointsSelector.setCurrentNode(points)
    apply(app, widget)
    widget.ui.unfoldButton.click()
    assert widget._dissection is not None and widget.ui.jumpButton.enabled
    assert widget.ui.inputSelector.nodes() == [volume], [n.GetName() for n in widget.ui.inputSelector.nodes()]
    assert slicer.mrmlScene.GetNumberOfNodesByClass("vtkMRMLVectorVolumeNode") >= 1  # the textures exist, hidden


def test_closing_the_scene_ends_the_dissection_view(app, tube):
    widget = app.open_module("ColonTexture")
    _, points = tube_inputs(app, tube)
    widget.ui.pointsSelector.setCurrentNode(points)
    apply(app, widget)
    widget.ui.unfoldButton.click()
    dissection = widget._dissection
    assert dissection._observers
    app.close_scene()
    assert widget._dissection is None and dissection._observers == []
    assert not widget.ui.jumpButton.enabled and widget.ui.dissectionPlaceWidget.currentNode() is None
    tube_inputs(app, tube)  # and the panel works on in the new scene
    apply(app, widget)
    assert widget.ui.statusLabel.text.startswith(("Done", "Finished"))


def _set_non_defaults(widget, volume, points) -> dict:
    node = widget._parameterNode
    values = {
        "inputNode": volume,
        "pointsNode": points,
        "position": "prone",
        "decimation": 0.5,
        "interpolationCutoffMm": 3.0,
        "smoothingIterations": 12,
        "laplaceTolerance": 1e-5,
        "airThresholdHu": -700.0,
        "fluidThresholdHu": 300.0,
        "extendEnds": False,
        "texture": "strips",
        "bakeNormalMap": True,
        "segmentId": "",
    }
    for name, value in values.items():
        setattr(node, name, value)
    return values


def _check_restored(widget, values) -> None:
    node = widget._parameterNode
    for name, value in values.items():
        got = getattr(node, name)
        if isinstance(value, slicer.vtkMRMLNode):
            assert got is not None and got.GetName() == value.GetName(), name
            assert got.GetClassName() == value.GetClassName(), name
        else:
            assert got == pytest.approx(value) if isinstance(value, float) else got == value, name
    assert widget.ui.positionComboBox.currentText == "prone" and widget.ui.textureComboBox.currentText == "strips"
    assert widget.ui.decimationSlider.value == pytest.approx(0.5) and widget.ui.bakeNormalMapCheckBox.checked
    assert widget.ui.inputSelector.currentNode() is node.inputNode


def test_the_parameter_node_survives_mrb_save_and_reload(app, tube, tmp_path):
    widget = app.open_module("ColonTexture")
    volume, points = tube_inputs(app, tube)
    values = _set_non_defaults(widget, volume, points)
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    assert app.application_logic.SaveSceneToSlicerDataBundleDirectory(str(bundle), None)
    assert app.application_logic.Zip(str(tmp_path / "scene.mrb"), str(bundle))
    app.close_scene()
    assert widget._parameterNode.position == "supine"
    (tmp_path / "unpacked").mkdir()
    assert app.application_logic.OpenSlicerDataBundle(str(tmp_path / "scene.mrb"), str(tmp_path / "unpacked"))
    _check_restored(widget, values)


def test_the_parameter_node_survives_mrml_save_and_reload(app, tube, tmp_path):
    widget = app.open_module("ColonTexture")
    volume, points = tube_inputs(app, tube)
    values = _set_non_defaults(widget, volume, points)
    scene_file = tmp_path / "scene.mrml"
    slicer.mrmlScene.SetURL(str(scene_file))
    assert slicer.mrmlScene.Commit()
    app.close_scene()
    slicer.mrmlScene.SetURL(str(scene_file))
    assert slicer.mrmlScene.Import()
    _check_restored(widget, values)


def test_the_modules_own_self_test_passes(app):
    app.open_module("ColonTexture")
    slicer.selfTests["ColonTexture"](msec=0)


def test_the_harness_catches_a_node_union_without_none(app, tmp_path):
    """The fault that kept the panel closed in every release: this harness fails on it."""
    source = MODULE.read_text().replace(
        "Union[vtkMRMLScalarVolumeNode, vtkMRMLSegmentationNode, None]",
        "Union[vtkMRMLScalarVolumeNode, vtkMRMLSegmentationNode]",
    )
    assert "vtkMRMLSegmentationNode]\n" in source
    broken = tmp_path / "ColonTextureBroken" / "ColonTexture.py"
    broken.parent.mkdir()
    broken.write_text(source)
    (broken.parent / "Resources").symlink_to(MODULE.parent / "Resources")
    app.modules.pop("ColonTexture")
    app.load_module(broken)
    with pytest.raises(TypeError, match="Unable to write value 'None'"):
        app.open_module("ColonTexture")


@pytest.mark.real_data
def test_apply_on_the_real_colon_given_as_a_segmentation(app, tmp_path):
    if not (REAL_COLON / "mask.nrrd").is_file():
        pytest.skip(f"real colon data not found at {REAL_COLON} (needs ../shared beside the repository)")
    path = json.loads((REAL_COLON / "path.json").read_text())
    reference = np.asarray(path["points"], float)
    landmarks = path["landmarks"]
    widget = app.open_module("ColonTexture")
    segmentation = _real_colon_segmentation(app)
    points = add_points([reference[0], reference[(landmarks["ICVc"] + landmarks["AO"]) // 2]])
    widget.ui.inputSelector.setCurrentNode(segmentation)
    widget.ui.pointsSelector.setCurrentNode(points)
    assert widget._parameterNode.inputNode is segmentation
    apply(app, widget)
    assert widget.ui.statusLabel.text.startswith("Done"), widget.ui.statusLabel.text
    model = widget._parameterNode.outputModel
    polydata = model.GetPolyData()
    assert polydata.GetPointData().GetTCoords() is not None
    curve = widget._parameterNode.outputCentreline
    length = curve.GetCurveLengthWorld()
    midline = reference[: (landmarks["ICVc"] + landmarks["AO"]) // 2 + 1]
    reference_length = float(np.linalg.norm(np.diff(midline, axis=0), axis=1).sum())
    assert 0.85 * reference_length < length < 1.15 * reference_length
    widget.ui.exportDirectory.currentPath = str(tmp_path)
    widget.ui.exportGlbCheckBox.checked = False
    widget.ui.exportButton.click()
    report = json.loads((tmp_path / "report.json").read_text())
    triangles = report["counts"]["triangles"]
    assert report["quality"]["folded_triangles"] <= 0.001 * triangles
    assert report["quality"]["tears"] <= 0.001 * 1.5 * triangles


def _real_colon_segmentation(app):
    """The shared real colon as Segment Editor leaves a segment: its labelmap cropped to the segment's box."""
    labelmap = app.logics["Volumes"].AddArchetypeVolume(str(REAL_COLON / "mask.nrrd"), "colon labels", 1)
    segmentation = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLSegmentationNode", "Segmentation")
    assert slicer.vtkSlicerSegmentationsModuleLogic.ImportLabelmapToSegmentationNode(labelmap, segmentation)
    slicer.mrmlScene.RemoveNode(labelmap)
    return segmentation


@pytest.mark.real_data
def test_automatic_endpoints_on_a_cropped_real_colon_segmentation(app):
    if not (REAL_COLON / "mask.nrrd").is_file():
        pytest.skip(f"real colon data not found at {REAL_COLON} (needs ../shared beside the repository)")
    path = json.loads((REAL_COLON / "path.json").read_text())
    reference = np.asarray(path["points"], float)
    landmarks = path["landmarks"]
    widget = app.open_module("ColonTexture")
    segmentation = _real_colon_segmentation(app)
    widget.ui.inputSelector.setCurrentNode(segmentation)
    widget.ui.endpointsButton.click()
    points = widget._parameterNode.pointsNode
    assert points is not None and points.GetNumberOfControlPoints() == 2
    placed = [LPS_TO_RAS @ np.asarray(points.GetNthControlPointPositionWorld(i)) for i in range(2)]
    rectum, caecum = reference[0], reference[(landmarks["ICVc"] + landmarks["AO"]) // 2]
    assert np.linalg.norm(placed[0] - rectum) < 20.0, placed[0]
    assert np.linalg.norm(placed[1] - caecum) < 20.0, placed[1]


def test_a_format_whose_package_is_declined_fails_alone(app, tube, tmp_path):
    widget = app.open_module("ColonTexture")
    _, points = tube_inputs(app, tube)
    widget.ui.pointsSelector.setCurrentNode(points)
    apply(app, widget)
    # the glb export needs a package this Python lacks, and the user declines to install it
    requirements = tmp_path / "requirements.txt"
    requirements.write_text("colontexture-absent-package>=1  # for: glb\n")
    widget.logic.requirementsPath = lambda: str(requirements)
    app.app.testing = False  # so that the confirmation is asked (testing mode never installs)
    qt.QMessageBox.answer = qt.QMessageBox.Cancel
    out = tmp_path / "export"
    widget.ui.exportDirectory.currentPath = str(out)
    widget.ui.exportObjCheckBox.checked = True
    widget.ui.exportButton.click()
    for name in ("colon.vtp", "centreline.vtp", "colon.obj", "report.json"):
        assert (out / name).is_file(), name
    assert not (out / "colon.glb").exists()
    status = widget.ui.statusLabel.text
    assert "not written: colon.glb" in status and "colontexture-absent-package" in status and "colon.vtp" in status
    assert any("Install" in text or "install" in text for text in qt.QMessageBox.shown), qt.QMessageBox.shown


def test_the_run_is_a_child_process_that_ends_with_the_module(app, tube):
    import time

    widget = app.open_module("ColonTexture")
    tube_inputs(app, tube)
    models = slicer.mrmlScene.GetNumberOfNodesByClass("vtkMRMLModelNode")
    widget.ui.applyButton.click()
    run = widget._run
    app.app.run_until(lambda: run.process is not None, timeout_s=60)
    assert Path(run.process.args[0]).name == "PythonSlicer" and "ColonTextureLib.slicer.worker" in run.process.args
    app.app.moduleManager().moduleAboutToBeUnloaded.emit("ColonTexture")  # the module (or Slicer) closes
    deadline = time.perf_counter() + 5.0
    while run.process.poll() is None and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert run.process.poll() is not None, "the child outlived the module"
    assert widget._run is None and not widget._running
    assert slicer.mrmlScene.GetNumberOfNodesByClass("vtkMRMLModelNode") == models


def test_apply_with_the_normal_map_keeps_it_with_the_model(app, tube):
    from ColonTextureLib import mrml

    widget = app.open_module("ColonTexture")
    _, points = tube_inputs(app, tube)
    widget.ui.pointsSelector.setCurrentNode(points)
    widget.ui.bakeNormalMapCheckBox.checked = True
    apply(app, widget)
    model = widget._parameterNode.outputModel
    normals = mrml.normal_map_of(model)
    assert normals is not None and normals.ndim == 3 and normals.shape[2] == 3
    report = json.loads(model.GetAttribute("ColonTexture.Report"))
    assert report["normal_map"]["hit_fraction"] > 0.9
