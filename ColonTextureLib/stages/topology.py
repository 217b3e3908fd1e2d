"""Handle repair: make the colon surface a closed genus-0 tube before it is meshed and textured.

Where two distant stretches of colon touch in the segmentation, the lumen has a handle, and no
map onto a cylinder can be continuous on it (V jumps by hundreds of millimetres across a few
edges). The paper is silent on this; the repair here cuts the thin layer of lumen voxels where
the walls touch:

1. **Contacts seen by the correspondence** (:func:`find_contacts`): two 26-neighbouring lumen
   voxels whose Laplace correspondences (eq. 4, solved at every voxel of R) lie far apart along
   the centreline, farther than ``max(radius_factor * local radius, min_jump_mm)``, belong to
   two stretches that touch. Both voxels are removed, which separates the stretches even in
   26-connectivity, so marching cubes cannot join them. The surface voxels of the cut lumen keep
   the correspondence already solved (no second Laplace solve).
2. **Contacts the centreline went through** (:func:`shortcut_cuts`): fast marching can take a
   short cut through a contact (then the correspondence sees no jump there, and the stretch
   bypassed looks like a pouch). Where the voxel centreline passes a neck much thinner than the
   lumen around it, the neck is removed for a trial; if rectum and caecum stay connected, the
   neck was a contact, not a collapsed segment: it stays cut and the centreline is traced again.

A cut never disconnects the rectum from the caecum (:func:`apply_cuts` refuses such a cut) and
every cut is recorded (LPS position, the two V values it separates, voxels removed). A closed
loop (the torus) keeps its one handle: the target genus is 1 there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.csgraph import connected_components

from ..arrays import Threads, dilate, erode, label_components, unique, worker_threads
from ..geometry import ImageGeometry

__all__ = [
    "CutResult",
    "Neck",
    "apply_cuts",
    "euler_characteristic",
    "find_contacts",
    "necks_along_path",
    "radius_profile",
    "repair_local_handles",
    "shortcut_cuts",
    "two_sides",
]

# the 13 offsets that visit every pair of 26-neighbours once
_FORWARD_OFFSETS = np.array(
    [(dz, dy, dx) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dz, dy, dx) > (0, 0, 0)]
)


def _steps(shape) -> tuple[np.ndarray, np.ndarray]:
    """Flat offsets of the 13 forward 26-neighbours, and of all 26."""
    forward = _FORWARD_OFFSETS @ np.array([shape[1] * shape[2], shape[2], 1])
    return forward, np.concatenate([forward, -forward])


@dataclass
class CutResult:
    """A lumen with cuts, and the record of each cut."""

    lumen: np.ndarray  # uint8, the component holding the endpoints
    cuts: list[dict] = field(default_factory=list)  # position_lps, s_mm (the two arc lengths), voxels, kind, flat
    detached_voxels: int = 0  # lumen voxels a cut separated from the endpoints' component (dropped)


def radius_profile(s_mm: np.ndarray, radius_mm: np.ndarray, length_mm: float, *, bin_mm: float = 5.0) -> np.ndarray:
    """Local lumen radius along the centreline: the median of ``radius_mm`` in bins of ``bin_mm`` of arc length.

    Parameters
    ----------
    s_mm, radius_mm
        Arc length of each surface voxel's correspondence and its distance from it.
    length_mm
        Centreline length.
    bin_mm
        Bin width along the centreline.

    Returns
    -------
    numpy.ndarray
        ``(K, 2)`` rows ``(bin centre, radius)``; empty bins take their neighbours' value.
    """
    edges = np.arange(0.0, length_mm + bin_mm, bin_mm)
    centres = 0.5 * (edges[:-1] + edges[1:])
    which = np.clip(np.searchsorted(edges, s_mm, side="right") - 1, 0, centres.size - 1)
    radius = np.full(centres.size, np.nan)
    order = np.argsort(which, kind="stable")
    bounds = np.searchsorted(which[order], np.arange(centres.size + 1))
    values = np.asarray(radius_mm)[order]
    for k in range(centres.size):
        if bounds[k + 1] > bounds[k]:
            radius[k] = np.median(values[bounds[k] : bounds[k + 1]])
    good = np.isfinite(radius)
    radius = np.interp(centres, centres[good], radius[good]) if good.any() else np.ones_like(centres)
    return np.stack([centres, radius], axis=1)


def find_contacts(
    shape,
    voxel_flat: np.ndarray,
    voxel_phi: np.ndarray,
    centreline,
    profile: np.ndarray,
    *,
    radius_factor: float = 3.0,
    min_jump_mm: float = 20.0,
    prefilter_mm: float = 2.0,
    index_of=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Lumen voxels whose 26-neighbours correspond to centreline points far apart along the centreline.

    Parameters
    ----------
    shape
        Grid shape ``[z, y, x]`` (the lumen must not touch its border).
    voxel_flat, voxel_phi
        Flat indices of the lumen voxels and their correspondences ``phi_0`` (``(N, 3)`` LPS mm;
        float32 or float64).
    centreline
        The :class:`~ColonTextureLib.stages.centreline.Centreline`.
    profile
        Local radius along the centreline (:func:`radius_profile`).
    radius_factor, min_jump_mm
        A pair is a contact when its arc lengths differ by more than
        ``max(radius_factor * r, min_jump_mm)``, ``r`` the larger local radius of the two.
    prefilter_mm
        Pairs whose correspondences are closer than this in space are not located on the
        centreline (neighbours within one stretch map a fraction of a millimetre apart).
    index_of
        ``index_of(flat)``: the position in ``voxel_flat`` of each grid voxel ``flat``, -1 where it
        is not one of them. By default a grid-sized lookup table is made; a caller that already
        numbers the voxels on the grid (the Laplace domain) passes its own and saves that memory.

    Returns
    -------
    flat, s_mm
        Sorted flat indices of the voxels to remove, and their correspondences' arc lengths.
    """
    voxel_flat = np.asarray(voxel_flat, dtype=np.int64)
    lookup = None
    if index_of is None:
        index_type = np.int32 if voxel_flat.size < np.iinfo(np.int32).max else np.int64
        lookup = np.full(int(np.prod(shape)), -1, dtype=index_type)
        lookup[voxel_flat] = np.arange(voxel_flat.size, dtype=index_type)
        index_of = lookup.__getitem__
    # one contiguous float32 array per axis: the (N, 3) gathers and the row norms were the cost
    components = [np.ascontiguousarray(voxel_phi[:, k], dtype=np.float32) for k in range(3)]
    limit = np.float32(prefilter_mm**2)
    forward, _ = _steps(shape)

    def pairs(k: int) -> tuple[np.ndarray, np.ndarray]:  # the neighbour pairs along step k that map apart
        other = index_of(voxel_flat + forward[k])
        # every voxel against its neighbour's position: -1 (no voxel there) reads the last voxel's
        # correspondence, a pair the mask below drops; one gather an axis instead of two, and the
        # same squares ((a - b)^2 and (b - a)^2 are equal in floating point)
        distance2 = np.zeros(other.size, dtype=np.float32)
        for values in components:
            difference = values[other]
            difference -= values
            difference *= difference
            distance2 += difference
        apart = distance2 > limit  # NaN (unresolved) never passes, as before
        apart &= other >= 0
        a = np.flatnonzero(apart)
        return a, other[a]

    with Threads(worker_threads()) as threads:  # the 13 steps side by side, gathered in order
        firsts, seconds = zip(*threads.map(pairs, len(forward)))
    lookup = index_of = None  # the grid-sized table, if made here
    a, b = np.concatenate(firsts), np.concatenate(seconds)
    involved = unique(np.concatenate([a, b]))  # (sorted: the pairs' places in it by binary search)
    s = np.full(involved.size, np.nan)
    finite = np.isfinite(voxel_phi[involved]).all(axis=1)
    s[finite] = centreline.locate(voxel_phi[involved[finite]].astype(float))
    a_at, b_at = np.searchsorted(involved, a), np.searchsorted(involved, b)
    jump = np.abs(s[a_at] - s[b_at])
    if centreline.closed:
        jump = np.minimum(jump, centreline.length - jump)
    local = np.maximum(
        np.interp(s[a_at], profile[:, 0], profile[:, 1]), np.interp(s[b_at], profile[:, 0], profile[:, 1])
    )
    contact = (jump > min_jump_mm) & (jump > radius_factor * local)
    chosen = unique(np.concatenate([a_at[contact], b_at[contact]]))  # places in involved
    flat = voxel_flat[involved[chosen]]
    order = np.argsort(flat)
    return flat[order], s[chosen][order]


