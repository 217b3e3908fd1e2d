"""The unfolded image's files: the annotated PNG (scale bar, V labels, stretch strip, markers) and the NRRD.

The PNG shows the image at its own scale (one image pixel is one PNG pixel), rectum at the top,
with U ticks above it, V ticks (and rectum / caecum) on the left, a millimetre scale bar below
and, on the right, the stretch strip: for each row, how much wall lies behind one mm of image
around the colon (the row's circumference over the mean) and along it, coloured from blue
(the image shows the wall larger than it is) through white (1) to red (smaller). The NRRD holds the
values themselves with the pixel spacing in mm and the map from pixel to (U, V) in its header.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..files import atomic_file
from ..unfold import CT_WINDOW_HU, UnfoldedImage
from .textures import write_png as write_rgb

__all__ = ["STRETCH_RANGE", "compose_png", "write_nrrd", "write_png"]

STRETCH_RANGE = 2.0  # the strip's colours run from 1/2 to 2 times the image's scale (log scale)
MARGIN_LEFT, MARGIN_TOP, MARGIN_BOTTOM, STRIP_GAP, STRIP_WIDTH, MARGIN_RIGHT = 96, 60, 64, 8, 12, 70
MARKER_COLOUR = (255, 214, 0)
TEXT_COLOUR = (230, 230, 230)
BACKGROUND = (24, 24, 28)
SCALE_BARS_MM = (5, 10, 20, 50, 100, 200)


def _font(size: int):
    from matplotlib import font_manager  # (heavy: matplotlib, only when drawing the labels)
    from PIL import ImageFont  # (PIL only when drawing the labels)

    return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size)


def grey_levels(image: UnfoldedImage, window: tuple[float, float] = CT_WINDOW_HU) -> np.ndarray:
    """The image as ``uint8`` grey: the CT through the window ``(level, width)`` in HU, the relief as it is."""
    if image.content.startswith("ct"):
        level, width = window
        scaled = (image.values - (level - 0.5 * width)) / max(width, 1e-6)
    else:
        scaled = image.values
    return np.clip(np.rint(255.0 * np.nan_to_num(scaled, nan=0.0)), 0, 255).astype(np.uint8)


def _stretch_colour(stretch: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8: blue below 1, white at 1, red above, on a log scale to :data:`STRETCH_RANGE`."""
    from matplotlib import colormaps  # (heavy: matplotlib, only for the stretch strip)

    t = 0.5 + 0.5 * np.log(np.clip(np.nan_to_num(stretch, nan=1.0), 1e-6, None)) / np.log(STRETCH_RANGE)
    return (255 * colormaps["coolwarm"](np.clip(t, 0.0, 1.0))[:, :3]).astype(np.uint8)


