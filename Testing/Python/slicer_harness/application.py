"""``slicer.app`` and the module objects Slicer's C++ side gives a scripted module.

:class:`ScriptedModule` is what ``qSlicerScriptedLoadableModule`` does with a module file: load the
file as a Python module named after it, make ``<Name>(parent)`` with itself as ``parent``, and on first
use of the panel make ``<Name>Widget(parent)`` in a ``qSlicerScriptedLoadableModuleWidget`` and call
its ``setup()``; entering and leaving the module call ``enter()`` and ``exit()``.
"""

from __future__ import annotations

import importlib.util
import os
import sys

import slicer

from .qt import QApplication, QIcon, QObject, QSettings, QTimer, QVBoxLayout, QWidget, Signal


class ModuleManager(QObject):
    moduleAboutToBeUnloaded = Signal()
    moduleLoaded = Signal()

    def __init__(self) -> None:
        super().__init__()
        self.modules: dict[str, ScriptedModule] = {}

    def module(self, name: str):
        return self.modules.get(name)

    def modulesNames(self) -> list[str]:
        return list(self.modules)


class ScriptedModuleWidget(QWidget):
    """``qSlicerScriptedLoadableModuleWidget``: the panel's parent widget, holding the Python widget."""

    def __init__(self, module) -> None:
        super().__init__(None)
        self.module = module
        self.setLayout(QVBoxLayout())
        self.isEntered = False
        self._python = None

    def self(self):
        return self._python

    def setMRMLScene(self, scene) -> None:
        pass


