"""Paper section 2.4: Laplace's equation between the centreline and the lumen's outer boundary.

The potential ``u`` is 0 V on the voxelised centreline C and 10000 V on every voxel outside the
lumen R (its face neighbours of R form the external boundary S); Laplace's equation is solved over
R \\ C with the 7-point stencil weighted for anisotropic spacing. The voxel problem, R \\ C, S and
C numbered on one grid, is :class:`ColonTextureLib.stages.correspondence.Domain`; this module is
its solver. The same problem is posed on grids twice, four times, ... as coarse; conjugate
gradients, preconditioned by one geometric multigrid V-cycle over those grids, start on each grid
from the coarser grid's solution (full multigrid) and stop at a stated relative residual.
:mod:`ColonTextureLib.stages.correspondence` then follows the potential's gradient (eq. 1-4).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np
import SimpleITK as sitk
from scipy import ndimage, sparse
from scipy.sparse.linalg import LinearOperator, cg, splu

from ..arrays import Threads, return_free_memory, worker_threads
from ..errors import InputError
from ..geometry import ImageGeometry

__all__ = [
    "CENTRELINE_POTENTIAL",
    "SOLVERS",
    "SURFACE_POTENTIAL",
    "LaplaceDomain",
    "LaplaceSolution",
    "laplace_system",
    "require_pyamg",
    "solve_laplace",
]

CENTRELINE_POTENTIAL = 0.0  # V
SURFACE_POTENTIAL = 10000.0  # V
REPORT_EVERY = 25  # Laplace iterations between progress reports (and cancel checks)
CASCADE_MIN_UNKNOWNS = 200_000  # 'cg': below this, start from the distance-ratio guess instead of a coarser grid
SOLVERS = ("multigrid", "cg", "amg")
# the multigrid V-cycle (solver 'multigrid')
DIRECT_SOLVE_UNKNOWNS = 20_000  # grids are coarsened until this many unknowns remain, then factorised
JACOBI_WEIGHT = 0.8  # damped Jacobi smoothing (near 6/7, the weight that damps the 7-point stencil's roughest error)
SMOOTHING_SWEEPS = 1  # Jacobi sweeps before and after each coarse-grid correction
COARSE_CORRECTION = 0.5  # the coarse grid's own stencil is about half of the Galerkin P^T A P (3-D, trilinear P)
COARSEST_JACOBI_SWEEPS = 20  # where a grid too large to factorise cannot be coarsened further
SYSTEM_BLOCK_ROWS = 500_000  # rows built, and multiplied by a thread, at a time (small temporaries, in cache)


def require_pyamg():
    """pyamg, which only the optional ``amg`` solver needs (not installed in Slicer by default)."""
    try:
        import pyamg  # (optional: only the amg solver needs pyamg)
    except ImportError as error:
        msg = "the 'amg' Laplace solver needs pyamg (pip install pyamg); the default 'cg' solver does not"
        raise InputError(msg) from error
    return pyamg


class LaplaceDomain(Protocol):
    """The voxel problem as the solver reads it (:class:`ColonTextureLib.stages.correspondence.Domain`).

    ``code`` numbers every voxel of the grid: the unknowns (R \\ C) ``0 .. n_unknown-1``, then
    the voxels of S, ``OUTSIDE`` for the other voxels outside R, ``-2 - k`` for centreline voxel
    ``k``; ``coarser`` poses the same problem on a grid twice as coarse.
    """

    OUTSIDE: ClassVar[int]
    shape: tuple[int, int, int]
    node_flat: np.ndarray
    n_unknown: int
    centre_flat: np.ndarray

    @property
    def size(self) -> int: ...

    @property
    def code(self) -> np.ndarray: ...

    def release_code(self) -> None: ...

    def face_strides(self) -> list[int]: ...

    def coarser(self, geometry: ImageGeometry) -> tuple[LaplaceDomain, ImageGeometry]: ...


@dataclass
class LaplaceSolution:
    """Potential ``u`` on R \\ C (node order of the :class:`LaplaceDomain`).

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


