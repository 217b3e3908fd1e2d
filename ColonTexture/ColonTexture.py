"""ColonTexture: seam-free texture coordinates for colon surface models, in 3D Slicer.

Module / parameter node / Widget / Logic / Test, laid out like Slicer's scripted-module template.
The Logic only calls ``ColonTextureLib.mrml`` (all scene conversion) and the pipeline; it works
in batch without the GUI and raises on bad input.
"""

import logging
import os
from typing import Annotated, Optional, Union

import slicer
import vtk
from slicer import (
    vtkMRMLMarkupsCurveNode,
    vtkMRMLMarkupsFiducialNode,
    vtkMRMLModelNode,
    vtkMRMLScalarVolumeNode,
    vtkMRMLSegmentationNode,
)
from slicer.i18n import tr as _
from slicer.i18n import translate
from slicer.parameterNodeWrapper import Choice, WithinRange, parameterNodeWrapper
from slicer.ScriptedLoadableModule import (
    ScriptedLoadableModule,
    ScriptedLoadableModuleLogic,
    ScriptedLoadableModuleTest,
    ScriptedLoadableModuleWidget,
)
from slicer.util import VTKObservationMixin

from ColonTextureLib.outputs import USER_TEXTURES as TEXTURES  # numpy-free choice lists, no VTK import
from ColonTextureLib.position import POSITIONS

#
# ColonTexture
#


class ColonTexture(ScriptedLoadableModule):
    """Uses ScriptedLoadableModule base class, available at:
    https://github.com/Slicer/Slicer/blob/main/Base/Python/slicer/ScriptedLoadableModule.py
    """

    def __init__(self, parent):
        ScriptedLoadableModule.__init__(self, parent)
        self.parent.title = _("Colon Texture")
        self.parent.categories = [translate("qSlicerAbstractCoreModule", "Surface Models")]
        self.parent.dependencies = []
        self.parent.contributors = ["ColonTexture developers"]
        self.parent.helpText = _(
            "Turns a CT colonography scan, or a colon segmentation, into a smooth colon surface model whose "
            "texture coordinates run continuously along (V) and around (U) the colon with no seam, for "
            "colonoscopy simulation. Place the rectum (first point) and caecum (second point); further points "
            "are seeds for colons split by collapsed segments. "
            "Method: 'Texture coordinate generation of colonic surface meshes for surgical simulation' "
            "(centreline, Laplace correspondences, two textures with rotated U)."
        )
        self.parent.acknowledgementText = _(
            "Implements the method of the paper 'Texture coordinate generation of colonic surface meshes for "
            "surgical simulation'. Built on ITK, VTK and 3D Slicer."
        )


#
# ColonTextureParameterNode
#


@parameterNodeWrapper
class ColonTextureParameterNode:
    """The module's state, saved with the scene.

    inputNode - CT volume, label map or colon segmentation.
    pointsNode - rectum (1st point), caecum (2nd), seeds (further points).
    """

    inputNode: Union[vtkMRMLScalarVolumeNode, vtkMRMLSegmentationNode]
    pointsNode: vtkMRMLMarkupsFiducialNode
    position: Annotated[str, Choice(POSITIONS)] = "supine"
    decimation: Annotated[float, WithinRange(0.0, 0.95)] = 0.75
    interpolationCutoffMm: Annotated[float, WithinRange(0.5, 10.0)] = 2.0
    smoothingIterations: Annotated[int, WithinRange(0, 100)] = 20
    laplaceTolerance: Annotated[float, WithinRange(1e-8, 1e-2)] = 1e-4
    airThresholdHu: Annotated[float, WithinRange(-1000.0, -300.0)] = -800.0
    fluidThresholdHu: Annotated[float, WithinRange(50.0, 1500.0)] = 200.0
    extendEnds: bool = True
    texture: Annotated[str, Choice(TEXTURES)] = "mucosa"
    outputModel: vtkMRMLModelNode
    outputCentreline: vtkMRMLMarkupsCurveNode


#
# ColonTextureWidget
#


