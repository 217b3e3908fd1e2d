"""Laplace's equation and the Eulerian correspondence (eq. 1-4) on analytic shapes."""

import numpy as np
import pytest

from ColonTextureLib.geometry import ImageGeometry
from ColonTextureLib.stages import centreline as cl
from ColonTextureLib.stages import correspondence as co
from ColonTextureLib.stages import laplace as la


def straight_tube(spacing, radius=8.0, length=60.0):
    """Cylinder along LPS x with round cross-section, on an anisotropic grid."""
    sx, sy, sz = spacing
    nx, ny, nz = int(length / sx) + 8, int(2 * radius / sy) + 8, int(2 * radius / sz) + 8
    g = ImageGeometry((nz, ny, nx), spacing=spacing, origin=(-4 * sx, -radius - 4 * sy, -radius - 4 * sz))
    zz, yy, xx = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    p = g.zyx_to_lps(np.stack([zz.ravel(), yy.ravel(), xx.ravel()], 1))
    inside = (np.hypot(p[:, 1], p[:, 2]) < radius) & (p[:, 0] > 0) & (p[:, 0] < length)
    return inside.reshape(g.shape).astype(np.uint8), g


@pytest.mark.parametrize("spacing", [(0.7, 0.7, 1.0), (1.0, 0.7, 0.7), (0.6, 1.1, 0.8)])
def test_straight_tube_maps_voxels_straight_in(spacing):
    mask, g = straight_tube(spacing)
    axis = np.stack([np.linspace(0, 60, 600), np.zeros(600), np.zeros(600)], axis=1)
    c = cl.build_centreline(axis, smoothing_window_mm=0)
    correspondence, laplace, _ = co.surface_correspondence(mask, g, c, tolerance=1e-6)
    assert correspondence.unresolved == 0
    assert laplace.potential.min() >= 0 and laplace.potential.max() <= co.SURFACE_POTENTIAL  # maximum principle
    # away from the ends the trajectories run radially: X_c shares the voxel's x
    x0 = correspondence.surface_lps[:, 0]
    xc = correspondence.centreline_lps[:, 0]
    middle = (x0 > 15) & (x0 < 45)
    assert np.median(np.abs(x0[middle] - xc[middle])) < 0.1
    assert np.max(np.abs(x0[middle] - xc[middle])) < 0.6 * max(spacing)


def test_correspondence_is_a_centreline_point():
    mask, g = straight_tube((0.8, 0.8, 0.8))
    axis = np.stack([np.linspace(0, 60, 600), np.zeros(600), np.zeros(600)], axis=1)
    c = cl.build_centreline(axis, smoothing_window_mm=0)
    correspondence, _, _ = co.surface_correspondence(mask, g, c)
    off_axis = np.hypot(correspondence.centreline_lps[:, 1], correspondence.centreline_lps[:, 2])
    assert np.max(off_axis) < 1e-6  # averages of points on a straight line stay on it


def test_laplace_matches_the_cylindrical_solution():
    # between a thin axis and the wall, a long cylinder's potential is logarithmic in r
    mask, g = straight_tube((0.5, 0.5, 0.5), radius=10.0, length=80.0)
    axis = np.stack([np.linspace(0, 80, 800), np.zeros(800), np.zeros(800)], axis=1)
    c = cl.build_centreline(axis, smoothing_window_mm=0)
    flat, _ = co.voxelise_centreline(c, mask, g)
    domain = co.build_domain(mask, flat)
    solution = co.solve_laplace(domain, g, tolerance=1e-8, dtype=np.float64)
    p = g.zyx_to_lps(np.stack(np.unravel_index(domain.node_flat[: domain.n_unknown], g.shape), 1))
    r = np.hypot(p[:, 1], p[:, 2])
    middle = (p[:, 0] > 30) & (p[:, 0] < 50) & (r > 3) & (r < 8)
    u = solution.potential[middle]
    # u is a function of r alone, increasing: check monotonic and log-shaped (u ~ a + b ln r)
    coefficients = np.polyfit(np.log(r[middle]), u, 1)
    residual = u - np.polyval(coefficients, np.log(r[middle]))
    assert coefficients[0] > 0
    assert np.sqrt(np.mean(residual**2)) < 0.01 * co.SURFACE_POTENTIAL


