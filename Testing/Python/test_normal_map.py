"""Normal maps (paper 2.2): baked against analytic relief, rendered, exported, read back.

The phantoms carry Gaussian bumps and dimples 1-3 mm high and wide with an analytic surface
(:mod:`ColonTextureLib.synthetic.relief`), so the normal a renderer should show anywhere on the
wall is known. Points are sampled inside the triangles, where the map matters.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import vtk
from test_export import accessor, khronos_validate, read_glb

from ColonTextureLib import pipeline
from ColonTextureLib.outputs import normal_map as nm
from ColonTextureLib.outputs import render
from ColonTextureLib.stages import normal_map as baking  # (its private helpers, tested directly)
from ColonTextureLib.synthetic import relief

EXECUTABLE = Path(sys.executable).parent / "colontexture"
SAMPLES = 60000


def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


@pytest.fixture(scope="module")
def bumpy_tube():
    return relief.bumpy_tube_phantom(spacing=(0.5, 0.5, 0.5))


def texture_tube(phantom, decimation: float):
    truth = phantom.truth
    return pipeline.texture_mask(
        phantom.mask,
        phantom.geometry,
        rectum=truth["rectum_lps"],
        caecum=truth["caecum_lps"],
        parameters=pipeline.Parameters(decimation=decimation),
    )


def inside_triangles(surface, count: int, seed: int = 1):
    """Random points inside the triangles (area-uniform enough for medians): triangle ids and barycentrics."""
    arrays = baking._mesh_arrays(surface)
    rng = np.random.default_rng(seed)
    triangle = rng.integers(0, len(arrays["triangles"]), count)
    return arrays, triangle, rng.dirichlet([1.0, 1.0, 1.0], count)


def relief_errors(phantom, result, baked):
    """Median angle to the analytic normal, mesh vs map, on the bumps and away from them."""
    arrays, triangle, barycentric = inside_triangles(result.surface, SAMPLES)
    points, _, _, mesh_normal = nm.mesh_frames(arrays, triangle, barycentric)
    truth = relief.relief_normals(points, phantom.truth)
    mapped = nm.sample_normal_map(result.surface, baked.normals, triangle, barycentric)
    _, theta, s = relief._tube_coordinates(points, phantom.truth)
    nearest = np.full(len(points), np.inf)  # distance to the nearest bump centre, in its sigmas
    for bump in relief._bumps_of(phantom.truth):
        d = np.hypot(phantom.truth["wall_radius_mm"] * relief.wrap(theta - bump.theta, 2 * np.pi), s - bump.s_mm)
        nearest = np.minimum(nearest, d / bump.sigma_mm)
    on = nearest < 1.5
    length = phantom.truth["length_mm"]
    away = (nearest > 3.5) & (s > 5.0) & (s < length - 5.0)  # (the flat end caps are no tube wall)
    mesh, ours = angles_deg(mesh_normal, truth), angles_deg(mapped, truth)
    return {
        "on": (float(np.median(mesh[on])), float(np.median(ours[on]))),
        "away": (float(np.median(mesh[away])), float(np.median(ours[away]))),
    }


@pytest.fixture(scope="module")
def engine_tube(bumpy_tube):
    """Decimated the way engines want it (--decimation 0.95), and baked."""
    result = texture_tube(bumpy_tube, 0.95)
    return result, nm.bake_normal_map(result.surface, result.lumen, result.lumen_geometry)


def test_the_map_restores_the_bumps_the_decimated_mesh_lost(bumpy_tube, engine_tube):
    result, baked = engine_tube
    errors = relief_errors(bumpy_tube, result, baked)
    print(
        f"\ndecimation 0.95 ({result.surface.GetNumberOfPolys()} triangles): median angle to the analytic normal "
        f"on the bumps mesh {errors['on'][0]:.1f} deg, map {errors['on'][1]:.1f} deg; away mesh "
        f"{errors['away'][0]:.2f} deg, map {errors['away'][1]:.2f} deg; hit {baked.record['hit_fraction']:.4f}"
    )
    assert errors["on"][0] > 10.0  # the decimated mesh lost the relief: the map has work to do
    assert errors["on"][1] <= 0.5 * errors["on"][0]
    assert errors["away"][1] <= errors["away"][0]  # no worse where there is no relief
    assert baked.record["hit_fraction"] >= 0.999


def test_at_the_default_decimation_the_map_still_helps(bumpy_tube):
    result = texture_tube(bumpy_tube, 0.75)
    baked = nm.bake_normal_map(result.surface, result.lumen, result.lumen_geometry)
    errors = relief_errors(bumpy_tube, result, baked)
    print(
        f"\ndecimation 0.75 ({result.surface.GetNumberOfPolys()} triangles): on the bumps mesh {errors['on'][0]:.1f} "
        f"deg, map {errors['on'][1]:.1f} deg; away mesh {errors['away'][0]:.2f}, map {errors['away'][1]:.2f} deg"
    )
    assert errors["on"][1] < errors["on"][0]
    assert errors["away"][1] <= errors["away"][0]


def test_the_full_resolution_surface_lies_on_the_wall_with_the_bakes_normals(bumpy_tube, engine_tube):
    """The reference the render test compares with: the bake's source surface, on the analytic wall."""
    from vtk.util import numpy_support

    from ColonTextureLib.arrays import polydata_points

    result, baked = engine_tube
    source = nm.source_surface(result.lumen, result.lumen_geometry)
    points = polydata_points(source)
    normals = numpy_support.vtk_to_numpy(source.GetPointData().GetNormals()).astype(float)
    truth = bumpy_tube.truth
    rho, theta, s = relief._tube_coordinates(points, truth)
    wall = (s > 5.0) & (s < truth["length_mm"] - 5.0)
    radius = relief._relief(theta, s, truth["wall_radius_mm"], relief._bumps_of(truth), None)[0]
    offset = np.abs(rho - radius)[wall]
    angle = angles_deg(normals, relief.relief_normals(points, truth))[wall]
    print(f"\nsource surface: {np.median(offset):.3f} mm from the wall (median; p99 {np.percentile(offset, 99):.3f}), "
          f"normals {np.median(angle):.2f} deg (median)")  # fmt: skip
    assert np.median(offset) < 0.1 and np.percentile(offset, 99) < 0.25  # (the voxels are 0.5 mm)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    # the same normal field as the bake's: where the mesh runs through the source, map and source agree
    from scipy.spatial import cKDTree

    arrays, triangle, barycentric = inside_triangles(result.surface, 20000)
    where = nm.mesh_frames(arrays, triangle, barycentric)[0]
    sampled = nm.sample_normal_map(result.surface, baked.normals, triangle, barycentric)
    distance, nearest = cKDTree(points).query(where)
    close = distance < 0.1
    assert close.sum() > 1000 and np.median(angles_deg(sampled, normals[nearest])[close]) < 1.0


