"""Stand-ins for Slicer's MRML-aware Qt widgets (``slicer.qMRML*``, ``slicer.qSlicer*``), over a real scene.

The node combo box lists what Slicer's lists: nodes of its ``nodeTypes`` (their subclasses too when
``showChildNodeTypes``), minus ``hideChildNodeTypes``, minus nodes hidden from editors, filtered by
attributes; it follows the scene (added, removed, closed) and moves its selection as Qt's combo box does.
"""

from __future__ import annotations

import weakref

import slicer

from .qt import QWidget, Signal, qproperty

_SCENE_EVENTS = (
    "NodeAddedEvent",
    "NodeRemovedEvent",
    "EndCloseEvent",
    "EndImportEvent",
    "EndBatchProcessEvent",
    "EndRestoreEvent",
)


_OBSERVING: weakref.WeakSet = weakref.WeakSet()


def detach_all() -> None:
    """Every widget stops observing its scene (before the scene goes: VTK would call back into freed widgets)."""
    for widget in list(_OBSERVING):
        widget.setMRMLScene(None)


class qMRMLWidget(QWidget):
    mrmlSceneChanged = Signal()

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self._scene = None

    def setMRMLScene(self, scene) -> None:
        if scene is not self._scene:
            self._scene = scene
            self.mrmlSceneChanged.emit(scene)

    def mrmlScene(self):
        return self._scene


class qSlicerWidget(qMRMLWidget):
    pass


class qMRMLNodeComboBox(qMRMLWidget):
    currentNodeChanged = Signal()
    currentNodeIDChanged = Signal()
    nodeAdded = Signal()
    nodeAboutToBeRemoved = Signal()

    nodeTypes = qproperty("nodeTypes", ())
    showChildNodeTypes = qproperty("showChildNodeTypes", True)
    hideChildNodeTypes = qproperty("hideChildNodeTypes", ())
    showHidden = qproperty("showHidden", False)
    noneEnabled = qproperty("noneEnabled", False)
    addEnabled = qproperty("addEnabled", True)
    removeEnabled = qproperty("removeEnabled", True)
    renameEnabled = qproperty("renameEnabled", False)
    editEnabled = qproperty("editEnabled", False)
    noneDisplay = qproperty("noneDisplay", "None")
    baseName = qproperty("baseName", "")
    selectNodeUponCreation = qproperty("selectNodeUponCreation", True)

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self._current = None
        self._listed: list = []
        self._observed = []
        self._attributes: list[tuple[str, str, object]] = []

    def __setattr__(self, name, value) -> None:
        super().__setattr__(name, value)
        if name in ("nodeTypes", "showChildNodeTypes", "hideChildNodeTypes", "showHidden", "noneEnabled"):
            self._refresh()

    def addAttribute(self, nodeType: str, name: str, value=None) -> None:
        self._attributes.append((nodeType, name, value))
        self._refresh()

    def setMRMLScene(self, scene) -> None:
        for observed, tag in self._observed:
            observed.RemoveObserver(tag)
        self._observed = []
        if scene is not None:
            me = weakref.ref(self)

            def refresh(caller, event):
                if me() is not None:
                    me()._refresh()

            for event in _SCENE_EVENTS:
                self._observed.append((scene, scene.AddObserver(getattr(slicer.vtkMRMLScene, event), refresh)))
            _OBSERVING.add(self)
        super().setMRMLScene(scene)
        self._listed = []
        self._refresh()

    def _lists(self, node) -> bool:
        if self.showChildNodeTypes:
            kind = any(node.IsA(name) for name in self.nodeTypes)
        else:
            kind = node.GetClassName() in self.nodeTypes
        if not kind or any(node.IsA(name) for name in self.hideChildNodeTypes):
            return False
        if node.GetHideFromEditors() and not self.showHidden:
            return False
        return all(self._has_attribute(node, *attribute) for attribute in self._attributes)

    @staticmethod
    def _has_attribute(node, nodeType: str, name: str, value) -> bool:
        if not node.IsA(nodeType):
            return True
        found = node.GetAttribute(name)
        return found is not None and (value is None or found == str(value))

    def nodes(self) -> list:
        return list(self._listed)

    def nodeCount(self) -> int:
        return len(self._listed)

    def _refresh(self) -> None:
        scene = self.__dict__.get("_scene")
        if "_listed" not in self.__dict__:
            return
        before = self._listed
        if scene is None:
            self._listed = []
        else:
            self._listed = [
                scene.GetNthNode(i) for i in range(scene.GetNumberOfNodes()) if self._lists(scene.GetNthNode(i))
            ]
        if self._current is not None and self._current not in self._listed:
            self._select(None if self.noneEnabled or not self._listed else self._listed[0])
        elif self._current is None and not self.noneEnabled and self._listed and not before:
            self._select(self._listed[0])  # Qt's combo box makes the first item of an empty list current

    def _select(self, node) -> None:
        if node is not self._current:
            self._current = node
            self.currentNodeChanged.emit(node)
            self.currentNodeIDChanged.emit(node.GetID() if node is not None else "")

    def currentNode(self):
        return self._current

    def currentNodeID(self) -> str:
        return self._current.GetID() if self._current is not None else ""

    def setCurrentNode(self, node) -> None:
        """A node the list does not show cannot be selected: the selection becomes empty, as in Slicer."""
        self._select(node if node in self._listed else None)

    def setCurrentNodeID(self, nodeID: str) -> None:
        scene = self._scene
        self.setCurrentNode(scene.GetNodeByID(nodeID) if scene is not None and nodeID else None)

    def addNode(self, nodeType: str | None = None):
        """What the combo box's "Create new" item does."""
        if not self.addEnabled:
            raise RuntimeError("this node selector does not create nodes")
        kind = nodeType or self.nodeTypes[0]
        node = self._scene.AddNewNodeByClass(kind, self._scene.GenerateUniqueName(self.baseName or kind[7:]))
        self._refresh()
        if self.selectNodeUponCreation:
            self.setCurrentNode(node)
        self.nodeAdded.emit(node)
        return node


