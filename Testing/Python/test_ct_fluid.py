"""Tagged fluid on a colon the CT front end was not tuned on: a CT colonography phantom
built round the shared real colon's segmentation, with drowned stretches, pools at both ends and
under folds, thin layers, weak and heterogeneous tagging, tilted levels, stool lumps, low-dose
noise and blur, and contrast-filled vessel, kidneys, bladder and bone that must stay out."""

from __future__ import annotations

import numpy as np
import pytest

from ColonTextureLib.stages import segmentation
from ColonTextureLib.synthetic import ct_phantom

# (prone seed 1: a true pool with little of its top under the air, and the weakest pool. A drowned
# stretch is test_ct_hard's; supine seeds 0 and 2 and more positions: benchmarks/ct_fluid.py)
CASES = [("prone", 1)]


@pytest.fixture(scope="module", params=CASES, ids=[f"{p}-seed{s}" for p, s in CASES])
def segmented(request, real_colon):
    from ColonTextureLib import io

    position, seed = request.param
    mask, geometry = io.image_to_array(io.read_image(real_colon["mask"]))
    points, landmarks = real_colon["points"], real_colon["landmarks"]
    midline = points[: (landmarks["ICVc"] + landmarks["AO"]) // 2 + 1]
    phantom = ct_phantom.colon_mask_ct_phantom(mask, geometry, midline, position=position, seed=seed)
    truth = phantom.truth
    result = segmentation.segment_colon(
        phantom.mask, phantom.geometry, rectum=truth["rectum_lps"], caecum=truth["caecum_lps"], position=position
    )
    return phantom, result


@pytest.mark.real_data
def test_tagged_fluid_on_an_unseen_colon(segmented):
    phantom, result = segmented
    truth = phantom.truth
    found = result.mask > 0
    lumen, fluid = truth["lumen_mask"] > 0, truth["fluid_mask"] > 0
    hit = np.count_nonzero(found & lumen)
    dice = 2 * hit / (found.sum() + lumen.sum())
    precision, recall = hit / found.sum(), hit / lumen.sum()
    fluid_recall = np.count_nonzero(found & fluid) / fluid.sum()
    millilitre = phantom.geometry.voxel_volume_mm3 / 1000.0
    missed = {}
    for pool in truth["pools"]:
        region = truth["pool_labels"] == pool["label"]
        missed[f"{pool['kind']} {region.sum() * millilitre:.1f} mL {pool['tagging_hu']:.0f} HU"] = float(
            np.count_nonzero(region & ~found) / max(region.sum(), 1)
        )
    print(
        f"\n{truth['position']} seed {truth['seed']}: Dice {dice:.4f}, precision {precision:.4f}, recall {recall:.4f}, "
        f"fluid recall {fluid_recall:.4f}; missed per pool { ({k: round(v, 3) for k, v in missed.items()}) }; "
        f"pools reported {[(p['volume_ml'], p['joined'], p['rule']) for p in result.report['pools']]}"
    )
    assert {pool["kind"] for pool in truth["pools"]} >= {"rectum", "caecum", "thin", "weak"}  # the phantom is hard
    # measured: Dice, precision and fluid recall in docs/explanation/quality.md
    assert dice >= 0.98 and precision >= 0.98 and recall >= 0.985
    assert fluid_recall >= 0.98
    for name, share in missed.items():
        if float(name.split()[1]) >= 1.0:  # no pool of 1 mL or more loses over 10 % (worst measured 8.6 %)
            assert share <= 0.10, f"pool {name} lost {100 * share:.1f} %"
    stool = (truth["fluid_mask"] > 0) & (truth["pool_labels"] == 0)
    assert np.count_nonzero(stool & found) >= 0.75 * stool.sum()  # tagged lumps: 81-93 % kept (the rest sub-voxel)
    assert not np.any(found & (truth["contrast_mask"] > 0))  # vessel, kidneys, bladder, bone stay out
    pools = result.report["pools"]
    assert pools and all({"rule", "joined", "volume_ml", "median_hu", "centre_lps"} <= set(pool) for pool in pools)
    inside = [np.all((v >= 0) & (v < phantom.mask.shape)) for v in phantom.geometry.lps_to_zyx(
        np.asarray([pool["centre_lps"] for pool in pools]))]  # fmt: skip
    assert all(inside)  # the QC page finds each pool by its centre
