"""Eq. 9-12 on known frames, and angle-aware interpolation."""

import numpy as np

from ColonTextureLib.stages import tcoords


def test_u_from_frame_matches_eq_9_10():
    heading = np.array([[0.0, 0.0, 1.0]])
    up = np.array([[0.0, 1.0, 0.0]])
    # N rotated by theta counter-clockwise about Z from Y: U = theta / pi
    for theta in np.linspace(0, 2 * np.pi, 17)[:-1]:
        n = np.array([[-np.sin(theta), np.cos(theta), 0.0]])  # rotation of Y about +Z
        u = tcoords.u_from_frame(n, np.repeat(heading, 1, 0), up)[0]
        b = np.arccos(np.clip(up[0] @ n[0], -1, 1)) / np.pi  # eq. 9
        sign = np.cross(up[0], n[0]) @ heading[0]
        expected = b if sign > 0 else (2 - b if sign < 0 else b)  # eq. 10
        assert np.isclose(u, expected % 2.0, atol=1e-12) or np.isclose(abs(u - expected), 2.0)
        assert np.isclose(u, theta / np.pi % 2.0)


def test_u_ignores_component_along_heading():
    heading = np.array([[0.0, 0.0, 1.0]])
    up = np.array([[0.0, 1.0, 0.0]])
    assert np.isclose(tcoords.u_from_frame(np.array([[-1.0, 0.0, 5.0]]), heading, up)[0], 0.5)


def test_eq_11_12_values_and_continuity():
    u = np.array([0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 1.999999])
    assert np.allclose(tcoords.mirrored_u(u), [0, 0.25, 0.5, 0.75, 1.0, 0.75, 0.5, 0.25, 0.000001])
    assert np.allclose(tcoords.rotated_u(u), [0.5, 0.75, 1.0, 0.75, 0.5, 0.25, 0.0, 0.25, 0.499999])
    fine = np.linspace(0, 2, 20001)[:-1]
    for f in (tcoords.mirrored_u, tcoords.rotated_u):
        values = f(fine)
        assert np.max(np.abs(np.diff(values))) < 2e-4  # continuous everywhere ...
        assert abs(values[0] - f(np.array([1.9999999]))[0]) < 1e-6  # ... including across U = 0/2


def test_interpolation_never_averages_across_the_seam():
    voxels = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    vertex = np.zeros((1, 3))
    for method in ("idw", "linear"):
        result = tcoords.interpolate_to_vertices(
            vertex, voxels, np.array([1.98, 0.02]), np.array([0.5, 0.5]), cutoff_mm=2.0, method=method
        )
        assert min(result.u[0], 2 - result.u[0]) < 0.03  # ~0, not the arithmetic mean 1.0


def test_local_linear_fit_removes_one_sided_bias():
    # voxels sample a linear field unevenly on one side of the vertex: the fit recovers it exactly
    rng = np.random.default_rng(1)
    voxels = rng.uniform([-1, -1, -0.5], [1.8, 1, 0.5], size=(16, 3))
    field = 0.3 + 0.05 * voxels[:, 0] + 0.02 * voxels[:, 1]
    vertex = np.zeros((1, 3))
    linear = tcoords.interpolate_to_vertices(vertex, voxels, field, field / 2, method="linear", cutoff_mm=3)
    idw = tcoords.interpolate_to_vertices(vertex, voxels, field, field / 2, method="idw", cutoff_mm=3)
    assert abs(linear.v[0] - 0.15) < abs(idw.v[0] - 0.15)
    assert abs(linear.v[0] - 0.15) < 5e-4


def test_vertices_out_of_reach_take_the_nearest_voxel():
    result = tcoords.interpolate_to_vertices(
        np.array([[10.0, 0, 0]]),
        np.array([[0.0, 0, 0], [1.0, 0, 0]]),
        np.array([0.2, 0.4]),
        np.array([0.1, 0.3]),
        cutoff_mm=1.0,
    )
    assert result.filled_by_nearest == 1
    assert np.isclose(result.u[0], 0.4) and np.isclose(result.v[0], 0.3)


def test_a_tree_built_beforehand_gives_the_same_values_and_a_wrong_one_is_not_used():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(4)
    voxels = rng.uniform(-5, 5, size=(400, 3))
    u, v = rng.uniform(0, 2, 400), rng.uniform(0, 1, 400)
    u[:7] = np.nan  # unresolved voxels: the tree holds the others
    vertices = rng.uniform(-4, 4, size=(50, 3))
    plain = tcoords.interpolate_to_vertices(vertices, voxels, u, v, cutoff_mm=2.0)
    given = tcoords.interpolate_to_vertices(vertices, voxels, u, v, cutoff_mm=2.0, tree=cKDTree(voxels[7:]))
    wrong = tcoords.interpolate_to_vertices(vertices, voxels, u, v, cutoff_mm=2.0, tree=cKDTree(voxels[:-7]))
    for other in (given, wrong):
        assert np.array_equal(other.u, plain.u) and np.array_equal(other.v, plain.v)
