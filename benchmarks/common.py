"""Helpers shared by the benchmark scripts: run a case in a child process, report time and peak memory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

_REPORT = """
import resource, json as _json
print(_json.dumps({'peak_rss_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **RESULT}))
"""


# A CT phantom's segmentation, timed, and its result against the truth (the CT cases' shared lines):
# needs ``phantom`` and sets ``truth``, ``result``, ``seconds``, ``found``, ``lumen``, ``fluid``, ``hit``.
SEGMENTED_PHANTOM = """truth = phantom.truth
start = time.perf_counter()
result = segmentation.segment_colon(phantom.mask, phantom.geometry, rectum=truth['rectum_lps'],
                                    caecum=truth['caecum_lps'], position={position!r})
seconds = time.perf_counter() - start
found, lumen, fluid = result.mask > 0, truth['lumen_mask'] > 0, truth['fluid_mask'] > 0
hit = np.count_nonzero(found & lumen)"""


def segmentation_rows(case: str, argv: list[str], default: list, **fields) -> list[dict]:
    """Run a CT case (code with ``{position}``, ``{seed}``, ``{segmented}`` and ``fields``) for each
    ``position:seed`` in ``argv`` (or ``default``), each in its own process: one row a case."""
    cases = [(c.split(":")[0], int(c.split(":")[1])) for c in argv] or default
    rows = []
    for position, seed in cases:
        segmented = SEGMENTED_PHANTOM.format(position=position)
        result = run_child(case.format(position=position, seed=seed, segmented=segmented, **fields))
        rows.append({"case": f"{position} seed {seed}", **result})
        print(f"{position} seed {seed}: {result}", file=sys.stderr, flush=True)
    return rows


PIPELINE_CALL = "\nr = pipeline."  # the line of a case's code that runs the pipeline (its result: ``r``)


def timed(code: str) -> str:
    """A case's code with the pipeline call clocked: ``end_to_end_s`` is then set, the whole call's
    wall time (the stages, the report and its warnings), next to the report's stage timings."""
    if code.count(PIPELINE_CALL) != 1:
        msg = "a case's code must call the pipeline once, as r = pipeline.<function>(...)"
        raise ValueError(msg)
    start = "\nimport time as _time\n_pipeline_start = _time.perf_counter()" + PIPELINE_CALL
    return code.replace(PIPELINE_CALL, start) + "\nend_to_end_s = _time.perf_counter() - _pipeline_start\n"


def run_child(code: str, *, python: str | None = None, huge_pages: bool | None = None) -> dict:
    """Run ``code`` in a fresh Python (so peak memory is the case's own); it sets ``RESULT``, a dict.

    ``python``: another interpreter (a Slicer release's venv); the checkout is put first on its path.
    ``huge_pages``: start it as the ``colontexture`` command starts itself, with glibc's ``malloc``
    on transparent huge pages (:mod:`ColonTextureLib.memory`); default: on for this interpreter,
    off for another (Slicer starts its own process without it).
    """
    from ColonTextureLib.memory import huge_page_environment, without_huge_pages

    env = dict(os.environ) if python is None else {**os.environ, "PYTHONPATH": str(REPO)}
    if huge_pages is None:
        huge_pages = python is None
    if huge_pages:
        env = huge_page_environment(env) or env
    else:
        env = without_huge_pages(env)
    command = [python or sys.executable, "-c", code + _REPORT]
    completed = subprocess.run(command, capture_output=True, text=True, cwd=REPO, env=env)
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


DOCS = REPO / "docs" / "performance.md"
DOCS_SWITCH = "COLONTEXTURE_BENCHMARK_DOCS"  # set (to 1) to write the tables into the performance page


def publish(name: str, text: str, page: Path = DOCS) -> None:
    """Print a benchmark's table; with ``COLONTEXTURE_BENCHMARK_DOCS=1``, also write it into the
    performance page between ``<!-- NAME table -->`` and ``<!-- /NAME table -->`` (the page quotes what
    the scripts print, never numbers typed by hand)."""
    print(text)
    if os.environ.get(DOCS_SWITCH):
        write_block(page, name, text)
        print(f"(written into {page.relative_to(REPO) if page.is_relative_to(REPO) else page})")


def write_block(page: Path, name: str, text: str) -> None:
    """Replace the block ``NAME`` of ``page`` (between its start and end markers) with ``text``."""
    start, end = f"<!-- {name} table -->", f"<!-- /{name} table -->"
    content = page.read_text()
    if content.count(start) != 1 or content.count(end) != 1 or content.index(start) > content.index(end):
        msg = f"{page} has no single block {start} ... {end}"
        raise ValueError(msg)
    before, rest = content.split(start, 1)
    _, after = rest.split(end, 1)
    page.write_text(f"{before}{start}\n\n{text.strip()}\n\n{end}{after}")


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


def real_colon_resampled(spacing_mm: float) -> Path:
    """The shared colon mask resampled to ``spacing_mm`` isotropic, cached in the temp folder.

    The mask's signed distance map is interpolated linearly and cut at 0, so the finer lumen follows the
    voxel surface's smooth interpolation instead of repeating its staircase (7.1 M lumen voxels at
    0.4 mm: about the size of a real insufflated colon on a fine scan).
    """
    import SimpleITK as sitk

    target = Path(tempfile.gettempdir()) / f"colontexture-benchmark-real-colon-{spacing_mm:g}mm.nrrd"
    if target.is_file():
        return target
    mask = sitk.ReadImage(str(SHARED / "data" / "gca-edin-00090" / "mask.nrrd")) != 0
    distance = sitk.SignedMaurerDistanceMap(mask, insideIsPositive=False, squaredDistance=False, useImageSpacing=True)
    size = [round(n * s / spacing_mm) for n, s in zip(mask.GetSize(), mask.GetSpacing())]
    origin = mask.TransformContinuousIndexToPhysicalPoint([-0.5 + 0.5 * spacing_mm / s for s in mask.GetSpacing()])
    resampled = sitk.Resample(
        sitk.Cast(distance, sitk.sitkFloat32), size, sitk.Transform(), sitk.sitkLinear, origin,
        [spacing_mm] * 3, mask.GetDirection(), 1e3, sitk.sitkFloat32,
    )  # fmt: skip
    lumen = sitk.Cast(resampled < 0, sitk.sitkUInt8)
    partial = target.with_suffix(".partial.nrrd")
    sitk.WriteImage(lumen, str(partial), useCompression=True)
    partial.replace(target)
    return target
