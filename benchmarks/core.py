"""Per-stage time and peak memory of the mask pipeline (issue 2 performance targets).

Cases: the torus at 0.5 mm, the real colon mask in ../shared/data/gca-edin-00090 (with the handle
repair, the default, and with --keep-handles: issue 11's time bound is 1.3 x), and a
synthetic insufflated-colon lumen of about 8 million voxels at 0.8 x 0.8 x 0.7 mm. Each case runs
in its own process; phantom generation and file reading are not counted in the pipeline time.

    .venv/bin/python benchmarks/core.py            # all cases
    .venv/bin/python benchmarks/core.py torus      # one case
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from common import SHARED, run_child, table

CASES = {
    "torus 0.5 mm": """
from ColonTextureLib.synthetic import phantoms
from ColonTextureLib import pipeline
p = phantoms.torus_phantom(spacing=(0.5, 0.5, 0.5))
r = pipeline.texture_mask(p.mask, p.geometry, closed=True)
""",
    "real colon mask": f"""
import json, numpy as np
from ColonTextureLib import io, pipeline
d = json.load(open('{SHARED}/data/gca-edin-00090/path.json')); pts = np.array(d['points']); lm = d['landmarks']
mask, g = io.image_to_array(io.read_image('{SHARED}/data/gca-edin-00090/mask.nrrd'))
r = pipeline.texture_mask(mask, g, rectum=pts[0], caecum=pts[(lm['ICVc'] + lm['AO']) // 2])
""",
    "real colon mask --keep-handles": f"""
import json, numpy as np
from ColonTextureLib import io, pipeline
d = json.load(open('{SHARED}/data/gca-edin-00090/path.json')); pts = np.array(d['points']); lm = d['landmarks']
mask, g = io.image_to_array(io.read_image('{SHARED}/data/gca-edin-00090/mask.nrrd'))
r = pipeline.texture_mask(mask, g, rectum=pts[0], caecum=pts[(lm['ICVc'] + lm['AO']) // 2],
                          parameters=pipeline.Parameters(keep_handles=True))
""",
    "8M-voxel lumen": """
from ColonTextureLib.synthetic import phantoms
from ColonTextureLib import pipeline
p = phantoms.colon_frame_phantom()
r = pipeline.texture_mask(p.mask, p.geometry, rectum=p.truth['rectum_lps'], caecum=p.truth['caecum_lps'])
""",
}
SUFFIX = """
import numpy as np
from scipy.spatial import cKDTree
t = r.report['timings_s']
error = float('nan')
if 'p' in dir() and 'centreline_lps' in p.truth:
    c = r.centreline
    e = r.report['centreline_extension']
    keep = (c.arc_length >= e['rectum_mm'] + 1) & (c.arc_length <= c.length - e['caecum_mm'] - 1)
    error = float(cKDTree(np.asarray(p.truth['centreline_lps'])).query(c.points[keep])[0].mean())
RESULT = {'voxels': r.report['counts']['lumen_voxels'], 'triangles': r.report['counts']['triangles'],
          'total_s': sum(t.values()), **{k + '_s': v for k, v in t.items()},
          'folded': r.report['quality']['folded_triangles'], 'tears': r.report['quality']['tears'],
          'centreline_error_mm': error, 'grid': r.report['centreline_grid_factor']}
"""


def pipeline_stages() -> tuple[str, ...]:
    from ColonTextureLib.pipeline import STAGES

    return STAGES


def main(selected: list[str]) -> None:
    rows = []
    for name, code in CASES.items():
        if selected and not any(s in name for s in selected):
            continue
        if "real" in name and not (SHARED / "data" / "gca-edin-00090").is_dir():
            print(f"skipping {name}: ../shared is absent")
            continue
        result = run_child(code + SUFFIX)
        rows.append({"case": name, **result, "peak_gb": result["peak_rss_mb"] / 1024})
        print(f"{name}: {result['total_s']:.1f} s, peak {result['peak_rss_mb'] / 1024:.2f} GB", flush=True)
    columns = [("case", "case"), ("voxels", "lumen voxels"), ("triangles", "triangles")]
    columns += [
        (f"{s}_s", s) for s in pipeline_stages()
    ]
    columns += [
        ("total_s", "total s"),
        ("peak_gb", "peak GB"),
        ("grid", "centreline grid"),
        ("centreline_error_mm", "centreline error mm"),
        ("folded", "folded"),
        ("tears", "tears"),
    ]
    print()
    print(table(rows, columns))


if __name__ == "__main__":
    main(sys.argv[1:])