def two_sides(s_mm: np.ndarray) -> list[float]:
    """The two arc lengths a cut separates: medians either side of the largest gap."""
    s = np.sort(s_mm[np.isfinite(s_mm)])
    if s.size < 2:
        return [float("nan"), float("nan")]
    gap = int(np.argmax(np.diff(s)))
    return [round(float(np.median(s[: gap + 1])), 2), round(float(np.median(s[gap + 1 :])), 2)]


def apply_cuts(
    lumen: np.ndarray,
    flat: np.ndarray,
    s_mm: np.ndarray,
    geometry: ImageGeometry,
    keep_connected: list,
    *,
    kind: str = "contact",
) -> CutResult:
    """Remove marked voxels, one cut (26-connected group) at a time where needed, never disconnecting the ends.

    All cuts are tried at once; if the voxels in ``keep_connected`` (rectum and caecum) end up in
    different components (6-connected, as the pipeline labels the lumen), the cuts are added one
    at a time and each that would disconnect them, with those already made, is refused. The
    component holding the ends is kept.

    Parameters
    ----------
    lumen
        ``[z, y, x]`` lumen mask.
    flat, s_mm
        Sorted flat indices of the voxels to remove and their arc lengths (NaN where unknown).
    geometry
        Grid of ``lumen``.
    keep_connected
        ``zyx`` voxels that must stay in one component (may be empty).
    kind
        Recorded with each cut (``contact`` or ``shortcut``).
    """
    inside = np.asarray(lumen) != 0
    shape = inside.shape
    flat = np.asarray(flat, dtype=np.int64)
    if flat.size == 0:
        return CutResult(inside.astype(np.uint8))
    _, steps = _steps(shape)
    neighbour = flat[:, None] + steps[None, :]
    position = np.minimum(np.searchsorted(flat, neighbour), flat.size - 1)
    hit = flat[position] == neighbour
    rows = np.repeat(np.arange(flat.size), steps.size)[hit.reshape(-1)]
    graph = sparse.coo_matrix(
        (np.ones(rows.size), (rows, position.reshape(-1)[hit.reshape(-1)])), shape=(flat.size,) * 2
    )
    count, group = connected_components(graph, directed=False)
    ends = [tuple(int(c) for c in v) for v in keep_connected]

    def without(accepted: np.ndarray) -> np.ndarray:
        out = inside.copy().reshape(-1)
        out[flat[accepted[group]]] = False
        return out.reshape(shape)

    def labelled(mask: np.ndarray) -> tuple[np.ndarray, bool]:
        labels, _ = label_components(mask)
        ids = {int(labels[e]) for e in ends}
        return labels, len(ids) > 1 or 0 in ids

    accepted = _removes_no_loop(inside, flat, group, count)  # (a cut that opens a tunnel adds a handle)
    adding = int(count - accepted.sum())
    labels, broken = labelled(without(accepted))
    if broken:  # add the cuts one at a time, each against those already made (two can split where one does not)
        allowed = accepted.copy()
        accepted[:] = False
        for k in np.flatnonzero(allowed):
            trial = accepted.copy()
            trial[k] = True
            if not labelled(without(trial))[1]:
                accepted = trial
        labels, _ = labelled(without(accepted))
    cut = without(accepted)
    if ends:
        keep = labels == labels[ends[0]]
    else:
        sizes = np.bincount(labels.reshape(-1))
        sizes[0] = 0
        keep = labels == int(np.argmax(sizes))
    cuts = []
    for k in np.flatnonzero(accepted):
        members = group == k
        zyx = np.stack(np.unravel_index(flat[members], shape), axis=1)
        centre = geometry.zyx_to_lps(zyx.mean(axis=0)[None, :])[0]
        cuts.append(
            {
                "kind": kind,
                "position_lps": [round(float(x), 2) for x in centre],
                "s_mm": two_sides(np.asarray(s_mm)[members]),
                "voxels": int(members.sum()),
                "flat": flat[members],
            }
        )
    refused = int(count - accepted.sum()) - adding
    if refused:
        cuts.append({"kind": kind, "refused": refused, "reason": "it would disconnect the rectum from the caecum"})
    if adding:
        cuts.append({"kind": kind, "left": adding, "reason": "it would open a tunnel (add a handle), not remove one"})
    return CutResult(keep.astype(np.uint8), cuts, int(np.count_nonzero(cut & ~keep)))


