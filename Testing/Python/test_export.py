"""Simulator exports read back with independent readers, and the normal-mapping frame."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import points_of, tcoords_of
from scipy.spatial import cKDTree

EXECUTABLE = Path(sys.executable).parent / "colontexture"
COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
DTYPES = {5126: np.float32, 5125: np.uint32, 5123: np.uint16}


def read_glb(path: Path) -> tuple[dict, bytes]:
    """Minimal GLB reader (JSON and BIN chunks), written from the glTF 2.0 specification."""
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    json_length, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == 0x4E4F534A
    document = json.loads(data[20 : 20 + json_length])
    offset = 20 + json_length
    bin_length, bin_type = struct.unpack_from("<II", data, offset)
    assert bin_type == 0x004E4942
    return document, data[offset + 8 : offset + 8 + bin_length]


def accessor(document: dict, blob: bytes, index: int) -> np.ndarray:
    spec = document["accessors"][index]
    view = document["bufferViews"][spec["bufferView"]]
    dtype = DTYPES[spec["componentType"]]
    count = spec["count"] * COMPONENTS[spec["type"]]
    start = view.get("byteOffset", 0) + spec.get("byteOffset", 0)
    return np.frombuffer(blob, dtype=dtype, count=count, offset=start).reshape(spec["count"], -1)


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory, tube_result):
    from ColonTextureLib.io import write_json, write_polydata

    folder = tmp_path_factory.mktemp("run")
    write_polydata(tube_result.surface, folder / "colon.vtp")
    write_polydata(tube_result.centreline_polydata, folder / "centreline.vtp")
    write_json(tube_result.report, folder / "report.json")
    return folder


def uv_gradients(positions: np.ndarray, triangles: np.ndarray, st: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle, the surface's derivatives dP/ds and dP/dt of a UV set (NaN where degenerate)."""
    e1 = positions[triangles[:, 1]] - positions[triangles[:, 0]]
    e2 = positions[triangles[:, 2]] - positions[triangles[:, 0]]
    d1, d2 = st[triangles[:, 1]] - st[triangles[:, 0]], st[triangles[:, 2]] - st[triangles[:, 0]]
    determinant = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        ds = (e1 * d2[:, 1:] - e2 * d1[:, 1:]) / determinant[:, None]
        dt = (e2 * d1[:, :1] - e1 * d2[:, :1]) / determinant[:, None]
    return ds, dt


def tangent_convention(document: dict, blob: bytes, texcoord: str) -> tuple[float, float]:
    """Shares of triangles whose TANGENT runs along increasing s of a UV set, and whose glTF bitangent
    ``w (N x T)`` runs along decreasing t (glTF's convention)."""
    primitive = document["meshes"][0]["primitives"][0]
    attributes = primitive["attributes"]
    positions = accessor(document, blob, attributes["POSITION"]).astype(float)
    normals = accessor(document, blob, attributes["NORMAL"]).astype(float)
    tangents = accessor(document, blob, attributes["TANGENT"]).astype(float)
    st = accessor(document, blob, attributes[texcoord]).astype(float)
    triangles = accessor(document, blob, primitive["indices"]).reshape(-1, 3).astype(int)
    ds, dt = uv_gradients(positions, triangles, st)
    usable = np.isfinite(ds).all(axis=1) & np.isfinite(dt).all(axis=1)
    corner = triangles[usable, 0]
    bitangent = np.cross(normals[corner], tangents[corner, :3]) * tangents[corner, 3:]
    along_s = np.mean(np.sum(tangents[corner, :3] * ds[usable], axis=1) > 0)
    against_t = np.mean(np.sum(bitangent * dt[usable], axis=1) < 0)
    return float(along_s), float(against_t)


