"""A colon with every kind of handle a real segmentation carries, and where each one is.

:func:`handles_phantom` lays a tube of colon calibre in two stacked serpentines (limbs along x,
thin walls between neighbouring limbs and between the two layers), with haustral folds, and then
adds, at known places along it:

- ``strand``: tissue strands 1-3 voxels thick across the lumen (background bars, wall to wall);
- ``fold_hole``: holes through haustral folds (lumen channels through the fold's ridge);
- ``pinhole``: pinholes through the thin wall of a hairpin bend, between two adjacent stretches;
- ``contact``: short lumen bridges through the wall between the layers, joining stretches far
  apart along the colon.

Each is one handle of the mask (the genus before any repair is their number). The walls between
limbs are two voxels thick, so the mask's contour on a grid twice as coarse joins the limbs: a
surface whose coarse contour changes its topology.
"""

from __future__ import annotations

import numpy as np

from ..geometry import ImageGeometry
from .phantoms import Phantom, _open_tube, grid_around

__all__ = ["handles_phantom"]

KINDS = ("strand", "fold_hole", "pinhole", "contact")


def _serpentine(radius_mm: float, limb_mm: float, limbs: int, wall_mm: float, layer_wall_mm: float, step: float):
    """Dense centreline of two stacked serpentines of ``limbs`` limbs each, and each sample's limb (-1 on bends)."""
    pitch, lift = 2.0 * radius_mm + wall_mm, 2.0 * radius_mm + layer_wall_mm
    pieces, limb_of = [], []

    def straight(start, end, index):
        n = max(int(np.ceil(np.linalg.norm(end - start) / step)), 1)
        pieces.append(start + (end - start) * (np.arange(n) / n)[:, None])
        limb_of.append(np.full(n, index))

    def arc(centre, first, second, normal):  # half circle from centre + first round to centre + second
        n = max(int(np.ceil(np.pi * np.linalg.norm(first) / step)), 2)
        angle = np.arange(n) / n * np.pi
        pieces.append(centre + np.cos(angle)[:, None] * first + np.sin(angle)[:, None] * np.cross(normal, first))
        limb_of.append(np.full(n, -1))

    index = 0
    for layer in range(2):
        z = layer * lift
        rows = range(limbs) if layer == 0 else range(limbs - 1, -1, -1)
        for k, row in enumerate(rows):
            forward = (index % 2) == 0
            x0, x1 = (0.0, limb_mm) if forward else (limb_mm, 0.0)
            straight(np.array([x0, row * pitch, z]), np.array([x1, row * pitch, z]), index)
            index += 1
            last = k == limbs - 1
            if last and layer == 1:
                pieces.append(np.array([[x1, row * pitch, z]]))
                limb_of.append(np.array([index - 1]))
                break
            if last:  # up to the second layer, round the end of the limb
                centre = np.array([x1, row * pitch, z + 0.5 * lift])
                arc(centre, np.array([0.0, 0.0, -0.5 * lift]), np.array([0.0, 0.0, 0.5 * lift]),
                    np.array([0.0, -1.0 if forward else 1.0, 0.0]))  # fmt: skip
            else:
                side = 1.0 if layer == 0 else -1.0
                centre = np.array([x1, (row + 0.5 * side) * pitch, z])
                arc(centre, np.array([0.0, -0.5 * side * pitch, 0.0]), np.array([0.0, 0.5 * side * pitch, 0.0]),
                    np.array([0.0, 0.0, (1.0 if forward else -1.0) * side]))  # fmt: skip
    return np.concatenate(pieces), np.concatenate(limb_of), pitch, lift


def _near_segment(geometry: ImageGeometry, a: np.ndarray, b: np.ndarray, radius: float) -> tuple:
    """The voxels whose centres lie within ``radius`` of the segment ``a b`` (LPS mm), as zyx index arrays."""
    corners = geometry.lps_to_zyx(np.array([a, b]))
    reach = radius / np.asarray(geometry.spacing_zyx) + 1
    lower = np.maximum(np.floor(corners.min(axis=0) - reach).astype(int), 0)
    upper = np.minimum(np.ceil(corners.max(axis=0) + reach).astype(int) + 1, geometry.shape)
    grid = np.stack(np.meshgrid(*[np.arange(lo, hi) for lo, hi in zip(lower, upper)], indexing="ij"), -1).reshape(-1, 3)
    p = geometry.zyx_to_lps(grid)
    direction = b - a
    t = np.clip((p - a) @ direction / max(float(direction @ direction), 1e-12), 0.0, 1.0)
    near = np.linalg.norm(p - (a + t[:, None] * direction), axis=1) < radius
    return tuple(grid[near].T)


