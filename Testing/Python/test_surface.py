"""The surface stage's coarse contour: against the analytic torus, with thin walls held outside, and where it
must not be used."""

from __future__ import annotations

import numpy as np
import pytest
import vtk

from ColonTextureLib import pipeline
from ColonTextureLib.arrays import polydata_points, polydata_triangles
from ColonTextureLib.evaluation.quality import surface_topology
from ColonTextureLib.geometry import ImageGeometry
from ColonTextureLib.stages import surface
from ColonTextureLib.synthetic import phantoms

RING_MM, TUBE_MM = 40.0, 10.0


@pytest.fixture(scope="module")
def torus():
    return phantoms.torus_phantom(spacing=(0.9, 0.7, 0.6), ring_radius_mm=RING_MM, tube_radius_mm=TUBE_MM)


def distance_to_torus(mesh, phantom) -> np.ndarray:
    offset = polydata_points(mesh) - np.asarray(phantom.truth["centre_lps"])
    return np.abs(np.hypot(np.hypot(offset[:, 0], offset[:, 1]) - RING_MM, offset[:, 2]) - TUBE_MM)


def smallest_angles_deg(mesh) -> np.ndarray:
    points, triangles = polydata_points(mesh), polydata_triangles(mesh)
    angles = []
    for corner in range(3):
        a = points[triangles[:, (corner + 1) % 3]] - points[triangles[:, corner]]
        b = points[triangles[:, (corner + 2) % 3]] - points[triangles[:, corner]]
        cosine = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        angles.append(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))
    return np.min(angles, axis=0)


def test_the_coarse_contour_lies_on_the_torus_as_closely_as_the_full_grids(torus):
    """Anisotropic voxels; the same triangle count within 5 %, a closed genus-1 manifold, no needles."""
    meshes = {}
    for factor in (1, 2):
        details: dict = {}
        meshes[factor] = surface.mesh_lumen(torus.mask, torus.geometry, grid_factor=factor, details=details)
        assert details["grid_factor"] == factor
    fine, coarse = meshes[1], meshes[2]
    topology = surface_topology(polydata_triangles(coarse), coarse.GetNumberOfPoints())
    assert topology["genus"] == 1.0 and topology["components"] == 1
    assert topology["boundary_edges"] == 0 and topology["non_manifold_edges"] == 0
    assert abs(coarse.GetNumberOfPolys() / fine.GetNumberOfPolys() - 1.0) < 0.05
    fine_error, coarse_error = distance_to_torus(fine, torus), distance_to_torus(coarse, torus)
    # the smallest voxel is 0.6 mm; the full grid's surface: mean 0.04 mm, max 0.36 mm
    assert coarse_error.mean() <= 1.25 * fine_error.mean() and coarse_error.mean() < 0.06
    assert coarse_error.max() < 0.45
    assert np.mean(smallest_angles_deg(coarse) < 10.0) <= 0.001


def test_the_coarse_contour_counts_the_blocks_lumen_voxels():
    """A box of 2 x 2 x 2 blocks: the contour at half a block crosses each block edge at its middle."""
    mask = np.zeros((12, 12, 12), np.uint8)
    mask[2:10, 4:8, 2:6] = 1  # blocks 1-4, 2-3, 1-2: on block boundaries
    coarse = surface.coarse_marching_cubes(mask)
    zyx = polydata_points(coarse)[:, ::-1] - 1.0  # marching_cubes' space is the grid padded by 1
    # the faces lie where the voxels' faces do: half a voxel outside the lumen's outer voxel centres (to
    # 1/256 of a voxel: the level is 1/64 below 4 of the 8 voxels, the crossing 1/512 of a block off)
    low, high = zyx.min(axis=0), zyx.max(axis=0)
    assert np.allclose(low, [1.5, 3.5, 1.5], atol=0.005) and np.allclose(high, [9.5, 7.5, 5.5], atol=0.005)
    assert surface_topology(polydata_triangles(coarse))["euler_characteristic"] == 2


def test_half_full_blocks_leave_no_point_on_the_level():
    """A lumen a voxel thick makes half-full blocks: unsmoothed, the coarse contour is still a closed
    manifold (on the level, the crossings of a vertex's edges would coincide and merge when cleaned)."""
    mask = np.zeros((14, 14, 14), np.uint8)
    mask[3:11, 3:11, 3:11] = 1
    mask[3:11, 3:11, 11] = 1  # one voxel more on x: blocks half full along the far face
    details: dict = {}
    mesh = surface.mesh_lumen(mask, ImageGeometry(mask.shape), grid_factor=2, smoothing_iterations=0,
                              relaxation_iterations=0, decimation_target_reduction=0.8, details=details)  # fmt: skip
    topology = surface_topology(polydata_triangles(mesh), mesh.GetNumberOfPoints())
    assert details["grid_factor"] == 2
    assert topology["euler_characteristic"] == 2 and topology["non_manifold_edges"] == 0
    assert topology["boundary_edges"] == 0


