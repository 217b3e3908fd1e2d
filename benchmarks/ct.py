"""The full synthetic CT colonography scan (512 x 512 x 450, 0.7 x 0.7 x 1.0 mm) -> colon.vtp.

Per-stage time and peak memory, end to end: reading the CT file, segmentation (and its
sub-steps), the mask pipeline and writing the outputs. The phantom is generated (and cached in
a temporary folder) before timing starts.

    .venv/bin/python benchmarks/ct.py
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
from common import publish, run_child, table

from ColonTextureLib.pipeline import STAGES

CACHE = Path(tempfile.gettempdir()) / "colontexture-benchmark-abdomen.nrrd"

GENERATE = f"""
import SimpleITK as sitk, json
from ColonTextureLib.synthetic import ct_phantom
p = ct_phantom.abdomen_phantom()
sitk.WriteImage(p.geometry.to_sitk(p.mask), '{CACHE}', True)
json.dump({{'rectum': p.truth['rectum_lps'], 'caecum': p.truth['caecum_lps']}}, open('{CACHE}.json', 'w'))
RESULT = {{}}
"""

RUN = f"""
import json, time, shutil, tempfile
from pathlib import Path
from ColonTextureLib import cli
points = json.load(open('{CACHE}.json'))
out = Path(tempfile.mkdtemp()) / 'out'
start = time.perf_counter()
code = cli.main(['run', '{CACHE}', '--out', str(out), '--quiet', '--rectum', *map(str, points['rectum']),
                 '--caecum', *map(str, points['caecum'])])
total = time.perf_counter() - start
report = json.load(open(out / 'report.json'))
shutil.rmtree(out.parent)
t = report['timings_s']
RESULT = {{'exit': code, 'end_to_end_s': total, **{{k + '_s': v for k, v in t.items()}},
          **{{'seg_' + k + '_s': v for k, v in report['segmentation']['timings_s'].items()}},
          'lumen_voxels': report['counts']['lumen_voxels'], 'triangles': report['counts']['triangles'],
          'folded': report['quality']['folded_triangles'], 'tears': report['quality']['tears']}}
"""


def main() -> None:
    if not CACHE.is_file():
        print("generating the 512 x 512 x 450 phantom (once) ...", flush=True)
        run_child(GENERATE)
    result = run_child(RUN)
    result["peak_gb"] = result["peak_rss_mb"] / 1024
    other = result["end_to_end_s"] - sum(
        v for k, v in result.items() if k.endswith("_s") and not k.startswith(("seg_", "end_to_end"))
    )
    result["read_write_s"] = other
    stages = [
        ("end_to_end_s", "end to end s"),
        ("peak_gb", "peak GB"),
        ("read_write_s", "read + write"),
        ("segment_s", "segment"),
    ]
    stages += [(k, k[4:-2].replace("_", " ")) for k in result if k.startswith("seg_")]
    stages += [(f"{s}_s", s) for s in STAGES]
    stages += [("lumen_voxels", "lumen voxels"), ("triangles", "triangles"), ("folded", "folded"), ("tears", "tears")]
    publish("ct", table([result], stages))


if __name__ == "__main__":
    main()