def test_solvers_agree():
    mask, g = straight_tube((0.8, 0.8, 0.8))
    axis = np.stack([np.linspace(0, 60, 600), np.zeros(600), np.zeros(600)], axis=1)
    c = cl.build_centreline(axis, smoothing_window_mm=0)
    flat, _ = co.voxelise_centreline(c, mask, g)
    domain = co.build_domain(mask, flat)
    a = co.solve_laplace(domain, g, tolerance=1e-8, solver="cg", dtype=np.float64)
    b = co.solve_laplace(domain, g, tolerance=1e-8, solver="amg", dtype=np.float64)
    assert np.max(np.abs(a.potential - b.potential)) < 0.5  # volts, of 10000


def tube_domain(spacing, radius=8.0):
    mask, g = straight_tube(spacing, radius=radius)
    axis = np.stack([np.linspace(0, 60, 600), np.zeros(600), np.zeros(600)], axis=1)
    flat, _ = co.voxelise_centreline(cl.build_centreline(axis, smoothing_window_mm=0), mask, g)
    return co.build_domain(mask, flat), g


@pytest.mark.parametrize("spacing", [(0.5, 0.5, 0.5), (0.4, 0.6, 0.5)])
def test_multigrid_agrees_with_conjugate_gradients(spacing):
    domain, g = tube_domain(spacing)
    assert domain.n_unknown > 4 * la.DIRECT_SOLVE_UNKNOWNS  # so the V-cycle has coarser grids
    a = co.solve_laplace(domain, g, tolerance=1e-9, solver="cg", dtype=np.float64)
    b = co.solve_laplace(domain, g, tolerance=1e-9, solver="multigrid", dtype=np.float64)
    assert len(b.levels) >= 2 and b.relative_residual <= 1e-9
    assert np.max(np.abs(a.potential - b.potential)) < 0.05  # volts, of 10000
    # at the default 1e-4 the multigrid potential is closer to the exact one than plain CG's
    exact = b.potential
    coarse_cg = co.solve_laplace(domain, g, solver="cg", dtype=np.float32).potential
    coarse_mg = co.solve_laplace(domain, g, solver="multigrid", dtype=np.float32).potential
    assert np.percentile(np.abs(coarse_mg - exact), 99) <= np.percentile(np.abs(coarse_cg - exact), 99)


def test_prolongation_interpolates_the_coarse_potential_trilinearly():
    from scipy import ndimage

    domain, g = tube_domain((0.4, 0.6, 0.5))
    coarse, _ = co._coarser(domain, g)
    prolongation = la._prolongation(domain, coarse, dtype=np.float64).to_csr()
    assert np.allclose(prolongation.sum(axis=1), 1.0)  # the 8 weights of every fine unknown sum to 1
    rng = np.random.default_rng(0)
    coarse_u = rng.uniform(0, co.SURFACE_POTENTIAL, coarse.n_unknown)
    field = np.full(coarse.code.size, co.SURFACE_POTENTIAL)
    field[coarse.centre_flat] = co.CENTRELINE_POTENTIAL
    field[coarse.node_flat[: coarse.n_unknown]] = coarse_u
    fine_zyx = np.stack(np.unravel_index(domain.node_flat[: domain.n_unknown], domain.shape), 0)
    coarse_zyx = (fine_zyx - 0.5) / 2.0 + 1.0  # fine voxel centres in coarse index space
    expected = ndimage.map_coordinates(field.reshape(coarse.shape), coarse_zyx, order=1)
    boundary = [co.SURFACE_POTENTIAL, co.CENTRELINE_POTENTIAL]
    assert np.allclose(prolongation @ np.concatenate([coarse_u, boundary]), expected, atol=1e-6)


def test_v_cycle_is_symmetric_and_positive_definite(monkeypatch):
    # conjugate gradients need a symmetric positive definite preconditioner; its rows are shared out
    # among threads in blocks, and the thread count must not change a digit
    monkeypatch.setattr(la, "SYSTEM_BLOCK_ROWS", 1000)
    domain, g = tube_domain((0.3, 0.45, 0.4))
    levels = la._multigrid_levels(domain, g, dtype=np.float64)
    assert len(levels) >= 3 and len(levels[0].matrix.parts) >= 4
    rng = np.random.default_rng(1)
    x, y = rng.standard_normal((2, domain.n_unknown))
    one, two = co.Threads(1), co.Threads(2)
    mx, my = la._v_cycle(levels, 0, x, one), la._v_cycle(levels, 0, y, one)
    assert abs(x @ my - mx @ y) <= 1e-9 * np.linalg.norm(x) * np.linalg.norm(my)
    assert x @ mx > 0 and y @ my > 0
    assert np.array_equal(la._v_cycle(levels, 0, x, two), mx)
    assert np.array_equal(levels[0].matrix.product(x, two), levels[0].matrix.to_csr() @ x)
    two.close()