@pytest.mark.parametrize(("slit_at", "width"), [(5, 1), (6, 1), (5, 2)])
def test_a_coarse_contour_holds_thin_walls_outside(slit_at, width):
    """A slab with a slit through it (a ring), anisotropic voxels: blocks that straddle the slit join
    its walls; held outside, they keep the ring's hole, and the surface stays within a voxel of the
    full grid's."""
    mask = np.zeros((12, 30, 40), np.uint8)
    mask[2:10, 2:28, 2 : slit_at + width + 5] = 1
    mask[2:10, 6:24, slit_at : slit_at + width] = 0
    full_chi = surface_topology(polydata_triangles(surface.marching_cubes(mask)))["euler_characteristic"]
    plain, held = surface.coarse_marching_cubes(mask), surface.coarse_marching_cubes(mask, keep_walls=True)
    assert surface_topology(polydata_triangles(plain))["euler_characteristic"] == 2  # the slit closed
    assert surface_topology(polydata_triangles(held))["euler_characteristic"] == full_chi == 0
    geometry = ImageGeometry(mask.shape, spacing=(0.6, 0.8, 1.0))
    details: dict = {}
    mesh = surface.mesh_lumen(mask, geometry, grid_factor=2, details=details)
    assert details["grid_factor"] == 2 and details["walls_held"]
    assert surface_topology(polydata_triangles(mesh))["genus"] == 1.0
    distance = vtk.vtkImplicitPolyDataDistance()
    distance.SetInput(surface.mesh_lumen(mask, geometry, grid_factor=1))
    error = np.abs([distance.EvaluateFunction(point) for point in polydata_points(mesh)])
    assert error.mean() < 0.2 and error.max() < 0.6  # (the smallest voxel is 0.6 mm)


def test_a_coarse_contour_whose_gained_handle_and_lost_part_cancel_is_not_used():
    """The coarse blocks bridge a slit a voxel wide (a handle) and cut a neck a voxel thin (a part):
    the Euler characteristic is unchanged, the number of parts is not."""
    mask = np.zeros((28, 26, 40), np.uint8)
    mask[4:12, 4:22, 4:36] = 1  # a slab split into a U by a gap 3 voxels wide ...
    mask[4:12, 11:14, 8:16] = 0
    mask[4:12, 12, 16:24] = 0  # ... 1 voxel wide here
    mask[4:12, 11:14, 24:36] = 0
    mask[12:16, 6, 10] = 1  # a neck a voxel thin
    mask[16:24, 4:12, 4:12] = 1  # to a bulb
    full, coarse = surface.marching_cubes(mask), surface.coarse_marching_cubes(mask)
    full_topology, coarse_topology = (surface_topology(polydata_triangles(m)) for m in (full, coarse))
    assert coarse_topology["euler_characteristic"] == full_topology["euler_characteristic"]
    assert coarse_topology["components"] != full_topology["components"]
    details: dict = {}
    mesh = surface.mesh_lumen(mask, ImageGeometry(mask.shape), grid_factor=2, details=details)
    assert details["grid_factor"] == 1 and not details["walls_held"]  # (holding the slit's wall loses the neck too)
    assert surface_topology(polydata_triangles(mesh))["genus"] == 0.0


def test_a_decimation_that_keeps_more_than_the_coarse_grid_has_contours_the_full_grid(torus):
    """The decimation keeps its meaning: half of the full grid's triangles is more than the coarse
    contour's quarter, so the full grid is contoured and decimated by half."""
    details: dict = {}
    mesh = surface.mesh_lumen(torus.mask, torus.geometry, grid_factor=2, decimation_target_reduction=0.5,
                              details=details)  # fmt: skip
    assert details["grid_factor"] == 1 and details["decimation"] == 0.5
    assert abs(mesh.GetNumberOfPolys() / (0.5 * details["contour_triangles"]) - 1.0) < 0.02


