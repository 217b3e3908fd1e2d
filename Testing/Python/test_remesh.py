"""The cut lumen's surface made from the uncut lumen's mesh (stages/remesh.py) against the cut lumen
meshed whole: a ring under anisotropic voxels cut through (genus 1 -> 0), notched and bitten."""

from __future__ import annotations

import numpy as np
import pytest
import vtk

from ColonTextureLib.arrays import polydata_points, polydata_triangles
from ColonTextureLib.geometry import ImageGeometry
from ColonTextureLib.stages import quality, remesh, surface

OPTIONS = {"decimation_target_reduction": 0.75}
SPACINGS = [(0.9, 0.7, 0.7), (0.7, 0.7, 1.5)]  # (x, y, z) mm
CUTS = {  # [z, y, x] voxels removed from the ring
    "through": (slice(None), slice(33, 38), slice(20, 50)),
    "notch": (slice(None), slice(None), slice(26, 33)),
    "bite": (slice(20, 40), slice(52, 60), slice(88, 93)),
}


def _ring() -> np.ndarray:
    z, y, x = np.mgrid[0:60, 0:70, 0:120]
    return (np.hypot(y - 35, x - 60) - 25) ** 2 + (z - 30) ** 2 < 8**2


def _distances(points: np.ndarray, to: vtk.vtkPolyData) -> np.ndarray:
    """Each point's distance (mm) to the surface ``to``."""
    distance = vtk.vtkImplicitPolyDataDistance()
    distance.SetInput(to)
    return np.abs([distance.EvaluateFunction(p) for p in points])


def _genus(mesh: vtk.vtkPolyData) -> float:
    return quality.surface_topology(polydata_triangles(mesh), mesh.GetNumberOfPoints())["genus"]


@pytest.fixture(scope="module", params=SPACINGS, ids=["0.9x0.7x0.7", "0.7x0.7x1.5"])
def ring(request):
    before = _ring()
    geometry = ImageGeometry(before.shape, spacing=request.param)
    return before, geometry, surface.mesh_lumen(before, geometry, **OPTIONS)


@pytest.mark.parametrize("cut", sorted(CUTS))
def test_a_patched_surface_is_the_cut_lumen_meshed_whole_within_a_tenth_of_a_voxel(ring, cut):
    before, geometry, uncut = ring
    after = before.copy()
    after[CUTS[cut]] = False
    whole = surface.mesh_lumen(after, geometry, **OPTIONS)
    patched, info = remesh.patch_surface(uncut, before, after, geometry, **OPTIONS)
    assert patched is not None, info
    assert info["boxes"] == 1 and info["replaced_triangles"] > 0
    assert sum(surface.mesh_defects(patched).values()) == 0 and info["defects"] == surface.mesh_defects(patched)
    assert _genus(patched) == _genus(whole) == (0.0 if cut == "through" else 1.0)
    points = polydata_points(patched)
    voxel = min(geometry.spacing)
    assert np.percentile(_distances(points, whole), 99) < 0.1 * voxel
    assert _distances(points, whole).max() < 0.25 * voxel
    assert _distances(polydata_points(whole), patched).max() < 0.4 * voxel
    # away from the box the old mesh is kept point for point
    changed = geometry.zyx_to_lps(np.argwhere(before != after))
    far = np.min(np.linalg.norm(points[:, None, :] - changed[None, ::50, :], axis=2), axis=1) > 25.0
    old = {tuple(p) for p in polydata_points(uncut).round(9)}
    assert far.sum() > 0.3 * len(points)
    assert all(tuple(p) in old for p in points[far].round(9))
    # normals into the lumen, as the whole mesh's: the ring's tube centre is inside
    normals = np.asarray(patched.GetPointData().GetNormals())
    zyx = geometry.lps_to_zyx(points)
    radial = np.hypot(zyx[:, 1] - 35, zyx[:, 2] - 60)
    inward = np.stack([np.zeros(len(zyx)), 35 - zyx[:, 1], 60 - zyx[:, 2]], axis=1) * (radial - 25)[:, None]
    inward[:, 0] = 30 - zyx[:, 0]
    inward_lps = geometry.zyx_to_lps(zyx + inward) - points  # (a direction towards the tube's centre line)
    on_tube = np.abs(np.hypot(radial - 25, zyx[:, 0] - 30) - 8) < 2
    assert np.mean(np.einsum("ij,ij->i", normals[on_tube], inward_lps[on_tube]) > 0) > 0.99