def _stencil_weights(geometry: ImageGeometry) -> np.ndarray:
    """Weights ``min(h)^2 / h_axis^2`` of the 7 stencil slots -z, -y, -x, (diagonal: 0), +x, +y, +z;
    their sum is every row's diagonal."""
    h = geometry.spacing_zyx
    scale = min(h) ** 2  # keeps the coefficients near 1
    return np.array([0.0 if axis is None else scale / h[axis] ** 2 for axis in (0, 1, 2, None, 2, 1, 0)])


def laplace_system(
    domain: LaplaceDomain, geometry: ImageGeometry, *, dtype=np.float64, deficit: bool = False
) -> tuple[sparse.csr_array, np.ndarray]:
    """The 7-point anisotropic Laplacian on R \\ C (symmetric positive definite) and its right side.

    Each row is ``sum_n w_n (u_p - u_n) = 0`` with ``w = min(h)^2 / h_axis^2``; neighbours on C
    contribute 0 V and neighbours outside R 10000 V to the right-hand side. Every row has 7
    entries: a neighbour that is not an unknown leaves an explicit zero in the diagonal's column,
    so the matrix is built without compressing 7 N entries (the product is the same; the rows are
    not canonical, which only pyamg needs: :func:`solve_laplace` sums the duplicates for it).
    ``deficit`` gives the right-hand side of ``10000 V - u`` instead (10000 V on C, 0 V outside R):
    the same matrix, and a float32 value near the wall that keeps its digits where u is nearly
    10000 V (deep pouches, where float32 u rounds to 10000 V and the ordered pass finds no way down).
    """
    blocks, rhs = _laplace_blocks(domain, geometry, dtype, deficit, Threads())
    return blocks.to_csr(), rhs


def _laplace_blocks(domain, geometry, dtype, deficit: bool, threads: Threads) -> tuple[_RowBlocks, np.ndarray]:
    """:func:`laplace_system`'s matrix as row blocks, built side by side on ``threads``."""
    count = domain.n_unknown
    unknown = domain.node_flat[:count]
    # slots in column order -z, -y, -x, diagonal, +x, +y, +z (the diagonal's offset and weight are unused)
    offsets = np.array([*domain.face_strides()[:3], 0, *domain.face_strides()[3:]], dtype=np.int64)
    weights = _stencil_weights(geometry)
    diagonal = float(weights.sum())
    coupling = (-weights).astype(dtype)[None, :]  # (the matrix's type from the start: no float64 block)
    index_type = np.int32 if 7 * count < np.iinfo(np.int32).max else np.int64
    rhs = np.zeros(count, dtype=np.float64)
    code, outside = domain.code, domain.OUTSIDE  # (read once here: the blocks run on threads)

    def block(start: int, stop: int) -> sparse.csr_array:  # the (rows, 7) writes stay contiguous
        rows = np.arange(start, stop, dtype=index_type)
        neighbour = code[unknown[start:stop, None] + offsets[None, :]]
        uncoupled = (neighbour < 0) | (neighbour >= count)
        uncoupled[:, 3] = True
        columns = np.where(uncoupled, rows[:, None], neighbour).astype(index_type, copy=False)
        values = np.where(uncoupled, coupling.dtype.type(0), coupling)
        values[:, 3] = diagonal
        # the boundary neighbours that are not at 0 V: outside R for u, on C for 10000 V - u
        held = (neighbour <= -2) if deficit else (neighbour == outside) | (neighbour >= count)
        # the held neighbours' weights summed slot by slot, in the order NumPy's sum along the row
        # took them (the same digits, without a (rows, 7) float64 temporary)
        total = np.zeros(stop - start)
        for slot in (0, 1, 2, 4, 5, 6):
            total += held[:, slot] * weights[slot]
        rhs[start:stop] = total * SURFACE_POTENTIAL
        return _fixed_width_rows(values, columns, count)

    return _RowBlocks.build(block, count, count, threads), rhs.astype(dtype)


