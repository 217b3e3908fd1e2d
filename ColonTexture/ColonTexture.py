"""ColonTexture: seam-free texture coordinates for colon surface models, in 3D Slicer.

Module / parameter node / Widget / Logic / Test, laid out like Slicer's scripted-module template.
The Logic only calls ``ColonTextureLib.mrml`` (all scene conversion) and the pipeline; it works
in batch without the GUI and raises on bad input.
"""

import logging
import os
import sys
from typing import Annotated, Optional, Union

import qt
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

# A developer checkout added as a module path (ColonTexture/ in Additional module paths): the library
# sits beside this folder, not on sys.path as in an installed extension.
_CHECKOUT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if os.path.isdir(os.path.join(_CHECKOUT, "ColonTextureLib")) and _CHECKOUT not in sys.path:
    sys.path.append(_CHECKOUT)

from ColonTextureLib import warning_table  # noqa: E402 - the warnings as the report holds them (no dependencies)
from ColonTextureLib.outputs import USER_TEXTURES as TEXTURES  # noqa: E402 - numpy-free choice lists, no VTK
from ColonTextureLib.parameters import default, gui_range  # noqa: E402 - the one source of defaults and ranges
from ColonTextureLib.position import POSITIONS  # noqa: E402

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
        self.parent.contributors = ["The ColonTexture developers (ColonTexture)"]
        self.parent.helpText = _(
            "Turns a CT colonography scan, or a colon segmentation, into a smooth colon surface model whose "
            "texture coordinates run continuously along (V) and around (U) the colon with no seam, for "
            "colonoscopy simulation. Place the rectum (first point) and caecum (second point); further points "
            "are seeds for colons split by collapsed segments. "
            "Method: 'Texture coordinate generation of colonic surface meshes for surgical simulation' "
            "(centreline, Laplace correspondences, two textures with rotated U)."
        )
        self.parent.helpText += _('<p>Documentation: <a href="{url}">the user guide for 3D Slicer</a>.</p>').format(
            url="https://github.com/colontexture/ColonTexture/blob/main/docs/user/slicer.md"
        )
        self.parent.acknowledgementText = _(
            "Implements the method of the paper 'Texture coordinate generation of colonic surface meshes for "
            "surgical simulation'. Built on ITK, VTK and 3D Slicer."
        )
        # the two-texture shading is kept on textured colons in every 3D view from start-up, module opened or not
        slicer.app.connect("startupCompleted()", watchThreeDViews)
        slicer.app.connect("startupCompleted()", registerSampleData)


def watchThreeDViews(*args) -> None:
    """Give every 3D view a ShadingKeeper (now and after each layout change, which may add views)."""
    from ColonTextureLib import mrml

    layoutManager = slicer.app.layoutManager()
    if layoutManager is None:
        return
    for index in range(layoutManager.threeDViewCount):
        view = layoutManager.threeDWidget(index).threeDView()
        manager = view.displayableManagerByClassName("vtkMRMLModelDisplayableManager")
        if manager is not None:
            mrml.keep_shading(manager)
            view.scheduleRender()
    if not getattr(watchThreeDViews, "connected", False):
        layoutManager.connect("layoutChanged(int)", watchThreeDViews)
        watchThreeDViews.connected = True


def registerSampleData(*args) -> None:
    """A Sample Data entry that builds the synthetic CT colonography here (no download)."""
    try:
        import SampleData
    except ImportError:
        return

    def build():
        import numpy as np

        from ColonTextureLib.synthetic import ct_phantom

        phantom = ct_phantom.abdomen_phantom(size=(256, 256, 225), spacing=(1.4, 1.4, 2.0), seed=0)
        ijkToRas = np.diag([-1.0, -1.0, 1.0, 1.0]) @ phantom.geometry.affine()
        return slicer.util.addVolumeFromArray(phantom.mask, ijkToRAS=ijkToRas, name="ColonTextureCTC")

    SampleData.SampleDataLogic.registerCustomSampleDataSource(
        category="ColonTexture",
        sampleName="ColonTexture synthetic CTC",
        uris=[],
        fileNames=[],
        nodeNames=[],
        loadFiles=[],
        customDownloader=lambda *a, **k: [build()],
        thumbnailFileName=os.path.join(os.path.dirname(__file__), "Resources", "Icons", "ColonTexture.png"),
    )