def _removes_no_loop(inside: np.ndarray, flat: np.ndarray, group: np.ndarray, count: int) -> np.ndarray:
    """Which cut groups keep or lower the genus: removing a group whose Euler characteristic falls
    (counted in its box) opens a tunnel through the lumen, as a watershed of the correspondence
    inside a tight bend can, where no stretches touch."""
    zyx = np.stack(np.unravel_index(flat, inside.shape), axis=1)
    order = np.argsort(group, kind="stable")
    starts = np.searchsorted(group[order], np.arange(count + 1))
    keep = np.ones(count, dtype=bool)
    for k in range(count):
        members = zyx[order[starts[k] : starts[k + 1]]]
        lower, upper = np.maximum(members.min(axis=0) - 1, 0), np.minimum(members.max(axis=0) + 2, inside.shape)
        box = tuple(slice(a, b) for a, b in zip(lower, upper))
        before = inside[box]
        after = before.copy()
        after[tuple((members - lower).T)] = False
        keep[k] = euler_characteristic(after) >= euler_characteristic(before)
    return keep


@dataclass
class Neck:
    """A thin place the voxel centreline passes through."""

    point_lps: np.ndarray
    tangent: np.ndarray  # unit direction of the path there
    depth_mm: float  # the distance map there (half the neck's width)
    reach_mm: float  # how far across the path a cut may reach (the lumen's radius round it)
    s_mm: float


