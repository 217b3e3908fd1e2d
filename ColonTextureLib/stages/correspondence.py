"""Paper section 2.4: surface-to-centreline correspondences from Laplace's equation.

The lumen R is labelled on a voxel grid: the voxelised centreline C is held at 0 V, every voxel
outside R at 10000 V (its face neighbours of R form the external boundary S), and Laplace's
equation is solved over R \\ C with the 7-point stencil weighted for anisotropic spacing. The
same problem is posed on grids twice, four times, ... as coarse; conjugate gradients,
preconditioned by one geometric multigrid V-cycle over those grids, start on each grid from the
coarser grid's solution (full multigrid) and stop at a stated relative residual.

The correspondence ``phi_0`` (eq. 2-4) is constant along the normalised gradient field
``T = grad u / |grad u|`` (eq. 1) and equals the centreline point on C (eq. 3). Eq. 4, the
anisotropic upwind average, only reads neighbours of lower potential, so visiting voxels by
increasing potential makes it a single ordered pass; it is written as a sparse unit
lower-triangular system and solved by one compiled triangular solve.
"""

from __future__ import annotations

import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy
import SimpleITK as sitk
from scipy import ndimage, sparse
from scipy.sparse.linalg import LinearOperator, cg, splu, spsolve, spsolve_triangular

from ..arrays import Threads, flat_nonzero, full, return_free_memory, unique, worker_threads
from ..errors import InputError
from ..geometry import ImageGeometry, block_sums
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
CASCADE_MIN_UNKNOWNS = 200_000  # 'cg': below this, start from the distance-ratio guess instead of a coarser grid
SOLVERS = ("multigrid", "cg", "amg")
# the multigrid V-cycle (solver 'multigrid')
DIRECT_SOLVE_UNKNOWNS = 20_000  # grids are coarsened until this many unknowns remain, then factorised
JACOBI_WEIGHT = 0.8  # damped Jacobi smoothing (near 6/7, the weight that damps the 7-point stencil's roughest error)
SMOOTHING_SWEEPS = 1  # Jacobi sweeps before and after each coarse-grid correction
COARSE_CORRECTION = 0.5  # the coarse grid's own stencil is about half of the Galerkin P^T A P (3-D, trilinear P)
COARSEST_JACOBI_SWEEPS = 20  # where a grid too large to factorise cannot be coarsened further
_OUTSIDE = -1  # code of voxels outside R that are not on S
SYSTEM_BLOCK_ROWS = 500_000  # rows built, and multiplied by a thread, at a time (small temporaries, in cache)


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


_NUMBERING = threading.Lock()  # Domain.code's numbering, once however many threads read it


@dataclass
class Domain:
    """The voxel problem: R \\ C (unknowns), S (shell) and C on one grid.

    Attributes
    ----------
    shape
        Grid shape ``[z, y, x]``.
    node_flat
        Flat grid index of each node.
    n_unknown
        Number of voxels of R \\ C.
    centre_flat
        Flat grid indices of C.
    code
        ``int32`` per voxel: node number (unknowns ``0 .. n_unknown-1``, then S), ``-1`` for
        other voxels outside R, ``-2 - k`` for centreline voxel ``k``. It is 4 bytes a voxel of
        the whole box (0.9 GB for a colon at 0.4 mm), so the stages that no longer read it
        :meth:`release_code` while they hold large arrays of their own; it is numbered again
        from the nodes, the same integers, when next read.
    """

    shape: tuple[int, int, int]
    node_flat: np.ndarray
    n_unknown: int
    centre_flat: np.ndarray
    numbered: np.ndarray | None = field(default=None, repr=False)  # the code grid, while it is held

    @property
    def size(self) -> int:
        """Voxels of the grid."""
        return int(np.prod(self.shape))

    @property
    def code(self) -> np.ndarray:
        with _NUMBERING:  # (threads that read it at once number it once)
            if self.numbered is None:
                self.numbered = self._number(full(self.size, _OUTSIDE, np.int32))
            return self.numbered

    def _number(self, code: np.ndarray) -> np.ndarray:
        """``code`` with the nodes and the centreline voxels numbered (every other voxel as it was)."""
        code[self.node_flat] = np.arange(self.node_flat.size, dtype=np.int32)
        code[self.centre_flat] = -2 - np.arange(self.centre_flat.size, dtype=np.int32)
        return code

    def release_code(self) -> None:
        """Free the code grid until it is next read (a read numbers it again: 0.16 s for 219 M voxels)."""
        self.numbered = None

    @property
    def shell_flat(self) -> np.ndarray:
        return self.node_flat[self.n_unknown :]

    def labels(self) -> np.ndarray:
        """``uint8`` grid: 0 outside R, 1 in R \\ C, 2 on C."""
        labels = np.zeros(self.size, dtype=np.uint8)
        labels[self.node_flat[: self.n_unknown]] = 1
        labels[self.centre_flat] = 2
        return labels.reshape(self.shape)


