"""A stand-in for PythonQt's ``qt`` module: the classes a scripted module and Slicer's Python layers use.

It behaves as PythonQt does where a module can tell: Qt properties are Python attributes
(``button.enabled = False``), signals are connected either way (``w.connect("clicked(bool)", f)`` or
``w.clicked.connect(f)``) and call a slot with as many of the signal's arguments as it takes, an
exception in a slot is reported and does not reach the emitter, setting a property to the value it
has emits nothing, and unknown properties are dynamic ones (``property``/``setProperty``). There is no
event loop: :meth:`QApplication.processEvents` runs queued timers and the harness's hooks.
"""

from __future__ import annotations

import inspect
import logging
import traceback

_slot_errors: list[str] = []  # tracebacks of exceptions raised in slots (PythonQt prints them)


def slot_errors() -> list[str]:
    return _slot_errors


def _arity(slot) -> int | None:
    """How many positional arguments ``slot`` takes (None: any number)."""
    try:
        parameters = inspect.signature(slot).parameters.values()
    except (TypeError, ValueError):
        return None
    count = 0
    for parameter in parameters:
        if parameter.kind == parameter.VAR_POSITIONAL:
            return None
        if parameter.kind in (parameter.POSITIONAL_ONLY, parameter.POSITIONAL_OR_KEYWORD):
            count += 1
    return count


