"""Helpers shared by the benchmark scripts: run a case in a child process, report time and peak memory."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

_REPORT = """
import resource, json as _json
print(_json.dumps({'peak_rss_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **RESULT}))
"""


def run_child(code: str) -> dict:
    """Run ``code`` in a fresh Python (so peak memory is the case's own); it sets ``RESULT``, a dict."""
    completed = subprocess.run([sys.executable, "-c", code + _REPORT], capture_output=True, text=True, cwd=REPO)
    if completed.returncode != 0:
        raise RuntimeError(completed.stderr[-3000:])
    return json.loads(completed.stdout.strip().splitlines()[-1])


def table(rows: list[dict], columns: list[tuple[str, str]]) -> str:
    """A Markdown table of ``rows`` with ``(key, heading)`` columns."""
    lines = ["| " + " | ".join(h for _, h in columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = []
        for key, _ in columns:
            value = row.get(key, "")
            cells.append(f"{value:.2f}" if isinstance(value, float) else str(value))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def phantom_and_real_results(*, torus: bool = False):
    """``(name, pipeline result)`` for the curved tube (0.7 x 0.7 x 1.0 mm), optionally the torus, and the
    real colon mask when ../shared is present (run in this process)."""
    import json

    import numpy as np

    from ColonTextureLib import io, pipeline
    from ColonTextureLib.synthetic import phantoms

    tube = phantoms.tube_phantom(spacing=(0.7, 0.7, 1.0))
    truth = tube.truth
    yield (
        "tube",
        pipeline.texture_mask(tube.mask, tube.geometry, rectum=truth["rectum_lps"], caecum=truth["caecum_lps"]),
    )
    if torus:
        loop = phantoms.torus_phantom(spacing=(0.7, 0.7, 1.0))
        yield "torus", pipeline.texture_mask(loop.mask, loop.geometry, closed=True)
    folder = SHARED / "data" / "gca-edin-00090"
    if not (folder / "mask.nrrd").is_file():
        print("skipping the real colon: ../shared is absent")
        return
    path = json.loads((folder / "path.json").read_text())
    points, landmarks = np.asarray(path["points"]), path["landmarks"]
    mask, geometry = io.image_to_array(io.read_image(folder / "mask.nrrd"))
    caecum = points[(landmarks["ICVc"] + landmarks["AO"]) // 2]
    yield "real colon", pipeline.texture_mask(mask, geometry, rectum=points[0], caecum=caecum)