def build_domain(lumen: np.ndarray, centre_flat: np.ndarray) -> Domain:
    """Number the unknowns, the shell S and the centreline voxels of a padded lumen grid."""
    lumen = np.asarray(lumen)
    for axis in range(3):
        if lumen.shape[axis] < 3 or lumen.take([0, -1], axis=axis).any():
            msg = "the lumen touches the grid border; pad the grid by at least one voxel"
            raise ValueError(msg)
    lumen_flat = flat_nonzero(lumen)  # (of any type, no boolean copy of the grid)
    # (the lumen's voxels only: the grid is 10-30 x larger)
    where = np.minimum(np.searchsorted(lumen_flat, centre_flat), max(lumen_flat.size - 1, 0))
    if centre_flat.size and (lumen_flat.size == 0 or np.any(lumen_flat[where] != centre_flat)):
        msg = "the centreline voxels must lie in the lumen"
        raise ValueError(msg)
    on_centre = np.zeros(lumen_flat.size, dtype=bool)
    on_centre[where] = True
    unknown = lumen_flat[~on_centre]
    if unknown.size == 0:
        msg = "the lumen has no voxels off the centreline"
        raise InputError(msg)
    del on_centre
    # S: the face neighbours of R outside it, found from R's voxels on the code grid itself (marked
    # 0 in R, 1 once found; every mark is overwritten by a number below), not by a pass over the grid;
    # three directions a thread (a voxel both find at once is found twice: the sort drops the repeat)
    code = full(lumen.size, _OUTSIDE, np.int32)
    code[lumen_flat] = 0
    strides = _face_strides(lumen.shape)

    def find(k: int) -> list[np.ndarray]:
        found = []
        for stride in strides[3 * k : 3 * k + 3]:
            neighbour = lumen_flat + stride
            neighbour = neighbour[code[neighbour] == _OUTSIDE]
            code[neighbour] = 1
            found.append(neighbour)
        return found

    with Threads(worker_threads()) as threads:
        found = [part for parts in threads.map(find, 2) for part in parts]
    shell = np.sort(np.concatenate(found))  # (grid order, as a pass over the grid gives)
    if shell.size > 1:
        shell = shell[np.r_[True, shell[1:] != shell[:-1]]]
    found = lumen_flat = None
    domain = Domain(tuple(lumen.shape), np.concatenate([unknown, shell]), int(unknown.size), np.asarray(centre_flat))
    domain.numbered = domain._number(code)  # (every mark above is overwritten: Domain.code's own numbering)
    return domain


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


def _stencil_weights(geometry: ImageGeometry) -> np.ndarray:
    """Weights ``min(h)^2 / h_axis^2`` of the 7 stencil slots -z, -y, -x, (diagonal: 0), +x, +y, +z;
    their sum is every row's diagonal."""
    h = geometry.spacing_zyx
    scale = min(h) ** 2  # keeps the coefficients near 1
    return np.array([0.0 if axis is None else scale / h[axis] ** 2 for axis in (0, 1, 2, None, 2, 1, 0)])


