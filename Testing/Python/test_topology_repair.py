"""Handle repair and map repair against known answers: a U-shaped tube whose limbs touch
(a handle in the mask), the torus (a loop keeps its handle), an injected tear, and the shared real
colon (two handles)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import points_of, tcoords_of
from scipy.spatial import cKDTree

from ColonTextureLib import pipeline
from ColonTextureLib.arrays import polydata_triangles
from ColonTextureLib.evaluation import quality
from ColonTextureLib.stages import repair
from ColonTextureLib.synthetic import phantoms

LIMB_TOP_MM = 80.0  # the limbs run from z = 0 to 80 mm; the bend above is not a limb
BEND_REACH_MM = 10.0  # within a tube radius of the bend the Laplace V departs from the closest-point truth


@pytest.fixture(scope="module")
def limbs():
    return phantoms.touching_limbs_phantom(spacing=(0.7, 0.7, 1.0), bulge_mm=1.9)


def _run(phantom, **parameters):
    return pipeline.texture_mask(
        phantom.mask,
        phantom.geometry,
        rectum=phantom.truth["rectum_lps"],
        caecum=phantom.truth["caecum_lps"],
        parameters=pipeline.Parameters(**parameters),
    )


def _v_error_mm(result, phantom) -> tuple[np.ndarray, np.ndarray]:
    """|V L - s| on the limbs (mm), s the analytic arc length of the vertex's own limb; and the limb mask."""
    truth = np.asarray(phantom.truth["centreline_lps"])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
    points = points_of(result.surface)
    _, v = tcoords_of(result.surface)
    s = np.empty(len(points))
    for side in (-1.0, 1.0):
        own = np.flatnonzero((np.sign(truth[:, 0]) == side) | (truth[:, 2] > LIMB_TOP_MM))
        here = np.sign(points[:, 0]) == side
        s[here] = arc[own][cKDTree(truth[own]).query(points[here])[1]]
    extension = result.report["centreline_extension"]["rectum_mm"]
    error = np.abs(v * result.report["centreline_length_mm"] - extension - s)
    on_limbs = (points[:, 2] < LIMB_TOP_MM - BEND_REACH_MM) & (s > 10.0) & (s < arc[-1] - 10.0)  # nor the end caps
    return error / arc[-1], on_limbs


def test_touching_limbs_are_cut_apart(limbs):
    result = _run(limbs)
    report = result.report
    quality_numbers, topology = report["quality"], report["topology"]
    error, on_limbs = _v_error_mm(result, limbs)
    cuts = report["repairs"]["handles"]["cuts"]
    points = points_of(result.surface)
    near_cut = np.zeros(len(points), dtype=bool)
    for cut in cuts:
        near_cut |= np.linalg.norm(points - np.asarray(cut["position_lps"]), axis=1) < 12.0
    print(
        f"\ntouching limbs (overlap {limbs.truth['overlap_mm']:.1f} mm): genus {topology['before_repair']['genus']} -> "
        f"{topology['genus']}, {quality_numbers['folded_triangles']} folded of {report['counts']['triangles']}, "
        f"{quality_numbers['tears']} tears; V error on the limbs median {np.median(error[on_limbs]):.4f}, "
        f"p95 {np.percentile(error[on_limbs], 95):.4f}, max {error[on_limbs].max():.4f} "
        f"(near the cuts max {error[on_limbs & near_cut].max():.4f}); cuts {[(c['kind'], c['v']) for c in cuts]}"
    )
    assert topology["before_repair"]["genus"] == 1.0 and topology["genus"] == 0.0
    assert topology["components"] == 1 and topology["boundary_edges"] == 0
    assert quality_numbers["tears"] == 0 and quality_numbers["folded_triangles"] == 0
    assert quality_numbers["degenerate_triangles"] == 0
    # the contact is cut once the correspondence is known: a box round it meshed again and sewn in
    patch = report["surface"]["patch"]
    assert patch["boxes"] == 1 and "refused" not in patch, patch
    # the centreline follows the U, not the contact: its length is the U's (plus the two end caps)
    assert report["centreline_length_mm"] > limbs.truth["length_mm"]
    kinds = {cut["kind"] for cut in cuts}
    assert "shortcut" in kinds
    shortcut = next(cut for cut in cuts if cut["kind"] == "shortcut")
    assert shortcut["v"][0] < 0.3 and shortcut["v"][1] > 0.7  # it separates the two limbs, far apart along V
    assert np.percentile(error[on_limbs], 95) < 0.007  # of the U's length (190 mm)
    assert error[on_limbs].max() < 0.01  # the bound (about 1.9 mm)
    assert error[on_limbs & near_cut].max() < 0.01


