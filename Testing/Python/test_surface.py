"""The surface stage's coarse contour (issue 14): against the analytic torus, and where it must not be used."""

from __future__ import annotations

import numpy as np
import pytest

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
    # the faces lie where the voxels' faces do: half a voxel outside the lumen's outer voxel centres
    assert np.allclose(zyx.min(axis=0), [1.5, 3.5, 1.5]) and np.allclose(zyx.max(axis=0), [9.5, 7.5, 5.5])
    assert surface.euler_characteristic(coarse) == 2


@pytest.mark.parametrize(("slit_at", "width"), [(5, 1), (6, 1), (5, 2)])
def test_a_coarse_contour_that_joins_walls_is_not_used(slit_at, width):
    """A slab with a slit through it (a ring): blocks that straddle the slit join its walls, so the
    full grid is contoured and the ring's hole kept."""
    mask = np.zeros((12, 30, 40), np.uint8)
    mask[2:10, 2:28, 2 : slit_at + width + 5] = 1
    mask[2:10, 6:24, slit_at : slit_at + width] = 0
    assert surface.euler_characteristic(surface.coarse_marching_cubes(mask)) == 2  # the slit closed
    details: dict = {}
    mesh = surface.mesh_lumen(mask, ImageGeometry(mask.shape), grid_factor=2, details=details)
    assert details["grid_factor"] == 1 and details["decimation"] == 0.75
    assert surface_topology(polydata_triangles(mesh))["genus"] == 1.0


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