def necks_along_path(
    distance: np.ndarray,
    path_lps: np.ndarray,
    geometry: ImageGeometry,
    *,
    neck_fraction: float = 0.5,
    window_mm: float = 30.0,
    end_margin_mm: float = 15.0,
) -> list[Neck]:
    """Thin places on a voxel centreline: the distance map below ``neck_fraction`` of its median within
    ``window_mm`` either side (away from the ends); one per run, at its thinnest point."""
    path_lps = np.asarray(path_lps, dtype=float)
    depth = distance[tuple(np.rint(geometry.lps_to_zyx(path_lps)).astype(int).T)]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path_lps, axis=0), axis=1))])
    lo = np.searchsorted(arc, arc - window_mm)
    hi = np.searchsorted(arc, arc + window_mm, side="right")
    around = np.array([np.median(depth[a:b]) for a, b in zip(lo, hi)])
    neck = (depth < neck_fraction * around) & (arc > end_margin_mm) & (arc < arc[-1] - end_margin_mm)
    runs, count = ndimage.label(neck)
    necks = []
    for k in range(1, count + 1):
        run = np.flatnonzero(runs == k)
        i = run[np.argmin(depth[run])]
        before, after = path_lps[max(i - 3, 0)], path_lps[min(i + 3, len(path_lps) - 1)]
        tangent = (after - before) / max(float(np.linalg.norm(after - before)), 1e-9)
        necks.append(Neck(path_lps[i], tangent, float(depth[i]), 1.5 * float(around[i]), float(arc[i])))
    return necks


def shortcut_cuts(lumen: np.ndarray, geometry: ImageGeometry, necks: list[Neck], ends: list) -> CutResult:
    """Cut the necks (:func:`necks_along_path`) that are contacts, not collapsed segments.

    The cut is the neck's cross-section: the lumen voxels within a voxel of the plane through the
    neck across the path, connected (in that layer) to the neck's point and within its reach. It
    is removed for a trial: if the ends stay connected, the path took a short cut through a
    contact and the cut is kept; a collapsed segment (the only way through) is left alone.
    """
    result = CutResult((np.asarray(lumen) != 0).astype(np.uint8))
    spacing = np.asarray(geometry.spacing_zyx)
    thickness = float(spacing.max())
    for neck in necks:
        centre = np.rint(geometry.lps_to_zyx(neck.point_lps[None, :])[0]).astype(int)
        reach = np.ceil(neck.reach_mm / spacing).astype(int) + 1
        lower = np.maximum(centre - reach, 0)
        upper = np.minimum(centre + reach + 1, result.lumen.shape)
        box = tuple(slice(a, b) for a, b in zip(lower, upper))
        grid = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(lower, upper)], indexing="ij"), axis=-1)
        offset = geometry.zyx_to_lps(grid.reshape(-1, 3)).reshape(grid.shape) - neck.point_lps
        across = np.abs(offset @ neck.tangent) <= thickness
        layer = across & (np.linalg.norm(offset, axis=-1) <= neck.reach_mm) & (result.lumen[box] != 0)
        parts, _ = ndimage.label(layer, structure=np.ones((3, 3, 3)))
        here = parts[tuple(centre - lower)]
        if here == 0:
            continue
        section = parts == here
        trial = result.lumen.copy()
        trial[box][section] = 0
        labelled, _ = ndimage.label(trial)
        ids = {int(labelled[tuple(e)]) for e in ends}
        if len(ids) != 1 or 0 in ids:
            continue  # a collapsed segment: the only way through
        keep = labelled == next(iter(ids))
        result.detached_voxels += int(np.count_nonzero((labelled > 0) & ~keep))
        result.cuts.append(
            {
                "kind": "shortcut",
                "position_lps": [round(float(x), 2) for x in neck.point_lps],
                "voxels": int(np.count_nonzero(section)),
                "neck_mm": round(2.0 * neck.depth_mm, 2),
                "flat": np.ravel_multi_index(tuple((np.argwhere(section) + lower).T), result.lumen.shape),
            }
        )
        result.lumen = keep.astype(np.uint8)
    return result