class ColonTextureWidget(ScriptedLoadableModuleWidget, VTKObservationMixin):
    """Uses ScriptedLoadableModuleWidget base class, available at:
    https://github.com/Slicer/Slicer/blob/main/Base/Python/slicer/ScriptedLoadableModule.py
    """

    def __init__(self, parent=None) -> None:
        ScriptedLoadableModuleWidget.__init__(self, parent)
        VTKObservationMixin.__init__(self)
        self.logic = None
        self._parameterNode = None
        self._parameterNodeGuiTag = None

    def setup(self) -> None:
        ScriptedLoadableModuleWidget.setup(self)
        uiWidget = slicer.util.loadUI(self.resourcePath("UI/ColonTexture.ui"))
        self.layout.addWidget(uiWidget)
        self.ui = slicer.util.childWidgetVariables(uiWidget)
        uiWidget.setMRMLScene(slicer.mrmlScene)
        self.logic = ColonTextureLogic()

        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndImportEvent, self.onSceneEndImport)

        self.ui.applyButton.connect("clicked(bool)", self.onApplyButton)
        self.ui.exportButton.connect("clicked(bool)", self.onExportButton)
        self.ui.pointsSelector.connect("currentNodeChanged(vtkMRMLNode*)", self.ui.pointsPlaceWidget.setCurrentNode)
        self.initializeParameterNode()

    def cleanup(self) -> None:
        self.removeObservers()

    def enter(self) -> None:
        self.initializeParameterNode()

    def exit(self) -> None:
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self._parameterNodeGuiTag = None
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._checkCanApply)

    def onSceneStartClose(self, caller, event) -> None:
        self.setParameterNode(None)

    def onSceneEndClose(self, caller, event) -> None:
        if self.parent.isEntered:
            self.initializeParameterNode()

    def onSceneEndImport(self, caller, event) -> None:
        """Slicer does not save texture connections in scenes: reconnect them and the shading."""
        from ColonTextureLib import mrml

        mrml.reattach_textures(slicer.mrmlScene)
        for model in slicer.util.getNodesByClass("vtkMRMLModelNode"):
            if model.GetNodeReference(mrml.TEXTURE_REFERENCE) is not None:
                self.applyShading(model, self._parameterNode.texture if self._parameterNode else "mucosa")

    def initializeParameterNode(self) -> None:
        self.setParameterNode(self.logic.getParameterNode())
        if not self._parameterNode.inputNode:
            first = slicer.mrmlScene.GetFirstNodeByClass("vtkMRMLScalarVolumeNode")
            if first:
                self._parameterNode.inputNode = first

    def setParameterNode(self, inputParameterNode: Optional[ColonTextureParameterNode]) -> None:
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._checkCanApply)
        self._parameterNode = inputParameterNode
        if self._parameterNode:
            self._parameterNodeGuiTag = self._parameterNode.connectGui(self.ui)
            self.addObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._checkCanApply)
            self._checkCanApply()

    def _checkCanApply(self, caller=None, event=None) -> None:
        ready = bool(self._parameterNode and self._parameterNode.inputNode)
        self.ui.applyButton.toolTip = _("Texture the colon") if ready else _("Select an input CT or segmentation")
        self.ui.applyButton.enabled = ready
        self.ui.exportButton.enabled = bool(self._parameterNode and self._parameterNode.outputModel)

    def onApplyButton(self) -> None:
        """Run the pipeline with a progress dialog; errors are shown (and re-raised) by tryWithErrorDisplay."""
        node = self._parameterNode
        from ColonTextureLib.pipeline import CT_STAGES

        stages = list(CT_STAGES)
        dialog = slicer.util.createProgressDialog(labelText=_("Texturing the colon..."), maximum=len(stages))

        def progress(stage, fraction):
            step = stages.index(stage) if stage in stages else 0
            dialog.labelText = _("Stage: {stage}").format(stage=stage)
            dialog.value = step + (1 if fraction >= 1.0 else 0)
            slicer.app.processEvents()

        try:
            with slicer.util.tryWithErrorDisplay(_("Failed to texture the colon."), waitCursor=True):
                outputs = self.logic.process(
                    node.inputNode,
                    node.pointsNode,
                    outputModel=node.outputModel,
                    outputCentreline=node.outputCentreline,
                    position=node.position,
                    decimation=node.decimation,
                    interpolationCutoffMm=node.interpolationCutoffMm,
                    smoothingIterations=node.smoothingIterations,
                    laplaceTolerance=node.laplaceTolerance,
                    airThresholdHu=node.airThresholdHu,
                    fluidThresholdHu=node.fluidThresholdHu,
                    extendEnds=node.extendEnds,
                    texture=node.texture,
                    progress=progress,
                )
                node.outputModel = outputs["model"]
                node.outputCentreline = outputs["curve"]
                self.applyShading(outputs["model"], node.texture)
                quality = outputs["report"]["quality"]
                self.ui.statusLabel.text = _(
                    "Done: {triangles} triangles, centreline {length:.0f} mm, {folded} folded, {tears} tears."
                ).format(
                    triangles=outputs["report"]["counts"]["triangles"],
                    length=outputs["report"]["centreline_length_mm"],
                    folded=quality["folded_triangles"],
                    tears=quality["tears"],
                )
        finally:
            dialog.close()

    def applyShading(self, modelNode, texture: str) -> None:
        """Two-texture rotated-U shading (eq. 11-12) on the model's actor in every 3D view."""
        from ColonTextureLib.outputs.render import apply_shading

        displayNode = modelNode.GetDisplayNode()
        layoutManager = slicer.app.layoutManager()
        if displayNode is None or layoutManager is None:
            return
        for index in range(layoutManager.threeDViewCount):
            view = layoutManager.threeDWidget(index).threeDView()
            manager = view.displayableManagerByClassName("vtkMRMLModelDisplayableManager")
            actor = manager.GetActorByID(displayNode.GetID()) if manager else None
            if actor is not None:
                apply_shading(actor, modelNode.GetPolyData(), method="two-texture", texture=texture)
                view.scheduleRender()

    def onExportButton(self) -> None:
        with slicer.util.tryWithErrorDisplay(_("Failed to export."), waitCursor=True):
            formats = [
                name
                for name, box in (
                    ("vtp", self.ui.exportVtpCheckBox),
                    ("glb", self.ui.exportGlbCheckBox),
                    ("obj", self.ui.exportObjCheckBox),
                )
                if box.checked
            ]
            written = self.logic.export(
                self._parameterNode.outputModel,
                self.ui.exportDirectory.currentPath,
                formats,
                texture=self._parameterNode.texture,
            )
            self.ui.statusLabel.text = _("Wrote {files}").format(files=", ".join(os.path.basename(p) for p in written))


