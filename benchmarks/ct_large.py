"""A large CT colonography scan with tagged anatomy touching the colon, end to end: the adversarial
phantom (``synthetic.ct_phantom.hard_abdomen_phantom``) on a 707 x 469 x 499 grid (z, y, x) at
0.81 x 0.81 mm pixels and 0.7 mm slices, supine, through ``colontexture run``.

Run time and peak resident memory as the operating system counts them (GNU ``time -v``) beside
``report.json``'s ``peak_rss_mb.total`` and its per-stage times; the segmentation's Dice,
precision and fluid recall against the phantom's truth, and the bone and small-bowel voxels kept
more than 2 mm from the lumen. The phantom is generated (and cached in a temporary folder) first.

    .venv/bin/python benchmarks/ct_large.py
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from common import REPO, publish, run_child, table

CACHE = Path(tempfile.gettempdir()) / "colontexture-benchmark-hard-large.nrrd"
SIZE, SPACING = (499, 469, 707), (0.81, 0.81, 0.7)  # (x, y, z): 707 slices

GENERATE = f"""
import SimpleITK as sitk, json, numpy as np
from ColonTextureLib.synthetic import ct_phantom
p = ct_phantom.hard_abdomen_phantom(size={SIZE}, spacing={SPACING}, position='supine', seed=3)
sitk.WriteImage(p.geometry.to_sitk(p.mask), '{CACHE}', True)
t = p.truth
np.savez_compressed('{CACHE}.npz', lumen=t['lumen_mask'], fluid=t['fluid_mask'], bone=t['bone_mask'],
                    bowel=t['bowel_mask'])
json.dump({{'rectum': t['rectum_lps'], 'caecum': t['caecum_lps']}}, open('{CACHE}.json', 'w'))
RESULT = {{}}
"""


def _run(out: Path) -> tuple[float, float]:
    """``colontexture run`` under GNU time: (seconds, the OS's peak MB)."""
    points = json.loads(Path(f"{CACHE}.json").read_text())
    command = ["/usr/bin/time", "-v", str(Path(sys.executable).parent / "colontexture"), "run", str(CACHE),
               "--out", str(out), "--quiet", "--rectum", *map(str, points["rectum"]),
               "--caecum", *map(str, points["caecum"])]  # fmt: skip
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, cwd=REPO)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        sys.exit(done.stderr[-2000:])
    line = next(line for line in done.stderr.splitlines() if "Maximum resident set size" in line)
    return seconds, int(line.split()[-1]) / 1024


def _scores(out: Path) -> dict:
    from scipy import ndimage  # (heavy: only for the truth's distances)

    from ColonTextureLib import io  # (after the run: the child's memory is measured alone)

    found, geometry = io.image_to_array(io.read_image(out / "segmentation.nrrd"))
    found = found > 0
    truth = np.load(f"{CACHE}.npz")
    lumen, fluid = truth["lumen"] > 0, truth["fluid"] > 0
    hit = np.count_nonzero(found & lumen)
    far = ndimage.distance_transform_edt(~lumen, sampling=geometry.spacing_zyx) > 2.0
    return {
        "dice": f"{2 * hit / (found.sum() + lumen.sum()):.4f}",
        "precision": f"{hit / found.sum():.4f}",
        "fluid_recall": f"{np.count_nonzero(found & fluid) / fluid.sum():.4f}",
        "bone_far": int(np.count_nonzero(found & far & (truth["bone"] > 0))),
        "bowel_far": int(np.count_nonzero(found & far & (truth["bowel"] > 0))),
    }


def main() -> None:
    if not CACHE.is_file():
        print("generating the 707 x 469 x 499 phantom (once) ...", flush=True)
        run_child(GENERATE)
    out = Path(tempfile.mkdtemp()) / "out"
    seconds, time_mb = _run(out)
    report = json.loads((out / "report.json").read_text())
    row = {"end_to_end_s": seconds, "time_v_gb": time_mb / 1024,
           "report_total_gb": report["peak_rss_mb"].get("total", float("nan")) / 1024}  # fmt: skip
    row.update({f"{k}_s": v for k, v in report["timings_s"].items()})
    row.update({f"seg_{k}_s": v for k, v in report["segmentation"]["timings_s"].items()})
    if (out / "segmentation.nrrd").is_file():
        row.update(_scores(out))
    columns = [(key, key.removesuffix("_s").replace("_", " ")) for key in row]
    publish("ct large", table([row], columns))


if __name__ == "__main__":
    main()