# --- handles of every kind, found on the mask ---------------------------------------------------------
#
# The lumen is taken 6-connected and the background 26-connected, as the marching-cubes surface
# separates voxels that share only an edge or a corner. Its Euler characteristic is that of the
# cubical complex on the voxel centres (voxels, face-adjacent pairs, full 2 x 2 squares, full
# 2 x 2 x 2 blocks), a sum of local terms: a change of a few voxels changes it by what a box round
# them counts. Where a change keeps the lumen's and the background's parts (checked in a box round
# it), it removes -dchi handles.


def euler_characteristic(mask: np.ndarray) -> int:
    """Euler characteristic of a mask, the lumen 6-connected and the background 26-connected.

    Its cells (voxels, the edges, squares and cubes between face neighbours inside) are counted in
    slabs of :data:`EULER_SLAB` slices, each cell by its lowest slice: a slab's temporaries stay in
    the processor's cache, where whole-grid ones would go through memory once per cell type.

    Examples
    --------
    >>> ring = np.ones((3, 3, 1), bool); ring[1, 1, 0] = False
    >>> euler_characteristic(ring), euler_characteristic(np.ones((4, 4, 4), bool))
    (0, 1)
    """
    inside = np.asarray(mask)
    if inside.dtype != bool:
        inside = inside != 0
    chi = 0
    for z0 in range(0, inside.shape[0], EULER_SLAB):
        slab = inside[z0 : z0 + EULER_SLAB + 1]  # (and the next slice, for the cells spanning z)
        if slab.any():
            chi += _slab_euler(slab, min(EULER_SLAB, inside.shape[0] - z0))
    return int(chi)


EULER_SLAB = 4  # slices per slab


def _slab_euler(slab: np.ndarray, own: int) -> int:
    """The alternating count of the cells whose lowest slice is one of ``slab``'s first ``own``."""
    along_x = slab[:, :, :-1] & slab[:, :, 1:]
    along_y = slab[:, :-1, :] & slab[:, 1:, :]
    square_xy = along_x[:, :-1, :] & along_x[:, 1:, :]
    chi = sum(sign * int(np.count_nonzero(cells[:own])) for sign, cells in
              ((1, slab), (-1, along_x), (-1, along_y), (1, square_xy)))  # fmt: skip
    if len(slab) > 1:  # the cells spanning z, each by its lower slice (the last slab has no next slice)
        chi += sum(sign * int(np.count_nonzero(cells[:-1] & cells[1:])) for sign, cells in
                   ((-1, slab), (1, along_x), (1, along_y), (-1, square_xy)))  # fmt: skip
    return chi


@dataclass
class LocalRepair:
    """Handles repaired on the mask before the centreline: each a cut (lumen voxels removed) or a fill
    (background voxels added), the smaller change first (as Ségonne et al. 2007 choose)."""

    lumen: np.ndarray  # uint8
    repairs: list = field(default_factory=list)  # each: repair, handles, voxels, position_lps, flat, sides_lps
    candidates: int = 0  # thin parts tested
    deferred: int = 0  # thin parts whose loop reaches beyond their box (left to the contact repair)
    handles_left: int = 0  # above the target genus, by the count: none where the repairs reached it


HANDLE_MARGIN_MM = 30.0  # a local handle's loop closes within this of its change (a hairpin, a fold)
THIN_RADII = (1, 2)  # the passes: channels and strands thinner than a cube of 2 r + 1 voxels
GAINS_AT_ONCE_VOXELS = 256  # candidates up to this size have their Euler change counted together


