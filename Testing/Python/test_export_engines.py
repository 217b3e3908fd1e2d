"""The exports in consumers nobody on this project wrote: three.js (GLTFLoader, the materials as
loaded, headless Chromium) and VTK's own normal mapping."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

EXECUTABLE = Path(sys.executable).parent / "colontexture"
THREE = Path(__file__).resolve().parents[2] / ".venv" / "node" / "node_modules" / "three"
PAGE = Path(__file__).resolve().parents[1] / "tools" / "threejs_view.html"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
SIZE = (480, 360)
LINES = (0.0, 0.25, 0.75, 1.25, 1.75)  # the cut and the strips' joins, in U


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory, tube_result):
    from ColonTextureLib.io import write_json, write_polydata

    folder = tmp_path_factory.mktemp("run")
    write_polydata(tube_result.surface, folder / "colon.vtp")
    write_polydata(tube_result.centreline_polydata, folder / "centreline.vtp")
    write_json(tube_result.report, folder / "report.json")
    return folder


def project_camera(surface, centreline, view: str) -> dict:
    """The project's renderer's camera for a view (``camera_for_view``), in glTF's frame (metres)."""
    import vtk

    from ColonTextureLib.outputs.export import LPS_TO_GLTF
    from ColonTextureLib.outputs.render import camera_for_view

    renderer = vtk.vtkRenderer()
    camera_for_view(renderer, surface, view=view, v=0.5, centreline=centreline)
    camera = renderer.GetActiveCamera()
    near, far = camera.GetClippingRange()
    rotation = LPS_TO_GLTF / 1e-3
    return {
        "position": (LPS_TO_GLTF @ np.array(camera.GetPosition())).tolist(),
        "target": (LPS_TO_GLTF @ np.array(camera.GetFocalPoint())).tolist(),
        "up": (rotation @ np.array(camera.GetViewUp())).tolist(),
        "fov": camera.GetViewAngle(),
        "near": near * 1e-3,
        "far": far * 1e-3,
    }


def project_coverage(surface, centreline, view: str) -> np.ndarray:
    """Where the project's own renderer draws the colon (row 0 at the top)."""
    from ColonTextureLib.outputs.render import camera_for_view, make_actor, render_actors

    image = render_actors(
        [make_actor(surface)], size=SIZE, background=(1.0, 0.0, 1.0),
        camera=lambda r: camera_for_view(r, surface, view=view, v=0.5, centreline=centreline),
    )  # fmt: skip
    return np.any(image != np.array([255, 0, 255]), axis=2)


def three_render(glb: Path, views: dict[str, dict]) -> dict[str, dict]:
    """Render a glb in three.js in headless Chromium: per view its colour (sRGB, row 0 at the top), the
    same material's without its texture (the shading alone), its TEXCOORD_0 per pixel (NaN where no
    colon) and what the loader made of the material."""
    playwright = pytest.importorskip("playwright.sync_api", reason="playwright is in the test extra")
    files = {"/page.html": PAGE, "/model.glb": glb}
    results = {}
    with playwright.sync_playwright() as driver:
        browser = driver.chromium.launch(
            executable_path=CHROMIUM,
            args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                  "--disable-background-networking", "--disable-component-update"],
        )  # fmt: skip
        try:
            page = browser.new_page()
            errors = []
            page.on("pageerror", lambda error: errors.append(str(error)))

            def serve(route):
                path = route.request.url.split("colontexture.test", 1)[1].split("?")[0]
                file = THREE / path[len("/three/") :] if path.startswith("/three/") else files.get(path)
                if file is None or not Path(file).is_file():
                    route.fulfill(status=404, body="")
                    return
                kinds = {".html": "text/html", ".js": "text/javascript", ".glb": "model/gltf-binary"}
                route.fulfill(status=200, body=Path(file).read_bytes(), content_type=kinds.get(Path(file).suffix))

            page.route("http://colontexture.test/**", serve)
            page.goto("http://colontexture.test/page.html", wait_until="load")
            page.wait_for_function("window.ready === true", timeout=30_000)
            for name, view in views.items():
                result = page.evaluate("([v, w, h]) => window.renderGlb('/model.glb', v, w, h)", [view, *SIZE])
                width, height = SIZE
                colour = np.array(result["colour"], np.uint8).reshape(height, width, 4)[::-1, :, :3]
                shading = np.array(result["shading"], np.uint8).reshape(height, width, 4)[::-1, :, :3]
                ids = np.array(result["ids"], np.float32).reshape(height, width, 4)[::-1]
                st = np.where(ids[..., 3:] > 0.5, ids[..., :2], np.nan)
                results[name] = {"colour": colour, "shading": shading, "st": st, "material": result["material"]}
        finally:
            browser.close()
    assert not errors, errors
    return results


def linear_luminance(colour: np.ndarray) -> np.ndarray:
    from ColonTextureLib.outputs.textures import srgb_to_linear

    return srgb_to_linear(colour / 255.0) @ np.array([0.2126, 0.7152, 0.0722])