def test_without_handle_repair_the_limbs_short_circuit(limbs):
    result = _run(limbs, keep_handles=True)
    error, on_limbs = _v_error_mm(result, limbs)
    assert result.report["topology"]["genus"] == 1.0 and result.report["repairs"]["handles"]["applied"] is False
    assert result.report["centreline_length_mm"] < 0.6 * limbs.truth["length_mm"]  # through the contact
    assert error[on_limbs].max() > 0.2


def test_map_repair_removes_injected_folds_and_tears_and_keeps_the_rest(tube_result):
    points, triangles = points_of(tube_result.surface), polydata_triangles(tube_result.surface)
    u, v = tcoords_of(tube_result.surface)
    length = tube_result.centreline.length
    broken_u, broken_v = u.copy(), v.copy()
    patch = np.linalg.norm(points - points[np.argmin(np.abs(v - 0.5))], axis=1) < 5.0
    rng = np.random.default_rng(3)  # scramble a 5 mm patch by up to 15 mm along V and 0.3 around U
    broken_v[patch] += rng.uniform(-15.0, 15.0, patch.sum()) / length
    broken_u[patch] = np.mod(broken_u[patch] + rng.uniform(-0.3, 0.3, patch.sum()), 2.0)
    centreline = tube_result.centreline
    before = quality.parameterisation_quality(points, triangles, broken_u, broken_v, centreline)
    new_u, new_v, stats = repair.repair_map(points, triangles, broken_u, broken_v, centreline)
    after = quality.parameterisation_quality(points, triangles, new_u, new_v, centreline)
    assert before["tears"] > 10 and before["folded_triangles"] > 10
    assert after["tears"] == 0 and after["folded_triangles"] <= tube_result.report["quality"]["folded_triangles"]
    # the harmonic fill recovers the map the scramble destroyed (to a few tenths of a millimetre along V)
    assert np.max(np.abs(new_v[patch] - v[patch])) * length < 1.0
    assert np.max(np.abs(quality.circular_difference(new_u[patch], u[patch], 2.0))) < 0.02
    far = np.linalg.norm(points - points[patch].mean(axis=0), axis=1) > 30.0
    assert np.array_equal(new_v[far], broken_v[far]) and np.array_equal(new_u[far], broken_u[far])  # untouched
    assert stats["after"]["torn"] == 0 and stats["changed_vertices"] >= patch.sum()
    assert stats["max_jump_per_mm_after"]["along"] <= 3.0 and stats["max_jump_per_mm_after"]["around"] <= 3.0
    # a later pass (spreading steep slopes) runs only where the pass before it left a steep edge
    passes = [r["pass"] for r in stats["rounds"]]
    for later in set(passes) - {0}:
        assert [r for r in stats["rounds"] if r["pass"] == later - 1][-1]["steep"] > 0


@pytest.mark.real_data
def test_the_map_repair_makes_no_round_that_keeps_nothing_twice(real_colon_result):
    # rounds that keep no vertex leave the map as it was, and no pass starts from a map without a
    # steep edge (its rounds would grow the regions the pass before it tried)
    rounds = real_colon_result.report["repairs"]["map"]["rounds"]
    for later in {r["pass"] for r in rounds} - {0}:
        assert [r for r in rounds if r["pass"] == later - 1][-1]["steep"] > 0
    for before, after in zip(rounds, rounds[1:]):
        if after["pass"] == before["pass"] and after["kept_vertices"] == 0:
            assert all(after[k] == before[k] for k in ("folded", "torn", "steep", "vertices"))
    assert real_colon_result.report["repairs"]["map"]["after"]["vertices"] == 0


