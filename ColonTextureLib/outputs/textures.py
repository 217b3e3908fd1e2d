"""Deterministic textures for the two-texture method (paper Fig. 3c) and for inspection.

Texture coordinates are ``s`` across (U1, U2 or U / 2) and ``t`` along (V x repeats); every
texture is periodic in ``t``, and the full textures are periodic in ``s`` too.

The two-texture pair comes from one periodic tile Q: texture 1 shows Q in the strip
``s in [1/4, 3/4]`` (``x = 2 (s - 1/4)``), texture 2 shows Q mirrored (``x = 2 (3/4 - s)``), both
black outside it. With U1 (eq. 11) and U2 (eq. 12) each strip covers a quarter of the
circumference and the strips meet edge to edge; a narrow feathered band where the windows sum
to one keeps texture filtering from drawing a dark line at the joins. The windows weigh the tile in
linear light (the PNGs are sRGB, and a glTF or game engine decodes them to linear light before it
adds anything), so the decoded strips sum to the decoded tile; the project's shaders decode, add and
encode again (``Resources/Shaders/two_texture.frag``). The paper's mirroring is
still there: the content of the second half of the circumference is the mirror image of the
first half (two of the four joins are mirror axes), but every mirror boundary of a texture lies
in its black region.

The committed PNGs in ``Resources/Textures`` are produced by :func:`write_all` and checked against
it by the tests.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..files import atomic_file
from . import TEXTURE_NAMES

__all__ = [
    "FEATHER",
    "TEXTURE_NAMES",
    "checker",
    "generate",
    "linear_to_srgb",
    "mucosa",
    "noise",
    "read_png",
    "srgb_to_linear",
    "strip_pair",
    "strips_tile",
    "write_all",
    "write_png",
]

SIZE = 512
FEATHER = 0.02  # half-width (in s) of the band where the two strip windows cross-fade


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] to linear light (IEC 61966-2-1)."""
    values = np.asarray(values, dtype=float)
    return np.where(values <= 0.04045, values / 12.92, ((values + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(values: np.ndarray) -> np.ndarray:
    """Linear light in [0, 1] to sRGB-encoded values (IEC 61966-2-1)."""
    values = np.clip(np.asarray(values, dtype=float), 0.0, 1.0)
    return np.where(values <= 0.0031308, 12.92 * values, 1.055 * values ** (1.0 / 2.4) - 0.055)


def _periodic_noise(size: int, rng: np.random.Generator, low: float, high: float) -> np.ndarray:
    """Band-passed white noise on a torus (periodic in both axes), unit variance."""
    field = rng.standard_normal((size, size))
    fx = np.fft.fftfreq(size)[None, :] * size
    fy = np.fft.fftfreq(size)[:, None] * size
    radius = np.hypot(fx, fy)
    band = np.exp(-0.5 * ((radius - 0.5 * (low + high)) / max(0.5 * (high - low), 1e-6)) ** 2)
    result = np.real(np.fft.ifft2(np.fft.fft2(field) * band))
    return result / (result.std() + 1e-12)


def checker(size: int = SIZE, squares: int = 8) -> np.ndarray:
    """Black and white checkerboard with ``squares`` squares per side (periodic)."""
    index = (np.arange(size) * squares) // size
    board = (index[:, None] + index[None, :]) % 2
    image = np.where(board[..., None] == 1, 235, 25).astype(np.uint8)
    return np.repeat(image, 3, axis=2)


def mucosa(size: int = SIZE, seed: int = 7) -> np.ndarray:
    """Pink mucosa with mottling and fine branching vessels (periodic in both axes)."""
    rng = np.random.default_rng(seed)
    base = np.array([214.0, 128.0, 122.0])
    mottle = 0.6 * _periodic_noise(size, rng, 1, 4) + 0.4 * _periodic_noise(size, rng, 6, 14)
    image = base[None, None, :] * (1.0 + 0.06 * mottle[..., None])
    vessel_colour = np.array([150.0, 40.0, 52.0])
    for low, high, width, strength in ((3, 6, 0.05, 0.8), (8, 14, 0.04, 0.6), (18, 30, 0.04, 0.3)):
        # vessels follow the zero set of band-passed noise: a network of thin winding lines
        level = _periodic_noise(size, rng, low, high)
        line = np.exp(-((level / width) ** 2) * 0.5 / (1.0 + 2.0 * np.abs(_periodic_noise(size, rng, 1, 3))))
        image = image * (1 - strength * line[..., None]) + vessel_colour[None, None, :] * strength * line[..., None]
    sheen = np.clip(_periodic_noise(size, rng, 20, 40), 0, None)
    image += 10.0 * sheen[..., None]
    return np.clip(image, 0, 255).astype(np.uint8)


def noise(size: int = SIZE, seed: int = 11) -> np.ndarray:
    """Grey isotropic band-passed noise (periodic): statistically the same in every column and row.

    The seam experiment uses it so that a band of the image differs from another only through
    how the texture is mapped, never through what the texture happens to show there.
    """
    rng = np.random.default_rng(seed)
    field = _periodic_noise(size, rng, 20, 40)
    return np.repeat(np.clip(128 + 40 * field, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def strips_tile(size: int = SIZE) -> np.ndarray:
    """A colourful periodic tile for the paper's strip textures: diagonal bands and dots."""
    y, x = np.mgrid[0:size, 0:size] / size
    bands = 0.5 + 0.5 * np.cos(2 * np.pi * 4 * (x + y))
    dots = (np.hypot((x * 4) % 1 - 0.5, (y * 4) % 1 - 0.5) < 0.18).astype(float)
    colour_a, colour_b, colour_c = np.array([60, 120, 230.0]), np.array([250, 220, 90.0]), np.array([240, 80, 60.0])
    image = colour_a * bands[..., None] + colour_b * (1 - bands[..., None])
    image = image * (1 - dots[..., None]) + colour_c * dots[..., None]
    return np.clip(image, 0, 255).astype(np.uint8)


def _window(s: np.ndarray) -> np.ndarray:
    """Strip window of texture 1 over s: 1 inside [1/4, 3/4], 0 outside, cosine cross-fades of FEATHER.

    Texture 2's window at U2 is the complement of texture 1's at U1, so the two sum to one
    everywhere on the circumference.
    """
    distance = 0.25 - np.abs(s - 0.5)  # > 0 inside the strip
    ramp = np.clip((distance + FEATHER) / (2 * FEATHER), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * ramp)


def strip_pair(tile: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two strip textures of the two-texture method from one periodic tile.

    Parameters
    ----------
    tile
        ``(H, W, 3)`` uint8 image, periodic in both axes.

    Returns
    -------
    texture1, texture2
        ``(H, W, 3)`` uint8 sRGB: the tile in the middle strip of each (texture 2 mirrored), black
        edges; the windows weigh the tile's linear light, so the two decoded strips sum to it.
    """
    width = tile.shape[1]
    s = (np.arange(width) + 0.5) / width
    window = _window(s)
    # tile column for each texture column (periodic), forward for texture 1 and mirrored for texture 2
    first = np.floor(np.mod(2 * (s - 0.25), 1.0) * width).astype(int) % width
    second = np.floor(np.mod(2 * (0.75 - s), 1.0) * width).astype(int) % width
    light = srgb_to_linear(np.asarray(tile, dtype=float) / 255.0)
    texture1 = linear_to_srgb(light[:, first] * window[None, :, None])
    texture2 = linear_to_srgb(light[:, second] * window[None, :, None])
    return np.rint(255.0 * texture1).astype(np.uint8), np.rint(255.0 * texture2).astype(np.uint8)


def generate() -> dict[str, np.ndarray]:
    """Every committed texture, by file stem."""
    full = {"checker": checker(), "mucosa": mucosa(), "strips": strips_tile(), "noise": noise()}
    textures = dict(full)
    for name, tile in full.items():
        first, second = strip_pair(tile)
        textures[f"{name}_strip1"] = first
        textures[f"{name}_strip2"] = second
    return textures


def write_png(image: np.ndarray, path: str | Path) -> Path:
    """Write an ``(H, W, 3|4)`` image (row 0 at the top) as PNG with VTK: 16 bit for ``uint16``, else 8 bit."""
    import vtk  # (heavy: VTK, only to write a PNG)
    from vtk.util import numpy_support  # (heavy: VTK, only to write a PNG)

    path = Path(path)
    image = np.asarray(image)
    dtype = np.uint16 if image.dtype == np.uint16 else np.uint8
    image = np.ascontiguousarray(image.astype(dtype, copy=False)[::-1])  # VTK rows run bottom up
    data = vtk.vtkImageData()
    data.SetDimensions(image.shape[1], image.shape[0], 1)
    scalars = numpy_support.numpy_to_vtk(image.reshape(-1, image.shape[2]), deep=True)
    data.GetPointData().SetScalars(scalars)

    with atomic_file(path) as temporary:  # VTK reports a failed write only on its error stream
        writer = vtk.vtkPNGWriter()
        writer.SetFileName(str(temporary))
        writer.SetInputData(data)
        writer.Write()
    return path


def read_png(path: str | Path) -> np.ndarray:
    """Read a PNG as ``(H, W, C)`` uint8, row 0 at the top."""
    import vtk  # (heavy: VTK, only to read a PNG)
    from vtk.util import numpy_support  # (heavy: VTK, only to read a PNG)

    reader = vtk.vtkPNGReader()
    reader.SetFileName(str(path))
    reader.Update()
    data = reader.GetOutput()
    width, height, _ = data.GetDimensions()
    scalars = numpy_support.vtk_to_numpy(data.GetPointData().GetScalars())
    return scalars.reshape(height, width, -1)[::-1].copy()


def write_all(folder: str | Path) -> list[Path]:
    """Regenerate every committed texture into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [write_png(image, folder / f"{name}.png") for name, image in generate().items()]