RUN_POLL_MS = 50  # how often the panel reads a background run's progress (the GUI's turn is this short)

#
# ColonTextureParameterNode
#


@parameterNodeWrapper
class ColonTextureParameterNode:
    """The module's state, saved with the scene.

    Every node field admits None (a node not chosen yet): the wrapper writes each default when it
    makes the node, and a union without None cannot be written empty.

    inputNode - CT volume, label map or colon segmentation.
    segmentId - the colon segment of a segmentation ("": the one named like "colon", else the only one).
    pointsNode - rectum (1st point), caecum (2nd), seeds (further points).
    bakeNormalMap - also bake the normal map (paper 2.2) and shade the model with it.
    """

    inputNode: Union[vtkMRMLScalarVolumeNode, vtkMRMLSegmentationNode, None]
    segmentId: str = ""
    pointsNode: Optional[vtkMRMLMarkupsFiducialNode]
    position: Annotated[str, Choice(POSITIONS)] = "supine"
    decimation: Annotated[float, WithinRange(*gui_range("decimation"))] = default("decimation")
    interpolationCutoffMm: Annotated[float, WithinRange(*gui_range("interpolation_cutoff_mm"))] = default(
        "interpolation_cutoff_mm"
    )
    smoothingIterations: Annotated[int, WithinRange(*gui_range("smoothing_iterations"))] = default(
        "smoothing_iterations"
    )
    laplaceTolerance: Annotated[float, WithinRange(*gui_range("laplace_tolerance"))] = default("laplace_tolerance")
    airThresholdHu: Annotated[float, WithinRange(*gui_range("air_threshold_hu"))] = default("air_threshold_hu")
    fluidThresholdHu: Annotated[float, WithinRange(*gui_range("fluid_threshold_hu"))] = default("fluid_threshold_hu")
    extendEnds: bool = default("extend_ends")
    texture: Annotated[str, Choice(TEXTURES)] = "mucosa"
    bakeNormalMap: bool = False
    outputModel: Optional[vtkMRMLModelNode]
    outputCentreline: Optional[vtkMRMLMarkupsCurveNode]
    outputSegmentation: Optional[vtkMRMLSegmentationNode]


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
        self.ui.endpointsButton.connect("clicked(bool)", self.onEndpointsButton)
        self.ui.unfoldButton.connect("clicked(bool)", self.onUnfoldButton)
        self.ui.jumpButton.connect("clicked(bool)", self.onJumpButton)
        self._dissection = None
        self.ui.inputSelector.connect("currentNodeChanged(vtkMRMLNode*)", self._showSegmentSelector)
        self.ui.segmentSelector.connect("currentSegmentChanged(QString)", self._onSegmentChanged)
        self._running = False
        self._run = None
        self._runTimer = None
        self._runDialog = None
        self.ui.pointsSelector.connect("currentNodeChanged(vtkMRMLNode*)", self.ui.pointsPlaceWidget.setCurrentNode)
        self.initializeParameterNode()

    def cleanup(self) -> None:
        self._closeDissection()
        if getattr(self, "_run", None) is not None:  # the module (or Slicer) closes: its child goes too
            self._run.cancel()
            self._endRun()
        self.removeObservers()

    def enter(self) -> None:
        self.initializeParameterNode()

    def exit(self) -> None:
        self.setParameterNode(None)

    def onSceneStartClose(self, caller, event) -> None:
        self._closeDissection()
        if getattr(self, "_run", None) is not None:  # its results would go into a scene that is gone
            self._run.cancel()
        self.setParameterNode(None)

    def _closeDissection(self) -> None:
        """The dissection view stops keeping markers in step, and the panel forgets it (its nodes go with the scene)."""
        if getattr(self, "_dissection", None) is not None:
            self._dissection.close()
            self._dissection = None
            self.ui.dissectionPlaceWidget.setCurrentNode(None)
            self.ui.jumpButton.enabled = False

    def onSceneEndClose(self, caller, event) -> None:
        if self.parent.isEntered:
            self.initializeParameterNode()

    def onSceneEndImport(self, caller, event) -> None:
        """A loaded scene's parameter node is read afresh; views made since start-up get their shading keeper.

        The wrapper caches node references when the parameter node is modified, which during an import
        happens before the loaded nodes' references are resolved: only a new wrapper sees them.
        """
        if self.parent.isEntered:
            self.initializeParameterNode()
        watchThreeDViews()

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
            if self._parameterNodeGuiTag is None:  # Slicer 5.8 returns no tag: a new wrapper's first GUI is tag 0
                self._parameterNodeGuiTag = 0
            self.addObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._checkCanApply)
            self._checkCanApply()

    def _onSegmentChanged(self, segmentId) -> None:
        if self._parameterNode:
            self._parameterNode.segmentId = segmentId or ""

    def _showSegmentSelector(self, node=None) -> None:
        isSegmentation = bool(node is not None and node.IsA("vtkMRMLSegmentationNode"))
        self.ui.segmentSelector.visible = isSegmentation
        self.ui.segmentLabel.visible = isSegmentation
        if isSegmentation:
            self.ui.segmentSelector.setCurrentNode(node)
            if self._parameterNode and self._parameterNode.segmentId:
                self.ui.segmentSelector.setCurrentSegmentID(self._parameterNode.segmentId)

    def _checkCanApply(self, caller=None, event=None) -> None:
        ready = bool(self._parameterNode and self._parameterNode.inputNode) and not self._running
        self.ui.applyButton.toolTip = _("Texture the colon") if ready else _("Select an input CT or segmentation")
        self.ui.applyButton.enabled = ready
        self.ui.exportButton.enabled = bool(self._parameterNode and self._parameterNode.outputModel)
        self.ui.unfoldButton.enabled = bool(self._parameterNode and self._parameterNode.outputModel)
        self.ui.jumpButton.enabled = self._dissection is not None

    def onApplyButton(self) -> None:
        """Start the run in a child process of Slicer's Python; a timer here follows it, so the panel and
        the views stay responsive, and Cancel ends it at once. Only this (main) thread touches the scene."""
        node = self._parameterNode
        from ColonTextureLib.pipeline import CT_STAGES

        with slicer.util.tryWithErrorDisplay(_("Failed to start texturing the colon."), waitCursor=True):
            run = self.logic.startProcess(
                node.inputNode,
                node.pointsNode,
                segmentId=node.segmentId,
                position=node.position,
                decimation=node.decimation,
                interpolationCutoffMm=node.interpolationCutoffMm,
                smoothingIterations=node.smoothingIterations,
                laplaceTolerance=node.laplaceTolerance,
                airThresholdHu=node.airThresholdHu,
                fluidThresholdHu=node.fluidThresholdHu,
                extendEnds=node.extendEnds,
                bakeNormalMap=node.bakeNormalMap,
            )
        self._run = run
        self._runStages = list(CT_STAGES) + (["normal map"] if node.bakeNormalMap else [])
        self._runFailure = None
        self._runDialog = slicer.util.createProgressDialog(
            labelText=_("Texturing the colon..."), maximum=100 * len(self._runStages)
        )
        self._running = True
        self._checkCanApply()
        self._runTimer = qt.QTimer()
        self._runTimer.setInterval(RUN_POLL_MS)
        self._runTimer.timeout.connect(self._onRunTimer)
        self._runTimer.start()

    def _onRunTimer(self) -> None:
        """What the child said since the last turn: progress, an error, the end."""
        run, dialog = self._run, self._runDialog
        if run is None:
            return
        if dialog.wasCanceled and not run.cancelled:
            run.cancel()
        for event in run.poll():
            if "stage" in event:
                self._showProgress(event["stage"], event["fraction"])
            elif "error" in event:
                self._runFailure = event["error"]
            elif "finished" in event:
                self._finishRun()
                return

    def _showProgress(self, stage: str, fraction: float) -> None:
        stages, dialog = self._runStages, self._runDialog
        if stage == "prepare" and "segment" in stages:  # a segmentation or label map: no CT stage runs
            stages.remove("segment")
            dialog.maximum = 100 * len(stages)
        step = stages.index(stage) if stage in stages else 0
        dialog.labelText = _("Stage: {stage}").format(stage=stage)
        dialog.value = int(100 * (step + min(max(fraction, 0.0), 1.0)))

    def _finishRun(self) -> None:
        """The child has ended: its results into the scene (on this thread), or why there are none."""
        run, node = self._run, self._parameterNode
        self._runTimer.stop()
        try:
            if run.cancelled:
                self.ui.statusLabel.text = _("Cancelled; nothing was added to the scene.")
            elif self._runFailure is not None or run.returncode != 0:
                message = self._runFailure or _("the computation ended with status {code}").format(code=run.returncode)
                self.ui.statusLabel.text = _("Failed to texture the colon: {message}").format(message=message)
                slicer.util.errorDisplay(_("Failed to texture the colon.") + "\n\n" + message)
            else:
                with slicer.util.tryWithErrorDisplay(_("Failed to add the results to the scene."), waitCursor=True):
                    outputs = self.logic.addResults(
                        run,
                        outputModel=node.outputModel,
                        outputCentreline=node.outputCentreline,
                        outputSegmentation=node.outputSegmentation,
                        texture=node.texture,
                    )
                    node.outputModel = outputs["model"]
                    node.outputCentreline = outputs["curve"]
                    if outputs["segmentation"] is not None:
                        node.outputSegmentation = outputs["segmentation"]
                    self.ui.statusLabel.text = self._doneText(outputs["report"])
        finally:
            self._endRun()

    def _endRun(self) -> None:
        """Forget the run: its child ended (or ended now), its folder removed, the panel ready again."""
        if getattr(self, "_run", None) is not None:
            self._run.close()
            self._run = None
        if getattr(self, "_runTimer", None) is not None:
            self._runTimer.stop()
        if getattr(self, "_runDialog", None) is not None:
            self._runDialog.close()
            self._runDialog = None
        self._running = False
        self._checkCanApply()
        watchThreeDViews()

    @staticmethod
    def _doneText(report) -> str:
        """The run's summary; "Done" only when its report has no warning, else every warning listed."""
        quality = report["quality"]
        summary = _("{triangles} triangles, centreline {length:.0f} mm, {folded} folded, {tears} tears.").format(
            triangles=report["counts"]["triangles"],
            length=report["centreline_length_mm"],
            folded=quality["folded_triangles"],
            tears=quality["tears"],
        )
        warnings = warning_table.messages(report.get("warnings"))  # (objects; an older report's lines)
        if not warnings:
            return _("Done: {summary}").format(summary=summary)
        lines = [_("Finished with {count} warning(s): {summary}").format(count=len(warnings), summary=summary)]
        return "\n".join(lines + [f"- {warning}" for warning in warnings])

    def onEndpointsButton(self) -> None:
        """Place the colon's two ends as rectum and caecum, for the user to check and move."""
        with slicer.util.tryWithErrorDisplay(_("Failed to find the endpoints."), waitCursor=True):
            node = self._parameterNode
            node.pointsNode = self.logic.automaticEndpoints(
                node.inputNode, node.pointsNode, segmentId=node.segmentId, position=node.position
            )

    def onUnfoldButton(self) -> None:
        """Lay the colon's wall out flat in the Red slice view; markers placed there get 3D twins."""
        with slicer.util.tryWithErrorDisplay(_("Failed to unfold the colon."), waitCursor=True):
            node = self._parameterNode
            if self._dissection is not None:
                self._dissection.close()
            ct = node.inputNode if node.inputNode and node.inputNode.IsA("vtkMRMLScalarVolumeNode") else None
            if ct is not None and ct.IsA("vtkMRMLLabelMapVolumeNode"):
                ct = None
            self._dissection = self.logic.unfold(node.outputModel, ct)
            red = slicer.app.layoutManager().sliceWidget("Red")
            self._dissection.show(red.mrmlSliceNode(), red.mrmlSliceCompositeNode())
            red.sliceLogic().FitSliceToAll()
            self.ui.dissectionPlaceWidget.setCurrentNode(self._dissection.flat)
            self.ui.statusLabel.text = _(
                "Unfolded in the Red view: {rows} x {columns} pixels of {pixel} mm. Place markers there or on the wall."
            ).format(
                rows=self._dissection.image.shape[0],
                columns=self._dissection.image.shape[1],
                pixel=self._dissection.image.pixel_mm,
            )
            self._checkCanApply()

    def onJumpButton(self) -> None:
        """Send the first 3D view's camera to the last marker on the unfolded image."""
        with slicer.util.tryWithErrorDisplay(_("Failed to show the marker in 3D."), waitCursor=True):
            flat = self._dissection.flat
            if flat.GetNumberOfControlPoints() == 0:
                raise ValueError(_("Place a marker on the unfolded image first."))
            ras = [0.0, 0.0, 0.0]
            flat.GetNthControlPointPositionWorld(flat.GetNumberOfControlPoints() - 1, ras)
            view = slicer.app.layoutManager().threeDWidget(0).mrmlViewNode()
            cameras = [
                camera
                for camera in slicer.mrmlScene.GetNodesByClass("vtkMRMLCameraNode")
                if camera.GetLayoutName() == view.GetLayoutName()
            ]
            self._dissection.jump(cameras[0], self._dissection.flat_uv([ras])[0])

    def onExportButton(self) -> None:
        """Write the chosen formats; one whose Python package cannot be had fails alone, the rest are written."""
        from ColonTextureLib.errors import InputError

        formats = [
            name
            for name, box in (
                ("vtp", self.ui.exportVtpCheckBox),
                ("glb", self.ui.exportGlbCheckBox),
                ("obj", self.ui.exportObjCheckBox),
            )
            if box.checked
        ]
        with slicer.util.tryWithErrorDisplay(_("Failed to export."), waitCursor=True):
            try:
                written = self.logic.export(
                    self._parameterNode.outputModel,
                    self.ui.exportDirectory.currentPath,
                    formats,
                    texture=self._parameterNode.texture,
                )
            except InputError as error:  # a format left out: said here and in a dialog, no traceback
                self.ui.statusLabel.text = _("Export: {message}").format(message=error)
                slicer.util.errorDisplay(_("Export: {message}").format(message=error))
                return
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

    def ensureDependencies(self, actions=()) -> list:
        """Install, once the user agrees, what ``actions`` need ("glb": pygltflib, "qc": matplotlib) and is missing.

        Texturing itself needs nothing beyond Slicer's bundled packages. Nothing is installed
        without a confirmation (Slicer 5.12: ``slicer.packaging.pip_ensure``'s own dialog; 5.8 and
        5.10: an OK/Cancel dialog first); nothing is installed in testing mode. The install is
        constrained to the versions of every package already in Slicer's Python, so nothing bundled
        (numpy, scipy, VTK, SimpleITK, ...) is ever upgraded or downgraded. Returns the requirements
        installed; raises ``ColonTextureLib.InputError`` (one line) when they are declined or cannot
        be installed.
        """
        import importlib
        import tempfile

        from ColonTextureLib import slicer_deps
        from ColonTextureLib.errors import InputError

        needed = slicer_deps.missing(slicer_deps.requirements_for(self.requirementsPath(), actions))
        if not needed:
            return []
        names = ", ".join(r.spec for r in needed)
        with tempfile.TemporaryDirectory(prefix="ColonTexture-") as folder:
            constraints = slicer_deps.write_constraints(
                os.path.join(folder, "constraints.txt"), exclude=[r.name for r in needed]
            )
            try:
                self._install(needed, constraints)
            except Exception as error:  # declined, offline, no wheel for this Python: that action fails alone
                reason = str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__
                msg = f"{names} (needed for {', '.join(actions)}) is not installed: {reason}"
                raise InputError(msg) from error
        importlib.invalidate_caches()
        return needed

    def requirementsPath(self) -> str:
        return self.resourcePath("requirements.txt")

    def _install(self, needed, constraints) -> None:
        """pip-install ``needed`` under ``constraints`` once the user agrees (nothing in testing mode)."""
        import importlib

        from ColonTextureLib import slicer_deps

        try:
            packaging = importlib.import_module("slicer.packaging")
        except ImportError:  # Slicer 5.8 and 5.10
            packaging = None
        specs = [r.spec for r in needed]
        if packaging is not None and hasattr(packaging, "pip_ensure"):
            packaging.pip_ensure(specs, constraints=str(constraints), requester="ColonTexture")
            if slicer_deps.missing(needed):
                raise RuntimeError("skipped in testing mode" if slicer.app.testingEnabled() else "not installed")
            return
        if slicer.app.testingEnabled():
            raise RuntimeError("skipped in testing mode")
        question = _(
            "ColonTexture needs {count} Python package(s) that Slicer does not have:\n{packages}\n\n"
            "Install them into Slicer's Python (the packages Slicer has stay as they are)?"
        ).format(count=len(specs), packages="\n".join(f"- {spec}" for spec in specs))
        if not slicer.util.confirmOkCancelDisplay(question, _("ColonTexture - Install Python packages")):
            raise RuntimeError("the installation was declined")
        slicer.util.pip_install(slicer_deps.pip_arguments(needed, constraints))

    def resourcePath(self, filename: str) -> str:
        return os.path.join(os.path.dirname(__file__), "Resources", filename)

    def process(
        self,
        inputNode,
        pointsNode=None,
        outputModel=None,
        outputCentreline=None,
        outputSegmentation=None,
        segmentId="",
        position="supine",
        decimation=None,
        interpolationCutoffMm=None,
        smoothingIterations=None,
        laplaceTolerance=None,
        airThresholdHu=None,
        fluidThresholdHu=None,
        extendEnds=None,
        texture="mucosa",
        bakeNormalMap=False,
        progress=None,
        cancel=None,
    ) -> dict:
        """Texture the colon in ``inputNode``; fills (or makes) the output model and centreline curve.

        For CT input the colon found goes into ``outputSegmentation`` (default: a new "Colon"
        segmentation), which can be edited and given back as ``inputNode``. ``cancel()`` returning True
        stops the run (``ColonTextureLib.errors.CancelledError``) with nothing added to the scene.
        ``bakeNormalMap`` also bakes the normal map, which the model's shading then uses in the 3D views.
        A parameter left None takes the library's default (``ColonTextureLib.parameters``).
        Raises ``ColonTextureLib.InputError`` with a one-line message on bad input.
        """
        self.ensureDependencies()  # texturing needs nothing beyond Slicer's packages: installs nothing
        from ColonTextureLib import mrml

        parameters, segmentationParameters = self._parameters(
            decimation=decimation,
            interpolationCutoffMm=interpolationCutoffMm,
            smoothingIterations=smoothingIterations,
            laplaceTolerance=laplaceTolerance,
            extendEnds=extendEnds,
            airThresholdHu=airThresholdHu,
            fluidThresholdHu=fluidThresholdHu,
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
            segmentation_node=outputSegmentation,
            segment_id=segmentId or None,
            texture=texture,
            bake_normal_map=bakeNormalMap,
            progress=progress,
            cancel=cancel,
        )

    def startProcess(
        self,
        inputNode,
        pointsNode=None,
        segmentId="",
        position="supine",
        bakeNormalMap=False,
        texelMm=None,
        **parameters,
    ):
        """Start texturing ``inputNode`` in a child process of Slicer's Python (the GUI's way to run).

        ``parameters``: the same as :meth:`process` takes (``decimation``, ``interpolationCutoffMm``,
        ...; None or left out: the library's default). Returns a
        ``ColonTextureLib.slicer.background.BackgroundRun`` (``poll()``, ``cancel()``, ``close()``);
        :meth:`addResults` puts a finished one into the scene. Nothing is added to the scene here.
        """
        from ColonTextureLib.slicer.background import BackgroundRun

        pipeline, segmentation = self._parameters(**parameters)
        job = {
            "segment_id": segmentId or None,
            "position": position,
            "parameters": pipeline.to_dict(),
            "segmentation_parameters": segmentation.to_dict(),
            "bake": bool(bakeNormalMap),
            "texel_mm": texelMm,
        }
        logging.info("ColonTexture: processing %s in the background", inputNode.GetName() if inputNode else None)
        return BackgroundRun(inputNode, pointsNode, job).start()

    def addResults(self, run, outputModel=None, outputCentreline=None, outputSegmentation=None, texture="mucosa"):
        """The finished ``run``'s results into the scene: the same nodes and return value as :meth:`process`."""
        from ColonTextureLib.slicer.background import run_result
        from ColonTextureLib.slicer.texturing import Outputs, add_results

        outputs = Outputs(model=outputModel, curve=outputCentreline, segmentation=outputSegmentation)
        return add_results(slicer.mrmlScene, run.input_node, run_result(run.out), outputs, texture)

    def _parameters(self, **given):
        """``(Parameters, SegmentationParameters)`` from the panel's names (None: the library's default)."""
        from ColonTextureLib.parameters import Parameters, SegmentationParameters

        names = {
            "decimation": "decimation",
            "interpolationCutoffMm": "interpolation_cutoff_mm",
            "smoothingIterations": "smoothing_iterations",
            "laplaceTolerance": "laplace_tolerance",
            "extendEnds": "extend_ends",
            "airThresholdHu": "air_threshold_hu",
            "fluidThresholdHu": "fluid_threshold_hu",
        }
        unknown = sorted(set(given) - set(names))
        if unknown:
            raise TypeError(f"unknown parameter(s): {', '.join(unknown)}")
        values = {names[key]: value for key, value in given.items() if value is not None}
        segmentation = {key: values.pop(key) for key in ("air_threshold_hu", "fluid_threshold_hu") if key in values}
        return Parameters(**values), SegmentationParameters(**segmentation)

    def automaticEndpoints(self, inputNode, pointsNode=None, segmentId="", position="supine"):
        """Put the colon's two ends into ``pointsNode`` (made if None) as rectum and caecum."""
        from ColonTextureLib import mrml

        return mrml.add_automatic_endpoints(
            slicer.mrmlScene, inputNode, pointsNode, segment_id=segmentId or None, position=position
        )

    def unfold(self, modelNode, ctNode=None, pixelMm: float = 0.5):
        """The colon's wall laid out flat (a volume node) with markers kept on it and on the wall in step.

        Returns a ``ColonTextureLib.mrml.Dissection`` (``volume``, ``flat`` and ``wall`` point lists,
        ``jump(cameraNode, uv)``, ``markers()``). Raises ``ColonTextureLib.InputError`` for a model that
        was not textured here.
        """
        from ColonTextureLib import mrml

        return mrml.Dissection(slicer.mrmlScene, modelNode, ct_node=ctNode, pixel_mm=pixelMm)

    def export(self, modelNode, folder: str, formats, texture: str = "mucosa") -> list:
        """Write what the command line writes: ``colon.vtp``, ``centreline.vtp`` (LPS), glb, obj, ``report.json``.

        A format whose Python package is missing is installed first, with the user's agreement; one
        that cannot be installed fails alone: the other formats are written, then
        ``ColonTextureLib.InputError`` says which was not. Returns the paths written.
        """
        from ColonTextureLib import mrml
        from ColonTextureLib.errors import InputError

        failed = {}
        for action in [name for name in formats if name == "glb"]:  # (vtp and obj need nothing beyond Slicer)
            try:
                self.ensureDependencies([action])
            except InputError as error:
                failed[action] = str(error)
        written = [
            str(path)
            for path in mrml.export_run(modelNode, folder, [f for f in formats if f not in failed], texture=texture)
        ]
        if failed:
            names = ", ".join(os.path.basename(path) for path in written)
            msg = f"wrote {names}; not written: " + "; ".join(f"colon.{name} ({why})" for name, why in failed.items())
            raise InputError(msg)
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