def test_a_mesh_graph_built_beforehand_repairs_the_same_and_one_of_another_mesh_is_refused(tube_result):
    points, triangles = points_of(tube_result.surface), polydata_triangles(tube_result.surface)
    u, v = tcoords_of(tube_result.surface)
    broken_v = v.copy()
    patch = np.linalg.norm(points - points[np.argmin(np.abs(v - 0.5))], axis=1) < 4.0
    broken_v[patch] += np.random.default_rng(8).uniform(-10.0, 10.0, patch.sum()) / tube_result.centreline.length
    centreline = tube_result.centreline
    graph = repair.mesh_graph(points, triangles)
    assert np.array_equal(graph.edges, quality.mesh_edges(triangles))
    assert (graph.adjacency != graph.adjacency.T).nnz == 0 and graph.adjacency.nnz == 2 * len(graph.edges)
    ends = points[graph.edges]
    assert np.allclose(graph.edge_length_mm, np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1))
    plain = repair.repair_map(points, triangles, u, broken_v, centreline)
    given = repair.repair_map(points, triangles, u, broken_v, centreline, graph=graph)
    assert np.array_equal(plain[0], given[0]) and np.array_equal(plain[1], given[1])
    assert plain[2]["after"] == given[2]["after"] and plain[2]["changed_vertices"] > 0
    with pytest.raises(ValueError, match="another mesh"):
        repair.repair_map(points[:-1], triangles[:-1], u[:-1], broken_v[:-1], centreline, graph=graph)


def test_defects_measured_again_where_the_map_moved_equal_a_fresh_measure(tube_result):
    # the repair's cache re-measures only the triangles and edges of vertices whose (U, V) changed;
    # every mask and jump must be what a measure of the whole map from scratch gives
    points, triangles = points_of(tube_result.surface), polydata_triangles(tube_result.surface)
    edges = quality.mesh_edges(triangles)
    u, v = tcoords_of(tube_result.surface)
    centreline = tube_result.centreline
    rng = np.random.default_rng(5)
    patch = np.linalg.norm(points - points[np.argmin(np.abs(v - 0.4))], axis=1) < 6.0
    scrambled_u, scrambled_v = u.copy(), v.copy()
    scrambled_u[patch] = np.mod(u[patch] + rng.uniform(-0.5, 0.5, patch.sum()), 2.0)
    scrambled_v[patch] += rng.uniform(-10.0, 10.0, patch.sum()) / centreline.length
    cache = {}
    for map_u, map_v in [(u, v), (scrambled_u, scrambled_v), (u, scrambled_v), (u, v), (scrambled_u, v)]:
        cached = repair.defects(points, triangles, edges, map_u, map_v, centreline, jump_limit=3.0, cache=cache)
        fresh = repair.defects(points, triangles, edges, map_u, map_v, centreline, jump_limit=3.0)
        assert cached["counts"] == fresh["counts"]
        for key in ("vertices", "broken_triangles", "broken_edges", "steep", "along", "around", "radius"):
            assert np.array_equal(cached[key], fresh[key]), key
    assert fresh["counts"]["torn"] > 0 and fresh["counts"]["folded"] > 0  # the scramble broke the map