#
# ColonTextureLogic
#


class ColonTextureLogic(ScriptedLoadableModuleLogic):
    """Texture a colon from scene nodes. Usable from the Python console without the GUI, e.g.::

    logic = slicer.util.getModuleLogic("ColonTexture")
    outputs = logic.process(getNode("CT"), getNode("F"))
    """

    def __init__(self) -> None:
        ScriptedLoadableModuleLogic.__init__(self)

    def getParameterNode(self):
        return ColonTextureParameterNode(super().getParameterNode())

    def ensureDependencies(self) -> None:
        """Install the third-party packages the library needs, on first use (never at import)."""
        import importlib
        import importlib.util

        path = self.resourcePath("requirements.txt")
        packaging = importlib.import_module("slicer.packaging")
        if hasattr(packaging, "pip_ensure"):
            packaging.pip_ensure(packaging.load_requirements(path), requester="ColonTexture")
            return
        # Slicer releases before pip_ensure: install what does not import
        with open(path) as handle:
            requirements = [line.strip() for line in handle if line.strip() and not line.startswith("#")]
        modules = {"pyamg": "pyamg", "pygltflib": "pygltflib", "matplotlib": "matplotlib", "tqdm": "tqdm"}
        missing = [
            r
            for r in requirements
            if importlib.util.find_spec(modules.get(r.split(">")[0].split("<")[0].split("=")[0], r)) is None
        ]
        if missing:
            slicer.util.pip_install(" ".join(f'"{r}"' for r in missing))

    def resourcePath(self, filename: str) -> str:
        return os.path.join(os.path.dirname(__file__), "Resources", filename)

    def process(
        self,
        inputNode,
        pointsNode=None,
        outputModel=None,
        outputCentreline=None,
        position="supine",
        decimation=0.75,
        interpolationCutoffMm=2.0,
        smoothingIterations=20,
        laplaceTolerance=1e-4,
        airThresholdHu=-800.0,
        fluidThresholdHu=200.0,
        extendEnds=True,
        texture="mucosa",
        progress=None,
    ) -> dict:
        """Texture the colon in ``inputNode``; fills (or makes) the output model and centreline curve.

        Raises ``ColonTextureLib.InputError`` with a one-line message on bad input.
        """
        self.ensureDependencies()
        from ColonTextureLib import mrml
        from ColonTextureLib.pipeline import Parameters
        from ColonTextureLib.stages.segmentation import SegmentationParameters

        parameters = Parameters(
            decimation=decimation,
            interpolation_cutoff_mm=interpolationCutoffMm,
            smoothing_iterations=smoothingIterations,
            laplace_tolerance=laplaceTolerance,
            extend_ends=extendEnds,
        )
        segmentationParameters = SegmentationParameters(
            air_threshold_hu=airThresholdHu, fluid_threshold_hu=fluidThresholdHu
        )
        logging.info("ColonTexture: processing %s", inputNode.GetName() if inputNode else None)
        return mrml.texture_colon(
            slicer.mrmlScene,
            inputNode,
            pointsNode,
            position=position,
            parameters=parameters,
            segmentation_parameters=segmentationParameters,
            model_node=outputModel,
            curve_node=outputCentreline,
            texture=texture,
            progress=progress,
        )

    def export(self, modelNode, folder: str, formats, texture: str = "mucosa") -> list:
        """Write ``colon.vtp`` (LPS, the CLI's format) and the simulator formats into ``folder``."""
        self.ensureDependencies()
        from ColonTextureLib import mrml
        from ColonTextureLib.io import write_polydata
        from ColonTextureLib.outputs.export import write_glb, write_obj

        if not folder:
            msg = "choose an export folder"
            raise ValueError(msg)
        os.makedirs(folder, exist_ok=True)
        polydata = mrml.model_to_lps(modelNode)
        written = []
        if "vtp" in formats:
            written.append(str(write_polydata(polydata, os.path.join(folder, "colon.vtp"))))
        if "glb" in formats:
            written.append(str(write_glb(polydata, os.path.join(folder, "colon.glb"), texture=texture)))
        if "obj" in formats:
            written += [str(p) for p in write_obj(polydata, os.path.join(folder, "colon.obj"), texture=texture)]
        return written


