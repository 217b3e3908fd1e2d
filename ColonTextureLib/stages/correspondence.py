"""Paper section 2.4: surface-to-centreline correspondences from Laplace's equation.

The lumen R is labelled on a voxel grid (:class:`Domain`): the voxelised centreline C is held at
0 V, every voxel outside R at 10000 V (its face neighbours of R form the external boundary S), and
Laplace's equation over R \\ C is solved by :mod:`ColonTextureLib.stages.laplace` (its names are
importable from here too).

The correspondence ``phi_0`` (eq. 2-4) is constant along the normalised gradient field
``T = grad u / |grad u|`` (eq. 1) and equals the centreline point on C (eq. 3). Eq. 4, the
anisotropic upwind average, only reads neighbours of lower potential, so visiting voxels by
increasing potential makes it a single ordered pass; it is written as a sparse unit
lower-triangular system and solved by one compiled triangular solve.
"""

from __future__ import annotations

import threading
import warnings
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve_triangular

from ..arrays import Threads, flat_nonzero, full, return_free_memory, unique, worker_threads
from ..compat import SCIPY_COMPILED_TRIANGULAR, SUPERLU_GSTRS, solve_unit_lower_by_blocks
from ..errors import InputError
from ..geometry import ImageGeometry, block_sums
from .centreline import Centreline
from .laplace import (
    CENTRELINE_POTENTIAL,
    SURFACE_POTENTIAL,
    LaplaceSolution,
    laplace_system,
    require_pyamg,  # noqa: F401  (evaluation.baselines imports it from here)
    solve_laplace,
)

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

