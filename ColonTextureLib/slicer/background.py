"""A run of the pipeline outside Slicer's main thread: a child process of Slicer's own Python.

:class:`BackgroundRun` writes the input (the volume or segment, in LPS) and a job file to a
temporary folder, starts :mod:`ColonTextureLib.slicer.worker` in ``PythonSlicer`` and collects its
progress lines on a reader thread; the module polls it from a timer on the main thread, which
is the only thread that touches the scene (:func:`run_result` reads the finished run folder back,
then :func:`~ColonTextureLib.slicer.texturing.add_results` fills the nodes). Cancel ends the child
at once; closing the module or Slicer ends it too; the temporary folder goes with the run.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import types
from pathlib import Path

import numpy as np

from ..errors import InputError
from .coordinates import input_to_image, markups_points_lps

__all__ = ["BackgroundRun", "python_slicer", "run_result"]

CANCEL_GRACE_S = 0.5  # after SIGTERM, the child is killed if it is still running this much later


def python_slicer() -> str:
    """Slicer's own Python executable (``PythonSlicer``): on the PATH Slicer sets, else beside its Python."""
    found = shutil.which("PythonSlicer")
    beside = Path(sys.executable).with_name("PythonSlicer")
    if found:
        return found
    if beside.is_file():
        return str(beside)
    msg = "PythonSlicer (Slicer's own Python) was not found on the PATH or beside this Python"
    raise InputError(msg)


def _library_path() -> str:
    """Where this library is imported from, for the child's ``PYTHONPATH`` (a checkout, an extension)."""
    return str(Path(__file__).resolve().parents[2])


class BackgroundRun:
    """One case computed by a child process; the main thread polls it (nothing here touches the scene)."""

    def __init__(self, input_node, points_node, job: dict) -> None:
        array, geometry, mode = input_to_image(input_node, job.pop("segment_id", None))
        points = markups_points_lps(points_node)
        self.input_node = input_node  # (read on the main thread only: the results' names and reference)
        self.folder = Path(tempfile.mkdtemp(prefix="ColonTexture-run-"))
        self.out = self.folder / "run"
        self.events: queue.Queue = queue.Queue()
        self.process: subprocess.Popen | None = None
        self.returncode: int | None = None
        self.cancelled = False
        self.job = {
            **job,
            "input": str(self.folder / "input.nrrd"),
            "mode": mode,
            "rectum": list(map(float, points[0])) if len(points) > 0 else None,
            "caecum": list(map(float, points[1])) if len(points) > 1 else None,
            "seeds": [list(map(float, p)) for p in points[2:]] if mode == "ct" else [],
            "name": input_node.GetName(),
            "out": str(self.out),
        }
        self._image = (array, geometry)
        self._thread = threading.Thread(target=self._work, name="colontexture-background", daemon=True)

    def start(self) -> BackgroundRun:
        self._thread.start()
        return self

    def _work(self) -> None:
        """On the reader thread: write the input, start the child, pass its lines on; then its status."""
        import SimpleITK as sitk  # (on the reader thread only: Slicer's start-up stays light)

        try:
            array, geometry = self._image
            self._image = None
            sitk.WriteImage(geometry.to_sitk(array), self.job["input"], True)
            (self.folder / "job.json").write_text(json.dumps(self.job))
            environment = {
                **os.environ,
                "PYTHONPATH": os.pathsep.join([_library_path(), os.environ.get("PYTHONPATH", "")]),
            }
            self.process = subprocess.Popen(
                [python_slicer(), "-m", "ColonTextureLib.slicer.worker", str(self.folder / "job.json")],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=environment,
            )
            for line in self.process.stdout:
                try:
                    self.events.put(json.loads(line))
                except json.JSONDecodeError:
                    continue  # (a library's own print)
            stderr = self.process.stderr.read()
            self.returncode = self.process.wait()
            if self.returncode not in (0, 2) and self.returncode > 0:
                lines = [line for line in stderr.strip().splitlines() if line.strip()]
                self.events.put(
                    {"error": lines[-1] if lines else f"the computation ended with status {self.returncode}"}
                )
        except Exception as error:  # (a failure to start is the run's error, shown by the module)
            self.events.put({"error": str(error).splitlines()[0] if str(error) else type(error).__name__})
            self.returncode = -1
        finally:
            self.events.put({"finished": True})

    def poll(self) -> list[dict]:
        """What the child said since the last poll (never waits)."""
        said = []
        while True:
            try:
                said.append(self.events.get_nowait())
            except queue.Empty:
                return said

    def cancel(self) -> None:
        """End the child now, without waiting on the main thread: SIGTERM, then SIGKILL after a short grace."""
        self.cancelled = True
        process = self.process
        if process is not None and process.poll() is None:
            process.terminate()
            threading.Thread(target=self._kill_after_grace, args=(process,), daemon=True).start()

    @staticmethod
    def _kill_after_grace(process: subprocess.Popen) -> None:
        try:
            process.wait(CANCEL_GRACE_S)
        except subprocess.TimeoutExpired:
            process.kill()

    def close(self) -> None:
        """Cancel if running, then remove the temporary folder (off the main thread)."""
        self.cancel()
        threading.Thread(target=self._remove, daemon=True).start()

    def _remove(self) -> None:
        self._thread.join(timeout=10.0)
        shutil.rmtree(self.folder, ignore_errors=True)


def run_result(folder) -> types.SimpleNamespace:
    """A finished run folder read back as the parts of a pipeline result that the scene keeps."""
    from ..io import image_to_array, read_image  # (SimpleITK: when a run ends)
    from ..outputs.normal_map import NormalMap  # (SciPy: when a run ends)
    from ..runfolder import RunFolder  # (when a run ends)

    run = RunFolder(folder)
    report = run.report  # (a complete run: every file its report names, as it names it)
    normal_map = None
    if report.normal_map is not None:
        normals = run.normal_map()
        every = np.ones(normals.shape[:2], bool)  # (which texels a ray hit is in the record, not in the PNG)
        normal_map = NormalMap(normals, every, every, report.normal_map)
    segmentation = geometry = None
    if (run.path / "segmentation.nrrd").is_file():
        segmentation, geometry = image_to_array(read_image(run.path / "segmentation.nrrd"))
    return types.SimpleNamespace(
        surface=run.surface(),
        centreline_polydata=run.centreline("which the centreline curve is made from"),
        normal_map=normal_map,
        report=report,
        segmentation=segmentation,
        segmentation_geometry=geometry,
    )
