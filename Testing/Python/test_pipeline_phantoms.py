"""End-to-end accuracy on analytic phantoms: the acceptance bounds of the product."""

import numpy as np
import pytest
from conftest import circular_error, points_of, tcoords_of
from scipy.spatial import cKDTree

from ColonTextureLib import pipeline
from ColonTextureLib.synthetic import phantoms


def torus_errors(result, phantom):
    points = points_of(result.surface)
    u, v = tcoords_of(result.surface)
    toroidal, poloidal = phantoms.torus_angles(points, phantom.truth)
    u_error = np.degrees(circular_error(np.pi * u, poloidal))
    v_error = circular_error(2 * np.pi * v, toroidal) / (2 * np.pi)  # fraction of the loop
    return u, v, u_error, v_error, poloidal, toroidal


def check_torus(result, phantom):
    u, v, u_error, v_error, poloidal, toroidal = torus_errors(result, phantom)
    print(
        f"torus U error median {np.median(u_error):.3f} deg, p95 {np.percentile(u_error, 95):.3f} deg; "
        f"V error median {np.median(v_error):.5f}, p95 {np.percentile(v_error, 95):.5f}"
    )
    assert np.median(u_error) <= 2.0 and np.percentile(u_error, 95) <= 6.0
    assert np.median(v_error) <= 0.003 and np.percentile(v_error, 95) <= 0.01
    # eq. 10: U increases counter-clockwise about the heading (the analytic angle's sense)
    assert abs(np.mean(np.exp(1j * (np.pi * u - poloidal)))) > 0.99
    assert abs(np.mean(np.exp(1j * (np.pi * u + poloidal)))) < 0.1
    # V runs counter-clockwise seen from superior
    assert abs(np.mean(np.exp(1j * (2 * np.pi * v - toroidal)))) > 0.99
    quality = result.report["quality"]
    assert quality["folded_triangles"] == 0
    assert quality["tears"] == 0
    assert np.all(np.isfinite(u)) and np.all((u >= 0) & (u < 2))
    assert np.all(np.isfinite(v)) and np.all((v >= 0) & (v <= 1))


def test_torus_matches_analytic_angles(torus_result, torus_phantom):
    check_torus(torus_result, torus_phantom)


def test_torus_with_permuted_spacing():
    phantom = phantoms.torus_phantom(spacing=(1.0, 0.7, 0.7))
    check_torus(pipeline.texture_mask(phantom.mask, phantom.geometry, closed=True), phantom)


def test_torus_conformality_matches_analytic(torus_result, torus_phantom):
    """On the torus K = max(rho / R, R / rho) (rho: distance from the torus axis)."""
    from ColonTextureLib.arrays import polydata_triangles
    from ColonTextureLib.evaluation import quality

    points = points_of(torus_result.surface)
    triangles = polydata_triangles(torus_result.surface)
    u, v = tcoords_of(torus_result.surface)
    r_mean = torus_result.report["quality"]["mean_radius_mm"]
    chart = quality.chart_coordinates(
        triangles, u, v, radius_mm=r_mean, length_mm=torus_result.centreline.length, closed=True
    )
    k = quality.triangle_distortion(points, triangles, chart)["conformality"]
    centroid = points[triangles].mean(axis=1) - np.asarray(torus_phantom.truth["centre_lps"])
    rho = np.hypot(centroid[:, 0], centroid[:, 1])
    ring = torus_phantom.truth["ring_radius_mm"]
    analytic = np.maximum(rho / ring, ring / rho)
    relative = np.abs(k - analytic) / analytic
    print(f"torus K relative error median {np.median(relative):.4f}, p95 {np.percentile(relative, 95):.4f}")
    assert np.median(relative) <= 0.05
    assert torus_result.report["quality"]["folded_triangles"] == 0


def test_tube_follows_the_analytic_centreline(tube_result, tube_phantom):
    truth = np.asarray(tube_phantom.truth["centreline_lps"])
    centreline = tube_result.centreline
    # ours -> analytic, leaving out the reported extensions beyond the given endpoints
    extension = tube_result.report["centreline_extension"]
    keep = (centreline.arc_length >= extension["rectum_mm"] + 1) & (
        centreline.arc_length <= centreline.length - extension["caecum_mm"] - 1
    )
    ours_to_truth, _ = cKDTree(truth).query(centreline.points[keep])
    truth_to_ours, _ = cKDTree(centreline.points).query(truth)
    print(
        f"tube centreline: ours->analytic mean {ours_to_truth.mean():.3f} mm (max {ours_to_truth.max():.3f}), "
        f"analytic->ours mean {truth_to_ours.mean():.3f} mm"
    )
    assert ours_to_truth.mean() <= 1.0 and truth_to_ours.mean() <= 1.0


