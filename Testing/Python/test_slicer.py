"""The MRML layer and the Slicer module, against Slicer's real MRML classes (the slicer-core wheel)."""

from __future__ import annotations

import ast
import json
import py_compile
import re
import subprocess
import sys
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np
import pytest

slicer = pytest.importorskip("slicer", reason="slicer-core (Slicer's MRML libraries as a wheel) is not installed")
vtk = pytest.importorskip("vtk")

from conftest import REPO  # noqa: E402
from slicer_harness import make_scene  # noqa: E402
from vtk.util import numpy_support  # noqa: E402

from ColonTextureLib import mrml  # noqa: E402
from ColonTextureLib.synthetic import phantoms  # noqa: E402

MODULE = REPO / "ColonTexture" / "ColonTexture.py"
UI = REPO / "ColonTexture" / "Resources" / "UI" / "ColonTexture.ui"
EXECUTABLE = Path(sys.executable).parent / "colontexture"


class Scene:
    """A scene with the application logic and the Volumes, Markups and Segmentations module logics."""

    def __init__(self) -> None:
        self.scene, self.app, self.logics = make_scene()


def rotation(angle_deg: float, axis) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    angle = np.radians(angle_deg)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@pytest.fixture(scope="module")
def tube():
    """A tube phantom on a rotated, anisotropic grid: IJKToRAS is far from the identity."""
    return phantoms.tube_phantom(spacing=(1.3, 1.1, 1.6), direction=rotation(25, (1, 2, 3)))


def add_volume(scene, array: np.ndarray, geometry, name: str, kind: str = "vtkMRMLLabelMapVolumeNode"):
    image = vtk.vtkImageData()
    image.SetDimensions(array.shape[2], array.shape[1], array.shape[0])
    image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(np.ascontiguousarray(array).ravel(), deep=True))
    node = scene.AddNewNodeByClass(kind, name)
    node.SetAndObserveImageData(image)
    matrix = vtk.vtkMatrix4x4()
    ijk_to_ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ geometry.affine()
    for i in range(4):
        for j in range(4):
            matrix.SetElement(i, j, ijk_to_ras[i, j])
    node.SetIJKToRASMatrix(matrix)
    return node


def add_points(scene, points_lps):
    node = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "endpoints")
    for point in points_lps:
        node.AddControlPoint(vtk.vtkVector3d(*(mrml.LPS_TO_RAS @ np.asarray(point))))
    return node


@pytest.fixture(scope="module")
def textured(tube, tmp_path_factory):
    world = Scene()
    volume = add_volume(world.scene, tube.mask, tube.geometry, "tube")
    points = add_points(world.scene, [tube.truth["rectum_lps"], tube.truth["caecum_lps"]])
    outputs = mrml.texture_colon(world.scene, volume, points, texture="checker")
    return world, volume, points, outputs, tmp_path_factory.mktemp("slicer")


def test_volume_geometry_reaches_lps(tube):
    world = Scene()
    volume = add_volume(world.scene, tube.mask, tube.geometry, "tube")
    array, geometry = mrml.volume_to_image(volume)
    assert np.array_equal(array, tube.mask)
    assert np.allclose(geometry.affine(), tube.geometry.affine(), atol=1e-9)


def test_markups_come_back_in_lps(tube):
    world = Scene()
    points = add_points(world.scene, [tube.truth["rectum_lps"]])
    assert np.allclose(mrml.markups_points_lps(points)[0], tube.truth["rectum_lps"])


def test_model_node_carries_the_texture_coordinates(textured):
    _, _, _, outputs, _ = textured
    polydata = outputs["model"].GetPolyData()
    tcoords = polydata.GetPointData().GetTCoords()
    assert tcoords is not None and tcoords.GetName() == "TextureCoordinates" and tcoords.GetNumberOfComponents() == 2
    for name in ("U1", "U2", "Normals", "Tangents"):
        assert polydata.GetPointData().GetArray(name) is not None
    assert outputs["model"].GetDisplayNode().GetTextureImageDataConnection() is not None
    assert outputs["curve"].GetNumberOfControlPoints() > 10


