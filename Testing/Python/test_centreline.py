"""Centreline stage: distance map, back propagation, spline and the rotation-minimising frame."""

import numpy as np
import pytest

from ColonTextureLib.geometry import ImageGeometry
from ColonTextureLib.stages import centreline as cl
from ColonTextureLib.synthetic import phantoms


def helix(turns=2.0, radius=30.0, pitch=20.0, count=4000):
    t = np.linspace(0, 2 * np.pi * turns, count)
    return np.stack([radius * np.cos(t), radius * np.sin(t), pitch * t / (2 * np.pi)], axis=1)


def test_distance_map_is_euclidean_in_mm_with_anisotropy():
    mask = np.zeros((30, 40, 50), np.uint8)
    mask[5:25, 10:30, 10:40] = 1
    g = ImageGeometry(mask.shape, spacing=(0.5, 0.8, 1.5))
    d = cl.distance_map(mask, g)
    # voxel [15, 20, 25]: nearest background is along x (10 voxels * 0.5 = 5.5 mm? no: index 10 -> 9)
    z, y, x = 15, 20, 25
    expected = min((x - 9) * 0.5, (40 - x) * 0.5, (y - 9) * 0.8, (30 - y) * 0.8, (z - 4) * 1.5, (25 - z) * 1.5)
    assert np.isclose(d[z, y, x], expected, atol=1e-5)
    assert d[0, 0, 0] == 0


def test_rotation_minimising_frame_has_no_twist():
    points = helix()
    c = cl.build_centreline(points, smoothing_window_mm=0.0, control_spacing_mm=2.0, sample_spacing_mm=0.25)
    assert np.allclose(np.sum(c.up * c.heading, axis=1), 0, atol=1e-9)
    assert np.allclose(np.linalg.norm(c.up, axis=1), 1)
    # twist-free: the up-vector's change has no component round the heading
    d_up = np.diff(c.up, axis=0) / c.step
    binormal = np.cross(c.heading[:-1], c.up[:-1])
    assert np.max(np.abs(np.sum(d_up * binormal, axis=1))) < 1e-3


def test_initial_up_is_anterior_projected():
    line = np.stack([np.zeros(200), np.zeros(200), np.linspace(0, 100, 200)], axis=1)  # heading superior
    c = cl.build_centreline(line)
    assert np.allclose(c.up[0], [0, -1, 0], atol=1e-6)
    tilted = np.stack([np.zeros(200), np.linspace(0, 100, 200), np.linspace(0, 100, 200)], axis=1)
    c = cl.build_centreline(tilted)
    expected = np.array([0, -1, 1]) / np.sqrt(2)  # -Y minus its part along (0, 1, 1)/sqrt2
    assert np.allclose(c.up[0], expected, atol=1e-3)


def test_up_falls_back_to_superior_when_heading_is_anterior():
    line = np.stack([np.zeros(200), np.linspace(0, -100, 200), np.zeros(200)], axis=1)
    assert np.allclose(cl.build_centreline(line).up[0], [0, 0, 1], atol=1e-6)


def test_arc_length_and_v():
    line = np.stack([np.linspace(0, 100, 300), np.zeros(300), np.zeros(300)], axis=1)
    c = cl.build_centreline(line)
    assert c.length == pytest.approx(100.0, abs=1e-6)
    assert c.v[0] == 0 and c.v[-1] == pytest.approx(1.0)
    assert np.allclose(c.locate([[25.0, 3.0, 0.0], [250.0, 0, 0]]), [25.0, 100.0])


def test_closed_loop_holonomy_is_spread_so_up_is_continuous():
    # a trefoil-like space loop comes back with its transported up-vector turned by over 2 rad;
    # the frame must close up all the same
    t = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    loop = 20 * np.stack([np.sin(t) + 2 * np.sin(2 * t), np.cos(t) - 2 * np.cos(2 * t), -np.sin(3 * t)], axis=1)
    c = cl.build_centreline(loop, closed=True, smoothing_window_mm=0.0)
    assert abs(c.holonomy) > 1.0
    jump = np.linalg.norm(c.up[0] - c.up[-1])
    assert jump < 3 * np.max(np.linalg.norm(np.diff(c.up, axis=0), axis=1))