class BoundSignal:
    """One object's signal: slots are called in connection order with the arguments they take."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._slots: list = []

    def connect(self, slot) -> None:
        self._slots.append(slot)

    def disconnect(self, slot=None) -> None:
        if slot is None:
            self._slots.clear()
        elif slot in self._slots:
            self._slots.remove(slot)

    def emit(self, *arguments) -> None:
        for slot in list(self._slots):
            count = _arity(slot)
            try:
                slot(*(arguments if count is None else arguments[:count]))
            except Exception:
                text = traceback.format_exc()
                _slot_errors.append(text)
                logging.error("exception in a slot of %s:\n%s", self.name, text)

    def __call__(self, *arguments) -> None:
        self.emit(*arguments)


class Signal:
    """A signal declared on a class; each instance gets its own :class:`BoundSignal`."""

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, instance, owner=None):
        if instance is None:
            return self
        signals = instance.__dict__.setdefault("_signals", {})
        if self.name not in signals:
            signals[self.name] = BoundSignal(f"{type(instance).__name__}.{self.name}")
        return signals[self.name]


def qproperty(name: str, default=None, signal: str | None = None, convert=None):
    """A Qt property stored on the instance; a change (and only a change) emits ``signal(value)``."""

    def getter(self):
        return self.__dict__.get("_p_" + name, default)

    def setter(self, value):
        if convert is not None:
            value = convert(self, value)
        old = getter(self)
        self.__dict__["_p_" + name] = value
        if signal is not None and old != value:
            getattr(self, signal).emit(value)

    return property(getter, setter)


class Qt:
    WaitCursor = 3
    ArrowCursor = 0
    ShiftModifier = 0x02000000
    NoModifier = 0
    Vertical = 2
    Horizontal = 1
    AlignLeft = 1
    AlignCenter = 0x84
    Checked = 2
    Unchecked = 0


class QObject:
    destroyed = Signal()
    objectNameChanged = Signal()

    def __init__(self, parent=None) -> None:
        self._children: list[QObject] = []
        self._parent = None
        self._dynamic: dict = {}
        self._deleted = False
        if parent is not None:
            self.setParent(parent)

    objectName = qproperty("objectName", "", "objectNameChanged")

    @property
    def name(self) -> str:  # PythonQt's alias of objectName
        return self.objectName

    @name.setter
    def name(self, value) -> None:
        self.objectName = value

    def className(self) -> str:
        return type(self).__name__

    def isWidgetType(self) -> bool:
        return False

    def parent(self):
        return self._parent

    def setParent(self, parent) -> None:
        if self._parent is not None and self in self._parent._children:
            self._parent._children.remove(self)
        self._parent = parent
        if parent is not None:
            parent._children.append(self)

    def children(self) -> list:
        return list(self._children)

    def findChildren(self, kind=None, name: str | None = None) -> list:
        found = []
        for child in self._children:
            if (kind is None or isinstance(child, kind)) and (name is None or child.objectName == name):
                found.append(child)
            found.extend(child.findChildren(kind, name))
        return found

    def findChild(self, kind=None, name: str | None = None):
        found = self.findChildren(kind, name)
        return found[0] if found else None

    def property(self, name: str):
        if name in self._dynamic:
            return self._dynamic[name]
        attribute = getattr(type(self), name, None)
        if isinstance(attribute, property):
            return getattr(self, name)
        return None

    def setProperty(self, name: str, value) -> bool:
        attribute = getattr(type(self), name, None)
        if isinstance(attribute, property) and attribute.fset is not None:
            setattr(self, name, value)
            return True
        self._dynamic[name] = value
        return False

    def dynamicPropertyNames(self) -> list:
        return list(self._dynamic)

    def _signal(self, signature: str) -> BoundSignal:
        signal = getattr(self, signature.split("(", 1)[0].strip(), None)
        if not isinstance(signal, BoundSignal):
            raise AttributeError(f"{type(self).__name__} has no signal {signature}")
        return signal

    def connect(self, signature, slot, *rest) -> bool:
        if not isinstance(signature, str):  # QObject.connect(sender, signal, receiver/slot) form
            sender, signature, slot = signature, slot, rest[-1]
            sender._signal(signature).connect(slot)
            return True
        self._signal(signature).connect(slot)
        return True

    def disconnect(self, signature, slot=None) -> bool:
        self._signal(signature).disconnect(slot)
        return True

    def blockSignals(self, block: bool) -> bool:
        return False

    def deleteLater(self) -> None:
        if not self._deleted:
            self._deleted = True
            self.destroyed.emit(self)
            self.setParent(None)

    def __bool__(self) -> bool:
        return not self._deleted


class QLayout(QObject):
    def __init__(self, parent=None) -> None:
        super().__init__(None)
        self._widget = None
        self._items: list = []
        if isinstance(parent, QWidget):
            parent.setLayout(self)

    def _owner(self):
        return self._widget

    def addWidget(self, widget, *arguments) -> None:
        self._items.append(widget)
        if self._widget is not None:
            widget.setParent(self._widget)

    def addLayout(self, layout, *arguments) -> None:
        self._items.append(layout)
        layout._widget = self._widget
        for item in layout._items:
            if isinstance(item, QWidget) and self._widget is not None:
                item.setParent(self._widget)

    def addRow(self, label, field=None) -> None:
        for item in (label, field):
            if isinstance(item, QLayout):
                self.addLayout(item)
            elif isinstance(item, QWidget):
                self.addWidget(item)

    def addStretch(self, *arguments) -> None:
        pass

    def addItem(self, item) -> None:
        pass

    def count(self) -> int:
        return len(self._items)

    def itemAt(self, index: int):
        return self._items[index]

    def setContentsMargins(self, *arguments) -> None:
        pass

    def setSpacing(self, *arguments) -> None:
        pass


class QVBoxLayout(QLayout):
    pass


class QHBoxLayout(QLayout):
    pass


class QGridLayout(QLayout):
    pass


class QFormLayout(QLayout):
    pass


class QWidget(QObject):
    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self._layout = None
        self._shown = False

    enabled = qproperty("enabled", True)
    toolTip = qproperty("toolTip", "")
    windowTitle = qproperty("windowTitle", "")
    visible = property(lambda self: self.__dict__.get("_visible", True), lambda self, v: self.setVisible(v))

    def isWidgetType(self) -> bool:
        return True

    def setVisible(self, visible: bool) -> None:
        self.__dict__["_visible"] = bool(visible)

    def isVisible(self) -> bool:
        return self.visible

    def isEnabled(self) -> bool:
        return self.enabled

    def setEnabled(self, enabled: bool) -> None:
        self.enabled = bool(enabled)

    def setToolTip(self, text: str) -> None:
        self.toolTip = text

    def show(self) -> None:
        self._shown = True
        self.setVisible(True)

    def hide(self) -> None:
        self.setVisible(False)

    def close(self) -> bool:
        self.setVisible(False)
        return True

    def layout(self):
        return self._layout

    def setLayout(self, layout) -> None:
        self._layout = layout
        layout._widget = self
        for item in layout._items:
            if isinstance(item, QWidget):
                item.setParent(self)

    def setSizePolicy(self, *arguments) -> None:
        pass

    def setMinimumWidth(self, *arguments) -> None:
        pass

    def setMinimumHeight(self, *arguments) -> None:
        pass

    def update(self) -> None:
        pass

    def repaint(self) -> None:
        pass


class QFrame(QWidget):
    pass


class QMainWindow(QWidget):
    pass


class QLabel(QWidget):
    def __init__(self, text="", parent=None) -> None:
        if isinstance(text, QObject):
            text, parent = "", text
        super().__init__(parent)
        self.text = text

    text = qproperty("text", "")
    wordWrap = qproperty("wordWrap", False)


class QAbstractButton(QWidget):
    clicked = Signal()
    toggled = Signal()
    pressed = Signal()
    released = Signal()

    def __init__(self, text="", parent=None) -> None:
        if isinstance(text, QObject):
            text, parent = "", text
        super().__init__(parent)
        self.text = text

    text = qproperty("text", "")
    checkable = qproperty("checkable", False)
    icon = qproperty("icon", None)

    @property
    def checked(self) -> bool:
        return self.__dict__.get("_checked", False)

    @checked.setter
    def checked(self, value) -> None:
        value = bool(value) and (self.checkable or isinstance(self, (QCheckBox, QRadioButton)))
        if value != self.checked:
            self.__dict__["_checked"] = value
            self.toggled.emit(value)
            self._state_changed(value)

    def _state_changed(self, value: bool) -> None:
        pass

    def isChecked(self) -> bool:
        return self.checked

    def setChecked(self, value: bool) -> None:
        self.checked = value

    def setText(self, text: str) -> None:
        self.text = text

    def click(self) -> None:
        """What a user's click does: nothing on a disabled or hidden button."""
        if not (self.enabled and self.visible):
            return
        if self.checkable or isinstance(self, (QCheckBox, QRadioButton)):
            self.checked = not self.checked
        self.pressed.emit()
        self.released.emit()
        self.clicked.emit(self.checked)


