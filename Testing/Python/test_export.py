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


def test_glb_round_trip(run_folder, tube_result):
    import trimesh

    out = run_folder / "colon.glb"
    subprocess.run([str(EXECUTABLE), "export", str(run_folder), "--glb", str(out)], check=True)
    from ColonTextureLib.outputs.export import LPS_TO_GLTF

    points = points_of(tube_result.surface)
    u, v = tcoords_of(tube_result.surface)
    repeats = tube_result.report["texture_v_repeats"]
    scene = trimesh.load(out)
    mesh = next(iter(scene.geometry.values()))
    assert len(mesh.vertices) == len(points) and len(mesh.faces) == tube_result.report["counts"]["triangles"]
    assert np.allclose(mesh.vertices, points @ LPS_TO_GLTF.T, atol=1e-6)
    document, blob = read_glb(out)
    attributes = document["meshes"][0]["primitives"][0]["attributes"]
    assert set(attributes) == {"POSITION", "NORMAL", "TANGENT", "TEXCOORD_0", "TEXCOORD_1"}
    t0 = accessor(document, blob, attributes["TEXCOORD_0"])
    t1 = accessor(document, blob, attributes["TEXCOORD_1"])
    assert np.allclose(t0[:, 0], np.where(u < 1, u, 2 - u), atol=1e-6)  # eq. 11
    assert np.allclose(t1[:, 0], np.where(u <= 0.5, u + 0.5, np.where(u < 1.5, 1.5 - u, u - 1.5)), atol=1e-6)
    assert np.allclose(t0[:, 1], v * repeats, atol=1e-4) and np.allclose(t1[:, 1], t0[:, 1])
    normals = accessor(document, blob, attributes["NORMAL"])
    tangents = accessor(document, blob, attributes["TANGENT"])
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-4)
    assert np.allclose(np.abs(tangents[:, 3]), 1)
    assert np.abs(np.sum(tangents[:, :3] * normals, axis=1)).max() < 1e-3
    indices = accessor(document, blob, document["meshes"][0]["primitives"][0]["indices"]).reshape(-1, 3)
    assert np.array_equal(indices, mesh.faces)
    assert len(document["images"]) == 2 and document["images"][0]["mimeType"] == "image/png"
    extras = document["materials"][0]["extras"]["colontexture"]
    assert extras["texture2"] == {"index": 1, "texCoord": 1}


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
    assert np.max(np.ptp(uv[body][..., 0], axis=1)) < 0.1
    assert np.min(uv[body][..., 0]) < 0.01 and np.max(uv[body][..., 0]) > 0.99  # the seam is crossed, unwrapped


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
