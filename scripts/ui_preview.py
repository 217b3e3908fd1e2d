"""Render the module panel described by ColonTexture/Resources/UI/ColonTexture.ui to a PNG (docs only).

Slicer's own widget classes (qMRMLNodeComboBox, ctkCollapsibleButton, ...) are not available
outside Slicer, so each is drawn by a plain Qt stand-in of the same kind (a combo box, a titled
group, a slider with a spin box); everything else (labels, order, values, ranges, tool tips)
comes from the .ui file itself. The picture is a layout preview, not a Slicer screenshot.

Needs PySide6, which the project does not depend on:

    python3 -m venv /tmp/qt && /tmp/qt/bin/pip install PySide6-Essentials
    QT_QPA_PLATFORM=offscreen /tmp/qt/bin/python scripts/ui_preview.py docs/slicer_panel.png
"""

from __future__ import annotations

import sys
from pathlib import Path

from PySide6 import QtCore, QtWidgets
from PySide6.QtUiTools import QUiLoader

UI = Path(__file__).resolve().parents[1] / "ColonTexture" / "Resources" / "UI" / "ColonTexture.ui"
EXAMPLE_NODES = {
    "inputSelector": "CTColonography (volume)",
    "pointsSelector": "ColonPoints (2 points)",
    "outputModelSelector": "(create new)",
    "outputCentrelineSelector": "(create new)",
}


class qMRMLWidget(QtWidgets.QWidget):  # noqa: N801 - the .ui names the class
    pass


class qMRMLNodeComboBox(QtWidgets.QComboBox):  # noqa: N801
    pass


class ctkCollapsibleButton(QtWidgets.QGroupBox):  # noqa: N801
    pass


class ctkCollapsibleGroupBox(QtWidgets.QGroupBox):  # noqa: N801
    pass


class ctkDoubleSpinBox(QtWidgets.QDoubleSpinBox):  # noqa: N801
    pass


class ctkPathLineEdit(QtWidgets.QWidget):  # noqa: N801
    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QHBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addWidget(QtWidgets.QLineEdit("/data/colon-exports"))
        layout.addWidget(QtWidgets.QToolButton(text="..."))


class qSlicerMarkupsPlaceWidget(QtWidgets.QWidget):  # noqa: N801
    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QHBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        for text in ("Place point", "Delete last", "Delete all"):
            layout.addWidget(QtWidgets.QToolButton(text=text))
        layout.addStretch(1)


class ctkSliderWidget(QtWidgets.QWidget):  # noqa: N801
    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QHBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        self.slider = QtWidgets.QSlider(QtCore.Qt.Orientation.Horizontal)
        self.spin = QtWidgets.QDoubleSpinBox()
        layout.addWidget(self.slider, 1)
        layout.addWidget(self.spin)

    def apply_properties(self) -> None:
        """QUiLoader stores the ctk properties as dynamic ones; copy them onto the parts."""
        minimum, maximum = float(self.property("minimum") or 0), float(self.property("maximum") or 100)
        step, value = float(self.property("singleStep") or 1), float(self.property("value") or 0)
        decimals = 0 if step >= 1 else len(f"{step:g}".split(".")[-1])
        self.spin.setDecimals(decimals)
        self.spin.setRange(minimum, maximum)
        self.spin.setSingleStep(step)
        self.spin.setValue(value)
        self.spin.setSuffix(self.property("suffix") or "")
        self.slider.setRange(0, 1000)
        self.slider.setValue(round(1000 * (value - minimum) / max(maximum - minimum, 1e-12)))


def main(path: str) -> None:
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    loader = QUiLoader()
    for cls in (qMRMLWidget, qMRMLNodeComboBox, ctkCollapsibleButton, ctkCollapsibleGroupBox, ctkDoubleSpinBox,
                ctkPathLineEdit, qSlicerMarkupsPlaceWidget, ctkSliderWidget):  # fmt: skip
        loader.registerCustomWidget(cls)
    panel = loader.load(str(UI))
    for slider in panel.findChildren(ctkSliderWidget):
        slider.apply_properties()
    for name, text in EXAMPLE_NODES.items():
        panel.findChild(QtWidgets.QComboBox, name).addItem(text)
    for group in panel.findChildren(QtWidgets.QGroupBox):
        title = group.title() or group.property("text") or ""
        collapsed = " (collapsed by default)" if group.property("collapsed") else ""
        group.setTitle(f"{title}{collapsed}")
    panel.findChild(QtWidgets.QPushButton, "applyButton").setEnabled(True)
    panel.resize(460, panel.sizeHint().height())
    panel.show()
    app.processEvents()
    panel.grab().save(path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "slicer_panel.png")