def test_atlas_layout_and_the_png_round_trip(engine_tube, tmp_path):
    result, baked = engine_tube
    length = result.surface.GetFieldData().GetArray("CentrelineLengthMM").GetTuple1(0)
    radius = result.surface.GetFieldData().GetArray("MeanRadiusMM").GetTuple1(0)
    assert baked.width == int(np.ceil(2 * np.pi * radius / 0.25)) and baked.height == int(np.ceil(length / 0.25))
    assert baked.covered.mean() > 0.95  # (the flat end caps map to a few rows)
    assert np.allclose(np.linalg.norm(baked.normals, axis=2), 1.0, atol=1e-4)
    assert (baked.normals[..., 2] > 0).all()  # on the mesh's side: no texel points through the wall
    path = nm.write_normal_map(baked, tmp_path / "normal_map.png")
    image = vtk.vtkPNGReader()
    image.SetFileName(str(path))
    image.Update()
    assert image.GetOutput().GetScalarType() == vtk.VTK_UNSIGNED_SHORT  # 16 bit
    assert image.GetOutput().GetNumberOfScalarComponents() == 3
    assert np.abs(nm.read_normal_map(path) - baked.normals).max() <= 1.0 / 65535 + 1e-6
    # row 0 is the rectum (V = 0): a texel's U, V centre maps back onto that texel
    texel, triangle, barycentric = nm.rasterise_atlas(
        *(baking._mesh_arrays(result.surface)[key] for key in ("triangles", "uv")), baked.width, baked.height
    )
    sampled = nm.sample_normal_map(result.surface, baked.normals, triangle[:2000], barycentric[:2000])
    _, t, b, n = nm.mesh_frames(baking._mesh_arrays(result.surface), triangle[:2000], barycentric[:2000])
    stored = baked.normals.reshape(-1, 3)[texel[:2000]]
    world = stored[:, :1] * t + stored[:, 1:2] * b + stored[:, 2:] * n
    assert np.median(angles_deg(sampled, world)) < 0.5


def test_an_atlas_over_max_size_is_refused_with_the_texel_size_that_fits(engine_tube):
    result, _ = engine_tube
    with pytest.raises(nm.InputError, match=r"--max-size 64; use --texel-mm (\d+\.\d+)") as refused:
        nm.bake_normal_map(result.surface, result.lumen, result.lumen_geometry, texel_mm=0.25, max_size=64)
    fits = float(refused.value.args[0].split("--texel-mm ")[1].split()[0])
    assert max(nm.atlas_size(result.surface, fits, 64)) <= 64