def test_glb_round_trip(run_folder, tube_result):
    """The default glb: vertices split along the cut, the tiled texture on TEXCOORD_0 as the core base
    colour (U continuous), the strips' U1 and U2 sets, the atlas set, glTF's tangent convention."""
    import trimesh

    out = run_folder / "colon.glb"
    subprocess.run([str(EXECUTABLE), "export", str(run_folder), "--glb", str(out)], check=True)
    from ColonTextureLib.outputs.export import LPS_TO_GLTF
    from ColonTextureLib.outputs.render import resources_dir

    points = points_of(tube_result.surface)
    u, v = tcoords_of(tube_result.surface)
    repeats = tube_result.report["texture_v_repeats"]
    scene = trimesh.load(out)
    mesh = next(iter(scene.geometry.values()))
    assert len(mesh.faces) == tube_result.report["counts"]["triangles"] and len(mesh.vertices) > len(points)
    document, blob = read_glb(out)
    attributes = document["meshes"][0]["primitives"][0]["attributes"]
    assert set(attributes) == {"POSITION", "NORMAL", "TANGENT", *(f"TEXCOORD_{k}" for k in range(4))}
    positions = accessor(document, blob, attributes["POSITION"]).astype(float)
    source = cKDTree(points @ LPS_TO_GLTF.T).query(positions)[1]  # each glb vertex's colon.vtp vertex
    assert np.allclose(positions, points[source] @ LPS_TO_GLTF.T, atol=1e-6)
    assert np.array_equal(source[: len(points)], np.arange(len(points)))  # the copies come after
    t0, t1, t2, t3 = (accessor(document, blob, attributes[f"TEXCOORD_{k}"]).astype(float) for k in range(4))
    us, vs = u[source], v[source]
    assert np.allclose(np.mod(t0[:, 0], 2.0), us, atol=1e-5) and np.allclose(t0[:, 1], vs * repeats, atol=1e-4)
    assert np.allclose(t1[:, 0], np.where(us < 1, us, 2 - us), atol=1e-6)  # eq. 11
    assert np.allclose(t3[:, 0], np.where(us <= 0.5, us + 0.5, np.where(us < 1.5, 1.5 - us, us - 1.5)), atol=1e-6)
    assert np.allclose(t1[:, 1], t0[:, 1]) and np.allclose(t3[:, 1], t0[:, 1])
    assert np.allclose(t2, np.column_stack([0.5 * t0[:, 0], vs]), atol=1e-6)
    indices = accessor(document, blob, document["meshes"][0]["primitives"][0]["indices"]).reshape(-1, 3)
    assert np.array_equal(indices, mesh.faces)
    body = np.all((vs[indices] > 0.05) & (vs[indices] < 0.95), axis=1)  # off the end caps (U circles the pole)
    assert np.ptp(t0[indices[body], 0], axis=1).max() < 0.2  # no triangle jumps by a turn: no cut line
    normals = accessor(document, blob, attributes["NORMAL"])
    tangents = accessor(document, blob, attributes["TANGENT"])
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-4)
    assert np.allclose(np.abs(tangents[:, 3]), 1)
    assert np.abs(np.sum(tangents[:, :3] * normals, axis=1)).max() < 1e-3
    along_s, against_t = tangent_convention(document, blob, "TEXCOORD_0")
    assert along_s > 0.97 and against_t > 0.97, (along_s, against_t)
    material = document["materials"][0]
    assert material["pbrMetallicRoughness"]["baseColorTexture"] == {"index": 0, "texCoord": 0}
    view = document["bufferViews"][document["images"][document["textures"][0]["source"]]["bufferView"]]
    embedded = blob[view.get("byteOffset", 0) : view.get("byteOffset", 0) + view["byteLength"]]
    assert embedded == (resources_dir() / "Textures" / "mucosa.png").read_bytes()  # the tiled texture itself
    sampler = document["samplers"][document["textures"][0]["sampler"]]
    assert sampler["wrapS"] == sampler["wrapT"] == 10497  # REPEAT
    extras = material["extras"]["colontexture"]
    assert extras["texture1"]["texCoord"] == 1 and extras["texture2"]["texCoord"] == 3
    assert all("sRGB" in extras[key]["colour_space"] for key in ("base_color", "texture1", "texture2"))