class ScriptedModule(QObject):
    """``qSlicerScriptedLoadableModule`` for one module file."""

    def __init__(self, path: str, app) -> None:
        super().__init__()
        self.path = os.path.abspath(path)
        self.name = os.path.splitext(os.path.basename(path))[0]
        self.title = ""
        self.categories: list[str] = []
        self.dependencies: list[str] = []
        self.contributors: list[str] = []
        self.helpText = ""
        self.acknowledgementText = ""
        self.icon = QIcon()
        self.hidden = False
        self.index = -1
        self._app = app
        self._widget = None
        self.added_path = None
        self.python_module = self._load_source()
        self.instance = getattr(self.python_module, self.name)(self)
        setattr(slicer.modules, self.name.lower(), self)
        setattr(slicer.modules, self.name + "Instance", self.instance)

    def _load_source(self):
        """``qSlicerScriptedUtils::loadSourceAsModule``: the file run as the module ``<Name>``."""
        folder = os.path.dirname(self.path)
        if folder not in sys.path:
            sys.path.append(folder)  # Slicer puts each scripted module's folder on sys.path
            self.added_path = folder
        spec = importlib.util.spec_from_file_location(self.name, self.path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[self.name] = module
        spec.loader.exec_module(module)
        return module

    def widgetRepresentation(self):
        if self._widget is None:
            self._widget = ScriptedModuleWidget(self)
            widget_class = getattr(self.python_module, self.name + "Widget")
            self._widget._python = widget_class(self._widget)
            setattr(slicer.modules, self.name + "Widget", self._widget._python)
            self._widget._python.setup()
        return self._widget

    def createNewWidgetRepresentation(self):
        return self.widgetRepresentation()

    def logic(self):
        return None

    def isHidden(self) -> bool:
        return self.hidden


class SliceWidget(QObject):
    """A slice view of the layout: its real slice, composite node and slice logic (no pixels)."""

    def __init__(self, name: str, scene, application_logic) -> None:
        super().__init__()
        self.name = name
        self._slice = _singleton(scene, "vtkMRMLSliceNode", name)
        self._composite = _singleton(scene, "vtkMRMLSliceCompositeNode", name)
        self._logic = slicer.vtkMRMLSliceLogic()
        self._logic.SetMRMLApplicationLogic(application_logic)
        self._logic.SetMRMLScene(scene)
        self._logic.SetSliceNode(self._slice)

    def mrmlSliceNode(self):
        return self._slice

    def mrmlSliceCompositeNode(self):
        return self._composite

    def sliceLogic(self):
        return self._logic


class ThreeDView(QObject):
    """A 3D view without a render window: no displayable managers, renders scheduled and counted."""

    def __init__(self) -> None:
        super().__init__()
        self.renders = 0

    def displayableManagerByClassName(self, name: str):
        return None

    def scheduleRender(self) -> None:
        self.renders += 1


class ThreeDWidget(QObject):
    def __init__(self, scene) -> None:
        super().__init__()
        self._view = _singleton(scene, "vtkMRMLViewNode", "1")
        self._camera = _singleton(scene, "vtkMRMLCameraNode", "1")
        self._3d = ThreeDView()

    def mrmlViewNode(self):
        return self._view

    def threeDView(self) -> ThreeDView:
        return self._3d


def _singleton(scene, kind: str, layout: str):
    """A view's node as Slicer keeps it: a singleton by layout name, so a closed scene keeps it."""
    node = scene.GetSingletonNode(layout, kind)
    if node is None:
        node = scene.AddNewNodeByClass(kind)
        node.SetSingletonTag(layout)
        node.SetLayoutName(layout)
    return node


class LayoutManager(QObject):
    """The layout's views: the Red, Yellow and Green slice views and one 3D view."""

    layoutChanged = Signal()

    def __init__(self, scene, application_logic) -> None:
        super().__init__()
        self._slices = {name: SliceWidget(name, scene, application_logic) for name in ("Red", "Yellow", "Green")}
        self._three_d = [ThreeDWidget(scene)]

    @property
    def threeDViewCount(self) -> int:
        return len(self._three_d)

    def threeDWidget(self, index: int) -> ThreeDWidget:
        return self._three_d[index]

    def sliceWidget(self, name: str):
        return self._slices.get(name)

    def sliceViewNames(self) -> list[str]:
        return list(self._slices)


class Application(QObject):
    """The parts of ``qSlicerApplication`` a scripted module reaches through ``slicer.app``."""

    startupCompleted = Signal()
    layoutChanged = Signal()
    aboutToQuit = Signal()

    applicationName = "3D Slicer"
    documentationBaseUrl = "https://slicer.readthedocs.io/en/latest"

    def __init__(self, release: str) -> None:
        super().__init__()
        self.release = release
        self.majorVersion, self.minorVersion = (int(part) for part in release.split(".")[:2])
        self.applicationVersion = release
        self._modules = ModuleManager()
        self._layout = None
        self._settings = QSettings()
        self.process_events_hooks: list = []
        self.process_events_calls = 0
        self.testing = True
        self.paused_renders = 0

    def moduleManager(self) -> ModuleManager:
        return self._modules

    def layoutManager(self):
        return self._layout

    def set_layout(self, layout) -> None:
        self._layout = layout

    def mainWindow(self):
        return None

    def topLevelWidgets(self) -> list:
        return []  # no main window: dialogs have no parent, message boxes only log in testing mode

    def translate(self, context: str, text: str) -> str:
        return text

    def processEvents(self, *arguments) -> None:
        """One turn of the event loop: queued timers, then what a test does meanwhile (presses Cancel)."""
        self.process_events_calls += 1
        QTimer.run_queued()
        for hook in list(self.process_events_hooks):
            hook()

    def run_until(self, done, timeout_s: float = 600.0, turn_s: float = 0.01) -> float:
        """Run the event loop until ``done()``: what Slicer's does while the user waits. Returns the
        longest time one turn kept the main thread (the GUI's worst stall); raises on ``timeout_s``."""
        import time

        start = time.perf_counter()
        longest = 0.0
        while not done():
            if time.perf_counter() - start > timeout_s:
                msg = f"the event loop ran {timeout_s} s without finishing"
                raise TimeoutError(msg)
            turn = time.perf_counter()
            self.processEvents()
            longest = max(longest, time.perf_counter() - turn)
            time.sleep(turn_s)
        return longest

    def testingEnabled(self) -> bool:
        return self.testing

    def setOverrideCursor(self, cursor) -> None:
        QApplication.setOverrideCursor(cursor)

    def restoreOverrideCursor(self) -> None:
        QApplication.restoreOverrideCursor()

    def overrideCursor(self):
        return QApplication.overrideCursor()

    @property
    def cursor_overrides(self) -> int:
        """How many override cursors are set (0 once every wait cursor is restored)."""
        return len(QApplication._cursors)

    def settings(self) -> QSettings:
        return self._settings

    def userSettings(self) -> QSettings:
        return self._settings

    def moduleDocumentationUrl(self, name: str) -> str:
        return f"{self.documentationBaseUrl}/user_guide/modules/{name.lower()}.html"

    def pauseRender(self) -> None:
        self.paused_renders += 1

    def resumeRender(self) -> None:
        self.paused_renders -= 1

    def slicerHome(self) -> str:
        return os.path.dirname(os.path.dirname(sys.executable))

    def keyboardModifiers(self) -> int:
        return 0