def _fixed_width_rows(values: np.ndarray, columns: np.ndarray, column_count: int) -> sparse.csr_array:
    """A CSR matrix from ``(rows, k)`` arrays of values and columns (k entries in every row)."""
    rows, width = values.shape
    indptr = np.arange(0, width * rows + 1, width, dtype=columns.dtype)
    return sparse.csr_array((values.reshape(-1), columns.reshape(-1), indptr), shape=(rows, column_count))


def solve_laplace(
    domain: LaplaceDomain,
    geometry: ImageGeometry,
    *,
    tolerance: float = 1e-6,
    solver: str = "multigrid",
    max_iterations: int = 5000,
    surface_distance: np.ndarray | None = None,
    dtype=np.float32,
    report: Callable[[float], None] | None = None,
) -> LaplaceSolution:
    """Solve Laplace's equation on R \\ C with u = 0 V on C and u = 10000 V outside R.

    Parameters
    ----------
    domain
        Output of :func:`~ColonTextureLib.stages.correspondence.build_domain`.
    geometry
        Grid of ``domain`` (its spacing weights the stencil).
    tolerance
        Relative residual ``|b - A u| / |b|`` at which the iteration stops. At the default the
        surface voxels' centreline points are those of a far tighter float64 solve, and no voxel
        of a deep pouch is left without a way down to the centreline; looser, the potential in a
        pouch is still off by more than the small deficit it has to resolve there, and surface
        voxels of a real colon are left unresolved (``benchmarks/laplace_tolerance.py`` measures
        both).
    solver
        ``"multigrid"`` (default): conjugate gradients preconditioned by a geometric multigrid
        V-cycle, started on each grid from the next coarser grid's solution, for the deficit
        ``10000 V - u`` in ``dtype`` (a few iterations on the finest grid where plain conjugate
        gradients need many times more, and at the same residual its potential is closer to the
        exact one); ``"cg"``: unpreconditioned conjugate gradients from the cascadic initial
        guess; ``"amg"``: conjugate gradients preconditioned by pyamg smoothed aggregation
        (costly setup).
    max_iterations
        Iteration cap; stopping short of ``tolerance`` raises.
    surface_distance
        Optional distance map (mm) to the nearest voxel outside R on the same grid, reused for
        the ``cg`` and ``amg`` solvers' initial guess on small problems.
    dtype
        Floating type of the iteration (float32 halves the memory traffic).
    report
        Called with a rough fraction done as the solve goes on; it may raise
        (:class:`~ColonTextureLib.errors.CancelledError`) to stop the solve.

    Returns
    -------
    LaplaceSolution

    Examples
    --------
    >>> from ColonTextureLib.stages.correspondence import build_domain, voxelise_centreline
    >>> flat, _ = voxelise_centreline(centreline, lumen, geometry)  # doctest: +SKIP
    >>> solution = solve_laplace(build_domain(lumen, flat), geometry)  # doctest: +SKIP
    """
    if solver not in SOLVERS:
        msg = f"unknown Laplace solver {solver!r} (use one of {', '.join(SOLVERS)})"
        raise ValueError(msg)
    if solver == "multigrid":
        threads, levels = Threads(worker_threads()), []
        try:
            levels = _multigrid_levels(domain, geometry, dtype=dtype, threads=threads)
            if report is not None:
                report(0.3)  # the grids and their stencils are built: a good part of the solve
            deficit, iterations = _full_multigrid(levels, tolerance, max_iterations, report, threads)
            grid_unknowns = tuple(level.domain.n_unknown for level in levels)
            finest = levels[0]
            finest.prolongation, levels = None, []  # only the finest stencil is left to use
            deficit = deficit.astype(np.float64)
            # u's residual is the deficit's, negated; the tolerance is relative to u's right-hand side
            relative = finest.residual_norm(deficit, threads) / finest.rhs_norm
            finest = None
        finally:
            threads.close()
            levels = finest = []
            return_free_memory()  # the threads' freed row blocks
        potential = SURFACE_POTENTIAL - deficit
    else:
        matrix, rhs = laplace_system(domain, geometry, dtype=dtype)
        potential, iterations, coarser = _krylov(domain, geometry, matrix, rhs, tolerance=tolerance, solver=solver,
                                                 max_iterations=max_iterations, surface_distance=surface_distance,
                                                 dtype=dtype, report=report)  # fmt: skip
        grid_unknowns = (domain.n_unknown, *coarser)
        relative = _norm(rhs - matrix @ potential) / _norm(rhs)
    if not np.all(np.isfinite(potential)) or relative > 10 * tolerance:
        msg = f"Laplace solve did not converge (relative residual {relative:.2e} after {iterations} iterations)"
        raise RuntimeError(msg)
    return LaplaceSolution(np.asarray(potential, dtype=np.float64), iterations, relative, grid_unknowns)