def stranded_tube_domain(spacing=(0.5, 0.6, 0.55)):
    """The tube of :func:`tube_domain` crossed every few millimetres by a strand one voxel thick
    (tissue left in the lumen): the coarser grids do not see the strands."""
    mask, g = straight_tube(spacing)
    nz, ny, nx = mask.shape
    for k, x in enumerate(range(12, nx - 12, 9)):
        if k % 2:
            mask[:, ny // 2 + 4, x] = 0  # along z, off the axis
        else:
            mask[nz // 2 - 5, :, x] = 0  # along y
    axis = np.stack([np.linspace(0, 60, 600), np.zeros(600), np.zeros(600)], axis=1)
    flat, _ = co.voxelise_centreline(cl.build_centreline(axis, smoothing_window_mm=0), mask, g)
    return co.build_domain(mask, flat), g


def test_coarse_rows_are_held_at_least_as_the_galerkin_rows_say(monkeypatch):
    # each coarse row sum is at least COARSE_CORRECTION of the row sum of P^T A P, A the finer
    # grid's operator as used; only the diagonal changes, so each matrix stays symmetric
    monkeypatch.setattr(la, "DIRECT_SOLVE_UNKNOWNS", 1000)  # three grids and more on a small tube
    domain, g = stranded_tube_domain()
    levels = la._multigrid_levels(domain, g, dtype=np.float64)
    assert len(levels) >= 3
    for fine, coarse in zip(levels, levels[1:]):
        a, c = fine.matrix.to_csr(), coarse.matrix.to_csr()
        p = fine.prolongation.to_csr()[:, : coarse.domain.n_unknown]
        galerkin = (p.T @ a @ p).sum(axis=1)
        own = c.sum(axis=1)
        assert np.all(own >= la.COARSE_CORRECTION * galerkin - 1e-9)
        assert abs(c - c.T).max() < 1e-12
        assert np.allclose(c.diagonal(), coarse.diagonal)  # the Jacobi sweeps read the same diagonal
    # the strands hold rows the coarse grid left free: some rows changed
    assert np.any(levels[1].diagonal > float(la._stencil_weights(g).sum()))


def test_holding_the_coarse_rows_saves_iterations_and_keeps_the_solution(monkeypatch):
    monkeypatch.setattr(la, "DIRECT_SOLVE_UNKNOWNS", 1000)
    domain, g = stranded_tube_domain()
    held = co.solve_laplace(domain, g, tolerance=1e-8, dtype=np.float64)
    monkeypatch.setattr(la, "_lump_sinks", lambda levels, threads: None)
    free = co.solve_laplace(domain, g, tolerance=1e-8, dtype=np.float64)
    assert held.relative_residual <= 1e-8 and free.relative_residual <= 1e-8
    assert np.max(np.abs(held.potential - free.potential)) < 0.01  # volts, of 10000
    assert held.iterations <= 0.8 * free.iterations


def test_the_thread_count_changes_no_digit_of_the_potential(monkeypatch):
    monkeypatch.setattr(la, "SYSTEM_BLOCK_ROWS", 1000)
    domain, g = tube_domain((0.5, 0.6, 0.55))
    solved = []
    for threads in (1, 2):
        monkeypatch.setattr(la, "worker_threads", lambda threads=threads: threads)
        solved.append(co.solve_laplace(domain, g))
    assert np.array_equal(solved[0].potential, solved[1].potential)
    assert solved[0].iterations == solved[1].iterations


def test_unknown_solver_is_refused():
    domain, g = tube_domain((1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="unknown Laplace solver"):
        co.solve_laplace(domain, g, solver="jacobi")


def test_domain_requires_padding():
    mask = np.ones((5, 5, 5), np.uint8)
    with pytest.raises(ValueError, match="border"):
        co.build_domain(mask, np.array([62]))


def test_the_ordered_pass_solved_column_by_column_equals_scipys_triangular_solve():
    # 4 entries a row as the ordered pass writes them: up to 3 earlier columns, explicit zeros on the
    # diagonal's column (duplicates), and the unit diagonal
    from scipy import sparse
    from scipy.sparse.linalg import spsolve_triangular

    rng = np.random.default_rng(7)
    count = 3000
    rows = np.arange(count)
    earlier = np.minimum(rng.integers(0, count, (count, 3)), np.maximum(rows[:, None] - 1, 0))
    free = (rng.random((count, 3)) < 0.8) & (rows[:, None] > 0)
    columns = np.where(free, earlier, rows[:, None])
    values = np.where(free, -rng.random((count, 3)) / 3.0, 0.0)

    def matrix() -> sparse.csr_array:  # (a fresh one each time: the solves take it over)
        data = np.c_[values, np.ones(count)].ravel()
        indptr = np.arange(0, 4 * count + 1, 4, dtype=np.int32)
        return sparse.csr_array((data, np.c_[columns, rows].ravel().astype(np.int32), indptr), shape=(count, count))

    rhs = rng.standard_normal((count, 3))
    expected = spsolve_triangular(matrix(), rhs.copy(), lower=True, unit_diagonal=True)
    with co.Threads(2) as threads:
        for order in ("C", "F"):
            solved = co._solve_unit_lower(matrix(), np.array(rhs, order=order), threads=threads)
            assert np.allclose(solved, expected, rtol=1e-13, atol=1e-13)


def test_surface_voxels_are_the_shell_and_the_lumen_voxels_beside_it():
    # a thin tube, so that some centreline voxels lie next to S too; against the definition on the grid
    from scipy import ndimage

    domain, g = tube_domain((0.5, 0.5, 0.5), radius=1.1)
    labels = domain.labels()
    shell = np.zeros(labels.size, dtype=bool)
    shell[domain.shell_flat] = True
    beside = ndimage.binary_dilation(shell.reshape(labels.shape)).reshape(-1) & (labels.reshape(-1) > 0)
    assert np.any(beside[domain.centre_flat])  # the case the flags per centreline voxel cover
    laplace = co.solve_laplace(domain, g)
    centre_lps = g.zyx_to_lps(np.stack(np.unravel_index(domain.centre_flat, domain.shape), axis=1))
    found = co.eulerian_correspondence(domain, g, laplace, centre_lps)
    expected = np.concatenate([np.flatnonzero(beside), domain.shell_flat])
    assert np.array_equal(found.surface_flat, expected)


def test_the_released_code_grid_is_numbered_again_the_same():
    # the solve and the ordered pass free the grid-sized codes while they hold their own arrays; a read
    # after them numbers the same codes (the handle repair and the surface voxels look them up)
    domain, g = tube_domain((0.6, 0.5, 0.7), radius=4.0)
    built = domain.code.copy()
    assert set(np.unique(built[built < 0])) >= {-1, -2}  # outside R, and the centreline's codes
    laplace = co.solve_laplace(domain, g)
    assert domain.numbered is None  # released by the solve
    assert np.array_equal(domain.code, built)
    centre_lps = g.zyx_to_lps(np.stack(np.unravel_index(domain.centre_flat, domain.shape), axis=1))
    co.eulerian_correspondence(domain, g, laplace, centre_lps)
    assert domain.numbered is None  # nothing reads them next: left to be numbered when read
    co.eulerian_correspondence(domain, g, laplace, centre_lps, keep_nodes=True)
    assert domain.numbered is not None  # the handle repair reads them next: numbered at once
    assert np.array_equal(domain.code, built)


def test_the_shell_is_every_face_neighbour_of_the_lumen_outside_it_once():
    # a lumen of many small parts (found by three directions a thread: repeats must be dropped)
    from scipy import ndimage

    rng = np.random.default_rng(5)
    lumen = np.pad(ndimage.gaussian_filter(rng.random((30, 40, 50)), 1.0) > 0.5, 1)
    flat = np.flatnonzero(lumen)
    domain = co.build_domain(lumen, flat[::97])
    expected = np.flatnonzero(ndimage.binary_dilation(lumen) & ~lumen)  # (the default structure: faces)
    assert np.array_equal(domain.shell_flat, expected)
    assert np.array_equal(np.sort(domain.node_flat[: domain.n_unknown]), np.setdiff1d(flat, flat[::97]))
    assert np.array_equal(domain.code[domain.node_flat], np.arange(domain.node_flat.size))
