"""Tagged fluid on colons the CT front end was not tuned on: the CT colonography phantom
built round the shared real colon (``synthetic.ct_phantom.colon_mask_ct_phantom``), over seeds and
patient positions, against its truth.

Per case: whole-lumen Dice, precision and recall; recall inside the tagged fluid; the worst share
lost by a pool of 1 mL or more; the share of the tagged stool lumps kept; contrast voxels (vessel,
kidneys, bladder, bone) in the result; the segmentation's time. Each case runs in its own process.

    .venv/bin/python benchmarks/ct_fluid.py                      # supine/prone seeds 0-3, left decubitus 4
    .venv/bin/python benchmarks/ct_fluid.py supine:0 left-decubitus:4
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from common import SHARED, publish, segmentation_rows, table

CASES = [("supine", 0), ("prone", 1), ("supine", 2), ("prone", 3), ("left-decubitus", 4)]

CASE = """
import json, time, numpy as np
from ColonTextureLib import io
from ColonTextureLib.stages import segmentation
from ColonTextureLib.synthetic import ct_phantom
folder = {folder!r}
path = json.load(open(folder + '/path.json'))
points, landmarks = np.asarray(path['points']), path['landmarks']
mask, geometry = io.image_to_array(io.read_image(folder + '/mask.nrrd'))
midline = points[: (landmarks['ICVc'] + landmarks['AO']) // 2 + 1]
phantom = ct_phantom.colon_mask_ct_phantom(mask, geometry, midline, position={position!r}, seed={seed})
{segmented}
millilitre = phantom.geometry.voxel_volume_mm3 / 1000.0
regions = [truth['pool_labels'] == p['label'] for p in truth['pools']]
lost = [np.count_nonzero(r & ~found) / r.sum() for r in regions if r.sum() * millilitre >= 1.0]
stool = fluid & (truth['pool_labels'] == 0)
RESULT = dict(
    dice=2 * hit / (found.sum() + lumen.sum()), precision=hit / found.sum(), recall=hit / lumen.sum(),
    fluid_recall=np.count_nonzero(found & fluid) / fluid.sum(), worst_pool_lost=max(lost),
    pools=len(truth['pools']), stool_kept=np.count_nonzero(found & stool) / max(stool.sum(), 1),
    contrast=int(np.count_nonzero(found & (truth['contrast_mask'] > 0))), seconds=seconds,
)
"""


def main(argv: list[str]) -> None:
    folder = SHARED / "data" / "gca-edin-00090"
    if not (folder / "mask.nrrd").is_file():
        sys.exit(f"needs the shared real colon in {folder}")
    rows = segmentation_rows(CASE, argv, CASES, folder=str(folder))
    for row in rows:
        for key in ("dice", "precision", "recall", "fluid_recall", "worst_pool_lost", "stool_kept"):
            row[key] = f"{row[key]:.4f}" if key != "worst_pool_lost" else f"{100 * row[key]:.1f} %"
        row["peak_rss_mb"] = f"{row['peak_rss_mb']:.0f}"
    publish(
        "ct fluid",
        table(
            rows,
            [
                ("case", "phantom"),
                ("pools", "pools"),
                ("dice", "Dice"),
                ("precision", "precision"),
                ("recall", "recall"),
                ("fluid_recall", "fluid recall"),
                ("worst_pool_lost", "worst pool >= 1 mL lost"),
                ("stool_kept", "stool lumps kept"),
                ("contrast", "contrast voxels"),
                ("seconds", "segmentation s"),
                ("peak_rss_mb", "peak MB"),
            ],
        ),
    )


if __name__ == "__main__":
    main(sys.argv[1:])