class QPushButton(QAbstractButton):
    pass


class QToolButton(QAbstractButton):
    def setDefaultAction(self, action) -> None:
        self._default_action = action

    def defaultAction(self):
        return getattr(self, "_default_action", None)

    def setMenu(self, menu) -> None:
        pass

    def setPopupMode(self, mode) -> None:
        pass

    def setToolButtonStyle(self, style) -> None:
        pass

    MenuButtonPopup = 1


class QCheckBox(QAbstractButton):
    stateChanged = Signal()

    def _state_changed(self, value: bool) -> None:
        self.stateChanged.emit(Qt.Checked if value else Qt.Unchecked)


class QRadioButton(QAbstractButton):
    pass


class QGroupBox(QWidget):
    toggled = Signal()
    title = qproperty("title", "")
    checkable = qproperty("checkable", False)
    checked = qproperty("checked", True, "toggled")


def _to_int(self, value):
    return round(float(value))


class QComboBox(QWidget):
    currentIndexChanged = Signal()
    currentTextChanged = Signal()
    activated = Signal()

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self._items: list[tuple[str, object]] = []
        self._index = -1

    def addItem(self, text, data=None) -> None:
        self._items.append((str(text), data))
        if self._index == -1:
            self._set_index(0)

    def addItems(self, texts) -> None:
        for text in texts:
            self.addItem(text)

    def clear(self) -> None:
        self._items.clear()
        self._set_index(-1)

    def count(self) -> int:
        return len(self._items)

    def itemText(self, index: int) -> str:
        return self._items[index][0]

    def itemData(self, index: int):
        return self._items[index][1]

    def findText(self, text: str) -> int:
        return next((i for i, (t, _) in enumerate(self._items) if t == text), -1)

    def _set_index(self, index: int) -> None:
        index = int(index)
        if not -1 <= index < len(self._items):
            index = -1
        if index != self._index:
            self._index = index
            self.currentIndexChanged.emit(index)
            self.currentTextChanged.emit(self.currentText)

    currentIndex = property(lambda self: self._index, lambda self, value: self._set_index(value))

    @property
    def currentText(self) -> str:
        return self._items[self._index][0] if self._index >= 0 else ""

    @currentText.setter
    def currentText(self, text: str) -> None:
        index = self.findText(text)
        if index >= 0:
            self._set_index(index)

    def setCurrentIndex(self, index: int) -> None:
        self.currentIndex = index

    def setCurrentText(self, text: str) -> None:
        self.currentText = text


