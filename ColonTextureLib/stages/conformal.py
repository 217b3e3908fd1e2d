"""A second, conformal texture-coordinate set (U', W): square texels everywhere, seam-free as (U, V).

The paper's map (U, V) is seam-free but not conformal: with a fixed number of repeats around and a
fixed V scale, tiles squash where the colon narrows and shear round every bend. This stage maps the
colon's wall conformally onto a cylinder, with the same one cut (the wrap of U' at 0/2, across which
the two sides differ by exactly one period) and nothing else:

1. The two end caps are the geodesic disks of :data:`CAP_MM` round the poles (the vertices of least
   and greatest V). Between them lies an annulus.
2. On the annulus, ``h`` is harmonic (cotangent Laplacian) with ``h = 0`` on the rectum cap and
   ``h = 1`` on the caecum cap. Its conjugate ``h*`` (``grad h* = n x grad h``) is multivalued, with
   period ``P``, the flux of ``grad h`` through either loop (Zeng et al. 2010; Gu's holomorphic
   1-forms). ``h + i h*``, scaled by ``2 / P``, maps the annulus conformally onto a cylinder of
   circumference 2: ``W = 2 h / P`` along and ``U' = 2 h* / P`` around.
3. The multivalued ``U'`` is found as ``U + phi`` with ``phi`` single-valued: ``U`` already winds
   once round the colon, so a Poisson problem on the per-triangle gradients (``U`` unwrapped within
   each triangle) gives ``phi`` with no cut to build.
4. Each cap continues ``W`` fold-free by the harmonic function that is ``W``'s loop value on the loop
   and falls to a pole value chosen so that ``W``'s flux through the loop matches the annulus side
   (no kink in scale across the loop), and continues ``phi`` harmonically. ``W`` is then shifted so
   that it is 0 at the rectum pole.

No conformal map of a sphere onto a cylinder is regular at the poles: the triangles round each pole
are squeezed round it. :func:`conformal_quality` measures the wall without the triangles nearest
each pole that hold :data:`POLE_AREA_FRACTION` of the area, and the poles on their own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu, spsolve

from . import quality as quality_stage

__all__ = ["CONFORMAL_ARRAY", "POLE_AREA_FRACTION", "ConformalMap", "ConjugateSystem", "HarmonicCoordinate", "chart",
           "conformal_map", "conformal_quality", "harmonic_coordinate", "pole_band", "poles_of"]  # fmt: skip

CONFORMAL_ARRAY = "TextureCoordinatesConformal"  # colon.vtp's point array (U', W)
POLE_AREA_FRACTION = 0.05  # of the wall's area nearest each pole, measured apart from the rest
LOW_RANK_MAX = 64  # rows of W's system that may differ from the conjugate's for a low-rank solve (a solve each)
LOW_RANK_COLUMNS = 16  # of those solved at once


@dataclass
class ConformalMap:
    """The conformal set: ``u`` (U' in [0, 2)) and ``w`` (W >= 0, 0 at the rectum pole) per vertex,
    ``repeats`` (W at the caecum pole: how many W units the colon has) and the poles' vertices."""

    u: np.ndarray
    w: np.ndarray
    repeats: float
    poles: tuple[int, int]
    period_flux: float  # P: the flux of grad h through a loop (the annulus's conformal modulus is 1 / P)


@dataclass
class HarmonicCoordinate:
    """W before its conjugate: harmonic between the two pole vertices, 0 at the first and ``repeats``
    at the second, with the triangles' areas, hat-function gradients and normals it was found on, and
    the conjugate's system on them."""

    w: np.ndarray
    poles: tuple[int, int]
    period_flux: float
    areas: np.ndarray
    gradients: np.ndarray
    normals: np.ndarray
    conjugate: ConjugateSystem


@dataclass(frozen=True)
class ConjugateSystem:
    """The Poisson problem of U' (:func:`conformal_map` step 3) as far as it depends on the wall alone:
    the triangles away from the poles, the vertices solved for, and their stiffness factorised."""

    away: np.ndarray
    free: np.ndarray
    factor: object  # (SciPy's SuperLU of the stiffness on the free vertices)


def poles_of(v: np.ndarray) -> tuple[int, int]:
    """The pole vertices: those of least and greatest V (the rectum's and the caecum's ends; where
    several share it, the first)."""
    return int(np.argmin(v)), int(np.argmax(v))


def harmonic_coordinate(points: np.ndarray, triangles: np.ndarray, poles: tuple[int, int]) -> HarmonicCoordinate:
    """W of :func:`conformal_map` between ``poles`` (it needs no U: a run finds it beside the map repair).

    Raises
    ------
    ValueError
        A wall without flux between its poles, or whose conjugate's system is singular (not one
        connected surface).
    """
    points, triangles = np.asarray(points, float), np.asarray(triangles, np.int64)
    areas, gradients, normals = _triangle_gradients(points, triangles)
    stiffness = _stiffness(triangles, areas, gradients, len(points))
    # (factorised here, where a run finds W beside the map repair: U' then needs only the solve)
    conjugate, conjugate_matrix = _conjugate_system(triangles, areas, gradients, poles, stiffness)
    fixed = np.zeros(len(points), bool)
    fixed[list(poles)] = True
    h = _dirichlet(stiffness, np.where(np.arange(len(points)) == poles[1], 1.0, 0.0), fixed, conjugate,
                   conjugate_matrix)  # fmt: skip
    flux = -float((stiffness @ h)[poles[0]])
    if not flux > 0:
        msg = "the harmonic coordinate has no flux between the poles: the wall is not one connected surface"
        raise ValueError(msg)
    return HarmonicCoordinate((2.0 / flux) * h, tuple(poles), flux, areas, gradients, normals, conjugate)


def conformal_map(
    points: np.ndarray,
    triangles: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    *,
    harmonic: HarmonicCoordinate | None = None,
) -> ConformalMap:
    """The conformal map (U', W) of an open colon's closed wall.

    Parameters
    ----------
    points, triangles
        The wall: ``(N, 3)`` LPS mm vertices, ``(M, 3)`` consistently oriented triangles (one closed
        surface of genus 0).
    u, v
        The paper's map per vertex: U in [0, 2) winds once round the colon; V picks the poles
        (:func:`poles_of`).
    harmonic
        W found before (:func:`harmonic_coordinate`) on this wall, with its poles (a run takes them
        from V as interpolated, before the map repair); else found here, between :func:`poles_of` V.

    Returns
    -------
    ConformalMap

    Raises
    ------
    ValueError
        A wall without flux between its poles (not one connected surface).
    """
    triangles = np.asarray(triangles, np.int64)
    if harmonic is None:
        harmonic = harmonic_coordinate(points, triangles, poles_of(v))
    poles = harmonic.poles
    phi = _conjugate_correction(harmonic, triangles, np.asarray(u, float))
    for pole in poles:  # (U' at a pole is any angle: its neighbours' mean keeps the chart's corners close)
        ring = np.unique(triangles[np.isin(triangles, [pole]).any(axis=1)])
        phi[pole] = np.mean(phi[ring[ring != pole]])
    w = harmonic.w
    return ConformalMap(np.mod(u + phi, 2.0), w, float(w[poles[1]]), poles, harmonic.period_flux)


def _triangle_gradients(points: np.ndarray, triangles: np.ndarray):
    """Per triangle: area, the gradients of its three hat functions ``(M, 3, 3)`` and its unit normal."""
    p0, p1, p2 = (points[triangles[:, k]] for k in range(3))
    normal = np.cross(p1 - p0, p2 - p0)
    twice = np.linalg.norm(normal, axis=1)
    unit = normal / np.maximum(twice, 1e-300)[:, None]
    gradients = np.stack([np.cross(unit, p2 - p1), np.cross(unit, p0 - p2), np.cross(unit, p1 - p0)], axis=1)
    gradients /= np.maximum(twice, 1e-300)[:, None, None]
    return 0.5 * twice, gradients, unit


def _stiffness(triangles: np.ndarray, areas: np.ndarray, gradients: np.ndarray, count: int) -> sparse.csr_matrix:
    """The cotangent Laplacian: ``L_ij = sum over triangles of area * grad B_i . grad B_j``."""
    rows = np.repeat(triangles, 3, axis=1).ravel()
    cols = np.tile(triangles, (1, 3)).ravel()
    values = (np.einsum("tik,tjk->tij", gradients, gradients) * areas[:, None, None]).ravel()
    return sparse.csr_matrix((values, (rows, cols)), shape=(count, count))


def _dirichlet(stiffness, values: np.ndarray, fixed: np.ndarray, near: ConjugateSystem, near_matrix) -> np.ndarray:
    """The harmonic function that equals ``values`` where ``fixed``: by :func:`_solve_near` where the
    system differs from ``near``'s (``near_matrix``, factorised) in a few rows only, else directly."""
    result = np.where(fixed, values, 0.0).astype(float)
    free_index = np.flatnonzero(~fixed)
    if free_index.size:
        system = stiffness[free_index][:, free_index].tocsr()
        rhs = -(stiffness[free_index] @ result)  # (result holds the fixed values, 0 elsewhere)
        solved = _solve_near(system, rhs, free_index, near, near_matrix)
        result[free_index] = spsolve(system.tocsc(), rhs) if solved is None else solved
    return result


def _solve_near(system: sparse.csr_matrix, rhs: np.ndarray, index: np.ndarray, near: ConjugateSystem, near_matrix):
    """``system^-1 rhs`` (rows and columns ``index`` of the wall) from ``near``'s factor of
    ``near_matrix``: the two differ only in the few rows round the poles' triangles and in ``near``'s
    vertex held at 0, so the difference is a low-rank update (Woodbury, in the form without the
    update's inverse). None where it is not (more than :data:`LOW_RANK_MAX` rows differ, or ``near``
    lacks a row of ``index``)."""
    inside = np.isin(index, near.free)
    held = np.flatnonzero(~inside)
    diagonal = system.diagonal()
    if not np.array_equal(index[inside], near.free) or held.size > LOW_RANK_MAX or np.any(diagonal[held] == 0):
        return None
    # B: near's matrix on its rows, the diagonal on the others; E = system - B, nonzero on a few rows
    placed = np.flatnonzero(inside)
    known = near_matrix.tocoo()
    base = sparse.csr_matrix(
        (np.r_[known.data, diagonal[held]], (np.r_[placed[known.row], held], np.r_[placed[known.col], held])),
        shape=system.shape,
    )
    difference = (system - base).tocsr()
    difference.eliminate_zeros()
    rows = np.flatnonzero(np.diff(difference.indptr))
    if rows.size > LOW_RANK_MAX:
        return None

    def base_solve(right: np.ndarray) -> np.ndarray:  # B^-1 right
        out = np.empty_like(right)
        out[inside] = near.factor.solve(right[inside])
        out[held] = right[held] / (diagonal[held] if right.ndim == 1 else diagonal[held, None])
        return out

    block = difference[rows][:, rows].toarray()  # E's only nonzero block
    spread = np.empty((rows.size, rows.size))  # P^T B^-1 P, a few columns at a time (no N x k array)
    for start in range(0, rows.size, LOW_RANK_COLUMNS):
        part = rows[start : start + LOW_RANK_COLUMNS]
        unit = np.zeros((len(index), part.size))
        unit[part, np.arange(part.size)] = 1.0
        spread[:, start : start + part.size] = base_solve(unit)[rows]
    first = base_solve(rhs)
    update = np.zeros(len(index))
    update[rows] = np.linalg.solve(np.eye(rows.size) + block @ spread, block @ first[rows])
    return first - base_solve(update)


def _conjugate_system(triangles, areas, gradients, poles, stiffness: sparse.csr_matrix):
    """:class:`ConjugateSystem` of the wall between ``poles`` (``stiffness``: the whole wall's), and the
    matrix it factorised (W's solve starts from it).

    The poles' own triangles are left out: there the conjugate turns round a point, which no function
    on the triangles follows, and its error would spread several radii along the colon.
    """
    count = stiffness.shape[0]
    away = ~np.isin(triangles, poles).any(axis=1)
    fan = ~away  # (the few pole triangles taken off the whole wall's stiffness)
    stiffness = stiffness - _stiffness(triangles[fan], areas[fan], gradients[fan], count)
    used = np.flatnonzero(np.bincount(triangles[away].ravel(), minlength=count))
    free = used[1:]  # (phi is found up to a constant: the first vertex used is held at 0)
    matrix = stiffness[free][:, free].tocsc()
    try:
        factor = splu(matrix)
    except RuntimeError as error:  # (SuperLU: exactly singular)
        msg = "the conjugate's system is singular: the wall is not one connected surface"
        raise ValueError(msg) from error
    return ConjugateSystem(away, free, factor), matrix


def _conjugate_correction(harmonic: HarmonicCoordinate, triangles: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``phi`` (single-valued) with ``grad (U + phi) = n x grad W`` in the least-squares sense: a Poisson
    problem on the per-triangle gradients, U unwrapped within each triangle (it winds once, as the
    conjugate does)."""
    system, w = harmonic.conjugate, harmonic.w
    away = system.away
    triangles, areas = triangles[away], harmonic.areas[away]
    gradients, normals = harmonic.gradients[away], harmonic.normals[away]
    grad_w = np.einsum("tk,tkd->td", w[triangles], gradients)
    corners = u[triangles]
    unwrapped = corners[:, :1] + quality_stage.circular_difference(corners, corners[:, :1], 2.0)
    grad_u = np.einsum("tk,tkd->td", unwrapped, gradients)
    rotated = np.cross(normals, grad_w)
    orientation = np.sign(np.sum(areas * np.sum(rotated * grad_u, axis=1))) or 1.0
    target = orientation * rotated - grad_u
    rhs = np.zeros(len(u))
    np.add.at(rhs, triangles.ravel(), (np.einsum("tkd,td->tk", gradients, target) * areas[:, None]).ravel())
    phi = np.zeros(len(u))
    phi[system.free] = system.factor.solve(rhs[system.free])
    return phi


def conformal_quality(points: np.ndarray, triangles: np.ndarray, mapped: ConformalMap) -> dict:
    """Conformality, texel area and folds of the (U', W) chart: over the wall without the triangles
    nearest each pole that hold :data:`POLE_AREA_FRACTION` of its area, and at the poles. The total of
    folded triangles leaves out the few round each pole vertex (the point the chart's edge W = 0 or
    W = repeats stands for).

    ``texel_area`` is the wall area one texel covers (3D area over chart area per triangle),
    relative to its median over the wall: a square texel grows with the local circumference.
    """
    corners = chart(triangles, mapped)
    per = quality_stage.triangle_distortion(points, triangles, corners)
    poles = pole_band(points, triangles, mapped.poles, per["area_3d"])
    signed = quality_stage.signed_areas(corners)
    folded = (np.sign(signed) != np.sign(np.sum(signed))) & (signed != 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        texel = per["area_3d"] / per["area_chart"]
    texel = texel / np.nanmedian(np.where(np.isfinite(texel) & ~poles, texel, np.nan))

    def part(mask: np.ndarray) -> dict:
        finite = texel[mask & np.isfinite(texel)]
        low, high = np.percentile(finite, [5, 95]) if finite.size else (np.nan, np.nan)
        return {
            "triangles": int(mask.sum()),
            "conformality": {k: round(x, 4) for k, x in quality_stage.summary(per["conformality"][mask]).items()},
            "texel_area": {"p5": round(float(low), 4), "p95": round(float(high), 4)},
            "folded_triangles": int(np.sum(folded & mask)),
        }

    fan = np.isin(triangles, mapped.poles).any(axis=1)  # (the pole vertices' own: no chart is regular there)
    return {"wall": part(~poles), "poles": part(poles), "folded_triangles": int(np.sum(folded & ~fan)),
            "pole_area_fraction": POLE_AREA_FRACTION}  # fmt: skip


def chart(triangles: np.ndarray, mapped: ConformalMap) -> np.ndarray:
    """``(M, 3, 2)`` chart corners ``(U', W)`` of each triangle, U' unwrapped within the triangle."""
    corners = mapped.u[triangles]
    unwrapped = corners[:, :1] + quality_stage.circular_difference(corners, corners[:, :1], 2.0)
    return np.stack([unwrapped, mapped.w[triangles]], axis=-1)


def pole_band(points, triangles, poles, area) -> np.ndarray:
    """The triangles nearest each pole (by their centre's distance along the edges) holding the area fraction."""
    band = np.zeros(len(triangles), bool)
    centres = points[triangles].mean(axis=1)
    total = np.sum(area)
    for pole in poles:
        order = np.argsort(np.linalg.norm(centres - points[pole], axis=1))
        within = np.cumsum(area[order]) <= POLE_AREA_FRACTION * total
        band[order[within]] = True
    return band
