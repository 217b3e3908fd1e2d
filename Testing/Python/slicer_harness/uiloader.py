"""Qt Designer ``.ui`` files made into the stand-in widgets, as ``QUiLoader`` makes them in Slicer.

Widgets are made by class name from the classes Slicer registers (Qt, CTK, qMRML, qSlicer); a class
it does not know is an error here (Slicer would fall back to the base class and show a broken
panel). Properties are applied in file order; a name the class has no property for becomes a
dynamic property (``stdset="0"`` or not, as ``QObject::setProperty`` does); combo box items are
added; ``<connections>`` are made between the named objects.
"""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree

from . import ctk, qt, widgets


def _classes() -> dict:
    found = {}
    for source in (qt, ctk):
        for name in dir(source):
            value = getattr(source, name)
            if isinstance(value, type) and issubclass(value, (qt.QObject,)):
                found[name] = value
    found.update(widgets.WIDGETS)
    return found


def _value(element):
    """The Python value of a ``<property>``'s child element."""
    kind, text = element.tag, (element.text or "")
    if kind in ("string", "cstring"):
        return text
    if kind == "bool":
        return text.strip().lower() == "true"
    if kind == "number":
        return int(text)
    if kind in ("double", "float"):
        return float(text)
    if kind == "stringlist":
        return [item.text or "" for item in element.findall("string")]
    if kind == "set":
        return text
    if kind == "enum":
        return text
    if kind in ("rect", "size", "sizepolicy", "font", "iconset", "pixmap", "color", "point"):
        return {child.tag: child.text for child in element}
    raise ValueError(f"unsupported .ui property type <{kind}>")


def _set_set(widget, name: str, text: str) -> None:
    """A ``<set>`` such as ``ctkPathLineEdit::Dirs|ctkPathLineEdit::Writable`` as the OR of the class's flags."""
    value = 0
    for flag in text.split("|"):
        value |= getattr(type(widget), flag.strip().split("::")[-1])
    widget.setProperty(name, value)


def _apply_properties(widget, element) -> None:
    for prop in element.findall("property"):
        name = prop.get("name")
        value_element = prop[0] if len(prop) else None
        if value_element is None:
            continue
        if value_element.tag == "set":
            _set_set(widget, name, value_element.text or "")
            continue
        value = _value(value_element)
        if name == "objectName":
            widget.objectName = value
        elif prop.get("stdset") == "0":
            widget._dynamic[name] = value
        else:
            widget.setProperty(name, value)


def _build_widget(element, parent, classes, named):
    class_name = element.get("class")
    if class_name not in classes:
        raise RuntimeError(f"the .ui names widget class {class_name!r}, which Slicer does not provide")
    widget = classes[class_name](parent)
    widget.objectName = element.get("name", "")
    named[widget.objectName] = widget
    _apply_properties(widget, element)
    for item in element.findall("item"):  # combo box items
        text = item.find("property/string")
        widget.addItem(text.text if text is not None and text.text else "")
    for child in element:
        if child.tag == "layout":
            layout = _build_layout(child, widget, classes, named)
            widget.setLayout(layout)
        elif child.tag == "widget":
            _build_widget(child, widget, classes, named)
    return widget


def _build_layout(element, owner, classes, named):
    class_name = element.get("class")
    if class_name not in classes:
        raise RuntimeError(f"the .ui names layout class {class_name!r}, which Qt does not provide")
    layout = classes[class_name]()
    layout.objectName = element.get("name", "")
    layout._widget = owner
    for item in element.findall("item"):
        for child in item:
            if child.tag == "widget":
                layout.addWidget(_build_widget(child, owner, classes, named))
            elif child.tag == "layout":
                layout.addLayout(_build_layout(child, owner, classes, named))
    return layout


def load_ui(path: str, parent=None):
    """The top-level widget of the ``.ui`` file at ``path``, with its children and connections."""
    root = ElementTree.parse(path).getroot()
    classes = _classes()
    named: dict = {}
    top = root.find("widget")
    widget = _build_widget(top, parent, classes, named)
    for connection in root.findall("connections/connection"):
        sender = named[connection.findtext("sender")]
        receiver = named[connection.findtext("receiver")]
        slot = getattr(receiver, connection.findtext("slot").split("(", 1)[0])
        sender.connect(connection.findtext("signal"), slot)
    return widget
