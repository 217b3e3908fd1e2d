"""The handle and map repairs on the shared real colon: the map before and after the handle and map repairs.

Runs the mask pipeline three ways (both repairs off, as the previous release did; map repair
only, i.e. ``--keep-handles``; the default with both), prints the table the README quotes and
writes before/after images into docs/: the flattened chart (folded triangles in red) and an
endoscopic view with a checkerboard where the unrepaired map tore most.

    .venv/bin/python benchmarks/real_colon_repair.py
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from common import SHARED, table

from ColonTextureLib import io, pipeline
from ColonTextureLib.arrays import polydata_triangles
from ColonTextureLib.evaluation import quality
from ColonTextureLib.evaluation.qc import _arrays, _figure_chart
from ColonTextureLib.outputs.render import render_png
from ColonTextureLib.stages import repair

DOCS = Path(__file__).resolve().parents[1] / "docs"
VARIANTS = {
    "no repair (the paper's map)": {"keep_handles": True, "map_repair": False},
    "--keep-handles (map repair only)": {"keep_handles": True},
    "default (handle + map repair)": {},
}


def main() -> None:
    folder = SHARED / "data" / "gca-edin-00090"
    if not folder.is_dir():
        print(f"skipping: {folder} is absent")
        return
    path = json.loads((folder / "path.json").read_text())
    points, landmarks = np.asarray(path["points"]), path["landmarks"]
    mask, geometry = io.image_to_array(io.read_image(folder / "mask.nrrd"))
    rows = []
    view_v = None  # where the unrepaired map tore most (its camera looks there, and the repaired one too)
    for name, parameters in VARIANTS.items():
        start = time.perf_counter()
        result = pipeline.texture_mask(
            mask,
            geometry,
            rectum=points[0],
            caecum=points[(landmarks["ICVc"] + landmarks["AO"]) // 2],
            parameters=pipeline.Parameters(**parameters),
        )
        seconds = time.perf_counter() - start
        q, report = result.report["quality"], result.report
        genus_before = report["topology"]["before_repair"]["genus"]
        edges = len(quality.mesh_edges(polydata_triangles(result.surface)))
        pts, tri, u, v = _arrays(result.surface)
        radius, _ = quality.local_radius(pts, v, result.centreline)
        along, around = repair.edge_jumps(
            pts, quality.mesh_edges(tri), u, v, radius, length_mm=result.centreline.length
        )
        rows.append(
            {
                "variant": name,
                "genus": f"{genus_before:g} -> {report['topology']['genus']:g}",
                "folded": q["folded_triangles"],
                "folded_pct": f"{100 * q['folded_fraction']:.3f}",
                "area_pct": f"{100 * q['folded_area_fraction']:.3f}",
                "tears": q["tears"],
                "tears_pct": f"{100 * q['tears'] / edges:.4f}",
                "stretch": f"{q['stretch_l2']['median']:.3f} / {q['stretch_l2']['p95']:.3f}",
                "steep": int(np.count_nonzero(np.maximum(along, around) > 3.0)),
                "jump": float(np.maximum(along, around).max()),
                "seconds": seconds,
            }
        )
        if view_v is None:
            edges_all = quality.mesh_edges(tri)
            torn = quality.tear_edges(pts, edges_all, u, v, radius, length_mm=result.centreline.length)
            counts, bins = np.histogram(v[edges_all[torn, 0]], bins=50, range=(0.0, 0.9))  # not the caecal pole
            view_v = float(max(bins[np.argmax(counts)] - 0.01, 0.0))
            print(f"endoscopic views at V = {view_v:.2f}, where the unrepaired map tore most")
        if name.startswith(("no repair", "default")):
            tag = "before" if name.startswith("no repair") else "after"
            _figure_chart(
                pts, tri, u, v, result.centreline.length, q["mean_radius_mm"], False, DOCS / f"repair_{tag}_chart.png"
            )
            render_png(
                result.surface,
                DOCS / f"repair_{tag}_endoscopic.png",
                method="single",
                texture="checker",
                view="endoscopic",
                v=view_v,
                centreline=result.centreline_polydata,
                size=(640, 480),
            )
    columns = [
        ("variant", "variant"),
        ("genus", "genus"),
        ("folded", "folded"),
        ("folded_pct", "folded %"),
        ("area_pct", "folded area %"),
        ("tears", "tears"),
        ("tears_pct", "tears % of edges"),
        ("stretch", "L2 stretch median / p95"),
        ("steep", "edges > 3 mm/mm"),
        ("jump", "largest jump mm/mm"),
        ("seconds", "mask -> mesh s"),
    ]
    print(table(rows, columns))


if __name__ == "__main__":
    main()
