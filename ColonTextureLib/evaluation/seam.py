"""The seam experiment of paper Fig. 3, measured.

A mesh is rendered with each shading method, unlit, plus a "U pass" of the same view in which
every pixel's colour encodes its U (as cos and sin of pi U, so the pass has no seam itself).
The seam measure is the mean absolute intensity change across a band of U: at each pixel of
the band, the luminance difference one pixel either way along the screen direction of
increasing U, per unit of U. The texture is statistically uniform noise (averaged over several
independent noise textures), so that no band differs from another by what the texture
happens to hold there.

Two comparisons are reported for the U = 0/2 seam band:

- ``same_image``: against random bands elsewhere on the same image (the experiment as first
  specified). It confounds the seam with where the band sits: on the torus the seam band of a
  method with no seam reads about 0.85, because the bands facing the camera and the oblique
  ones are filtered differently.
- ``paired`` (the one the tests hold to): against the same pixels rendered with U shifted by
  one half, so the seam lies on the far side and nothing else changes.

A seam can show as an excess of change (the naive coordinates squeeze the whole texture into
the triangles that cross the seam) or as missing change (at a mirror fold, triangles that
straddle the fold interpolate U1 across the tent's peak and show a stretched strip of constant
texture), so the contrast is two-sided, ``max(r, 1 / r)`` of the ratio r: 1 means no seam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import vtk
from scipy import ndimage
from vtk.util import numpy_support

from ..arrays import wrap
from ..outputs.render import METHODS, make_actor, render_actors
from ..outputs.textures import noise

__all__ = ["BandMeter", "SeamMeasure", "render_u_pass", "seam_experiment", "seam_view", "shift_u"]


def seam_view(surface: vtk.vtkPolyData, u0: float = 0.0, v0: float = 0.5, *, field_mm: float = 40.0):
    """A camera placer looking straight at the band ``U = u0`` near ``V = v0`` from outside.

    The camera sits on the outward normal of the band, V runs across the image and U up it, so
    the band is a horizontal line through the middle of a ``field_mm`` wide view.
    """
    tcoords = numpy_support.vtk_to_numpy(surface.GetPointData().GetTCoords()).astype(float)
    points = numpy_support.vtk_to_numpy(surface.GetPoints().GetData()).astype(float)
    dv = np.mod(tcoords[:, 1] - v0 + 0.5, 1.0) - 0.5
    window = np.abs(dv) < 0.03
    near = window & (np.abs(wrap(tcoords[:, 0] - u0, 2.0)) < 0.05)
    if not near.any():
        msg = f"no vertex has U near {u0} at V near {v0}"
        raise ValueError(msg)
    target = points[near].mean(axis=0)
    outward = target - points[window].mean(axis=0)
    outward /= np.linalg.norm(outward)
    heading = points[window & (dv > 0)].mean(axis=0) - points[window & (dv < 0)].mean(axis=0)
    heading -= (heading @ outward) * outward
    heading /= np.linalg.norm(heading)
    up = np.cross(heading, outward)

    def place(renderer: vtk.vtkRenderer) -> None:
        camera = renderer.GetActiveCamera()
        camera.SetViewAngle(30.0)
        distance = 0.5 * field_mm / np.tan(np.radians(15.0))
        camera.SetFocalPoint(*target)
        camera.SetPosition(*(target + distance * outward))
        camera.SetViewUp(*up)
        renderer.ResetCameraClippingRange()

    return place


def render_u_pass(surface: vtk.vtkPolyData, *, size, camera) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel U in [0, 2) and a foreground mask, for the view ``camera`` places."""
    tcoords = numpy_support.vtk_to_numpy(surface.GetPointData().GetTCoords()).astype(float)
    angle = np.pi * tcoords[:, 0]
    colours = np.stack([127.5 * (1 + np.cos(angle)), 127.5 * (1 + np.sin(angle)), np.full(angle.size, 255.0)], axis=1)
    coded = vtk.vtkPolyData()
    coded.ShallowCopy(surface)
    array = numpy_support.numpy_to_vtk(np.rint(colours).astype(np.uint8), deep=True)
    array.SetName("UCode")
    coded.GetPointData().SetScalars(array)
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputData(coded)
    mapper.SetColorModeToDirectScalars()
    mapper.InterpolateScalarsBeforeMappingOff()
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    actor.GetProperty().LightingOff()
    image = render_actors([actor], size=size, background=(0.0, 0.0, 0.0), camera=camera).astype(float)
    foreground = image[..., 2] > 200
    u = np.mod(np.arctan2(image[..., 1] - 127.5, image[..., 0] - 127.5) / np.pi, 2.0)
    return u, foreground


def _contrast(ratio: float) -> float:
    return float(max(ratio, 1.0 / ratio))


@dataclass
class SeamMeasure:
    """Result of :func:`seam_experiment` for one method.

    Attributes
    ----------
    seam
        Mean absolute intensity change (per unit U) across the U = 0/2 band.
    same_image_background, same_image_ratio, same_image_contrast
        The same over random bands elsewhere on the same images; ``seam / background``; its
        two-sided contrast.
    paired_background, paired_ratio, contrast
        The same pixels rendered with the seam moved away; ``seam / background``; the two-sided
        contrast (1 = no seam).
    """

    seam: float
    same_image_background: float
    same_image_ratio: float
    same_image_contrast: float
    paired_background: float
    paired_ratio: float
    contrast: float


