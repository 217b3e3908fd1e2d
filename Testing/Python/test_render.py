"""Off-screen rendering with the real VTK shader replacements (no mocked render window)."""

import numpy as np
import pytest
import vtk
from scipy import ndimage

from ColonTextureLib.outputs import render, textures


@pytest.fixture(scope="module")
def small_tube_result():
    from ColonTextureLib import pipeline
    from ColonTextureLib.synthetic import phantoms

    tube = phantoms.tube_phantom(spacing=(1.2, 1.2, 1.2))
    return pipeline.texture_mask(
        tube.mask, tube.geometry, rectum=tube.truth["rectum_lps"], caecum=tube.truth["caecum_lps"]
    )


BACKGROUND = np.array([0.08, 0.08, 0.1]) * 255


def foreground(image):
    return np.any(np.abs(image.astype(float) - BACKGROUND) > 6, axis=2)


@pytest.mark.parametrize("method", render.METHODS)
def test_every_method_renders_the_checker(small_tube_result, method):
    from ColonTextureLib.evaluation.seam import seam_view

    overview = render.render(small_tube_result.surface, method=method, texture="checker", size=(320, 240))
    assert foreground(overview).mean() > 0.05  # the colon fills part of the view
    # close up (texels larger than pixels) and unlit
    actor = render.make_actor(small_tube_result.surface, method=method, texture="checker", lighting=False)
    image = render.render_actors(
        [actor],
        size=(400, 300),
        background=(0, 0, 0),
        camera=seam_view(small_tube_result.surface, 0.4, 0.5, field_mm=60),
    )
    mask = ndimage.binary_erosion(image.sum(axis=2) > 0, iterations=4)
    grey = image[mask].astype(float).mean(axis=1)
    # unlit, the pixels take the texture's two colours (25 and 235, or their sum for two-texture)
    near_texture = (np.abs(grey - 25) < 40) | (grey > 195)
    assert near_texture.mean() > 0.8
    assert (grey > 195).mean() > 0.2 and (grey < 65).mean() > 0.2


def test_two_texture_mucosa_is_pink(small_tube_result):
    image = render.render(small_tube_result.surface, method="two-texture", texture="mucosa", size=(320, 240))
    pixels = image[foreground(image)].astype(float)
    assert np.mean((pixels[:, 0] > pixels[:, 1] + 20) & (pixels[:, 0] > pixels[:, 2] + 20)) > 0.9


def test_endoscopic_view(small_tube_result):
    image = render.render(
        small_tube_result.surface,
        method="two-texture",
        texture="mucosa",
        view="endoscopic",
        v=0.4,
        centreline=small_tube_result.centreline_polydata,
        size=(320, 240),
    )
    lit = image.astype(float).sum(axis=2) > 30
    assert lit.mean() > 0.9  # inside the lumen the wall fills the view
    # lit as by an endoscope: a light at the camera (no wall left dark for running along the view) whose
    # light falls off with distance (the far lumen, in the middle, darker than the near wall round it)
    grey = image.astype(float).mean(axis=2)
    assert (grey < 0.15 * grey.max()).mean() < 0.05
    rows, columns = np.indices(grey.shape)
    radius = np.hypot(rows - grey.shape[0] / 2, columns - grey.shape[1] / 2) / (grey.shape[0] / 2)
    assert grey[radius < 0.15].mean() < 0.8 * grey[(radius > 0.7) & (radius < 0.95)].mean()


def test_endoscopic_view_needs_a_centreline(small_tube_result):
    with pytest.raises(ValueError, match="centreline"):
        render.render(small_tube_result.surface, view="endoscopic")


def test_shader_errors_raise_instead_of_a_black_image(small_tube_result):
    actor = render.make_actor(small_tube_result.surface, extra_fragment_code="this is not glsl;\n")
    with pytest.raises(render.ShaderError, match="error"):
        render.render_actors([actor], size=(64, 48))


@pytest.mark.parametrize(
    "name",
    [
        "two_texture.vert",
        "two_texture.frag",
        "single_texture.vert",
        "single_texture.frag",
        "normal_map.vert",
        "normal_map.frag",
    ],
)
def test_standalone_shaders_compile_as_they_are(name):
    window = render._render_window((64, 64))
    window.AddRenderer(vtk.vtkRenderer())
    window.Render()
    window.MakeCurrent()
    shader = vtk.vtkShader()
    shader.SetType(vtk.vtkShader.Vertex if name.endswith(".vert") else vtk.vtkShader.Fragment)
    shader.SetSource(render.shader_source(name))
    assert shader.Compile(), shader.GetError()
    window.Finalize()


def test_png_written(small_tube_result, tmp_path):
    path = render.render_png(small_tube_result.surface, tmp_path / "x.png", size=(200, 150))
    image = textures.read_png(path)
    assert image.shape == (150, 200, 3) and foreground(image).mean() > 0.05


def test_apply_shading_on_an_existing_actor_matches(small_tube_result):
    """The module shades the actor of Slicer's 3D view in place; an actor set up the same way renders the same."""
    from ColonTextureLib.evaluation.seam import seam_view

    surface = small_tube_result.surface
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputData(surface)
    mapper.ScalarVisibilityOff()
    slicer_like = vtk.vtkActor()
    slicer_like.SetMapper(mapper)
    slicer_like.GetProperty().LightingOff()
    slicer_like.SetTexture(render._texture("checker"))  # the display node's own texture, as Slicer sets it
    render.apply_shading(slicer_like, surface, method="two-texture", texture="mucosa")
    ours = render.make_actor(surface, method="two-texture", texture="mucosa", lighting=False)
    camera = seam_view(surface, 0.2, 0.5, field_mm=60)
    a = render.render_actors([slicer_like], size=(200, 150), background=(0, 0, 0), camera=camera).astype(float)
    b = render.render_actors([ours], size=(200, 150), background=(0, 0, 0), camera=camera).astype(float)
    assert (a.sum(axis=2) > 0).mean() > 0.5
    assert np.abs(a - b).mean() < 1.0


def _isolated(image: np.ndarray) -> np.ndarray:
    """Pixels unlike every one of their eight neighbours (a wrong texel among right ones)."""
    grey = image.astype(float).mean(axis=2) / 255
    centre = grey[1:-1, 1:-1]
    apart = np.stack([np.abs(centre - grey[1 + dy : grey.shape[0] - 1 + dy, 1 + dx : grey.shape[1] - 1 + dx])
                      for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]).min(axis=0)  # fmt: skip
    return apart > 0.15


def test_single_shading_leaves_no_dotted_line_along_the_cut(small_tube_result):
    """Inside the tube with the checker, the single method's pixels unlike all their neighbours (a
    wrong texel among right ones) are only the few the checker's corners alias to. With two copies of
    U/2 the copy that jumps inside a triangle was taken at its midpoint, a dotted line along U = 0
    and U = 1 (31 such pixels in these three views; 8 with three copies)."""
    line = small_tube_result.centreline_polydata
    isolated = 0
    for v in (0.3, 0.45, 0.6):
        image = render.render(small_tube_result.surface, method="single", texture="checker", view="endoscopic",
                              v=v, centreline=line, size=(640, 480))  # fmt: skip
        isolated += int(_isolated(image).sum())
    assert isolated <= 12
