"""Rendering half of paper section 2.5: the two-texture rotated-U shading in VTK, off screen.

The GLSL functions live in ``Resources/Shaders`` (complete shaders a simulator can use as they
are); VTK gets the same functions through ``vtkShaderProperty`` replacements of its polydata
shader templates, with the two textures bound to the actor's property. Methods:

``two-texture``  the paper's method: strip textures at U1 and U2 added (eq. 11-12);
``single``       one ordinary periodic texture, seam-free by picking one of three copies of U/2 per fragment;
``mirrored``     one texture at U1 (the traditional mirroring, with its fold artefacts);
``naive``        one texture at U/2 (a visible seam where U wraps).

Any method can add a baked normal map (``normal_map=``, :mod:`ColonTextureLib.outputs.normal_map`):
the atlas is sampled seam-free as the ``single`` method samples its texture, in the frame of the
mesh's ``Tangents``, ``Bitangents`` and ``Normals`` (``Resources/Shaders/normal_map.*``).

Off-screen rendering uses VTK's EGL (or OSMesa) window; on a machine without a GPU Mesa's
software EGL driver serves (Debian: ``libegl1 libgl1-mesa-dri``).
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import numpy as np
import vtk
from vtk.util import numpy_support
from vtkmodules import vtkRenderingOpenGL2

from ..fielddata import MEAN_RADIUS_MM, V_REPEATS, field_value
from . import METHODS, TEXTURE_NAMES, VIEWS
from .textures import read_png, strip_pair, write_png

__all__ = [
    "METHODS",
    "TEXTURE_CHOICES",
    "VIEWS",
    "ShaderError",
    "apply_shading",
    "camera_for_view",
    "make_actor",
    "normal_map_texture",
    "render",
    "render_png",
    "resources_dir",
    "shader_source",
    "v_repeats_of",
]

TEXTURE_CHOICES = TEXTURE_NAMES


class ShaderError(RuntimeError):
    """A shader failed to compile or link (the message holds the compiler's first error)."""


def resources_dir() -> Path:
    """The ``Resources`` folder (inside an installed package, or at the top of the source tree)."""
    package = Path(__file__).resolve().parent.parent
    for candidate in (package / "Resources", package.parent / "Resources"):
        if (candidate / "Shaders").is_dir():
            return candidate
    msg = f"ColonTexture's Resources folder (Shaders, Textures) was not found next to {package}"
    raise FileNotFoundError(msg)


def shader_source(name: str) -> str:
    """Text of ``Resources/Shaders/<name>`` (e.g. ``two_texture.frag``)."""
    return (resources_dir() / "Shaders" / name).read_text(encoding="utf-8")


def _block(name: str, stage: str) -> str:
    """The ``BEGIN colontexture <stage> functions`` block of a shader file."""
    text = shader_source(name)
    match = re.search(
        rf"// BEGIN colontexture {stage} functions\n(.*?)// END colontexture {stage} functions", text, re.S
    )
    if match is None:
        msg = f"{name} has no colontexture {stage} functions block"
        raise ShaderError(msg)
    return match.group(1)


def _texture(name: str | np.ndarray) -> vtk.vtkTexture:
    image = read_png(resources_dir() / "Textures" / f"{name}.png") if isinstance(name, str) else np.asarray(name)
    data = vtk.vtkImageData()
    data.SetDimensions(image.shape[1], image.shape[0], 1)
    data.GetPointData().SetScalars(
        numpy_support.numpy_to_vtk(np.ascontiguousarray(image[::-1]).reshape(-1, image.shape[2]), deep=True)
    )
    texture = vtk.vtkTexture()
    texture.SetInputData(data)
    texture.RepeatOn()
    texture.InterpolateOn()
    texture.MipmapOn()
    texture.SetColorModeToDirectScalars()
    return texture


def v_repeats_of(surface: vtk.vtkPolyData) -> float:
    """Texture repeats along V stored with the mesh (``VRepeats`` field data), else 1."""
    return float(field_value(surface, V_REPEATS, 1.0))


def _textures_for(method: str, texture) -> list[tuple[str, object]]:
    """(sampler name, committed texture name or image) for a method."""
    if not isinstance(texture, str):  # a periodic tile given as an image
        if method == "two-texture":
            first, second = strip_pair(texture)
            return [("texture1", first), ("texture2", second)]
        return [("colonTexture", texture)]
    if method == "two-texture":
        return [("texture1", f"{texture}_strip1"), ("texture2", f"{texture}_strip2")]
    return [("colonTexture", texture if texture != "strips" else "strips_strip1")]


def _vertex_code(method: str) -> tuple[str, str]:
    """(declarations, implementation) added to VTK's vertex shader (VTK declares the vRepeats uniform)."""
    if method == "single":
        return (
            _block("single_texture.vert", "vertex") + "out vec4 colontextureSeamST;\n",
            "colontextureSeamST = colontextureSeamCoordinates(tcoord, vRepeats);\n",
        )
    declarations = _block("two_texture.vert", "vertex") + "out vec2 colontextureUV1;\nout vec2 colontextureUV2;\n"
    if method == "two-texture":
        impl = (
            "vec2 colontextureMirrored = colontextureMirroredU(tcoord.x);\n"
            "colontextureUV1 = vec2(colontextureMirrored.x, tcoord.y * vRepeats);\n"
            "colontextureUV2 = vec2(colontextureMirrored.y, tcoord.y * vRepeats);\n"
        )
    elif method == "mirrored":
        impl = (
            "colontextureUV1 = vec2(colontextureMirroredU(tcoord.x).x, tcoord.y * vRepeats);\n"
            "colontextureUV2 = colontextureUV1;\n"
        )
    else:  # naive: U / 2 in [0, 1), jumping back to 0 where U wraps
        impl = "colontextureUV1 = vec2(0.5 * tcoord.x, tcoord.y * vRepeats);\ncolontextureUV2 = colontextureUV1;\n"
    return declarations, impl


def _fragment_code(method: str) -> tuple[str, str]:
    """(declarations, implementation) added to VTK's fragment shader."""
    modulate = "gl_FragData[0] = vec4(gl_FragData[0].rgb * colontextureAlbedo, gl_FragData[0].a);\n"
    if method == "single":
        return (
            "in vec4 colontextureSeamST;\n" + _block("single_texture.frag", "fragment"),
            "vec3 colontextureAlbedo = colontextureSeamless(colonTexture, colontextureSeamST);\n" + modulate,
        )
    declarations = "in vec2 colontextureUV1;\nin vec2 colontextureUV2;\n" + _block("two_texture.frag", "fragment")
    if method == "two-texture":
        impl = (
            "vec3 colontextureAlbedo = colontextureTwoTexture(texture1, texture2, colontextureUV1, colontextureUV2);\n"
        )
    else:
        impl = "vec3 colontextureAlbedo = texture(colonTexture, colontextureUV1).rgb;\n"
    return declarations, impl + modulate


def make_actor(
    surface: vtk.vtkPolyData,
    *,
    method: str = "two-texture",
    texture="mucosa",
    v_repeats: float | None = None,
    lighting: bool = True,
    extra_fragment_code: str = "",
    normal_map: np.ndarray | None = None,
) -> vtk.vtkActor:
    """A VTK actor that shades ``surface`` (with U, V TCoords) by one of :data:`METHODS`.

    Parameters
    ----------
    surface
        Mesh whose active TCoords are (U in [0, 2), V in [0, 1]).
    method
        One of :data:`METHODS`.
    texture
        One of :data:`TEXTURE_CHOICES` (the two-texture method uses its strip pair), or an
        ``(H, W, 3)`` uint8 image periodic in both axes (strip pair made from it).
    v_repeats
        Texture repeats along V (default: the mesh's ``VRepeats``).
    lighting
        False renders the texture unlit (flat), as the seam measurement needs.
    extra_fragment_code
        GLSL appended to the fragment implementation (used by the tests to provoke errors).
    normal_map
        A baked ``(height, width, 3)`` normal map (T, B, N components in [-1, 1]) to shade with
        (needs ``lighting``).

    Returns
    -------
    vtk.vtkActor
    """
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputData(surface)
    mapper.ScalarVisibilityOff()
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    prop = actor.GetProperty()
    prop.SetColor(1.0, 1.0, 1.0)
    if lighting:
        prop.SetAmbient(0.15)
        prop.SetDiffuse(0.85)
        prop.SetSpecular(0.15)
        prop.SetSpecularPower(20.0)
    else:
        prop.LightingOff()
    apply_shading(
        actor,
        surface,
        method=method,
        texture=texture,
        v_repeats=v_repeats,
        extra_fragment_code=extra_fragment_code,
        normal_map=normal_map if lighting else None,
    )
    return actor


def apply_shading(
    actor: vtk.vtkActor,
    surface: vtk.vtkPolyData,
    *,
    method: str = "two-texture",
    texture="mucosa",
    v_repeats: float | None = None,
    extra_fragment_code: str = "",
    normal_map: np.ndarray | None = None,
) -> vtk.vtkActor:
    """Give an existing actor (one of a 3D Slicer view, say) a method's textures and shader code.

    The actor's mapper must draw ``surface`` with its (U, V) texture coordinates active; its
    colour and lighting are left as they are. With ``normal_map`` (a baked atlas, see
    :func:`make_actor`) the mapper also passes the mesh's ``Tangents`` and ``Bitangents`` to the
    shaders and the lighting uses the mapped normal. Returns the actor.
    """
    if method not in METHODS:
        msg = f"unknown method {method!r} (choose from {', '.join(METHODS)})"
        raise ValueError(msg)
    if isinstance(texture, str) and texture not in TEXTURE_CHOICES:
        msg = f"unknown texture {texture!r} (choose from {', '.join(TEXTURE_CHOICES)})"
        raise ValueError(msg)
    if surface.GetPointData().GetTCoords() is None:
        msg = "the mesh has no texture coordinates (TextureCoordinates)"
        raise ValueError(msg)
    prop = actor.GetProperty()
    for uniform, name in _textures_for(method, texture):
        prop.SetTexture(uniform, _texture(name))
    shaders = actor.GetShaderProperty()
    shaders.ClearAllShaderReplacements()
    vs_dec, vs_impl = _vertex_code(method)
    fs_dec, fs_impl = _fragment_code(method)
    shaders.AddVertexShaderReplacement("//VTK::TCoord::Dec", True, "//VTK::TCoord::Dec\n" + vs_dec, False)
    shaders.AddVertexShaderReplacement("//VTK::TCoord::Impl", True, "//VTK::TCoord::Impl\n" + vs_impl, False)
    shaders.AddFragmentShaderReplacement("//VTK::TCoord::Dec", True, "//VTK::TCoord::Dec\n" + fs_dec, False)
    shaders.AddFragmentShaderReplacement("//VTK::TCoord::Impl", True, fs_impl + extra_fragment_code, False)
    if normal_map is not None:
        _add_normal_map(actor, surface, normal_map)
    elif prop.GetTexture(NORMAL_MAP_SAMPLER) is not None:  # an earlier shading's map, no longer asked for
        prop.RemoveTexture(NORMAL_MAP_SAMPLER)
    repeats = v_repeats_of(surface) if v_repeats is None else float(v_repeats)
    shaders.GetVertexCustomUniforms().SetUniformf("vRepeats", repeats)
    return actor


NORMAL_MAP_SAMPLER = "normalMap"


def normal_map_texture(normal_map: np.ndarray) -> vtk.vtkTexture:
    """The atlas as a VTK texture, 8 bit, row 0 (V = 0) at t = 0, repeating (U wraps)."""
    from .normal_map import encode  # (heavy: SciPy, only to shade with a normal map)

    return _texture(encode(np.asarray(normal_map), bits=8)[::-1])  # (_texture puts row 0 at t = 1)


def _add_normal_map(actor: vtk.vtkActor, surface: vtk.vtkPolyData, normal_map: np.ndarray) -> None:
    """The normal-map shader code and texture on top of a method's (``Resources/Shaders/normal_map.*``)."""
    data = surface.GetPointData()
    if data.GetArray("Tangents") is None or data.GetArray("Bitangents") is None or data.GetNormals() is None:
        msg = "normal mapping needs the mesh's Normals, Tangents and Bitangents (a colon.vtp written by 'run')"
        raise ValueError(msg)
    if normal_map.ndim != 3 or normal_map.shape[2] != 3:
        msg = f"a normal map is a (height, width, 3) array, got shape {normal_map.shape}"
        raise ValueError(msg)
    actor.GetProperty().SetTexture(NORMAL_MAP_SAMPLER, normal_map_texture(normal_map))
    mapper = actor.GetMapper()
    points = vtk.vtkDataObject.FIELD_ASSOCIATION_POINTS
    mapper.MapDataArrayToVertexAttribute("colontextureTangentMC", "Tangents", points, -1)
    mapper.MapDataArrayToVertexAttribute("colontextureBitangentMC", "Bitangents", points, -1)
    shaders = actor.GetShaderProperty()
    vs_dec = (
        "in vec3 colontextureTangentMC;\nin vec3 colontextureBitangentMC;\nout vec3 colontextureAtlasST;\n"
        "out vec3 colontextureTangentVC;\nout vec3 colontextureBitangentVC;\n" + _block("normal_map.vert", "vertex")
    )
    vs_impl = (
        "colontextureAtlasST = colontextureAtlasCoordinates(tcoord);\n"
        "colontextureTangentVC = normalMatrix * colontextureTangentMC;\n"
        "colontextureBitangentVC = normalMatrix * colontextureBitangentMC;\n"
    )
    fs_dec = (
        "in vec3 colontextureAtlasST;\nin vec3 colontextureTangentVC;\nin vec3 colontextureBitangentVC;\n"
        + _block("normal_map.frag", "fragment")
    )
    # after VTK's own normal code, which normalises its normalVCVSOutput and flips it on back faces
    # (two-sided lighting): map the mesh's normal, then flip the result the same way
    fs_normal = (
        "//VTK::Normal::Impl\n{\n"
        "  float colontextureSide = (gl_FrontFacing == false) ? -1.0 : 1.0;\n"
        f"  normalVCVSOutput = colontextureSide * colontextureMappedNormal({NORMAL_MAP_SAMPLER}, "
        "colontextureAtlasST, colontextureSide * normalVCVSOutput, colontextureTangentVC, colontextureBitangentVC);\n"
        "}\n"
    )
    shaders.AddVertexShaderReplacement("//VTK::Normal::Dec", True, "//VTK::Normal::Dec\n" + vs_dec, False)
    shaders.AddVertexShaderReplacement("//VTK::Normal::Impl", True, "//VTK::Normal::Impl\n" + vs_impl, False)
    shaders.AddFragmentShaderReplacement("//VTK::Normal::Dec", True, "//VTK::Normal::Dec\n" + fs_dec, False)
    shaders.AddFragmentShaderReplacement("//VTK::Normal::Impl", True, fs_normal, False)


def camera_for_view(
    renderer: vtk.vtkRenderer,
    surface: vtk.vtkPolyData,
    *,
    view: str = "outside",
    v: float = 0.3,
    centreline: vtk.vtkPolyData | None = None,
    direction_lps=None,
) -> None:
    """Place the camera.

    ``outside``: the whole mesh seen from patient anterior (or from ``direction_lps``, the
    direction from the mesh centre to the camera), superior up. ``endoscopic``: on the
    centreline at ``v``, looking along the heading with the up-vector up and a light at the
    camera (paper Fig. 5b, 7b).
    """
    camera = renderer.GetActiveCamera()
    if view == "outside":
        bounds = np.asarray(surface.GetBounds()).reshape(3, 2)
        centre = bounds.mean(axis=1)
        radius = 0.5 * float(np.linalg.norm(bounds[:, 1] - bounds[:, 0]))
        direction = np.array([0.0, -1.0, 0.0]) if direction_lps is None else np.asarray(direction_lps, dtype=float)
        direction /= np.linalg.norm(direction)
        up = np.array([0.0, 0.0, 1.0])
        if abs(direction @ up) > 0.95:
            up = np.array([0.0, -1.0, 0.0])
        camera.SetViewAngle(30.0)
        distance = radius / np.tan(np.radians(15.0)) * 0.8  # the bounding sphere is loose for a colon
        camera.SetFocalPoint(*centre)
        camera.SetPosition(*(centre + distance * direction))
        camera.SetViewUp(*up)
        renderer.ResetCameraClippingRange()
    elif view == "endoscopic":
        if centreline is None:
            msg = "the endoscopic view needs the centreline"
            raise ValueError(msg)
        points = numpy_support.vtk_to_numpy(centreline.GetPoints().GetData()).astype(float)
        data = centreline.GetPointData()
        values = numpy_support.vtk_to_numpy(data.GetArray("V")).astype(float)
        heading = numpy_support.vtk_to_numpy(data.GetArray("Heading")).astype(float)
        up = numpy_support.vtk_to_numpy(data.GetArray("Up")).astype(float)
        index = int(np.argmin(np.abs(values - float(v))))
        camera.SetViewAngle(100.0)
        camera.SetPosition(*points[index])
        camera.SetFocalPoint(*(points[index] + 10.0 * heading[index]))
        camera.SetViewUp(*up[index])
        camera.SetClippingRange(0.5, 1000.0)
    else:
        msg = f"unknown view {view!r} (choose from {', '.join(VIEWS)})"
        raise ValueError(msg)


def _capture_errors() -> tuple[vtk.vtkStringOutputWindow, vtk.vtkOutputWindow]:
    previous = vtk.vtkOutputWindow.GetInstance()
    window = vtk.vtkStringOutputWindow()
    vtk.vtkOutputWindow.SetInstance(window)
    return window, previous


def _render_window(size) -> vtk.vtkRenderWindow:
    window = None
    if not os.environ.get("DISPLAY") and sys.platform.startswith("linux"):
        # headless: go straight to EGL (else OSMesa) rather than fail an X connection first
        for name in ("vtkEGLRenderWindow", "vtkOSOpenGLRenderWindow"):
            if hasattr(vtkRenderingOpenGL2, name):
                window = getattr(vtkRenderingOpenGL2, name)()
                break
    window = window or vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetMultiSamples(0)
    window.SetSize(int(size[0]), int(size[1]))
    return window


def _grab(window: vtk.vtkRenderWindow, alpha: bool = False) -> np.ndarray:
    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(window)
    if alpha:
        grab.SetInputBufferTypeToRGBA()
    grab.ReadFrontBufferOff()
    grab.Update()
    image = grab.GetOutput()
    width, height, _ = image.GetDimensions()
    pixels = numpy_support.vtk_to_numpy(image.GetPointData().GetScalars())
    return pixels.reshape(height, width, -1)[::-1].copy()


def endoscope_light(reach_mm: float) -> vtk.vtkLight:
    """A point light at the camera whose light falls off with distance, as an endoscope's does: half
    as bright ``reach_mm`` away (inverse square beyond)."""
    light = vtk.vtkLight()
    light.SetLightTypeToHeadlight()
    light.SetPositional(True)
    light.SetConeAngle(180.0)  # (not a spot)
    light.SetAttenuationValues(1.0, 0.0, 1.0 / max(float(reach_mm), 1e-6) ** 2)
    return light


def render_actors(
    actors, *, size=(800, 600), background=(0.08, 0.08, 0.1), camera=None, light: vtk.vtkLight | None = None
) -> np.ndarray:
    """Render actors off screen and return ``(H, W, 3)`` uint8 (row 0 at the top).

    ``camera(renderer)`` places the camera; ``light`` is the one light (default: a headlight, a
    directional light along the view). Shader compile or link errors raise :class:`ShaderError`
    instead of returning a black image.
    """
    errors, previous = _capture_errors()
    try:
        renderer = vtk.vtkRenderer()
        renderer.SetBackground(*background)
        for actor in actors:
            renderer.AddActor(actor)
        window = _render_window(size)
        window.AddRenderer(renderer)
        if camera is not None:
            camera(renderer)
        else:
            renderer.ResetCamera()
        renderer.RemoveAllLights()
        if light is None:
            light = vtk.vtkLight()
            light.SetLightTypeToHeadlight()
        renderer.AddLight(light)
        window.Render()
        image = _grab(window)
        log = errors.GetOutput()
        window.Finalize()
    finally:
        vtk.vtkOutputWindow.SetInstance(previous)
    failure = re.search(r"(?im)^.*(shader|compile|link)[^\n]*error[^\n]*$|^\s*\d*:?\d*\(\d+\)\s*:\s*error[^\n]*$", log)
    if failure or ("vtkShaderProgram" in log and "ERROR" in log.upper()):
        detail = next(
            (line.strip() for line in log.splitlines() if "error" in line.lower() and "(" in line),
            failure.group(0).strip() if failure else log.strip().splitlines()[-1],
        )
        msg = f"shader failed to compile: {detail}"
        raise ShaderError(msg)
    return image


def render(
    surface: vtk.vtkPolyData,
    *,
    method: str = "two-texture",
    texture: str = "mucosa",
    view: str = "outside",
    v: float = 0.3,
    size=(800, 600),
    centreline: vtk.vtkPolyData | None = None,
    v_repeats: float | None = None,
    lighting: bool = True,
    direction_lps=None,
    normal_map: np.ndarray | None = None,
) -> np.ndarray:
    """Render a textured colon off screen; returns ``(H, W, 3)`` uint8.

    ``normal_map``: a baked atlas to shade with (:func:`make_actor`).

    Examples
    --------
    >>> from ColonTextureLib.synthetic import phantoms
    >>> from ColonTextureLib import pipeline
    >>> tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
    >>> result = pipeline.texture_mask(tube.mask, tube.geometry)
    >>> render(result.surface, size=(64, 48)).shape
    (48, 64, 3)
    """
    actor = make_actor(
        surface, method=method, texture=texture, v_repeats=v_repeats, lighting=lighting, normal_map=normal_map
    )
    background = (0.0, 0.0, 0.0) if view == "endoscopic" else (0.08, 0.08, 0.1)
    # inside, a light at the camera that falls off as an endoscope's (a headlight's parallel light
    # grazes the walls along the view and leaves them dark): half as bright four mean radii away
    reach = 4.0 * float(field_value(surface, MEAN_RADIUS_MM, 10.0))
    return render_actors(
        [actor],
        size=size,
        background=background,
        light=endoscope_light(reach) if view == "endoscopic" else None,
        camera=lambda r: camera_for_view(
            r, surface, view=view, v=v, centreline=centreline, direction_lps=direction_lps
        ),
    )


def render_png(surface: vtk.vtkPolyData, path: str | Path, **options) -> Path:
    """:func:`render` to a PNG file."""
    return write_png(render(surface, **options), path)