def test_the_default_texel_is_coarsened_to_fit_max_size():
    """No texel asked for: the default, or the finest texel at which the atlas fits (glTF engines on
    mobile and web GPUs take 4096 texels a side)."""
    import vtk

    from ColonTextureLib.arrays import add_point_array

    mesh = vtk.vtkPolyData()
    add_point_array(mesh, "CentrelineLengthMM", [1262.0], dtype=float, field=True)  # as long as a real colon
    add_point_array(mesh, "MeanRadiusMM", [12.9], dtype=float, field=True)
    assert nm.DEFAULT_MAX_SIZE == 4096
    texel = nm.fitted_texel_mm(mesh)
    width, height = nm.atlas_size(mesh, None)
    assert texel > nm.DEFAULT_TEXEL_MM and 4000 < max(width, height) <= 4096
    assert width == np.ceil(2 * np.pi * 12.9 / texel)
    assert max(nm.atlas_size(mesh, texel - 1e-4, 8192)) > 4096  # the finest that fits
    short = vtk.vtkPolyData()
    add_point_array(short, "CentrelineLengthMM", [100.0], dtype=float, field=True)
    add_point_array(short, "MeanRadiusMM", [10.0], dtype=float, field=True)
    assert nm.fitted_texel_mm(short) == nm.DEFAULT_TEXEL_MM


# --- the command line: run --bake-normal-map, bake DIR, render and export --normal-map ---------------------


@pytest.fixture(scope="module")
def baked_run(tmp_path_factory, bumpy_tube):
    folder = tmp_path_factory.mktemp("bumpy")
    mask = bumpy_tube.geometry.to_sitk(bumpy_tube.mask)
    import SimpleITK as sitk

    sitk.WriteImage(mask, str(folder / "mask.nrrd"), True)
    truth = bumpy_tube.truth
    out = folder / "run"
    subprocess.run(
        [str(EXECUTABLE), "run", str(folder / "mask.nrrd"), "--mask", "--out", str(out), "--quiet",
         "--decimation", "0.95", "--rectum", *map(str, truth["rectum_lps"]), "--caecum", *map(str, truth["caecum_lps"]),
         "--bake-normal-map"],
        check=True,
    )  # fmt: skip
    return out


def test_run_bakes_the_map_into_the_file_contract(baked_run):
    report = json.loads((baked_run / "report.json").read_text())
    record = report["normal_map"]
    assert (baked_run / "normal_map.png").is_file() and "normal_map.png" in report["outputs"]
    assert report["outputs"]["normal_map.png"]["by"] == "run" and record["by"] == "run"
    for key in ("width", "height", "texel_mm", "hit_fraction", "source_surface", "ray_mm", "no_hit_texels"):
        assert key in record
    assert record["texel_mm"] == 0.25 and record["hit_fraction"] >= 0.999
    image = nm.read_normal_map(baked_run / "normal_map.png")
    assert image.shape == (record["height"], record["width"], 3)


