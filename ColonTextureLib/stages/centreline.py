"""Paper section 2.3: the centreline.

Fast marching (ITK) on the lumen with the Euclidean distance map (squared) as the speed term, back
propagation from the caecum choosing the largest-distance voxel on each front, a moving
average (twiced, so that it does not cut the inside of bends), a Catmull-Rom spline ``f_c``
reparameterised by arc length so that ``V = s / L`` lies in [0, 1], and a rotation-minimising
(twist-free) up-vector transported along it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk
import vtk
from scipy import ndimage
from scipy.spatial import cKDTree
from vtk.util import numpy_support

from ..arrays import Threads, worker_threads
from ..errors import InputError
from ..geometry import ImageGeometry, downsample_mask

__all__ = [
    "ANTERIOR_LPS",
    "SUPERIOR_LPS",
    "Centreline",
    "arrival_times",
    "automatic_endpoints",
    "back_propagate",
    "build_centreline",
    "closed_loop_path",
    "distance_map",
    "extend_to_walls",
    "farthest_points",
    "moving_average",
    "open_path",
    "recentre",
    "rotation_minimising_up",
    "speed_term",
]

LOCATE_BLOCK_POINTS = 131_072  # points located at a time by a thread (Centreline.locate)
LOCATE_ALONE_POINTS = 4096  # fewer points are located on the calling thread alone
ANTERIOR_LPS = np.array([0.0, -1.0, 0.0])  # patient anterior is -Y in LPS
SUPERIOR_LPS = np.array([0.0, 0.0, 1.0])
UNREACHED = 1e10  # arrival times above this were not reached through the lumen
_NEIGHBOURS = np.array(
    [(dz, dy, dx) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dz, dy, dx) != (0, 0, 0)]
)


# --- voxel stage -------------------------------------------------------------------------------
def distance_map(lumen: np.ndarray, geometry: ImageGeometry) -> np.ndarray:
    """Euclidean distance (mm) from each lumen voxel centre to the nearest non-lumen voxel centre.

    Zero outside the lumen. Computed with ITK's signed Maurer distance of the background, which
    is exact, honours anisotropic spacing and stores float32.
    """
    background = geometry.to_sitk(np.logical_not(lumen).view(np.uint8))
    signed = sitk.SignedMaurerDistanceMap(
        background, insideIsPositive=True, squaredDistance=False, useImageSpacing=True
    )
    # negated straight from ITK's buffer into the one new array (no copy of the image first)
    distance = np.negative(sitk.GetArrayViewFromImage(signed), dtype=np.float32)
    distance[distance < 0] = 0.0
    return distance


def arrival_times(speed: np.ndarray, geometry: ImageGeometry, seeds_zyx) -> np.ndarray:
    """ITK fast marching arrival times from ``seeds_zyx`` through voxels of positive ``speed``.

    Voxels the front never reaches through the lumen get a value above ``UNREACHED``.
    """
    marcher = sitk.FastMarchingBaseImageFilter()
    marcher.SetTrialPoints([tuple(int(i) for i in np.asarray(seed)[::-1]) for seed in seeds_zyx])
    # zero-speed voxels are given astronomically large times; stop before marching through them
    marcher.SetStoppingValue(UNREACHED)
    return sitk.GetArrayFromImage(marcher.Execute(geometry.to_sitk(speed.astype(np.float32, copy=False))))


def back_propagate(
    times: np.ndarray, distance: np.ndarray, start_zyx, *, rule: str = "max-distance", spacing_zyx=(1.0, 1.0, 1.0)
) -> np.ndarray:
    """Voxel path from ``start_zyx`` back to the fast-marching seed.

    Parameters
    ----------
    times
        Arrival times from :func:`arrival_times`.
    distance
        Distance map (the speed term).
    start_zyx
        Voxel to start from (the caecum).
    rule
        ``"max-distance"`` (paper [14]): step to the neighbour on an earlier front with the
        greatest distance-map value. ``"steepest-descent"``: step to the neighbour of steepest
        arrival-time descent (the minimal path).
    spacing_zyx
        Voxel size, for the steepest-descent step lengths.

    Returns
    -------
    numpy.ndarray
        ``(K, 3)`` integer voxel indices from ``start_zyx`` to the seed.
    """
    if rule not in ("max-distance", "steepest-descent"):
        msg = f"unknown back propagation rule {rule!r}"
        raise ValueError(msg)
    shape = np.asarray(times.shape)
    current = np.asarray(start_zyx, dtype=np.int64)
    if times[tuple(current)] >= UNREACHED:
        msg = "the end point is not connected to the start point through the lumen"
        raise InputError(msg)
    step_length = np.linalg.norm(_NEIGHBOURS * np.asarray(spacing_zyx, dtype=float)[None, :], axis=1)
    path = [current.copy()]
    limit = int(np.count_nonzero(times < UNREACHED)) + 1
    for _ in range(limit):
        here = times[tuple(current)]
        if here <= 0.0:
            break
        candidates = current[None, :] + _NEIGHBOURS
        inside = np.all((candidates >= 0) & (candidates < shape[None, :]), axis=1)
        candidates = candidates[inside]
        t = times[tuple(candidates.T)]
        earlier = t < here
        if not np.any(earlier):
            break
        candidates, t = candidates[earlier], t[earlier]
        if rule == "max-distance":
            d = distance[tuple(candidates.T)]
            best = np.flatnonzero(d == d.max())
            choice = best[np.argmin(t[best])]
        else:
            slope = (t - here) / step_length[inside][earlier]
            choice = int(np.argmin(slope))
        current = candidates[choice]
        path.append(current.copy())
    return np.asarray(path)


def farthest_points(lumen: np.ndarray, distance: np.ndarray, geometry: ImageGeometry) -> tuple[np.ndarray, np.ndarray]:
    """The two geodesically farthest lumen voxels (two unit-speed fast-marching sweeps).

    The first sweep starts at the most central voxel; its farthest voxel starts the second
    sweep, whose farthest voxel is the other end.
    """
    centre = np.unravel_index(int(np.argmax(distance)), distance.shape)
    speed = (np.asarray(lumen) != 0).astype(np.float32)  # unit speed: arrival time = geodesic distance
    first = farthest_reached(arrival_times(speed, geometry, [centre]))
    second = farthest_reached(arrival_times(speed, geometry, [first]))
    return np.asarray(first), np.asarray(second)


APPENDAGE_RADIUS_FRACTION = 0.5  # an end narrower than this share of the path's median radius is an appendage


def automatic_endpoints(
    lumen: np.ndarray, geometry: ImageGeometry, *, speed_power: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """The colon's two ends, as voxels ``[z, y, x]``, for a user to check: where its wide lumen ends.

    The two lumen voxels farthest apart in the centreline's own fast-marching time (speed: the
    distance map to ``speed_power``) are the ends of its longest channel: unlike unit speed, this
    does not take a short cut through a narrow contact between two stretches. Each end is then
    moved back along the minimal path between them to the first voxel whose lumen radius is half
    the path's median radius, so that a narrow appendage (the appendix, the anal canal) does not
    hold the marker; the centreline is continued to the end walls from there anyway.
    """
    lumen = np.asarray(lumen) != 0
    distance = distance_map(lumen, geometry)
    centre = np.unravel_index(int(np.argmax(distance)), distance.shape)
    speed = speed_term(lumen, distance, speed_power)
    first = farthest_reached(arrival_times(speed, geometry, [centre]))
    second = farthest_reached(arrival_times(speed, geometry, [first]))
    path = open_path(lumen, distance, geometry, first, second, speed_power=speed_power)
    radius = distance[tuple(path.T)]
    wide = np.flatnonzero(radius >= APPENDAGE_RADIUS_FRACTION * float(np.median(radius)))
    if not len(wide):
        return np.asarray(first), np.asarray(second)
    return path[wide[0]], path[wide[-1]]


GEODESIC_MAX_VOXELS = 200_000  # lumen voxels of the grid the geodesic diameter is measured on (at most)


def geodesic_diameter_mm(lumen: np.ndarray, geometry: ImageGeometry) -> float:
    """The lumen's longest geodesic (mm): two unit-speed sweeps, on a coarser grid for a large lumen.

    The centreline of a whole colon is about this long; one much shorter follows only part of it.
    """
    lumen = np.asarray(lumen) != 0
    factor = 1
    while np.count_nonzero(lumen) / factor**3 > GEODESIC_MAX_VOXELS:
        factor *= 2
    if factor > 1:
        lumen, geometry = downsample_mask(lumen, geometry, factor=factor, pad=1)
        lumen = lumen != 0
    if not lumen.any():
        return 0.0
    centre = np.unravel_index(int(np.argmax(distance_map(lumen, geometry))), lumen.shape)
    speed = lumen.astype(np.float32)
    first = farthest_reached(arrival_times(speed, geometry, [centre]))
    times = arrival_times(speed, geometry, [first])
    return float(times[farthest_reached(times)])


def farthest_reached(times: np.ndarray) -> tuple[int, ...]:
    """The voxel reached last (largest arrival time below :data:`UNREACHED`)."""
    reached = np.where(times < UNREACHED, times, -1.0)
    return np.unravel_index(int(np.argmax(reached)), times.shape)


def speed_term(lumen: np.ndarray, distance: np.ndarray, power: float = 2.0) -> np.ndarray:
    """Fast-marching speed: the distance map raised to ``power`` inside the lumen, 0 outside.

    With power 1 a minimal path may cut through a narrow contact between two colon segments;
    squaring the distance makes narrow passages four times slower and keeps the path in the
    lumen's wide channel (on the real colon in ``shared/data`` it is the difference between a
    path 10 mm and 1.5 mm from the reference midline on average).
    """
    speed = np.power(distance, power, dtype=np.float32)
    lumen = np.asarray(lumen)
    speed *= lumen if lumen.dtype == bool else lumen != 0  # (in place: no float64 grid from np.where)
    return speed


def open_path(
    lumen: np.ndarray,
    distance: np.ndarray,
    geometry: ImageGeometry,
    rectum_zyx,
    caecum_zyx,
    *,
    rule: str = "max-distance",
    speed_power: float = 2.0,
) -> np.ndarray:
    """Voxel centreline from rectum to caecum: fast marching from the rectum, back propagation from the caecum.

    Returns ``(K, 3)`` voxel indices ordered rectum first.
    """
    speed = speed_term(lumen, distance, speed_power)
    times = arrival_times(speed, geometry, [rectum_zyx])
    path = back_propagate(times, distance, caecum_zyx, rule=rule, spacing_zyx=geometry.spacing_zyx)
    return path[::-1]


def closed_loop_path(
    lumen: np.ndarray,
    distance: np.ndarray,
    geometry: ImageGeometry,
    *,
    rule: str = "max-distance",
    speed_power: float = 2.0,
) -> np.ndarray:
    """Voxel centreline of a closed (ring-shaped) lumen, found without endpoints.

    The most central voxel A lies on the medial ridge. A first sweep from A gives the heading
    there (from the path back into A). A thin slab through A, normal to that heading, is then
    blocked, and a sweep from just one side of the slab has to travel all the way round the
    loop to reach the other side; back propagation from there traces the whole loop on the
    ridge, and the spline closes the slab's gap.
    """
    speed = speed_term(lumen, distance, speed_power)
    start = np.asarray(np.unravel_index(int(np.argmax(distance)), distance.shape))
    times = arrival_times(speed, geometry, [start])
    approach = back_propagate(times, distance, farthest_reached(times), rule=rule, spacing_zyx=geometry.spacing_zyx)
    if len(approach) < 8:
        msg = "the lumen is too small to hold a closed centreline"
        raise InputError(msg)
    centre = geometry.zyx_to_lps(start[None, :])[0]
    tail = geometry.zyx_to_lps(approach[-8:])
    heading = tail[-1] - tail[0]
    heading /= np.linalg.norm(heading)
    thickness = 1.5 * max(geometry.spacing)  # no 26-neighbour step can jump a slab this thick
    lumen_zyx = np.argwhere(lumen)
    offset = geometry.zyx_to_lps(lumen_zyx) - centre
    along = offset @ heading
    across = np.linalg.norm(offset - along[:, None] * heading[None, :], axis=1)
    reach = 2.0 * float(distance[tuple(start)]) + 2.0 * max(geometry.spacing)
    slab = (np.abs(along) <= thickness) & (across <= reach)
    blocked = speed.copy()
    blocked[tuple(lumen_zyx[slab].T)] = 0.0
    # seeds on the ridge just either side of the slab, one step beyond it along the heading
    step = 2.0 * thickness
    sides = []
    for sign in (-1.0, 1.0):
        target = geometry.lps_to_zyx((centre + sign * step * heading)[None, :])[0]
        near = np.linalg.norm((lumen_zyx - target) * np.asarray(geometry.spacing_zyx), axis=1)
        candidates = np.flatnonzero((near < 2.0 * max(geometry.spacing)) & ~slab & (sign * along > 0))
        if candidates.size == 0:
            msg = "--closed was given but the lumen is too thin to cut for a closed centreline"
            raise InputError(msg)
        sides.append(lumen_zyx[candidates[np.argmax(distance[tuple(lumen_zyx[candidates].T)])]])
    times_blocked = arrival_times(blocked, geometry, [sides[0]])
    if times_blocked[tuple(sides[1])] >= UNREACHED:
        msg = "--closed was given but the lumen is not a loop (one cross-section cuts it in two)"
        raise InputError(msg)
    return back_propagate(times_blocked, distance, sides[1], rule=rule, spacing_zyx=geometry.spacing_zyx)


def recentre(
    path_lps: np.ndarray,
    distance: np.ndarray,
    geometry: ImageGeometry,
    *,
    iterations: int = 8,
    heading_window_mm: float = 10.0,
) -> np.ndarray:
    """Move each point of a voxel path onto the ridge of the distance map, within its normal plane.

    A minimal path of cost ``1 / D^p`` cuts the inside of bends (on a half-turn of radius 9.5 mm
    in an 8 mm tube it runs 0.15 mm inside, 0.5 mm short over the turn); the ridge of ``D`` is
    the medial axis. Each iteration steps one voxel times the central-difference gradient of the
    trilinearly interpolated ``D`` (step one voxel), projected on the plane normal to the
    smoothed heading: a point on the ridge stays, one beside it moves onto it.

    Parameters
    ----------
    path_lps
        ``(N, 3)`` points (LPS mm), in order.
    distance
        The Euclidean distance map (mm) on ``geometry``'s grid.
    geometry
        The grid of ``distance``.
    iterations
        Gradient steps.
    heading_window_mm
        Moving-average window of the path used for the headings.

    Returns
    -------
    numpy.ndarray
        The recentred path; its end points stay put.
    """
    points = np.asarray(path_lps, dtype=float)
    if len(points) < 3:
        return points.copy()
    step = min(geometry.spacing)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    window = max(round(heading_window_mm / max(arc[-1] / max(len(points) - 1, 1), 1e-9)), 1)
    heading = np.gradient(moving_average(points, window, closed=False), axis=0)
    heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-12)
    offsets = step * np.eye(3)

    def sample(positions: np.ndarray) -> np.ndarray:
        return ndimage.map_coordinates(distance, geometry.lps_to_zyx(positions).T, order=1, mode="nearest")

    moved = points.copy()
    for _ in range(iterations):
        gradient = np.stack(
            [(sample(moved + offsets[k]) - sample(moved - offsets[k])) / (2.0 * step) for k in range(3)], axis=1
        )
        gradient -= np.sum(gradient * heading, axis=1, keepdims=True) * heading
        length = np.linalg.norm(gradient, axis=1, keepdims=True)
        moved += step * gradient / np.maximum(length, 1.0)  # at most one voxel a step
        moved[[0, -1]] = points[[0, -1]]
    return moved


def extend_to_walls(
    path_lps: np.ndarray,
    distance: np.ndarray,
    geometry: ImageGeometry,
    *,
    lookback_mm: float = 10.0,
    reach_factor: float = 1.5,
) -> tuple[np.ndarray, float, float]:
    """Continue an open centreline straight ahead from each end until it nears the lumen wall.

    The paper's centreline stops at the rectum and caecum points, so every surface voxel of the
    end caps corresponds to the same end point: the caps get one V and a fan of U (the
    "artefacts at the rectum and caecum"). Extending the line along its end heading, up to
    one voxel from the wall and at most ``reach_factor`` times the lumen radius at the end,
    lets the correspondences spread over the caps.

    Returns
    -------
    path, head_mm, tail_mm
        The extended path (LPS) and the lengths added before the first and after the last point.
    """
    step = 0.5 * min(geometry.spacing)
    clearance = max(geometry.spacing)
    shape = np.asarray(distance.shape)

    def ahead(points: np.ndarray) -> np.ndarray:
        end = points[-1]
        travelled = np.cumsum(np.linalg.norm(np.diff(points[::-1], axis=0), axis=1))
        back = points[::-1][min(int(np.searchsorted(travelled, lookback_mm)) + 1, len(points) - 1)]
        direction = end - back
        if np.linalg.norm(direction) < 1e-9:
            return np.zeros((0, 3))
        direction /= np.linalg.norm(direction)
        end_voxel = np.rint(geometry.lps_to_zyx(end[None, :])[0]).astype(int)
        limit = reach_factor * float(distance[tuple(np.clip(end_voxel, 0, shape - 1))]) + clearance
        added = []
        for k in range(1, int(limit / step) + 1):
            position = end + k * step * direction
            voxel = np.rint(geometry.lps_to_zyx(position[None, :])[0]).astype(int)
            if np.any(voxel < 0) or np.any(voxel >= shape) or distance[tuple(voxel)] < clearance:
                break
            added.append(position)
        return np.asarray(added).reshape(-1, 3)

    if len(path_lps) < 3:
        return path_lps, 0.0, 0.0
    head = ahead(path_lps[::-1])[::-1]
    tail = ahead(path_lps)
    return np.vstack([head, path_lps, tail]), len(head) * step, len(tail) * step


# --- curve stage -------------------------------------------------------------------------------
def _resample_polyline(points: np.ndarray, step: float, *, closed: bool) -> np.ndarray:
    """Points every ``step`` mm along a polyline (closed: without repeating the first point)."""
    pts = np.vstack([points, points[:1]]) if closed else points
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    pts = pts[keep]
    arc = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    if arc[-1] <= 0:
        return points[:1].copy()
    count = max(round(arc[-1] / step), 1)
    targets = np.linspace(0.0, arc[-1], count + (0 if closed else 1), endpoint=not closed)
    return np.stack([np.interp(targets, arc, pts[:, k]) for k in range(3)], axis=1)


def moving_average(points: np.ndarray, window: int, *, closed: bool) -> np.ndarray:
    """Centred moving average over ``window`` samples.

    Open curves shrink the window symmetrically towards the ends, so the end points stay put.
    """
    half = max(int(window) // 2, 0)
    if half == 0 or len(points) < 3:
        return points.copy()
    if closed:
        padded = np.vstack([points[-half:], points, points[:half]])
        kernel = np.ones(2 * half + 1) / (2 * half + 1)
        return np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(3)], axis=1)
    cumulative = np.vstack([np.zeros((1, 3)), np.cumsum(points, axis=0)])
    index = np.arange(len(points))
    reach = np.minimum(np.minimum(index, len(points) - 1 - index), half)
    return (cumulative[index + reach + 1] - cumulative[index - reach]) / (2 * reach + 1)[:, None]


def rotation_minimising_up(
    points: np.ndarray, heading: np.ndarray, up0: np.ndarray, *, closed: bool
) -> tuple[np.ndarray, float]:
    """Transport ``up0`` along the curve without twist (double reflection, Wang et al. 2008).

    For a closed curve the holonomy (the angle by which the transported vector comes back
    rotated) is spread linearly along the loop, so the frame is continuous all the way round.

    Returns
    -------
    up, holonomy
        ``(N, 3)`` unit up-vectors perpendicular to ``heading`` and the holonomy in radians (0
        for open curves).
    """
    count = len(points)
    up = np.empty((count, 3))
    r = up0 - np.dot(up0, heading[0]) * heading[0]
    r /= np.linalg.norm(r)
    up[0] = r
    for i in range(count - 1 + int(closed)):
        j = (i + 1) % count
        v1 = points[j] - points[i]
        c1 = float(v1 @ v1)
        if c1 < 1e-18:
            nxt = r
        else:
            r_l = r - (2.0 / c1) * float(v1 @ r) * v1
            t_l = heading[i] - (2.0 / c1) * float(v1 @ heading[i]) * v1
            v2 = heading[j] - t_l
            c2 = float(v2 @ v2)
            nxt = r_l if c2 < 1e-18 else r_l - (2.0 / c2) * float(v2 @ r_l) * v2
        nxt = nxt - float(nxt @ heading[j]) * heading[j]
        nxt /= np.linalg.norm(nxt)
        if j == 0:
            break
        up[j] = nxt
        r = nxt
    holonomy = 0.0
    if closed:
        # signed angle from the starting up-vector to the one transported once round the loop
        holonomy = float(np.arctan2(np.cross(up[0], nxt) @ heading[0], up[0] @ nxt))
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        total = arc[-1] + np.linalg.norm(points[0] - points[-1])
        up = _rotate_about(up, heading, -holonomy * arc / total)
    return up, holonomy


def _rotate_about(vectors: np.ndarray, axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of each vector about its (unit) axis by its angle."""
    cos, sin = np.cos(angles)[:, None], np.sin(angles)[:, None]
    dot = np.sum(axes * vectors, axis=1, keepdims=True)
    return vectors * cos + np.cross(axes, vectors) * sin + axes * dot * (1.0 - cos)