def thin_parts(lumen: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """The lumen an opening by a cube of ``2 radius + 1`` voxels removes (thin channels: the candidate
    cuts) and the background a closing adds (:func:`thin_background`: the candidate fills)."""

    def cut(block: np.ndarray) -> np.ndarray:  # (beyond the grid's border is background)
        return block & ~dilate(erode(block, radius, cube=True), radius, cube=True)

    return _by_chunks(lumen, 2 * radius, cut), thin_background(lumen, radius)


def thin_background(lumen: np.ndarray, radius: int) -> np.ndarray:
    """The background a closing of ``lumen`` by a cube of ``2 radius + 1`` voxels adds: thin walls
    between stretches, strands and plates across the lumen, pinholes."""

    def fill(block: np.ndarray) -> np.ndarray:  # (nothing beyond the grid's border closes it: lumen there)
        grown = np.pad(dilate(block, radius, cube=True), radius, constant_values=True)
        closed = erode(grown, radius, cube=True)[(slice(radius, -radius),) * 3]
        return closed & ~block

    return _by_chunks(lumen, 2 * radius, fill)


THIN_CHUNK = 32  # voxels a side of the chunks a thin-part filter runs on


def _by_chunks(lumen: np.ndarray, halo: int, change) -> np.ndarray:
    """``change`` (a filter's changed voxels in a boolean block, a boolean grid of its shape) over
    the whole grid of ``lumen`` (nonzero inside),
    run only on chunks that hold both lumen and background within ``halo`` voxels: the changes of a
    thin-part filter lie where both are, so a box mostly empty or inside costs what its lumen's
    boundary does (each chunk read with its halo: the same voxels as one pass over the grid)."""
    inside = np.asarray(lumen)
    inside = inside.view(np.uint8) if inside.dtype == bool else inside
    result = np.zeros(inside.shape, dtype=bool)
    step, shape = THIN_CHUNK, inside.shape
    for z0 in range(0, shape[0], step):
        zs = slice(max(z0 - halo, 0), min(z0 + step + halo, shape[0]))
        slab = inside[zs]
        seen_in, seen_out = slab.max(axis=0) != 0, slab.min(axis=0) != 0  # (any lumen, all lumen along z)
        for y0 in range(0, shape[1], step):
            ys = slice(max(y0 - halo, 0), min(y0 + step + halo, shape[1]))
            for x0 in range(0, shape[2], step):
                xs = slice(max(x0 - halo, 0), min(x0 + step + halo, shape[2]))
                if not seen_in[ys, xs].any():
                    continue  # (all background: nothing to open or close)
                at_border = any(w.start == 0 or w.stop == n for w, n in zip((zs, ys, xs), shape))
                if seen_out[ys, xs].all() and not at_border:
                    continue  # (all lumen away from the grid's border, whose constant the filters read)
                changed = change(slab[:, ys, xs] != 0)
                core = tuple(slice(c - w.start, c - w.start + min(step, n - c))
                             for c, w, n in zip((z0, y0, x0), (zs, ys, xs), shape))  # fmt: skip
                result[z0 : z0 + step, y0 : y0 + step, x0 : x0 + step] = changed[core]
    return result


def repair_local_handles(
    lumen: np.ndarray,
    geometry: ImageGeometry,
    *,
    radii=THIN_RADII,
    margin_mm: float = HANDLE_MARGIN_MM,
    max_voxels: int = 20_000,
    cut_far: bool = True,
    target_genus: int = 0,
    euler: int | None = None,
) -> LocalRepair:
    """Cut or fill every handle whose loop closes near it: tissue strands across the lumen, holes
    through folds, pinholes between neighbouring stretches.

    The candidates are the thin parts (:func:`thin_parts`) of each pass of ``radii``, tried
    smallest first: a candidate is kept where it lowers the genus (its Euler characteristic
    rises: :func:`euler_gains` counts the small ones' all at once, a box round a larger one its
    own) and leaves the lumen's and the background's parts as they were within ``margin_mm`` of
    it (no part split off, no cavity made). A handle has a cut and a
    fill; the smaller is tried first and, once made, the other changes nothing and is dropped.
    A thin channel whose loop closes farther away (a contact between distant stretches, a few
    voxels across) is cut afterwards where the lumen stays one part (``cut_far``; a closed loop's
    own channel would be one, so a closed lumen passes False); wider contacts are left to
    :func:`find_contacts`.

    Parameters
    ----------
    lumen
        ``[z, y, x]`` lumen mask, one 6-connected part.
    geometry
        Its grid.
    radii
        The opening and closing cubes' half-widths, one pass each.
    margin_mm
        How far round a candidate its loop must close.
    max_voxels
        Larger thin parts are not tried (a repair never changes more).
    cut_far
        Whether thin channels whose loop closes beyond ``margin_mm`` are cut.
    target_genus
        The search ends once the lumen's genus (counted at the start, less each repair's handles)
        is down to this (0; 1 for a closed loop): a lumen of genus 0 costs one count over its box.
    euler
        The lumen's :func:`euler_characteristic`, where the caller has counted it already.

    Returns
    -------
    LocalRepair
        Its ``handles_left`` is the genus above ``target_genus`` that the count leaves (0 or less:
        the lumen, one part without cavities, has no handle left for a later repair to find).
    """
    work = np.asarray(lumen) != 0
    margin = np.maximum(np.ceil(margin_mm / np.asarray(geometry.spacing_zyx)).astype(int), 2)
    result = LocalRepair(work)
    euler = euler_characteristic(work) if euler is None else euler
    left = 1 - euler - target_genus  # (one part, its cavities filled: its genus)
    far: list = []
    for radius in radii:
        if left <= 0:
            break
        cut, fill = thin_parts(work, radius)
        for kind, candidates in (("cut", cut), ("fill", fill)):
            labels, count = label_components(candidates, fully_connected=True)
            where = np.flatnonzero(candidates)  # (the few candidate voxels)
            owner = labels.reshape(-1)[where].astype(np.intp)
            sizes = np.bincount(owner, minlength=count + 1)
            # the many small ones' Euler changes all at once (a big one costs what its box does)
            small = sizes[owner] <= GAINS_AT_ONCE_VOXELS
            gains = euler_gains(work, labels, where[small], count, kind)
            gains[sizes > GAINS_AT_ONCE_VOXELS] = 1  # (not counted: tried)
            tried = (sizes <= max_voxels) & (gains > 0)
            boxes = _boxes(where, owner, tried, work.shape)
            for k in np.argsort(sizes[1:], kind="stable") + 1:
                if sizes[k] > max_voxels or left <= 0:
                    break
                result.candidates += 1
                if gains[k] <= 0:
                    continue  # (it removes no handle: what _try_change would find first)
                record = _try_change(work, labels, int(k), boxes[k], kind, margin)
                if record is not None and record.pop("deferred"):
                    result.deferred += 1
                    if cut_far and radius == radii[0]:  # (only the thinnest: a narrowed colon is wider)
                        far.append(record)
                        left -= record["handles"]
                elif record is not None:
                    result.repairs.append(record)
                    left -= record["handles"]
            del labels
    if not result.repairs and not far:
        result.lumen, result.handles_left = np.asarray(lumen), left
        return result
    made = _cut_far_loops(work, far)
    result.handles_left = left + sum(r["handles"] for r in far) - sum(r["handles"] for r in made)  # (far not cut)
    result.repairs += made
    for record in result.repairs:
        record["position_lps"] = [round(float(x), 2) for x in geometry.zyx_to_lps(record.pop("centre_zyx")[None])[0]]
        record["sides_lps"] = geometry.zyx_to_lps(record.pop("sides_zyx"))
    result.lumen = work.astype(np.uint8)
    return result


# the cells of the cubical complex by their extent along z, y, x (0: one voxel wide, 1: two)
_CELLS = [(dz, dy, dx) for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)]