def test_obj_export(run_folder, tube_result):
    import trimesh

    out = run_folder / "colon.obj"
    subprocess.run([str(EXECUTABLE), "export", str(run_folder), "--obj", str(out), "--texture", "checker"], check=True)
    assert (run_folder / "colon.mtl").is_file() and (run_folder / "colon_checker.png").is_file()
    mesh = trimesh.load(out, process=False)
    assert len(mesh.faces) == tube_result.report["counts"]["triangles"]
    # per-corner UVs: within every face off the end caps (where U circles the pole) s spans well
    # under half a texture, so no triangle sweeps the seam
    uv = mesh.visual.uv[mesh.faces]
    repeats = tube_result.report["texture_v_repeats"]
    body = np.all((uv[..., 1] > 0.05 * repeats) & (uv[..., 1] < 0.95 * repeats), axis=1)
    assert np.max(np.ptp(uv[body][..., 0], axis=1)) < 0.2
    assert np.min(uv[body][..., 0]) < 0.02 and np.max(uv[body][..., 0]) > 1.98  # the seam is crossed, unwrapped
    # the texels have the glb's aspect: its base colour's (TEXCOORD_0) wall per unit s and t, face by face
    glb = run_folder / "aspect.glb"
    subprocess.run([str(EXECUTABLE), "export", str(run_folder), "--glb", str(glb)], check=True)
    document, blob = read_glb(glb)
    primitive = document["meshes"][0]["primitives"][0]
    st = accessor(document, blob, primitive["attributes"]["TEXCOORD_0"]).astype(float)
    positions = accessor(document, blob, primitive["attributes"]["POSITION"]).astype(float) * 1e3
    ds, dt = uv_gradients(positions, accessor(document, blob, primitive["indices"]).reshape(-1, 3).astype(int), st)
    corner_uv = mesh.visual.uv.reshape(-1, 2) if len(mesh.visual.uv) == 3 * len(mesh.faces) else mesh.visual.uv
    obj_ds, obj_dt = uv_gradients(np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(corner_uv))
    glb_aspect = np.linalg.norm(ds, axis=1) / np.linalg.norm(dt, axis=1)
    obj_aspect = np.linalg.norm(obj_ds, axis=1) / np.linalg.norm(obj_dt, axis=1)
    assert np.nanmedian(obj_aspect) == pytest.approx(np.nanmedian(glb_aspect), rel=0.01)


def test_tangents_run_along_increasing_u_and_v(tube_result):
    from vtk.util import numpy_support

    data = tube_result.surface.GetPointData()
    tangents = numpy_support.vtk_to_numpy(data.GetArray("Tangents")).astype(float)
    bitangents = numpy_support.vtk_to_numpy(data.GetArray("Bitangents")).astype(float)
    normals = numpy_support.vtk_to_numpy(data.GetNormals()).astype(float)
    assert np.abs(np.sum(tangents * normals, axis=1)).max() < 1e-5
    assert np.allclose(np.linalg.norm(tangents, axis=1), 1, atol=1e-5)
    from ColonTextureLib.arrays import polydata_triangles
    from ColonTextureLib.evaluation.quality import circular_difference, mesh_edges

    points = points_of(tube_result.surface)
    u, v = tcoords_of(tube_result.surface)
    edges = mesh_edges(polydata_triangles(tube_result.surface))
    a, b = edges[:, 0], edges[:, 1]
    du, dv = circular_difference(u[b], u[a], 2.0), v[b] - v[a]
    step = points[b] - points[a]
    interior = (v[a] > 0.05) & (v[a] < 0.95)
    around = interior & (np.abs(du) * np.pi * 20 > 5 * np.abs(dv) * tube_result.centreline.length)
    along = interior & (np.abs(dv) * tube_result.centreline.length > 5 * np.abs(du) * np.pi * 20)
    assert np.mean(np.sign(np.sum(tangents[a[around]] * step[around], axis=1)) == np.sign(du[around])) > 0.97
    assert np.mean(np.sign(np.sum(bitangents[a[along]] * step[along], axis=1)) == np.sign(dv[along])) > 0.97


