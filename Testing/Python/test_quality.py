"""Quality metrics against hand-computed values on small meshes."""

import numpy as np
import pytest

from ColonTextureLib.evaluation import quality


def grid_strip(nx=6, ny=4):
    x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float), indexing="ij")
    points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    index = np.arange(x.size).reshape(nx, ny)
    triangles = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = index[i, j], index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]
            triangles += [(a, b, c), (a, c, d)]
    return points, np.asarray(triangles)


def test_affine_strip_has_the_affine_singular_values():
    points, triangles = grid_strip()
    affine = np.array([[2.0, 0.0], [0.0, 0.5]])  # chart = A . (x, y): S = A^-1 has singular values 0.5 and 2
    chart = points[triangles][..., :2] @ affine.T
    per = quality.triangle_distortion(points, triangles, chart)
    assert np.allclose(per["linf"], 2.0)
    assert np.allclose(per["l2"], np.sqrt((0.5**2 + 2.0**2) / 2))
    assert np.allclose(per["conformality"], 4.0)
    assert np.allclose(per["area_ratio"], 1.0)  # det A = 1: area preserved
    report = quality.distortion_report(points, triangles, chart)
    assert report["stretch_l2_mesh"] == pytest.approx(np.sqrt((0.25 + 4.0) / 2))
    assert report["conformality_above_2_fraction"] == 1.0


def test_similarity_is_ideal():
    points, triangles = grid_strip()
    angle = 0.3
    similarity = 3.0 * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    chart = points[triangles][..., :2] @ similarity.T
    report = quality.distortion_report(points, triangles, chart)
    assert report["stretch_l2_mesh"] == pytest.approx(1.0)  # normalised: a uniform scale is ideal
    assert report["conformality"]["max"] == pytest.approx(1.0)
    assert report["area_distortion"]["max"] == pytest.approx(1.0)


def test_cylinder_with_exact_coordinates_is_isometric():
    radius, count, rings = 10.0, 64, 20
    theta = np.linspace(0, 2 * np.pi, count, endpoint=False)
    z = np.linspace(0, 50, rings)
    tt, zz = np.meshgrid(theta, z, indexing="ij")
    points = np.stack([radius * np.cos(tt.ravel()), radius * np.sin(tt.ravel()), zz.ravel()], axis=1)
    index = np.arange(tt.size).reshape(count, rings)
    triangles = []
    for i in range(count):
        for j in range(rings - 1):
            a, b, c, d = index[i, j], index[(i + 1) % count, j], index[(i + 1) % count, j + 1], index[i, j + 1]
            triangles += [(a, b, c), (a, c, d)]
    triangles = np.asarray(triangles)
    u = tt.ravel() / np.pi  # U in [0, 2)
    v = zz.ravel() / 50.0
    chart = quality.chart_coordinates(triangles, u, v, radius_mm=radius, length_mm=50.0)
    folded, degenerate, _ = quality.folded_triangles(chart)
    assert folded.sum() == 0 and degenerate.sum() == 0  # the seam triangles are unwrapped, not folded
    per = quality.triangle_distortion(points, triangles, chart)
    assert np.nanmax(np.abs(per["conformality"] - 1)) < 2e-3  # chords vs arcs only
    edges = quality.mesh_edges(triangles)
    torn = quality.tear_edges(points, edges, u, v, np.full(len(points), radius), length_mm=50.0)
    assert torn.sum() == 0


def test_a_folded_triangle_is_found():
    points, triangles = grid_strip()
    chart = points[triangles][..., :2].copy()
    chart[5] = chart[5][[0, 2, 1]]  # reverse one triangle's chart orientation
    folded, degenerate, majority = quality.folded_triangles(chart)
    assert np.flatnonzero(folded).tolist() == [5]
    assert majority == 1 and degenerate.sum() == 0


def test_tears_and_the_closed_v_wrap():
    points = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])
    edges = np.array([[0, 1], [0, 2]])
    radius = np.full(3, 10.0)
    # U jumps by 0.5 (a quarter turn, 15.7 mm at r = 10) over a 1 mm edge: torn
    torn = quality.tear_edges(points, edges, np.array([0.0, 0.5, 0.0]), np.zeros(3), radius, length_mm=100.0)
    assert torn.tolist() == [True, False]
    # V from 0.999 to 0.001 on a closed loop is 0.2 mm apart, not 99.8
    v = np.array([0.999, 0.001, 0.999])
    assert not quality.tear_edges(points, edges, np.zeros(3), v, radius, length_mm=100.0, closed=True).any()
    assert quality.tear_edges(points, edges, np.zeros(3), v, radius, length_mm=100.0, closed=False)[0]