@pytest.mark.real_data
def test_real_colon_is_made_genus_0_and_continuous(real_colon, real_colon_result):
    from ColonTextureLib import io

    points, landmarks = real_colon["points"], real_colon["landmarks"]
    caecum = points[(landmarks["ICVc"] + landmarks["AO"]) // 2]
    mask, geometry = io.image_to_array(io.read_image(real_colon["mask"]))
    repaired = real_colon_result
    kept = pipeline.texture_mask(
        mask, geometry, rectum=points[0], caecum=caecum, parameters=pipeline.Parameters(keep_handles=True)
    )
    q, q0 = repaired.report["quality"], kept.report["quality"]
    topology = repaired.report["topology"]
    edges = len(quality.mesh_edges(polydata_triangles(repaired.surface)))
    cuts = repaired.report["repairs"]["handles"]["cuts"]
    shift, _ = cKDTree(kept.centreline.points).query(repaired.centreline.points)
    print(
        f"\nreal colon: genus {topology['before_repair']['genus']} -> {topology['genus']} ({len(cuts)} cuts, "
        f"{repaired.report['repairs']['handles']['removed_voxels']} voxels); folded {q['folded_triangles']} "
        f"({100 * q['folded_fraction']:.3f} %, area {100 * q['folded_area_fraction']:.3f} %) against "
        f"{q0['folded_triangles']} ({100 * q0['folded_fraction']:.3f} %) with --keep-handles; tears {q['tears']} "
        f"({100 * q['tears'] / edges:.4f} % of edges) against {q0['tears']}; stretch median/p95 "
        f"{q['stretch_l2']['median']:.3f}/{q['stretch_l2']['p95']:.3f} against "
        f"{q0['stretch_l2']['median']:.3f}/{q0['stretch_l2']['p95']:.3f}; centreline shift mean {shift.mean():.2f} mm; "
        f"map repair {repaired.report['repairs']['map']['after']}, "
        f"largest jump {repaired.report['repairs']['map']['max_jump_per_mm_after']}"
    )
    assert topology["before_repair"]["genus"] == 2.0 and topology["genus"] == 0.0
    assert topology["components"] == 1 and topology["boundary_edges"] == 0 and topology["non_manifold_edges"] == 0
    assert repaired.report["repairs"]["handles"]["detached_voxels"] == 0
    # both handles are pinholes the mask's repair cuts: the lumen is then of genus 0, so the
    # correspondence is not searched for contacts and the mesh begun is the surface
    handles = repaired.report["repairs"]["handles"]
    assert handles["counts"]["pinhole"] == 2 and sum(handles["counts"].values()) == 2
    assert cuts == [] and repaired.report["surface"]["patch"] is None
    assert kept.report["surface"]["patch"] is None
    assert q["tears"] / edges <= 0.0002  # the bound: 0.02 % of the edges
    assert q["folded_area_fraction"] <= 0.001  # 0.1 % of the chart's area
    assert q["folded_fraction"] <= 0.0005  # 0.05 % of the triangles
    assert shift.mean() < 1.0
    assert q["stretch_l2"]["median"] <= q0["stretch_l2"]["median"] + 1e-3
    assert q["stretch_l2"]["p95"] <= q0["stretch_l2"]["p95"] + 1e-3
    # no jump smeared over a few edges either: at most 3 mm of texture per mm of wall, everywhere
    jumps = repaired.report["repairs"]["map"]["max_jump_per_mm_after"]
    assert jumps["along"] <= 3.0 and jumps["around"] <= 3.0


def test_slope_limit_is_the_closest_map_within_the_limit(tube_result):
    # a 12 mm step of V across the tube's wall at mid-length (anisotropic voxels, a real mesh)
    points, triangles = points_of(tube_result.surface), polydata_triangles(tube_result.surface)
    edges = quality.mesh_edges(triangles)
    _, v = tcoords_of(tube_result.surface)
    length = tube_result.centreline.length
    stepped = v + np.where(v > 0.5, 12.0 / length, 0.0)
    limited = repair.limit_slope(points, edges, stepped, slope_limit=2.0, length_mm=length)
    along, _ = repair.edge_jumps(points, edges, np.zeros(len(v)), limited, np.ones(len(v)), length_mm=length)
    assert along.max() <= 2.0 + 1e-9
    before, _ = repair.edge_jumps(points, edges, np.zeros(len(v)), stepped, np.ones(len(v)), length_mm=length)
    assert before.max() > 5.0
    # the max-norm projection moves each side by at most half of what the step exceeds the limit
    # by; beyond the ramp (12 mm of wall either side; V changes up to twice as fast as the wall on
    # the inside of the tube's bends) nothing moves
    assert np.abs(limited - stepped).max() * length <= 6.0 + 1e-6
    body = (v * length > 30.0) & ((1.0 - v) * length > 30.0)  # (the caps' poles are steeper than 2)
    far = body & (np.abs(v - 0.5) * length > 40.0)
    assert np.abs(limited[far] - stepped[far]).max() * length < 1e-9


def test_a_pole_inside_a_triangle_is_moved_onto_a_vertex(tube_result):
    # the end cap's fan: rotate U of the vertices nearest the rectum pole so that U winds round a
    # triangle (a fold no harmonic solve can remove); the repair gives the pole a vertex of its own
    points, triangles = points_of(tube_result.surface), polydata_triangles(tube_result.surface)
    u, v = tcoords_of(tube_result.surface)
    centreline = tube_result.centreline
    pole = int(np.argmin(v))
    broken_u = u.copy()
    broken_u[pole] = np.mod(u[pole] + 1.0, 2.0)  # half a turn: its fan folds
    before = quality.parameterisation_quality(points, triangles, broken_u, v, centreline)
    new_u, new_v, _ = repair.repair_map(points, triangles, broken_u, v, centreline)
    after = quality.parameterisation_quality(points, triangles, new_u, new_v, centreline)
    assert before["folded_triangles"] + before["degenerate_triangles"] > after["folded_triangles"]
    assert after["folded_triangles"] <= tube_result.report["quality"]["folded_triangles"]
    assert after["tears"] == 0


def test_deep_haustra_do_not_tear():
    haustra = phantoms.haustra_phantom(spacing=(0.7, 0.7, 1.0))
    result = _run(haustra)
    q, mapped = result.report["quality"], result.report["repairs"]["map"]
    print(
        f"\nhaustra (folds narrowing the lumen to 30 %): {q['folded_triangles']} folded "
        f"({100 * q['folded_fraction']:.3f} %), {q['tears']} tears; map repair {mapped['before']} -> {mapped['after']}"
    )
    assert result.report["topology"]["genus"] == 0.0 and result.report["repairs"]["handles"]["cuts"] == []
    assert q["tears"] == 0
    assert q["folded_fraction"] <= 0.0005  # 0.05 %
    assert mapped["after"]["steep"] <= mapped["before"]["steep"]


def test_cuts_that_together_would_disconnect_the_ends_are_not_both_made():
    from ColonTextureLib.geometry import ImageGeometry
    from ColonTextureLib.stages import topology

    lumen = np.zeros((5, 9, 14), dtype=np.uint8)  # two parallel routes from x = 1 to x = 12
    lumen[2, 2, 1:13] = lumen[2, 6, 1:13] = 1
    lumen[2, 2:7, 1] = lumen[2, 2:7, 12] = 1
    ends = [np.array([2, 4, 1]), np.array([2, 4, 12])]
    flat = np.sort(np.ravel_multi_index(([2, 2], [2, 6], [6, 6]), lumen.shape))  # one cut on each route
    cut = topology.apply_cuts(lumen, flat, np.array([10.0, 80.0]), ImageGeometry(lumen.shape), ends)
    made = [c for c in cut.cuts if "voxels" in c]
    assert len(made) == 1 and cut.cuts[-1]["refused"] == 1
    assert cut.lumen[tuple(ends[0])] and cut.lumen[tuple(ends[1])] and cut.detached_voxels == 0


def test_region_growth_is_the_rings_of_the_mesh_graph():
    # against the definition: every vertex within k edges of the seeds (the graph's hop distance)
    import vtk
    from scipy import sparse
    from scipy.sparse.csgraph import shortest_path

    source = vtk.vtkSphereSource()
    source.SetThetaResolution(24)
    source.SetPhiResolution(16)
    source.Update()
    triangles = polydata_triangles(source.GetOutput())
    n = source.GetOutput().GetNumberOfPoints()
    edges = quality.mesh_edges(triangles)
    adjacency = sparse.coo_matrix(
        (np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])), shape=(n, n)
    ).tocsr()
    seeds = np.zeros(n, dtype=bool)
    seeds[[3, 40, 41]] = True
    hops = shortest_path(adjacency, unweighted=True, indices=np.flatnonzero(seeds)).min(axis=0)
    for rings in (0, 1, 2, 5):
        grown = repair._grow(seeds, adjacency, rings)
        assert np.array_equal(grown, hops <= rings)
    assert not repair._grow(np.zeros(n, dtype=bool), adjacency, 3).any()


