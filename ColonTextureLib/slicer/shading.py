"""The two-texture shading on Slicer's own actors, kept across scene loads and new views.

Slicer's model display node shows one texture; the two-texture shading is asked for by an
attribute of the display node (:func:`set_shading`, saved with the scene) and put on Slicer's own
actor, in each 3D view, by a :class:`ShadingKeeper` that looks before every render (so a new
actor after a scene load or in a new view is shaded on its first frame). Slicer does not save a
display node's texture connection either; the texture volume is referenced from the model
(:data:`TEXTURE_REFERENCE`) and reconnected by the keeper or :func:`reattach_textures`. A baked
normal map (paper 2.2) is a 16-bit vector volume referenced from the model
(:data:`NORMAL_MAP_REFERENCE`); the keeper shades with it wherever the model has one.
"""

from __future__ import annotations

import logging

import numpy as np
import vtk
from vtk.util import numpy_support

from ..errors import InputError
from ..outputs import METHODS, TEXTURE_NAMES
from .scene import add_texture_volume

__all__ = [
    "NORMAL_MAP_REFERENCE",
    "SHADING_ATTRIBUTE",
    "TEXTURE_REFERENCE",
    "ShadingKeeper",
    "attach_texture",
    "keep_normal_map",
    "keep_shading",
    "normal_map_of",
    "reattach_textures",
    "set_shading",
    "shading_of",
]

TEXTURE_REFERENCE = "colonTextureTexture"  # colon model -> the texture's vector volume
SHADING_ATTRIBUTE = "ColonTexture.Shading"  # on a model display node: "METHOD TEXTURE"
NORMAL_MAP_REFERENCE = "colonTextureNormalMap"  # colon model -> vector volume with the baked normal map (16 bit)


def attach_texture(model_node, texture_volume) -> None:
    """Show ``texture_volume`` on the model and reference it from the model (saved with the scene)."""
    model_node.GetDisplayNode().SetTextureImageDataConnection(texture_volume.GetImageDataConnection())
    model_node.SetNodeReferenceID(TEXTURE_REFERENCE, texture_volume.GetID())


def reattach_textures(scene) -> int:
    """Reconnect referenced textures after a scene load (Slicer does not save the connection)."""
    count = 0
    for i in range(scene.GetNumberOfNodesByClass("vtkMRMLModelNode")):
        model = scene.GetNthNodeByClass(i, "vtkMRMLModelNode")
        texture = model.GetNodeReference(TEXTURE_REFERENCE)
        if texture is not None and model.GetDisplayNode() is not None:
            model.GetDisplayNode().SetTextureImageDataConnection(texture.GetImageDataConnection())
            count += 1
    return count


def keep_normal_map(scene, model, normal_map, name: str) -> None:
    """Keep a baked normal map with the model (a hidden 16-bit vector volume), or drop an old one.

    Parameters
    ----------
    scene
        The ``vtkMRMLScene``.
    model
        The colon model.
    normal_map
        A :class:`~ColonTextureLib.outputs.normal_map.NormalMap`, or None (a run that baked none).
    name
        The input's name, for a new volume's name.
    """
    from ..outputs.normal_map import encode  # (heavy: SciPy's sparse matrices; Slicer's start-up stays light)

    volume = model.GetNodeReference(NORMAL_MAP_REFERENCE)
    if normal_map is None:
        if volume is not None:
            model.RemoveNodeReferenceIDs(NORMAL_MAP_REFERENCE)
            scene.RemoveNode(volume)
        return
    volume = add_texture_volume(scene, encode(normal_map.normals), f"{name} colon normal map", volume)
    volume.SetHideFromEditors(True)
    model.SetNodeReferenceID(NORMAL_MAP_REFERENCE, volume.GetID())


def normal_map_of(model_node) -> np.ndarray | None:
    """The model's baked normal map as ``(height, width, 3)`` (T, B, N) components, or None."""
    from ..outputs.normal_map import decode  # (heavy: SciPy's sparse matrices; Slicer's start-up stays light)

    volume = model_node.GetNodeReference(NORMAL_MAP_REFERENCE) if model_node is not None else None
    image = volume.GetImageData() if volume is not None else None
    if image is None:
        return None
    width, height, _ = image.GetDimensions()
    pixels = numpy_support.vtk_to_numpy(image.GetPointData().GetScalars()).reshape(height, width, -1)
    return decode(pixels[::-1].copy())


