"""Files a simulator loads: glTF 2.0 binary with both texture-coordinate sets, and OBJ + MTL.

glTF (``.glb``)
    Positions and normals in glTF's frame: metres, +Y = patient superior, +Z = patient anterior,
    +X = patient left (a proper rotation of LPS, so triangle winding is kept; front faces face
    the lumen). ``TEXCOORD_0 = (U1, V * repeats)`` and ``TEXCOORD_1 = (U2, V * repeats)`` (eq. 11-12),
    ``TANGENT`` along increasing ``TEXCOORD_0.s`` with the handedness in w. The two strip textures
    are embedded: texture 1 is the material's base colour (on ``TEXCOORD_0``); texture 2 is
    named in the material's ``extras.colontexture`` (on ``TEXCOORD_1``). The colour is
    ``texture1(TEXCOORD_0) + texture2(TEXCOORD_1)``, as ``Resources/Shaders/two_texture.frag`` does;
    a viewer that only knows the core material shows texture 1 alone (black bands).

glTF with a normal map (``normal_map=``, :mod:`ColonTextureLib.outputs.normal_map`)
    The baked atlas is the material's ``normalTexture`` on ``TEXCOORD_2 = (U / 2, V)`` (its own
    UV set: the atlas is unique, not repeated). glTF allows one ``TANGENT``, which must belong to
    the normal texture's UV set, so with a normal map it follows ``TEXCOORD_2``: ``xyz`` along
    increasing U (no flip at U = 1), ``w`` such that ``cross(NORMAL, TANGENT.xyz) * w`` points to
    decreasing ``TEXCOORD_2.t`` (glTF's +Y, up in the image), and the embedded image's green
    channel is flipped to match (glTF's convention; ``normal_map.png`` keeps +V). The vertices
    are split along one U = 0/2 cut: the triangles that cross it get copies of their low-U
    corners with ``TEXCOORD_2.s`` one more, so no triangle interpolates across the atlas; the
    normal texture's sampler repeats along s (its columns wrap round the colon: the texels either
    side of the cut are neighbours on the wall) and clamps along t. Texels outside the chart were
    filled from their nearest covered texel when baking (padding), so filtering and mipmaps
    never pull in empty texels.

OBJ (``.obj`` + ``.mtl``)
    LPS millimetres, one UV set ``(U / 2, V * repeats)`` with one ordinary repeating texture.
    OBJ stores UVs per face corner, so the triangles across the U = 0/2 seam get U unwrapped by
    one turn: with the texture set to repeat (the default in most tools) there is no seam; a
    tool that clamps UVs to [0, 1] shows one along U = 0.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import vtk
from vtk.util import numpy_support

from ..arrays import wrap
from ..io import atomic_file
from ..stages.tcoords import mirrored_u, rotated_u
from .render import resources_dir, v_repeats_of

__all__ = ["LPS_TO_GLTF", "describe", "write_glb", "write_obj"]

# glTF axes (x, y, z) = (patient left, superior, anterior) in metres
LPS_TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]) * 1e-3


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
    if data.GetArray("Tangents") is None or data.GetArray("Bitangents") is None:
        from ..stages.tcoords import tangent_frames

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
    """
    import pygltflib as gl

    repeats = v_repeats_of(surface) if v_repeats is None else float(v_repeats)
    arrays = _arrays(surface)
    if normal_map is None:
        vertex, indices = _gltf_vertex_data(arrays, repeats)
    else:
        vertex, indices = _gltf_atlas_vertex_data(arrays, repeats)
    images = [(resources_dir() / "Textures" / f"{texture}_strip{k}.png").read_bytes() for k in (1, 2)]
    if normal_map is not None:
        images.append(_gltf_normal_image(normal_map))
    binary = _GlbBuffer()
    texcoords = {
        f"TEXCOORD_{k}": binary.attribute(vertex[f"texcoord{k}"], gl.VEC2)
        for k in range(3 if normal_map is not None else 2)
    }
    attributes = gl.Attributes(
        POSITION=binary.attribute(vertex["position"], gl.VEC3, bounds=True),
        NORMAL=binary.attribute(vertex["normal"], gl.VEC3),
        TANGENT=binary.attribute(vertex["tangent"], gl.VEC4),
        **texcoords,
    )
    index_accessor = binary.indices(indices)
    image_views = [binary.add(data) for data in images]
    primitive = gl.Primitive(attributes=attributes, indices=index_accessor, material=0, mode=gl.TRIANGLES)
    gltf = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator="ColonTexture"),
        scene=0,
        scenes=[gl.Scene(nodes=[0])],
        nodes=[gl.Node(mesh=0, name="colon")],
        meshes=[gl.Mesh(name="colon", primitives=[primitive])],
        accessors=binary.accessors,
        bufferViews=binary.views,
        buffers=[gl.Buffer(byteLength=binary.offset)],
        images=[
            gl.Image(bufferView=view, mimeType="image/png", name=(f"{texture}_strip{k + 1}" if k < 2 else "normal_map"))
            for k, view in enumerate(image_views)
        ],
        samplers=[
            gl.Sampler(magFilter=gl.LINEAR, minFilter=gl.LINEAR_MIPMAP_LINEAR, wrapS=gl.REPEAT, wrapT=gl.REPEAT),
            gl.Sampler(magFilter=gl.LINEAR, minFilter=gl.LINEAR_MIPMAP_LINEAR, wrapS=gl.REPEAT, wrapT=gl.CLAMP_TO_EDGE),
        ][: 1 if normal_map is None else 2],
        textures=[gl.Texture(source=0, sampler=0), gl.Texture(source=1, sampler=0)]
        + ([] if normal_map is None else [gl.Texture(source=2, sampler=1)]),
        materials=[_two_texture_material(repeats, normal_map=normal_map is not None)],
    )
    gltf.set_binary_blob(binary.blob())
    path = Path(path)
    with atomic_file(path) as temporary:
        gltf.save_binary(str(temporary))
    return path