class _Range(QWidget):
    """The value/minimum/maximum logic of Qt's spin boxes and sliders: the value is kept in range."""

    valueChanged = Signal()
    _integer = False

    def _bounded(self, value):
        value = min(max(value, self.minimum), self.maximum)
        if self._integer:
            return round(value)
        decimals = self.decimals
        return float(round(value, decimals)) if decimals is not None else float(value)

    decimals = None
    singleStep = qproperty("singleStep", 1)
    suffix = qproperty("suffix", "")
    prefix = qproperty("prefix", "")

    @property
    def value(self):
        return self.__dict__.get("_value", self._bounded(0))

    @value.setter
    def value(self, value) -> None:
        new = self._bounded(float(value))
        if new != self.value:
            self.__dict__["_value"] = new
            self.valueChanged.emit(new)
        else:
            self.__dict__["_value"] = new

    def _set_bound(self, name: str, value) -> None:
        self.__dict__["_" + name] = int(value) if self._integer else float(value)
        if name == "minimum" and self.maximum < self.minimum:
            self.__dict__["_maximum"] = self.minimum
        if name == "maximum" and self.minimum > self.maximum:
            self.__dict__["_minimum"] = self.maximum
        self.value = self.value

    minimum = property(lambda self: self.__dict__.get("_minimum", 0), lambda self, v: self._set_bound("minimum", v))
    maximum = property(lambda self: self.__dict__.get("_maximum", 99), lambda self, v: self._set_bound("maximum", v))

    def setValue(self, value) -> None:
        self.value = value

    def setRange(self, minimum, maximum) -> None:
        self.minimum, self.maximum = minimum, maximum

    def setMinimum(self, value) -> None:
        self.minimum = value

    def setMaximum(self, value) -> None:
        self.maximum = value


class QSpinBox(_Range):
    _integer = True


class QSlider(QSpinBox):
    pass


class QDoubleSpinBox(_Range):
    decimals = qproperty("decimals", 2, convert=_to_int)

    def setDecimals(self, decimals: int) -> None:
        self.decimals = decimals
        self.value = self.value


class QLineEdit(QWidget):
    textChanged = Signal()
    editingFinished = Signal()
    text = qproperty("text", "", "textChanged")
    placeholderText = qproperty("placeholderText", "")


class QTextEdit(QWidget):
    textChanged = Signal()

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self._text = ""

    def toPlainText(self) -> str:
        return self._text

    def setPlainText(self, text: str) -> None:
        if text != self._text:
            self._text = text
            self.textChanged.emit()


class QDialog(QWidget):
    accepted = Signal()
    rejected = Signal()
    finished = Signal()
    modal = qproperty("modal", False)

    def exec_(self) -> int:
        return 0

    exec = exec_

    def accept(self) -> None:
        self.close()
        self.accepted.emit()

    def reject(self) -> None:
        self.close()
        self.rejected.emit()


class QProgressDialog(QDialog):
    """A progress dialog whose Cancel button a test (a user) can press: :meth:`cancel`."""

    canceled = Signal()
    opened: list[QProgressDialog] = []

    def __init__(self, parent=None) -> None:
        super().__init__(parent if isinstance(parent, QObject) else None)
        self.wasCanceled = False
        self.values: list[int] = []
        self.labels: list[str] = []
        QProgressDialog.opened.append(self)
        self.show()

    minimumDuration = qproperty("minimumDuration", 4000)
    maximum = qproperty("maximum", 100)
    minimum = qproperty("minimum", 0)
    autoClose = qproperty("autoClose", True)

    @property
    def value(self) -> int:
        return self.values[-1] if self.values else 0

    @value.setter
    def value(self, value) -> None:
        self.values.append(int(value))

    @property
    def labelText(self) -> str:
        return self.labels[-1] if self.labels else ""

    @labelText.setter
    def labelText(self, text) -> None:
        self.labels.append(str(text))

    def setValue(self, value) -> None:
        self.value = value

    def setLabelText(self, text) -> None:
        self.labelText = text

    def cancel(self) -> None:
        self.wasCanceled = True
        self.canceled.emit()

    def close(self) -> bool:
        if self in QProgressDialog.opened:
            QProgressDialog.opened.remove(self)
        return super().close()


class QMessageBox(QDialog):
    Ok, Cancel, Yes, No, Retry, Close = 0x400, 0x400000, 0x4000, 0x10000, 0x80000, 0x200000
    NoIcon, Information, Warning, Critical, Question = 0, 1, 2, 3, 4
    answer = Ok  # what every message box answers (a test sets it)
    shown: list[str] = []

    text = qproperty("text", "")
    detailedText = qproperty("detailedText", "")
    informativeText = qproperty("informativeText", "")
    icon = qproperty("icon", 0)
    standardButtons = qproperty("standardButtons", Ok)

    def setDontShowAgainVisible(self, visible) -> None:
        pass

    def exec_(self) -> int:
        QMessageBox.shown.append(self.text)
        return QMessageBox.answer

    exec = exec_


