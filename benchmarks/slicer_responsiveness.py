"""The Slicer panel while it textures the shared real colon: the longest stall of the main thread, and Cancel.

Drives ``ColonTexture/ColonTexture.py`` in the test suite's Slicer-like harness (Slicer 5.12's own
Python layers over slicer-core's MRML, ``Testing/Python/slicer_harness``): Apply on the shared real
colon given as a segmentation, with the event loop turning every 10 ms as Slicer's does while the
user waits, and the longest time one turn kept the main thread (the GUI's worst stall; the goal is
0.2 s); then Apply again and Cancel during the centreline: how long from the press to the panel
being ready again, the scene as it was (the goal is 1 s).

    .venv/bin/python benchmarks/slicer_responsiveness.py
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
from common import REPO, SHARED, publish, table

sys.path.insert(0, str(REPO / "Testing" / "Python"))

import slicer
import vtk
from slicer_harness import SlicerApplication, qt

COLON = SHARED / "data" / "gca-edin-00090"


def _inputs(app):
    labelmap = app.logics["Volumes"].AddArchetypeVolume(str(COLON / "mask.nrrd"), "colon labels", 1)
    segmentation = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLSegmentationNode", "Segmentation")
    slicer.vtkSlicerSegmentationsModuleLogic.ImportLabelmapToSegmentationNode(labelmap, segmentation)
    slicer.mrmlScene.RemoveNode(labelmap)
    path = json.loads((COLON / "path.json").read_text())
    reference, landmarks = np.asarray(path["points"], float), path["landmarks"]
    points = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "ColonPoints")
    for lps in (reference[0], reference[(landmarks["ICVc"] + landmarks["AO"]) // 2]):
        points.AddControlPoint(vtk.vtkVector3d(-lps[0], -lps[1], lps[2]))
    return segmentation, points


def main() -> int:
    if not (COLON / "mask.nrrd").is_file():
        print(f"error: the shared real colon is not at {COLON}", file=sys.stderr)
        return 2
    rows = []
    with SlicerApplication("5.12.0", SHARED / "slicer-python") as app:
        app.load_module(REPO / "ColonTexture" / "ColonTexture.py")
        app.startup_completed()
        widget = app.open_module("ColonTexture")
        segmentation, points = _inputs(app)
        widget.ui.inputSelector.setCurrentNode(segmentation)
        widget.ui.pointsSelector.setCurrentNode(points)
        start = time.perf_counter()
        widget.ui.applyButton.click()
        clicked = time.perf_counter() - start
        longest = app.app.run_until(lambda: not widget._running)
        rows.append({"what": "Apply, the shared real colon as a segmentation", "seconds": time.perf_counter() - start,
                     "longest": max(longest, clicked), "status": widget.ui.statusLabel.text.split(":")[0]})  # fmt: skip
        before = slicer.mrmlScene.GetNumberOfNodes()
        pressed = {}

        def press_cancel() -> None:
            for dialog in qt.QProgressDialog.opened:
                if "centreline" in dialog.labelText and not dialog.wasCanceled:
                    dialog.cancel()
                    pressed["at"] = time.perf_counter()

        app.app.process_events_hooks.append(press_cancel)
        start = time.perf_counter()
        widget.ui.applyButton.click()
        longest = app.app.run_until(lambda: not widget._running)
        rows.append({"what": "Apply, Cancel during the centreline", "seconds": time.perf_counter() - start,
                     "longest": longest, "cancel": time.perf_counter() - pressed.get("at", np.nan),
                     "status": widget.ui.statusLabel.text.split(";")[0],
                     "scene": "as it was" if slicer.mrmlScene.GetNumberOfNodes() == before else "changed"})  # fmt: skip
    columns = [("what", "what"), ("seconds", "seconds"), ("longest", "longest main-thread turn s"),
               ("cancel", "Cancel to ready s"), ("status", "status"), ("scene", "scene after")]  # fmt: skip
    publish("slicer responsiveness", table(rows, columns))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
