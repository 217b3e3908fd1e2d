"""Paper section 2.4: surface-to-centreline correspondences from Laplace's equation.

The lumen R is labelled on a voxel grid: the voxelised centreline C is held at 0 V, every voxel
outside R at 10000 V (its face neighbours of R form the external boundary S), and Laplace's
equation is solved over R \\ C with the 7-point stencil weighted for anisotropic spacing.
Conjugate gradients start from the same problem solved on a grid twice as coarse (recursively,
a cascadic multigrid) and stop at a stated relative residual.

The correspondence ``phi_0`` (eq. 2-4) is constant along the normalised gradient field
``T = grad u / |grad u|`` (eq. 1) and equals the centreline point on C (eq. 3). Eq. 4, the
anisotropic upwind average, only reads neighbours of lower potential, so visiting voxels by
increasing potential makes it a single ordered pass; it is written as a sparse unit
lower-triangular system and solved by one compiled triangular solve.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy
import SimpleITK as sitk
from scipy import ndimage, sparse
from scipy.sparse.linalg import cg, spsolve, spsolve_triangular

from ..arrays import unique
from ..errors import InputError
from ..geometry import ImageGeometry
from .centreline import Centreline

__all__ = [
    "CENTRELINE_POTENTIAL",
    "SURFACE_POTENTIAL",
    "Correspondence",
    "Domain",
    "LaplaceSolution",
    "build_domain",
    "eulerian_correspondence",
    "laplace_system",
    "solve_laplace",
    "surface_correspondence",
    "voxelise_centreline",
]

CENTRELINE_POTENTIAL = 0.0  # V
SURFACE_POTENTIAL = 10000.0  # V
REPORT_EVERY = 25  # Laplace iterations between progress reports (and cancel checks)
CASCADE_MIN_UNKNOWNS = 200_000  # below this, start from the distance-ratio guess instead of a coarser grid
_OUTSIDE = -1  # code of voxels outside R that are not on S


def require_pyamg():
    """pyamg, which only the optional ``amg`` solver needs (not installed in Slicer by default)."""
    try:
        import pyamg
    except ImportError as error:
        msg = "the 'amg' Laplace solver needs pyamg (pip install pyamg); the default 'cg' solver does not"
        raise InputError(msg) from error
    return pyamg


def voxelise_centreline(
    centreline: Centreline, lumen: np.ndarray, geometry: ImageGeometry
) -> tuple[np.ndarray, np.ndarray]:
    """Voxels of the lumen crossed by the centreline spline, with their nearest spline points.

    Returns
    -------
    flat_index, points_lps
        Sorted flat indices into ``lumen`` of the centreline voxels C and, for each, the LPS
        point of ``f_c`` nearest to its centre (the boundary value of eq. 3).
    """
    step = 0.2 * min(geometry.spacing)
    count = int(np.ceil(centreline.length / step)) + 1
    s = np.linspace(0.0, centreline.length, count, endpoint=not centreline.closed)
    position, _, _ = centreline.frame_at(s)
    zyx = np.rint(geometry.lps_to_zyx(position)).astype(np.int64)
    inside = np.all((zyx >= 0) & (zyx < np.asarray(lumen.shape)[None, :]), axis=1)
    flat = unique(np.ravel_multi_index(tuple(zyx[inside].T), lumen.shape))
    flat = flat[lumen.reshape(-1)[flat] != 0]
    if flat.size == 0:
        msg = "the centreline does not pass through the lumen"
        raise InputError(msg)
    centres = geometry.zyx_to_lps(np.stack(np.unravel_index(flat, lumen.shape), axis=1))
    foot, _, _ = centreline.frame_at(centreline.locate(centres))
    return flat, foot


def _face_strides(shape) -> list[int]:
    """Flat offsets of the 6 face neighbours, ordered -z, -y, -x, +x, +y, +z (increasing)."""
    strides = (shape[1] * shape[2], shape[2], 1)
    return [-strides[0], -strides[1], -strides[2], strides[2], strides[1], strides[0]]


@dataclass
class Domain:
    """The voxel problem: R \\ C (unknowns), S (shell) and C on one grid.

    Attributes
    ----------
    shape
        Grid shape ``[z, y, x]``.
    code
        ``int32`` per voxel: node number (unknowns ``0 .. n_unknown-1``, then S), ``-1`` for
        other voxels outside R, ``-2 - k`` for centreline voxel ``k``.
    node_flat
        Flat grid index of each node.
    n_unknown
        Number of voxels of R \\ C.
    centre_flat
        Flat grid indices of C.
    """

    shape: tuple[int, int, int]
    code: np.ndarray
    node_flat: np.ndarray
    n_unknown: int
    centre_flat: np.ndarray

    @property
    def shell_flat(self) -> np.ndarray:
        return self.node_flat[self.n_unknown :]

    def labels(self) -> np.ndarray:
        """``uint8`` grid: 0 outside R, 1 in R \\ C, 2 on C."""
        labels = np.zeros(self.code.size, dtype=np.uint8)
        labels[self.node_flat[: self.n_unknown]] = 1
        labels[self.centre_flat] = 2
        return labels.reshape(self.shape)


def build_domain(lumen: np.ndarray, centre_flat: np.ndarray) -> Domain:
    """Number the unknowns, the shell S and the centreline voxels of a padded lumen grid."""
    inside = np.asarray(lumen) != 0
    for axis in range(3):
        if inside.shape[axis] < 3 or inside.take([0, -1], axis=axis).any():
            msg = "the lumen touches the grid border; pad the grid by at least one voxel"
            raise ValueError(msg)
    flat_inside = inside.reshape(-1)
    is_centre = np.zeros(flat_inside.size, dtype=bool)
    is_centre[centre_flat] = True
    unknown = np.flatnonzero(flat_inside & ~is_centre)
    if unknown.size == 0:
        msg = "the lumen has no voxels off the centreline"
        raise InputError(msg)
    marked = np.zeros(flat_inside.size, dtype=bool)
    lumen_flat = np.flatnonzero(flat_inside)
    for stride in _face_strides(inside.shape):
        marked[lumen_flat + stride] = True
    shell = np.flatnonzero(marked & ~flat_inside)
    del marked, is_centre
    code = np.full(flat_inside.size, _OUTSIDE, dtype=np.int32)
    node_flat = np.concatenate([unknown, shell])
    code[node_flat] = np.arange(node_flat.size, dtype=np.int32)
    code[centre_flat] = -2 - np.arange(centre_flat.size, dtype=np.int32)
    return Domain(tuple(inside.shape), code, node_flat, int(unknown.size), np.asarray(centre_flat))


@dataclass
class LaplaceSolution:
    """Potential ``u`` on R \\ C (node order of the :class:`Domain`).

    Attributes
    ----------
    potential
        Solved potential (V) of the unknowns.
    iterations
        Conjugate-gradient iterations on the finest grid.
    relative_residual
        Final ``|b - A u| / |b|``.
    levels
        Unknowns on each grid of the cascade, finest first.
    """

    potential: np.ndarray
    iterations: int
    relative_residual: float
    levels: tuple[int, ...] = ()


def laplace_system(domain: Domain, geometry: ImageGeometry, *, dtype=np.float64) -> tuple[sparse.csr_array, np.ndarray]:
    """The 7-point anisotropic Laplacian on R \\ C (symmetric positive definite) and its right side.

    Each row is ``sum_n w_n (u_p - u_n) = 0`` with ``w = min(h)^2 / h_axis^2``; neighbours on C
    contribute 0 V and neighbours outside R 10000 V to the right-hand side. Every row has 7
    entries: a neighbour that is not an unknown leaves an explicit zero in the diagonal's column,
    so the matrix is built without compressing 7 N entries (the product is the same; the rows are
    not canonical, which only pyamg needs: :func:`solve_laplace` sums the duplicates for it).
    """
    count = domain.n_unknown
    unknown = domain.node_flat[:count]
    h = geometry.spacing_zyx
    scale = min(h) ** 2  # keeps the coefficients near 1
    axis_of = (0, 1, 2, 2, 1, 0)
    rows = np.arange(count, dtype=np.int32)
    columns = np.empty((count, 7), dtype=np.int32)
    values = np.empty((count, 7), dtype=dtype)
    rhs = np.zeros(count, dtype=np.float64)
    diagonal = 0.0
    slots = (0, 1, 2, 4, 5, 6)  # slot 3 is the diagonal
    for slot, stride, axis in zip(slots, _face_strides(domain.shape), axis_of):
        weight = scale / h[axis] ** 2
        diagonal += weight
        neighbour = domain.code[unknown + stride]
        uncoupled = (neighbour < 0) | (neighbour >= count)
        columns[:, slot] = np.where(uncoupled, rows, neighbour)
        values[:, slot] = np.where(uncoupled, 0.0, -weight)
        outside = (neighbour == _OUTSIDE) | (neighbour >= count)
        rhs[outside] += weight * SURFACE_POTENTIAL
    columns[:, 3] = rows
    values[:, 3] = diagonal
    index_type = np.int32 if 7 * count < np.iinfo(np.int32).max else np.int64
    indptr = np.arange(0, 7 * count + 1, 7, dtype=index_type)
    matrix = sparse.csr_array(
        (values.reshape(-1), columns.reshape(-1).astype(index_type, copy=False), indptr), shape=(count, count)
    )
    return matrix, rhs.astype(dtype)


def solve_laplace(
    domain: Domain,
    geometry: ImageGeometry,
    *,
    tolerance: float = 1e-4,
    solver: str = "cg",
    max_iterations: int = 5000,
    surface_distance: np.ndarray | None = None,
    dtype=np.float32,
    report: Callable[[float], None] | None = None,
) -> LaplaceSolution:
    """Solve Laplace's equation on R \\ C with u = 0 V on C and u = 10000 V outside R.

    Parameters
    ----------
    domain
        Output of :func:`build_domain`.
    geometry
        Grid of ``domain`` (its spacing weights the stencil).
    tolerance
        Relative residual ``|b - A u| / |b|`` at which the iteration stops. At 1e-4 the
        surface voxels' centreline points agree with a float64 1e-9 solve to 0.08 mm (99th
        percentile) on the tube phantom and 0.5 mm on the real colon, where 0.2 % of them sit
        on watershed lines and move to another stretch of the centreline at any tolerance
        (``benchmarks/laplace_tolerance.py``).
    solver
        ``"cg"``: conjugate gradients from the cascadic initial guess; ``"amg"``: conjugate
        gradients preconditioned by pyamg smoothed aggregation (fewer iterations, costly setup).
    max_iterations
        Iteration cap; stopping short of ``tolerance`` raises.
    surface_distance
        Optional distance map (mm) to the nearest voxel outside R on the same grid, reused for
        the initial guess on small problems.
    dtype
        Floating type of the iteration (float32 halves the memory traffic).
    report
        Called every :data:`REPORT_EVERY` iterations with a rough fraction done; it may raise
        (:class:`~ColonTextureLib.errors.CancelledError`) to stop the solve.

    Returns
    -------
    LaplaceSolution
    """
    matrix, rhs = laplace_system(domain, geometry, dtype=dtype)
    levels: tuple[int, ...] = ()
    if domain.n_unknown > CASCADE_MIN_UNKNOWNS and min(domain.shape) >= 8:
        initial, levels = _coarse_potential(domain, geometry, tolerance=tolerance, dtype=dtype)
    else:
        initial = _initial_potential(domain, geometry, surface_distance)
    initial = initial.astype(dtype)
    counter = [0]

    def count(_) -> None:
        counter[0] += 1
        if report is not None and counter[0] % REPORT_EVERY == 0:
            report(counter[0] / (counter[0] + 100.0))  # iterations to go are unknown: approach 1

    if solver == "amg":
        canonical = matrix.copy()
        canonical.sum_duplicates()
        canonical.eliminate_zeros()
        hierarchy = require_pyamg().smoothed_aggregation_solver(
            canonical,
            symmetry="symmetric",
            max_coarse=500,
            smooth=("jacobi", {"weighting": "local"}),
            improve_candidates=None,
        )
        residuals: list[float] = []
        potential = hierarchy.solve(
            rhs, x0=initial, tol=tolerance, maxiter=max_iterations, accel="cg", residuals=residuals,
            callback=lambda _: count(None),
        )  # fmt: skip
        iterations = len(residuals) - 1
    elif solver == "cg":
        potential, _ = cg(matrix, rhs, x0=initial, rtol=tolerance, maxiter=max_iterations, callback=count)
        iterations = counter[0]
    else:
        msg = f"unknown Laplace solver {solver!r} (use 'cg' or 'amg')"
        raise ValueError(msg)
    relative = float(np.linalg.norm(rhs - matrix @ potential) / np.linalg.norm(rhs))
    if not np.all(np.isfinite(potential)) or relative > 10 * tolerance:
        msg = f"Laplace solve did not converge (relative residual {relative:.2e} after {iterations} iterations)"
        raise RuntimeError(msg)
    return LaplaceSolution(np.asarray(potential, dtype=np.float64), iterations, relative, (domain.n_unknown, *levels))


def _coarse_potential(
    domain: Domain, geometry: ImageGeometry, *, tolerance: float, dtype
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Initial guess from the same problem on a grid twice as coarse (cascadic multigrid).

    A coarse voxel is lumen when at least half of its 8 fine voxels are, and centreline when
    any of them is. The coarse potential is interpolated trilinearly at the fine unknowns, so
    fine conjugate gradients only have to remove the short-wavelength error.
    """
    labels = domain.labels()
    padded_shape = [n + (n % 2) for n in labels.shape]
    padded = np.zeros(padded_shape, dtype=np.uint8)
    padded[: labels.shape[0], : labels.shape[1], : labels.shape[2]] = labels
    del labels
    blocks = padded.reshape(padded_shape[0] // 2, 2, padded_shape[1] // 2, 2, padded_shape[2] // 2, 2)
    lumen_count = (blocks != 0).sum(axis=(1, 3, 5), dtype=np.uint8)
    centre_any = (blocks == 2).any(axis=(1, 3, 5))
    del blocks, padded
    coarse_lumen = np.pad((lumen_count >= 4) | centre_any, 1)  # keep a boundary layer round the lumen
    coarse_centre = np.flatnonzero(np.pad(centre_any, 1))
    del lumen_count, centre_any
    origin = geometry.zyx_to_lps(np.array([[-1.5, -1.5, -1.5]]))[0]  # coarse index 0 after padding
    coarse_geometry = ImageGeometry(
        coarse_lumen.shape, tuple(2.0 * np.asarray(geometry.spacing)), tuple(origin), geometry.direction
    )
    coarse = build_domain(coarse_lumen, coarse_centre)
    solution = solve_laplace(coarse, coarse_geometry, tolerance=tolerance, dtype=dtype)
    field = np.full(coarse.code.size, SURFACE_POTENTIAL, dtype=np.float32)
    field[coarse.centre_flat] = CENTRELINE_POTENTIAL
    field[coarse.node_flat[: coarse.n_unknown]] = solution.potential
    field = field.reshape(coarse.shape)
    del coarse
    fine_zyx = np.stack(np.unravel_index(domain.node_flat[: domain.n_unknown], domain.shape), axis=0)
    coarse_zyx = (fine_zyx.astype(np.float32) - 0.5) / 2.0 + 1.0
    del fine_zyx
    guess = ndimage.map_coordinates(field, coarse_zyx, order=1, mode="nearest")
    return guess.astype(np.float64), solution.levels


def _initial_potential(
    domain: Domain, geometry: ImageGeometry, surface_distance: np.ndarray | None = None
) -> np.ndarray:
    """Distance-ratio guess u0 = 10000 d_C / (d_C + d_S): already close to harmonic."""
    unknown = domain.node_flat[: domain.n_unknown]

    def distance_to(flat_mask: np.ndarray) -> np.ndarray:
        image = geometry.to_sitk(flat_mask.reshape(domain.shape).astype(np.uint8))
        signed = sitk.SignedMaurerDistanceMap(
            image, insideIsPositive=False, squaredDistance=False, useImageSpacing=True
        )
        return np.maximum(sitk.GetArrayFromImage(signed).reshape(-1)[unknown], 0.0)

    centre = np.zeros(domain.code.size, dtype=bool)
    centre[domain.centre_flat] = True
    to_centre = distance_to(centre)
    if surface_distance is None:
        to_surface = distance_to((domain.code == _OUTSIDE) | (domain.code >= domain.n_unknown))
    else:
        to_surface = surface_distance.reshape(-1)[unknown].astype(float)
    return SURFACE_POTENTIAL * to_centre / np.maximum(to_centre + to_surface, 1e-9)


@dataclass
class Correspondence:
    """``phi_0`` at the surface voxels: the inner layer (R voxels touching S) and S itself.

    Attributes
    ----------
    surface_flat
        Flat grid indices of the surface voxels.
    surface_lps
        Their centres in LPS mm (X_0).
    centreline_lps
        ``phi_0(X_0)``: the corresponding centreline points (X_c, eq. 5); NaN where unresolved.
    unresolved
        Surface voxels with no upwind path to C.
    node_phi
        ``phi_0`` at every node of the :class:`Domain` (float32; only with ``keep_nodes``), so the
        correspondence of any voxel of R or S can be looked up (handle repair needs it).
    """

    surface_flat: np.ndarray
    surface_lps: np.ndarray
    centreline_lps: np.ndarray
    unresolved: int
    node_phi: np.ndarray | None = None


def eulerian_correspondence(
    domain: Domain,
    geometry: ImageGeometry,
    laplace: LaplaceSolution,
    centre_lps: np.ndarray,
    *,
    keep_nodes: bool = False,
) -> Correspondence:
    """Solve eq. 2-4 for ``phi_0`` over R \\ C and S, and return it at the surface voxels.

    Eq. 4 at voxel p with spacing (a, b, c) averages ``phi_0`` at the upwind neighbour of each
    axis (the one of lower potential) with weights ``bc|T_x|, ac|T_y|, ab|T_z|``. Since T is
    ``grad u`` normalised, these are proportional to ``|du/dx| / a`` etc. A neighbour is only
    used if its potential is strictly lower than p's, so ordering the voxels by potential
    makes the system unit lower-triangular: one ordered pass solves it. ``keep_nodes`` keeps
    ``phi_0`` at every node (:attr:`Correspondence.node_phi`).
    """
    code = domain.code
    nodes = domain.node_flat
    count = nodes.size
    node_u = np.concatenate([laplace.potential, np.full(count - domain.n_unknown, SURFACE_POTENTIAL)])

    def potential_at(neighbour_code: np.ndarray) -> np.ndarray:
        values = np.where(neighbour_code <= -2, CENTRELINE_POTENTIAL, SURFACE_POTENTIAL)
        is_node = neighbour_code >= 0
        values[is_node] = node_u[neighbour_code[is_node]]
        return values

    h = geometry.spacing_zyx
    strides = _face_strides(domain.shape)
    upwind = np.empty((count, 3), dtype=np.int32)  # codes of the upwind neighbour on each axis
    weights = np.empty((count, 3))
    lower = np.empty((count, 3), dtype=bool)
    for axis in range(3):
        minus = code[nodes + strides[axis]]
        plus = code[nodes + strides[5 - axis]]
        u_minus, u_plus = potential_at(minus), potential_at(plus)
        lower_is_minus = u_minus <= u_plus
        upwind[:, axis] = np.where(lower_is_minus, minus, plus)
        lower[:, axis] = np.where(lower_is_minus, u_minus, u_plus) < node_u
        weights[:, axis] = np.abs(u_plus - u_minus) / (2.0 * h[axis] * h[axis])  # |du/da| / spacing_a
    del minus, plus, u_minus, u_plus, lower_is_minus
    weights[~lower] = 0.0
    total = weights.sum(axis=1)
    # zero gradient on every axis that has a lower neighbour: weigh those neighbours equally
    stuck = total <= 0
    weights[stuck] = lower[stuck]
    pits = np.flatnonzero(~lower.any(axis=1))
    del lower
    isolated = _pit_upwind(pits, nodes, node_u, code, domain.shape, geometry, potential_at, upwind, weights)
    weights /= np.maximum(weights.sum(axis=1), 1e-300)[:, None]

    # rows in order of increasing potential, so every upwind column precedes its row; equal
    # potentials never couple (a neighbour must be strictly lower), so ties may fall in any order
    order = np.argsort(node_u)
    position = np.empty(count, dtype=np.int32)
    position[order] = np.arange(count, dtype=np.int32)
    upwind, weights = np.take(upwind, order, axis=0), np.take(weights, order, axis=0)  # (take: 3x a fancy index)
    on_centre = (weights > 0) & (upwind <= -2)
    rows, slots = np.nonzero(on_centre)
    rhs = np.zeros((count, 3))
    np.add.at(rhs, rows, weights[rows, slots, None] * centre_lps[-2 - upwind[rows, slots]])
    free = (weights > 0) & (upwind >= 0)
    columns = np.empty((count, 4), dtype=np.int32)
    columns[:, :3] = position[np.where(free, upwind, 0)]
    columns[:, 3] = np.arange(count, dtype=np.int32)  # unit diagonal
    values = np.empty((count, 4))
    np.negative(weights, out=values[:, :3])
    values[:, 3] = 1.0
    keep = np.concatenate([free, np.ones((count, 1), dtype=bool)], axis=1)
    del upwind, weights, free, on_centre
    index_type = np.int32 if 4 * count < np.iinfo(np.int32).max else np.int64  # avoid an int64 upcast
    indptr = np.concatenate([[0], np.cumsum(keep.sum(axis=1), dtype=np.int64)]).astype(index_type)
    matrix = sparse.csr_array(
        (values[keep], columns[keep].astype(index_type, copy=False), indptr), shape=(count, count)
    )
    del columns, values, keep
    phi = _solve_unit_lower(matrix, rhs)
    phi = np.asarray(phi).reshape(count, 3)
    phi = np.stack([np.take(phi[:, k], position) for k in range(3)], axis=1)  # node order (by column: phi is F-ordered)
    phi[isolated] = np.nan

    # surface voxels: S and the voxels of R with a face neighbour on S
    shell = domain.shell_flat
    marked = np.zeros(code.size, dtype=bool)
    for stride in strides:
        marked[shell + stride] = True
    marked &= (code != _OUTSIDE) & (code < domain.n_unknown)
    inner = np.flatnonzero(marked)
    del marked
    correspondence = _at_voxels(np.concatenate([inner, shell]), domain, phi, centre_lps, geometry)
    if keep_nodes:
        correspondence.node_phi = phi.astype(np.float32)
    return correspondence


# SciPy's spsolve_triangular is compiled from 1.14; before (Slicer 5.8 and 5.10 bundle 1.13.1) it loops in
# Python, 7x slower here than SuperLU on the triangular matrix in its own order (no pivoting happens:
# the diagonal is 1 and no off-diagonal weight exceeds 1)
_COMPILED_TRIANGULAR = tuple(int(p) for p in scipy.__version__.split(".")[:2]) >= (1, 14)


def _solve_unit_lower(matrix: sparse.csr_array, rhs: np.ndarray, *, block_rows: int = 500_000) -> np.ndarray:
    """``matrix^-1 rhs`` for a unit lower-triangular CSR ``matrix`` (the ordered pass of eq. 4).

    Without the compiled solver, SuperLU solves ``block_rows`` rows at a time (its memory grows with
    the rows it holds: the whole 7.5 M-row pass at once took 3 GB more), each block after moving the
    columns already solved to the right-hand side.
    """
    if _COMPILED_TRIANGULAR:
        return spsolve_triangular(matrix, rhs, lower=True, unit_diagonal=True, overwrite_A=True, overwrite_b=True)
    matrix = sparse.csr_matrix(matrix)
    solution = np.empty(rhs.shape)
    for start in range(0, matrix.shape[0], block_rows):
        stop = min(start + block_rows, matrix.shape[0])
        rows = matrix[start:stop]
        right = rhs[start:stop] - rows[:, :start] @ solution[:start] if start else rhs[start:stop]
        block = sparse.csc_matrix(rows[:, start:stop])
        solution[start:stop] = np.asarray(spsolve(block, right, permc_spec="NATURAL")).reshape(stop - start, -1)
    return solution


def _at_voxels(flat: np.ndarray, domain: Domain, node_phi: np.ndarray, centre_lps: np.ndarray, geometry):
    """The correspondence at voxels of R or S (flat indices), looked up in the nodes' ``phi_0``."""
    voxel_code = domain.code[flat]
    if np.any(voxel_code == _OUTSIDE):
        msg = "a voxel outside R and S has no correspondence"
        raise ValueError(msg)
    voxel_phi = np.empty((flat.size, 3))
    on_centre = voxel_code <= -2
    voxel_phi[on_centre] = centre_lps[-2 - voxel_code[on_centre]]
    voxel_phi[~on_centre] = node_phi[voxel_code[~on_centre]]
    lps = geometry.zyx_to_lps(np.stack(np.unravel_index(flat, domain.shape), axis=1))
    unresolved = int(np.count_nonzero(~np.isfinite(voxel_phi).all(axis=1)))
    return Correspondence(flat, lps, voxel_phi, unresolved)


def surface_correspondence_within(
    lumen: np.ndarray,
    domain: Domain,
    correspondence: Correspondence,
    centre_lps: np.ndarray,
    geometry: ImageGeometry,
) -> Correspondence:
    """The correspondence at the surface voxels of ``lumen``, a part of the domain's lumen.

    After handle repair removes voxels of R, the new surface voxels (the removed voxels next to
    the lumen, and the lumen voxels next to them) all lie in R or S, so their ``phi_0`` is the
    one already solved (needs ``keep_nodes``): no second Laplace solve.
    """
    if correspondence.node_phi is None:
        msg = "the correspondence was solved without keep_nodes"
        raise ValueError(msg)
    inside = (np.asarray(lumen) != 0).reshape(-1)
    voxels = np.flatnonzero(inside)
    inner = np.zeros(inside.size, dtype=bool)
    shell = np.zeros(inside.size, dtype=bool)
    for stride in _face_strides(domain.shape):
        outside = ~inside[voxels + stride]
        inner[voxels[outside]] = True
        shell[voxels[outside] + stride] = True
    flat = np.concatenate([np.flatnonzero(inner), np.flatnonzero(shell)])
    return _at_voxels(flat, domain, correspondence.node_phi, centre_lps, geometry)


def _pit_upwind(
    pits: np.ndarray,
    nodes: np.ndarray,
    node_u: np.ndarray,
    code: np.ndarray,
    shape,
    geometry,
    potential_at,
    upwind: np.ndarray,
    weights: np.ndarray,
) -> np.ndarray:
    """Give voxels with no lower face neighbour (pits) upwind neighbours from a wider cube.

    A harmonic potential has no interior minimum, but an iterative solve can leave shallow pits
    where the potential is nearly flat (deep pouches close to 10000 V). A pit takes up to three
    of the lowest strictly lower voxels of its 26-neighbourhood (or 5 x 5 x 5 cube), weighted by
    inverse distance; being lower, they still precede it in the ordered pass. Pits with no lower
    voxel in reach are returned (their correspondence is left undefined).
    """
    remaining = pits
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    for radius in (1, 2):
        if remaining.size == 0:
            break
        steps = np.array(
            [
                (dz, dy, dx)
                for dz in range(-radius, radius + 1)
                for dy in range(-radius, radius + 1)
                for dx in range(-radius, radius + 1)
                if (dz, dy, dx) != (0, 0, 0)
            ]
        )
        lengths = np.linalg.norm(steps * np.asarray(geometry.spacing_zyx), axis=1)
        neighbour = code[nodes[remaining][:, None] + (steps @ strides)[None, :]]
        u = potential_at(neighbour.reshape(-1)).reshape(neighbour.shape)
        lower = u < node_u[remaining][:, None]
        u = np.where(lower, u, np.inf)
        pick = np.argsort(u, axis=1)[:, :3]
        chosen = np.take_along_axis(lower, pick, axis=1)
        weight = np.where(chosen, 1.0 / lengths[pick], 0.0)
        found = chosen.any(axis=1)
        rows = remaining[found]
        upwind[rows] = np.take_along_axis(neighbour, pick, axis=1)[found]
        weights[rows] = weight[found]
        remaining = remaining[~found]
    return remaining


def surface_correspondence(
    lumen: np.ndarray,
    geometry: ImageGeometry,
    centreline: Centreline,
    *,
    tolerance: float = 1e-4,
    solver: str = "cg",
    surface_distance: np.ndarray | None = None,
) -> tuple[Correspondence, LaplaceSolution, int]:
    """Voxelise the centreline, solve Laplace, then the Eulerian PDE: ``phi_0`` at the surface voxels.

    Returns the correspondence, the Laplace solution and the number of centreline voxels.
    """
    centre_flat, centre_lps = voxelise_centreline(centreline, lumen, geometry)
    domain = build_domain(lumen, centre_flat)
    laplace = solve_laplace(domain, geometry, tolerance=tolerance, solver=solver, surface_distance=surface_distance)
    correspondence = eulerian_correspondence(domain, geometry, laplace, centre_lps)
    return correspondence, laplace, int(centre_flat.size)