class QMenu(QWidget):
    def addAction(self, action) -> None:
        pass


class QAction(QObject):
    triggered = Signal()

    def __init__(self, text="", parent=None) -> None:
        super().__init__(parent if isinstance(parent, QObject) else None)
        self.text = text

    text = qproperty("text", "")
    checkable = qproperty("checkable", False)


class QSizePolicy:
    Preferred, Expanding, Fixed, Minimum, Maximum = 5, 7, 0, 1, 4

    def __init__(self, *arguments) -> None:
        pass


class QIcon:
    def __init__(self, path: str = "") -> None:
        self.path = path

    def isNull(self) -> bool:
        return not self.path


class QUrl:
    TolerantMode = 0

    def __init__(self, url: str = "", mode: int = 0) -> None:
        self.url = url

    def toString(self) -> str:
        return self.url


class QDesktopServices:
    opened: list[str] = []

    @staticmethod
    def openUrl(url) -> bool:
        QDesktopServices.opened.append(url.toString())
        return True


class QSettings(QObject):
    """Application settings: one in-memory store for the whole session."""

    _store: dict = {}

    def value(self, key: str, default=None):
        return QSettings._store.get(key, default)

    def setValue(self, key: str, value) -> None:
        QSettings._store[key] = value

    def contains(self, key: str) -> bool:
        return key in QSettings._store

    def remove(self, key: str) -> None:
        QSettings._store.pop(key, None)


class QTimer(QObject):
    timeout = Signal()
    _queued: list = []

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.interval = 0
        self.singleShot_ = False
        self._active = False

    @staticmethod
    def singleShot(msec, callback) -> None:
        QTimer._queued.append(callback)

    def setInterval(self, msec) -> None:
        self.interval = int(msec)

    def setSingleShot(self, single: bool) -> None:
        self.singleShot_ = bool(single)

    def start(self, msec=None) -> None:
        if self._active:
            return
        self._active = True
        QTimer._queued.append(self._fire)

    def stop(self) -> None:
        self._active = False

    def isActive(self) -> bool:
        return self._active

    def _fire(self) -> None:
        if self._active:
            self.timeout.emit()
            if not self.singleShot_:
                QTimer._queued.append(self._fire)
            else:
                self._active = False

    @staticmethod
    def run_queued() -> None:
        queued, QTimer._queued[:] = list(QTimer._queued), []
        for callback in queued:
            try:
                callback()
            except Exception:
                _slot_errors.append(traceback.format_exc())


class QFile:
    ReadOnly = 1
    Text = 16

    def __init__(self, path: str) -> None:
        self.path = str(path)

    def exists(self) -> bool:
        import os

        return os.path.isfile(self.path)

    def open(self, mode) -> bool:
        return self.exists()

    def close(self) -> None:
        pass

    def fileName(self) -> str:
        return self.path


class QUiLoader:
    """Builds a widget tree from a Qt Designer ``.ui`` file (see :mod:`slicer_harness.uiloader`)."""

    def load(self, qfile, parent=None):
        from .uiloader import load_ui

        return load_ui(qfile.path, parent)


class QCursor:
    def __init__(self, shape=0) -> None:
        self._shape = shape

    def shape(self):
        return self._shape


class QApplication(QObject):
    """The application's override-cursor stack (``slicer.app`` is the application)."""

    _cursors: list = []

    @staticmethod
    def setOverrideCursor(cursor) -> None:
        QApplication._cursors.append(cursor if isinstance(cursor, QCursor) else QCursor(cursor))

    @staticmethod
    def restoreOverrideCursor() -> None:
        if QApplication._cursors:
            QApplication._cursors.pop()

    @staticmethod
    def overrideCursor():
        return QApplication._cursors[-1] if QApplication._cursors else None


class QColor:
    HexRgb, HexArgb = 0, 1

    def __init__(self, value: str = "#000000") -> None:
        self._name = str(value)

    def name(self, format: int = 0) -> str:
        return self._name

    def setNamedColor(self, value: str) -> None:
        self._name = str(value)

    def __eq__(self, other) -> bool:
        return isinstance(other, QColor) and other._name == self._name


class QFont:
    pass


class QKeySequence:
    def __init__(self, text: str = "") -> None:
        self.text = text


class QShortcut(QObject):
    activated = Signal()


class QThread(QObject):
    @staticmethod
    def currentThread():
        return None


class QProgressBar(QWidget):
    value = qproperty("value", 0)
    maximum = qproperty("maximum", 100)


class QPlainTextEdit(QTextEdit):
    pass
