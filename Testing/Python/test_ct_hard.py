"""The CT front end against tagged anatomy touching the colon: bone (directly and across a thin
wall), small-bowel loops with tagged contents, contrast-filled vessels and a drowned stretch beside
bone (``synthetic.ct_phantom.hard_abdomen_phantom``), for three positions and seeds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from ColonTextureLib.stages import segmentation
from ColonTextureLib.synthetic import ct_phantom

pytestmark = pytest.mark.slow  # (two phantoms of the default field of view, coarse)

COARSER = ct_phantom.COARSER_GRID  # the same field of view
# (left decubitus: a small-bowel loop presses on the caecum's dependent wall with no wall between;
# seed 4's contact with the air is tilted, and on the coarser grid seed 2's is level within a voxel:
# only its own round top, falling away from the contact, tells it from a pool)
CASES = [("supine", 0, {}), ("prone", 1, COARSER), ("left-decubitus", 4, {}), ("left-decubitus", 2, COARSER)]


@pytest.fixture(scope="module", params=CASES, ids=[f"{p}-seed{s}{'-coarser' * bool(g)}" for p, s, g in CASES])
def segmented(request):
    position, seed, grid = request.param
    phantom = ct_phantom.hard_abdomen_phantom(position=position, seed=seed, **grid)
    truth = phantom.truth
    result = segmentation.segment_colon(
        phantom.mask, phantom.geometry, rectum=truth["rectum_lps"], caecum=truth["caecum_lps"], position=position
    )
    return phantom, result


def test_nothing_outside_the_colon(segmented):
    phantom, result = segmented
    truth = phantom.truth
    found, lumen, fluid = result.mask > 0, truth["lumen_mask"] > 0, truth["fluid_mask"] > 0
    hit = np.count_nonzero(found & lumen)
    dice, precision = 2 * hit / (found.sum() + lumen.sum()), hit / found.sum()
    fluid_recall = np.count_nonzero(found & fluid) / fluid.sum()
    far = ndimage.distance_transform_edt(~lumen, sampling=phantom.geometry.spacing_zyx) > 2.0
    kept_far = {kind: int(np.count_nonzero(found & far & (truth[kind] > 0))) for kind in ("bone_mask", "bowel_mask")}
    print(
        f"\n{truth['position']}: Dice {dice:.4f}, precision {precision:.4f}, "
        f"fluid recall {fluid_recall:.4f}, {kept_far}"
    )
    # the phantom is hard: bone, bowel and vessels touch the lumen or lie within 2 voxels of it
    near = ndimage.binary_dilation(lumen, iterations=2)
    assert all(np.count_nonzero(near & (truth[kind] > 0)) > 0 for kind in ("bone_mask", "bowel_mask", "vessel_mask"))
    assert dice >= 0.98 and precision >= 0.98 and fluid_recall >= 0.98
    assert kept_far == {"bone_mask": 0, "bowel_mask": 0}  # (within 2 mm: the lumen's own partial volume)


def test_refused_regions_are_reported_with_the_reason(segmented):
    phantom, result = segmented
    pools = result.report["pools"]
    refused = [pool for pool in pools if not pool["joined"] and "reason" in pool]
    assert refused, "the structures touching the colon's air are refused or cut, and say why"
    assert all(pool["reason"] in pool["rule"] for pool in refused)  # the QC page shows the rule
    bone = phantom.truth["bone_mask"] > 0
    for pool in pools:  # each region's centre: no joined region is centred in bone
        voxel = tuple(np.rint(phantom.geometry.lps_to_zyx(np.asarray([pool["centre_lps"]]))[0]).astype(int))
        if pool["joined"]:
            assert not bone[voxel], pool