def test_model_points_are_the_cli_output_mirrored_to_ras(textured, tube, tmp_path):
    _, _, _, outputs, _ = textured
    path, _ = phantoms.write_phantom(tube, tmp_path / "tube.nrrd")
    out = tmp_path / "cli"
    subprocess.run(
        [
            str(EXECUTABLE),
            "run",
            str(path),
            "--mask",
            "--out",
            str(out),
            "--quiet",
            "--rectum",
            *map(str, tube.truth["rectum_lps"]),
            "--caecum",
            *map(str, tube.truth["caecum_lps"]),
        ],
        check=True,
    )
    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(out / "colon.vtp"))
    reader.Update()
    cli = numpy_support.vtk_to_numpy(reader.GetOutput().GetPoints().GetData())
    ras = numpy_support.vtk_to_numpy(outputs["model"].GetPolyData().GetPoints().GetData())
    assert ras.shape == cli.shape
    assert np.allclose(ras, cli @ mrml.LPS_TO_RAS.T, atol=1e-4)
    cli_uv = numpy_support.vtk_to_numpy(reader.GetOutput().GetPointData().GetTCoords())
    scene_uv = numpy_support.vtk_to_numpy(outputs["model"].GetPolyData().GetPointData().GetTCoords())
    assert np.allclose(scene_uv, cli_uv, atol=1e-6)


def test_model_saves_to_vtp_through_its_storage_node(textured):
    _, _, _, outputs, folder = textured
    model = outputs["model"]
    storage = model.GetStorageNode()
    storage.SetFileName(str(folder / "saved.vtp"))
    assert storage.WriteData(model)
    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(folder / "saved.vtp"))
    reader.Update()
    saved = reader.GetOutput()
    assert saved.GetPointData().GetArray("TextureCoordinates") is not None
    # Slicer writes models in LPS: the file matches the library's own output
    ras = numpy_support.vtk_to_numpy(model.GetPolyData().GetPoints().GetData())
    assert np.allclose(numpy_support.vtk_to_numpy(saved.GetPoints().GetData()), ras @ mrml.LPS_TO_RAS.T, atol=1e-4)


def test_mrb_round_trip_keeps_tcoords_and_reattaches_textures(textured):
    world, _, _, outputs, folder = textured
    bundle = folder / "bundle"
    bundle.mkdir()
    assert world.app.SaveSceneToSlicerDataBundleDirectory(str(bundle), None)
    mrb = folder / "scene.mrb"
    assert world.app.Zip(str(mrb), str(bundle))
    loaded = Scene()
    unpacked = folder / "unpacked"
    unpacked.mkdir()
    assert loaded.app.OpenSlicerDataBundle(str(mrb), str(unpacked))
    name = outputs["model"].GetName()
    model = loaded.scene.GetFirstNodeByName(name)
    assert model is not None
    before = numpy_support.vtk_to_numpy(outputs["model"].GetPolyData().GetPointData().GetArray("TextureCoordinates"))
    after = numpy_support.vtk_to_numpy(model.GetPolyData().GetPointData().GetArray("TextureCoordinates"))
    assert np.allclose(before, after, atol=1e-6)
    assert model.GetDisplayNode().GetTextureImageDataConnection() is None  # Slicer does not save the connection
    assert mrml.reattach_textures(loaded.scene) == 1
    assert model.GetDisplayNode().GetTextureImageDataConnection() is not None


def test_export_back_to_lps_matches_the_library(textured):
    _, _, _, outputs, _ = textured
    lps = mrml.model_to_lps(outputs["model"])
    original = outputs["result"].surface
    assert np.allclose(
        numpy_support.vtk_to_numpy(lps.GetPoints().GetData()),
        numpy_support.vtk_to_numpy(original.GetPoints().GetData()),
        atol=1e-4,
    )
    assert lps.GetPointData().GetTCoords().GetName() == "TextureCoordinates"


def test_segmentation_node_input(tube):
    world = Scene()
    labelmap = add_volume(world.scene, tube.mask, tube.geometry, "tube labels")
    segmentation = world.scene.AddNewNodeByClass("vtkMRMLSegmentationNode", "colon segmentation")
    assert slicer.vtkSlicerSegmentationsModuleLogic.ImportLabelmapToSegmentationNode(labelmap, segmentation)
    array, geometry, mode = mrml.input_to_image(segmentation)
    assert mode == "mask"
    # the same lumen at the same place: compare voxel centres in LPS
    ours = geometry.zyx_to_lps(np.argwhere(array > 0))
    truth = tube.geometry.zyx_to_lps(np.argwhere(tube.mask > 0))
    assert len(ours) == len(truth)
    assert np.allclose(np.sort(ours, axis=0), np.sort(truth, axis=0), atol=1e-3)


