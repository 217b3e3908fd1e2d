"""Simulator use: markers painted into the unique (U, V) atlas and listed in the glTF.

Truth: the analytic tube (its centreline, heading and radius at every arc length), the inverse map
(tested against that truth in test_unfold.py), the mesh the glTF holds, and the Khronos validator.
"""

from __future__ import annotations

import dataclasses
import io as bytes_io
import json
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial import cKDTree
from test_export import accessor, khronos_validate, read_glb

from ColonTextureLib import unfold
from ColonTextureLib.errors import InputError
from ColonTextureLib.markers import MARKER_RADIUS_MM, Marker
from ColonTextureLib.outputs import export

EXECUTABLE = Path(sys.executable).parent / "colontexture"
RADIUS = MARKER_RADIUS_MM
WIDE, NARROW = 0.35, 0.65  # V on the tube's wide (radius 25 mm) and narrow (10 mm) segments


def colontexture(*args) -> subprocess.CompletedProcess:
    return subprocess.run([str(EXECUTABLE), *map(str, args)], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def tube(tube_result, tmp_path_factory) -> SimpleNamespace:
    """The tube's wall chart and a run folder of it."""
    from ColonTextureLib.runner import write_run

    folder = tmp_path_factory.mktemp("tube") / "run"
    folder.mkdir()
    write_run(tube_result, folder)
    return SimpleNamespace(chart=unfold.wall_chart(tube_result.surface), folder=folder)


@pytest.fixture(scope="module")
def size(tube_result):
    return export.marker_atlas_size(tube_result.surface)


def paint(chart, size, *markers: Marker, radius_mm: float = RADIUS) -> export.MarkerAtlas:
    return export.paint_markers(chart, list(markers), width=size[0], height=size[1], radius_mm=radius_mm)


def texel_uv(rows: np.ndarray, columns: np.ndarray, size) -> np.ndarray:
    width, height = size
    return np.column_stack([2.0 * (columns + 0.5) / width, (rows + 0.5) / height])


def centroid(coverage: np.ndarray, column0: float) -> tuple[float, float]:
    """Coverage-weighted centre (row, column), columns unwrapped to within half the width of ``column0``."""
    rows, columns = np.nonzero(coverage)
    weights = coverage[rows, columns]
    width = coverage.shape[1]
    columns = column0 + unfold.wrap(columns - column0, width)
    return float(np.average(rows, weights=weights)), float(np.average(columns, weights=weights))


def analytic_frame(truth: dict, point: np.ndarray):
    """At the analytic centreline sample nearest ``point``: the sample, its heading and the tube radius."""
    curve = np.asarray(truth["centreline_lps"])
    k = int(cKDTree(curve).query(point)[1])
    heading = curve[min(k + 1, len(curve) - 1)] - curve[max(k - 1, 0)]
    return curve, k, heading / np.linalg.norm(heading), float(np.asarray(truth["radius_mm"])[k])


def wall_extents(truth: dict, centre: np.ndarray, points: np.ndarray, weights: np.ndarray) -> tuple[float, float]:
    """Extent of painted wall points along and around the analytic tube at the marker: sqrt(4 x the weighted
    second moment) of their offsets from the marker along the analytic heading and along the circle's
    tangent (heading x radial) there; both are the radius for a disc round on the wall."""
    curve, k, heading, _ = analytic_frame(truth, centre)
    radial = centre - curve[k]
    radial -= np.dot(radial, heading) * heading
    tangent = np.cross(heading, radial / np.linalg.norm(radial))
    offsets = points - centre
    return tuple(
        float(np.sqrt(4.0 * np.average((offsets @ axis) ** 2, weights=weights))) for axis in (heading, tangent)
    )


def assert_disc_is_the_wall_ball(chart, atlas, size, row: float, column: float, box: int = 60):
    """The painted texels are those whose wall point lies within the radius of the marker's: every painted
    one within the radius plus the antialiased edge, every one well inside painted whole, none beyond
    (checked on a box of texels round (row, column), columns wrapped). Returns the painted texels and points."""
    width, height = size
    rows, columns = np.nonzero(atlas.coverage)
    points = unfold.uv_to_lps(chart, texel_uv(rows, columns, size)).points
    distance = np.linalg.norm(points - atlas.wall_points[0], axis=1)
    edge = 2.0 * np.sqrt(atlas.texel_mm * chart.length_mm / height)  # (two texels of wall, generously)
    print(f"painted texels: {rows.size}, farthest wall point {distance.max():.3f} mm from the marker's")
    assert distance.max() <= RADIUS + edge
    box_rows, box_columns = np.meshgrid(
        np.clip(np.arange(round(row) - box, round(row) + box + 1), 0, height - 1),
        np.mod(np.arange(round(column) - box, round(column) + box + 1), width),
        indexing="ij",
    )
    wall = unfold.uv_to_lps(chart, texel_uv(box_rows.ravel(), box_columns.ravel(), size)).points
    box_distance = np.linalg.norm(wall - atlas.wall_points[0], axis=1).reshape(box_rows.shape)
    painted = atlas.coverage[box_rows, box_columns]
    assert np.all(painted[box_distance <= RADIUS - edge] == 1.0)
    assert np.all(painted[box_distance >= RADIUS + edge] == 0.0)
    inside = np.zeros(atlas.coverage.shape, bool)
    inside[box_rows, box_columns] = True
    assert not np.any(atlas.coverage[~inside])  # none outside the box
    return rows, columns, points


# --- the library: where the disc is, and its shape on the wall --------------------------------------------------


@pytest.mark.parametrize("v", [WIDE, NARROW])
def test_a_marker_at_known_uv_paints_a_round_disc_there_and_nothing_elsewhere(tube, tube_phantom, size, v):
    u = 0.8
    atlas = paint(tube.chart, size, Marker("polyp", uv=(u, v)))
    width, height = size
    assert atlas.image.shape == (height, width, 4) and atlas.image.dtype == np.uint8
    assert np.array_equal(atlas.image[..., 3], np.rint(255 * atlas.coverage).astype(np.uint8))
    expected_row, expected_column = v * height - 0.5, u * width / 2 - 0.5
    row, column = centroid(atlas.coverage, expected_column)
    print(f"\nV {v}: centre off by {row - expected_row:+.2f} rows, {column - expected_column:+.2f} columns")
    assert abs(row - expected_row) <= 1.0 and abs(column - expected_column) <= 1.0
    rows, columns, points = assert_disc_is_the_wall_ball(tube.chart, atlas, size, expected_row, expected_column)
    # round on the analytic wall: the same extent along the tube and around it
    along, around = wall_extents(tube_phantom.truth, atlas.wall_points[0], points, atlas.coverage[rows, columns])
    print(f"V {v}: extent on the wall along {along:.3f} mm, around {around:.3f} mm (radius {RADIUS} mm)")
    assert abs(along - RADIUS) <= 0.1 * RADIUS and abs(around - RADIUS) <= 0.1 * RADIUS
    assert abs(along / around - 1.0) <= 0.06
    # in the atlas, the disc spans the columns the analytic circumference says: more where the tube is narrow
    _, _, _, tube_radius = analytic_frame(tube_phantom.truth, atlas.wall_points[0])
    column_mm = 2.0 * np.pi * tube_radius / width
    spread = np.sqrt(4.0 * np.average((columns + 0.0 - column) ** 2, weights=atlas.coverage[rows, columns]))
    print(f"V {v}: tube radius {tube_radius:.1f} mm, column extent {spread:.1f} texels = {spread * column_mm:.2f} mm")
    assert abs(spread * column_mm - RADIUS) <= 0.1 * RADIUS


def test_the_disc_is_wider_in_the_atlas_where_the_colon_is_narrow(tube, size):
    wide, narrow = (paint(tube.chart, size, Marker("m", uv=(0.8, v))).coverage for v in (WIDE, NARROW))
    columns = [np.ptp(np.nonzero(c)[1]) for c in (wide, narrow)]
    assert columns[1] > 1.8 * columns[0]  # the radii are 25 and 10 mm there


def test_a_marker_given_in_lps_lands_at_the_same_place(tube, size):
    uv = (1.3, 0.45)
    wall = unfold.uv_to_lps(tube.chart, [uv])
    normal = tube.chart.normals_at(wall.triangle_ids, wall.barycentric)[0]
    off_wall = wall.points[0] + 2.0 * normal  # 2 mm into the lumen
    by_uv = paint(tube.chart, size, Marker("polyp", uv=uv))
    by_lps = paint(tube.chart, size, Marker("polyp", lps=tuple(off_wall)))
    placed = by_lps.markers[0]
    assert placed.distance_mm == pytest.approx(2.0, abs=0.05) and placed.lps == tuple(off_wall)
    assert np.allclose(placed.uv, uv, atol=2e-3)
    assert np.linalg.norm(by_lps.wall_points[0] - by_uv.wall_points[0]) <= 0.05
    shift = np.linalg.norm(by_lps.wall_points[0] - by_uv.wall_points[0])
    difference = np.abs(by_lps.coverage - by_uv.coverage).max()
    print(f"\nLPS marker vs the (U, V) one: wall point {shift:.4f} mm apart, coverage differs by {difference:.3f}")
    assert difference <= 0.1  # (the closest point of a point off the wall is not quite the wall point it came from)
    column = uv[0] * size[0] / 2
    assert np.allclose(centroid(by_lps.coverage, column), centroid(by_uv.coverage, column), atol=0.1)


@pytest.mark.parametrize("u", [0.002, 1.998])
def test_a_disc_across_u_0_2_is_painted_on_both_edges(tube, size, u):
    width, height = size
    atlas = paint(tube.chart, size, Marker("seam", uv=(u, 0.5)))
    columns = np.nonzero(atlas.coverage)[1]
    assert {0, width - 1} <= set(columns.tolist())
    assert np.count_nonzero(columns < width // 4) > 20 and np.count_nonzero(columns > 3 * width // 4) > 20
    assert not np.any((columns > width // 4) & (columns < 3 * width // 4))
    expected = u * width / 2 - 0.5
    row, column = centroid(atlas.coverage, expected)
    assert abs(row - (0.5 * height - 0.5)) <= 1.0 and abs(unfold.wrap(column - expected, width)) <= 1.0
    assert_disc_is_the_wall_ball(tube.chart, atlas, size, row, expected)


def test_on_a_closed_loop_a_disc_across_v_0_1_wraps_the_rows(torus_result):
    chart = unfold.wall_chart(torus_result.surface)
    assert chart.closed
    size = export.marker_atlas_size(torus_result.surface, texel_mm=0.5)
    height = size[1]
    atlas = paint(chart, size, Marker("loop", uv=(0.5, 0.0005)))
    rows, columns = np.nonzero(atlas.coverage)
    assert {0, height - 1} <= set(rows.tolist()) and rows.size > 20
    assert not np.any((rows > height // 4) & (rows < 3 * height // 4))
    points = unfold.uv_to_lps(chart, texel_uv(rows, columns, size)).points
    assert np.linalg.norm(points - atlas.wall_points[0], axis=1).max() <= RADIUS + 1.0


def test_several_markers_and_refusals(tube, size):
    atlas = paint(tube.chart, size, Marker("a", uv=(0.5, 0.3)), Marker("b", uv=(1.5, 0.7)))
    alone = [paint(tube.chart, size, Marker(n, uv=uv)).coverage for n, uv in (("a", (0.5, 0.3)), ("b", (1.5, 0.7)))]
    assert np.array_equal(atlas.coverage, np.maximum(*alone))
    assert [m.name for m in atlas.markers] == ["a", "b"]
    # premultiplied colour: black outside, the colour where covered whole
    whole = atlas.coverage == 1.0
    assert np.all(atlas.image[whole][:, :3] == export.MARKER_ATLAS_COLOUR)
    assert np.all(atlas.image[atlas.coverage == 0] == 0)
    with pytest.raises(InputError, match="V must be between 0 and 1"):
        paint(tube.chart, size, Marker("a", uv=(0.5, 1.4)))
    with pytest.raises(InputError, match="radius"):
        paint(tube.chart, size, Marker("a", uv=(0.5, 0.5)), radius_mm=0.0)
    # a disc smaller than a texel still marks its texel
    tiny = paint(tube.chart, size, Marker("a", uv=(0.5, 0.5)), radius_mm=0.05)
    assert 1 <= np.count_nonzero(tiny.coverage) <= 4


# --- the glTF: the atlas on TEXCOORD_2, the list in extras, nodes, the validator --------------------------------


def marker_file(path: Path, chart) -> tuple[Path, dict]:
    """Two markers: one by (U, V), one by an LPS point 1.5 mm into the lumen from a known (U, V)."""
    known = (0.6, 0.55)
    wall = unfold.uv_to_lps(chart, [known])
    lps = wall.points[0] + 1.5 * chart.normals_at(wall.triangle_ids, wall.barycentric)[0]
    path.write_text(json.dumps({"markers": [
        {"name": "polyp 1", "uv": [1.25, 0.4]},
        {"name": "polyp 2", "lps": lps.tolist()},
    ]}), encoding="utf-8")  # fmt: skip
    return path, {"polyp 1": (1.25, 0.4), "polyp 2": known}


def sample_nearest(image: np.ndarray, st: np.ndarray) -> np.ndarray:
    """Nearest-texel sampling as a GPU does with REPEAT along s, CLAMP along t (t = 0 at the top row)."""
    height, width = image.shape[:2]
    column = np.mod(np.floor(st[:, 0] * width).astype(int), width)
    row = np.clip(np.floor(st[:, 1] * height).astype(int), 0, height - 1)
    return image[row, column]


def glb_mesh_locator(positions: np.ndarray, corners: np.ndarray):
    """Distance from a point to the glTF's triangles and the closest one (VTK's cell locator)."""
    import vtk
    from vtk.util import numpy_support

    mesh = vtk.vtkPolyData()
    points = vtk.vtkPoints()
    points.SetData(numpy_support.numpy_to_vtk(positions, deep=True))
    mesh.SetPoints(points)
    cells = vtk.vtkCellArray()
    cells.SetData(
        numpy_support.numpy_to_vtk(np.arange(0, 3 * len(corners) + 1, 3), deep=True, array_type=vtk.VTK_ID_TYPE),
        numpy_support.numpy_to_vtk(corners.reshape(-1).astype(np.int64), deep=True, array_type=vtk.VTK_ID_TYPE),
    )
    mesh.SetPolys(cells)
    locator = vtk.vtkCellLocator()
    locator.SetDataSet(mesh)
    locator.BuildLocator()

    def closest(point: np.ndarray) -> tuple[float, int]:
        found, cell, sub, squared = [0.0, 0.0, 0.0], vtk.reference(0), vtk.reference(0), vtk.reference(0.0)
        locator.FindClosestPoint(list(map(float, point)), found, cell, sub, squared)
        return float(np.sqrt(squared.get())), int(cell.get())

    return closest


def test_glb_extras_nodes_and_atlas_round_trip(tube, tmp_path):
    import pygltflib
    from PIL import Image

    markers, truth = marker_file(tmp_path / "markers.json", tube.chart)
    out = tmp_path / "colon.glb"
    result = colontexture("export", tube.folder, "--glb", out, "--markers", markers, "--markers-emissive")
    assert result.returncode == 0, result.stderr
    atlas_png = tmp_path / "colon_markers.png"
    assert atlas_png.is_file()
    gltf = pygltflib.GLTF2().load(str(out))
    records = gltf.scenes[0].extras["colontexture"]["markers"]
    notes = gltf.scenes[0].extras["colontexture"]["marker_atlas"]
    assert [r["name"] for r in records] == ["polyp 1", "polyp 2"]
    keys = {"name", "lps", "uv", "arc_length_mm", "distance_mm", "wall_lps", "position", "normal", "atlas_st", "node"}
    assert all(set(r) == keys for r in records)
    to_lps = np.linalg.inv(export.LPS_TO_GLTF)
    document, blob = read_glb(out)
    primitive = document["meshes"][0]["primitives"][0]
    positions = accessor(document, blob, primitive["attributes"]["POSITION"]).astype(float)
    corners = accessor(document, blob, primitive["indices"]).reshape(-1, 3)
    closest_on_mesh = glb_mesh_locator(positions, corners)
    for record in records:
        uv = truth[record["name"]]
        assert np.allclose(record["uv"], uv, atol=2e-3)
        assert record["arc_length_mm"] == pytest.approx(record["uv"][1] * tube.chart.length_mm, abs=1e-3)
        wall = unfold.uv_to_lps(tube.chart, [record["uv"]])
        position = np.asarray(record["position"])
        assert np.allclose(to_lps @ position, wall.points[0], atol=1e-3)  # (mm)
        assert np.allclose(record["wall_lps"], wall.points[0], atol=1e-3)
        # on the exported mesh, and its normal the mesh's there (glTF frame)
        distance, triangle = closest_on_mesh(position)
        assert distance <= 1e-6  # metres
        normal = (export.LPS_TO_GLTF / 1e-3) @ tube.chart.normals_at(wall.triangle_ids, wall.barycentric)[0]
        assert np.degrees(np.arccos(np.clip(np.dot(record["normal"], normal), -1, 1))) <= 0.1
        a, b, c = positions[corners[triangle]]
        face = np.cross(b - a, c - a)
        assert np.dot(record["normal"], face / np.linalg.norm(face)) > 0.95  # into the lumen: the front faces
        assert record["atlas_st"] == pytest.approx([record["uv"][0] / 2, record["uv"][1]], abs=1e-6)
        node = gltf.nodes[record["node"]]
        assert node.name == record["name"] and np.allclose(node.translation, position)
        from scipy.spatial.transform import Rotation

        axes = Rotation.from_quat(node.rotation).as_matrix()
        assert np.allclose(axes[:, 1], record["normal"], atol=1e-5)  # the node's +Y is the wall normal
        assert node.extras["colontexture_marker"]["name"] == record["name"]
    assert records[0]["distance_mm"] == 0.0 and records[1]["distance_mm"] == pytest.approx(1.5, abs=0.05)
    assert gltf.nodes[0].children == [r["node"] for r in records]
    # the atlas: embedded (= the PNG beside), on TEXCOORD_2, the emissive texture
    material = gltf.materials[0]
    index = material.extras["colontexture"]["markers"]["index"]
    assert notes["texture"] == index and material.emissiveTexture.index == index
    assert material.emissiveTexture.texCoord == 2 and material.emissiveFactor == [1.0, 1.0, 1.0]
    view = document["bufferViews"][document["images"][document["textures"][index]["source"]]["bufferView"]]
    embedded = blob[view.get("byteOffset", 0) : view.get("byteOffset", 0) + view["byteLength"]]
    assert embedded == atlas_png.read_bytes()
    image = np.asarray(Image.open(bytes_io.BytesIO(embedded)))
    assert image.shape == (notes["height"], notes["width"], 4)
    # sampling the atlas at the glTF's own vertices: painted near each marker's position, not far from it
    st = accessor(document, blob, primitive["attributes"]["TEXCOORD_2"])
    alpha = sample_nearest(image, st)[:, 3]
    nearest = np.min([np.linalg.norm(positions - r["position"], axis=1) for r in records], axis=0) * 1e3  # mm
    assert np.count_nonzero(nearest <= RADIUS - 1.0) > 5
    assert np.all(alpha[nearest <= RADIUS - 1.0] == 255)
    assert np.all(alpha[nearest >= RADIUS + 1.0] == 0)
    report = json.loads((tube.folder / "report.json").read_text())
    assert report["outputs"][str(out)]["by"] == "export" and str(atlas_png) in report["outputs"]


def _validated(path: Path) -> set[str]:
    report = khronos_validate(path)
    issues = report["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"][:5]
    return {m["code"] for m in issues["messages"]}


def test_glb_with_markers_passes_the_khronos_validator(tube, tmp_path):
    markers, _ = marker_file(tmp_path / "markers.json", tube.chart)
    for flags in ((), ("--markers-emissive",)):
        out = tmp_path / f"colon{len(flags)}.glb"
        result = colontexture("export", tube.folder, "--glb", out, "--markers", markers, *flags)
        assert result.returncode == 0, result.stderr
        _validated(out)


@pytest.fixture(scope="module")
def baked_folder(tube, tube_result, tmp_path_factory):
    """The tube's run with a normal map baked at 1 mm and recorded as 'bake' records it."""
    from ColonTextureLib.outputs import normal_map as nm
    from ColonTextureLib.report import Report

    folder = tmp_path_factory.mktemp("baked") / "run"
    shutil.copytree(tube.folder, folder)
    baked = nm.bake_normal_map(tube_result.surface, tube_result.lumen, tube_result.lumen_geometry, texel_mm=1.0)
    path = nm.write_normal_map(baked, folder / nm.NORMAL_MAP_NAME)
    report = dataclasses.replace(Report.read(folder), normal_map={**baked.record, "by": "bake"})
    report.with_outputs({nm.NORMAL_MAP_NAME: path}, by="bake", base=folder).write(folder)
    return folder, baked


def test_the_atlas_takes_the_baked_maps_size_and_shares_its_uv_set(baked_folder, tube, tmp_path):
    import pygltflib

    folder, baked = baked_folder
    markers, _ = marker_file(tmp_path / "markers.json", tube.chart)
    for flags in (("--normal-map",), ()):  # the run's map sets the size, exported or not
        out = tmp_path / f"colon{len(flags)}.glb"
        result = colontexture("export", folder, "--glb", out, "--markers", markers, *flags)
        assert result.returncode == 0, result.stderr
        notes = pygltflib.GLTF2().load(str(out)).scenes[0].extras["colontexture"]["marker_atlas"]
        assert (notes["width"], notes["height"]) == (baked.width, baked.height)
        codes = _validated(out)
        assert ("UNUSED_MESH_TANGENT" in codes) != bool(flags)  # with the map its tangents are used
    document, _ = read_glb(tmp_path / "colon1.glb")
    material = document["materials"][0]
    assert material["normalTexture"]["texCoord"] == 2 and material["extras"]["colontexture"]["markers"]["texCoord"] == 2
    assert material["normalTexture"]["index"] != material["extras"]["colontexture"]["markers"]["index"]


def test_exports_without_markers_are_unchanged(tube, tmp_path):
    out = tmp_path / "plain.glb"
    assert colontexture("export", tube.folder, "--glb", out).returncode == 0
    document, _ = read_glb(out)
    assert "emissiveTexture" not in document["materials"][0] and len(document["textures"]) == 3
    assert len(document["nodes"]) == 1 and "extras" not in document["scenes"][0]
    assert not (tmp_path / "plain_markers.png").exists()


def test_a_bad_markers_file_is_one_error_line_and_nothing_written(tube, tmp_path):
    out, atlas = tmp_path / "colon.glb", tmp_path / "colon_markers.png"
    out.write_bytes(b"a user's file")
    bad = tmp_path / "m.json"
    cases = [
        ("{not json", (), "is not JSON"),
        ('{"markers": [{"name": "a", "uv": [0.5, 1.5]}]}', (), "V must be between 0 and 1"),
        ('{"markers": [{"uv": [0.5, 0.5]}]}', (), "has no 'name'"),
        ('{"markers": []}', (), "holds no markers"),
        ('{"markers": [{"name": "a", "uv": [0.5, 0.5]}]}', ("--marker-radius-mm", "0"), "--marker-radius-mm"),
    ]
    for text, flags, fragment in cases:
        bad.write_text(text, encoding="utf-8")
        result = colontexture("export", tube.folder, "--glb", out, "--markers", bad, *flags)
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert result.returncode == 2 and len(lines) == 1, result.stderr
        assert lines[0].startswith("error:") and fragment in lines[0], lines[0]
        assert out.read_bytes() == b"a user's file" and not atlas.exists()
    for flags, fragment in (
        (("--obj", tmp_path / "c.obj", "--markers", bad), "go into the glTF"),
        (("--glb", out, "--markers-emissive"), "give --markers FILE"),
    ):
        result = colontexture("export", tube.folder, *flags)
        assert result.returncode == 2 and result.stderr.startswith("error:") and fragment in result.stderr
    assert not (tmp_path / "c.obj").exists() and not atlas.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["colon.glb", "m.json"]  # no partial files


@pytest.mark.real_data
def test_real_colon_markers_paint_on_the_wall_and_pass_the_validator(real_colon_result, real_colon, tmp_path):
    surface = real_colon_result.surface
    chart = unfold.wall_chart(surface)
    size = export.marker_atlas_size(surface)
    path = real_colon["points"]
    markers = [Marker(f"uv {k}", uv=uv) for k, uv in enumerate([(0.0, 0.5), (1.999, 0.2), (0.7, 0.8), (1.3, 0.05)])]
    markers += [Marker(f"path {k}", lps=tuple(path[k])) for k in (len(path) // 4, len(path) // 2)]
    atlas = export.paint_markers(chart, markers, width=size[0], height=size[1])
    rows, columns = np.nonzero(atlas.coverage)
    points = unfold.uv_to_lps(chart, texel_uv(rows, columns, size), nearest=True).points
    nearest = np.min([np.linalg.norm(points - c, axis=1) for c in atlas.wall_points], axis=0)
    print(f"\nreal colon: {size[0]} x {size[1]} atlas, {rows.size} texels painted, farthest {nearest.max():.3f} mm")
    assert nearest.max() <= RADIUS + 0.5
    for centre in atlas.wall_points:  # each disc is there
        assert np.count_nonzero(np.linalg.norm(points - centre, axis=1) <= RADIUS) > 50
    out = export.write_glb(surface, tmp_path / "colon.glb", markers=atlas, markers_emissive=True)
    _validated(out)