def test_an_unchanged_lumen_keeps_its_surface_and_a_large_cut_is_meshed_whole(ring):
    before, geometry, uncut = ring
    same, info = remesh.patch_surface(uncut, before, before.copy(), geometry, **OPTIONS)
    assert same is uncut and info == {"boxes": 0, "replaced_triangles": 0}
    after = before.copy()
    after[:, :, :60] = False  # half the ring
    patched, info = remesh.patch_surface(uncut, before, after, geometry, **OPTIONS)
    assert patched is None and info["refused"] == "cut too large"


def test_cuts_far_apart_are_patched_in_boxes_of_their_own(ring):
    before, geometry, uncut = ring
    after = before.copy()
    for cut in ("through", "bite"):
        after[CUTS[cut]] = False
    patched, info = remesh.patch_surface(uncut, before, after, geometry, **OPTIONS)
    whole = surface.mesh_lumen(after, geometry, **OPTIONS)
    assert patched is not None, info
    assert info["boxes"] == 2
    assert sum(surface.mesh_defects(patched).values()) == 0 and _genus(patched) == _genus(whole) == 0.0
    assert np.percentile(_distances(polydata_points(patched), whole), 99) < 0.1 * min(geometry.spacing)


def test_a_cut_that_splits_the_lumen_is_meshed_whole_and_a_chunk_cut_out_is_patched(ring):
    """Cut across both sides of the ring (two parts, the patch's check refuses the second) and a
    length of the tube removed inside one box (two cut ends sewn in)."""
    before, geometry, uncut = ring
    after = before.copy()
    after[:, 30:41, :] = False
    patched, info = remesh.patch_surface(uncut, before, after, geometry, **OPTIONS)
    assert patched is None and info["refused"] == "defects: extra_components 1"
    after = before.copy()
    after[:, 28:43, 15:46] = False
    patched, info = remesh.patch_surface(uncut, before, after, geometry, **OPTIONS)
    whole = surface.mesh_lumen(after, geometry, **OPTIONS)
    assert patched is not None, info
    assert sum(surface.mesh_defects(patched).values()) == 0 and _genus(patched) == _genus(whole) == 0.0
    assert np.percentile(_distances(polydata_points(patched), whole), 99) < 0.1 * min(geometry.spacing)


@pytest.mark.parametrize("seed", range(6))
def test_random_cuts_are_patched_as_the_whole_re_mesh(ring, seed):
    """Two boxes cut out round random lumen voxels (through the wall, or a cavity inside): one closed
    manifold of the whole re-mesh's genus, within a tenth of a voxel of it."""
    before, geometry, uncut = ring
    rng = np.random.default_rng(seed)
    after = before.copy()
    inside = np.argwhere(before)
    for _ in range(2):  # (boxes centred in the lumen, of 2-9 voxels a side)
        centre, size = inside[rng.integers(len(inside))], rng.integers(2, 10, 3)
        after[tuple(slice(max(int(c - s // 2), 0), int(c + s - s // 2)) for c, s in zip(centre, size))] = False
    patched, info = remesh.patch_surface(uncut, before, after, geometry, **OPTIONS)
    assert patched is not None, info  # (a cavity cut inside the lumen: its shell left out, as meshing whole does)
    whole = surface.mesh_lumen(after, geometry, **OPTIONS)
    assert sum(surface.mesh_defects(patched).values()) == 0
    assert _genus(patched) == _genus(whole)
    assert np.percentile(_distances(polydata_points(patched), whole), 99) < 0.1 * min(geometry.spacing)