def test_a_run_reports_the_grid_its_surface_was_contoured_on():
    phantom = phantoms.tube_phantom(spacing=(0.8, 0.8, 1.0))
    ends = {"rectum": phantom.truth["rectum_lps"], "caecum": phantom.truth["caecum_lps"]}
    default = pipeline.texture_mask(phantom.mask, phantom.geometry, **ends)
    assert default.report["surface"]["grid_factor"] == 1  # a small lumen: the full grid
    coarse = pipeline.texture_mask(phantom.mask, phantom.geometry, **ends,
                                   parameters=pipeline.Parameters(surface_grid=2))  # fmt: skip
    section = coarse.report["surface"]
    assert section["grid_factor"] == 2 and section["grid_factor_requested"] == 2
    assert coarse.report["quality"]["folded_triangles"] == 0 and coarse.report["quality"]["tears"] == 0
    assert abs(coarse.surface.GetNumberOfPolys() / default.surface.GetNumberOfPolys() - 1.0) < 0.05


# --- mesh hygiene: one closed, consistently oriented 2-manifold -------------------------------------------


def _polydata(points, triangles):
    import vtk
    from vtk.util import numpy_support

    mesh = vtk.vtkPolyData()
    vtk_points = vtk.vtkPoints()
    vtk_points.SetData(numpy_support.numpy_to_vtk(np.asarray(points, dtype=float), deep=True))
    mesh.SetPoints(vtk_points)
    cells = vtk.vtkCellArray()
    for triangle in triangles:
        cells.InsertNextCell(3, [int(i) for i in triangle])
    mesh.SetPolys(cells)
    return mesh


OCTAHEDRON = (
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
    [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]],
)


def test_each_mesh_defect_is_counted():
    points, triangles = OCTAHEDRON
    assert set(surface.mesh_defects(_polydata(points, triangles)).values()) == {0}
    flipped = [list(t) for t in triangles]
    flipped[0] = flipped[0][::-1]  # one triangle the other way round: its three edges misoriented
    assert surface.mesh_defects(_polydata(points, flipped))["misoriented_edges"] == 3
    assert surface.mesh_defects(_polydata(points, triangles[1:]))["boundary_edges"] == 3  # a hole
    fin = [*triangles, [0, 2, 6]]  # a third triangle on edge 0-2 (and a boundary round it)
    counts = surface.mesh_defects(_polydata([*points, [1, 1, 1]], fin))
    assert counts["non_manifold_edges"] == 1 and counts["boundary_edges"] == 2
    # two octahedra sharing one vertex: a bowtie, one surface but two fans round the shared vertex
    second = np.add(points, [2.0, 0.0, 0.0])
    joined = np.concatenate([points, second[[0, 2, 3, 4, 5]]])
    renumber = np.r_[6, 0, np.arange(7, 11)]  # the second one's vertex 1 (at x = 1) is the first one's vertex 0
    other = renumber[np.asarray(triangles)]
    bowtie = surface.mesh_defects(_polydata(joined, [*triangles, *other]))
    assert bowtie["non_manifold_vertices"] == 1 and bowtie["non_manifold_edges"] == 0
    degenerate = [*points, [0.5, 0.0, 0.5]]  # the midpoint of edge 0-4: a triangle of no area on it
    assert surface.mesh_defects(_polydata(degenerate, [*triangles, [0, 4, 6]]))["degenerate_triangles"] == 1
    apart = np.concatenate([points, np.add(points, [5.0, 0.0, 0.0])])
    assert surface.mesh_defects(_polydata(apart, [*triangles, *(np.asarray(triangles) + 6)]))["extra_components"] == 1


def test_a_run_reports_a_clean_mesh_and_checks_the_decimation(tube_result):
    meshing = tube_result.report["surface"]
    assert meshing["defects"] == dict.fromkeys(meshing["defects"], 0) and meshing["mesh_repair"] is None
    assert set(surface.mesh_defects(tube_result.surface).values()) == {0}


def test_the_topology_preserving_decimation_keeps_the_handles_phantoms_walls_apart():
    from ColonTextureLib.synthetic.handles import handles_phantom

    phantom = handles_phantom(spacing=(1.0, 1.0, 1.0), per_kind=0, limbs=2, limb_mm=50.0)
    contour = surface.marching_cubes(phantom.mask)
    kept = surface._decimate_keeping_topology(contour, 0.75)
    assert set(surface.mesh_defects(kept).values()) == {0}
    assert kept.GetNumberOfPolys() < 0.5 * contour.GetNumberOfPolys()
    assert surface_topology(polydata_triangles(kept))["genus"] == 0.0