#
# ColonTextureTest
#


class ColonTextureTest(ScriptedLoadableModuleTest):
    """Runs the whole module on a small phantom inside Slicer (Reload & Test, or the Slicer test runner)."""

    def setUp(self):
        slicer.mrmlScene.Clear()

    def runTest(self):
        self.setUp()
        self.test_ColonTexture_phantom()

    def test_ColonTexture_phantom(self):
        import numpy as np

        from ColonTextureLib.synthetic import phantoms

        self.delayDisplay("Building a colon-like tube phantom")
        tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
        ijkToRas = np.diag([-1.0, -1.0, 1.0, 1.0]) @ tube.geometry.affine()
        volume = slicer.util.addVolumeFromArray(
            tube.mask, ijkToRAS=ijkToRas, name="tube", nodeClassName="vtkMRMLLabelMapVolumeNode"
        )
        points = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "endpoints")
        for lps in (tube.truth["rectum_lps"], tube.truth["caecum_lps"]):
            points.AddControlPoint([-lps[0], -lps[1], lps[2]])

        self.delayDisplay("Texturing")
        outputs = ColonTextureLogic().process(volume, points, texture="checker")
        polydata = outputs["model"].GetPolyData()
        self.assertIsNotNone(polydata.GetPointData().GetArray("TextureCoordinates"))
        self.assertGreater(polydata.GetNumberOfPoints(), 1000)
        self.assertEqual(outputs["report"]["quality"]["tears"], 0)
        self.assertGreater(outputs["curve"].GetNumberOfControlPoints(), 10)
        self.delayDisplay("Test passed")