def test_tube_v_increases_along_the_analytic_centreline(tube_result, tube_phantom):
    truth = np.asarray(tube_phantom.truth["centreline_lps"])
    points = points_of(tube_result.surface)
    _, v = tcoords_of(tube_result.surface)
    _, nearest = cKDTree(truth).query(points)
    interior = (nearest > 20) & (nearest < len(truth) - 20)  # exclude the round end caps
    order = np.argsort(nearest[interior])
    bins = np.array_split(v[interior][order], 200)
    medians = np.array([np.median(b) for b in bins])
    assert np.all(np.diff(medians) > 0)
    # and vertex by vertex V follows the analytic arc length closely
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
    assert np.corrcoef(v[interior], arc[nearest[interior]])[0, 1] > 0.999


def test_tube_quality(tube_result):
    quality = tube_result.report["quality"]
    print(
        f"tube: {quality['folded_triangles']} folded of {tube_result.report['counts']['triangles']}, "
        f"{quality['tears']} tears"
    )
    assert quality["folded_fraction"] <= 0.001
    assert quality["tears"] == 0
    assert quality["unresolved_surface_voxels"] == 0
    u, v = tcoords_of(tube_result.surface)
    assert np.all((u >= 0) & (u < 2)) and np.all((v >= 0) & (v <= 1))
    assert v.min() < 0.01 and v.max() > 0.99


def test_normals_point_into_the_lumen(tube_result, tube_phantom):
    from vtk.util import numpy_support

    points = points_of(tube_result.surface)
    normals = numpy_support.vtk_to_numpy(tube_result.surface.GetPointData().GetNormals())
    truth = np.asarray(tube_phantom.truth["centreline_lps"])
    _, nearest = cKDTree(truth).query(points)
    inward = truth[nearest] - points
    assert np.mean(np.sum(normals * inward, axis=1) > 0) > 0.99


@pytest.mark.real_data
def test_real_colon_end_to_end(real_colon, real_colon_result):
    points, landmarks = real_colon["points"], real_colon["landmarks"]
    result = real_colon_result
    reference = points[: landmarks["AO"]]
    distance, _ = cKDTree(reference).query(result.centreline.points)
    back, _ = cKDTree(result.centreline.points).query(reference)
    quality = result.report["quality"]
    print(
        f"\nreal colon (gca-edin-00090): centreline -> reference midline mean {distance.mean():.2f} mm, "
        f"max {distance.max():.2f} mm; reference -> centreline mean {back.mean():.2f} mm, max {back.max():.2f} mm; "
        f"{quality['folded_triangles']} folded triangles ({100 * quality['folded_fraction']:.2f} %), "
        f"{quality['tears']} tears, {result.report['counts']['triangles']} triangles, "
        f"{sum(result.report['timings_s'].values()):.1f} s"
    )
    u, v = tcoords_of(result.surface)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(v))
    assert distance.mean() < 3.0  # loose guard: the midline is followed, no loop is skipped
    assert back.mean() < 3.0
    # the shared colon's walls touch in two places: two handles in the mask's surface, cut by the repair
    topology = result.report["topology"]
    print(f"real colon topology: {topology}, folded chart area {100 * quality['folded_area_fraction']:.3f} %")
    assert topology["before_repair"]["genus"] == 2.0
    assert topology["components"] == 1 and topology["boundary_edges"] == 0 and topology["non_manifold_edges"] == 0
    assert topology["genus"] == 0.0


def test_topology_of_the_phantoms(torus_result, tube_result):
    torus = {
        "components": 1,
        "euler_characteristic": 0,
        "genus": 1.0,
        "boundary_edges": 0,
        "boundary_loops": 0,
        "non_manifold_edges": 0,
    }
    assert torus_result.report["topology"] == {**torus, "before_repair": torus, "target_genus": 1.0}
    assert torus_result.report["repairs"]["handles"]["cuts"] == []  # a closed loop keeps its one handle
    tube = tube_result.report["topology"]
    assert tube["genus"] == 0.0 and tube["euler_characteristic"] == 2
