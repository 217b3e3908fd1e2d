"""Normal-map baking (paper 2.2), measured: speed on the shared real colon, and the choice of source surface.

1. ``colontexture bake DIR`` on the shared real colon at 0.25 mm texels, in a fresh process (time and
   peak memory of the bake alone, reading the mask again included; targets 30 s and 2 GB).
2. The source surface: on the bumpy tube (0.5 mm, bumps and dimples 1-3 mm high, 1.5-3 mm wide),
   the median angle to the analytic normal at points inside the triangles, on the bumps and away
   from them, for the mesh's own normal and for maps baked from the unsmoothed surface (sigma 0:
   the trilinear iso-surface of the mask, what marching cubes triangulates), Gaussian-smoothed
   ones and the constrained smooth surface (the default), with and without the detail gate; and
   the marching-cubes mesh itself, unsmoothed and windowed-sinc smoothed, as an alternative source
   (its vertex normals against the truth).
3. The endoscopic render of the bumpy torus (decimation 0.95) against the full-resolution surface
   the bake reads (``normal_map.source_surface``: the fine source's level set with the bake's
   normals) and against the analytic surface: mean absolute luminance difference without the map,
   with the baked map, and with an ideal map (the analytic normals written into the atlas), which
   bounds what any bake could give against the analytic wall.

    .venv/bin/python benchmarks/bake.py
"""

from __future__ import annotations

import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "Testing", "Python"))
import numpy as np
from common import SHARED, publish, run_child, table

CHILD_RUN = """
import json, numpy as np
from ColonTextureLib.request import CaseRequest
from ColonTextureLib.runner import run_to_folder
folder = {folder!r}
path = json.load(open(folder + '/path.json'))
points, landmarks = np.asarray(path['points']), path['landmarks']
caecum = points[(landmarks['ICVc'] + landmarks['AO']) // 2]
run_to_folder(CaseRequest(folder + '/mask.nrrd', mode='mask', rectum=points[0], caecum=caecum), {out!r})
RESULT = {{}}
"""

CHILD_BAKE = """
import time, json
from ColonTextureLib.outputs.normal_map import BakeOptions
from ColonTextureLib.runner import bake_run_folder
start = time.perf_counter()
bake_run_folder({out!r}, BakeOptions(texel_mm=0.25, max_size=8192))
seconds = time.perf_counter() - start
record = json.load(open({out!r} + '/report.json'))['normal_map']
RESULT = {{'seconds': seconds, **{{k: record[k] for k in ('width', 'height', 'covered_texels', 'hit_fraction')}}}}
"""


def real_colon_speed() -> None:
    folder = SHARED / "data" / "gca-edin-00090"
    if not (folder / "mask.nrrd").is_file():
        print("skipping the real colon: ../shared is absent")
        return
    with tempfile.TemporaryDirectory() as scratch:
        out = os.path.join(scratch, "run")
        run_child(CHILD_RUN.format(folder=str(folder), out=out))
        row = run_child(CHILD_BAKE.format(out=out))
    row["texels"] = row["width"] * row["height"]
    row["peak_gb"] = row["peak_rss_mb"] / 1024
    row["hit_percent"] = 100 * row["hit_fraction"]
    print("\n`colontexture bake` on the shared real colon, 0.25 mm texels (a fresh process)\n")
    columns = [("width", "width"), ("height", "height"), ("texels", "texels"), ("covered_texels", "covered"),
               ("hit_percent", "hit %"), ("seconds", "bake s"), ("peak_gb", "peak GB")]  # fmt: skip
    publish("bake", table([row], columns))