def test_input_errors_are_clear():
    from ColonTextureLib.errors import InputError

    with pytest.raises(InputError, match="select an input"):
        mrml.input_to_image(None)


def two_segments(world, tube, names=("other", "colon")):
    """A segmentation as Segment Editor leaves it: a small ``other`` segment first, then the colon."""
    segmentation = world.scene.AddNewNodeByClass("vtkMRMLSegmentationNode", "Segmentation")
    other = np.zeros_like(tube.mask)
    other[2:5, 2:5, 2:5] = 1  # 27 voxels
    for name, mask in zip(names, (other, tube.mask)):
        labelmap = add_volume(world.scene, mask.astype(np.uint8), tube.geometry, f"{name} labels")
        before = segmentation.GetSegmentation().GetNumberOfSegments()
        assert slicer.vtkSlicerSegmentationsModuleLogic.ImportLabelmapToSegmentationNode(labelmap, segmentation)
        segment = segmentation.GetSegmentation().GetNthSegment(before)
        segment.SetName(name)
        world.scene.RemoveNode(labelmap)
    return segmentation


def test_the_colon_segment_is_chosen_by_name(tube):
    world = Scene()
    segmentation = two_segments(world, tube)
    colon_id = segmentation.GetSegmentation().GetSegmentIdBySegmentName("colon")
    assert mrml.colon_segment_id(segmentation) == colon_id
    array, _, mode = mrml.input_to_image(segmentation)
    assert mode == "mask" and int(array.sum()) == int((tube.mask > 0).sum())
    other_id = segmentation.GetSegmentation().GetSegmentIdBySegmentName("other")
    assert int(mrml.segmentation_to_mask(segmentation, other_id)[0].sum()) == 27
    points = add_points(world.scene, [tube.truth["rectum_lps"], tube.truth["caecum_lps"]])
    outputs = mrml.texture_colon(world.scene, segmentation, points, texture="checker")
    assert outputs["report"]["quality"]["tears"] == 0
    assert outputs["result"].surface.GetNumberOfPoints() > 1000


def test_an_ambiguous_segmentation_is_refused_with_its_segments_listed(tube):
    from ColonTextureLib.errors import InputError

    world = Scene()
    segmentation = two_segments(world, tube, names=("other", "lumen"))
    with pytest.raises(InputError, match=r"2 segments \('other', 'lumen'\).*choose the colon segment") as error:
        mrml.input_to_image(segmentation)
    assert "\n" not in str(error.value)
    with pytest.raises(InputError, match="no segment 'nope'"):
        mrml.segmentation_to_mask(segmentation, "nope")


def test_cancel_stops_the_run_and_leaves_nothing_in_the_scene(tube):
    from ColonTextureLib.errors import CancelledError

    world = Scene()
    volume = add_volume(world.scene, tube.mask, tube.geometry, "tube")
    seen = []
    before = world.scene.GetNumberOfNodes()

    def progress(stage, fraction):
        seen.append((stage, fraction))

    def cancel():
        return any(stage == "centreline" for stage, _ in seen)  # the user pressed Cancel during the centreline

    with pytest.raises(CancelledError, match="cancelled"):
        mrml.texture_colon(world.scene, volume, None, progress=progress, cancel=cancel)
    assert world.scene.GetNumberOfNodes() == before
    for kind in ("vtkMRMLModelNode", "vtkMRMLMarkupsCurveNode", "vtkMRMLVectorVolumeNode", "vtkMRMLSegmentationNode"):
        assert world.scene.GetNumberOfNodesByClass(kind) == 0, kind
    from ColonTextureLib.pipeline import STAGES

    stages = {stage for stage, _ in seen}
    assert "centreline" in stages
    assert stages <= set(STAGES[: STAGES.index("centreline") + 1])  # it stopped at the next check, not at the end


