"""A Slicer-like application in which a scripted module file is loaded and driven as Slicer does.

Real parts: MRML and the module logics (the ``slicer-core`` wheel), ``slicer.util`` (also from it),
and each release's own ``ScriptedLoadableModule``, ``parameterNodeWrapper``, ``i18n``, ``testing`` and
(5.12) ``packaging``, read in place from ``../shared/slicer-python/<release>/slicer/``. Stand-ins only
for what has no Python form outside the application: ``qt`` and ``ctk`` (:mod:`.qt`, :mod:`.ctk`), the
``qMRML*``/``qSlicer*`` widgets (:mod:`.widgets`) and ``slicer.app`` (:mod:`.application`).

Usage::

    with SlicerApplication("5.12.0", layers) as app:
        module = app.load_module(REPO / "ColonTexture" / "ColonTexture.py")
        app.startup_completed()
        widget = app.open_module("ColonTexture")   # setup(), then enter()
"""

from __future__ import annotations

import os
import sys
import types
from pathlib import Path

import slicer

from . import ctk, qt, widgets
from .application import Application, LayoutManager, ScriptedModule, ScriptedModuleWidget

RELEASES = ("5.8.1", "5.10.0", "5.12.0")
_LAYERS = (
    "slicer.ScriptedLoadableModule",
    "slicer.parameterNodeWrapper",
    "slicer.i18n",
    "slicer.testing",
    "slicer.packaging",
)
_ATTRIBUTES = (
    "app",
    "mrmlScene",
    "modules",
    "selfTests",
    "qSlicerScriptedLoadableModule",
    "qSlicerScriptedLoadableModuleWidget",
)


def _forget_layers() -> None:
    """Drop any release's layers (and the stand-ins) so that the next import reads the chosen release."""
    for name in list(sys.modules):
        if name in ("qt", "ctk") or any(name == layer or name.startswith(layer + ".") for layer in _LAYERS):
            del sys.modules[name]
    for layer in _LAYERS:
        attribute = layer.split(".", 1)[1]
        if attribute in slicer.__dict__:
            delattr(slicer, attribute)


def make_scene():
    """A scene with the application logic and the module logics the product uses: (scene, logic, {name: logic})."""
    scene = slicer.vtkMRMLScene()
    logic = slicer.vtkSlicerApplicationLogic()
    logic.SetMRMLScene(scene)
    logic.GetColorLogic().SetMRMLScene(scene)
    logic.GetColorLogic().AddDefaultColorNodes()
    logics = {}
    for name, kind in (
        ("Volumes", slicer.vtkSlicerVolumesLogic),
        ("Markups", slicer.vtkSlicerMarkupsLogic),
        ("Segmentations", slicer.vtkSlicerSegmentationsModuleLogic),
        ("Models", slicer.vtkSlicerModelsLogic),
    ):
        module_logic = kind()
        module_logic.SetMRMLApplicationLogic(logic)
        module_logic.SetMRMLScene(scene)
        logic.SetModuleLogic(name, module_logic)
        logics[name] = module_logic
    return scene, logic, logics


class SlicerApplication:
    """One release's Python layers over ``slicer-core``, with a scene wired as the application wires it."""

    def __init__(self, release: str, layers: Path) -> None:
        self.release = release
        self.folder = Path(layers) / release / "slicer"
        if not (self.folder / "ScriptedLoadableModule.py").is_file():
            raise FileNotFoundError(f"Slicer {release}'s Python layers are not at {self.folder}")
        self.modules: dict[str, ScriptedModule] = {}

    def __enter__(self) -> SlicerApplication:
        self._path = list(slicer.__path__)
        self._saved = {name: slicer.__dict__[name] for name in _ATTRIBUTES if name in slicer.__dict__}
        _forget_layers()
        sys.modules["qt"], sys.modules["ctk"] = qt, ctk
        slicer.__path__[:] = [str(self.folder), *self._path]
        self.app = Application(self.release)
        slicer.app = self.app
        slicer.modules = types.SimpleNamespace()
        for name, kind in widgets.WIDGETS.items():
            setattr(slicer, name, kind)
        slicer.qSlicerScriptedLoadableModule = ScriptedModule
        slicer.qSlicerScriptedLoadableModuleWidget = ScriptedModuleWidget
        self.scene = self._make_scene()
        slicer.mrmlScene = self.scene
        self.app.set_layout(LayoutManager(self.scene, self.application_logic))
        qt.slot_errors().clear()
        qt.QProgressDialog.opened.clear()
        qt.QMessageBox.shown.clear()
        qt.QSettings._store.clear()
        qt.QApplication._cursors.clear()
        self._python_slicer()
        qt.QMessageBox.answer = qt.QMessageBox.Ok
        return self

    def __exit__(self, *exc) -> None:
        for module in self.modules.values():
            self.app.moduleManager().moduleAboutToBeUnloaded.emit(module.name)
            sys.modules.pop(module.name, None)
            if module.added_path in sys.path:
                sys.path.remove(module.added_path)
        widgets.detach_all()
        self.scene.Clear(1)
        _forget_layers()
        slicer.__path__[:] = self._path
        for name in _ATTRIBUTES:
            slicer.__dict__.pop(name, None)
        for name in widgets.WIDGETS:
            slicer.__dict__.pop(name, None)
        slicer.__dict__.update(self._saved)
        os.environ["PATH"] = self._path_variable
        import shutil

        shutil.rmtree(self._bin, ignore_errors=True)

    def _python_slicer(self) -> None:
        """``PythonSlicer`` on the PATH, as Slicer's launcher sets it: here this Python itself."""
        import tempfile

        self._bin = Path(tempfile.mkdtemp(prefix="slicer-harness-bin-"))
        launcher = self._bin / "PythonSlicer"
        launcher.write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
        launcher.chmod(0o755)
        self._path_variable = os.environ.get("PATH", "")
        os.environ["PATH"] = os.pathsep.join([str(self._bin), self._path_variable])

    def _make_scene(self):
        scene, self.application_logic, self.logics = make_scene()
        self.app.applicationLogic = lambda: self.application_logic
        return scene

    def load_module(self, path: os.PathLike) -> ScriptedModule:
        """Load a scripted module file as Slicer's module factory does at start-up."""
        module = ScriptedModule(str(path), self.app)
        self.modules[module.name] = module
        self.app.moduleManager().modules[module.name] = module
        return module

    def startup_completed(self) -> None:
        self.app.startupCompleted.emit()

    def open_module(self, name: str):
        """Select the module: its panel is made (``setup()``) on first use, then entered."""
        representation = self.modules[name].widgetRepresentation()
        representation.isEntered = True
        representation.self().enter()
        return representation.self()

    def leave_module(self, name: str) -> None:
        representation = self.modules[name].widgetRepresentation()
        representation.self().exit()
        representation.isEntered = False

    def close_scene(self) -> None:
        """File / Close Scene."""
        self.scene.Clear(0)

    @staticmethod
    def slot_errors() -> list[str]:
        """Tracebacks of exceptions raised in slots (Slicer prints them to its Python console)."""
        return qt.slot_errors()