def test_bake_command_matches_the_run_and_records_itself(baked_run, tmp_path):
    import shutil

    copy = tmp_path / "again"
    shutil.copytree(baked_run, copy)
    before = nm.read_normal_map(copy / "normal_map.png")
    done = subprocess.run([str(EXECUTABLE), "bake", str(copy)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "texels" in done.stderr and "% hit" in done.stderr
    report = json.loads((copy / "report.json").read_text())
    assert report["normal_map"]["by"] == "bake" and report["outputs"]["normal_map.png"]["by"] == "bake"
    after = nm.read_normal_map(copy / "normal_map.png")
    # the lumen read back from the input mask is the run's (no handle cut on a tube): the same map
    assert after.shape == before.shape and np.abs(after - before).max() < 1e-3


def test_bake_refusals_write_nothing(baked_run, tmp_path):
    import shutil

    copy = tmp_path / "refused"
    shutil.copytree(baked_run, copy)
    report = (copy / "report.json").read_bytes()
    png = (copy / "normal_map.png").read_bytes()
    for arguments, wording in (
        (["--max-size", "64", "--texel-mm", "0.25"], "--texel-mm"),
        (["--texel-mm", "0"], "--texel-mm"),
        (["--ray-mm", "-1"], "--ray-mm"),
    ):
        done = subprocess.run([str(EXECUTABLE), "bake", str(copy), *arguments], capture_output=True, text=True)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:") and wording in lines[0]
    assert (copy / "report.json").read_bytes() == report and (copy / "normal_map.png").read_bytes() == png
    done = subprocess.run([str(EXECUTABLE), "bake", str(tmp_path / "nothing")], capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.startswith("error:")
    # a normal_map.png the report does not name is the user's: left alone
    report_json = json.loads(report)
    del report_json["outputs"]["normal_map.png"]
    (copy / "report.json").write_text(json.dumps(report_json))
    (copy / "normal_map.png").write_bytes(b"mine")
    done = subprocess.run([str(EXECUTABLE), "bake", str(copy)], capture_output=True, text=True)
    assert done.returncode == 2 and "not written by colontexture" in done.stderr
    assert (copy / "normal_map.png").read_bytes() == b"mine"


def test_render_and_export_need_a_baked_map(tmp_path, tube_result):
    from ColonTextureLib.io import write_json, write_polydata

    folder = tmp_path / "plain"
    folder.mkdir()
    write_polydata(tube_result.surface, folder / "colon.vtp")
    write_polydata(tube_result.centreline_polydata, folder / "centreline.vtp")
    write_json(tube_result.report, folder / "report.json")
    for command in (["render", str(folder), "--png", str(tmp_path / "x.png"), "--normal-map"],
                    ["export", str(folder), "--glb", str(tmp_path / "x.glb"), "--normal-map"],
                    ["export", str(folder), "--obj", str(tmp_path / "x.obj"), "--normal-map"]):  # fmt: skip
        done = subprocess.run([str(EXECUTABLE), *command], capture_output=True, text=True)
        assert done.returncode == 2 and done.stderr.startswith("error:"), done.stderr
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "x.glb").exists()


def test_render_command_uses_the_map(baked_run, tmp_path):
    from ColonTextureLib.outputs.textures import read_png

    images = []
    for flags in ([], ["--normal-map"]):
        out = tmp_path / f"r{len(flags)}.png"
        subprocess.run(
            [str(EXECUTABLE), "render", str(baked_run), "--png", str(out), "--size", "320", "240", *flags], check=True
        )
        images.append(read_png(out).astype(float))
    assert np.abs(images[0] - images[1]).mean() > 0.3  # the relief shades differently


# --- glTF: normalTexture on its own UV set, TANGENT following it, validator --------------------------------


def gltf_normals_at_vertices(path: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """Decode the normal map in glTF's own frame at every vertex: n = r T + g (N x T) w + b N (glTF axes)."""
    from ColonTextureLib.outputs.textures import read_png

    document, blob = read_glb(path)
    primitive = document["meshes"][0]["primitives"][0]
    attributes = primitive["attributes"]
    material = document["materials"][primitive["material"]]
    info = material["normalTexture"]
    texture = document["textures"][info["index"]]
    image_view = document["bufferViews"][document["images"][texture["source"]]["bufferView"]]
    png = path.with_suffix(".normal.png")
    png.write_bytes(blob[image_view.get("byteOffset", 0) : image_view.get("byteOffset", 0) + image_view["byteLength"]])
    image = read_png(png).astype(float) / 255.0 * 2.0 - 1.0  # glTF: row 0 at t = 0
    st = accessor(document, blob, attributes[f"TEXCOORD_{info['texCoord']}"]).astype(float)
    normal = accessor(document, blob, attributes["NORMAL"]).astype(float)
    tangent = accessor(document, blob, attributes["TANGENT"]).astype(float)
    height, width = image.shape[:2]
    x, y = st[:, 0] * width - 0.5, st[:, 1] * height - 0.5  # bilinear, REPEAT along s, CLAMP along t
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]

    def at(row, column):
        return image[np.clip(row, 0, height - 1), np.mod(column, width)]

    c = at(y0, x0) * (1 - fx) * (1 - fy) + at(y0, x0 + 1) * fx * (1 - fy)
    c += at(y0 + 1, x0) * (1 - fx) * fy + at(y0 + 1, x0 + 1) * fx * fy
    t = tangent[:, :3] - np.sum(tangent[:, :3] * normal, axis=1, keepdims=True) * normal
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    bitangent = np.cross(normal, t) * tangent[:, 3:]
    decoded = c[:, :1] * t + c[:, 1:2] * bitangent + c[:, 2:] * normal
    decoded /= np.linalg.norm(decoded, axis=1, keepdims=True)
    positions = accessor(document, blob, attributes["POSITION"]).astype(float)
    return decoded, positions, document


def test_glb_normal_texture_decodes_to_the_map_in_gltfs_frame(baked_run, tmp_path):
    from ColonTextureLib.io import read_polydata
    from ColonTextureLib.outputs.export import LPS_TO_GLTF

    out = tmp_path / "colon.glb"
    subprocess.run([str(EXECUTABLE), "export", str(baked_run), "--glb", str(out), "--normal-map"], check=True)
    decoded, positions, document = gltf_normals_at_vertices(out)
    primitive = document["meshes"][0]["primitives"][0]
    assert set(primitive["attributes"]) >= {"TANGENT", "TEXCOORD_0", "TEXCOORD_1", "TEXCOORD_2"}
    assert document["samplers"][document["textures"][2]["sampler"]]["wrapS"] == 10497  # REPEAT
    # the vertex split: each triangle spans in s what it spans in the bake's unwrapped U (none jumps by a turn)
    _, blob = read_glb(out)
    st = accessor(document, blob, primitive["attributes"]["TEXCOORD_2"])
    corners = accessor(document, blob, primitive["indices"]).reshape(-1, 3)
    surface = read_polydata(baked_run / "colon.vtp")
    arrays = baking._mesh_arrays(surface)
    unwrapped, _ = baking._unwrapped_corners(arrays["triangles"], arrays["uv"], False)
    assert len(st) > len(arrays["points"])  # vertices were split
    assert np.allclose(np.ptp(st[corners, 0], axis=1), 0.5 * np.ptp(unwrapped, axis=1), atol=1e-5)
    # against the map sampled in colon.vtp's frame at the same vertices
    lps = positions @ np.linalg.inv(LPS_TO_GLTF).T
    from scipy.spatial import cKDTree

    vertex = cKDTree(arrays["points"]).query(lps)[1]
    triangle_of = np.zeros(len(arrays["points"]), int)
    corner_of = np.zeros(len(arrays["points"]), int)
    for k in range(3):
        triangle_of[arrays["triangles"][:, k]] = np.arange(len(arrays["triangles"]))
        corner_of[arrays["triangles"][:, k]] = k
    barycentric = np.eye(3)[corner_of[vertex]]
    ours = nm.sample_normal_map(
        surface, nm.read_normal_map(baked_run / "normal_map.png"), triangle_of[vertex], barycentric
    )
    rotation = LPS_TO_GLTF / 1e-3
    error = angles_deg(decoded, ours @ rotation.T)
    print(
        f"\nglTF-frame decode vs colon.vtp frame: median {np.median(error):.2f} deg, p99 {np.percentile(error, 99):.2f}"
    )
    assert np.median(error) < 1.0 and np.percentile(error, 99) < 4.0


def test_glb_with_a_normal_map_passes_the_khronos_validator_with_its_tangents_used(baked_run, tmp_path):
    out = tmp_path / "colon.glb"
    subprocess.run([str(EXECUTABLE), "export", str(baked_run), "--glb", str(out), "--normal-map"], check=True)
    report = khronos_validate(out)
    codes = {m["code"] for m in report["issues"]["messages"]}
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report["issues"]["messages"][:5]
    assert "UNUSED_MESH_TANGENT" not in codes


# --- rendering: closer to the full-resolution surface, no seam ------------------------------------------------


@pytest.fixture(scope="module")
def bumpy_torus():
    phantom = relief.bumpy_torus_phantom(spacing=(0.5, 0.5, 0.5))
    result = pipeline.texture_mask(
        phantom.mask, phantom.geometry, closed=True, parameters=pipeline.Parameters(decimation=0.95)
    )
    return phantom, result, nm.bake_normal_map(result.surface, result.lumen, result.lumen_geometry)


def analytic_surface(phantom, around: int = 1536, across: int = 384) -> vtk.vtkPolyData:
    """The bumpy torus's analytic wall as a fine mesh (about 0.12 mm edges) with its analytic normals."""
    from vtk.util import numpy_support

    truth = phantom.truth
    ring, r0 = truth["ring_radius_mm"], truth["wall_radius_mm"]
    phi, theta = np.meshgrid(
        np.linspace(0, 2 * np.pi, around, endpoint=False),
        np.linspace(0, 2 * np.pi, across, endpoint=False),
        indexing="ij",
    )
    phi, theta = phi.ravel(), theta.ravel()
    radius = relief._relief(theta, ring * phi, r0, relief._bumps_of(truth), 2 * np.pi * ring)[0]
    planar = ring + radius * np.cos(theta)
    points = np.stack([planar * np.cos(phi), planar * np.sin(phi), radius * np.sin(theta)], axis=1)
    i, j = np.meshgrid(np.arange(around), np.arange(across), indexing="ij")
    a, b = i * across + j, ((i + 1) % around) * across + j
    c, d = ((i + 1) % around) * across + (j + 1) % across, i * across + (j + 1) % across
    triangles = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    normals = relief.relief_normals(points, truth)
    p0, p1, p2 = (points[triangles[:, k]] for k in range(3))
    if np.mean(np.sum(np.cross(p1 - p0, p2 - p0) * normals[triangles[:, 0]], axis=1)) < 0:
        triangles = triangles[:, ::-1]  # front faces toward the lumen, as colon.vtp's
    mesh = vtk.vtkPolyData()
    mesh.SetPoints(vtk.vtkPoints())
    mesh.GetPoints().SetData(numpy_support.numpy_to_vtk(points, deep=True))
    cells = vtk.vtkCellArray()
    offsets = numpy_support.numpy_to_vtkIdTypeArray(np.arange(0, 3 * len(triangles) + 1, 3, dtype=np.int64), deep=True)
    connectivity = numpy_support.numpy_to_vtkIdTypeArray(triangles.astype(np.int64).ravel(), deep=True)
    cells.SetData(offsets, connectivity)
    mesh.SetPolys(cells)
    array = numpy_support.numpy_to_vtk(normals, deep=True)
    array.SetName("Normals")
    mesh.GetPointData().SetNormals(array)
    return mesh


def analytic_actor(phantom) -> vtk.vtkActor:
    """The analytic surface, white, lit as :func:`render.make_actor` lights the colon."""
    return plain_actor(analytic_surface(phantom))


def plain_actor(mesh: vtk.vtkPolyData) -> vtk.vtkActor:
    """A mesh with its own normals, white, lit as :func:`render.make_actor` lights the colon."""
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputData(mesh)
    mapper.ScalarVisibilityOff()
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    prop = actor.GetProperty()
    prop.SetColor(1.0, 1.0, 1.0)
    prop.SetAmbient(0.15)
    prop.SetDiffuse(0.85)
    prop.SetSpecular(0.15)
    prop.SetSpecularPower(20.0)
    return actor


def endoscopic_luminance(actor, result, v: float) -> np.ndarray:
    image = render.render_actors(
        [actor],
        size=(480, 360),
        background=(0, 0, 0),
        camera=lambda r: render.camera_for_view(
            r, result.surface, view="endoscopic", v=v, centreline=result.centreline_polydata
        ),
    )
    return image.astype(float) @ np.array([0.2126, 0.7152, 0.0722])


def render_differences(phantom, result, baked, views=(0.2, 0.55, 0.8)) -> dict[str, dict[str, float]]:
    """Mean |luminance difference| of the decimated mesh's endoscopic renders, with and without the map,
    from the full-resolution surface the bake reads and from the analytic surface (same camera, light)."""
    white = np.full((64, 64, 3), 255, np.uint8)
    references = {
        "full resolution": plain_actor(nm.source_surface(result.lumen, result.lumen_geometry)),
        "analytic": analytic_actor(phantom),
    }
    totals = {name: {"without": [], "with the map": []} for name in references}
    for v in views:
        mapped = {
            name: endoscopic_luminance(render.make_actor(result.surface, texture=white, normal_map=normals), result, v)
            for name, normals in (("without", None), ("with the map", baked.normals))
        }
        for name, actor in references.items():
            reference = endoscopic_luminance(actor, result, v)
            for key, image in mapped.items():
                totals[name][key].append(np.abs(image - reference).mean())
    return {name: {key: float(np.mean(values)) for key, values in parts.items()} for name, parts in totals.items()}


def test_the_map_brings_the_render_close_to_the_full_resolution_surface(bumpy_torus):
    phantom, result, baked = bumpy_torus
    differences = render_differences(phantom, result, baked)
    for name, parts in differences.items():
        plain, mapped = parts["without"], parts["with the map"]
        print(f"\nmean |luminance - {name} surface|: without the map {plain:.2f}, with it {mapped:.2f} "
              f"({100 * (1 - mapped / plain):.0f} % less)")  # fmt: skip
    full = differences["full resolution"]
    assert full["with the map"] <= 0.4 * full["without"]  # the bound: at least 60 % less
    # against the analytic wall the source's own error stays (README, known limitations): the direction
    assert differences["analytic"]["with the map"] < 0.9 * differences["analytic"]["without"]


def test_the_normal_mapped_render_shows_no_seam(bumpy_torus):
    from ColonTextureLib.evaluation import seam

    _, result, baked = bumpy_torus
    moved = seam.shift_u(result.surface, 0.5)
    moved_map = nm.bake_normal_map(moved, result.lumen, result.lumen_geometry)  # the same relief, the seam elsewhere
    white = np.full((64, 64, 3), 255, np.uint8)
    ratios = []
    for v0 in (0.3, 0.7):
        camera = seam.seam_view(result.surface, 0.0, v0, field_mm=20.0)  # (a small torus: a close view)
        meter = seam.BandMeter(*seam.render_u_pass(result.surface, size=(900, 700), camera=camera))
        band = meter.in_band(0.0)
        change = []
        for surface, normals in ((result.surface, baked.normals), (moved, moved_map.normals)):
            actor = render.make_actor(surface, method="single", texture=white, normal_map=normals)
            image = render.render_actors([actor], size=(900, 700), background=(0, 0, 0), camera=camera)
            change.append(meter.change(image)[band].mean())
        ratios.append(change[0] / change[1])
    contrast = float(np.mean([max(r, 1 / r) for r in ratios]))
    print(f"\nseam contrast of the normal-mapped render: {contrast:.2f} (paired ratios {np.round(ratios, 3).tolist()})")
    assert contrast <= 1.2  # the bound test_seam.py holds the single method to


# --- the shared real colon ---------------------------------------------------------------------------------------


@pytest.mark.real_data
def test_real_colon_bake_hits_the_full_resolution_surface(real_colon_result, tmp_path):
    from ColonTextureLib.outputs.export import write_glb

    baked = nm.bake_normal_map(real_colon_result.surface, real_colon_result.lumen, real_colon_result.lumen_geometry)
    record = baked.record
    out = write_glb(real_colon_result.surface, tmp_path / "colon.glb", normal_map=baked.normals)
    report = khronos_validate(out)
    print(
        f"\nreal colon normal map: {record['width']} x {record['height']} = {record['width'] * record['height']} "
        f"texels at {record['texel_mm']} mm, {record['covered_texels']} covered, "
        f"hit {100 * record['hit_fraction']:.3f} %; "
        f"glTF validator {report['issues']['numErrors']} errors, {report['issues']['numWarnings']} warnings, "
        f"{report['issues']['numInfos']} infos"
    )
    assert record["hit_fraction"] >= 0.99
    assert np.all(baked.normals[..., 2] > 0.0)  # no texel more than 90 degrees from the mesh normal
    assert report["issues"]["numErrors"] == 0
    assert "UNUSED_MESH_TANGENT" not in {m["code"] for m in report["issues"]["messages"]}


# --- VTK's own normal mapping on the export --vtp surface -------------------------------------------------


def vtk_shading_normals(vtp: Path, normal_png: Path, surface, centreline, turn: int, size=(640, 480)):
    """Render ``export --vtp``'s surface through VTK's normal mapping (``vtkProperty::SetNormalTexture``,
    its shader's bitangent ``N x T``) from inside, facing the wall (``turn`` quarter turns round the
    colon from the up-vector), and read the shading normal it makes per pixel (LPS; row 0 at the top),
    the depth buffer and the camera."""
    from vtk.util import numpy_support

    from ColonTextureLib.io import read_polydata

    mesh = read_polydata(vtp)
    mesh.GetPointData().SetActiveTCoords("NormalMapTCoords")
    reader = vtk.vtkPNGReader()
    reader.SetFileName(str(normal_png))
    texture = vtk.vtkTexture()
    texture.SetInputConnection(reader.GetOutputPort())
    texture.InterpolateOn()
    texture.RepeatOn()
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputData(mesh)
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    actor.GetProperty().SetInterpolationToPBR()
    actor.GetProperty().SetNormalTexture(texture)
    # the shading normal VTK computed, as the colour (after its lighting code, which it feeds)
    output = "//VTK::Light::Impl\n  gl_FragData[0] = vec4(normalVCVSOutput * 0.5 + 0.5, 1.0);\n"
    actor.GetShaderProperty().AddFragmentShaderReplacement("//VTK::Light::Impl", False, output, False)
    renderer = vtk.vtkRenderer()
    renderer.AddActor(actor)
    window = render._render_window(size)
    window.AddRenderer(renderer)
    render.camera_for_view(renderer, surface, view="endoscopic", v=0.5, centreline=centreline)
    camera = renderer.GetActiveCamera()  # turned from down the colon to face its wall
    position, heading = np.array(camera.GetPosition()), np.array(camera.GetDirectionOfProjection())
    up = np.array(camera.GetViewUp())
    facing = [up, np.cross(heading, up), -up, -np.cross(heading, up)][turn]
    camera.SetFocalPoint(*(position + 10.0 * facing))
    camera.SetViewUp(*heading)
    camera.SetViewAngle(90.0)
    window.Render()
    image = render._grab(window).astype(float)[..., :3] / 255.0 * 2.0 - 1.0
    depth = vtk.vtkFloatArray()
    window.GetZbufferData(0, 0, size[0] - 1, size[1] - 1, depth)
    zbuffer = numpy_support.vtk_to_numpy(depth).reshape(size[1], size[0])[::-1]
    camera = renderer.GetActiveCamera()
    view = np.array([[camera.GetViewTransformMatrix().GetElement(i, j) for j in range(3)] for i in range(3)])
    normals = image @ view  # view coordinates to LPS (the rotation's inverse is its transpose)
    normals /= np.maximum(np.linalg.norm(normals, axis=2, keepdims=True), 1e-9)
    return normals, zbuffer, renderer, window


def vtk_errors_at(rendered, lps: np.ndarray, wanted: np.ndarray) -> list[float]:
    """Angles (degrees) between VTK's shading normal and ``wanted`` at the wall points ``lps`` in sight:
    near enough and face on enough for a pixel to be a point (bilinear between pixel centres)."""
    normals, zbuffer, renderer, window = rendered
    height, width = zbuffer.shape
    coordinate = vtk.vtkCoordinate()
    coordinate.SetCoordinateSystemToWorld()
    eye = np.array(renderer.GetActiveCamera().GetPosition())
    near, far = renderer.GetActiveCamera().GetClippingRange()

    def distance(z):  # window depth to distance along the view (mm)
        return near * far / (far - z * (far - near))

    errors = []
    for point, want in zip(lps, wanted):
        sight = (point - eye) / np.linalg.norm(point - eye)
        if np.linalg.norm(point - eye) > 60.0 or -np.dot(sight, want) < 0.5:
            continue  # far (a pixel spans many texels) or grazing (a pixel spans the wall across)
        coordinate.SetValue(*point)
        x, y = coordinate.GetComputedDoubleDisplayValue(renderer)
        column, row = int(np.floor(x)), height - 1 - int(np.floor(y))
        if not (2 <= column < width - 2 and 2 <= row < height - 2):
            continue
        renderer.SetWorldPoint(*point, 1.0)
        renderer.WorldToDisplay()
        if abs(distance(zbuffer[row, column]) - distance(renderer.GetDisplayPoint()[2])) > 0.5:
            continue  # hidden behind another wall (mm)
        fx, fy = x - 0.5 - np.floor(x - 0.5), y - 0.5 - np.floor(y - 0.5)
        left, bottom = int(np.floor(x - 0.5)), height - 1 - int(np.floor(y - 0.5))
        shaded = (normals[bottom, left] * (1 - fx) + normals[bottom, left + 1] * fx) * (1 - fy)
        shaded += (normals[bottom - 1, left] * (1 - fx) + normals[bottom - 1, left + 1] * fx) * fy
        errors.append(float(angles_deg(shaded[None], want[None])[0]))
    window.Finalize()
    return errors


def test_vtks_own_normal_mapping_on_the_vtp_export_matches_the_glb(baked_run, tmp_path):
    """At the same wall points, VTK's normal mapping of ``export --vtp --normal-map`` shades with the
    normals the glb's normalTexture decodes to in glTF's convention (within 2 degrees): the wall points
    the glb's vertices seen from inside, near enough and face on enough for a pixel to be a point."""
    from ColonTextureLib.io import read_polydata
    from ColonTextureLib.outputs.export import LPS_TO_GLTF

    vtp, glb = tmp_path / "colon.vtp", tmp_path / "colon.glb"
    for flag, out in (("--vtp", vtp), ("--glb", glb)):
        subprocess.run([str(EXECUTABLE), "export", str(baked_run), flag, str(out), "--normal-map"], check=True)
    assert (tmp_path / "colon_normal_map.png").is_file() and (tmp_path / "colon_mucosa.png").is_file()
    surface, centreline = read_polydata(baked_run / "colon.vtp"), read_polydata(baked_run / "centreline.vtp")
    decoded, positions, _ = gltf_normals_at_vertices(glb)
    rotation = LPS_TO_GLTF / 1e-3
    lps, decoded_lps = positions @ np.linalg.inv(LPS_TO_GLTF).T, decoded @ rotation
    errors = []
    for turn in range(4):
        errors += vtk_errors_at(vtk_shading_normals(vtp, tmp_path / "colon_normal_map.png", surface, centreline, turn),
                                lps, decoded_lps)  # fmt: skip
    errors = np.array(errors)
    print(f"\nVTK normal mapping vs the glb's decode at {len(errors)} wall points: median {np.median(errors):.2f} deg, "
          f"p95 {np.percentile(errors, 95):.2f} deg")  # fmt: skip
    assert len(errors) > 100
    assert np.median(errors) < 1.0 and np.percentile(errors, 95) < 2.0