def laplace_system(
    domain: Domain, geometry: ImageGeometry, *, dtype=np.float64, deficit: bool = False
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
    offsets = np.array([*_face_strides(domain.shape)[:3], 0, *_face_strides(domain.shape)[3:]], dtype=np.int64)
    weights = _stencil_weights(geometry)
    diagonal = float(weights.sum())
    coupling = (-weights).astype(dtype)[None, :]  # (the matrix's type from the start: no float64 block)
    index_type = np.int32 if 7 * count < np.iinfo(np.int32).max else np.int64
    rhs = np.zeros(count, dtype=np.float64)
    code = domain.code  # (read once here: the blocks run on threads)

    def block(start: int, stop: int) -> sparse.csr_array:  # the (rows, 7) writes stay contiguous
        rows = np.arange(start, stop, dtype=index_type)
        neighbour = code[unknown[start:stop, None] + offsets[None, :]]
        uncoupled = (neighbour < 0) | (neighbour >= count)
        uncoupled[:, 3] = True
        columns = np.where(uncoupled, rows[:, None], neighbour).astype(index_type, copy=False)
        values = np.where(uncoupled, coupling.dtype.type(0), coupling)
        values[:, 3] = diagonal
        # the boundary neighbours that are not at 0 V: outside R for u, on C for 10000 V - u
        held = (neighbour <= -2) if deficit else (neighbour == _OUTSIDE) | (neighbour >= count)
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
    domain: Domain,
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
        Output of :func:`build_domain`.
    geometry
        Grid of ``domain`` (its spacing weights the stencil).
    tolerance
        Relative residual ``|b - A u| / |b|`` at which the iteration stops. The multigrid
        solver reaches 1e-6 in about 15 fine iterations; there the surface voxels' centreline
        points equal a float64 1e-9 solve's (99th percentile 0.00 mm on the tube and the real
        colon), and no voxel of a deep pouch is left without a way down to the centreline: at
        1e-4 the potential there is still a few hundredths of a volt off a deficit far smaller,
        and 826-1005 surface voxels of the real colon at 0.4 mm were unresolved
        (``benchmarks/laplace_tolerance.py``).
    solver
        ``"multigrid"`` (default): conjugate gradients preconditioned by a geometric multigrid
        V-cycle, started on each grid from the next coarser grid's solution, for the deficit
        ``10000 V - u`` in ``dtype`` (about 8 iterations on the finest grid at 1e-4 where plain
        conjugate gradients need 120, and at the same residual its potential is ten times closer
        to the exact one); ``"cg"``: unpreconditioned
        conjugate gradients from the cascadic initial guess; ``"amg"``: conjugate gradients
        preconditioned by pyamg smoothed aggregation (costly setup).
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
                report(0.3)  # the grids and their stencils: about a third of the time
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


def _coarser(domain: Domain, geometry: ImageGeometry) -> tuple[Domain, ImageGeometry]:
    """The same problem on a grid twice as coarse, with one empty layer round it.

    A coarse voxel is lumen when at least half of its 8 fine voxels are, and centreline when
    any of them is. Fine voxel ``i`` lies at coarse index ``i / 2 + 0.75`` on every axis.
    """
    # each voxel counts 1 if in R and 16 more if on C; summed over a block of 8, the low 4 bits are
    # the block's lumen voxels and the rest its centreline voxels (pairwise sums along x, y, z)
    weight = full(domain.size, 0, np.uint8)
    weight[domain.node_flat[: domain.n_unknown]] = 1
    weight[domain.centre_flat] = 17
    weight = block_sums(weight.reshape(domain.shape))  # (no padded copy of the grid)
    lumen_count, centre_any = weight & 15, weight >= 16
    del weight
    coarse_lumen = np.pad((lumen_count >= 4) | centre_any, 1)  # keep a boundary layer round the lumen
    coarse_centre = np.flatnonzero(np.pad(centre_any, 1))
    del lumen_count, centre_any
    origin = geometry.zyx_to_lps(np.array([[-1.5, -1.5, -1.5]]))[0]  # coarse index 0 after padding
    coarse_geometry = ImageGeometry(
        coarse_lumen.shape, tuple(2.0 * np.asarray(geometry.spacing)), tuple(origin), geometry.direction
    )
    return build_domain(coarse_lumen, coarse_centre), coarse_geometry


