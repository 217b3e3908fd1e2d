"""The seam experiment (paper Fig. 3), measured on the torus phantom."""

import pytest

from ColonTextureLib.evaluation import seam


@pytest.fixture(scope="module")
def experiment(torus_result):
    return seam.seam_experiment(torus_result.surface, size=(900, 700), positions=(0.3, 0.7), noise_seeds=(11, 12))


def test_two_texture_and_single_show_no_seam(experiment):
    for method in ("two-texture", "single"):
        measure = experiment[method][1]
        print(f"{method}: seam contrast {measure.contrast:.2f} (same image {measure.same_image_ratio:.2f})")
        assert measure.contrast <= 1.2


def test_mirrored_and_naive_show_a_seam(experiment):
    for method in ("mirrored", "naive"):
        measure = experiment[method][1]
        print(f"{method}: seam contrast {measure.contrast:.2f} (same image {measure.same_image_ratio:.2f})")
        assert measure.contrast >= 1.35
    assert experiment["naive"][1].paired_ratio > 1  # the squeezed texture: too much change
    assert experiment["mirrored"][1].paired_ratio < 1  # the fold: a band of stretched, constant texture
