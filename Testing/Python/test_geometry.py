"""Image geometry: LPS mapping round trips with anisotropic spacing and rotated directions."""

import numpy as np
import pytest
import SimpleITK as sitk

from ColonTextureLib.geometry import ImageGeometry


def rotation(angle_deg: float, axis) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    angle = np.radians(angle_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def test_round_trip_with_rotation_and_anisotropy():
    direction = rotation(30, (1, 2, 3))
    g = ImageGeometry((20, 30, 40), spacing=(0.7, 0.8, 1.3), origin=(-10, 5, 2), direction=direction.ravel())
    zyx = np.random.default_rng(0).uniform(0, 20, size=(100, 3))
    assert np.allclose(g.lps_to_zyx(g.zyx_to_lps(zyx)), zyx)


def test_matches_simpleitk():
    direction = rotation(-20, (0, 1, 1))
    image = sitk.Image(12, 10, 8, sitk.sitkUInt8)
    image.SetSpacing((0.7, 0.9, 1.5))
    image.SetOrigin((3.0, -4.0, 5.0))
    image.SetDirection(direction.ravel())
    g = ImageGeometry.from_sitk(image)
    for ijk in [(0, 0, 0), (11, 9, 7), (3, 5, 2)]:
        expected = image.TransformIndexToPhysicalPoint(ijk)
        assert np.allclose(g.zyx_to_lps([ijk[::-1]])[0], expected)
    assert g.shape == (8, 10, 12)


def test_crop_keeps_physical_positions():
    g = ImageGeometry(
        (20, 30, 40), spacing=(0.7, 0.8, 1.3), origin=(1, 2, 3), direction=rotation(45, (0, 0, 1)).ravel()
    )
    sub = g.crop((2, 3, 4), (10, 12, 14))
    assert sub.shape == (8, 9, 10)
    assert np.allclose(sub.zyx_to_lps([[1, 1, 1]]), g.zyx_to_lps([[3, 4, 5]]))


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({"spacing": (0, 1, 1)}, "spacing"),
        ({"direction": (2, 0, 0, 0, 1, 0, 0, 0, 1)}, "orthonormal"),
        ({"shape": (0, 2, 2)}, "shape"),
    ],
)
def test_rejects_bad_geometry(bad, message):
    arguments = {"shape": (2, 2, 2)} | bad
    with pytest.raises(ValueError, match=message):
        ImageGeometry(**arguments)


@pytest.mark.parametrize("voxels", [1, 2])
@pytest.mark.parametrize("cube", [False, True])
def test_dilate_and_erode_are_scipys_morphology(voxels, cube):
    """The segmentation's fast morphology gives SciPy's answer exactly (borders included)."""
    from scipy import ndimage

    from ColonTextureLib.arrays import dilate, erode

    rng = np.random.default_rng(voxels + 2 * cube)
    structure = np.ones((3, 3, 3), bool) if cube else None
    for shape in [(17, 23, 29), (3, 40, 5), (30, 31, 32)]:
        mask = ndimage.gaussian_filter(rng.random(shape), 1.2) > 0.5
        mask[0, :, :] |= rng.random(shape[1:]) > 0.5  # something on the border
        if shape == (30, 31, 32):  # a mask in one corner of the grid: the work is done in its box
            mask[:, 9:] = False
            mask[20:] = False
        expected = ndimage.binary_dilation(mask, structure=structure, iterations=voxels)
        assert np.array_equal(dilate(mask, voxels, cube=cube), expected)
        expected = ndimage.binary_erosion(mask, structure=structure, iterations=voxels)
        assert np.array_equal(erode(mask, voxels, cube=cube), expected)


@pytest.mark.parametrize("dtype", [bool, np.uint8, np.int16, np.float32])
def test_connected_components_and_hole_filling_are_scipys(dtype):
    """ITK's multi-threaded labelling numbers the components as scipy.ndimage.label does, voxel for
    voxel (the pipeline and the segmentation pick components by those numbers), and the holes
    filled are SciPy's face-connected ones; on grids several work units wide, with many parts."""
    import gc

    from scipy import ndimage

    from ColonTextureLib.arrays import component_counts, fill_holes, label_components

    rng = np.random.default_rng(np.dtype(dtype).num)
    for shape in [(1, 1, 7), (17, 23, 29), (3, 40, 5), (120, 90, 70)]:
        mask = ndimage.gaussian_filter(rng.random(shape), 1.0) > 0.52
        mask |= rng.random(shape) > 0.97  # single voxels: many small parts and holes
        values = mask.astype(dtype) * (2 if dtype is not bool else 1)
        expected, count = ndimage.label(mask)
        labels, found = label_components(values)
        gc.collect()  # the labels hold ITK's image: reading them after a collection reads live memory
        assert found == count and np.array_equal(labels, expected)
        # counted from ITK's runs, no label grid
        assert component_counts(values) == (count, ndimage.label(~mask)[1])
        assert component_counts(values, background=False) == (count, 0)
        assert component_counts(values, foreground=False) == (0, ndimage.label(~mask)[1])
        assert np.array_equal(fill_holes(values), ndimage.binary_fill_holes(mask))
        if dtype is bool:  # filled in place: the mask itself, filled
            filled = mask.copy()
            assert fill_holes(filled, in_place=True) is filled
            assert np.array_equal(filled, ndimage.binary_fill_holes(mask))
    hollow = np.pad(np.pad(np.zeros((3, 3, 3), bool), 2, constant_values=True), 1)
    assert fill_holes(hollow).sum() == 7**3  # a closed box is filled; the border's background is not
    # a background of one part is a hole where the mask covers the whole border, else there is none
    walled = np.pad(np.zeros((3, 3, 3), bool), 2, constant_values=True)
    assert fill_holes(walled).all()
    blob = np.pad(np.ones((4, 5, 6), bool), 2)
    assert fill_holes(blob, in_place=True) is blob and blob.sum() == 120
    assert np.array_equal(fill_holes(blob.astype(np.uint8) * 255), blob)


