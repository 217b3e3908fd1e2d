"""The CT front end on the adversarial phantom over patient positions and seeds: bone touching the colon
directly and across thin walls, tagged small-bowel loops, contrast-filled vessels and a drowned
stretch beside bone (``synthetic.ct_phantom.hard_abdomen_phantom``, its default grid), against its
truth. Each seed draws its own pools, tagging, tilt and organ places.

Per case: whole-lumen Dice, precision and recall; recall inside the tagged fluid; the bone and
small-bowel voxels kept more than 2 mm from the true lumen; the regions refused or cut back; the
segmentation's time. Each case runs in its own process.

    .venv/bin/python benchmarks/ct_hard.py                       # the default positions and seeds
    .venv/bin/python benchmarks/ct_hard.py supine:0 prone:5
    .venv/bin/python benchmarks/ct_hard.py --coarser             # the same field of view, coarser voxels

Writes the ``ct hard`` table (``ct hard coarser`` with ``--coarser``) of docs/performance.md with
COLONTEXTURE_BENCHMARK_DOCS=1.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from common import publish, segmentation_rows, table

CASES = [("supine", 0), ("prone", 1), ("supine", 2), ("prone", 3), ("left-decubitus", 4), ("right-decubitus", 5)]
COARSER_CASES = [("supine", 0), ("prone", 1), ("left-decubitus", 2), ("left-decubitus", 4), ("right-decubitus", 5)]

CASE = """
import time, numpy as np
from scipy import ndimage
from ColonTextureLib.stages import segmentation
from ColonTextureLib.synthetic import ct_phantom
phantom = ct_phantom.hard_abdomen_phantom(position={position!r}, seed={seed}{grid})
{segmented}
far = ndimage.distance_transform_edt(~lumen, sampling=phantom.geometry.spacing_zyx) > 2.0
pools = result.report['pools']
RESULT = dict(
    dice=2 * hit / (found.sum() + lumen.sum()), precision=hit / found.sum(), recall=hit / lumen.sum(),
    fluid_recall=np.count_nonzero(found & fluid) / fluid.sum(),
    bone_far=int(np.count_nonzero(found & far & (truth['bone_mask'] > 0))),
    bowel_far=int(np.count_nonzero(found & far & (truth['bowel_mask'] > 0))),
    refused=sum(1 for p in pools if not p['joined'] and 'reason' in p),
    cut=sum(1 for p in pools if p.get('cut_ml')), seconds=seconds,
)
"""


def main(argv: list[str]) -> None:
    coarser = "--coarser" in argv
    argv = [a for a in argv if a != "--coarser"]
    grid = ", **ct_phantom.COARSER_GRID" if coarser else ""
    rows = segmentation_rows(CASE, argv, COARSER_CASES if coarser else CASES, grid=grid)
    for row in rows:
        for key in ("dice", "precision", "recall", "fluid_recall"):
            row[key] = f"{row[key]:.4f}"
        row["peak_rss_mb"] = f"{row['peak_rss_mb']:.0f}"
    columns = [("case", "phantom"), ("dice", "Dice"), ("precision", "precision"), ("recall", "recall"),
               ("fluid_recall", "fluid recall"), ("bone_far", "bone > 2 mm"), ("bowel_far", "bowel > 2 mm"),
               ("refused", "regions refused"), ("cut", "regions cut back"), ("seconds", "segmentation s"),
               ("peak_rss_mb", "peak MB")]  # fmt: skip
    if coarser:
        publish("ct hard coarser", table(rows, columns))
    else:
        publish("ct hard", table(rows, columns))


if __name__ == "__main__":
    main(sys.argv[1:])