def euler_gains(work: np.ndarray, labels: np.ndarray, where: np.ndarray, count: int, kind: str) -> np.ndarray:
    """How much cutting (``kind`` "cut") or filling each candidate alone would raise the Euler
    characteristic of ``work``: by candidate ``1 .. count`` of ``labels``, whose voxels lie at the
    flat indices ``where``.

    A change's effect is the alternating count of the cells holding one of its voxels, in the lumen
    as it stands with the candidate in it; candidates are apart in 26-connectivity, so no cell holds
    two, and all are counted at once.
    """
    shape = np.asarray(work.shape)
    inside, owners = work.reshape(-1), labels.reshape(-1)
    zyx = np.stack(np.unravel_index(where, work.shape), axis=1)
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    count_of = np.zeros(count + 1, dtype=np.int64)
    for extent in _CELLS:
        offsets = list(np.ndindex(*(e + 1 for e in extent)))
        lows = np.concatenate([zyx - o for o in offsets])
        lows = np.unique(lows[np.all((lows >= 0) & (lows + extent < shape), axis=1)] @ strides)  # (each cell once)
        present = np.ones(lows.size, dtype=bool)
        label = np.zeros(lows.size, dtype=np.intp)
        for o in offsets:
            at = lows + int(np.dot(o, strides))
            mine = owners[at]
            present &= inside[at] | ((mine != 0) if kind == "fill" else False)
            label = np.maximum(label, mine)
        count_of += (-1) ** sum(extent) * np.bincount(label[present], minlength=count + 1)
    count_of[0] = 0
    return -count_of if kind == "cut" else count_of


def _boxes(where: np.ndarray, owner: np.ndarray, wanted: np.ndarray, shape) -> dict:
    """The bounding boxes (slices) of the labels ``wanted`` marks, from their voxels' flat indices."""
    keep = wanted[owner]
    if not keep.any():
        return {}
    zyx = np.stack(np.unravel_index(where[keep], shape), axis=1)
    order = np.argsort(owner[keep], kind="stable")
    labels, starts = np.unique(owner[keep][order], return_index=True)
    low = np.minimum.reduceat(zyx[order], starts, axis=0)
    high = np.maximum.reduceat(zyx[order], starts, axis=0) + 1
    return {int(k): tuple(slice(int(a), int(b)) for a, b in zip(lo, hi)) for k, lo, hi in zip(labels, low, high)}


def _box(box: tuple, grow, shape) -> tuple:
    """``box`` (slices) grown by ``grow`` voxels on each side (per axis), clipped to ``shape``."""
    grow = np.broadcast_to(grow, 3)
    return tuple(slice(max(s.start - g, 0), min(s.stop + g, n)) for s, g, n in zip(box, grow, shape))