def test_label_membership_is_numpys_isin():
    from ColonTextureLib.arrays import in_labels

    rng = np.random.default_rng(4)
    labels = rng.integers(0, 40, (13, 17, 19)).astype(np.uint32)
    for chosen in ([], [0], [3, 39], list(range(0, 40, 3)), {5, 7}):
        assert np.array_equal(in_labels(labels, chosen, 39), np.isin(labels, sorted(chosen)))


@pytest.mark.parametrize("shape", [(5, 6, 7), (8, 9, 3), (7, 7, 7), (2, 2, 2)])
@pytest.mark.parametrize("factor", [2, 3])
def test_block_downsampling_is_the_block_mean_at_one_half(shape, factor):
    # the definition on a label-valued mask with odd sides (zero-extended): the pairwise sums of
    # factor 2 and the general strided sums both give it
    from ColonTextureLib.geometry import block_counts, downsample_mask

    rng = np.random.default_rng(sum(shape) + factor)
    mask = (rng.random(shape) < 0.5) * rng.integers(1, 5, shape).astype(np.uint8)
    geometry = ImageGeometry(shape, spacing=(0.7, 0.8, 0.9), origin=(1.0, -2.0, 3.0))
    extended = np.zeros([n + (-n % factor) for n in shape])
    extended[: shape[0], : shape[1], : shape[2]] = mask != 0
    blocks = [n // factor for n in extended.shape]
    mean = extended.reshape(blocks[0], factor, blocks[1], factor, blocks[2], factor).mean(axis=(1, 3, 5))
    coarse, grid = downsample_mask(mask, geometry, factor=factor, pad=1)
    assert coarse.dtype == bool and np.array_equal(coarse, np.pad(mean >= 0.5, 1))
    # coarse voxel 1 (after the pad) is the centre of fine voxels 0 .. factor - 1
    centre = geometry.zyx_to_lps(np.array([[0.5 * (factor - 1)] * 3]))[0]
    assert np.allclose(grid.zyx_to_lps(np.array([[1.0, 1.0, 1.0]]))[0], centre)
    if factor == 2:
        assert np.array_equal(block_counts(mask), np.rint(8 * mean).astype(np.uint8))


def test_crop_of_one_label_is_the_window_compared():
    from ColonTextureLib.arrays import crop

    labels = np.random.default_rng(3).integers(0, 4, (6, 7, 8)).astype(np.uint32)
    lower, upper = np.array([-2, 1, 3]), np.array([5, 9, 8])
    assert np.array_equal(crop(labels, lower, upper, equal_to=2), crop(labels, lower, upper) == 2)
    assert crop(labels, lower, upper, equal_to=2).dtype == bool


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.float32, bool])
def test_flat_nonzero_is_numpys_across_chunks(dtype):
    from ColonTextureLib import arrays

    rng = np.random.default_rng(7)
    step = arrays.NONZERO_CHUNK_VOXELS
    for size in (0, 1, step - 1, step, step + 1, 3 * step - 7):
        values = ((rng.random(size) < 0.3) * rng.integers(1, 200, size)).astype(dtype)
        grid = values.reshape(1, 1, -1)
        assert np.array_equal(arrays.flat_nonzero(grid), np.flatnonzero(values))


def test_threaded_fill_is_numpys_full(monkeypatch):
    from ColonTextureLib import arrays

    monkeypatch.setattr(arrays, "THREADED_FILL_ELEMENTS", 10)
    monkeypatch.setattr(arrays, "FILL_CHUNK_ELEMENTS", 7)  # chunks that do not divide the size
    for size, value, dtype in ((9, -1, np.int32), (10, -1, np.int32), (101, 3, np.uint8), (64, np.nan, float)):
        filled = arrays.full(size, value, dtype)
        assert filled.dtype == dtype and np.array_equal(filled, np.full(size, value, dtype=dtype), equal_nan=True)


@pytest.mark.parametrize("shape", [(4, 6, 8), (5, 7, 9), (1, 2, 3)])
def test_block_sums_are_the_sums_of_the_zero_extended_blocks(shape):
    from ColonTextureLib.geometry import block_sums

    values = np.random.default_rng(2).integers(0, 32, shape).astype(np.uint8)  # block sums below 256
    extended = np.pad(values, [(0, n % 2) for n in shape])
    half = [n // 2 for n in extended.shape]
    expected = extended.reshape(half[0], 2, half[1], 2, half[2], 2).sum(axis=(1, 3, 5))
    assert np.array_equal(block_sums(values), expected)