class qMRMLSegmentSelectorWidget(qMRMLWidget):
    currentNodeChanged = Signal()
    currentSegmentChanged = Signal()
    noneEnabled = qproperty("noneEnabled", False)
    multiSelection = qproperty("multiSelection", False)

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self._node = None
        self._segment = ""

    def setCurrentNode(self, node) -> None:
        if node is not self._node:
            self._node = node
            self.currentNodeChanged.emit(node)
            ids = self.segmentIDs()
            self._set_segment("" if self.noneEnabled or not ids else ids[0])

    def currentNode(self):
        return self._node

    def segmentIDs(self) -> list[str]:
        if self._node is None:
            return []
        segmentation = self._node.GetSegmentation()
        return [segmentation.GetNthSegmentID(i) for i in range(segmentation.GetNumberOfSegments())]

    def _set_segment(self, segmentID: str) -> None:
        if segmentID != self._segment:
            self._segment = segmentID
            self.currentSegmentChanged.emit(segmentID)

    def setCurrentSegmentID(self, segmentID: str) -> None:
        self._set_segment(segmentID if segmentID in self.segmentIDs() else ("" if self.noneEnabled else self._segment))

    def currentSegmentID(self) -> str:
        return self._segment


class qSlicerMarkupsPlaceWidget(qSlicerWidget):
    currentMarkupsNodeChanged = Signal()
    activeMarkupsFiducialPlaceModeChanged = Signal()
    placeMultipleMarkups = qproperty("placeMultipleMarkups", 0)
    buttonsVisible = qproperty("buttonsVisible", True)

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self._node = None

    def setCurrentNode(self, node) -> None:
        if node is not self._node:
            self._node = node
            self.currentMarkupsNodeChanged.emit(node)

    def currentNode(self):
        return self._node

    setCurrentMarkupsNode = setCurrentNode
    currentMarkupsNode = currentNode


class qSlicerSimpleMarkupsWidget(qSlicerMarkupsPlaceWidget):
    pass


class qMRMLSliderWidget(QWidget):
    pass


class qMRMLSpinBox(QWidget):
    pass


class qMRMLRangeWidget(QWidget):
    pass


class qMRMLCheckableNodeComboBox(qMRMLNodeComboBox):
    pass


class qMRMLSubjectHierarchyComboBox(qMRMLWidget):
    pass


WIDGETS = {
    cls.__name__: cls
    for cls in (
        qMRMLWidget,
        qSlicerWidget,
        qMRMLNodeComboBox,
        qMRMLSegmentSelectorWidget,
        qSlicerMarkupsPlaceWidget,
        qSlicerSimpleMarkupsWidget,
        qMRMLSliderWidget,
        qMRMLSpinBox,
        qMRMLRangeWidget,
        qMRMLCheckableNodeComboBox,
        qMRMLSubjectHierarchyComboBox,
    )
}