def test_render_command(run_folder, tmp_path):
    from ColonTextureLib.outputs.textures import read_png

    png = tmp_path / "endo.png"
    subprocess.run(
        [
            str(EXECUTABLE),
            "render",
            str(run_folder),
            "--png",
            str(png),
            "--view",
            "endoscopic",
            "--v",
            "0.5",
            "--size",
            "160",
            "120",
        ],
        check=True,
    )
    image = read_png(png)
    assert image.shape == (120, 160, 3) and (image.sum(axis=2) > 30).mean() > 0.9


def test_render_and_export_reject_a_folder_without_a_run(tmp_path):
    for command in (
        ["render", str(tmp_path), "--png", str(tmp_path / "x.png")],
        ["export", str(tmp_path), "--glb", str(tmp_path / "x.glb")],
    ):
        result = subprocess.run([str(EXECUTABLE), *command], capture_output=True, text=True)
        assert result.returncode == 2 and result.stderr.startswith("error:") and "colon.vtp" in result.stderr


VALIDATOR = Path(__file__).resolve().parents[2] / ".venv" / "node" / "node_modules"
VALIDATE_SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "gltf_validate.mjs"


def khronos_validate(path: Path) -> dict:
    """The Khronos glTF Validator's report on a file (skips where node or the npm package is missing)."""
    import os
    import shutil

    if shutil.which("node") is None:
        pytest.skip("node is not installed, so the Khronos glTF Validator cannot run")
    if not (VALIDATOR / "gltf-validator").is_dir():
        pytest.skip(f"the gltf-validator npm package is not in {VALIDATOR} (bash scripts/setup installs it)")
    result = subprocess.run(
        ["node", str(VALIDATE_SCRIPT), str(path)],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "NODE_PATH": str(VALIDATOR)},
    )
    return json.loads(result.stdout)


def _validator_errors(report: dict) -> list:
    return [m for m in report["issues"]["messages"] if m["severity"] == 0]


def test_glb_passes_the_khronos_validator(run_folder, torus_result, tmp_path):
    from ColonTextureLib.outputs.export import write_glb

    tube_glb = tmp_path / "tube.glb"
    subprocess.run([str(EXECUTABLE), "export", str(run_folder), "--glb", str(tube_glb)], check=True)
    torus_glb = write_glb(torus_result.surface, tmp_path / "torus.glb")
    for path in (tube_glb, torus_glb):
        report = khronos_validate(path)
        assert report["issues"]["numErrors"] == 0, _validator_errors(report)[:5]
        assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"][:5]


