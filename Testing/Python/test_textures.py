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
    """Sampled at U1 and U2 (eq. 11-12) and decoded to linear light (as a glTF engine does), the two
    strips sum to the tile all round: no dark joins."""
    tile = textures.srgb_to_linear(generated["mucosa"] / 255.0)
    first, second = (textures.srgb_to_linear(generated[f"mucosa_strip{k}"] / 255.0) for k in (1, 2))
    width = tile.shape[1]
    assert np.all(first[:, : width // 8] == 0) and np.all(second[:, -width // 8 :] == 0)  # black edges
    u = (np.arange(4 * width) + 0.5) / (2 * width)  # U over [0, 2)

    def column(image, s):
        return image[:, np.clip((s * width).astype(int), 0, width - 1)]

    combined = column(first, tcoords.mirrored_u(u)) + column(second, tcoords.rotated_u(u))
    brightness = combined.mean(axis=(0, 2))
    assert brightness.min() > 0.85 * tile.mean()  # the windows sum to one in linear light: no dark band
    joins = np.rint(np.array([0.25, 0.75, 1.25, 1.75]) * 2 * width).astype(int)
    near = slice(joins[0] - 8, joins[0] + 8)  # at U = 1/4 both strips show the tile's column |2 (U - 1/4)|
    want = column(tile, np.abs(2.0 * (u[near] - 0.25))).mean(axis=(0, 2))
    assert np.abs(combined[:, near].mean(axis=(0, 2)) / want - 1.0).max() < 0.02
    steps = np.abs(np.diff(combined, axis=1)).mean(axis=(0, 2))
    assert steps[joins - 1].max() < np.percentile(steps, 99)  # no jump where the strips meet


def test_srgb_transfer_functions_are_inverse():
    values = np.linspace(0.0, 1.0, 1001)
    assert np.allclose(textures.linear_to_srgb(textures.srgb_to_linear(values)), values, atol=1e-9)
    assert textures.srgb_to_linear(np.array([0.5]))[0] == pytest.approx(0.21404, abs=1e-4)  # IEC 61966-2-1
