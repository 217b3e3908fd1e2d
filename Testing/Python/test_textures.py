"""The committed textures are what the code generates, and the strip pair tiles the circumference."""

import numpy as np
import pytest

from ColonTextureLib.outputs import render, textures
from ColonTextureLib.stages import tcoords


@pytest.fixture(scope="module")
def generated():
    return textures.generate()


def test_committed_pngs_match_the_generator(generated):
    folder = render.resources_dir() / "Textures"
    for name, image in generated.items():
        committed = textures.read_png(folder / f"{name}.png")
        assert np.array_equal(committed, image), name


def test_full_textures_are_periodic(generated):
    for name in ("mucosa", "noise"):
        image = generated[name].astype(float)
        inner = np.abs(np.diff(image, axis=0)).mean()
        assert np.abs(image[0] - image[-1]).mean() < 1.5 * inner
        assert np.abs(image[:, 0] - image[:, -1]).mean() < 1.5 * inner


def test_strip_pair_adds_up_round_the_circumference(generated):
    """Sampled at U1 and U2 (eq. 11-12), the two strips show the tile all round, without dark joins."""
    tile = generated["mucosa"].astype(float)
    first, second = (generated[f"mucosa_strip{k}"].astype(float) for k in (1, 2))
    width = tile.shape[1]
    assert np.all(first[:, : width // 8] == 0) and np.all(second[:, -width // 8 :] == 0)  # black edges
    u = (np.arange(4 * width) + 0.5) / (2 * width)  # U over [0, 2)

    def column(image, s):
        return image[:, np.clip((s * width).astype(int), 0, width - 1)]

    combined = column(first, tcoords.mirrored_u(u)) + column(second, tcoords.rotated_u(u))
    brightness = combined.mean(axis=(0, 2))
    assert brightness.min() > 0.9 * tile.mean()  # the windows sum to one: no dark band at a join
    steps = np.abs(np.diff(combined, axis=1)).mean(axis=(0, 2))
    joins = np.rint(np.array([0.25, 0.75, 1.25, 1.75]) * 2 * width).astype(int)
    assert steps[joins - 1].max() < np.percentile(steps, 99)  # no jump where the strips meet