def source_surfaces() -> None:
    from test_normal_map import relief_errors, texture_tube
    from vtk.util import numpy_support

    from ColonTextureLib.outputs import normal_map as nm
    from ColonTextureLib.stages import surface as surface_stage
    from ColonTextureLib.synthetic import relief

    phantom = relief.bumpy_tube_phantom(spacing=(0.5, 0.5, 0.5))
    rows = []
    for decimation in (0.95, 0.75):
        result = texture_tube(phantom, decimation)
        triangles = result.surface.GetNumberOfPolys()
        first = True
        sources = ((0.0, None), (0.25, None), (0.375, None), (0.5, None), (None, None),
                   (0.375, nm.DETAIL_GATE_DEG), (None, nm.DETAIL_GATE_DEG))  # fmt: skip
        for sigma, gate in sources:
            baked = nm.bake_normal_map(
                result.surface, result.lumen, result.lumen_geometry, source_smoothing_mm=sigma, detail_gate_deg=gate
            )
            errors = relief_errors(phantom, result, baked)
            if first:
                rows.append({"decimation": decimation, "triangles": triangles, "source": "(the mesh's own normal)",
                             "on": errors["on"][0], "away": errors["away"][0]})  # fmt: skip
                first = False
            label = "map, constrained" if sigma is None else f"map, sigma {sigma} mm"
            label += " (unsmoothed)" if sigma == 0 else ""
            label += f", gated {gate[0]}-{gate[1]} deg on the broad surface" if gate else ""
            label += " (default)" if gate and sigma is None else ""
            rows.append({"decimation": decimation, "triangles": triangles, "source": label,
                         "on": errors["on"][1], "away": errors["away"][1]})  # fmt: skip
    # the marching-cubes mesh as a source: its own vertex normals against the truth
    mesh = surface_stage.marching_cubes(phantom.mask)
    surface_stage._transform_points(mesh, phantom.geometry, (-1.0, -1.0, -1.0))
    for iterations, band in ((0, None), (10, 0.1), (20, 0.1), (20, 0.05), (40, 0.1)):
        smoothed = surface_stage._windowed_sinc(mesh, iterations, band) if iterations else mesh
        smoothed = surface_stage._largest_with_inward_normals(smoothed)
        points = numpy_support.vtk_to_numpy(smoothed.GetPoints().GetData()).astype(float)
        normals = numpy_support.vtk_to_numpy(smoothed.GetPointData().GetNormals()).astype(float)
        truth = relief.relief_normals(points, phantom.truth)
        _, theta, s = relief._tube_coordinates(points, phantom.truth)
        nearest = np.full(len(points), np.inf)
        for bump in relief._bumps_of(phantom.truth):
            d = np.hypot(phantom.truth["wall_radius_mm"] * relief.wrap(theta - bump.theta, 2 * np.pi), s - bump.s_mm)
            nearest = np.minimum(nearest, d / bump.sigma_mm)
        error = np.degrees(np.arccos(np.clip(np.sum(normals * truth, axis=1), -1, 1)))
        away = (nearest > 3.5) & (s > 5) & (s < phantom.truth["length_mm"] - 5)
        label = f"marching cubes + windowed sinc {iterations} x {band}" if iterations else "marching cubes, unsmoothed"
        rows.append({"decimation": "-", "triangles": smoothed.GetNumberOfPolys(), "source": label + " (vertex normals)",
                     "on": float(np.median(error[nearest < 1.5])), "away": float(np.median(error[away]))})  # fmt: skip
    print("\nSource surface on the bumpy tube (0.5 mm): median angle to the analytic normal [deg]\n")
    columns = [("decimation", "decimation"), ("triangles", "triangles"), ("source", "normal from"),
               ("on", "on the bumps"), ("away", "away from them")]  # fmt: skip
    print(table(rows, columns))


def torus_luminance() -> None:
    from test_normal_map import analytic_actor, endoscopic_luminance, plain_actor

    from ColonTextureLib import pipeline
    from ColonTextureLib.outputs import normal_map as nm
    from ColonTextureLib.outputs import render
    from ColonTextureLib.synthetic import relief

    phantom = relief.bumpy_torus_phantom(spacing=(0.5, 0.5, 0.5))
    result = pipeline.texture_mask(
        phantom.mask, phantom.geometry, closed=True, parameters=pipeline.Parameters(decimation=0.95)
    )
    baked = nm.bake_normal_map(result.surface, result.lumen, result.lumen_geometry)
    from ColonTextureLib.stages import normal_map as baking

    arrays = baking._mesh_arrays(result.surface)
    texel, triangle, barycentric = nm.rasterise_atlas(
        arrays["triangles"], arrays["uv"], baked.width, baked.height, closed=True
    )
    points, t, b, n = nm.mesh_frames(arrays, triangle, barycentric)
    truth = relief.relief_normals(points, phantom.truth)
    ideal = baked.normals.reshape(-1, 3).copy()
    ideal[texel] = np.stack([np.sum(truth * t, 1), np.sum(truth * b, 1), np.sum(truth * n, 1)], axis=1)
    ideal = ideal.reshape(baked.normals.shape)
    references = {"full": plain_actor(nm.source_surface(result.lumen, result.lumen_geometry)),
                  "analytic": analytic_actor(phantom)}  # fmt: skip
    white = np.full((64, 64, 3), 255, np.uint8)
    totals: dict[tuple, list] = {}
    for v in (0.2, 0.55, 0.8):
        images = {"no map": None, "baked map": baked.normals, "ideal map": ideal}
        for name, normals in images.items():
            images[name] = endoscopic_luminance(render.make_actor(result.surface, texture=white, normal_map=normals),
                                                result, v)  # fmt: skip
        for reference_name, actor in references.items():
            reference = endoscopic_luminance(actor, result, v)
            for name, image in images.items():
                totals.setdefault((reference_name, name), []).append(np.abs(image - reference).mean())
            totals.setdefault((reference_name, "(the full-resolution surface itself)"), []).append(
                np.abs(endoscopic_luminance(references["full"], result, v) - reference).mean()
            )
    rows = []
    for name in ("no map", "baked map", "ideal map", "(the full-resolution surface itself)"):
        row = {"render": name}
        for reference_name in references:
            value, plain = np.mean(totals[reference_name, name]), np.mean(totals[reference_name, "no map"])
            row[reference_name], row[reference_name + "_less"] = float(value), 100 * (1 - value / plain)
        rows.append(row)
    print(f"\nBumpy torus ({result.surface.GetNumberOfPolys()} triangles), endoscopic views at V 0.2, 0.55, 0.8: "
          "mean |luminance difference| (0-255) from the full-resolution surface the bake reads and from the "
          "analytic surface\n")  # fmt: skip
    print(table(rows, [("render", "decimated mesh with"), ("full", "vs full resolution"), ("full_less", "% less"),
                       ("analytic", "vs analytic"), ("analytic_less", "% less")]))  # fmt: skip


if __name__ == "__main__":
    real_colon_speed()
    source_surfaces()
    torus_luminance()