# --- handles of every kind: strands, fold holes, pinholes and contacts on one colon -----------------------


@pytest.fixture(scope="module")
def handles():
    from ColonTextureLib.synthetic.handles import handles_phantom

    phantom = handles_phantom()  # 4 handles of each kind, 0.8 x 0.8 x 0.7 mm
    return phantom, _run(phantom)


def _v_error_near(result, phantom, position, reach_mm=10.0) -> np.ndarray:
    """|V L - s| / L of the vertices within ``reach_mm`` of a place, s the truth's arc length at the
    vertex's closest truth point; where a point of another stretch (farther than four radii along
    the truth) is within a wall's thickness of as near (the stub a cut leaves in a wall), the nearer
    of the two truths. Vertices whose closest truth point lies on a bend are left out (there the
    Laplace V departs from the closest point's, as on the touching limbs)."""
    tolerance_mm = phantom.truth["layer_wall_mm"]
    truth = np.asarray(phantom.truth["centreline_lps"])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
    truth, arc = truth[::8], arc[::8]  # (every 0.4 mm: enough for a truth to 0.2 mm)
    points = points_of(result.surface)
    _, v = tcoords_of(result.surface)
    near = points[np.linalg.norm(points - np.asarray(position), axis=1) < reach_mm]
    mapped = v[np.linalg.norm(points - np.asarray(position), axis=1) < reach_mm]
    mapped = mapped * result.report["centreline_length_mm"] - result.report["centreline_extension"]["rectum_mm"]
    distance = np.linalg.norm(near[:, None, :] - truth[None, :, :], axis=2)
    first = np.argmin(distance, axis=1)
    other = np.abs(arc[None, :] - arc[first][:, None]) > 4.0 * phantom.truth["radius_mm_nominal"]
    second = np.argmin(np.where(other, distance, np.inf), axis=1)
    error = np.abs(mapped - arc[first])
    rows = np.arange(len(near))
    close = distance[rows, second] <= distance[rows, first] + tolerance_mm
    error[close] = np.minimum(error[close], np.abs(mapped - arc[second])[close])
    on_bend = np.zeros(len(near), dtype=bool)
    reach = phantom.truth["radius_mm_nominal"]  # (a hairpin's inner corner: its closest point is ill-defined)
    for start, end in phantom.truth["bends_s_mm"]:
        on_bend |= (arc[first] >= start - reach) & (arc[first] <= end + reach)
    return error[~on_bend] / phantom.truth["length_mm"]