def initial_up(heading0: np.ndarray) -> np.ndarray:
    """Patient anterior projected onto the plane normal to the heading (superior if nearly parallel)."""
    for reference in (ANTERIOR_LPS, SUPERIOR_LPS):
        projected = reference - (reference @ heading0) * heading0
        if np.linalg.norm(projected) > 0.2:  # heading within ~11.5 degrees of the reference: ill-posed
            return projected / np.linalg.norm(projected)
    msg = "cannot build an up-vector"  # unreachable: anterior and superior are orthogonal
    raise RuntimeError(msg)


@dataclass
class Centreline:
    """The centreline spline ``f_c`` sampled uniformly in arc length, with its frame.

    Attributes
    ----------
    points
        ``(N, 3)`` LPS samples; open curves run from the rectum (s = 0) to the caecum (s = L);
        closed loops do not repeat the first sample.
    arc_length
        ``(N,)`` arc length of each sample in mm.
    heading
        ``(N, 3)`` unit tangents (Z hat of eq. 9-10).
    up
        ``(N, 3)`` unit up-vectors (Y hat), perpendicular to ``heading``, twist-free.
    closed
        Whether the curve is a loop.
    length
        Total length L in mm (for a loop, including the closing segment).
    holonomy
        Angle (radians) spread along a closed loop to make ``up`` continuous.
    """

    points: np.ndarray
    arc_length: np.ndarray
    heading: np.ndarray
    up: np.ndarray
    closed: bool
    length: float
    holonomy: float = 0.0

    def __post_init__(self) -> None:
        self._tree = cKDTree(self.points)

    @property
    def v(self) -> np.ndarray:
        """Normalised arc length V of each sample."""
        return self.arc_length / self.length

    @property
    def step(self) -> float:
        return self.length / (len(self.points) if self.closed else len(self.points) - 1)

    def nearest_sample(self, points) -> np.ndarray:
        """Index of the sample of ``f_c`` nearest to each of ``points``."""
        _, nearest = self._tree.query(np.asarray(points, dtype=float).reshape(-1, 3), workers=-1)
        return nearest

    def locate(self, points) -> np.ndarray:
        """Arc length (mm) of the closest point of ``f_c`` to each of ``points`` (eq. 7-8).

        Large sets are located in fixed blocks on the worker threads (every point on its own:
        the same digits however they are split).
        """
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        block = LOCATE_BLOCK_POINTS
        if len(points) <= block:  # (a few points: the tree's worker threads would cost more than they save)
            return self._locate(points, workers=-1 if len(points) > LOCATE_ALONE_POINTS else 1)
        with Threads(worker_threads()) as threads:
            parts = threads.map(lambda k: self._locate(points[k * block : (k + 1) * block], workers=1),
                                -(-len(points) // block))  # fmt: skip
        return np.concatenate(parts)

    def _locate(self, points: np.ndarray, *, workers: int = -1) -> np.ndarray:
        _, nearest = self._tree.query(points, workers=workers)
        count = len(self.points)
        best_s = self.arc_length[nearest].copy()
        best_d = np.full(len(points), np.inf)
        for shift in (-1, 0):  # segments (nearest-1, nearest) and (nearest, nearest+1)
            a = nearest + shift
            b = a + 1
            if self.closed:
                a, b = a % count, b % count
                valid = np.ones(len(points), dtype=bool)
            else:
                valid = (a >= 0) & (b < count)
                a, b = np.clip(a, 0, count - 1), np.clip(b, 0, count - 1)
            segment = self.points[b] - self.points[a]
            denom = np.maximum(np.sum(segment * segment, axis=1), 1e-18)
            t = np.clip(np.sum((points - self.points[a]) * segment, axis=1) / denom, 0.0, 1.0)
            foot = self.points[a] + t[:, None] * segment
            d = np.linalg.norm(points - foot, axis=1)
            s = self.arc_length[a] + t * self.step
            better = valid & (d < best_d)
            best_d[better] = d[better]
            best_s[better] = s[better]
        return np.mod(best_s, self.length) if self.closed else np.clip(best_s, 0.0, self.length)

    def frame_at(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, heading and up-vector of ``f_c`` at arc lengths ``s`` (linear between samples)."""
        s = np.asarray(s, dtype=float).reshape(-1)
        count = len(self.points)
        x = s / self.step
        if self.closed:
            x = np.mod(x, count)
            i = np.floor(x).astype(np.int64) % count
            j = (i + 1) % count
        else:
            x = np.clip(x, 0.0, count - 1)
            i = np.minimum(np.floor(x).astype(np.int64), count - 2)
            j = i + 1
        t = (x - np.floor(x))[:, None] if self.closed else (x - i)[:, None]
        position = (1 - t) * self.points[i] + t * self.points[j]
        heading = (1 - t) * self.heading[i] + t * self.heading[j]
        heading /= np.linalg.norm(heading, axis=1, keepdims=True)
        up = (1 - t) * self.up[i] + t * self.up[j]
        up -= np.sum(up * heading, axis=1, keepdims=True) * heading
        up /= np.linalg.norm(up, axis=1, keepdims=True)
        return position, heading, up

    def to_polydata(self) -> vtk.vtkPolyData:
        """The spline as a polyline with point arrays ``ArcLength`` (mm), ``V``, ``Heading``, ``Up``."""
        polydata = vtk.vtkPolyData()
        points = vtk.vtkPoints()
        points.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(self.points), deep=True))
        polydata.SetPoints(points)
        ids = list(range(len(self.points))) + ([0] if self.closed else [])
        line = vtk.vtkPolyLine()
        line.GetPointIds().SetNumberOfIds(len(ids))
        for k, index in enumerate(ids):
            line.GetPointIds().SetId(k, index)
        cells = vtk.vtkCellArray()
        cells.InsertNextCell(line)
        polydata.SetLines(cells)
        for name, values in (("ArcLength", self.arc_length), ("V", self.v), ("Heading", self.heading), ("Up", self.up)):
            array = numpy_support.numpy_to_vtk(np.ascontiguousarray(values, dtype=float), deep=True)
            array.SetName(name)
            polydata.GetPointData().AddArray(array)
        return polydata


def _orient_loop(points: np.ndarray) -> np.ndarray:
    """Run a loop counter-clockwise seen from superior (else from anterior, else from the left)."""
    area = 0.5 * np.sum(np.cross(points, np.roll(points, -1, axis=0)), axis=0)
    scale = np.linalg.norm(area)
    for axis, sign in ((2, 1.0), (1, -1.0), (0, 1.0)):
        if abs(area[axis]) > 0.05 * scale:
            return points if sign * area[axis] > 0 else points[::-1].copy()
    return points


def build_centreline(
    path_lps: np.ndarray,
    *,
    closed: bool = False,
    smoothing_window_mm: float = 10.0,
    control_spacing_mm: float = 5.0,
    sample_spacing_mm: float = 0.25,
    start_lps=None,
) -> Centreline:
    """Moving average, Catmull-Rom spline and rotation-minimising frame of a voxel path.

    Parameters
    ----------
    path_lps
        ``(K, 3)`` centreline voxel centres in LPS mm, rectum first (any order for loops).
    closed
        Build a closed loop.
    smoothing_window_mm
        Length of the moving-average window.
    control_spacing_mm
        Spacing of the spline's control points taken from the smoothed path.
    sample_spacing_mm
        Arc-length spacing of the returned samples.
    start_lps
        For loops: V = 0 is placed at the loop point nearest to this (default: the most inferior).

    Returns
    -------
    Centreline

    Examples
    --------
    >>> import numpy as np
    >>> t = np.linspace(0, 1, 200)[:, None]
    >>> c = build_centreline(np.hstack([t * 100, 0 * t, 0 * t]))
    >>> round(c.length, 3)
    100.0
    """
    path_lps = np.asarray(path_lps, dtype=float)
    if len(path_lps) < 2:
        msg = "the centreline path has fewer than two points"
        raise InputError(msg)
    resample_step = 0.5
    uniform = _resample_polyline(path_lps, resample_step, closed=closed)
    window = round(smoothing_window_mm / resample_step)
    smoothed = moving_average(uniform, window, closed=closed)
    # twicing: add back the smoothed residual, which cancels the moving average's pull towards the
    # inside of bends (a 10 mm window shortens a half-turn of radius 9.5 mm by 1.7 mm) and keeps
    # the voxel staircase smoothed away
    smoothed = smoothed + moving_average(uniform - smoothed, window, closed=closed)
    control = _resample_polyline(smoothed, control_spacing_mm, closed=closed)
    if closed:
        control = _orient_loop(control)
    if len(control) < (4 if closed else 2):
        control = smoothed if len(smoothed) >= 2 else path_lps

    spline = vtk.vtkParametricSpline()
    for setter in (spline.SetXSpline, spline.SetYSpline, spline.SetZSpline):
        piece = vtk.vtkKochanekSpline()  # tension = bias = continuity = 0: Catmull-Rom
        setter(piece)
    vtk_points = vtk.vtkPoints()
    vtk_points.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(control), deep=True))
    spline.SetPoints(vtk_points)
    spline.SetParameterizeByLength(1)
    spline.SetClosed(int(closed))
    source = vtk.vtkParametricFunctionSource()
    source.SetParametricFunction(spline)
    rough_length = float(np.sum(np.linalg.norm(np.diff(control, axis=0), axis=1)))
    source.SetUResolution(max(int(rough_length / (0.1 * sample_spacing_mm)), 16))
    source.Update()
    dense = numpy_support.vtk_to_numpy(source.GetOutput().GetPoints().GetData()).astype(float)
    if closed and np.linalg.norm(dense[-1] - dense[0]) < 1e-6:
        dense = dense[:-1]
    if closed:
        start = dense[np.argmin(dense[:, 2])] if start_lps is None else np.asarray(start_lps, dtype=float)
        dense = np.roll(dense, -int(np.argmin(np.linalg.norm(dense - start, axis=1))), axis=0)
    samples = _resample_polyline(dense, sample_spacing_mm, closed=closed)
    if closed:
        length = float(np.sum(np.linalg.norm(np.diff(np.vstack([dense, dense[:1]]), axis=0), axis=1)))
        arc = np.arange(len(samples)) * (length / len(samples))
        heading = np.roll(samples, -1, axis=0) - np.roll(samples, 1, axis=0)
    else:
        length = float(np.sum(np.linalg.norm(np.diff(dense, axis=0), axis=1)))
        arc = np.linspace(0.0, length, len(samples))
        heading = np.gradient(samples, axis=0)
    heading /= np.linalg.norm(heading, axis=1, keepdims=True)
    up, holonomy = rotation_minimising_up(samples, heading, initial_up(heading[0]), closed=closed)
    return Centreline(samples, arc, heading, up, closed, length, holonomy)