def _krylov(domain, geometry, matrix, rhs, *, tolerance, solver, max_iterations, surface_distance, dtype, report):
    """The ``cg`` and ``amg`` solvers: potential, fine-grid iterations and the cascade's coarser grids."""
    levels: tuple[int, ...] = ()
    if domain.n_unknown > CASCADE_MIN_UNKNOWNS and min(domain.shape) >= 8:
        initial, levels = _coarse_potential(domain, geometry, tolerance=tolerance, dtype=dtype, solver=solver)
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
        return potential, len(residuals) - 1, levels
    potential, _ = cg(matrix, rhs, x0=initial, rtol=tolerance, maxiter=max_iterations, callback=count)
    return potential, counter[0], levels


def _coarse_potential(
    domain: LaplaceDomain, geometry: ImageGeometry, *, tolerance: float, dtype, solver: str = "cg"
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Initial guess from the same problem on a grid twice as coarse (cascadic multigrid).

    The coarse potential (:meth:`LaplaceDomain.coarser`'s grid) is interpolated trilinearly at the fine
    unknowns, so fine conjugate gradients only have to remove the short-wavelength error.
    """
    coarse, coarse_geometry = domain.coarser(geometry)
    solution = solve_laplace(coarse, coarse_geometry, tolerance=tolerance, dtype=dtype, solver=solver)
    field = np.full(coarse.size, SURFACE_POTENTIAL, dtype=np.float32)
    field[coarse.centre_flat] = CENTRELINE_POTENTIAL
    field[coarse.node_flat[: coarse.n_unknown]] = solution.potential
    field = field.reshape(coarse.shape)
    del coarse
    fine_zyx = np.stack(np.unravel_index(domain.node_flat[: domain.n_unknown], domain.shape), axis=0)
    coarse_zyx = (fine_zyx.astype(np.float32) - 0.5) / 2.0 + 1.0
    del fine_zyx
    guess = ndimage.map_coordinates(field, coarse_zyx, order=1, mode="nearest")
    return guess.astype(np.float64), solution.levels


# --- geometric multigrid ----------------------------------------------------------------------------


class _RowBlocks:
    """A sparse matrix held as blocks of :data:`SYSTEM_BLOCK_ROWS` rows, each with arrays of its own
    (SciPy copies a view of a much larger array), multiplied block by block on the threads."""

    def __init__(self, parts: list[sparse.csr_array], column_count: int) -> None:
        self.parts = parts
        stops = np.cumsum([part.shape[0] for part in parts])
        self.ranges = [(int(stop - part.shape[0]), int(stop)) for stop, part in zip(stops, parts)]
        self.shape = (int(stops[-1]) if parts else 0, column_count)
        self.dtype = parts[0].dtype

    @classmethod
    def build(cls, block: Callable[[int, int], sparse.csr_array], count: int, column_count: int, threads: Threads):
        """The matrix whose rows ``start:stop`` are ``block(start, stop)``."""
        starts = range(0, count, SYSTEM_BLOCK_ROWS)
        ranges = [(start, min(start + SYSTEM_BLOCK_ROWS, count)) for start in starts]
        return cls(threads.map(lambda k: block(*ranges[k]), len(ranges)), column_count)

    def to_csr(self) -> sparse.csr_array:
        return sparse.csr_array(sparse.vstack(self.parts, format="csr"))

    def add_to_diagonal(self, values: np.ndarray) -> None:
        """Add ``values`` to the diagonal, in place: slot 3 of each row's 7 (see :func:`_laplace_blocks`)."""
        for (start, stop), part in zip(self.ranges, self.parts):
            part.data[3::7] += values[start:stop].astype(part.dtype)

    def product(self, x: np.ndarray, threads: Threads, *, into: np.ndarray | None = None, scale: float = 1.0):
        """``matrix @ x``, or ``into += scale matrix @ x`` (in place)."""
        out = np.empty(self.shape[0], dtype=np.result_type(self.dtype, x.dtype)) if into is None else into

        def rows(k: int) -> None:
            start, stop = self.ranges[k]
            if into is None:
                out[start:stop] = self.parts[k] @ x
            else:
                out[start:stop] += scale * (self.parts[k] @ x)

        threads.map(rows, len(self.parts))
        return out


@dataclass
class _Level:
    """One grid of the multigrid hierarchy (finest first)."""

    domain: LaplaceDomain
    matrix: _RowBlocks
    rhs: np.ndarray  # of the deficit 10000 V - u (see laplace_system), which the V-cycle solves for
    diagonal: float | np.ndarray  # the rows' diagonal: the stencil's sum, per row on a coarse grid (_lump_sinks)
    rhs_norm: float  # |b| of u's right-hand side, to which the tolerance is relative
    prolongation: _RowBlocks | None = None  # from the next coarser grid: its unknowns, then 10000 V, then 0 V
    factor: object = None  # coarsest grid: its sparse LU factorisation

    def jacobi(self, correction: np.ndarray, residual: np.ndarray, threads: Threads) -> np.ndarray:
        """One damped Jacobi sweep on ``matrix correction = residual`` (a new vector: every block reads the old)."""
        step = JACOBI_WEIGHT / self.diagonal
        out = np.empty_like(correction)

        def rows(k: int) -> None:
            start, stop = self.matrix.ranges[k]
            weight = step if np.isscalar(step) else step[start:stop]
            out[start:stop] = correction[start:stop] + weight * self._residual_rows(k, correction, residual)

        threads.map(rows, len(self.matrix.parts))
        return out

    def restrict(self, correction: np.ndarray, residual: np.ndarray, threads: Threads) -> np.ndarray:
        """``P^T (residual - matrix correction)`` on the coarser grid's unknowns."""
        return _restricted(self, lambda k: self._residual_rows(k, correction, residual), threads)

    def residual_norm(self, x: np.ndarray, threads: Threads) -> float:
        """``|rhs - matrix x|`` in float64 (block by block: no float64 copy of the whole matrix)."""
        x = np.asarray(x, dtype=np.float64)  # a float64 x makes SciPy multiply a block in float64

        def rows(k: int) -> float:
            return float(np.sum(np.square(self._residual_rows(k, x, self.rhs))))

        return float(np.sqrt(sum(threads.map(rows, len(self.matrix.parts)))))

    def _residual_rows(self, k: int, x: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Block ``k`` of ``rhs - matrix x``."""
        start, stop = self.matrix.ranges[k]
        return rhs[start:stop] - self.matrix.parts[k] @ x


def _multigrid_levels(
    domain: LaplaceDomain, geometry: ImageGeometry, *, dtype, threads: Threads | None = None
) -> list[_Level]:
    """The grids, coarsened by :meth:`LaplaceDomain.coarser` until :data:`DIRECT_SOLVE_UNKNOWNS` remain."""
    threads = threads or Threads()
    levels = []
    while True:
        matrix, rhs = _laplace_blocks(domain, geometry, dtype, True, threads)
        # the grid's codes have served: its coarser grid needs only its nodes, and the interpolation
        # from that grid reads the coarser codes (the finest grid's are numbered again when next read)
        domain.release_code()
        # A (10000 V everywhere) = b_u + b_deficit gives u's right-hand side (A 1 in the matrix's own
        # type: a float64 vector would make SciPy copy the matrix to float64)
        ones = np.ones(matrix.shape[0], dtype=matrix.dtype)
        held = matrix.product(ones, threads).astype(np.float64) * SURFACE_POTENTIAL
        level = _Level(domain, matrix, rhs, float(_stencil_weights(geometry).sum()), _norm(held - rhs))
        del held
        levels.append(level)
        if domain.n_unknown <= DIRECT_SOLVE_UNKNOWNS or min(domain.shape) < 8:
            break
        try:
            coarse, coarse_geometry = domain.coarser(geometry)
        except InputError:  # nothing is left off the centreline on the coarser grid
            break
        level.prolongation = _prolongation(domain, coarse, dtype=dtype, threads=threads)
        domain, geometry = coarse, coarse_geometry
    _lump_sinks(levels, threads)
    coarsest = levels[-1]
    if coarsest.domain.n_unknown <= 4 * DIRECT_SOLVE_UNKNOWNS:
        canonical = sparse.csc_matrix(coarsest.matrix.to_csr().astype(np.float64))
        canonical.sum_duplicates()
        canonical.eliminate_zeros()
        coarsest.factor = splu(canonical)
    return levels


def _lump_sinks(levels: list[_Level], threads: Threads) -> None:
    """Give each coarse row at least the share of the Galerkin operator's row sum that is its own.

    A coarse grid drops what is thinner than its cells: a tissue strand across the lumen, a fold,
    the part of a wall a boundary cell half covers. The fine rows there are held by those voxels
    (their row sums, the weights to 10000 V and to C, are positive) and the coarse rows that stand
    for them are not, so the coarse correction overshoots there and the fine grid needs many more
    iterations. The row sums of ``P^T A P`` (one product each way, ``A`` the finer grid's operator
    as corrected) say how strongly each coarse row is held; a coarse row held less than
    :data:`COARSE_CORRECTION` of that gets the difference on its diagonal (only added: the matrix
    stays diagonally dominant, so positive definite). The problem solved is the finest grid's,
    unchanged; only the preconditioner is better.
    """
    for fine, coarse in zip(levels, levels[1:]):
        extra = _missing_sinks(fine, coarse, threads)
        coarse.matrix.add_to_diagonal(extra)
        coarse.diagonal = coarse.diagonal + extra


def _missing_sinks(fine: _Level, coarse: _Level, threads: Threads) -> np.ndarray:
    """How much less each coarse row is held than :data:`COARSE_CORRECTION` of ``(P^T A P) 1`` (or 0)."""
    dtype, count = coarse.rhs.dtype, coarse.domain.n_unknown
    # P 1: the coarse unknowns at 1, the held columns (10000 V, C) at 0
    spread = fine.prolongation.product(np.r_[np.ones(count, dtype), np.zeros(2, dtype)], threads)
    product = fine.matrix.product(spread, threads)
    del spread
    held = _restricted(fine, lambda k: product[slice(*fine.matrix.ranges[k])], threads)
    own = coarse.matrix.product(np.ones(count, dtype), threads)
    return np.maximum(COARSE_CORRECTION * held - own, 0).astype(dtype)


def _restricted(level: _Level, block: Callable[[int], np.ndarray], threads: Threads) -> np.ndarray:
    """``P^T v`` on the coarser grid's unknowns, ``block(k)`` being v's rows of block ``k`` (partial
    sums added in block order: the same digits whatever the threads)."""

    def rows(k: int) -> np.ndarray:
        return level.prolongation.parts[k].T @ block(k)

    partials = threads.map(rows, len(level.matrix.parts))
    total = partials[0]
    for partial in partials[1:]:
        total += partial
    return total[:-2]


def _prolongation(fine: LaplaceDomain, coarse: LaplaceDomain, *, dtype, threads: Threads | None = None) -> _RowBlocks:
    """Trilinear interpolation from a :meth:`LaplaceDomain.coarser` grid to the fine unknowns, as a sparse matrix.

    Columns are the coarse unknowns, then one column for every coarse voxel held at 10000 V (S and
    beyond) and one for the centreline voxels (0 V): multiplied with the coarse potential and
    those two values it is the coarse solution interpolated (the full-multigrid start); with
    zeros there, the interpolated coarse-grid correction (the error vanishes on the boundary).
    """
    count, coarse_count = fine.n_unknown, coarse.n_unknown
    coarse_code = coarse.code  # (read once here: the blocks run on threads)
    small = max(8 * count, fine.size) < np.iinfo(np.int32).max
    index_type = np.int32 if small else np.int64
    plane, row = fine.shape[1] * fine.shape[2], fine.shape[2]
    coarse_plane, coarse_row = coarse.shape[1] * coarse.shape[2], coarse.shape[2]
    cube = list(np.ndindex(2, 2, 2))
    corners = np.array([dz * coarse_plane + dy * coarse_row + dx for dz, dy, dx in cube], dtype=index_type)
    # fine index i sits at coarse index i / 2 + 0.75: the coarse cell below is (i + 1) // 2, 1/4 of a cell
    # away when i is odd (weights 3/4 and 1/4 on the lower and upper cell), 3/4 when i is even (1/4, 3/4)
    along = ((0.25, 0.75), (0.75, 0.25))
    table = np.array(
        [[along[pz][dz] * along[py][dy] * along[px][dx] for dz, dy, dx in cube] for pz, py, px in cube],
        dtype=dtype,
    )  # weight of corner k (columns) for a fine voxel of parity p = 4 (z odd) + 2 (y odd) + (x odd)

    def block(start: int, stop: int) -> sparse.csr_array:
        z, rest = np.divmod(fine.node_flat[start:stop].astype(index_type), plane)
        y, x = np.divmod(rest, row)
        low = ((z + 1) >> 1) * coarse_plane + ((y + 1) >> 1) * coarse_row + ((x + 1) >> 1)
        columns = coarse_code[low[:, None] + corners[None, :]]
        # the coarse codes as columns: unknowns as they are, S and beyond 10000 V, C 0 V (block by block,
        # not a copy of the coarse grid's codes)
        held = columns >= coarse_count
        held |= columns == coarse.OUTSIDE
        columns[held] = coarse_count
        columns[columns <= -2] = coarse_count + 1
        return _fixed_width_rows(table[(z & 1) << 2 | (y & 1) << 1 | (x & 1)], columns, coarse_count + 2)

    return _RowBlocks.build(block, count, coarse_count + 2, threads or Threads())


def _v_cycle(levels: list[_Level], index: int, residual: np.ndarray, threads: Threads) -> np.ndarray:
    """One symmetric V-cycle from grid ``index`` down: an approximate ``A^-1 residual``."""
    level = levels[index]
    step = JACOBI_WEIGHT / level.diagonal
    correction = step * residual  # the first sweep from zero
    if index == len(levels) - 1:
        if level.factor is not None:
            return level.factor.solve(residual.astype(np.float64)).astype(residual.dtype)
        for _ in range(COARSEST_JACOBI_SWEEPS - 1):
            correction = level.jacobi(correction, residual, threads)
        return correction
    for _ in range(SMOOTHING_SWEEPS - 1):
        correction = level.jacobi(correction, residual, threads)
    coarse = _v_cycle(levels, index + 1, level.restrict(correction, residual, threads), threads)
    # the coarse-grid correction, zero on the boundary
    extended = np.concatenate([coarse, np.zeros(2, coarse.dtype)])
    level.prolongation.product(extended, threads, into=correction, scale=COARSE_CORRECTION)
    for _ in range(SMOOTHING_SWEEPS):
        correction = level.jacobi(correction, residual, threads)
    return correction


def _full_multigrid(
    levels: list[_Level],
    tolerance: float,
    max_iterations: int,
    report: Callable[[float], None] | None,
    threads: Threads,
) -> tuple[np.ndarray, int]:
    """Solve on the coarsest grid, then on each finer one by V-cycle preconditioned conjugate
    gradients from the interpolated coarser solution. Returns the finest potential and its iterations."""
    boundary = SURFACE_POTENTIAL - np.array([SURFACE_POTENTIAL, CENTRELINE_POTENTIAL])  # the deficit on S, on C
    coarsest = levels[-1]
    dtype = coarsest.rhs.dtype
    potential = _v_cycle(levels, len(levels) - 1, coarsest.rhs, threads)
    iterations = 0
    if coarsest.factor is None:  # no direct solve there: iterate
        potential, iterations = _preconditioned_cg(
            levels, len(levels) - 1, potential, tolerance, max_iterations, threads
        )
    for index in range(len(levels) - 2, -1, -1):
        level = levels[index]
        start = level.prolongation.product(np.concatenate([potential, boundary]).astype(dtype), threads)
        finest = index == 0
        potential, iterations = _preconditioned_cg(
            levels, index, start, tolerance, max_iterations, threads, report=report if finest else None
        )
    return potential, iterations


def _norm(x: np.ndarray) -> float:
    """Euclidean norm by NumPy's pairwise sum: the same digits whatever BLAS's thread count (batch workers)."""
    return float(np.sqrt(np.sum(np.square(x, dtype=np.float64))))


def _preconditioned_cg(
    levels, index, start, tolerance, max_iterations, threads: Threads, *, report=None
) -> tuple[np.ndarray, int]:
    """V-cycle preconditioned CG for the deficit on grid ``index``, stopped at ``tolerance`` relative to
    u's right-hand side (the residuals of u and of the deficit are the same vector, negated)."""
    level = levels[index]
    tolerance = tolerance * level.rhs_norm / max(_norm(level.rhs), 1e-300)
    counter = [0]

    def count(_) -> None:
        counter[0] += 1
        if report is not None:
            report(0.4 + 0.6 * counter[0] / (counter[0] + 10.0))  # a few iterations to go: approach 1

    dtype = level.rhs.dtype
    matrix = LinearOperator(
        level.matrix.shape, matvec=lambda x: level.matrix.product(np.ravel(x), threads), dtype=dtype
    )
    preconditioner = LinearOperator(
        level.matrix.shape, matvec=lambda r: _v_cycle(levels, index, np.ravel(r), threads), dtype=dtype
    )
    potential, _ = cg(matrix, level.rhs, x0=start, rtol=tolerance, maxiter=max_iterations, M=preconditioner,
                      callback=count)  # fmt: skip
    return potential, counter[0]


def _initial_potential(
    domain: LaplaceDomain, geometry: ImageGeometry, surface_distance: np.ndarray | None = None
) -> np.ndarray:
    """Distance-ratio guess u0 = 10000 d_C / (d_C + d_S): already close to harmonic."""
    unknown = domain.node_flat[: domain.n_unknown]

    def distance_to(flat_mask: np.ndarray) -> np.ndarray:
        image = geometry.to_sitk(flat_mask.reshape(domain.shape).astype(np.uint8))
        signed = sitk.SignedMaurerDistanceMap(
            image, insideIsPositive=False, squaredDistance=False, useImageSpacing=True
        )
        return np.maximum(sitk.GetArrayFromImage(signed).reshape(-1)[unknown], 0.0)

    centre = np.zeros(domain.size, dtype=bool)
    centre[domain.centre_flat] = True
    to_centre = distance_to(centre)
    if surface_distance is None:
        to_surface = distance_to((domain.code == domain.OUTSIDE) | (domain.code >= domain.n_unknown))
    else:
        to_surface = surface_distance.reshape(-1)[unknown].astype(float)
    return SURFACE_POTENTIAL * to_centre / np.maximum(to_centre + to_surface, 1e-9)