def test_every_kind_of_handle_is_repaired_to_genus_0(handles):
    phantom, result = handles
    report = result.report
    topology, q = report["topology"], report["quality"]
    repaired = report["repairs"]["handles"]
    truth = phantom.truth["handles"]
    worst = {h["kind"]: 0.0 for h in truth}
    for handle in truth:
        worst[handle["kind"]] = max(
            worst[handle["kind"]], float(_v_error_near(result, phantom, handle["position_lps"]).max())
        )
    print(
        f"\nhandles phantom: genus {topology['before_repair']['genus']} -> {topology['genus']}, repairs "
        f"{repaired['counts']} ({repaired['removed_voxels']} voxels cut, {repaired['added_voxels']} filled); "
        f"{q['folded_triangles']} folded, {q['tears']} tears; worst V error near each kind {worst}"
    )
    assert topology["before_repair"]["genus"] == len(truth)  # one handle each
    assert topology["genus"] == 0.0 and topology["components"] == 1
    assert topology["boundary_edges"] == 0 and topology["non_manifold_edges"] == 0
    assert q["folded_triangles"] == 0 and q["tears"] == 0
    # each kind as the truth has it: fills for the strands, cuts for the rest
    per_kind = {kind: sum(h["kind"] == kind for h in truth) for kind in ("strand", "fold_hole", "pinhole", "contact")}
    counts = repaired["counts"]
    assert counts["strand"] == per_kind["strand"]
    assert counts["pinhole"] == per_kind["fold_hole"] + per_kind["pinhole"]
    assert counts["contact"] + counts["shortcut"] == per_kind["contact"]
    assert all(r["repair"] == ("fill" if r["kind"] == "strand" else "cut") for r in repaired["repairs"])
    # every repair near a handle of its kind, at its place along the colon
    for r in repaired["repairs"]:
        assert min(np.linalg.norm(np.asarray(h["position_lps"]) - r["position_lps"]) for h in truth) < 15.0
    assert max(worst.values()) < 0.01  # of the colon's length, as the touching limbs
    assert report["warnings"] == []