def handles_phantom(
    *,
    spacing=(0.8, 0.8, 0.7),
    radius_mm: float = 8.0,
    limb_mm: float = 90.0,
    limbs: int = 3,
    per_kind: int = 4,
    fold_period_mm: float = 14.0,
    fold_depth: float = 0.45,
    seed: int = 0,
) -> Phantom:
    """A two-layer serpentine colon with ``per_kind`` handles of each kind in :data:`KINDS`.

    With ``radius_mm=19, limb_mm=240, limbs=5, per_kind=24`` it is about 2.5 m long and holds about
    8 million lumen voxels at 0.8 x 0.8 x 0.7 mm (the benchmark's); the defaults make a small one.

    The truth adds ``handles``: for each, ``kind``, ``position_lps`` and ``s_mm`` (the arc length
    of the truth centreline there; a pinhole's or contact's two).

    Examples
    --------
    >>> p = handles_phantom(spacing=(1.0, 1.0, 1.0), per_kind=1, limbs=2, limb_mm=60.0)
    >>> sorted({h["kind"] for h in p.truth["handles"]})
    ['contact', 'fold_hole', 'pinhole', 'strand']
    """
    rng = np.random.default_rng(seed)
    wall = 2.0 * max(spacing)  # two voxels: the coarse contour joins the limbs
    layer_wall = 2.0 * wall + 1.0
    points, limb_of, pitch, lift = _serpentine(radius_mm, limb_mm, limbs, wall, layer_wall, 0.05)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    # folds on the limbs only, clear of the bends; a fold is a narrow ring ridge
    along = points[:, 0]
    clear = (limb_of >= 0) & (along > radius_mm + 6.0) & (along < limb_mm - radius_mm - 6.0)
    phase = np.mod(arc, fold_period_mm) / fold_period_mm
    ridge = np.exp(-0.5 * ((phase - 0.5) * fold_period_mm / 0.9) ** 2) * clear
    radius = radius_mm * (1.0 - fold_depth * ridge)
    geometry = grid_around(points, radius_mm + 4.0, spacing)
    phantom = _open_tube(points, radius, geometry, "handles")
    mask = phantom.mask
    fold_s = arc[clear][np.flatnonzero(np.diff(np.floor(arc[clear] / fold_period_mm - 0.5)) != 0) + 1]
    handles = []
    tangent_of = np.gradient(points, axis=0)
    tangent_of /= np.linalg.norm(tangent_of, axis=1, keepdims=True)
    slots = _slots(arc, limb_of, points, radius_mm, limb_mm, fold_period_mm, fold_s, per_kind, limbs, rng)
    for s in slots["strand"]:
        i = int(np.searchsorted(arc, s))
        centre, tangent = points[i], tangent_of[i]
        across = np.array([0.0, 0.0, 1.0]) - tangent[2] * tangent
        across /= np.linalg.norm(across)
        side = np.cross(tangent, across)
        offset = rng.uniform(-0.4, 0.4) * radius_mm
        chord = np.sqrt(radius_mm**2 - offset**2) + 0.4
        thickness = 0.55 + 0.3 * rng.integers(0, 3)  # 1 to 3 voxels across
        mid = centre + offset * side
        mask[_near_segment(geometry, mid - chord * across, mid + chord * across, thickness)] = 0
        handles.append({"kind": "strand", "position_lps": mid.tolist(), "s_mm": [float(s)]})
    for s in slots["fold_hole"]:
        i = int(np.searchsorted(arc, s))
        centre, tangent = points[i], tangent_of[i]
        angle = rng.uniform(0.0, 2.0 * np.pi)
        across = np.array([0.0, np.cos(angle), np.sin(angle)])
        at = centre + (1.0 - 0.5 * fold_depth) * radius_mm * across
        width = 0.6 + 0.15 * rng.integers(0, 3)
        mask[_near_segment(geometry, at - 2.5 * tangent, at + 2.5 * tangent, width)] = 1
        handles.append({"kind": "fold_hole", "position_lps": at.tolist(), "s_mm": [float(s)]})
    for first, second, kind in slots["pinhole"] + slots["contact"]:
        a, b = points[int(np.searchsorted(arc, first))], points[int(np.searchsorted(arc, second))]
        direction = (b - a) / np.linalg.norm(b - a)
        shift = rng.uniform(-0.3, 0.3) * radius_mm * np.cross(direction, np.array([1.0, 0.0, 0.0]))
        start, end = a + (radius_mm - 1.0) * direction + shift, b - (radius_mm - 1.0) * direction + shift
        width = 0.6 + 0.15 * rng.integers(0, 3) if kind == "pinhole" else 1.0
        mask[_near_segment(geometry, start, end, width)] = 1
        handles.append(
            {"kind": kind, "position_lps": (0.5 * (start + end)).tolist(), "s_mm": [float(first), float(second)]}
        )
    bend = np.flatnonzero(np.diff(np.r_[False, limb_of < 0, False].astype(int)))
    bends = [[float(arc[a]), float(arc[b - 1])] for a, b in zip(bend[::2], bend[1::2])]
    phantom.truth.update(
        handles=handles, radius_mm_nominal=radius_mm, wall_mm=wall, layer_wall_mm=layer_wall,
        limb_pitch_mm=pitch, layer_pitch_mm=lift, bends_s_mm=bends,
    )  # fmt: skip
    return Phantom(mask, geometry, phantom.truth)


