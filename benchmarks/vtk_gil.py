"""Does this VTK release the GIL while a filter runs? (Why the surface thread is used only from VTK 9.3.)

A quadric decimation runs in a thread while the main thread keeps asking for short NumPy turns;
where VTK holds the GIL the main thread gets almost none until the filter ends (Slicer 5.8's VTK
9.2: one turn in the whole decimation), where it releases it, thousands.

    .venv/bin/python benchmarks/vtk_gil.py
    ~/.cache/colontexture-slicer/slicer-5.8-*/bin/python benchmarks/vtk_gil.py   # a Slicer release's venv
"""

from __future__ import annotations

import threading
import time

import numpy as np
import vtk

SPHERE_RESOLUTION = 700  # about 1 M triangles: a few seconds of decimation


def main() -> None:
    sphere = vtk.vtkSphereSource()
    sphere.SetThetaResolution(SPHERE_RESOLUTION)
    sphere.SetPhiResolution(SPHERE_RESOLUTION)
    sphere.Update()
    surface = sphere.GetOutput()

    def decimate() -> None:
        decimation = vtk.vtkQuadricDecimation()
        decimation.SetInputData(surface)
        decimation.SetTargetReduction(0.75)
        decimation.Update()

    thread = threading.Thread(target=decimate)
    start = time.perf_counter()
    thread.start()
    turns = 0
    while thread.is_alive():
        np.ones(1000).sum()
        turns += 1
        time.sleep(0.001)
    seconds = time.perf_counter() - start
    version = vtk.vtkVersion.GetVTKVersion()
    print("| VTK | decimation s | main-thread turns | turns per s |\n|---|---|---|---|")
    print(f"| {version} | {seconds:.2f} | {turns} | {turns / seconds:.0f} |")


if __name__ == "__main__":
    main()