def _coarse_potential(
    domain: Domain, geometry: ImageGeometry, *, tolerance: float, dtype, solver: str = "cg"
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Initial guess from the same problem on a grid twice as coarse (cascadic multigrid).

    The coarse potential (:func:`_coarser`'s grid) is interpolated trilinearly at the fine
    unknowns, so fine conjugate gradients only have to remove the short-wavelength error.
    """
    coarse, coarse_geometry = _coarser(domain, geometry)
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

    domain: Domain
    matrix: _RowBlocks
    rhs: np.ndarray  # of the deficit 10000 V - u (see laplace_system), which the V-cycle solves for
    diagonal: float  # every row's diagonal (the stencil's weights do not vary)
    rhs_norm: float  # |b| of u's right-hand side, to which the tolerance is relative
    prolongation: _RowBlocks | None = None  # from the next coarser grid: its unknowns, then 10000 V, then 0 V
    factor: object = None  # coarsest grid: its sparse LU factorisation

    def jacobi(self, correction: np.ndarray, residual: np.ndarray, threads: Threads) -> np.ndarray:
        """One damped Jacobi sweep on ``matrix correction = residual`` (a new vector: every block reads the old)."""
        step = JACOBI_WEIGHT / self.diagonal
        out = np.empty_like(correction)

        def rows(k: int) -> None:
            start, stop = self.matrix.ranges[k]
            out[start:stop] = correction[start:stop] + step * self._residual_rows(k, correction, residual)

        threads.map(rows, len(self.matrix.parts))
        return out

    def restrict(self, correction: np.ndarray, residual: np.ndarray, threads: Threads) -> np.ndarray:
        """``P^T (residual - matrix correction)`` on the coarser grid's unknowns (block partial sums, in order)."""

        def rows(k: int) -> np.ndarray:
            return self.prolongation.parts[k].T @ self._residual_rows(k, correction, residual)

        partials = threads.map(rows, len(self.matrix.parts))
        total = partials[0]
        for partial in partials[1:]:
            total += partial
        return total[:-2]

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
    domain: Domain, geometry: ImageGeometry, *, dtype, threads: Threads | None = None
) -> list[_Level]:
    """The grids, coarsened by :func:`_coarser` until :data:`DIRECT_SOLVE_UNKNOWNS` remain."""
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
            coarse, coarse_geometry = _coarser(domain, geometry)
        except InputError:  # nothing is left off the centreline on the coarser grid
            break
        level.prolongation = _prolongation(domain, coarse, dtype=dtype, threads=threads)
        domain, geometry = coarse, coarse_geometry
    coarsest = levels[-1]
    if coarsest.domain.n_unknown <= 4 * DIRECT_SOLVE_UNKNOWNS:
        canonical = sparse.csc_matrix(coarsest.matrix.to_csr().astype(np.float64))
        canonical.sum_duplicates()
        canonical.eliminate_zeros()
        coarsest.factor = splu(canonical)
    return levels


def _prolongation(fine: Domain, coarse: Domain, *, dtype, threads: Threads | None = None) -> _RowBlocks:
    """Trilinear interpolation from a :func:`_coarser` grid to the fine unknowns, as a sparse matrix.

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
        held |= columns == _OUTSIDE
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
            report(0.4 + 0.6 * counter[0] / (counter[0] + 10.0))  # about 8 iterations to go: approach 1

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

    centre = np.zeros(domain.size, dtype=bool)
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
    arc_length_mm
        The arc length of each ``centreline_lps`` on the centreline (NaN where unresolved), once a
        stage has located them (the handle repair does; the texture stage reuses it).
    """

    surface_flat: np.ndarray
    surface_lps: np.ndarray
    centreline_lps: np.ndarray
    unresolved: int
    node_phi: np.ndarray | None = None
    arc_length_mm: np.ndarray | None = None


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
    # the potential by code: the nodes, then 0 V for the centreline voxels (codes -2 - k index from
    # the end) and 10000 V for code -1 (the other voxels outside R), so one gather reads any voxel's
    by_code = np.concatenate([
        laplace.potential, np.full(count - domain.n_unknown, SURFACE_POTENTIAL),
        np.full(domain.centre_flat.size, CENTRELINE_POTENTIAL), [SURFACE_POTENTIAL],
    ])  # fmt: skip
    node_u = by_code[:count]
    h = geometry.spacing_zyx
    strides = _face_strides(domain.shape)

    def upwind_of(axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Code of the upwind neighbour along ``axis``, its weight, and whether it is lower."""
        minus = code[nodes + strides[axis]]
        plus = code[nodes + strides[5 - axis]]
        u_minus, u_plus = by_code[minus], by_code[plus]
        lower_is_minus = u_minus <= u_plus
        upwind = np.where(lower_is_minus, minus, plus)
        lower = np.minimum(u_minus, u_plus) < node_u
        weight = np.abs(u_plus - u_minus)
        weight /= 2.0 * h[axis] * h[axis]  # |du/da| / spacing_a
        weight[~lower] = 0.0
        return upwind, weight, lower

    threads = Threads(worker_threads())
    try:
        # the rows' order by increasing potential (every upwind column precedes its row; equal potentials
        # never couple, a neighbour must be strictly lower, so ties fall in any order) beside the three
        # axes, one after another (two axes' temporaries at once cost 0.4 GB on a 219 M-voxel grid)
        order, per_axis = threads.call(lambda: np.argsort(node_u), lambda: [upwind_of(a) for a in range(3)])
        upwind, weights, lower = (list(terms) for terms in zip(*per_axis))
        del per_axis
        # zero gradient on every axis that has a lower neighbour: weigh those neighbours equally
        stuck = np.flatnonzero(weights[0] + weights[1] + weights[2] <= 0)
        for weight, is_lower in zip(weights, lower):
            weight[stuck] = is_lower[stuck]
        pits = np.flatnonzero(~(lower[0] | lower[1] | lower[2]))
        del lower, stuck
        isolated = _pit_upwind(pits, nodes, node_u, code, domain.shape, geometry, by_code, upwind, weights)
        surface_flat = _surface_voxels(domain)
        surface_code = code[surface_flat]
        code = None
        domain.release_code()  # (0.9 GB of a 219 M-voxel box less through the solve)
        total = np.maximum(weights[0] + weights[1] + weights[2], 1e-300)
        for weight in weights:
            weight /= total
        del total

        position = np.empty(count, dtype=np.int32)
        position[order] = np.arange(count, dtype=np.int32)
        rows = np.arange(count, dtype=np.int32)

        # 4 entries a row: the upwind neighbours that are unknowns, and the unit diagonal; a neighbour on C
        # goes to the right-hand side and leaves an explicit zero on the diagonal (summed there by the solve)
        index_type = np.int32 if 4 * count < np.iinfo(np.int32).max else np.int64  # avoid an int64 upcast
        columns, values = np.empty((count, 4), dtype=index_type), np.empty((count, 4))
        columns[:, 3], values[:, 3] = rows, 1.0
        rhs = np.zeros((count, 3), order="F")  # (a column a solve: see _solve_unit_lower)
        halves = (slice(0, count // 2), slice(count // 2, count))

        def entries(axis: int, part: slice) -> tuple[np.ndarray, np.ndarray]:
            """Rows ``part`` of the axis's column and value; the rows, and the terms, that C gives them."""
            up, weight = np.take(upwind[axis], order[part]), np.take(weights[axis], order[part])
            on_centre = np.flatnonzero((weight > 0) & (up <= -2))
            held = weight[on_centre, None] * centre_lps[-2 - up[on_centre]]
            free = (weight > 0) & (up >= 0)
            up[~free] = 0
            column = np.take(position, up)
            column[~free] = rows[part][~free]
            np.negative(weight, out=weight)
            weight[~free] = 0.0
            columns[part, axis], values[part, axis] = column, weight
            return on_centre + part.start, held

        for axis in range(3):  # (an axis at a time, by halves of the rows on the threads)
            for on_centre, held in threads.map(lambda k, axis=axis: entries(axis, halves[k]), 2):
                rhs[on_centre] += held  # axis by axis, in order
            upwind[axis] = weights[axis] = None
        del on_centre, held
        order = by_code = node_u = None  # (done with: 16 bytes a node less through the solve)
        indptr = np.arange(0, 4 * count + 1, 4, dtype=index_type)
        matrix = sparse.csr_array((values.reshape(-1), columns.reshape(-1), indptr), shape=(count, count))
        columns = values = rows = None
        solved = _solve_unit_lower(matrix, rhs, threads=threads)  # (count, 3)
        del matrix, rhs
        # what the solve freed on the threads (SuperLU's work arrays) stays in their arenas until given back:
        # 0.9 GB on the real colon at 0.4 mm, which the code grid below would have come on top of
        return_free_memory()
        if keep_nodes:  # (the handle repair reads the codes next: numbered again at once, while the pages
            # just given back are at hand; pages freed seconds ago are slower to touch again, 0.1 s here
            # against 0.5-0.9 s a stage later)
            domain.code  # noqa: B018
        unresolved_node = np.zeros(count, dtype=bool)
        unresolved_node[isolated] = True

        def phi_at(codes: np.ndarray) -> np.ndarray:  # phi_0 (float64) of nodes: rows position[code] of the solution
            at, rows = position[codes], np.empty((codes.size, 3))
            for axis in range(3):  # (column by column: the solution is Fortran-ordered)
                rows[:, axis] = np.take(solved[:, axis], at)
            rows[unresolved_node[codes]] = np.nan
            return rows

        correspondence = _at_voxels(surface_flat, domain, phi_at, centre_lps, geometry, voxel_code=surface_code)
        if keep_nodes:  # every node's phi_0, in float32 only (no float64 copy of the (count, 3) solution)
            node_phi = np.empty((count, 3), dtype=np.float32)

            def gather(k: int) -> None:  # each column read whole, by halves of the rows
                part = slice(0, count // 2) if k == 0 else slice(count // 2, count)
                for axis in range(3):
                    node_phi[part, axis] = np.take(solved[:, axis], position[part])

            threads.map(gather, 2)
            node_phi[isolated] = np.nan
            correspondence.node_phi = node_phi
        solved = phi_at = None
    finally:
        threads.close()
        return_free_memory()  # the temporaries the threads freed
    return correspondence


# SciPy's spsolve_triangular is compiled from 1.14; before (Slicer 5.8 and 5.10 bundle 1.13.1) it loops in
# Python, 7x slower here than SuperLU on the triangular matrix in its own order (no pivoting happens:
# the diagonal is 1 and no off-diagonal weight exceeds 1)
_COMPILED_TRIANGULAR = tuple(int(p) for p in scipy.__version__.split(".")[:2]) >= (1, 14)
try:  # the SuperLU triangular solve that spsolve_triangular calls from SciPy 1.14 on
    from scipy.sparse.linalg._dsolve import _superlu
except ImportError:  # pragma: no cover - SciPy moved it: the public call below still works
    _superlu = None


def _solve_unit_lower(
    matrix: sparse.csr_array, rhs: np.ndarray, *, block_rows: int = 500_000, threads: Threads | None = None
) -> np.ndarray:
    """``matrix^-1 rhs`` for a unit lower-triangular CSR ``matrix`` (the ordered pass of eq. 4).

    With the compiled solver and ``threads``, the columns of ``rhs`` are solved one by one, side by
    side (:func:`_columns_by_superlu`; a Fortran-ordered ``rhs`` is overwritten by the solution).
    Without it, SuperLU solves ``block_rows`` rows at a time (its memory grows with the rows it
    holds: the whole 7.5 M-row pass at once took 3 GB more), each block after moving the columns
    already solved to the right-hand side.
    """
    if _COMPILED_TRIANGULAR:
        if threads is not None and rhs.ndim == 2 and getattr(_superlu, "gstrs", None) is not None:
            return _columns_by_superlu(matrix, rhs, threads)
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


def _columns_by_superlu(matrix: sparse.csr_array, rhs: np.ndarray, threads: Threads) -> np.ndarray:
    """:func:`spsolve_triangular`'s solve (SciPy >= 1.14), its matrix prepared once and each column of
    ``rhs`` solved on its own, on the threads: SuperLU releases the GIL, and a single right-hand side
    takes a third of the time of three (8M-voxel lumen: 0.8 s against 1.4-1.8 s, the same digits).
    The preparation is spsolve_triangular's for a unit lower CSR matrix: its transpose as an upper
    CSC matrix with duplicates summed and a zero diagonal, solved transposed with L the identity
    (every row holds its diagonal: after the sum it is each column's last entry, set to 0 there)."""
    upper = matrix.T  # (CSC, the CSR's own arrays: the caller's matrix is not used again)
    upper.sum_duplicates()
    count = upper.shape[0]
    last = upper.indptr[1:] - 1
    if count and np.array_equal(upper.indices[last], np.arange(count)):
        upper.data[last] = 0.0
    else:  # (a row without its diagonal entry: SciPy's own way)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sparse.SparseEfficiencyWarning)
            upper.setdiag(0)
    identity = sparse.eye_array(count, dtype=upper.dtype, format="csc")
    lower_parts, upper_parts = (
        (part.data, part.indices.astype(np.intc, copy=False), part.indptr.astype(np.intc, copy=False))
        for part in (identity, upper)
    )  # (no copies of arrays already C ints)
    solution = rhs if rhs.flags.f_contiguous and rhs.dtype == upper.dtype else np.asfortranarray(rhs, upper.dtype)

    def column(k: int) -> None:  # (each solved column replaces its right-hand side: no fresh (N, 3) array)
        solved, info = _superlu.gstrs(
            "T", count, identity.nnz, *lower_parts, count, upper.nnz, *upper_parts, solution[:, k]
        )
        if info:
            msg = "the ordered pass's triangular system is singular"
            raise np.linalg.LinAlgError(msg)
        solution[:, k] = solved

    threads.map(column, rhs.shape[1])
    return solution


def _surface_voxels(domain: Domain) -> np.ndarray:
    """Flat indices of the surface voxels: the voxels of R with a face neighbour on S, then S.

    They are flagged by the codes of S's neighbours (a flag per unknown and per centreline voxel,
    not a grid-sized mask and its passes).
    """
    code, shell, unknowns = domain.code, domain.shell_flat, domain.n_unknown
    near_unknown = np.zeros(unknowns, dtype=bool)
    near_centre = np.zeros(domain.centre_flat.size, dtype=bool)
    for stride in _face_strides(domain.shape):
        neighbour = code[shell + stride]
        near_unknown[neighbour[(neighbour >= 0) & (neighbour < unknowns)]] = True
        near_centre[-2 - neighbour[neighbour <= -2]] = True
    inner = domain.node_flat[:unknowns][near_unknown]  # (the unknowns are numbered in grid order)
    if near_centre.any():
        inner = np.sort(np.concatenate([inner, domain.centre_flat[near_centre]]))
    return np.concatenate([inner, shell])


def _at_voxels(flat: np.ndarray, domain: Domain, phi_at, centre_lps: np.ndarray, geometry, *, voxel_code=None):
    """The correspondence at voxels of R or S (flat indices), looked up in the nodes' ``phi_0``
    (``phi_at(codes)``: the nodes' ``(k, 3)`` rows; ``voxel_code``: the voxels' codes, when already read)."""
    voxel_code = domain.code[flat] if voxel_code is None else voxel_code
    if np.any(voxel_code == _OUTSIDE):
        msg = "a voxel outside R and S has no correspondence"
        raise ValueError(msg)
    voxel_phi = np.empty((flat.size, 3))
    on_centre = voxel_code <= -2
    voxel_phi[on_centre] = centre_lps[-2 - voxel_code[on_centre]]
    voxel_phi[~on_centre] = phi_at(voxel_code[~on_centre])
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
    return _at_voxels(flat, domain, correspondence.node_phi.__getitem__, centre_lps, geometry)


def _pit_upwind(
    pits: np.ndarray,
    nodes: np.ndarray,
    node_u: np.ndarray,
    code: np.ndarray,
    shape,
    geometry,
    by_code: np.ndarray,
    upwind: list[np.ndarray],
    weights: list[np.ndarray],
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
        u = by_code[neighbour]
        lower = u < node_u[remaining][:, None]
        u = np.where(lower, u, np.inf)
        pick = np.argsort(u, axis=1)[:, :3]
        chosen = np.take_along_axis(lower, pick, axis=1)
        weight = np.where(chosen, 1.0 / lengths[pick], 0.0)
        found = chosen.any(axis=1)
        rows = remaining[found]
        picked = np.take_along_axis(neighbour, pick, axis=1)[found]
        for k in range(3):
            upwind[k][rows] = picked[:, k]
            weights[k][rows] = weight[found, k]
        remaining = remaining[~found]
    return remaining


def surface_correspondence(
    lumen: np.ndarray,
    geometry: ImageGeometry,
    centreline: Centreline,
    *,
    tolerance: float = 1e-6,
    solver: str = "multigrid",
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