def _gltf_vertex_data(arrays: dict, repeats: float) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-vertex glTF attributes (metres, glTF axes) and the triangle indices."""
    u, v = arrays["uv"][:, 0], arrays["uv"][:, 1]
    rotation = LPS_TO_GLTF / 1e-3
    # glTF tangents follow TEXCOORD_0.s = U1, which runs backwards where U >= 1
    direction = np.where(u < 1.0, 1.0, -1.0)[:, None]
    tangent_lps = arrays["tangents"] * direction
    handedness = np.sign(np.sum(np.cross(arrays["normals"], tangent_lps) * arrays["bitangents"], axis=1))
    handedness[handedness == 0] = 1.0
    vertex = {
        "position": (arrays["points"] @ LPS_TO_GLTF.T).astype(np.float32),
        "normal": (arrays["normals"] @ rotation.T).astype(np.float32),
        "tangent": np.concatenate([tangent_lps @ rotation.T, handedness[:, None]], axis=1).astype(np.float32),
        "texcoord0": np.stack([mirrored_u(u), v * repeats], axis=1).astype(np.float32),
        "texcoord1": np.stack([rotated_u(u), v * repeats], axis=1).astype(np.float32),
    }
    return vertex, arrays["triangles"].astype(np.uint32).reshape(-1)


def _gltf_atlas_vertex_data(arrays: dict, repeats: float) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The attributes with the normal map's UV set: vertices split along the U = 0/2 cut, ``TEXCOORD_2``
    = (U / 2, V) with the seam triangles' low-U corners one more along s, ``TANGENT`` along it."""
    triangles = arrays["triangles"]
    u = arrays["uv"][:, 0]
    corner_u = u[triangles]
    unwrapped = corner_u[:, :1] + wrap(corner_u - corner_u[:, :1], 2.0)  # as the bake unwrapped them
    unwrapped += np.where(unwrapped.min(axis=1, keepdims=True) < 0.0, 2.0, 0.0)
    shifted = unwrapped >= 2.0  # the corners past the cut of the triangles across it, given U + 2
    copies, inverse = np.unique(triangles[shifted], return_inverse=True)
    corners = triangles.copy()
    corners[shifted] = len(u) + inverse.reshape(-1)
    source = np.concatenate([np.arange(len(u)), copies])  # each output vertex's mesh vertex
    s = 0.5 * u[source] + np.concatenate([np.zeros(len(u)), np.ones(len(copies))])
    v = arrays["uv"][:, 1][source]
    rotation = LPS_TO_GLTF / 1e-3
    normals, tangents = arrays["normals"][source], arrays["tangents"][source]
    # glTF: bitangent = cross(normal, tangent) * w points to decreasing t (+Y, up in the image) = decreasing V
    handedness = -np.sign(np.sum(np.cross(normals, tangents) * arrays["bitangents"][source], axis=1))
    handedness[handedness == 0] = 1.0
    vertex = {
        "position": (arrays["points"][source] @ LPS_TO_GLTF.T).astype(np.float32),
        "normal": (normals @ rotation.T).astype(np.float32),
        "tangent": np.concatenate([tangents @ rotation.T, handedness[:, None]], axis=1).astype(np.float32),
        "texcoord0": np.stack([mirrored_u(u[source]), v * repeats], axis=1).astype(np.float32),
        "texcoord1": np.stack([rotated_u(u[source]), v * repeats], axis=1).astype(np.float32),
        "texcoord2": np.stack([s, v], axis=1).astype(np.float32),
    }
    return vertex, corners.astype(np.uint32).reshape(-1)


