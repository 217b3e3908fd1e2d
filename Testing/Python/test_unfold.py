"""The inverse map (U, V) <-> the wall, the unfolded image (virtual dissection), markers, and their commands.

Truth: the analytic torus and tube (surface, angles, arc length), texture coordinates read straight
from the mesh, a synthetic CT of the tube with bright markers in the wall at known (U, V), and the
synthetic CT colonography's analytic colon centreline.
"""

from __future__ import annotations

import csv
import io as text_io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
import vtk
from conftest import points_of, tcoords_of
from scipy import ndimage
from scipy.spatial import cKDTree

from ColonTextureLib import unfold
from ColonTextureLib.errors import InputError
from ColonTextureLib.markers import MARKERS_SCHEMA, Marker, markers_from_json, place_markers, read_markers
from ColonTextureLib.synthetic.phantoms import torus_angles

EXECUTABLE = Path(sys.executable).parent / "colontexture"
QUERIES = 10_000
rng = np.random.default_rng(13)


def colontexture(*args) -> subprocess.CompletedProcess:
    return subprocess.run([str(EXECUTABLE), *map(str, args)], capture_output=True, text=True, timeout=600)


def assert_refused(result: subprocess.CompletedProcess, fragment: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and fragment in lines[0], result.stderr
    assert result.stdout == ""


@pytest.fixture(scope="module")
def torus_chart(torus_result):
    return unfold.wall_chart(torus_result.surface)


@pytest.fixture(scope="module")
def tube_chart(tube_result):
    return unfold.wall_chart(tube_result.surface)


def random_uv(chart, count: int = QUERIES) -> np.ndarray:
    low, high = (0.0, 1.0) if chart.closed else chart.v_range
    return np.column_stack([rng.uniform(0.0, 2.0, count), rng.uniform(low, high, count)])


def assert_round_trip(chart, uv: np.ndarray, wall) -> None:
    """lps_to_uv(uv_to_lps(uv)) = uv, the points on the wall."""
    back, distance = unfold.lps_to_uv(chart, wall.points)
    du = np.abs(unfold.wrap(back[:, 0] - uv[:, 0], 2.0))
    dv = np.abs(unfold.wrap(back[:, 1] - uv[:, 1], 1.0) if chart.closed else back[:, 1] - uv[:, 1])
    print(f"round trip: max |dU| {du.max():.2e}, max |dV| {dv.max():.2e}, max distance {distance.max():.2e} mm")
    assert du.max() <= 1e-3 and dv.max() <= 1e-3
    assert distance.max() <= 1e-6


def errors_against_truth(chart, uv: np.ndarray, points: np.ndarray, truth) -> dict[str, np.ndarray]:
    """Off the analytic surface (mm), U error (deg) and V error of points with their (U, V), and the same for
    the mesh's vertices; U after the one constant offset between the frames, V after the map that relates
    the reference to V (fitted on the vertices)."""
    ours, theirs = truth(points), truth(chart.points)
    body = theirs[3]
    out = {"off": (ours[0], theirs[0])}
    offset = np.angle(np.mean(np.exp(1j * (np.pi * chart.uv[body, 0] - theirs[1][body]))))
    out["U"] = tuple(
        np.degrees(np.abs(np.angle(np.exp(1j * (np.pi * u - angle - offset))))) for u, angle in
        ((uv[:, 0], ours[1]), (chart.uv[:, 0], theirs[1]))
    )  # fmt: skip
    if chart.closed:  # V is the toroidal angle
        offset = np.angle(np.mean(np.exp(1j * (2 * np.pi * chart.uv[:, 1] - theirs[2]))))
        out["V"] = tuple(
            np.abs(np.angle(np.exp(1j * (2 * np.pi * v - angle - offset)))) / (2 * np.pi) for v, angle in
            ((uv[:, 1], ours[2]), (chart.uv[:, 1], theirs[2]))
        )  # fmt: skip
    else:  # V against the analytic arc length after the affine map fitted on the vertices
        fit = np.polyfit(theirs[2][body], chart.uv[body, 1], 1)
        out["V"] = (np.abs(np.polyval(fit, ours[2]) - uv[:, 1]), np.abs(np.polyval(fit, theirs[2]) - chart.uv[:, 1]))
    return out


def assert_near_truth(name: str, chart, wall, uv: np.ndarray, truth, bounds: dict[str, float]) -> None:
    """The points are as near the truth as the mesh they lie on: no farther than their triangle's corners
    (plus the chord of a triangle on the curved wall), and within the issue's bounds for 99 % of them
    where the mesh's vertices are.

    The mesh itself lies up to half a slice (0.5 mm) off the analytic torus where the 1.0 mm slices cut
    the voxelised mask (its flat top and bottom), and on the tube the paper's V is the Laplace
    correspondence, which in the widening segments is not the nearest centreline point's arc length.
    """
    corners = chart.triangles[wall.triangle_ids]
    body = truth(chart.points)[3][corners].all(axis=1)  # (the tube's caps have no analytic angles)
    errors = errors_against_truth(chart, uv[body], wall.points[body], truth)
    corners = corners[body]
    for measure, (point_error, vertex_error) in errors.items():
        worst_corner = vertex_error[corners].max(axis=1)
        vertex_error = vertex_error[np.unique(corners)]
        slack = {"off": 0.05, "U": 0.1, "V": 0.0005}[measure]
        print(
            f"{name} {measure}: points p99 {np.percentile(point_error, 99):.4f} / max {point_error.max():.4f}; "
            f"mesh vertices p99 {np.percentile(vertex_error, 99):.4f} / max {vertex_error.max():.4f}"
        )
        assert np.all(point_error <= worst_corner + slack)
        if measure in bounds:
            assert np.percentile(point_error, 99) <= bounds[measure]


def torus_truth(truth: dict):
    def measure(points):
        p = points - np.asarray(truth["centre_lps"])
        off = np.abs(np.hypot(np.hypot(p[:, 0], p[:, 1]) - truth["ring_radius_mm"], p[:, 2]) - truth["tube_radius_mm"])
        toroidal, poloidal = torus_angles(points, truth)
        return off, poloidal, toroidal, np.ones(len(points), dtype=bool)

    return measure


def test_torus_uv_to_lps_gives_the_analytic_surface_and_angles(torus_chart, torus_phantom):
    uv = random_uv(torus_chart)
    wall = unfold.uv_to_lps(torus_chart, uv)
    assert np.all(wall.covering == 1) and np.all(wall.triangle_ids >= 0)
    assert np.allclose(wall.barycentric.sum(axis=1), 1.0) and np.all(wall.barycentric >= -1e-9)
    assert_near_truth("torus", torus_chart, wall, uv, torus_truth(torus_phantom.truth), {"U": 1.0, "V": 0.002})
    assert_round_trip(torus_chart, uv, wall)


def tube_truth(truth: dict):
    """Off the analytic wall (the local radius of the nearest curve sample; round caps), the angle round the
    analytic centreline from a rotation-minimising up-vector, the arc length, and whether on the body."""
    from ColonTextureLib.stages.centreline import initial_up, rotation_minimising_up

    curve = np.asarray(truth["centreline_lps"])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
    heading = np.gradient(curve, axis=0)
    heading /= np.linalg.norm(heading, axis=1, keepdims=True)
    up, _ = rotation_minimising_up(curve, heading, initial_up(heading[0]), closed=False)
    radius, tree = np.asarray(truth["radius_mm"]), cKDTree(curve)

    def measure(points):
        _, nearest = tree.query(points)
        offset = points - curve[nearest]
        off = np.abs(np.linalg.norm(offset, axis=1) - radius[nearest])
        sine = np.einsum("ij,ij->i", np.cross(up[nearest], offset), heading[nearest])
        angle = np.arctan2(sine, np.einsum("ij,ij->i", up[nearest], offset))
        return off, angle, arc[nearest], (nearest > 0) & (nearest < len(curve) - 1)  # (the caps have no angle)

    return measure


def test_tube_uv_to_lps_gives_the_analytic_surface_and_angles(tube_chart, tube_phantom):
    uv = random_uv(tube_chart)
    wall = unfold.uv_to_lps(tube_chart, uv)
    covered = wall.covering > 0
    print(f"tube: {np.count_nonzero(~covered)} of {QUERIES} (U, V) beyond the caps' poles")
    assert np.count_nonzero(~covered) <= 0.001 * QUERIES  # (only within the last tenth of a mm of V at the poles)
    wall = unfold.WallPoints(*(a[covered] for a in wall))
    measure = tube_truth(tube_phantom.truth)
    off_everywhere = measure(wall.points)[0]  # caps included
    print(f"tube: off the analytic surface, caps included: p99 {np.percentile(off_everywhere, 99):.3f} mm")
    assert np.percentile(off_everywhere, 99) <= 0.3
    assert_near_truth("tube", tube_chart, wall, uv[covered], measure, {"off": 0.3, "U": 1.0})
    assert_round_trip(tube_chart, uv[covered], wall)


def test_points_off_the_wall_report_their_distance(tube_chart):
    uv = random_uv(tube_chart, 2000)
    wall = unfold.uv_to_lps(tube_chart, uv)
    ok = wall.covering == 1
    normal = tube_chart.normals_at(wall.triangle_ids[ok], wall.barycentric[ok])
    depth = rng.uniform(-3.0, 3.0, ok.sum())
    back, distance = unfold.lps_to_uv(tube_chart, wall.points[ok] + depth[:, None] * normal)
    relative = np.abs(distance - np.abs(depth)) / np.maximum(np.abs(depth), 0.1)
    du = np.abs(unfold.wrap(back[:, 0] - uv[ok, 0], 2.0)) * tube_chart.u_scale_mm
    dv = np.abs(back[:, 1] - uv[ok, 1]) * tube_chart.length_mm
    moved = max(du.max(), dv.max())
    print(f"off the wall: distance error max {relative.max():.4f} of the offset; wall point moved <= {moved:.2f} mm")
    assert np.percentile(relative, 99) <= 0.02 and relative.max() <= 0.05
    assert np.percentile(np.hypot(du, dv), 99) <= 0.5


def test_closest_points_agree_with_vtk(tube_result, tube_chart):
    """The vectorised search against VTK's cell locator, for points on, near and far from the wall."""
    locator = vtk.vtkStaticCellLocator()
    locator.SetDataSet(tube_result.surface)
    locator.BuildLocator()
    vertices = points_of(tube_result.surface)
    queries = np.vstack([
        vertices[rng.integers(0, len(vertices), 300)] + rng.normal(0.0, 2.0, (300, 3)),
        vertices[rng.integers(0, len(vertices), 100)] + rng.normal(0.0, 10.0, (100, 3)),
    ])  # fmt: skip
    ours = unfold.closest_wall_points(tube_chart, queries)
    closest, cell, sub, d2 = [0.0, 0.0, 0.0], vtk.reference(0), vtk.reference(0), vtk.reference(0.0)
    theirs = []
    for q in queries.tolist():
        locator.FindClosestPoint(q, closest, cell, sub, d2)
        theirs.append(np.sqrt(d2.get()))
    assert np.allclose(ours.distance_mm, theirs, atol=1e-6)


def test_folds_say_how_many_triangles_cover(tube_chart):
    """A fold made by hand: one vertex pulled across its neighbours in the chart covers some (U, V) thrice."""
    chart = tube_chart
    folded = chart.uv.copy()
    vertex = int(np.argmin(np.abs(folded[:, 1] - 0.5) + np.abs(folded[:, 0] - 1.0)))
    ring = np.unique(chart.triangles[np.any(chart.triangles == vertex, axis=1)])
    ring = ring[ring != vertex]
    step = np.max(np.abs(folded[ring] - folded[vertex]), axis=0)
    folded[vertex] += (2.5 * step[0], 0.0)
    surface = vtk.vtkPolyData()
    surface.DeepCopy(chart_surface(chart, folded))
    fold = unfold.wall_chart(surface)
    probe = folded[vertex] - (0.6 * step[0], 0.0)
    hit = unfold.uv_to_lps(fold, [probe])
    assert hit.covering[0] >= 2 and hit.triangle_ids[0] >= 0
    assert fold._index["oriented"][hit.triangle_ids[0]]  # the majority orientation is taken


def chart_surface(chart, uv: np.ndarray) -> vtk.vtkPolyData:
    from vtk.util import numpy_support

    from ColonTextureLib.arrays import add_point_array

    surface = vtk.vtkPolyData()
    points = vtk.vtkPoints()
    points.SetData(numpy_support.numpy_to_vtk(chart.points, deep=True))
    surface.SetPoints(points)
    cells = vtk.vtkCellArray()
    cells.SetData(3, numpy_support.numpy_to_vtkIdTypeArray(chart.triangles.astype(np.int64).ravel(), deep=True))
    surface.SetPolys(cells)
    tcoords = numpy_support.numpy_to_vtk(np.ascontiguousarray(uv), deep=True)
    surface.GetPointData().SetTCoords(tcoords)
    add_point_array(surface, "CentrelineLengthMM", [chart.length_mm], dtype=float, field=True)
    add_point_array(surface, "MeanRadiusMM", [chart.mean_radius_mm], dtype=float, field=True)
    return surface


def test_bad_surfaces_and_queries_are_refused(tube_chart):
    with pytest.raises(InputError, match="no \\(U, V\\) texture coordinates"):
        unfold.wall_chart(vtk.vtkPolyData())
    surface = chart_surface(tube_chart, tube_chart.uv)
    surface.GetFieldData().RemoveArray("MeanRadiusMM")
    with pytest.raises(InputError, match="MeanRadiusMM"):
        unfold.wall_chart(surface)
    with pytest.raises(InputError, match="NaN"):
        unfold.lps_to_uv(tube_chart, [[np.nan, 0.0, 0.0]])
    with pytest.raises(InputError, match="pixel size"):
        unfold.unfold(tube_chart, ct=None, pixel_mm=0.0)
    beyond = unfold.uv_to_lps(tube_chart, [[0.5, 1.5]])
    assert beyond.covering[0] == 0 and np.all(np.isnan(beyond.points))


# --- the unfolded image -----------------------------------------------------------------------------------


def tube_ct(tube_phantom, tube_chart, count: int = 8):
    """The tube's CT: air in the lumen, soft tissue round it, and bright 3 mm markers in the wall 1.5 mm
    behind chosen vertices (their (U, V) read from the mesh), blurred and noisy."""
    geometry = tube_phantom.geometry
    hu = np.where(tube_phantom.mask > 0, -1000.0, 40.0).astype(np.float32)
    v = tube_chart.uv[:, 1]
    candidates = np.flatnonzero((v > 0.1) & (v < 0.9))
    chosen = candidates[np.linspace(0, len(candidates) - 1, count).astype(int)]
    centres = tube_chart.points[chosen] - 1.5 * tube_chart.normals[chosen]
    for centre in centres:
        index = np.rint(geometry.lps_to_zyx(centre[None])[0]).astype(int)
        lower = np.maximum(index - 4, 0)
        zyx = np.stack(np.meshgrid(*[np.arange(lower[k], index[k] + 5) for k in range(3)], indexing="ij"), -1)
        zyx = zyx.reshape(-1, 3)
        inside = np.linalg.norm(geometry.zyx_to_lps(zyx) - centre, axis=1) <= 1.5
        hu[tuple(zyx[inside].T)] = 1000.0
    hu = ndimage.gaussian_filter(hu, [0.5 / s for s in geometry.spacing_zyx])
    hu += np.random.default_rng(0).normal(0.0, 20.0, hu.shape).astype(np.float32)
    return hu.astype(np.int16), geometry, chosen


def test_bright_markers_in_the_wall_show_where_their_uv_says(tube_result, tube_chart, tube_phantom):
    hu, geometry, chosen = tube_ct(tube_phantom, tube_chart)
    image = unfold.unfold(tube_chart, ct=(hu, geometry), pixel_mm=0.5, depth_mm=3.0, projection="max")
    assert image.content == "ct-max" and image.values.dtype == np.float32
    expected = image.uv_to_pixel(tube_chart.uv[chosen])
    placed = place_markers(tube_chart, [Marker(f"m{k}", lps=tuple(tube_chart.points[k])) for k in chosen])
    from_lps = image.uv_to_pixel([m.uv for m in placed])
    reach = int(np.ceil(6.0 / image.pixel_mm))
    errors = []
    for (row, column), lps_pixel in zip(expected, from_lps):
        r0, c0 = round(row), round(column)
        # within 6 mm of where the marker should be (U wraps: the image is rolled to centre it)
        middle = image.shape[1] // 2
        rolled = np.roll(image.values, middle - c0, axis=1)
        window = rolled[r0 - reach : r0 + reach + 1, middle - reach : middle + reach + 1]
        peak = np.unravel_index(np.argmax(window), window.shape)
        peak_row, peak_column = r0 - reach + peak[0], c0 - reach + peak[1]
        errors.append(image.pixel_mm * np.hypot(peak_row - row, peak_column - column))
        assert window.max() > 500.0  # the marker is there, bright
        # the marker given in LPS (its vertex) lands on the pixel of its (U, V)
        assert np.allclose(lps_pixel, (row, column), atol=1e-3)
    print(f"bright markers: brightest pixel {max(errors):.2f} mm from where their (U, V) says at most")
    assert max(errors) <= 2.0


@pytest.fixture(scope="module")
def ct_colonography(tmp_path_factory):
    """A coarse synthetic CT colonography run through the CT pipeline, written as a run folder with its CT."""
    from ColonTextureLib.request import CaseRequest
    from ColonTextureLib.runner import run_to_folder
    from ColonTextureLib.synthetic import ct_phantom

    folder = tmp_path_factory.mktemp("ctc")
    phantom = ct_phantom.abdomen_phantom(size=(128, 128, 113), spacing=(2.8, 2.8, 4.0), seed=1)
    ct_path = folder / "ct.nrrd"
    sitk.WriteImage(phantom.geometry.to_sitk(phantom.mask), str(ct_path), True)
    truth = phantom.truth
    request = CaseRequest(ct_path, mode="ct", rectum=truth["rectum_lps"], caecum=truth["caecum_lps"])
    run_to_folder(request, folder / "run")
    return folder / "run", ct_path, phantom


def test_virtual_dissection_covers_the_colon_at_the_right_scale(ct_colonography):
    from ColonTextureLib import io
    from ColonTextureLib.report import Report

    run, ct_path, phantom = ct_colonography
    assert Report.read(run).input.path == str(ct_path.resolve())  # CT runs record their CT
    chart = unfold.wall_chart(io.read_polydata(run / "colon.vtp"))
    image = unfold.unfold(chart, ct=io.read_image(ct_path), pixel_mm=1.0)
    rows, columns = image.shape
    assert rows == int(np.ceil(chart.length_mm / 1.0)) and columns == int(np.ceil(2 * np.pi * chart.mean_radius_mm))
    # no empty rows: every row shows wall (the CT's soft tissue and tagging, not the air it was cut from)
    wall_share = np.mean(image.values > -500.0, axis=1)
    print(f"virtual dissection: {rows} rows; the emptiest row holds {wall_share.min():.2f} wall")
    assert wall_share.min() >= 0.9
    assert np.mean(image.covered) >= 0.99
    # the scale: a known length along the colon is that many rows
    curve = np.asarray(phantom.truth["centreline_lps"])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
    pick = np.searchsorted(arc, [0.2 * arc[-1], 0.8 * arc[-1]])
    uv, _ = unfold.lps_to_uv(chart, curve[pick])
    pixels = np.diff(image.uv_to_pixel(uv)[:, 0])[0]
    known = arc[pick[1]] - arc[pick[0]]
    print(f"scale: {known:.1f} mm along the colon is {pixels:.1f} rows of 1 mm ({100 * (pixels / known - 1):+.2f} %)")
    assert abs(pixels / known - 1.0) <= 0.02


# --- the commands -----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tube_folder(tube_result, tmp_path_factory):
    from ColonTextureLib.runner import write_run

    folder = tmp_path_factory.mktemp("tube") / "run"
    folder.mkdir()
    write_run(tube_result, folder)
    return folder


def test_locate_carries_points_both_ways(tube_folder, tube_chart):
    uv = (0.37, 0.42)
    forward = colontexture("locate", tube_folder, "--uv", *uv)
    assert forward.returncode == 0 and forward.stderr == "", forward.stderr
    assert forward.stdout.count("\n") == 1
    record = json.loads(forward.stdout)
    assert list(record) == ["uv", "lps", "distance_mm", "arc_length_mm"]
    assert record["uv"] == list(uv) and record["distance_mm"] == 0.0
    assert record["arc_length_mm"] == pytest.approx(uv[1] * tube_chart.length_mm, abs=1e-3)
    assert np.allclose(record["lps"], unfold.uv_to_lps(tube_chart, [uv]).points[0], atol=1e-3)
    normal = tube_chart.normals_at(*unfold.uv_to_lps(tube_chart, [uv])[1:3])[0]
    off = np.asarray(record["lps"]) + 2.0 * normal  # 2 mm into the lumen
    back = json.loads(colontexture("locate", tube_folder, "--lps", *off).stdout)
    assert np.allclose(back["uv"], uv, atol=2e-3) and back["distance_mm"] == pytest.approx(2.0, abs=0.05)
    # many at once
    queries = tube_folder.parent / "queries.csv"
    queries.write_text("name,x,y,z\na,{},{},{}\nb,{},{},{}\n".format(*off, *record["lps"]), encoding="utf-8")
    table = colontexture("locate", tube_folder, "--csv", queries)
    rows = list(csv.DictReader(text_io.StringIO(table.stdout)))
    assert [r["name"] for r in rows] == ["a", "b"] and list(rows[0]) == [
        "name", "u", "v", "x", "y", "z", "distance_mm", "arc_length_mm"
    ]  # fmt: skip
    assert float(rows[0]["distance_mm"]) == pytest.approx(2.0, abs=0.05) and float(rows[1]["distance_mm"]) < 1e-3
    queries.write_text(f"u,v\n{uv[0]},{uv[1]}\n1.9,0.7\n", encoding="utf-8")
    rows = list(csv.DictReader(text_io.StringIO(colontexture("locate", tube_folder, "--csv", queries).stdout)))
    assert float(rows[0]["x"]) == pytest.approx(record["lps"][0], abs=1e-3) and rows[1]["u"] == "1.9000000"


def test_unfold_writes_the_image_its_map_and_the_markers(tube_folder, tube_chart, tmp_path):
    png, nrrd, markers = tmp_path / "tube.png", tmp_path / "tube.nrrd", tmp_path / "markers.json"
    marker_uv = (1.2, 0.5)
    markers.write_text(json.dumps({"markers": [
        {"name": "polyp", "uv": list(marker_uv)},
        {"name": "landmark", "lps": tube_chart.points[100].tolist()},
    ]}), encoding="utf-8")  # fmt: skip
    result = colontexture("unfold", tube_folder, "--png", png, "--nrrd", nrrd, "--markers", markers, "--pixel-mm", 0.5)
    assert result.returncode == 0, result.stderr
    image = sitk.ReadImage(str(nrrd))
    assert image.GetDimension() == 2 and image.GetSpacing() == (0.5, 0.5)
    u_scale, v_scale = (float(image.GetMetaData(f"colontexture_{k}_scale_mm")) for k in ("u", "v"))
    assert u_scale == pytest.approx(np.pi * tube_chart.mean_radius_mm)
    assert v_scale == pytest.approx(tube_chart.length_mm)
    assert image.GetMetaData("colontexture_content") == "relief"
    columns, rows = image.GetSize()
    assert columns == int(np.ceil(2 * u_scale / 0.5)) and rows == int(np.ceil(v_scale / 0.5))
    # the header's map: the pixel of the marker's (U, V) by physical coordinates
    x, y = marker_uv[0] * u_scale, marker_uv[1] * v_scale
    column, row = image.TransformPhysicalPointToIndex((x, y))
    assert abs(column - (x / 0.5 - 0.5)) <= 0.5 and abs(row - (y / 0.5 - 0.5)) <= 0.5
    # the PNG: the image at one pixel per pixel, rectum at the top, the marker ringed where its (U, V) says
    from ColonTextureLib.outputs import dissection
    from ColonTextureLib.outputs.textures import read_png

    picture = read_png(png)
    assert picture.shape[0] == dissection.MARGIN_TOP + rows + dissection.MARGIN_BOTTOM
    values = sitk.GetArrayFromImage(image)
    top, left = dissection.MARGIN_TOP, dissection.MARGIN_LEFT
    inside = picture[top : top + rows, left : left + columns]
    grey = np.clip(np.rint(255 * values), 0, 255)
    untouched = np.all(inside[..., :3] == inside[..., :1], axis=2)  # (not under a marker's ring or name)
    assert np.abs(inside[..., 0][untouched].astype(float) - grey[untouched]).max() <= 1
    ring = np.all(picture[..., :3] == dissection.MARKER_COLOUR, axis=2)
    top, left = dissection.MARGIN_TOP + round(y / 0.5 - 0.5), dissection.MARGIN_LEFT + round(x / 0.5 - 0.5)
    ring_rows, ring_columns = np.nonzero(ring[top - 10 : top + 11, left - 10 : left + 8])  # (the name is beyond)
    assert ring_rows.size > 20
    assert abs(ring_rows.mean() - 10) <= 1.5 and abs(0.5 * (ring_columns.min() + ring_columns.max()) - 10) <= 1.5
    report = json.loads((tube_folder / "report.json").read_text())
    assert str(png) in report["outputs"] and report["outputs"][str(png)]["by"] == "unfold"


def test_markers_share_one_schema():
    example = {"markers": [{"name": "polyp 1", "lps": [1, 2, 3]}, {"name": "p2", "uv": [0.5, 0.25]}]}
    markers = markers_from_json(example)
    assert markers[0].lps == (1.0, 2.0, 3.0) and markers[1].uv == (0.5, 0.25)
    assert set(MARKERS_SCHEMA["properties"]["markers"]["items"]["properties"]) == {
        "name", "lps", "uv", "arc_length_mm", "distance_mm"
    }  # fmt: skip
    for bad, fragment in (
        ({"markers": [{"lps": [1, 2, 3]}]}, "has no 'name'"),
        ({"markers": [{"name": "a"}]}, "neither 'lps' nor 'uv'"),
        ({"markers": [{"name": "a", "uv": [1, "x"]}]}, "finite numbers"),
        ({"markers": [{"name": "a", "lps": [1, 2]}]}, "list of 3 numbers"),
        ({"markers": [{"name": "a", "uv": [0, 0]}, {"name": "a", "uv": [0, 1]}]}, "appears twice"),
        ({"points": []}, "'markers' list"),
    ):
        with pytest.raises(InputError, match=fragment):
            markers_from_json(bad)


def test_bad_input_is_one_error_line_and_nothing_written(tube_folder, tmp_path):
    png = tmp_path / "kept.png"
    png.write_bytes(b"a user's file")
    assert_refused(colontexture("locate", tube_folder, "--uv", 0.5, 1.5), "V must be between 0 and 1")
    assert_refused(colontexture("locate", tmp_path, "--uv", 0.5, 0.5), "has no colon.vtp")
    bad_csv = tmp_path / "q.csv"
    bad_csv.write_text("a,b\n1,2\n", encoding="utf-8")
    assert_refused(colontexture("locate", tube_folder, "--csv", bad_csv), "columns u,v or x,y,z")
    bad_csv.write_text("u,v\n0.5,half\n", encoding="utf-8")
    assert_refused(colontexture("locate", tube_folder, "--csv", bad_csv), "line 2")
    bad_markers = tmp_path / "m.json"
    bad_markers.write_text("{not json", encoding="utf-8")
    for args, fragment in (
        (("--markers", bad_markers), "is not JSON"),
        (("--pixel-mm", 0), "pixel size"),
        (("--ct",), "not a CT run"),
        (("--ct", bad_markers), "cannot read"),
        (("--window", -200, 1500), "--window is for the CT"),
    ):
        assert_refused(colontexture("unfold", tube_folder, "--png", png, *args), fragment)
        assert png.read_bytes() == b"a user's file"
    assert not list(tmp_path.glob(".*partial*"))


def test_a_ct_that_does_not_cover_the_colon_is_refused(tube_chart):
    from ColonTextureLib.geometry import ImageGeometry

    elsewhere = ImageGeometry((20, 20, 20), spacing=(1.0, 1.0, 1.0), origin=(1000.0, 1000.0, 1000.0))
    with pytest.raises(InputError, match="does not cover the colon"):
        unfold.unfold(tube_chart, ct=(np.zeros((20, 20, 20), np.int16), elsewhere), pixel_mm=2.0)


def test_read_markers_file(tmp_path):
    path = tmp_path / "m.json"
    path.write_text('[{"name": "x", "uv": [0.1, 0.2]}]', encoding="utf-8")
    assert read_markers(path)[0].uv == (0.1, 0.2)
    with pytest.raises(InputError, match="cannot read"):
        read_markers(tmp_path / "missing.json")


def test_camera_looks_at_the_wall_point_from_the_centreline(tube_result, tube_chart):
    centreline = unfold.read_centreline(tube_result.centreline_polydata)
    assert centreline.length == pytest.approx(tube_result.centreline.length)
    assert np.allclose(centreline.points, tube_result.centreline.points)
    position, focal, view_up = unfold.camera_towards(tube_chart, centreline, (0.8, 0.5))
    assert np.allclose(focal, unfold.uv_to_lps(tube_chart, [(0.8, 0.5)]).points[0])
    s = centreline.locate(position[None])[0]
    assert s == pytest.approx(0.5 * centreline.length - tube_chart.mean_radius_mm, abs=0.5)
    assert np.linalg.norm(view_up) == pytest.approx(1.0)
    u, v = tcoords_of(tube_result.surface)
    assert np.all(np.isfinite(u + v))


def test_a_marker_by_the_cut_is_ringed_at_both_edges_and_not_over_the_margin(tube_folder, tmp_path):
    from ColonTextureLib.outputs import dissection
    from ColonTextureLib.outputs.textures import read_png

    png, markers = tmp_path / "edge.png", tmp_path / "markers.json"
    markers.write_text(json.dumps({"markers": [{"name": "p", "uv": [0.02, 0.5]}]}), encoding="utf-8")
    result = colontexture("unfold", tube_folder, "--png", png, "--markers", markers, "--pixel-mm", 0.5)
    assert result.returncode == 0, result.stderr
    picture = read_png(png)
    ring = np.all(picture[..., :3] == dissection.MARKER_COLOUR, axis=2)
    rows = picture.shape[0] - dissection.MARGIN_TOP - dissection.MARGIN_BOTTOM
    top, left = dissection.MARGIN_TOP, dissection.MARGIN_LEFT
    right = picture.shape[1] - dissection.MARGIN_RIGHT - 2 * dissection.STRIP_WIDTH - 4 - dissection.STRIP_GAP
    band = slice(top + rows // 2 - 10, top + rows // 2 + 11)
    assert not ring[band, left - 8 : left].any()  # nothing over the V labels' margin
    assert ring[band, left : left + 6].sum() > 5 and ring[band, right - 6 : right].sum() > 5  # wrapped


def test_unfold_ct_finds_the_ct_the_run_folder_keeps(tube_folder, tube_phantom, tmp_path):
    """A run that keeps its CT as ct.nrrd (the demo, whose input was a built-in scan) unfolds with
    ``--ct`` alone."""
    import shutil

    from ColonTextureLib.report import file_record

    folder = tmp_path / "demo"
    shutil.copytree(tube_folder, folder)
    sitk.WriteImage(tube_phantom.geometry.to_sitk(tube_phantom.mask * 1000.0 - 500.0), str(folder / "ct.nrrd"))
    report = json.loads((folder / "report.json").read_text())
    report["input"].update(mode="ct", path="built-in synthetic CT colonography scan", sha256=None)
    report["outputs"]["ct.nrrd"] = {**file_record(folder / "ct.nrrd"), "by": "run"}
    (folder / "report.json").write_text(json.dumps(report))
    result = colontexture("unfold", folder, "--ct", "--png", tmp_path / "ct.png", "--pixel-mm", 1.0)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "ct.png").is_file()