class BandMeter:
    """Per-pixel intensity change along increasing U for one view, from its U pass."""

    def __init__(self, u: np.ndarray, foreground: np.ndarray, *, reach: float = 0.4, band: float = 0.02) -> None:
        du_x = wrap(np.roll(u, -1, axis=1) - np.roll(u, 1, axis=1), 2.0) / 2.0
        du_y = wrap(np.roll(u, -1, axis=0) - np.roll(u, 1, axis=0), 2.0) / 2.0
        norm = np.hypot(du_x, du_y)
        # well-resolved interior pixels: off the silhouette, U changing smoothly, facing the camera
        valid = ndimage.binary_erosion(foreground, iterations=3) & (norm > 1e-5) & (np.abs(wrap(u, 2.0)) < reach + band)
        if valid.any():
            valid &= norm < 4.0 * np.median(norm[valid])
        self.rows, self.cols = np.nonzero(valid)
        self.dx = du_x[valid] / norm[valid]
        self.dy = du_y[valid] / norm[valid]
        self.rate = norm[valid]
        self.u = u[valid]
        self.band = band

    def change(self, image: np.ndarray) -> np.ndarray:
        luminance = image[..., :3].astype(float) @ np.array([0.2126, 0.7152, 0.0722])
        ahead = ndimage.map_coordinates(luminance, [self.rows + self.dy, self.cols + self.dx], order=1)
        behind = ndimage.map_coordinates(luminance, [self.rows - self.dy, self.cols - self.dx], order=1)
        return np.abs(ahead - behind) / (2.0 * self.rate)  # intensity change per unit U

    def in_band(self, centre: float) -> np.ndarray:
        return np.abs(wrap(self.u - centre, 2.0)) < self.band


def shift_u(surface: vtk.vtkPolyData, shift: float) -> vtk.vtkPolyData:
    """A copy of ``surface`` with U replaced by ``(U + shift) mod 2`` (the seam moves by ``shift``)."""
    moved = vtk.vtkPolyData()
    moved.DeepCopy(surface)
    tcoords = numpy_support.vtk_to_numpy(moved.GetPointData().GetTCoords()).astype(np.float32)
    tcoords[:, 0] = np.mod(tcoords[:, 0] + shift, 2.0)
    array = numpy_support.numpy_to_vtk(tcoords, deep=True)
    array.SetName("TextureCoordinates")
    moved.GetPointData().SetTCoords(array)
    return moved


def seam_experiment(
    surface: vtk.vtkPolyData,
    *,
    size=(900, 700),
    positions=(0.2, 0.5, 0.8),
    noise_seeds=(11, 12, 13, 14),
    random_bands: int = 48,
    exclude: float = 0.12,
    seed: int = 0,
) -> dict:
    """Render ``surface`` with every method, looking at its U = 0 seam, and measure the seam.

    Each method is rendered unlit in one close view per V position and with each noise
    texture, once as it is and once with U shifted by one half.

    Parameters
    ----------
    surface
        Mesh with (U, V) TCoords.
    size
        Image size in pixels.
    positions
        V of the views.
    noise_seeds
        Seeds of the independent noise textures averaged over.
    random_bands, exclude, seed
        Number of same-image background bands, how far (in U) they keep from the seam, and
        the seed of their positions.

    Returns
    -------
    dict
        ``{method: (images, SeamMeasure)}``, the images (first noise texture, one per position).
    """
    tiles = [noise(seed=value) for value in noise_seeds]
    moved = shift_u(surface, 0.5)
    views = []
    rng = np.random.default_rng(seed)
    for v0 in positions:
        camera = seam_view(surface, 0.0, v0)
        meter = BandMeter(*render_u_pass(surface, size=size, camera=camera))
        centres = rng.uniform(exclude, 0.4, size=random_bands) * rng.choice([-1.0, 1.0], size=random_bands)
        views.append((camera, meter, [meter.in_band(c) for c in centres]))
    results = {}
    for method in METHODS:
        images, seam, same, paired = [], [], [], []
        for k, tile in enumerate(tiles):
            actors = (
                make_actor(surface, method=method, texture=tile, lighting=False),
                make_actor(moved, method=method, texture=tile, lighting=False),
            )
            for camera, meter, bands in views:
                image, reference = (
                    render_actors([a], size=size, background=(0.0, 0.0, 0.0), camera=camera) for a in actors
                )
                if k == 0:
                    images.append(image)
                change, reference_change = meter.change(image), meter.change(reference)
                band = meter.in_band(0.0)
                seam.append(change[band].mean())
                paired.append(reference_change[band].mean())
                same.append(np.mean([change[b].mean() for b in bands if b.sum() >= max(20, band.sum() // 4)]))
        seam_value = float(np.mean(seam))
        same_value, paired_value = float(np.mean(same)), float(np.mean(paired))
        results[method] = (
            images,
            SeamMeasure(
                seam_value,
                same_value,
                seam_value / same_value,
                _contrast(seam_value / same_value),
                paired_value,
                seam_value / paired_value,
                _contrast(seam_value / paired_value),
            ),
        )
    return results