def test_automatic_endpoints_are_the_two_ends_of_the_tube(tube):
    world = Scene()
    volume = add_volume(world.scene, tube.mask, tube.geometry, "tube")
    points = mrml.add_automatic_endpoints(world.scene, volume)
    rectum, caecum = mrml.markups_points_lps(points)
    assert points.GetNthControlPointLabel(0) == "rectum" and points.GetNumberOfControlPoints() == 2
    ends = sorted([tube.truth["rectum_lps"], tube.truth["caecum_lps"]], key=lambda p: p[2])
    assert np.linalg.norm(rectum - ends[0]) < 25.0 and np.linalg.norm(caecum - ends[1]) < 25.0


def test_export_writes_what_the_cli_writes(textured):
    _, _, _, outputs, folder = textured
    pytest.importorskip("pygltflib")
    from ColonTextureLib.report import Report

    out = folder / "export"
    written = mrml.export_run(outputs["model"], out, ("vtp", "glb", "obj"), texture="checker")
    names = {path.name for path in written}
    assert {"colon.vtp", "centreline.vtp", "colon.glb", "colon.obj", "report.json"} <= names
    assert written[-1].name == "report.json"
    report = Report.read(out)
    assert {"colon.vtp", "centreline.vtp", "colon.glb", "colon.obj"} <= set(report.outputs)
    assert report["centreline_length_mm"] == pytest.approx(outputs["report"]["centreline_length_mm"])
    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(out / "centreline.vtp"))
    reader.Update()
    line = reader.GetOutput()
    original = outputs["result"].centreline_polydata
    assert np.allclose(
        numpy_support.vtk_to_numpy(line.GetPoints().GetData()),
        numpy_support.vtk_to_numpy(original.GetPoints().GetData()),
        atol=1e-4,
    )
    for name in ("ArcLength", "V", "Heading", "Up"):
        assert np.allclose(
            numpy_support.vtk_to_numpy(line.GetPointData().GetArray(name)),
            numpy_support.vtk_to_numpy(original.GetPointData().GetArray(name)),
            atol=1e-5,
        ), name


def test_ct_input_gives_an_editable_colon_segmentation_to_run_again_from():
    from ColonTextureLib.synthetic import ct_phantom

    phantom = ct_phantom.abdomen_phantom(size=(128, 128, 113), spacing=(2.8, 2.8, 4.0), seed=1)
    world = Scene()
    ct = add_volume(world.scene, phantom.mask, phantom.geometry, "CT", kind="vtkMRMLScalarVolumeNode")
    points = add_points(world.scene, [phantom.truth["rectum_lps"], phantom.truth["caecum_lps"]])
    outputs = mrml.texture_colon(world.scene, ct, points, texture="mucosa")
    segmentation = outputs["segmentation"]
    assert segmentation is not None and segmentation.GetName() == "Colon"
    assert segmentation.GetSegmentation().GetNumberOfSegments() == 1
    mask, _ = mrml.segmentation_to_mask(segmentation)
    assert int(mask.sum()) == int(outputs["result"].segmentation.sum())
    again = mrml.texture_colon(world.scene, segmentation, points, texture="mucosa")
    assert again["segmentation"] is None
    assert again["result"].surface.GetNumberOfPoints() > 0.8 * outputs["result"].surface.GetNumberOfPoints()


# --- the scripted module: byte-compiles, uses only names Slicer provides, matches its .ui -----------------
# Names the module takes from Slicer, as defined in Slicer's Base/Python/slicer sources
SLICER_NAMES = {
    "slicer.ScriptedLoadableModule": {
        "ScriptedLoadableModule",
        "ScriptedLoadableModuleWidget",
        "ScriptedLoadableModuleLogic",
        "ScriptedLoadableModuleTest",
    },
    "slicer.util": {
        "VTKObservationMixin",
        "loadUI",
        "childWidgetVariables",
        "tryWithErrorDisplay",
        "createProgressDialog",
        "addVolumeFromArray",
        "pip_install",
        "confirmOkCancelDisplay",
        "errorDisplay",
    },
    "slicer.i18n": {"tr", "translate"},
    "slicer.parameterNodeWrapper": {"parameterNodeWrapper", "WithinRange", "Choice"},
    "slicer": {
        "mrmlScene",
        "app",
        "util",
        "vtkMRMLMarkupsCurveNode",
        "vtkMRMLMarkupsFiducialNode",
        "vtkMRMLModelNode",
        "vtkMRMLScalarVolumeNode",
        "vtkMRMLSegmentationNode",
    },
}


