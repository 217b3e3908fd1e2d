"""The extension's screenshots: the shared real colon textured through the module's MRML layer and
rendered by Slicer's own 3D-view displayable managers (slicer-core, off screen).

Writes ``docs/slicer_3d_outside.png`` (the colon from the front) and ``docs/slicer_3d_endoscopic.png``
(inside, from the centreline), which ``CMakeLists.txt`` names as ``EXTENSION_SCREENSHOTURLS``.

    .venv/bin/python scripts/slicer_screenshots.py [--shared ../shared]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "Testing" / "Python"))  # the harness's scene and Slicer 3D view

from PIL import Image  # noqa: E402
from slicer_harness import make_scene  # noqa: E402
from slicer_harness.view import View  # noqa: E402

from ColonTextureLib import mrml  # noqa: E402

SIZE = (1200, 900)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=REPO.parent / "shared")
    parser.add_argument("--out", type=Path, default=REPO / "docs")
    args = parser.parse_args()
    colon = args.shared / "data" / "gca-edin-00090"
    if not (colon / "mask.nrrd").is_file():
        print(f"error: the shared real colon is not at {colon}", file=sys.stderr)
        return 2
    scene, application_logic, logics = make_scene()
    volume = logics["Volumes"].AddArchetypeVolume(str(colon / "mask.nrrd"), "colon", 1)
    path = json.loads((colon / "path.json").read_text())
    reference, landmarks = np.asarray(path["points"], float), path["landmarks"]
    points = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "ColonPoints")
    for lps in (reference[0], reference[(landmarks["ICVc"] + landmarks["AO"]) // 2]):
        points.AddControlPoint(*(mrml.LPS_TO_RAS @ lps))
    outputs = mrml.texture_colon(scene, volume, points, texture="mucosa")
    view = View(scene, application_logic, size=SIZE)
    mrml.keep_shading(view.models)
    centreline = outputs["result"].centreline

    def outside(renderer) -> None:
        renderer.ResetCamera()
        camera = renderer.GetActiveCamera()
        centre = np.asarray(camera.GetFocalPoint())
        camera.SetPosition(*(centre + np.array([0.0, 1.0, 0.0]) * 0.9 * camera.GetDistance()))  # anterior (RAS +A)
        camera.SetViewUp(0.0, 0.0, 1.0)
        renderer.ResetCameraClippingRange()

    def endoscopic(renderer) -> None:
        point, heading, up = (row[0] for row in centreline.frame_at(0.3 * centreline.length))
        camera = renderer.GetActiveCamera()
        camera.SetPosition(*(mrml.LPS_TO_RAS @ point))
        camera.SetFocalPoint(*(mrml.LPS_TO_RAS @ (point + 20.0 * heading)))
        camera.SetViewUp(*(mrml.LPS_TO_RAS @ up))
        camera.SetViewAngle(80.0)
        camera.SetClippingRange(0.5, 500.0)  # inside the mesh: the walls are close

    args.out.mkdir(parents=True, exist_ok=True)
    for name, camera in (("slicer_3d_outside.png", outside), ("slicer_3d_endoscopic.png", endoscopic)):
        Image.fromarray(view.render(camera)).save(args.out / name)
        print(f"wrote {args.out / name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