def set_shading(model_node, texture: str = "mucosa", method: str = "two-texture") -> None:
    """Ask for ``method`` shading with ``texture`` on the model (a display node attribute, saved with the scene).

    Every :class:`ShadingKeeper` applies it to the actor of that display node in its view, now and
    whenever Slicer makes a new actor (a scene load, a new 3D view, a layout change).

    Parameters
    ----------
    model_node
        A textured colon model (``TextureCoordinates``).
    texture
        A texture name (:data:`~ColonTextureLib.outputs.render.TEXTURE_CHOICES`).
    method
        A shading method (:data:`~ColonTextureLib.outputs.METHODS`).
    """
    if method not in METHODS or texture not in TEXTURE_NAMES:
        msg = f"shading needs a method in {METHODS} and a texture in {TEXTURE_NAMES}, got {method!r}, {texture!r}"
        raise InputError(msg)
    display = model_node.GetDisplayNode()
    if display is None:
        msg = f"'{model_node.GetName()}' has no display node"
        raise InputError(msg)
    display.SetAttribute(SHADING_ATTRIBUTE, f"{method} {texture}")  # a modified display node: views render
    for keeper in list(_KEEPERS.values()):
        keeper.wake()


def shading_of(display_node) -> tuple[str, str] | None:
    """``(method, texture)`` a display node asks for (:func:`set_shading`), or None."""
    value = display_node.GetAttribute(SHADING_ATTRIBUTE) if display_node is not None else None
    if not value:
        return None
    method, _, texture = value.partition(" ")
    return method, texture


_SAMPLERS = ("texture1", "texture2", "colonTexture", "normalMap")  # the property textures apply_shading binds
_MARKER = "colontextureCopied"  # on a backface property: its copied textures hold their references
_SPARE_REFERENCES = 16  # per shading texture, against property copies between two renders