_OUTSIDE = -1  # code of voxels outside R that are not on S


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
        other voxels outside R (:attr:`OUTSIDE`), ``-2 - k`` for centreline voxel ``k``. It is 4
        bytes a voxel of the whole box, so the stages that no longer read it :meth:`release_code`
        while they hold large arrays of their own; it is numbered again from the nodes, the same
        integers, when next read.
    """

    OUTSIDE: ClassVar[int] = _OUTSIDE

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
        """Free the code grid until it is next read (a read numbers it again, from the nodes)."""
        self.numbered = None

    def face_strides(self) -> list[int]:
        """Flat offsets of the 6 face neighbours on the grid, ordered -z, -y, -x, +x, +y, +z."""
        return _face_strides(self.shape)

    def coarser(self, geometry: ImageGeometry) -> tuple[Domain, ImageGeometry]:
        """The same problem on a grid twice as coarse, and that grid (``geometry`` is this one's)."""
        return _coarser(self, geometry)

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
    # (the lumen's voxels only: the grid is many times larger)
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
    threads = Threads(worker_threads())
    try:
        terms = _upwind_terms(domain, geometry, laplace, threads)
        surface_flat = _surface_voxels(domain)
        surface_code = domain.code[surface_flat]
        domain.release_code()  # (the code grid is a box-sized array: not held through the solve)
        total = np.maximum(terms.weights[0] + terms.weights[1] + terms.weights[2], 1e-300)
        for weight in terms.weights:
            weight /= total
        del total
        matrix, rhs = _ordered_pass_system(terms, centre_lps, threads)
        solved = _solve_unit_lower(matrix, rhs, threads=threads)  # (count, 3)
        del matrix, rhs
        # what the solve freed on the threads (SuperLU's work arrays) stays in their arenas until given
        # back, and the code grid below would come on top of it
        return_free_memory()
        if keep_nodes:  # (the handle repair reads the codes next: numbered again at once, while the pages
            # just given back are at hand; pages freed a stage earlier are slower to touch again)
            domain.code  # noqa: B018
        surface = (surface_flat, surface_code)
        correspondence = _phi_from_pass(domain, geometry, terms, solved, surface, centre_lps, threads, keep_nodes)
        solved = None
    finally:
        threads.close()
        return_free_memory()  # the temporaries the threads freed
    return correspondence


@dataclass
class _UpwindTerms:
    """Eq. 4's terms at every node, shared by the steps of the ordered pass; each step drops the
    node-sized arrays it is done with, so that they are not held through the solve."""

    order: np.ndarray | None  # the nodes by increasing potential: the rows of the ordered pass
    upwind: list  # per axis: the code of the upwind neighbour (None once its entries are written)
    weights: list  # per axis: its weight in eq. 4 (None likewise)
    isolated: np.ndarray  # the nodes with no lower voxel in reach: their phi_0 is undefined
    position: np.ndarray | None = None  # each node's row in the ordered pass


def _upwind_terms(domain: Domain, geometry: ImageGeometry, laplace: LaplaceSolution, threads: Threads) -> _UpwindTerms:
    """Each node's upwind neighbour and weight on each axis (not yet normalised), and the nodes' order.

    Where the gradient is zero on every axis that has a lower neighbour, those neighbours weigh
    equally; pits (no lower face neighbour) take theirs from a wider cube (:func:`_pit_upwind`).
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

    # the rows' order by increasing potential (every upwind column precedes its row; equal potentials
    # never couple, a neighbour must be strictly lower, so ties fall in any order) beside the three
    # axes, one after another (two axes' temporaries at once would raise the stage's peak memory)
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
    return _UpwindTerms(order, upwind, weights, isolated)


def _ordered_pass_system(
    terms: _UpwindTerms, centre_lps: np.ndarray, threads: Threads
) -> tuple[sparse.csr_array, np.ndarray]:
    """Eq. 4 as a unit lower-triangular system, rows in the order of ``terms``, and its right-hand side
    (what the upwind neighbours on C give). Sets ``terms.position``; drops the terms it has written."""
    order = terms.order
    count = order.size
    position = np.empty(count, dtype=np.int32)
    position[order] = np.arange(count, dtype=np.int32)
    terms.position = position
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
        up, weight = np.take(terms.upwind[axis], order[part]), np.take(terms.weights[axis], order[part])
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
        terms.upwind[axis] = terms.weights[axis] = None
    del on_centre, held
    order = terms.order = None  # (done with: not held through the solve)
    indptr = np.arange(0, 4 * count + 1, 4, dtype=index_type)
    return sparse.csr_array((values.reshape(-1), columns.reshape(-1), indptr), shape=(count, count)), rhs


def _phi_from_pass(
    domain: Domain,
    geometry: ImageGeometry,
    terms: _UpwindTerms,
    solved: np.ndarray,
    surface: tuple[np.ndarray, np.ndarray],
    centre_lps: np.ndarray,
    threads: Threads,
    keep_nodes: bool,
) -> Correspondence:
    """The correspondence at the surface voxels (``surface``: their flat indices and codes) from the
    solved pass, and with ``keep_nodes`` every node's ``phi_0`` too."""
    position = terms.position
    count = position.size
    unresolved_node = np.zeros(count, dtype=bool)
    unresolved_node[terms.isolated] = True

    def phi_at(codes: np.ndarray) -> np.ndarray:  # phi_0 (float64) of nodes: rows position[code] of the solution
        at, rows = position[codes], np.empty((codes.size, 3))
        for axis in range(3):  # (column by column: the solution is Fortran-ordered)
            rows[:, axis] = np.take(solved[:, axis], at)
        rows[unresolved_node[codes]] = np.nan
        return rows

    surface_flat, surface_code = surface
    correspondence = _at_voxels(surface_flat, domain, phi_at, centre_lps, geometry, voxel_code=surface_code)
    if keep_nodes:  # every node's phi_0, in float32 only (no float64 copy of the (count, 3) solution)
        node_phi = np.empty((count, 3), dtype=np.float32)

        def gather(k: int) -> None:  # each column read whole, by halves of the rows
            part = slice(0, count // 2) if k == 0 else slice(count // 2, count)
            for axis in range(3):
                node_phi[part, axis] = np.take(solved[:, axis], position[part])

        threads.map(gather, 2)
        node_phi[terms.isolated] = np.nan
        correspondence.node_phi = node_phi
    return correspondence


def _solve_unit_lower(
    matrix: sparse.csr_array, rhs: np.ndarray, *, block_rows: int = 500_000, threads: Threads | None = None
) -> np.ndarray:
    """``matrix^-1 rhs`` for a unit lower-triangular CSR ``matrix`` (the ordered pass of eq. 4).

    With SciPy's compiled triangular solve and ``threads``, the columns of ``rhs`` are solved one
    by one, side by side (:func:`_columns_by_superlu`; a Fortran-ordered ``rhs`` is overwritten by
    the solution). Without the compiled solve (older SciPy,
    :data:`~ColonTextureLib.compat.SCIPY_COMPILED_TRIANGULAR`), SuperLU solves ``block_rows`` rows
    at a time (:func:`~ColonTextureLib.compat.solve_unit_lower_by_blocks`).
    """
    if SCIPY_COMPILED_TRIANGULAR:
        if threads is not None and rhs.ndim == 2 and SUPERLU_GSTRS is not None:
            return _columns_by_superlu(matrix, rhs, threads)
        return spsolve_triangular(matrix, rhs, lower=True, unit_diagonal=True, overwrite_A=True, overwrite_b=True)
    return solve_unit_lower_by_blocks(matrix, rhs, block_rows)


def _columns_by_superlu(matrix: sparse.csr_array, rhs: np.ndarray, threads: Threads) -> np.ndarray:
    """:func:`spsolve_triangular`'s solve (SciPy >= 1.14), its matrix prepared once and each column of
    ``rhs`` solved on its own, on the threads: SuperLU releases the GIL, and a single right-hand side
    is solved much faster than three at once (the same digits).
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
        solved, info = SUPERLU_GSTRS(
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