def compose_png(
    image: UnfoldedImage, *, markers: Sequence = (), window: tuple[float, float] = CT_WINDOW_HU, title: str = ""
) -> np.ndarray:
    """The annotated figure of an unfolded image as an ``(H, W, 3)`` uint8 array (row 0 at the top).

    Parameters
    ----------
    image
        From :func:`ColonTextureLib.unfold.unfold`.
    markers
        Placed markers (:func:`ColonTextureLib.markers.place_markers`): a ring and the name at each (U, V).
    window
        CT window (level, width) in HU.
    title
        A line above the image.
    """
    from PIL import Image, ImageDraw  # (PIL only when drawing the image)

    rows, columns = image.shape
    strip_left = MARGIN_LEFT + columns + STRIP_GAP
    width = strip_left + 2 * STRIP_WIDTH + 4 + MARGIN_RIGHT
    height = MARGIN_TOP + rows + MARGIN_BOTTOM
    canvas = np.zeros((height, width, 3), dtype=np.uint8)
    canvas[:] = BACKGROUND
    grey = grey_levels(image, window)
    canvas[MARGIN_TOP : MARGIN_TOP + rows, MARGIN_LEFT : MARGIN_LEFT + columns] = grey[:, :, None]
    for k, stretch in enumerate((image.stretch_around, image.stretch_along)):
        left = strip_left + k * (STRIP_WIDTH + 4)
        canvas[MARGIN_TOP : MARGIN_TOP + rows, left : left + STRIP_WIDTH] = _stretch_colour(stretch)[:, None, :]
    figure = Image.fromarray(canvas)
    draw = ImageDraw.Draw(figure)
    small, normal = _font(11), _font(13)
    top, bottom = MARGIN_TOP, MARGIN_TOP + rows
    if title:
        draw.text((4, 4), title, fill=TEXT_COLOUR, font=normal)
    # U ticks along the top
    for u in (0.0, 0.5, 1.0, 1.5, 2.0):
        x = MARGIN_LEFT + u * image.u_scale_mm / image.pixel_mm
        if x <= MARGIN_LEFT + columns + 0.5:
            draw.line([(x, top - 5), (x, top - 1)], fill=TEXT_COLOUR)
            draw.text((x, top - 7), f"{u:g}", fill=TEXT_COLOUR, font=small, anchor="md")
    draw.text((MARGIN_LEFT - 6, top - 7), "U", fill=TEXT_COLOUR, font=small, anchor="rd")
    # V ticks down the left, with the distance along the centreline
    for v in np.arange(0.0, 1.0001, 0.1):
        y = top + v * image.v_scale_mm / image.pixel_mm
        if y > bottom + 0.5:
            continue
        draw.line([(MARGIN_LEFT - 5, y), (MARGIN_LEFT - 1, y)], fill=TEXT_COLOUR)
        label = f"V {v:.1f}  {v * image.v_scale_mm / 10.0:.0f} cm"
        draw.text((MARGIN_LEFT - 7, y), label, fill=TEXT_COLOUR, font=small, anchor="rm")
    if not image.closed:
        draw.text((MARGIN_LEFT + columns / 2, top - 22), "rectum", fill=TEXT_COLOUR, font=normal, anchor="md")
        draw.text((MARGIN_LEFT + columns / 2, bottom + 4), "caecum", fill=TEXT_COLOUR, font=normal, anchor="ma")
    # the stretch strip's labels and legend
    for k, name in enumerate(("around", "along")):
        x = strip_left + k * (STRIP_WIDTH + 4) + STRIP_WIDTH / 2
        draw.text((x, top - 4 - 12 * (1 - k)), name, fill=TEXT_COLOUR, font=small, anchor="md")
    legend_left, legend_top = strip_left, bottom + 24
    legend = np.exp(np.linspace(-np.log(STRETCH_RANGE), np.log(STRETCH_RANGE), 2 * STRIP_WIDTH + 4 + 40))
    for i, colour in enumerate(_stretch_colour(legend)):
        colour = tuple(int(c) for c in colour)
        draw.line([(legend_left + i, legend_top), (legend_left + i, legend_top + 7)], fill=colour)
    for value, i in ((1 / STRETCH_RANGE, 0), (1.0, (len(legend) - 1) / 2), (STRETCH_RANGE, len(legend) - 1)):
        draw.text((legend_left + i, legend_top + 9), f"x{value:g}", fill=TEXT_COLOUR, font=small, anchor="ma")
    draw.text((legend_left, legend_top - 2), "wall / image", fill=TEXT_COLOUR, font=small, anchor="ld")
    # the scale bar
    image_mm = columns * image.pixel_mm
    bar_mm = max([b for b in SCALE_BARS_MM if b <= 0.8 * image_mm] or [SCALE_BARS_MM[0]])
    bar = bar_mm / image.pixel_mm
    y = bottom + 30
    draw.rectangle([(MARGIN_LEFT, y), (MARGIN_LEFT + bar - 1, y + 4)], fill=TEXT_COLOUR)
    draw.text((MARGIN_LEFT + bar / 2, y + 7), f"{bar_mm:g} mm", fill=TEXT_COLOUR, font=small, anchor="ma")
    draw.text(
        (MARGIN_LEFT, y + 22), f"{image.pixel_mm:g} mm / pixel at the mean circumference", fill=TEXT_COLOUR,
        font=small, anchor="la",
    )  # fmt: skip
    rings = Image.new("RGBA", (columns, rows))  # the image area only: a ring is clipped to it
    ring_draw = ImageDraw.Draw(rings)
    for marker in markers:
        if marker.uv is None:
            continue
        row, column = image.uv_to_pixel([marker.uv])[0]
        cx, cy = MARGIN_LEFT + column + 0.5, top + row + 0.5
        radius = 6
        for shift in (-columns, 0, columns):  # U wraps: a ring across one edge goes on at the other
            x = column + 0.5 + shift
            if -radius <= x <= columns + radius:
                box = [(x - radius, row + 0.5 - radius), (x + radius, row + 0.5 + radius)]
                ring_draw.ellipse(box, outline=(*MARKER_COLOUR, 255), width=2)
        right = draw.textlength(marker.name, font=small) + cx + radius + 3 <= MARGIN_LEFT + columns
        if right:  # the name beside the ring, on the side where it stays on the image
            draw.text((cx + radius + 3, cy), marker.name, fill=MARKER_COLOUR, font=small, anchor="lm")
        else:
            draw.text((cx - radius - 3, cy), marker.name, fill=MARKER_COLOUR, font=small, anchor="rm")
    figure.paste(rings, (MARGIN_LEFT, top), rings)
    return np.asarray(figure)


def write_png(image: UnfoldedImage, path: str | os.PathLike, **options) -> Path:
    """:func:`compose_png` written to ``path`` (atomically)."""
    return write_rgb(compose_png(image, **options), path)


def write_nrrd(image: UnfoldedImage, path: str | os.PathLike) -> Path:
    """The image's values as a 2D NRRD (atomically): spacing ``pixel_mm`` in both directions, the origin at the
    first pixel's centre, so the physical coordinates are mm around (x) and along (y); the header's key-value
    fields (:meth:`~ColonTextureLib.unfold.UnfoldedImage.key_values`) give the map from pixel to (U, V)."""
    import SimpleITK as sitk  # (heavy: SimpleITK, only for the NRRD)

    nrrd = sitk.GetImageFromArray(np.ascontiguousarray(image.values, dtype=np.float32))
    nrrd.SetSpacing((image.pixel_mm, image.pixel_mm))
    nrrd.SetOrigin((0.5 * image.pixel_mm, 0.5 * image.pixel_mm))
    for key, value in image.key_values().items():
        nrrd.SetMetaData(key, value)
    path = Path(path)
    with atomic_file(path) as temporary:
        sitk.WriteImage(nrrd, str(temporary), True)
    return path