def _slots(arc, limb_of, points, radius_mm, limb_mm, period, fold_s, per_kind, limbs, rng) -> dict:
    """Where each kind goes: strands between folds, holes in folds, pinholes beside a hairpin bend
    (the facing point on the next limb), contacts between a limb and the one above it."""
    margin = radius_mm + 8.0
    straight = (limb_of >= 0) & (points[:, 0] > margin) & (points[:, 0] < limb_mm - margin)
    between = straight & (np.abs(np.mod(arc, period) - 0.0) < 1.0)  # half-way between two folds
    spots = arc[between]
    spots = spots[np.concatenate([[True], np.diff(spots) > 2.0])]
    chosen = rng.permutation(spots)
    strands = np.sort(chosen[:per_kind])
    contact_spots = chosen[per_kind:]
    holes = np.sort(rng.permutation(fold_s)[:per_kind])
    by_limb = {k: (arc[limb_of == k], points[limb_of == k]) for k in range(2 * limbs)}
    pinholes = []
    hairpins = [k for k in range(2 * limbs - 1) if k != limbs - 1]  # (not across the layers' bend)
    for j in range(per_kind):
        k = hairpins[j % len(hairpins)]
        s_k, p_k = by_limb[k]
        s_n, p_n = by_limb[k + 1]
        depth = 6.0 + 2.0 * ((j // len(hairpins)) % 3)  # mm into the limbs from the bend
        end = s_k[-1] - depth
        i = int(np.searchsorted(s_k, end))
        facing = int(np.argmin(np.linalg.norm(p_n - p_k[i], axis=1)))
        pinholes.append((float(s_k[i]), float(s_n[facing]), "pinhole"))
    contacts = []
    for s in contact_spots:
        if len(contacts) >= per_kind:
            break
        k = int(limb_of[int(np.searchsorted(arc, s))])
        if k >= limbs - 1:  # a first-layer limb, not the one the layers' bend joins
            continue
        s_up, p_up = by_limb[2 * limbs - 1 - k]
        p = points[int(np.searchsorted(arc, s))]
        facing = int(np.argmin(np.linalg.norm(p_up - p, axis=1)))
        if any(abs(s - c[0]) < 6.0 for c in contacts) or any(abs(s - x) < 6.0 for x in strands):
            continue
        contacts.append((float(s), float(s_up[facing]), "contact"))
    return {"strand": strands, "fold_hole": holes, "pinhole": pinholes, "contact": contacts}