def test_closed_loop_runs_counter_clockwise_seen_from_superior():
    t = np.linspace(0, 2 * np.pi, 500, endpoint=False)
    clockwise = np.stack([50 * np.cos(-t), 50 * np.sin(-t), np.zeros_like(t)], axis=1)
    c = cl.build_centreline(clockwise, closed=True)
    area = 0.5 * np.sum(np.cross(c.points, np.roll(c.points, -1, axis=0)), axis=0)
    assert area[2] > 0


def test_moving_average_keeps_open_ends():
    rng = np.random.default_rng(0)
    points = np.cumsum(rng.normal(size=(100, 3)), axis=0)
    smoothed = cl.moving_average(points, 9, closed=False)
    assert np.allclose(smoothed[0], points[0]) and np.allclose(smoothed[-1], points[-1])


def test_back_propagation_reaches_the_seed_along_the_ridge():
    # a straight box tube along x: the path must stay on the central axis
    mask = np.zeros((21, 21, 80), np.uint8)
    mask[3:18, 3:18, 2:78] = 1
    g = ImageGeometry(mask.shape, spacing=(1.0, 1.0, 1.0))
    d = cl.distance_map(mask, g)
    path = cl.open_path(mask > 0, d, g, (10, 10, 5), (10, 10, 74))
    assert tuple(path[0]) == (10, 10, 5) and tuple(path[-1]) == (10, 10, 74)
    assert np.all(np.abs(path[:, 0] - 10) <= 1) and np.all(np.abs(path[:, 1] - 10) <= 1)


def test_extension_reaches_the_end_wall():
    mask = np.zeros((21, 21, 80), np.uint8)
    mask[3:18, 3:18, 2:78] = 1
    g = ImageGeometry(mask.shape)
    d = cl.distance_map(mask, g)
    path = g.zyx_to_lps(np.stack([np.full(50, 10), np.full(50, 10), np.arange(15, 65)], axis=1))
    extended, head, tail = cl.extend_to_walls(path, d, g)
    assert extended[0, 0] < 4 and extended[-1, 0] > 75  # within a voxel or two of the walls at x=2, x=77
    assert head > 9 and tail > 9


def _half_turn(radius_mm: float, straight_mm: float, step: float = 0.05) -> np.ndarray:
    """Two straight limbs joined by a half circle of ``radius_mm`` (the turn centred at z = 0)."""
    z = np.arange(-straight_mm, 0.0, step)
    angle = np.arange(np.pi, 0.0, -step / radius_mm)
    return np.concatenate(
        [
            np.stack([np.full(z.size, -radius_mm), np.zeros(z.size), z], axis=1),
            np.stack([radius_mm * np.cos(angle), np.zeros(angle.size), radius_mm * np.sin(angle)], axis=1),
            np.stack([np.full(z.size, radius_mm), np.zeros(z.size), z[::-1]], axis=1),
        ]
    )


def test_twiced_moving_average_keeps_the_length_of_a_tight_turn():
    # a 10 mm window on a half-turn of radius 9.5 mm: a plain moving average runs inside the turn
    path = _half_turn(9.5, 40.0)[::10]  # 0.5 mm steps
    truth = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    centreline = cl.build_centreline(path, smoothing_window_mm=10.0)
    plain = cl.moving_average(path, 20, closed=False)
    plain_length = float(np.sum(np.linalg.norm(np.diff(plain, axis=0), axis=1)))
    assert truth - plain_length > 1.0  # what the paper's moving average alone loses
    assert abs(centreline.length - truth) < 0.2


