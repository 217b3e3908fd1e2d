"""Virtual dissection and the inverse map on the full synthetic CT colonography scan (512 x 512 x 450).

Times ``colontexture unfold`` at 0.5 mm per pixel end to end (reading the run and the CT, sampling,
writing PNG and NRRD), the library's unfolding with the CT in memory and the relief, and 10^6
``lps_to_uv`` queries: points on the wall, within 0.5 mm and within 2 mm of it (along the normal),
and (10^4 of them) in the lumen round the centreline. The scan and its run are made once and cached
in a temporary folder; the README's images ``docs/unfold_ct.png`` and ``docs/unfold_relief.png`` (1 mm per pixel, with
markers at the colon frame's landmarks) are written on the way.

    .venv/bin/python benchmarks/unfold.py
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
from common import REPO, publish, run_child, table

CACHE = Path(tempfile.gettempdir()) / "colontexture-benchmark-unfold"
CT = CACHE / "ct.nrrd"
RUN = CACHE / "run"
QUERIES = 1_000_000
LUMEN_QUERIES = 10_000

PREPARE = f"""
import json, SimpleITK as sitk
from ColonTextureLib.synthetic import ct_phantom
from ColonTextureLib.request import CaseRequest
from ColonTextureLib.runner import run_to_folder
p = ct_phantom.abdomen_phantom()
sitk.WriteImage(p.geometry.to_sitk(p.mask), '{CT}', True)
json.dump({{'centreline_lps': p.truth['centreline_lps']}}, open('{CACHE}/truth.json', 'w'))
run_to_folder(CaseRequest('{CT}', mode='ct', rectum=p.truth['rectum_lps'], caecum=p.truth['caecum_lps']), '{RUN}')
RESULT = {{}}
"""

COMMAND = f"""
import time
from ColonTextureLib import cli
start = time.perf_counter()
code = cli.main(['unfold', '{RUN}', '--ct', '{CT}', '--pixel-mm', '0.5', '--png', '{CACHE}/unfold.png',
                 '--nrrd', '{CACHE}/unfold.nrrd'])
RESULT = {{'exit': code, 'seconds': time.perf_counter() - start}}
"""


def landmarks():
    """Markers at the colon frame's named places (given in LPS: the frame's control points)."""
    from ColonTextureLib.markers import Marker
    from ColonTextureLib.synthetic.phantoms import COLON_FRAME, COLON_SEGMENTS

    seen, markers = set(), []
    for point, name in zip(COLON_FRAME, COLON_SEGMENTS):
        if name not in seen and name not in ("rectum", "caecum"):
            seen.add(name)
            markers.append(Marker(name, lps=tuple(float(c) for c in point[:3])))
    return markers


def library_rows() -> list[dict]:
    import numpy as np

    from ColonTextureLib import io, unfold
    from ColonTextureLib.markers import place_markers
    from ColonTextureLib.outputs import dissection

    colon, line = io.read_polydata(RUN / "colon.vtp"), io.read_polydata(RUN / "centreline.vtp")
    rows = []
    start = time.perf_counter()
    chart = unfold.wall_chart(colon)
    seconds = time.perf_counter() - start
    rows.append({"what": "wall_chart (index the mesh)", "n": len(chart.triangles), "seconds": seconds})
    ct = io.image_to_array(io.read_image(CT))
    for name, options in (("unfold, CT in memory (max over 3 mm), 0.5 mm", {"ct": ct}), ("unfold, relief, 0.5 mm", {})):
        start = time.perf_counter()
        image = unfold.unfold(chart, centreline=line, pixel_mm=0.5, **options)
        rows.append({"what": name, "n": image.values.size, "seconds": time.perf_counter() - start})
    markers = place_markers(chart, landmarks())
    for name, options in (("ct", {"ct": ct}), ("relief", {})):
        image = unfold.unfold(chart, centreline=line, pixel_mm=1.0, **options)
        title = f"synthetic CT colonography, {'CT max over 3 mm' if name == 'ct' else 'relief'}, 1 mm / pixel"
        dissection.write_png(image, REPO / "docs" / f"unfold_{name}.png", markers=markers, title=title)
    rng = np.random.default_rng(0)
    triangle = rng.integers(0, len(chart.triangles), QUERIES)
    weights = rng.dirichlet([1.0, 1.0, 1.0], QUERIES)
    on_wall = np.einsum("nk,nkd->nd", weights, chart.points[chart.triangles[triangle]])
    normal = chart.normals_at(triangle, weights)
    truth = np.asarray(json.loads((CACHE / "truth.json").read_text())["centreline_lps"])
    inside = truth[rng.integers(0, len(truth), QUERIES)] + rng.normal(0.0, 5.0, (QUERIES, 3))
    lumen = LUMEN_QUERIES  # (the exact search tests more candidates the farther a point is from the wall)
    for name, points in (
        ("on the wall", on_wall),
        ("within 0.5 mm of the wall", on_wall + normal * rng.uniform(-0.5, 0.5, (QUERIES, 1))),
        ("within 2 mm of the wall", on_wall + normal * rng.uniform(-2.0, 2.0, (QUERIES, 1))),
        ("in the lumen (5 mm round the centreline)", inside[:lumen]),
    ):
        start = time.perf_counter()
        unfold.lps_to_uv(chart, points)
        seconds = time.perf_counter() - start
        rows.append({"what": f"lps_to_uv, {name}", "n": len(points), "seconds": seconds,
                     "per_million": seconds * 1e6 / len(points)})  # fmt: skip
    uv = np.column_stack([rng.uniform(0, 2, QUERIES), rng.uniform(*chart.v_range, QUERIES)])
    start = time.perf_counter()
    unfold.uv_to_lps(chart, uv)
    seconds = time.perf_counter() - start
    rows.append({"what": "uv_to_lps", "n": QUERIES, "seconds": seconds, "per_million": seconds * 1e6 / QUERIES})
    return rows


def main() -> None:
    CACHE.mkdir(exist_ok=True)
    if not (RUN / "report.json").is_file():
        print("building the 512 x 512 x 450 scan and its run (once) ...", flush=True)
        run_child(PREPARE)
    command = run_child(COMMAND)
    rows = [{"what": "colontexture unfold --ct --pixel-mm 0.5 (end to end, PNG + NRRD)", "n": "",
             "seconds": command["seconds"], "peak GB": command["peak_rss_mb"] / 1024}]  # fmt: skip
    rows += library_rows()
    columns = [("what", "what"), ("n", "pixels / queries"), ("seconds", "seconds"),
               ("per_million", "s per 10^6 queries"), ("peak GB", "peak GB")]  # fmt: skip
    publish("unfold", table(rows, columns))


if __name__ == "__main__":
    main()