def test_topology_counts_handles_boundaries_and_non_manifold_edges():
    import vtk

    from ColonTextureLib.arrays import polydata_triangles

    def triangles_of(source):
        source.Update()
        clean = vtk.vtkTriangleFilter()
        clean.SetInputConnection(source.GetOutputPort())
        clean.Update()
        return polydata_triangles(clean.GetOutput()), clean.GetOutput().GetNumberOfPoints()

    sphere = vtk.vtkSphereSource()
    sphere.SetThetaResolution(16)
    sphere.SetPhiResolution(12)
    topology = quality.surface_topology(*triangles_of(sphere))
    assert (topology["genus"], topology["euler_characteristic"], topology["boundary_edges"]) == (0.0, 2, 0)
    # an open tube: two boundary loops, genus 0
    tube = vtk.vtkCylinderSource()
    tube.SetResolution(24)
    tube.CappingOff()
    topology = quality.surface_topology(*triangles_of(tube))
    assert (topology["genus"], topology["boundary_loops"], topology["components"]) == (0.0, 2, 1)
    # two tetrahedra sharing one edge: that edge has four triangles
    tetra = np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]])
    other = np.array([[0, 1, 4], [0, 5, 1], [1, 5, 4], [4, 5, 0]])
    topology = quality.surface_topology(np.vstack([tetra, other]))
    assert topology["non_manifold_edges"] == 1


def test_folded_area_fraction_is_the_folded_share_of_chart_area():
    chart = np.array([[[0, 0], [1, 0], [0, 1]], [[1, 0], [0, 1], [3, 3]]], dtype=float)  # the second flips
    folded, _, _ = quality.folded_triangles(chart)
    assert folded.tolist() == [False, True]
    assert quality.folded_area_fraction(chart, folded) == pytest.approx(2.5 / 3.0)  # areas 0.5 and 2.5


@pytest.mark.parametrize("period", [2.0, 1.0, 0.5, 3.0])
def test_wrap_equals_numpy_remainder(period):
    # the power-of-two periods take a faster path that must give NumPy's remainder to the last bit
    from ColonTextureLib.arrays import wrap

    rng = np.random.default_rng(3)
    x = np.concatenate([
        rng.uniform(-3 * period, 3 * period, 100_000), rng.uniform(-1e-6, 1e-6, 1000),
        [0.0, -0.0, period / 2, -period / 2, period, -period, 1e-300, -1e-17],
    ])  # fmt: skip
    want = np.mod(x + 0.5 * period, period) - 0.5 * period
    assert np.array_equal(wrap(x, period), want)
    assert np.array_equal(
        wrap(x.astype(np.float32), period),
        np.mod(np.float32(x) + np.float32(0.5 * period), np.float32(period)) - np.float32(0.5 * period),
    )
    assert np.all((wrap(x, period) >= -period / 2) & (wrap(x, period) < period / 2))


@pytest.mark.parametrize("closed", [False, True])
def test_chart_signed_areas_are_the_charts_to_the_last_digit(closed):
    """The map repair's fold measure without the (M, 3, 2) chart: the same areas, digit for digit,
    across the U seam (and the V wrap of a closed loop), so it folds the same triangles."""
    rng = np.random.default_rng(7 + closed)
    u, v = rng.random(5000) * 2.0, rng.random(5000)
    u[:50], v[:50] = 1.999, 0.999  # corners either side of the seams
    u[50:100], v[50:100] = 0.001, 0.001
    triangles = rng.integers(0, 5000, (20000, 3))
    scale = {"radius_mm": 13.7, "length_mm": 1530.0, "closed": closed}
    expected = quality.signed_areas(quality.chart_coordinates(triangles, u, v, **scale))
    area = quality.chart_signed_areas(triangles, u, v, **scale)
    assert np.array_equal(area, expected)
    for got, want in zip(
        quality.folded_by_area(area), quality.folded_triangles(quality.chart_coordinates(triangles, u, v, **scale))
    ):
        assert np.array_equal(got, want)