def test_recentre_moves_a_path_cutting_a_turn_onto_the_medial_axis():
    # a voxelised U-tube (radius 8 mm, turn radius 9.5 mm) under anisotropic spacing; the path is
    # pulled 1 mm inside the turn, as a minimal path is; recentring puts it back on the axis
    from ColonTextureLib.synthetic import phantoms

    curve = _half_turn(9.5, 30.0)
    geometry = phantoms.grid_around(curve, 10.0, (0.7, 0.7, 1.0))
    mask = phantoms.curve_tube_mask(curve, np.full(len(curve), 8.0), geometry)
    distance = cl.distance_map(mask, geometry)
    path = curve[::20].copy()
    in_turn = path[:, 2] > 0
    radial = np.hypot(path[in_turn, 0], path[in_turn, 2])
    path[in_turn] *= ((radial - 1.0) / radial)[:, None]
    path[~in_turn, 0] -= np.sign(path[~in_turn, 0]) * 1.0
    moved = cl.recentre(path, distance, geometry)
    off_axis = np.hypot(np.abs(moved[:, 0]) - 9.5, moved[:, 1])
    turn_radius = np.hypot(moved[in_turn, 0], moved[in_turn, 2])
    limbs = ~in_turn & (moved[:, 2] < -3.0) & (moved[:, 2] > -25.0)
    assert np.median(off_axis[limbs]) < 0.15
    assert abs(np.median(turn_radius) - 9.5) < 0.25
    assert np.allclose(moved[[0, -1]], path[[0, -1]])  # the ends stay put


def test_locating_many_points_in_blocks_is_locating_each(monkeypatch):
    # the blocks located side by side give every point the arc length it has on its own
    s = np.linspace(0.0, 3.0 * np.pi, 400)
    helix = np.stack([20.0 * np.cos(s), 20.0 * np.sin(s), 8.0 * s], axis=1)
    c = cl.build_centreline(helix, smoothing_window_mm=0)
    points = c.points[np.random.default_rng(5).integers(0, len(c.points), 1000)]
    points = points + np.random.default_rng(6).normal(scale=3.0, size=points.shape)
    whole = c.locate(points)
    monkeypatch.setattr(cl, "LOCATE_BLOCK_POINTS", 64)
    assert np.array_equal(c.locate(points), whole)
    assert np.array_equal(whole, np.concatenate([c.locate(p[None, :]) for p in points]))


def test_speed_term_is_the_powered_distance_in_the_lumen_and_zero_outside():
    from ColonTextureLib.stages.centreline import speed_term

    rng = np.random.default_rng(1)
    distance = rng.random((6, 7, 8)).astype(np.float32) * 5.0
    inside = rng.random(distance.shape) < 0.5
    distance[~inside] = 0.0
    for lumen in (inside, inside.astype(np.uint8) * 3, inside.astype(np.int16)):
        for power in (0.0, 1.0, 2.0):
            speed = speed_term(lumen, distance, power)
            expected = np.where(inside, distance.astype(np.float64) ** power, 0.0)
            assert speed.dtype == np.float32 and np.allclose(speed, expected, rtol=1e-6, atol=0)


def test_the_geodesic_diameter_is_the_tubes_length_under_anisotropic_spacing():
    from ColonTextureLib.stages.centreline import geodesic_diameter_mm

    tube = phantoms.tube_phantom(spacing=(0.7, 0.9, 1.2))
    assert geodesic_diameter_mm(tube.mask, tube.geometry) == pytest.approx(tube.truth["length_mm"], rel=0.05)


def test_a_centreline_along_part_of_a_branched_lumen_warns():
    """A T: the endpoints span the 60 mm bar, a 160 mm stem leaves its middle. Nothing lies beyond the
    centreline's ends, yet it follows a short part of the lumen's longest path."""
    from ColonTextureLib import pipeline

    bar = np.stack([np.linspace(-30, 30, 600), np.zeros(600), np.zeros(600)], axis=1)
    stem = np.stack([np.zeros(1600), np.linspace(0, 160, 1600), np.zeros(1600)], axis=1)
    curve = np.concatenate([bar, stem])
    geometry = phantoms.grid_around(curve, 12.0, (1.0, 1.0, 1.0))
    mask = phantoms.curve_tube_mask(curve, np.full(len(curve), 6.0), geometry)
    result = pipeline.texture_mask(mask, geometry, rectum=(-28.0, 0.0, 0.0), caecum=(28.0, 0.0, 0.0))
    assert any(w["code"] == "short-centreline" for w in result.report.warnings), result.report.warnings