class ShadingKeeper:
    """Keeps the requested shading on the model actors of one 3D view.

    While the scene holds a model that asks for shading (:func:`set_shading`), it observes the
    view's renderer and, before every render, gives each such model's actor in this view that
    shading, unless that actor already has it. A new actor (scene load, new view) is therefore
    shaded on its first frame, with or without the module open; a texture reference saved with the
    scene is reconnected on the way (:func:`reattach_textures`). In a scene without such a model it
    does no work at render time: it only watches the scene for one being added or loaded.

    Parameters
    ----------
    displayable_manager
        The view's ``vtkMRMLModelDisplayableManager``.
    """

    def __init__(self, displayable_manager) -> None:
        self.manager = displayable_manager
        self.renderer = displayable_manager.GetRenderer()
        self.applied = 0  # how many times shading was (re)applied, for tests and logs
        self.retired: list = []  # textures replaced by a later shading, kept until close()
        self._marker = vtk.vtkTexture()
        self._signatures: dict[str, tuple] = {}
        self._observer = None  # the renderer's StartEvent, observed only while a shaded model exists
        self.renders_seen = 0  # renders this keeper ran before (for tests: none in a scene without one)
        self._scene = displayable_manager.GetMRMLScene()
        self._scene_observers = []
        if self._scene is not None:
            for event in (self._scene.NodeAddedEvent, self._scene.EndImportEvent):
                self._scene_observers.append(self._scene.AddObserver(event, self._scene_changed))
        self.wake()

    def _shaded_models_in_scene(self) -> bool:
        scene = self.manager.GetMRMLScene()
        if scene is None:
            return False
        displays = scene.GetNodesByClass("vtkMRMLModelDisplayNode")
        for index in range(displays.GetNumberOfItems()):
            display = displays.GetItemAsObject(index)
            if shading_of(display) and display.GetDisplayableNode() is not None:  # (not one left by a removed model)
                return True
        return False

    def wake(self) -> None:
        """Watch the renderer again when the scene has a shaded model (set_shading, a load, a new node)."""
        if self._observer is None and self._shaded_models_in_scene():
            self._observer = self.renderer.AddObserver(vtk.vtkCommand.StartEvent, self._before_render)

    def _sleep(self) -> None:
        if self._observer is not None:
            self.renderer.RemoveObserver(self._observer)
            self._observer = None

    def _scene_changed(self, caller=None, event=None) -> None:
        if self._observer is None:
            self.wake()

    def _before_render(self, caller=None, event=None) -> None:
        self.renders_seen += 1
        try:
            if not self._shaded_models_in_scene():  # the last shaded model went: no more work per render
                self._sleep()
                return
            self.update()
        except Exception:
            logging.exception("ColonTexture: could not apply the two-texture shading")

    def update(self) -> int:
        """Shade the actors that need it now; returns how many were (re)shaded.

        Runs at the start of every render of the view (the renderer's StartEvent), when the
        displayable manager's actors are current. Textures an earlier shading bound are kept
        alive (:attr:`retired`): freeing a texture in the middle of a render crashes VTK.
        """
        from ..outputs.render import apply_shading, v_repeats_of  # (imported here: Slicer's start-up stays light)

        scene = self.manager.GetMRMLScene()
        if scene is None:
            return 0
        count = 0
        props = self.renderer.GetViewProps()
        # the renderer's own props: the manager's ID -> actor map can hold an actor already deleted
        for actor in [props.GetItemAsObject(i) for i in range(props.GetNumberOfItems())]:
            if actor is None or not actor.IsA("vtkActor"):
                continue
            display = scene.GetNodeByID(self.manager.GetIDByActor(actor) or "")
            if display is None or not display.IsA("vtkMRMLModelDisplayNode"):
                continue
            wanted = shading_of(display)
            model = display.GetDisplayableNode()
            if wanted is None or model is None or model.GetPolyData() is None:
                continue
            texture = model.GetNodeReference(TEXTURE_REFERENCE)
            if texture is not None and display.GetTextureImageDataConnection() is None:
                display.SetTextureImageDataConnection(texture.GetImageDataConnection())
            polydata = model.GetPolyData()
            if polydata.GetPointData().GetTCoords() is None:
                continue
            key = actor.GetAddressAsString("vtkObject")
            relief = model.GetNodeReference(NORMAL_MAP_REFERENCE)
            relief_image = relief.GetImageData() if relief is not None else None
            signature = (*wanted, v_repeats_of(polydata), relief_image.GetMTime() if relief_image else None)
            bound = [actor.GetProperty().GetTexture(n) for n in _SAMPLERS]
            if self._signatures.get(key) != signature or all(t is None for t in bound):
                self.retired.extend(t for t in bound if t is not None)
                mapped = normal_map_of(model) if relief_image is not None else None
                apply_shading(actor, polydata, method=wanted[0], texture=wanted[1], normal_map=mapped)
                for name in _SAMPLERS:
                    texture = actor.GetProperty().GetTexture(name)
                    if texture is not None and texture not in bound:
                        for _ in range(_SPARE_REFERENCES):
                            texture.Register(None)
                self._signatures[key] = signature
                count += 1
            self._legitimise_backface_copies(actor)
        self.applied += count
        return count

    def _legitimise_backface_copies(self, actor) -> None:
        """Work around VTK's ``vtkProperty::DeepCopy``, which copies named textures without a reference.

        Slicer's model displayable manager deep-copies the actor's property into its backface
        property on every display update; the copy's later removal then releases a reference it
        never took, and the shading's textures are freed while in use (a crash). After each such
        copy (detected by a marker texture the copy removes) the copied textures get the
        reference the copy should have taken; spare references cover several copies between
        two renders.
        """
        back = actor.GetBackfaceProperty()
        if back is None or back.GetTexture(_MARKER) is not None:
            return
        for name in _SAMPLERS:
            texture = back.GetTexture(name)
            if texture is not None:
                texture.Register(back)
        back.SetTexture(_MARKER, self._marker)

    def close(self) -> None:
        """Stop watching the view and the scene."""
        self._sleep()
        for tag in self._scene_observers:
            self._scene.RemoveObserver(tag)
        self._scene_observers = []


_KEEPERS: dict[str, ShadingKeeper] = {}


def keep_shading(displayable_manager) -> ShadingKeeper:
    """The one :class:`ShadingKeeper` of a view's model displayable manager (made on first call)."""
    key = displayable_manager.GetAddressAsString("vtkObject")
    keeper = _KEEPERS.get(key)
    if keeper is None or keeper.manager is not displayable_manager:
        keeper = _KEEPERS[key] = ShadingKeeper(displayable_manager)
    return keeper
