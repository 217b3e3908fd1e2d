"""The conformal set (U', W): square texels on the wall, the U' wrap its only cut, and the exports
that put it on the tiled texture. Against known truth: a straight tube's conformal length, and a
curved tube of varying radius under anisotropic voxels."""

from __future__ import annotations

import numpy as np
import pytest
from test_export import accessor, khronos_validate, read_glb
from vtk.util import numpy_support

from ColonTextureLib import fielddata, pipeline
from ColonTextureLib.outputs.export import write_glb, write_obj
from ColonTextureLib.stages import conformal as conformal_stage
from ColonTextureLib.synthetic import phantoms


@pytest.fixture(scope="module")
def curved():
    tube = phantoms.tube_phantom(spacing=(0.9, 1.1, 1.6))
    truth = tube.truth
    return pipeline.texture_mask(tube.mask, tube.geometry, rectum=truth["rectum_lps"], caecum=truth["caecum_lps"])


def _arrays(surface):
    data = surface.GetPointData()
    points = numpy_support.vtk_to_numpy(surface.GetPoints().GetData()).astype(float)
    triangles = numpy_support.vtk_to_numpy(surface.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    mapped = numpy_support.vtk_to_numpy(data.GetArray(conformal_stage.CONFORMAL_ARRAY)).astype(float)
    return points, triangles, mapped


def test_the_wall_is_mapped_with_square_texels_and_no_fold(curved):
    section = curved.report.conformal
    assert section["wall"]["conformality"]["median"] <= 1.15 and section["wall"]["conformality"]["p95"] <= 1.6
    assert section["folded_triangles"] == 0
    assert section["wall"]["texel_area"]["p5"] < 1.0 < section["wall"]["texel_area"]["p95"]  # (grows with the girth)
    _, _, mapped = _arrays(curved.surface)
    u, w = mapped[:, 0], mapped[:, 1]
    assert u.min() >= 0.0 and u.max() < 2.0 and w.min() == pytest.approx(0.0, abs=1e-6)
    repeats = fielddata.field_value(curved.surface, fielddata.CONFORMAL_REPEATS)
    assert repeats == pytest.approx(w.max(), rel=1e-5) == pytest.approx(section["repeats"], rel=1e-3)
    v = numpy_support.vtk_to_numpy(curved.surface.GetPointData().GetTCoords())[:, 1]
    assert np.corrcoef(w, v)[0, 1] > 0.99  # W runs from the rectum to the caecum, as V


def test_the_u_wrap_is_the_only_cut(curved):
    """Away from the poles (where U' turns round a point), U' changes a little across every edge, or by
    exactly one period less that little (the wrap), and W a little."""
    _, triangles, mapped = _arrays(curved.surface)
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    w = mapped[edges, 1]
    away = (w.min(axis=1) > 1.0) & (w.max(axis=1) < mapped[:, 1].max() - 1.0)  # (a unit of W from each pole)
    du = mapped[edges[:, 1], 0] - mapped[edges[:, 0], 0]
    wrapped = np.mod(du + 1.0, 2.0) - 1.0
    assert np.all(np.abs(wrapped[away]) < 0.25) and np.all(np.abs(np.diff(w, axis=1)[away]) < 0.25)
    jumps = np.abs(du - wrapped) > 1e-9
    assert np.allclose(np.abs(du - wrapped)[jumps], 2.0) and np.any(jumps & away)


def test_a_straight_tube_has_its_conformal_length():
    """A cylinder of radius r and length L maps onto L / (pi r) units of W (U' spans 2 round 2 pi r)."""
    radius, length = 12.0, 160.0
    points, triangles, u, v = _cylinder(radius, length)
    mapped = conformal_stage.conformal_map(points, triangles, u, v)
    middle = (v > 0.3) & (v < 0.7)
    slope = np.polyfit(points[middle, 2], mapped.w[middle], 1)[0]
    assert slope == pytest.approx(1.0 / (np.pi * radius), rel=0.02)
    quality = conformal_stage.conformal_quality(points, triangles, mapped)
    assert quality["wall"]["conformality"]["p95"] < 1.05 and quality["folded_triangles"] == 0


def _cylinder(radius: float, length: float, around: int = 96, along: int = 240):
    """A closed cylinder (two flat caps fanned from a centre vertex), outward winding, with its (U, V)."""
    angle = np.arange(around) * 2.0 * np.pi / around
    z = np.linspace(0.0, length, along)
    ring = np.stack([np.cos(angle), np.sin(angle)], axis=1) * radius
    side = np.concatenate([np.column_stack([ring, np.full(around, zk)]) for zk in z])
    points = np.concatenate([side, [[0.0, 0.0, 0.0], [0.0, 0.0, length]]])
    bottom, top = len(side), len(side) + 1
    faces = []
    for k in range(along - 1):
        for j in range(around):
            a, b = k * around + j, k * around + (j + 1) % around
            faces += [[a, b, b + around], [a, b + around, a + around]]
    for j in range(around):
        last = (along - 1) * around
        faces += [[bottom, (j + 1) % around, j], [top, last + j, last + (j + 1) % around]]
    u = np.concatenate([np.tile(angle / np.pi, along), [0.0, 0.0]])
    v = np.concatenate([np.repeat(z / length, around), [0.0, 1.0]])
    v[:around] = 0.001  # (the poles, the caps' centres, are the least and the greatest V)
    v[-around - 2 : -2] = 0.999
    return points, np.asarray(faces), u, v


def test_the_exports_put_the_conformal_set_on_the_tiled_texture(curved, tmp_path):
    glb = write_glb(curved.surface, tmp_path / "c.glb", uv="conformal")
    document, blob = read_glb(glb)
    attributes = document["meshes"][0]["primitives"][0]["attributes"]
    tiled = accessor(document, blob, attributes["TEXCOORD_0"])
    indices = accessor(document, blob, document["meshes"][0]["primitives"][0]["indices"]).reshape(-1, 3)
    corners = tiled[indices]
    off_poles = (corners[:, :, 1].min(axis=1) > 1e-6) & (corners[:, :, 1].max(axis=1) < tiled[:, 1].max() - 1e-6)
    assert np.ptp(corners[off_poles, :, 0], axis=1).max() < 0.5  # U' runs on within every triangle: no cut left
    _, _, mapped = _arrays(curved.surface)
    assert np.isclose(np.sort(np.unique(np.round(tiled[:, 1], 3))).max(), mapped[:, 1].max(), atol=2e-3)
    assert document["materials"][0]["extras"]["colontexture"]["base_color"]["uv_set"] == "conformal"
    report = khronos_validate(glb)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0
    obj = write_obj(curved.surface, tmp_path / "c.obj", uv="conformal")[0]
    uvs = np.array([line.split()[1:] for line in obj.read_text().splitlines() if line.startswith("vt ")], float)
    corners = uvs.reshape(-1, 3, 2)
    off_poles = (corners[:, :, 1].min(axis=1) > 1e-6) & (corners[:, :, 1].max(axis=1) < uvs[:, 1].max() - 1e-6)
    assert np.ptp(corners[off_poles, :, 0], axis=1).max() < 0.5
    assert uvs[:, 1].max() == pytest.approx(mapped[:, 1].max(), abs=1e-4)


def test_a_closed_loop_goes_without_and_says_so():
    loop = phantoms.torus_phantom(spacing=(1.4, 1.4, 1.6))
    result = pipeline.texture_mask(loop.mask, loop.geometry, closed=True)
    assert "closed loop" in result.report.conformal["omitted"]
    assert result.surface.GetPointData().GetArray(conformal_stage.CONFORMAL_ARRAY) is None
    with pytest.raises(ValueError, match="use --uv paper"):
        write_glb(result.surface, "unused.glb", uv="conformal")


def test_w_from_the_conjugates_factor_is_the_direct_solve(curved):
    """W is solved with the conjugate's factorised system and a low-rank update for the rows round the
    poles: the same W as a direct solve of its own system, to rounding."""
    from scipy.sparse.linalg import spsolve

    points, triangles, _ = _arrays(curved.surface)
    triangles = triangles.astype(np.int64)
    v = numpy_support.vtk_to_numpy(curved.surface.GetPointData().GetTCoords())[:, 1]
    poles = conformal_stage.poles_of(v)
    harmonic = conformal_stage.harmonic_coordinate(points, triangles, poles)
    areas, gradients, _ = conformal_stage._triangle_gradients(points, triangles)
    stiffness = conformal_stage._stiffness(triangles, areas, gradients, len(points)).tocsr()
    free = np.setdiff1d(np.arange(len(points)), poles)
    system, rhs = stiffness[free][:, free], -stiffness[free][:, [poles[1]]].toarray().ravel()
    near, near_matrix = conformal_stage._conjugate_system(triangles, areas, gradients, poles, stiffness)
    direct = spsolve(system.tocsc(), rhs)
    low_rank = conformal_stage._solve_near(system, rhs, free, near, near_matrix)
    assert low_rank is not None and np.max(np.abs(low_rank - direct)) <= 1e-9 * np.max(np.abs(direct))
    h = np.zeros(len(points))
    h[poles[1]], h[free] = 1.0, direct
    flux = -float((stiffness @ h)[poles[0]])
    assert harmonic.period_flux == pytest.approx(flux, rel=1e-9)
    assert np.max(np.abs(harmonic.w - 2.0 / flux * h)) <= 1e-9 * np.max(harmonic.w)
