"""A stand-in for PythonQt's ``ctk`` module: the CTK widgets Slicer's layers and a module's ``.ui`` use."""

from __future__ import annotations

from .qt import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QGroupBox,
    QMessageBox,
    QPushButton,
    QWidget,
    Signal,
    qproperty,
)


class ctkCollapsibleButton(QPushButton):
    contentsCollapsed = Signal()
    collapsed = qproperty("collapsed", False, "contentsCollapsed")


class ctkCollapsibleGroupBox(QGroupBox):
    collapsed = qproperty("collapsed", False)


class ctkCheckBox(QCheckBox):
    pass


class ctkComboBox(QComboBox):
    pass


class ctkCheckablePushButton(QPushButton):
    checkBoxControlsButtonToggleState = qproperty("checkBoxControlsButtonToggleState", False)


class ctkDoubleSpinBox(QDoubleSpinBox):
    pass


class ctkSliderWidget(QDoubleSpinBox):
    pass


class ctkDoubleSlider(QDoubleSpinBox):
    pass


class ctkRangeWidget(QWidget):
    valuesChanged = Signal()


class ctkDoubleRangeSlider(ctkRangeWidget):
    pass


class ctkPathLineEdit(QWidget):
    currentPathChanged = Signal()
    Dirs, Files, Drives, Readable, Writable, Executable = 0x1, 0x2, 0x4, 0x10, 0x20, 0x40
    NoDot, NoDotDot = 0x2000, 0x4000
    currentPath = qproperty("currentPath", "", "currentPathChanged")
    filters = qproperty("filters", 0)
    settingKey = qproperty("settingKey", "")

    def setCurrentPath(self, path: str) -> None:
        self.currentPath = path


class ctkDirectoryButton(QWidget):
    directoryChanged = Signal()
    directory = qproperty("directory", "", "directoryChanged")


class ctkWidgetsUtils:
    @staticmethod
    def grabWidget(widget):
        raise RuntimeError("the harness has no pixels to grab: render a view through slicer-core instead")


class ctkColorPickerButton(QPushButton):
    colorChanged = Signal()


class ctkMessageBox(QMessageBox):
    """Slicer's message boxes (``slicer.util.messageBox``): Qt's, with a "don't show again" setting."""

    dontShowAgainSettingsKey = qproperty("dontShowAgainSettingsKey", "")
    dontShowAgainVisible = qproperty("dontShowAgainVisible", False)
