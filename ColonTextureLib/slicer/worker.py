"""The Slicer module's computation, run in a child process of Slicer's own Python (``PythonSlicer``).

``python -m ColonTextureLib.slicer.worker JOB.json`` runs one case into a run folder (what
``colontexture run`` writes) and reports on standard output, one JSON object a line:
``{"stage": NAME, "fraction": F}`` as the stages go, then ``{"done": FOLDER}`` or
``{"error": MESSAGE}`` (exit status 2 for input the user can fix). The module reads the folder back
into the scene on Slicer's main thread (:mod:`ColonTextureLib.slicer.background`), so the GUI keeps
running while the pipeline computes, and Cancel ends the process.

The job file holds ``input`` (an image file), ``mode`` (``"mask"`` or ``"ct"``), ``rectum``,
``caecum``, ``seeds`` (LPS mm), ``position``, ``parameters`` and ``segmentation_parameters`` (field
dicts), ``name``, ``bake`` and ``texel_mm`` (the normal map), and ``out`` (the run folder).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

__all__ = ["main"]


def _say(**message) -> None:
    print(json.dumps(message), flush=True)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    from ..errors import InputError  # (loaded in the child only, like the rest below)
    from ..outputs.normal_map import BakeOptions  # (the library loads in the child process)
    from ..parameters import Parameters, SegmentationParameters  # (the child's)
    from ..request import CaseRequest  # (the child's)
    from ..runner import run_to_folder  # (the child's: the whole pipeline)

    job = json.loads(Path(argv[0]).read_text())
    request = CaseRequest(
        job["input"],
        mode=job["mode"],
        rectum=job.get("rectum"),
        caecum=job.get("caecum"),
        seeds=job.get("seeds") or (),
        position=job.get("position"),
        parameters=Parameters.from_dict(job.get("parameters") or {}),
        segmentation_parameters=SegmentationParameters(**(job.get("segmentation_parameters") or {})),
        node=job.get("name"),
        progress=lambda stage, fraction: _say(stage=stage, fraction=float(fraction)),
    )
    bake = None
    if job.get("bake"):
        bake = BakeOptions() if job.get("texel_mm") is None else BakeOptions(texel_mm=float(job["texel_mm"]))
    try:
        run_to_folder(request, job["out"], bake=bake)
    except InputError as error:
        _say(error=str(error))
        return 2
    _say(done=job["out"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
