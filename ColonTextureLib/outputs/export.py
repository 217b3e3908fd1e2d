"""Files a simulator or viewer loads: glTF 2.0 binary, OBJ + MTL, and VTK polydata split along the cut.

glTF (``.glb``)
    Positions and normals in glTF's frame: metres, +Y = patient superior, +Z = patient anterior,
    +X = patient left (a proper rotation of LPS, so triangle winding is kept; front faces face
    the lumen). The vertices are split along one U = 0/2 cut (:func:`split_along_cut`: the
    triangles that cross it get copies of their low-U corners with U one turn more), so U runs on
    continuously in every triangle. ``TEXCOORD_0 = (U, V * repeats)`` carries the tiled texture as
    the core material's base colour, sampled with REPEAT: any engine's default material shows the
    colon fully textured, no custom shader needed. The two-texture shading's strips (eq. 11-12)
    are in the material's ``extras.colontexture``: strip 1 on ``TEXCOORD_1 = (U1, V * repeats)``,
    strip 2 on ``TEXCOORD_3 = (U2, V * repeats)``, summed in linear light (their windows are a
    partition of unity there; ``Resources/Shaders/two_texture.frag``). ``TEXCOORD_2 = (U / 2, V)``
    is the unique atlas's. ``TANGENT`` has one convention (:func:`cut_frame`): xyz along
    increasing U (s of ``TEXCOORD_0`` and ``TEXCOORD_2``), ``cross(NORMAL, xyz) * w`` to
    decreasing t of both (glTF's +Y, up in the image). The colour space of every texture is in
    the extras (the colour textures sRGB, the normal map linear).

glTF with a normal map (``normal_map=``, :mod:`ColonTextureLib.outputs.normal_map`)
    The baked atlas is the material's ``normalTexture`` on ``TEXCOORD_2`` (the atlas is unique,
    not repeated), its embedded image's green channel flipped to glTF's convention
    (``normal_map.png`` keeps +V). Its sampler repeats along s (its columns wrap round the colon:
    the texels either side of the cut are neighbours on the wall) and clamps along t. Texels
    outside the chart were filled from their nearest covered texel when baking (padding), so
    filtering and mipmaps never pull in empty texels.

glTF with markers (``markers=``, :func:`paint_markers`)
    Markers (polyps, lesions, landmarks) painted as discs of ``radius_mm`` on the wall into a
    **marker atlas** with the normal map's layout (columns U in [0, 2), rows V in [0, 1], rectum at
    the top; the baked map's size when there is one): RGBA 8 bit, ``A`` the disc's coverage of
    the texel (antialiased over one texel) and ``RGB`` the marker colour times ``A``
    (premultiplied, black elsewhere, so it can serve as an emissive map). It is embedded on the
    atlas UV set ``TEXCOORD_2``, named in the material's
    ``extras.colontexture.markers``, and with ``markers_emissive`` it is also the material's
    ``emissiveTexture`` so any viewer shows the discs. The marker list goes into the scene's
    ``extras.colontexture.markers`` and each marker is an empty child node of the colon node at
    its wall point (glTF frame), its local +Y along the wall normal into the lumen and +Z along
    the colon (increasing V), so an engine can place an object at it.

OBJ (``.obj`` + ``.mtl``)
    LPS millimetres, one UV set ``(U, V * repeats)`` (the glb's ``TEXCOORD_0``: its texels) with
    the tiled texture. OBJ stores UVs per face corner, so the triangles across the U = 0/2 seam
    get U unwrapped by one turn: with the texture set to repeat (the default in most tools) there
    is no seam; a tool that clamps UVs to [0, 1] shows one.

VTP for VTK viewers (:func:`write_vtp`)
    The surface split along the cut, the tiled texture's coordinates active, the normal map's
    beside them, and tangents whose ``N x T`` (VTK's normal-mapping bitangent) points to
    decreasing V, with the normal map VTK decodes (the glb's image).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import vtk
from scipy import ndimage
from scipy.spatial.transform import Rotation
from vtk.util import numpy_support

from ..arrays import add_point_array, unique, wrap
from ..errors import InputError
from ..io import atomic_file, write_polydata
from ..markers import MARKER_RADIUS_MM, Marker, place_markers
from ..stages.conformal import CONFORMAL_ARRAY
from ..stages.tcoords import mirrored_u, rotated_u, tangent_frames
from ..unfold import uv_to_lps, wall_chart
from . import DEFAULT_MAX_SIZE, DEFAULT_TEXEL_MM
from .normal_map import atlas_size, encode, fitted_texel_mm
from .render import resources_dir, v_repeats_of
from .textures import write_png

__all__ = [
    "LPS_TO_GLTF",
    "MARKER_ATLAS_COLOUR",
    "MARKER_RADIUS_MM",
    "UV_SETS",
    "MarkerAtlas",
    "cut_frame",
    "describe",
    "marker_atlas_size",
    "marker_records",
    "paint_markers",
    "split_along_cut",
    "write_glb",
    "write_marker_atlas",
    "write_obj",
    "write_vtp",
]

# glTF axes (x, y, z) = (patient left, superior, anterior) in metres
LPS_TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]) * 1e-3
MARKER_ATLAS_COLOUR = (255, 214, 0)  # the discs' colour (the unfolded image's marker yellow)
MARKER_BOX = 2.0  # a disc's first search box reaches this many radii at the marker's own stretch


def _arrays(surface: vtk.vtkPolyData) -> dict[str, np.ndarray]:
    data = surface.GetPointData()
    if data.GetTCoords() is None or data.GetNormals() is None:
        msg = "the mesh needs TextureCoordinates and Normals (a colon.vtp written by 'colontexture run')"
        raise ValueError(msg)
    arrays = {
        "points": numpy_support.vtk_to_numpy(surface.GetPoints().GetData()).astype(float),
        "triangles": numpy_support.vtk_to_numpy(surface.GetPolys().GetConnectivityArray()).reshape(-1, 3),
        "normals": numpy_support.vtk_to_numpy(data.GetNormals()).astype(float),
        "uv": numpy_support.vtk_to_numpy(data.GetTCoords()).astype(float),
    }
    if data.GetArray(CONFORMAL_ARRAY) is not None:
        arrays["conformal"] = numpy_support.vtk_to_numpy(data.GetArray(CONFORMAL_ARRAY)).astype(float)
    if data.GetArray("Tangents") is None or data.GetArray("Bitangents") is None:
        arrays["tangents"], arrays["bitangents"] = tangent_frames(
            arrays["points"], arrays["triangles"], arrays["normals"], arrays["uv"][:, 0], arrays["uv"][:, 1]
        )
    else:
        arrays["tangents"] = numpy_support.vtk_to_numpy(data.GetArray("Tangents")).astype(float)
        arrays["bitangents"] = numpy_support.vtk_to_numpy(data.GetArray("Bitangents")).astype(float)
    return arrays


def write_glb(
    surface: vtk.vtkPolyData,
    path: str | Path,
    *,
    texture: str = "mucosa",
    v_repeats: float | None = None,
    normal_map: np.ndarray | None = None,
    markers: MarkerAtlas | None = None,
    markers_emissive: bool = False,
    uv: str = "paper",
) -> Path:
    """Write the textured colon as glTF 2.0 binary (see the module notes for the layout).

    Parameters
    ----------
    surface
        A ``colon.vtp`` mesh.
    path
        Output ``.glb`` file.
    texture
        Strip pair to embed: ``mucosa``, ``checker`` or ``strips``.
    v_repeats
        Texture repeats along V (default: the mesh's ``VRepeats``).
    normal_map
        A baked ``(height, width, 3)`` normal map (T, B, N components, ``normal_map.png`` decoded):
        written as ``normalTexture`` on ``TEXCOORD_2`` (module notes).
    markers
        Markers painted by :func:`paint_markers` on this mesh: the atlas on ``TEXCOORD_2``, the list
        in the scene's ``extras`` and one node per marker (module notes).
    markers_emissive
        Also make the marker atlas the material's ``emissiveTexture`` (any viewer shows the discs).
    uv
        The tiled base-colour texture's set: ``paper`` ``(U, V x repeats)`` or ``conformal``
        ``(U', W)`` (the mesh's ``TextureCoordinatesConformal``; the normal map keeps its atlas set).

    Returns
    -------
    Path
        ``path``.
    """
    import pygltflib as gl  # (pygltflib only for glTF export)

    if markers_emissive and markers is None:
        msg = "markers_emissive needs markers"
        raise ValueError(msg)
    repeats = v_repeats_of(surface) if v_repeats is None else float(v_repeats)
    vertex, indices = _gltf_vertex_data(_arrays(surface), repeats, uv)
    textures = resources_dir() / "Textures"
    names = [texture, f"{texture}_strip1", f"{texture}_strip2"]
    images = [(textures / f"{name}.png").read_bytes() for name in names]
    slots = {}  # texture index of the atlas textures
    if normal_map is not None:
        slots["normal_map"] = len(images)
        images.append(_gltf_normal_image(normal_map))
        names.append("normal_map")
    if markers is not None:
        slots["markers"] = len(images)
        images.append(_png_bytes(markers.image))
        names.append("markers")
    binary = _GlbBuffer()
    texcoords = {f"TEXCOORD_{k}": binary.attribute(vertex[f"texcoord{k}"], gl.VEC2) for k in range(4)}
    attributes = gl.Attributes(
        POSITION=binary.attribute(vertex["position"], gl.VEC3, bounds=True),
        NORMAL=binary.attribute(vertex["normal"], gl.VEC3),
        TANGENT=binary.attribute(vertex["tangent"], gl.VEC4),
        **texcoords,
    )
    index_accessor = binary.indices(indices)
    image_views = [binary.add(data) for data in images]
    primitive = gl.Primitive(attributes=attributes, indices=index_accessor, material=0, mode=gl.TRIANGLES)
    records = [] if markers is None else marker_records(markers, first_node=1)
    nodes = [gl.Node(mesh=0, name="colon", children=[r["node"] for r in records])]
    nodes += [_marker_node(markers, k, record) for k, record in enumerate(records)]
    scene = gl.Scene(nodes=[0])
    if markers is not None:
        scene.extras = {"colontexture": {"markers": records, "marker_atlas": _marker_atlas_notes(markers, slots)}}
    gltf = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator="ColonTexture"),
        scene=0,
        scenes=[scene],
        nodes=nodes,
        meshes=[gl.Mesh(name="colon", primitives=[primitive])],
        accessors=binary.accessors,
        bufferViews=binary.views,
        buffers=[gl.Buffer(byteLength=binary.offset)],
        images=[gl.Image(bufferView=view, mimeType="image/png", name=name) for view, name in zip(image_views, names)],
        samplers=[
            gl.Sampler(magFilter=gl.LINEAR, minFilter=gl.LINEAR_MIPMAP_LINEAR, wrapS=gl.REPEAT, wrapT=gl.REPEAT),
            gl.Sampler(magFilter=gl.LINEAR, minFilter=gl.LINEAR_MIPMAP_LINEAR, wrapS=gl.REPEAT, wrapT=gl.CLAMP_TO_EDGE),
        ][: 2 if slots else 1],
        textures=[gl.Texture(source=k, sampler=0 if k < 3 else 1) for k in range(len(images))],
        materials=[_two_texture_material(repeats, slots=slots, emissive=markers_emissive, uv=uv)],
    )
    gltf.set_binary_blob(binary.blob())
    path = Path(path)
    with atomic_file(path) as temporary:
        gltf.save_binary(str(temporary))
    return path


def split_along_cut(triangles: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a mesh's vertices along its U = 0/2 cut, so that U runs on continuously in every triangle.

    Parameters
    ----------
    triangles
        ``(M, 3)`` vertex indices.
    u
        Per-vertex U in [0, 2).

    Returns
    -------
    source
        Each output vertex's mesh vertex (the mesh's own first, then the copies).
    corners
        ``(M, 3)`` output vertex indices.
    unwrapped_u
        Each output vertex's U: the copies (corners of triangles across the cut) have U + 2.
    """
    corner_u = u[triangles]
    unwrapped = corner_u[:, :1] + wrap(corner_u - corner_u[:, :1], 2.0)  # as the bake unwrapped them
    unwrapped += np.where(unwrapped.min(axis=1, keepdims=True) < 0.0, 2.0, 0.0)
    shifted = unwrapped >= 2.0  # the corners past the cut of the triangles across it, given U + 2
    copies, inverse = unique(triangles[shifted], return_inverse=True)
    corners = triangles.copy()
    corners[shifted] = len(u) + inverse.reshape(-1)
    source = np.concatenate([np.arange(len(u)), copies])
    unwrapped_u = u[source] + np.concatenate([np.zeros(len(u)), np.full(len(copies), 2.0)])
    return source, corners, unwrapped_u


UV_SETS = ("paper", "conformal")  # the tiled texture's coordinates: (U, V x repeats) or (U', W)


def _tiled_split(arrays: dict, repeats: float, uv: str):
    """The vertices split for the tiled texture's set: ``source``, ``corners``, each output vertex's U
    (continuous across U's cut) and its tiled ``(s, t)``: ``(U, V repeats)`` for the paper's set,
    ``(U', W)`` for the conformal one, whose own cut (U' = 0/2) splits the vertices as well."""
    source, corners, unwrapped = split_along_cut(arrays["triangles"], arrays["uv"][:, 0])
    if uv == "paper":
        return source, corners, unwrapped, np.column_stack([unwrapped, arrays["uv"][:, 1][source] * repeats])
    conformal = _conformal_set(arrays)[source]
    again, corners, around = split_along_cut(corners, conformal[:, 0])
    return source[again], corners, unwrapped[again], np.column_stack([around, conformal[again, 1]])


def _conformal_set(arrays: dict) -> np.ndarray:
    """The mesh's ``(N, 2)`` conformal set (U', W), or a ValueError saying it has none."""
    if "conformal" not in arrays:
        msg = f"the mesh has no {CONFORMAL_ARRAY} (a closed loop, or made before there was one): use --uv paper"
        raise ValueError(msg)
    return arrays["conformal"]


def cut_frame(normals: np.ndarray, tangents: np.ndarray, bitangents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The one tangent convention of every export: ``T`` along increasing U (orthogonal to ``N``), and
    ``w`` = +1 or -1 such that ``w (N x T)`` points to decreasing V (glTF's: decreasing ``t``).

    Parameters
    ----------
    normals, tangents, bitangents
        ``(N, 3)`` per-vertex frames of a ``colon.vtp`` (``Bitangents`` along increasing V).

    Returns
    -------
    tangents, handedness
        ``(N, 3)`` unit tangents and ``(N,)`` w.
    """
    tangent = tangents - np.sum(tangents * normals, axis=1, keepdims=True) * normals
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    handedness = -np.sign(np.sum(np.cross(normals, tangent) * bitangents, axis=1))
    handedness[handedness == 0] = 1.0
    return tangent, handedness


def _gltf_vertex_data(arrays: dict, repeats: float, uv: str = "paper") -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-vertex glTF attributes (metres, glTF axes; vertices split along the cut) and the triangle indices.

    ``TEXCOORD_0 = (U, V repeats)`` with U continuous across the cut (the core material's tiled
    texture), ``TEXCOORD_1`` and ``TEXCOORD_3`` the strips' (U1 and U2, eq. 11-12, times the same
    repeats along t), ``TEXCOORD_2 = (U / 2, V)`` the unique atlas's.
    """
    source, corners, unwrapped, tiled = _tiled_split(arrays, repeats, uv)
    u, v = arrays["uv"][:, 0][source], arrays["uv"][:, 1][source]
    rotation = LPS_TO_GLTF / 1e-3
    normals = arrays["normals"][source]
    tangents, handedness = cut_frame(normals, arrays["tangents"][source], arrays["bitangents"][source])
    vertex = {
        "position": (arrays["points"][source] @ LPS_TO_GLTF.T).astype(np.float32),
        "normal": (normals @ rotation.T).astype(np.float32),
        "tangent": np.concatenate([tangents @ rotation.T, handedness[:, None]], axis=1).astype(np.float32),
        "texcoord0": tiled.astype(np.float32),
        "texcoord1": np.stack([mirrored_u(u), v * repeats], axis=1).astype(np.float32),
        "texcoord2": np.stack([0.5 * unwrapped, v], axis=1).astype(np.float32),
        "texcoord3": np.stack([rotated_u(u), v * repeats], axis=1).astype(np.float32),
    }
    return vertex, corners.astype(np.uint32).reshape(-1)


def _png_bytes(image: np.ndarray) -> bytes:
    """An image (row 0 at the top) as PNG file bytes."""
    with tempfile.TemporaryDirectory() as folder:
        return write_png(image, Path(folder) / "image.png").read_bytes()


def _gltf_normal_image(normal_map: np.ndarray) -> bytes:
    """The atlas as an 8-bit PNG in glTF's convention: green along +Y (decreasing t), so flipped."""
    components = np.asarray(normal_map, dtype=np.float32) * np.array([1.0, -1.0, 1.0], np.float32)
    return _png_bytes(encode(components, bits=8))


class _GlbBuffer:
    """The one binary buffer of a .glb: 4-byte aligned views and their accessors."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.views: list = []
        self.accessors: list = []
        self.offset = 0

    def add(self, data: bytes, target=None) -> int:
        import pygltflib as gl  # (pygltflib only for glTF export)

        padding = (-len(data)) % 4
        self.chunks.append(data + b"\0" * padding)
        self.views.append(gl.BufferView(buffer=0, byteOffset=self.offset, byteLength=len(data), target=target))
        self.offset += len(data) + padding
        return len(self.views) - 1

    def attribute(self, values: np.ndarray, kind: str, *, bounds: bool = False) -> int:
        import pygltflib as gl  # (pygltflib only for glTF export)

        view = self.add(values.tobytes(), gl.ARRAY_BUFFER)
        accessor = gl.Accessor(bufferView=view, componentType=gl.FLOAT, count=len(values), type=kind)
        if bounds:
            accessor.min = values.min(axis=0).tolist()
            accessor.max = values.max(axis=0).tolist()
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def indices(self, indices: np.ndarray) -> int:
        import pygltflib as gl  # (pygltflib only for glTF export)

        view = self.add(indices.tobytes(), gl.ELEMENT_ARRAY_BUFFER)
        self.accessors.append(
            gl.Accessor(bufferView=view, componentType=gl.UNSIGNED_INT, count=len(indices), type=gl.SCALAR)
        )
        return len(self.accessors) - 1

    def blob(self) -> bytes:
        return b"".join(self.chunks)


def _two_texture_material(
    repeats: float, *, slots: dict[str, int] | None = None, emissive: bool = False, uv: str = "paper"
):
    """The core material: the tiled texture on TEXCOORD_0 as base colour (what any engine shows); the
    strip pair for the two-texture shading in ``extras``; the atlas textures (``slots``: their texture
    index) on TEXCOORD_2: the normal map as ``normalTexture``, the marker atlas named in ``extras``
    (and the ``emissiveTexture`` when ``emissive``)."""
    import pygltflib as gl  # (pygltflib only for glTF export)

    slots = slots or {}
    normal_map = "normal_map" in slots
    srgb = "sRGB (decoded to linear light before shading, as glTF's base colour)"
    notes = {
        "base_color": {"index": 0, "texCoord": 0, "colour_space": srgb, "uv_set": uv,
                       "uv": "s = U (continuous across the cut: repeat), t = V x v_repeats" if uv == "paper" else
                       "s = U' (continuous across its cut: repeat), t = W: the conformal set, square tiles"},
        "method": "two-texture: colour = linear(texture1(TEXCOORD_1)) + linear(texture2(TEXCOORD_3)), in linear "
        "light (U1 and U2, eq. 11-12); the project's shaders decode, add and encode back to sRGB",
        "texture1": {"index": 1, "texCoord": 1, "colour_space": srgb},
        "texture2": {"index": 2, "texCoord": 3, "colour_space": srgb},
        "v_repeats": repeats,
        "units": "metres; +X patient left, +Y superior, +Z anterior",
        "tangent": "xyz along increasing U (TEXCOORD_0.s and TEXCOORD_2.s); cross(NORMAL, xyz) * w points to "
        "decreasing t of both",
    }  # fmt: skip
    if normal_map:
        notes["normal_map"] = {
            "index": slots["normal_map"], "texCoord": 2, "colour_space": "linear (not colour: unit vectors)",
            "atlas": "s = U / 2 (repeat), t = V; green = glTF +Y",
        }  # fmt: skip
    if "markers" in slots:
        notes["markers"] = {
            "index": slots["markers"], "texCoord": 2, "colour_space": "RGB sRGB (premultiplied), A linear coverage",
            "atlas": "s = U / 2 (repeat), t = V; A = marker disc coverage, RGB = colour x A", "emissive": emissive,
        }  # fmt: skip
    return gl.Material(
        name="colon",
        pbrMetallicRoughness=gl.PbrMetallicRoughness(
            baseColorTexture=gl.TextureInfo(index=0, texCoord=0), metallicFactor=0.0, roughnessFactor=0.6
        ),
        normalTexture=gl.NormalMaterialTexture(index=slots["normal_map"], texCoord=2) if normal_map else None,
        emissiveTexture=gl.TextureInfo(index=slots["markers"], texCoord=2) if emissive else None,
        emissiveFactor=[1.0, 1.0, 1.0] if emissive else [0.0, 0.0, 0.0],
        doubleSided=True,
        extras={"colontexture": notes},
    )


# --- markers painted into the atlas and listed in the glTF, so that a simulator can place objects at them ---


@dataclass(frozen=True)
class MarkerAtlas:
    """Markers painted into a unique (U, V) atlas (see the module notes), and where they are on the wall.

    Attributes
    ----------
    image
        ``(height, width, 4)`` uint8 RGBA, row 0 at V = 0: ``A`` the discs' coverage, ``RGB`` the colour x A.
    coverage
        ``(height, width)`` float32 in [0, 1]: the texel's share inside a marker's disc (the largest).
    markers
        The markers placed (:func:`~ColonTextureLib.markers.place_markers`: LPS, (U, V), arc length, distance).
    wall_points
        ``(N, 3)`` LPS mm: each marker's point on the wall (the disc's centre).
    frames
        ``(N, 3, 3)`` unit LPS vectors per marker, rows ``X`` (= Y x Z), ``Y`` (the wall normal into the
        lumen) and ``Z`` (along the colon, increasing V, in the wall's tangent plane).
    radius_mm
        Disc radius on the wall (mm).
    texel_mm
        Wall per texel at the mean circumference (mm).
    """

    image: np.ndarray
    coverage: np.ndarray
    markers: list[Marker]
    wall_points: np.ndarray
    frames: np.ndarray
    radius_mm: float
    texel_mm: float


def marker_atlas_size(
    surface: vtk.vtkPolyData, *, texel_mm: float = DEFAULT_TEXEL_MM, max_size: int = DEFAULT_MAX_SIZE
) -> tuple[int, int]:
    """``(width, height)`` of a marker atlas where no normal map was baked: the atlas a default bake would
    give (``texel_mm`` of wall per texel), or, for a colon too long for ``max_size`` texels, the coarser
    texel that fits.

    Parameters
    ----------
    surface
        A ``colon.vtp`` mesh (``CentrelineLengthMM``, ``MeanRadiusMM``).
    texel_mm
        Wall per texel (mm).
    max_size
        Largest atlas side (texels).

    Returns
    -------
    tuple of int
        ``(width, height)``.
    """
    return atlas_size(surface, fitted_texel_mm(surface, max_size, texel_mm), max_size)


def paint_markers(
    surface,
    markers: Sequence[Marker],
    *,
    width: int,
    height: int,
    radius_mm: float = MARKER_RADIUS_MM,
    colour: tuple[int, int, int] = MARKER_ATLAS_COLOUR,
) -> MarkerAtlas:
    """Paint markers as discs on the wall into a unique (U, V) atlas (the normal map's layout).

    Texel ``(row i, column j)`` is centred at ``U = 2 (j + 1/2) / width``, ``V = (i + 1/2) / height``
    (columns wrap round the colon; the rows of a closed loop wrap too). A texel belongs to a
    marker's disc where its wall point (the inverse map, :func:`~ColonTextureLib.unfold.uv_to_lps`)
    lies within ``radius_mm`` of the marker's wall point, so the disc is round on the wall whatever
    the atlas's stretch there (an ellipse in the atlas, wider where the colon is narrow); its edge
    is antialiased over one texel's footprint on the wall, and only the texels connected to the
    marker's own are painted (the wall across a fold or a bend can come as close in 3D).

    Parameters
    ----------
    surface
        The textured surface (``colon.vtp``) or its :class:`~ColonTextureLib.unfold.WallChart`.
    markers
        As read by :func:`~ColonTextureLib.markers.read_markers` (LPS and/or (U, V); placed here).
    width, height
        Atlas size (texels): the baked normal map's, or :func:`marker_atlas_size`.
    radius_mm
        Disc radius on the wall (mm).
    colour
        RGB of the discs (8 bit).

    Returns
    -------
    MarkerAtlas

    Raises
    ------
    InputError
        A bad radius or atlas size, or a marker no wall point has (V outside the colon).
    """
    if not (np.isfinite(radius_mm) and 0.0 < radius_mm <= 100.0):
        msg = f"the marker radius must be in (0, 100] mm, got {radius_mm}"
        raise InputError(msg)
    if int(width) != width or int(height) != height or min(width, height) < 1:
        msg = f"the marker atlas needs a whole positive size, got {width} x {height}"
        raise InputError(msg)
    chart = wall_chart(surface)
    placed = place_markers(chart, markers)
    coverage = np.zeros((int(height), int(width)), np.float32)
    points, frames = np.zeros((len(placed), 3)), np.zeros((len(placed), 3, 3))
    for k, marker in enumerate(placed):
        rows, columns, values, points[k], frames[k] = _marker_disc(chart, marker.uv, coverage.shape, radius_mm)
        np.maximum.at(coverage, (rows, columns), values)
    image = np.empty((*coverage.shape, 4), np.uint8)
    image[..., :3] = np.rint(coverage[..., None] * np.asarray(colour, float)[None, None, :])
    image[..., 3] = np.rint(255.0 * coverage)
    texel_mm = 2.0 * chart.u_scale_mm / coverage.shape[1]
    return MarkerAtlas(image, coverage, placed, points, frames, float(radius_mm), float(texel_mm))


def _box_offsets(half: int, period: int) -> np.ndarray:
    """Offsets ``-half..half`` from a texel, or one whole period when that is more (each texel once)."""
    if 2 * half + 1 >= period:
        return np.arange(-(period // 2), period - period // 2)
    return np.arange(-half, half + 1)


def _marker_disc(chart, uv, shape: tuple[int, int], radius_mm: float):
    """One marker's disc: its texels' rows, columns and coverage, its wall point and frame (X, Y, Z)."""
    height, width = shape
    u, v = float(np.mod(uv[0], 2.0)), float(uv[1])
    centre = uv_to_lps(chart, [[u, v]], nearest=True)
    point = centre.points[0]
    normal = chart.normals_at(centre.triangle_ids, centre.barycentric)[0]
    # the atlas's stretch at the marker: wall mm per column and per row (finite differences of a texel)
    low, high = (v - 1.0, v + 1.0) if chart.closed else chart.v_range
    v_before, v_after = max(v - 1.0 / height, low), min(v + 1.0 / height, high)
    around = uv_to_lps(chart, [[u - 2.0 / width, v], [u + 2.0 / width, v]], nearest=True).points
    along = uv_to_lps(chart, [[u, v_before], [u, v_after]], nearest=True).points
    per_column = max(np.linalg.norm(around[1] - around[0]) / 2.0, 1e-6)
    per_row = max(np.linalg.norm(along[1] - along[0]) / max((v_after - v_before) * height, 1e-9), 1e-6)
    footprint = float(np.sqrt(per_column * per_row))  # the antialiased edge's width on the wall
    frame = _marker_frame(normal, along[1] - along[0], around[1] - around[0])
    row0 = int(np.floor(v * height)) if chart.closed else min(max(int(np.floor(v * height)), 0), height - 1)
    column0 = min(int(np.floor(u * 0.5 * width)), width - 1)
    half_rows = int(np.ceil(MARKER_BOX * radius_mm / per_row)) + 1
    half_columns = int(np.ceil(MARKER_BOX * radius_mm / per_column)) + 1
    while True:  # grow the box until the disc lies inside it (the stretch changes across a wide disc)
        rows = row0 + _box_offsets(half_rows, height if chart.closed else 2 * height + 1)
        if not chart.closed:
            rows = rows[(rows >= 0) & (rows < height)]
        columns = column0 + _box_offsets(half_columns, width)
        rr, cc = np.meshgrid(rows, columns, indexing="ij")
        texel_uv = np.column_stack([np.mod(2.0 * (cc.ravel() + 0.5) / width, 2.0), (rr.ravel() + 0.5) / height])
        if chart.closed:
            texel_uv[:, 1] = np.mod(texel_uv[:, 1], 1.0)
        wall = uv_to_lps(chart, texel_uv, nearest=True).points.reshape(*rr.shape, 3)
        distance = np.linalg.norm(wall - point, axis=2)
        values = np.clip((radius_mm - distance) / footprint + 0.5, 0.0, 1.0)
        labels, _ = ndimage.label(values > 0.0, structure=np.ones((3, 3)))
        here = (int(row0 - rows[0]), int(column0 - columns[0]))
        if labels[here] == 0:  # a disc smaller than a texel: its own texel, by the share of its area
            values = np.zeros_like(values)
            values[here] = min(1.0, np.pi * radius_mm**2 / footprint**2)
        else:
            values = np.where(labels == labels[here], values, 0.0)
        inside = values > 0.0
        rows_whole = len(rows) >= height  # (open: every row; closed: one whole period)
        clipped_rows = not rows_whole and (inside[0].any() or inside[-1].any())
        clipped_columns = len(columns) < width and (inside[:, 0].any() or inside[:, -1].any())
        if not chart.closed and not rows_whole:  # the atlas's first and last rows are no box edge
            clipped_rows = (inside[0].any() and rows[0] > 0) or (inside[-1].any() and rows[-1] < height - 1)
        if not (clipped_rows or clipped_columns):
            break
        half_rows *= 2 if clipped_rows else 1
        half_columns *= 2 if clipped_columns else 1
    keep = np.nonzero(inside)
    return np.mod(rr[keep], height), np.mod(cc[keep], width), values[keep].astype(np.float32), point, frame


def _marker_frame(normal: np.ndarray, along: np.ndarray, around: np.ndarray) -> np.ndarray:
    """Rows X = Y x Z, Y = the normal, Z = ``along`` in the tangent plane (``around`` where along is degenerate)."""
    y = normal / np.linalg.norm(normal)
    for direction in (along, around, np.eye(3)[np.argmin(np.abs(y))]):
        z = direction - np.dot(direction, y) * y
        if np.linalg.norm(z) > 1e-9:
            break
    z = z / np.linalg.norm(z)
    return np.stack([np.cross(y, z), y, z])


def marker_records(atlas: MarkerAtlas, *, first_node: int | None = None) -> list[dict]:
    """The markers as the glTF's ``extras`` list them (JSON-ready; keys in the README's file contract).

    Each record has the markers file's keys (``name``, ``lps``, ``uv``, ``arc_length_mm``,
    ``distance_mm``) and ``wall_lps`` (the wall point, LPS mm), ``position`` (it in glTF's frame,
    metres), ``normal`` (the wall normal into the lumen there, glTF frame), ``atlas_st`` (its
    ``TEXCOORD_2``: (U / 2, V)) and, with ``first_node``, ``node`` (the index of its glTF node).
    """
    rotation = LPS_TO_GLTF / 1e-3
    records = []
    for k, marker in enumerate(atlas.markers):
        record = marker.to_json()
        record["wall_lps"] = [round(float(c), 4) for c in atlas.wall_points[k]]
        record["position"] = [round(float(c), 8) for c in LPS_TO_GLTF @ atlas.wall_points[k]]
        record["normal"] = [round(float(c), 6) for c in rotation @ atlas.frames[k, 1]]
        record["atlas_st"] = [round(0.5 * float(np.mod(marker.uv[0], 2.0)), 7), round(float(marker.uv[1]), 7)]
        if first_node is not None:
            record["node"] = first_node + k
        records.append(record)
    return records


def _marker_node(atlas: MarkerAtlas, k: int, record: dict):
    """An empty glTF node at a marker's wall point: local +Y along the normal, +Z along the colon."""
    import pygltflib as gl  # (pygltflib only for glTF export)

    rotation = LPS_TO_GLTF / 1e-3
    axes = rotation @ atlas.frames[k].T  # columns: the node's X, Y, Z in glTF's frame
    quaternion = Rotation.from_matrix(axes).as_quat()  # (x, y, z, w): glTF's order
    return gl.Node(
        name=record["name"],
        translation=record["position"],
        rotation=[float(c) for c in quaternion],
        extras={"colontexture_marker": {key: value for key, value in record.items() if key != "node"}},
    )


def _marker_atlas_notes(atlas: MarkerAtlas, slots: dict[str, int]) -> dict:
    return {
        "texture": slots["markers"],
        "texCoord": 2,
        "width": int(atlas.image.shape[1]),
        "height": int(atlas.image.shape[0]),
        "texel_mm": round(atlas.texel_mm, 4),
        "radius_mm": atlas.radius_mm,
        "content": "RGBA: A = the texel's coverage by a marker disc (round on the wall), RGB = colour x A",
        "layout": "s = U / 2 across (repeat), t = V down (rectum at the top), as normal_map.png",
    }


def write_marker_atlas(atlas: MarkerAtlas, path: str | Path) -> Path:
    """Write the marker atlas as an RGBA PNG (row 0 = V 0 at the top), atomically."""
    return write_png(atlas.image, path)


def write_obj(
    surface: vtk.vtkPolyData,
    path: str | Path,
    *,
    texture: str = "mucosa",
    v_repeats: float | None = None,
    uv: str = "paper",
) -> list[Path]:
    """Write ``path`` (.obj), the ``.mtl`` beside it and the texture PNG (LPS millimetres); ``uv`` as
    :func:`write_glb`'s.

    Returns the written files.
    """
    arrays = _arrays(surface)
    repeats = v_repeats_of(surface) if v_repeats is None else float(v_repeats)
    path = Path(path)
    triangles = arrays["triangles"]
    around, along = (arrays["uv"][:, 0], arrays["uv"][:, 1] * repeats) if uv == "paper" else _conformal_set(arrays).T
    u = around[triangles]
    # unwrap each triangle's corners to within half a turn of its first corner
    s = u[:, :1] + wrap(u - u[:, :1], 2.0)  # the glb's base-colour texels (TEXCOORD_0)
    t = along[triangles]
    texture_file = path.with_name(f"{path.stem}_{texture}.png")
    with atomic_file(texture_file) as temporary:
        shutil.copyfile(resources_dir() / "Textures" / f"{texture}.png", temporary)
    mtl = path.with_suffix(".mtl")
    material = [
        "# ColonTexture",
        "newmtl colon",
        "Ka 0.15 0.15 0.15",
        "Kd 1 1 1",
        "Ks 0.1 0.1 0.1",
        "Ns 20",
        f"map_Kd {texture_file.name}",
    ]
    with atomic_file(mtl) as temporary:
        temporary.write_text("\n".join(material) + "\n", encoding="utf-8")
    corner_uv = np.stack([s.reshape(-1), t.reshape(-1)], axis=1)
    with atomic_file(path) as temporary, open(temporary, "w", encoding="utf-8") as handle:
        handle.write(
            "# ColonTexture colon surface, LPS millimetres; UVs per face corner, seam-free with a repeating texture\n"
        )
        handle.write(f"mtllib {mtl.name}\no colon\nusemtl colon\n")
        np.savetxt(handle, arrays["points"], fmt="v %.5f %.5f %.5f")
        np.savetxt(handle, arrays["normals"], fmt="vn %.5f %.5f %.5f")
        np.savetxt(handle, corner_uv, fmt="vt %.6f %.6f")
        corners = np.arange(len(corner_uv)).reshape(-1, 3) + 1
        vertices = triangles + 1
        faces = np.stack([vertices, corners, vertices], axis=2).reshape(len(triangles), 9)
        np.savetxt(handle, faces, fmt="f %d/%d/%d %d/%d/%d %d/%d/%d")
    return [path, mtl, texture_file]


def write_vtp(
    surface: vtk.vtkPolyData,
    path: str | Path,
    *,
    texture: str = "mucosa",
    v_repeats: float | None = None,
    normal_map: np.ndarray | None = None,
    uv: str = "paper",
) -> list[Path]:
    """Write the colon for VTK-based viewers (pyvista, ParaView, 3D Slicer): ``path`` (.vtp), the tiled
    texture beside it and, with ``normal_map``, the normal map VTK's own normal mapping decodes.

    The vertices are split along the U = 0/2 cut (as the glb's). Point data: ``Normals`` (active,
    into the lumen), ``TextureCoordinates`` (active: ``(U, V x repeats)`` with U continuous across
    the cut, for the tiled texture with repeat on: the glb's base-colour texels), ``NormalMapTCoords``
    (``(U / 2, 1 - V)``: the normal map's, VTK's rows running bottom up), ``Tangents`` (active: along
    increasing U, orthogonal to the normal; VTK's shader takes ``N x T`` as the bitangent, which
    points to decreasing V), ``U`` and ``V``. The normal map written is the glb's image (green along
    ``N x T``), 8 bit. The mesh's field data (``VRepeats``, ...) is kept.

    Parameters
    ----------
    surface
        A ``colon.vtp`` mesh.
    path
        Output ``.vtp`` file; the texture goes to ``<stem>_<texture>.png``, the normal map to
        ``<stem>_normal_map.png``.
    texture
        Tiled texture: ``mucosa``, ``checker`` or ``strips``.
    v_repeats
        Texture repeats along V (default: the mesh's ``VRepeats``).
    normal_map
        A baked ``(height, width, 3)`` normal map (``normal_map.png`` decoded).
    uv
        The active TCoords' set, as :func:`write_glb`'s.

    Returns
    -------
    list of Path
        The files written.
    """
    path = Path(path)
    repeats = v_repeats_of(surface) if v_repeats is None else float(v_repeats)
    arrays = _arrays(surface)
    source, corners, unwrapped, tiled = _tiled_split(arrays, repeats, uv)
    v = arrays["uv"][:, 1][source]
    normals = arrays["normals"][source]
    tangents, _ = cut_frame(normals, arrays["tangents"][source], arrays["bitangents"][source])
    mesh = vtk.vtkPolyData()
    points = vtk.vtkPoints()
    points.SetData(numpy_support.numpy_to_vtk(arrays["points"][source].astype(np.float32), deep=True))
    mesh.SetPoints(points)
    cells = vtk.vtkCellArray()
    cells.SetData(3, numpy_support.numpy_to_vtk(corners.astype(np.int64).reshape(-1), deep=True))
    mesh.SetPolys(cells)
    data = mesh.GetPointData()
    data.SetNormals(add_point_array(mesh, "Normals", normals, dtype=np.float32))
    data.SetTCoords(add_point_array(mesh, "TextureCoordinates", tiled))
    add_point_array(mesh, "NormalMapTCoords", np.column_stack([0.5 * unwrapped, 1.0 - v]), dtype=np.float32)
    data.SetTangents(add_point_array(mesh, "Tangents", tangents, dtype=np.float32))
    add_point_array(mesh, "U", arrays["uv"][:, 0][source], dtype=np.float32)
    add_point_array(mesh, "V", v, dtype=np.float32)
    mesh.GetFieldData().ShallowCopy(surface.GetFieldData())
    texture_file = path.with_name(f"{path.stem}_{texture}.png")
    written = [write_polydata(mesh, path), texture_file]
    with atomic_file(texture_file) as temporary:
        shutil.copyfile(resources_dir() / "Textures" / f"{texture}.png", temporary)
    if normal_map is not None:
        normal_file = path.with_name(f"{path.stem}_normal_map.png")
        with atomic_file(normal_file) as temporary:
            Path(temporary).write_bytes(_gltf_normal_image(normal_map))
        written.append(normal_file)
    return written


def describe(path: str | Path) -> dict:
    """Read the JSON chunk of a ``.glb`` (for reports and tests)."""
    data = Path(path).read_bytes()
    length = int.from_bytes(data[12:16], "little")
    return json.loads(data[20 : 20 + length])