def test_module_byte_compiles():
    py_compile.compile(str(MODULE), doraise=True)


def test_module_uses_only_names_slicer_provides():
    tree = ast.parse(MODULE.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("slicer"):
            for alias in node.names:
                assert alias.name in SLICER_NAMES.get(node.module, set()), f"from {node.module} import {alias.name}"
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "slicer":
            assert node.attr in SLICER_NAMES["slicer"], f"slicer.{node.attr}"
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Attribute)
            and isinstance(node.value.value, ast.Name)
            and node.value.value.id == "slicer"
            and node.value.attr == "util"
        ):
            assert node.attr in SLICER_NAMES["slicer.util"], f"slicer.util.{node.attr}"
    # the MRML classes it names exist in Slicer's libraries
    for name in SLICER_NAMES["slicer"]:
        if name.startswith("vtkMRML"):
            assert hasattr(slicer, name), name


def test_module_matches_its_ui():
    root = ElementTree.parse(UI).getroot()
    widgets = {w.get("name") for w in root.iter("widget")}
    used = set(re.findall(r"self\.ui\.(\w+)", MODULE.read_text()))
    assert used <= widgets, f"widgets missing from the .ui: {sorted(used - widgets)}"
    bound = {p.find("string").text for p in root.iter("property") if p.get("name") == "SlicerParameterName"}
    tree = ast.parse(MODULE.read_text())
    wrapper = next(n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == "ColonTextureParameterNode")
    fields = {n.target.id for n in wrapper.body if isinstance(n, ast.AnnAssign)}
    assert bound <= fields, f"parameters bound in the .ui but not in the parameter node: {sorted(bound - fields)}"
    assert {"inputNode", "pointsNode", "outputModel", "outputCentreline", "outputSegmentation"} <= bound
    assert "segmentId" in fields and "segmentSelector" in widgets and "endpointsButton" in widgets


def test_requirements_file_lists_only_what_an_action_needs_beyond_slicer():
    from ColonTextureLib import slicer_deps

    path = REPO / "ColonTexture" / "Resources" / "requirements.txt"
    assert slicer_deps.requirements_for(path, ()) == []  # texturing installs nothing
    assert [r.name for r in slicer_deps.requirements_for(path, ["glb"])] == ["pygltflib"]
    names = {r.name for r in slicer_deps.parse_requirements(path.read_text().splitlines())}
    assert names.isdisjoint({"pyamg", "tqdm", "numpy", "scipy", "vtk", "SimpleITK"})
    source = MODULE.read_text()
    assert "write_constraints" in source and "constraints=" in source and "pip_arguments" in source
    # no pip call runs at import time: none outside function bodies
    tree = ast.parse(source)
    inside_functions = {id(n) for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) for n in ast.walk(f)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and id(node) not in inside_functions:
            assert "pip_" not in ast.unparse(node.func), "nothing may be installed at import time"


def test_extension_files():
    cmake = (REPO / "CMakeLists.txt").read_text()
    for needle in (
        "project(ColonTexture)",
        "EXTENSION_HOMEPAGE",
        "EXTENSION_CATEGORY",
        "EXTENSION_CONTRIBUTORS",
        "EXTENSION_DESCRIPTION",
        "EXTENSION_ICONURL",
        "EXTENSION_SCREENSHOTURLS",
        'EXTENSION_DEPENDS "NA"',
        "EXTENSION_STATUS",
        "EXTENSION_LICENSE_FILE",
        "find_package(Slicer REQUIRED)",
        "include(${Slicer_USE_FILE})",
        "Slicer_EXTENSION_GENERATE_CONFIG",
        "Slicer_EXTENSION_CPACK",
    ):
        assert needle in cmake, needle
    module = (REPO / "ColonTexture" / "CMakeLists.txt").read_text()
    assert "WITH_GENERIC_TESTS" in module and "slicer_add_python_unittest" in module
    assert "WITH_SUBDIR" in (REPO / "ColonTextureLib" / "CMakeLists.txt").read_text()
    catalog = json.loads((REPO / "ColonTexture.json").read_text())
    assert catalog["scm_url"].endswith(".git") and catalog["category"]