def _try_change(work: np.ndarray, labels: np.ndarray, k: int, box: tuple, kind: str, margin) -> dict | str | None:
    """Cut (``kind`` "cut") or fill candidate ``k`` in ``work`` where it removes handles and keeps the
    parts round it; its record, "deferred" where its loop closes beyond the margin, else None."""
    near = _box(box, 1, work.shape)
    here = labels[near] == k
    before = work[near]
    after = before.copy()
    after[here] = kind == "fill"
    gained = euler_characteristic(after) - euler_characteristic(before)
    if gained <= 0:
        return None
    wide = _box(box, np.maximum(margin, [s.stop - s.start for s in box]), work.shape)
    mine = labels[wide] == k
    old = work[wide]
    new = old.copy()
    new[mine] = kind == "fill"
    # the change's own box in the wide one, grown by a voxel: where its neighbours are
    tight = tuple(slice(max(n.start - w.start - 1, 0), n.stop - w.start + 1) for n, w in zip(box, wide))
    if _parts_changed(old, new, mine, tight, kind):
        if kind == "fill":
            return None  # (a fill that joins parts)
        deferred = True  # a part split off here, or a loop that closes farther away
    elif not _background_open(new, mine, tight):
        return None  # a cavity made
    else:
        deferred = False
        work[wide] = new
    zyx = np.argwhere(mine) + [s.start for s in wide]
    near = ndimage.binary_dilation(mine[tight]) & ~mine[tight] & (new if kind == "cut" else old)[tight]
    sides = np.argwhere(near) + [w.start + t.start for w, t in zip(wide, tight)]
    if len(sides) > 400:  # (enough to tell the two sides' places along the centreline)
        sides = sides[np.linspace(0, len(sides) - 1, 400).astype(int)]
    flat = np.ravel_multi_index(tuple(zyx.T), work.shape)
    return {
        "repair": kind,
        "handles": int(gained),
        "voxels": int(zyx.shape[0]),
        "centre_zyx": zyx.mean(axis=0),
        "sides_zyx": sides.astype(float),
        "flat": flat,
        "deferred": deferred,
    }


def _cut_far_loops(work: np.ndarray, deferred: list) -> list:
    """The thin channels whose loop closes beyond their box (a contact between stretches far apart),
    cut where the lumen stays one part: all together where that holds, else one at a time (smallest
    first). Returns those cut."""
    if not deferred:
        return []
    flat = work.reshape(-1)
    trial = work.copy()
    for record in deferred:
        trial.reshape(-1)[record["flat"]] = False
    if label_components(trial)[1] == 1:
        for record in deferred:
            flat[record["flat"]] = False
        return list(deferred)
    made = []
    for record in sorted(deferred, key=lambda r: r["voxels"]):
        trial = work.copy()
        trial.reshape(-1)[record["flat"]] = False
        if label_components(trial)[1] == 1:
            flat[record["flat"]] = False
            made.append(record)
    return made


def _parts(mask: np.ndarray) -> int:
    """Face-connected parts of a box's lumen."""
    return int(ndimage.label(mask)[1])


def _parts_changed(old: np.ndarray, new: np.ndarray, mine: np.ndarray, tight: tuple, kind: str) -> bool:
    """Whether cutting or filling ``mine`` (``old`` to ``new``, a box's lumen; the change within
    ``tight``) changes how many face-connected parts the box's lumen has.

    A face-connected change needs one labelling: a cut lies in one part of ``old`` and leaves as
    many parts of it as ``new`` has parts beside it, a fill makes one part of ``new`` with those of
    ``old`` beside it; the count holds where that is one part.
    """
    piece = mine[tight]
    if ndimage.label(piece)[1] != 1:
        return _parts(new) != _parts(old)
    labelled, _ = ndimage.label(new if kind == "cut" else old)
    beside = ndimage.binary_dilation(piece) & ~piece
    parts = unique(labelled[tight][beside])
    return np.count_nonzero(parts) != 1


def _background_open(mask: np.ndarray, changed: np.ndarray, tight: tuple) -> bool:
    """Whether every part of the box's background (26-connected) next to the changed voxels (all
    within ``tight``) reaches the box's border (none enclosed by the change)."""
    background, _ = ndimage.label(~mask, structure=np.ones((3, 3, 3)))
    touching = unique(background[tight][ndimage.binary_dilation(changed[tight], structure=np.ones((3, 3, 3)))])
    touching = touching[touching > 0]
    border = np.zeros(int(background.max()) + 1, dtype=bool)
    for axis in range(3):
        for end in (0, -1):
            border[background.take(end, axis=axis)] = True
    return bool(border[touching].all())