def _gltf_normal_image(normal_map: np.ndarray) -> bytes:
    """The atlas as an 8-bit PNG in glTF's convention: green along +Y (decreasing t), so flipped."""
    import tempfile

    from .normal_map import encode
    from .textures import write_png

    components = np.asarray(normal_map, dtype=np.float32) * np.array([1.0, -1.0, 1.0], np.float32)
    with tempfile.TemporaryDirectory() as folder:
        path = write_png(encode(components, bits=8), Path(folder) / "normal_map.png")
        return path.read_bytes()


class _GlbBuffer:
    """The one binary buffer of a .glb: 4-byte aligned views and their accessors."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.views: list = []
        self.accessors: list = []
        self.offset = 0

    def add(self, data: bytes, target=None) -> int:
        import pygltflib as gl

        padding = (-len(data)) % 4
        self.chunks.append(data + b"\0" * padding)
        self.views.append(gl.BufferView(buffer=0, byteOffset=self.offset, byteLength=len(data), target=target))
        self.offset += len(data) + padding
        return len(self.views) - 1

    def attribute(self, values: np.ndarray, kind: str, *, bounds: bool = False) -> int:
        import pygltflib as gl

        view = self.add(values.tobytes(), gl.ARRAY_BUFFER)
        accessor = gl.Accessor(bufferView=view, componentType=gl.FLOAT, count=len(values), type=kind)
        if bounds:
            accessor.min = values.min(axis=0).tolist()
            accessor.max = values.max(axis=0).tolist()
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def indices(self, indices: np.ndarray) -> int:
        import pygltflib as gl

        view = self.add(indices.tobytes(), gl.ELEMENT_ARRAY_BUFFER)
        self.accessors.append(
            gl.Accessor(bufferView=view, componentType=gl.UNSIGNED_INT, count=len(indices), type=gl.SCALAR)
        )
        return len(self.accessors) - 1

    def blob(self) -> bytes:
        return b"".join(self.chunks)


def _two_texture_material(repeats: float, *, normal_map: bool = False):
    """The material: strip 1 on TEXCOORD_0 as base colour; strip 2 and the shading rule in ``extras``;
    the normal map (texture 2) on TEXCOORD_2 when there is one."""
    import pygltflib as gl

    notes = {
        "method": "colour = texture1(TEXCOORD_0) + texture2(TEXCOORD_1) (rotated U, eq. 11-12)",
        "texture1": {"index": 0, "texCoord": 0},
        "texture2": {"index": 1, "texCoord": 1},
        "v_repeats": repeats,
        "units": "metres; +X patient left, +Y superior, +Z anterior",
        "tangent": "along TEXCOORD_2.s (the normal map's atlas)" if normal_map else "along TEXCOORD_0.s (U1)",
    }
    if normal_map:
        notes["normal_map"] = {"index": 2, "texCoord": 2, "atlas": "s = U / 2 (repeat), t = V; green = glTF +Y"}
    return gl.Material(
        name="colon-two-texture",
        pbrMetallicRoughness=gl.PbrMetallicRoughness(
            baseColorTexture=gl.TextureInfo(index=0, texCoord=0), metallicFactor=0.0, roughnessFactor=0.6
        ),
        normalTexture=gl.NormalMaterialTexture(index=2, texCoord=2) if normal_map else None,
        doubleSided=True,
        extras={"colontexture": notes},
    )


def write_obj(
    surface: vtk.vtkPolyData, path: str | Path, *, texture: str = "mucosa", v_repeats: float | None = None
) -> list[Path]:
    """Write ``path`` (.obj), the ``.mtl`` beside it and the texture PNG (LPS millimetres).

    Returns the written files.
    """
    arrays = _arrays(surface)
    repeats = v_repeats_of(surface) if v_repeats is None else float(v_repeats)
    path = Path(path)
    triangles = arrays["triangles"]
    u = arrays["uv"][:, 0][triangles]
    # unwrap each triangle's corners to within half a turn of its first corner
    u = u[:, :1] + wrap(u - u[:, :1], 2.0)
    s = 0.5 * u
    t = arrays["uv"][:, 1][triangles] * repeats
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


def describe(path: str | Path) -> dict:
    """Read the JSON chunk of a ``.glb`` (for reports and tests)."""
    data = Path(path).read_bytes()
    length = int.from_bytes(data[12:16], "little")
    return json.loads(data[20 : 20 + length])