@pytest.mark.real_data
def test_real_colon_glb_passes_the_khronos_validator(real_colon, tmp_path):
    points, landmarks = real_colon["points"], real_colon["landmarks"]
    caecum = points[(landmarks["ICVc"] + landmarks["AO"]) // 2]
    out = tmp_path / "run"
    subprocess.run(
        [str(EXECUTABLE), "run", str(real_colon["mask"]), "--mask", "--out", str(out), "--quiet",
         "--rectum", *map(str, points[0]), "--caecum", *map(str, caecum)],
        check=True,
    )  # fmt: skip
    subprocess.run([str(EXECUTABLE), "export", str(out), "--glb", str(tmp_path / "colon.glb")], check=True)
    report = khronos_validate(tmp_path / "colon.glb")
    print(f"\nKhronos glTF Validator on the real colon: {report['issues']['numErrors']} errors, "
          f"{report['issues']['numWarnings']} warnings, {report['issues']['numInfos']} infos")  # fmt: skip
    assert report["issues"]["numErrors"] == 0, _validator_errors(report)[:5]
    assert report["issues"]["numWarnings"] == 0


def test_tangent_frames_are_unit_even_without_usable_triangles():
    from ColonTextureLib.stages.tcoords import tangent_frames

    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    triangles = np.array([[0, 1, 2]])
    normals = np.tile([0.0, 0.0, 1.0], (3, 1))
    u = np.zeros(3)  # a degenerate chart triangle: no dP/dU anywhere
    tangents, bitangents = tangent_frames(points, triangles, normals, u, np.zeros(3))
    assert np.allclose(np.linalg.norm(tangents, axis=1), 1.0)
    assert np.allclose(np.linalg.norm(bitangents, axis=1), 1.0)
    assert np.allclose(np.sum(tangents * normals, axis=1), 0.0)
    assert np.allclose(np.sum(bitangents * tangents, axis=1), 0.0)


def test_vtp_export_for_vtk_viewers(run_folder, tube_result, tmp_path):
    """``export --vtp``: split along the cut, active TCoords the tiled texture shows seam-free with
    repeat on (the glb's base-colour texels), the normal map's coordinates, and a tangent frame whose
    N x T (VTK's bitangent) points to decreasing V; colon.vtp itself is left as it is."""
    from vtk.util import numpy_support

    from ColonTextureLib.io import read_polydata

    before = (run_folder / "colon.vtp").read_bytes()
    out = tmp_path / "viewer.vtp"
    subprocess.run([str(EXECUTABLE), "export", str(run_folder), "--vtp", str(out)], check=True)
    assert (tmp_path / "viewer_mucosa.png").is_file() and (run_folder / "colon.vtp").read_bytes() == before
    mesh = read_polydata(out)
    data = mesh.GetPointData()
    st = numpy_support.vtk_to_numpy(data.GetTCoords()).astype(float)
    atlas = numpy_support.vtk_to_numpy(data.GetArray("NormalMapTCoords")).astype(float)
    normals = numpy_support.vtk_to_numpy(data.GetNormals()).astype(float)
    tangents = numpy_support.vtk_to_numpy(data.GetTangents()).astype(float)
    points = numpy_support.vtk_to_numpy(mesh.GetPoints().GetData()).astype(float)
    triangles = numpy_support.vtk_to_numpy(mesh.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    u, v = tcoords_of(tube_result.surface)
    source = cKDTree(points_of(tube_result.surface)).query(points)[1]
    repeats = tube_result.report["texture_v_repeats"]
    assert len(points) > len(u) and len(triangles) == tube_result.report["counts"]["triangles"]
    assert np.allclose(np.mod(st[:, 0], 2.0), u[source], atol=1e-5) and np.allclose(st[:, 1], v[source] * repeats)
    assert np.allclose(atlas, np.column_stack([0.5 * st[:, 0], 1.0 - v[source]]), atol=1e-5)
    body = np.all((v[source][triangles] > 0.05) & (v[source][triangles] < 0.95), axis=1)
    assert np.ptp(st[triangles[body], 0], axis=1).max() < 0.2  # no triangle jumps by a turn
    ds, dt = uv_gradients(points, triangles, st)
    usable = np.isfinite(ds).all(axis=1) & body
    corner = triangles[usable, 0]
    bitangent = np.cross(normals[corner], tangents[corner])  # VTK's shader's
    assert np.mean(np.sum(tangents[corner] * ds[usable], axis=1) > 0) > 0.97
    assert np.mean(np.sum(bitangent * dt[usable], axis=1) < 0) > 0.97
    assert np.abs(np.sum(tangents * normals, axis=1)).max() < 1e-4
    result = subprocess.run(
        [str(EXECUTABLE), "export", str(run_folder), "--vtp", str(tmp_path / "x.obj")], capture_output=True, text=True
    )
    assert result.returncode == 2 and result.stderr.startswith("error:") and not (tmp_path / "x.obj").exists()