def test_a_strand_is_filled_and_a_fold_hole_cut_with_few_voxels():
    from ColonTextureLib.geometry import ImageGeometry
    from ColonTextureLib.stages import topology

    lumen = np.zeros((40, 24, 24), dtype=np.uint8)  # a square tube along z
    lumen[2:38, 4:20, 4:20] = 1
    lumen[10, 11, 4:20] = 0  # a strand one voxel thick across it
    lumen[24:26, 4:20, 4:20] = 0  # a fold closing the tube ...
    lumen[24:26, 8:16, 8:16] = 1  # ... but for its opening ...
    lumen[24:26, 17, 17] = 1  # ... and a pinhole through it
    genus = 1 - topology.euler_characteristic(lumen)
    found = topology.repair_local_handles(lumen, ImageGeometry(lumen.shape, (0.8, 0.8, 0.7)))
    kinds = sorted((r["repair"], r["voxels"]) for r in found.repairs)
    assert genus == 2 and topology.euler_characteristic(found.lumen) == 1
    assert kinds == [("cut", 2), ("fill", 16)]  # the strand's voxels, the pinhole's
    assert np.count_nonzero(found.lumen != lumen) == 18
    assert found.handles_left == 0  # (no handle for the contact search to find)


def test_the_torus_keeps_its_loop_but_loses_a_strand(torus_phantom):
    from ColonTextureLib.stages import topology

    lumen = torus_phantom.mask.copy()
    z = lumen.shape[0] // 2
    lumen[z - 1 : z + 1, lumen.shape[1] // 2, : lumen.shape[2] // 4] = 0  # a strand across one side of the ring
    found = topology.repair_local_handles(lumen, torus_phantom.geometry)
    assert 1 - topology.euler_characteristic(lumen) == 2
    assert 1 - topology.euler_characteristic(found.lumen) == 1  # the loop stays
    assert [r["repair"] for r in found.repairs] == ["fill"]
    assert found.handles_left == 1  # the loop, above the default target of genus 0


def test_the_mask_repairs_replay_on_the_input_mask(handles):
    from ColonTextureLib.runfolder import replay_repairs
    from ColonTextureLib.stages import topology

    phantom, result = handles
    listed = result.report["repairs"]["handles"]["repairs"]
    assert all("input_voxels" in r for r in listed)  # (on the mask and on the correspondence alike)
    assert {r["kind"] for r in listed} >= {"strand", "pinhole", "contact"}
    for r in listed:  # a fill's voxels were background, a cut's lumen, as many as it says
        assert len(r["input_voxels"]) == r["voxels"]
        assert set(phantom.mask.reshape(-1)[r["input_voxels"]]) == {0 if r["repair"] == "fill" else 1}
    replayed = replay_repairs(phantom.mask.copy(), result.report)
    assert 1 - topology.euler_characteristic(replayed) == 0  # every handle replayed: genus 0 again


def test_a_contact_cut_that_would_open_a_tunnel_is_left():
    from ColonTextureLib.geometry import ImageGeometry
    from ColonTextureLib.stages import topology

    lumen = np.zeros((12, 12, 30), dtype=np.uint8)
    lumen[2:10, 2:10, 1:29] = 1  # a straight block from x = 1 to 28
    column = np.ravel_multi_index((np.arange(2, 10), np.full(8, 5), np.full(8, 14)), lumen.shape)  # z through it
    ends = [np.array([5, 5, 1]), np.array([5, 5, 28])]
    cut = topology.apply_cuts(lumen, np.sort(column), np.full(8, np.nan), ImageGeometry(lumen.shape), ends)
    assert np.array_equal(cut.lumen, lumen)  # (a column through a solid: a tunnel, genus 1)
    assert cut.cuts == [
        {"kind": "contact", "left": 1, "reason": "it would open a tunnel (add a handle), not remove one"}
    ]


@pytest.mark.parametrize("radius", [1, 2])
def test_thin_parts_by_chunks_are_the_whole_grid_opening_and_closing(monkeypatch, radius):
    # chunks far smaller than the grid: lumen at the grid's border, chunks all inside, all outside
    from scipy.ndimage import gaussian_filter, maximum_filter, minimum_filter

    from ColonTextureLib.stages import topology

    monkeypatch.setattr(topology, "THIN_CHUNK", 8)
    rng = np.random.default_rng(radius)
    size = 2 * radius + 1
    for shape in [(23, 40, 31), (9, 17, 50)]:
        lumen = gaussian_filter(rng.random(shape), 1.5) > 0.5
        lumen[:, :12, :12] = True
        lumen[:, -10:, -10:] = False
        inside = lumen.view(np.uint8)
        opened = maximum_filter(minimum_filter(inside, size, mode="constant", cval=0), size, mode="constant", cval=0)
        closed = minimum_filter(maximum_filter(inside, size, mode="constant", cval=0), size, mode="constant", cval=1)
        cut, fill = topology.thin_parts(lumen.astype(np.uint8) * 3, radius)
        assert np.array_equal(cut, inside > opened) and np.array_equal(fill, closed > inside)
        assert cut.any() and fill.any()


def test_euler_gains_are_each_candidates_own_change():
    # every thin part of random masks, cut or filled alone: the change of the whole mask's count
    from scipy.ndimage import gaussian_filter

    from ColonTextureLib.arrays import label_components
    from ColonTextureLib.stages import topology

    rng = np.random.default_rng(7)
    tried = 0
    for shape in [(14, 21, 17), (25, 12, 30), (8, 29, 9)]:
        lumen = gaussian_filter(rng.random(shape), 1.2) > 0.5
        for radius in (1, 2):
            for kind, candidates in zip(("cut", "fill"), topology.thin_parts(lumen, radius)):
                labels, count = label_components(candidates, fully_connected=True)
                gains = topology.euler_gains(lumen, labels, np.flatnonzero(candidates), count, kind)
                for k in range(1, count + 1):
                    changed = lumen.copy()
                    changed[labels == k] = kind == "fill"
                    want = topology.euler_characteristic(changed) - topology.euler_characteristic(lumen)
                    assert gains[k] == want, (shape, radius, kind, k)
                    tried += 1
    assert tried > 100


def test_one_labelling_tells_whether_a_change_keeps_the_parts():
    # face-connected and not: cuts that split or keep a part, fills that join parts or keep them
    from scipy.ndimage import gaussian_filter, label

    from ColonTextureLib.arrays import label_components
    from ColonTextureLib.stages import topology

    rng = np.random.default_rng(3)
    two_plates = np.zeros((9, 9, 9), bool)
    two_plates[1:4, 1:8, 1:8] = two_plates[5:8, 1:8, 1:8] = True  # (a one-voxel wall between)
    masks = [gaussian_filter(rng.random(shape), 1.0) > 0.5 for shape in [(16, 18, 20), (10, 30, 12), (22, 9, 24)]]
    outcomes = set()
    for lumen in [*masks, two_plates]:
        for kind, candidates in zip(("cut", "fill"), topology.thin_parts(lumen, 1)):
            labels, count = label_components(candidates, fully_connected=True)
            for k in range(1, count + 1):
                mine = labels == k
                new = lumen.copy()
                new[mine] = kind == "fill"
                where = np.argwhere(mine)
                tight = tuple(slice(max(a - 1, 0), b + 2) for a, b in zip(where.min(axis=0), where.max(axis=0)))
                want = label(new)[1] != label(lumen)[1]
                assert topology._parts_changed(lumen, new, mine, tight, kind) == want, (lumen.shape, kind, k)
                outcomes.add((kind, want, label(mine[tight])[1] == 1))
    assert {("cut", True, True), ("cut", False, True), ("fill", True, True), ("fill", False, True)} <= outcomes