def texture_luminance(texture: np.ndarray, st: np.ndarray) -> np.ndarray:
    """The texture's own linear luminance at each pixel's (s, t) (bilinear, repeating; NaN off the colon)."""
    image = linear_luminance(texture.astype(float))
    height, width = image.shape
    known = np.isfinite(st[..., 0])
    x = np.where(known, st[..., 0], 0.0) * width - 0.5
    y = np.where(known, st[..., 1], 0.0) * height - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    value = sum(
        image[np.mod(y0 + dy, height), np.mod(x0 + dx, width)] * (fx if dx else 1 - fx) * (fy if dy else 1 - fy)
        for dy in (0, 1) for dx in (0, 1)
    )  # fmt: skip
    return np.where(known, value, np.nan)


def band_ratios(luminance, expected, st, repeats: float, texel: float) -> dict[float, float]:
    """Per line of U, the mean luminance of a 2-texel band along it over that of the bands 0.1 away in U
    on either side (the smaller of the two ratios), off the tube's end caps. Each band's luminance is
    taken relative to ``expected`` (the texture's own luminance at its texels times the untextured
    material's shading there: a band is compared for how its texture shows, not for what the texture
    shows there or how the light falls), and the bands are compared at the same V (the same distance
    from the camera along the colon), ratios weighted by the band's pixels. Lines too few pixels show
    are left out."""
    u, v = np.mod(st[..., 0], 2.0), st[..., 1] / repeats
    bins = np.digitize(v, np.linspace(0.1, 0.9, 33))  # 1..32 on the body

    def sums(centre):
        inside = np.isfinite(u) & (bins >= 1) & (bins <= 32) & (np.abs(np.mod(u - centre + 1.0, 2.0) - 1.0) < texel)
        counts = np.bincount(bins[inside], minlength=34)
        shade = np.bincount(bins[inside], luminance[inside], 34) / np.maximum(
            np.bincount(bins[inside], expected[inside], 34), 1e-12
        )
        return counts, shade

    ratios = {}
    for line in LINES:
        (count, centre), sides = sums(line), [sums(line + offset) for offset in (-0.1, 0.1)]
        per_side = []
        for side_count, side in sides:
            shared = (count >= 3) & (side_count >= 3)
            if count[shared].sum() >= 40:
                per_side.append(np.average(centre[shared] / side[shared], weights=count[shared]))
        if len(per_side) == 2:
            ratios[line] = min(per_side)
    return ratios


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium on this machine (.ci/run installs Debian's chromium)")
@pytest.mark.skipif(not (THREE / "package.json").is_file(), reason=f"the three npm package is not in {THREE} "
                    "(bash scripts/setup installs it)")  # fmt: skip
def test_threejs_shows_the_default_glb_without_cut_or_lines(run_folder, tube_result):
    """three.js with GLTFLoader's materials as loaded: the colon fully textured, the cut and the strips'
    joins invisible, and the frame filled as the project's own renderer fills it."""
    from ColonTextureLib.io import read_polydata
    from ColonTextureLib.outputs.render import resources_dir
    from ColonTextureLib.outputs.textures import read_png

    tile = read_png(resources_dir() / "Textures" / "mucosa.png")
    glb = run_folder / "stock.glb"
    subprocess.run([str(EXECUTABLE), "export", str(run_folder), "--glb", str(glb)], check=True)
    surface, centreline = read_polydata(run_folder / "colon.vtp"), read_polydata(run_folder / "centreline.vtp")
    views = {name: project_camera(surface, centreline, name) for name in ("endoscopic", "outside")}
    rendered = three_render(glb, views)
    repeats = tube_result.report["texture_v_repeats"]
    texel = 1.0 / 512  # the tiled texture's texel in U (s = U, 512 texels per unit)
    for name, result in rendered.items():
        material = result["material"]
        assert material["type"] == "MeshStandardMaterial" and material["map"] and material["mapChannel"] == 0
        assert material["colorSpace"] == "srgb"
        drawn = np.isfinite(result["st"][..., 0])
        colon = result["colour"][drawn].astype(float)
        assert colon.mean() > 30 and (colon.sum(axis=1) < 15).mean() < 0.01, f"{name}: dark or untextured colon"
        expected = texture_luminance(tile, result["st"]) * linear_luminance(result["shading"])
        ratios = band_ratios(linear_luminance(result["colour"]), expected, result["st"], repeats, texel)
        assert 0.0 in ratios and len(ratios) >= 3, (name, ratios)  # the cut and most joins in sight
        print(f"\nthree.js {name}: band ratios " + ", ".join(f"U={k:.2f}: {r:.3f}" for k, r in ratios.items()))
        assert min(ratios.values()) >= 0.97, (name, ratios)
        ours = project_coverage(surface, centreline, name)
        overlap = (drawn & ours).sum() / max((drawn | ours).sum(), 1)
        print(f"three.js {name}: {drawn.mean():.3f} of the frame, the project's renderer {ours.mean():.3f}, "
              f"overlap {overlap:.3f}")  # fmt: skip
        assert overlap > 0.97, (name, drawn.mean(), ours.mean())
