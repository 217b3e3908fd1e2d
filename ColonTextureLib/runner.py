"""One case into a run folder: what ``colontexture run``, ``batch`` and ``demo`` do after the pipeline.

:func:`run_to_folder` runs a :class:`~ColonTextureLib.request.CaseRequest` and writes ``colon.vtp``,
``centreline.vtp`` (and ``segmentation.nrrd`` for CT input, the QC page on request) into the
folder atomically, ``report.json`` last, naming every file it wrote with its checksum.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from .arrays import fill_holes
from .errors import CancelledError, InputError
from .evaluation.qc import QC_CT_FILES, QC_FILES, write_qc_report
from .files import input_sha256
from .io import read_polydata, write_polydata
from .outputs.normal_map import NORMAL_MAP_NAME, BakeOptions, atlas_size, bake_for_surface, write_normal_map
from .report import Report
from .request import CaseRequest, load
from .runfolder import (
    CT_FILES,
    RUN_FILES,
    RunFolder,
    atomic_output_dir,
    check_targets,
    folder_lock,
    prepare_output_folder,
    previous_outputs,
    replay_repairs,
)

__all__ = ["bake_run_folder", "run_to_folder", "write_run"]


def write_run(
    result, folder: Path, *, report_html: bool = False, extra: dict[str, Path] | None = None, case: str | None = None
) -> Report:
    """Write a pipeline result's files into ``folder``, then ``report.json`` naming them; returns that report.

    ``extra`` names files the caller already wrote into ``folder`` (the demo's scan and images);
    ``case`` the name the QC page gives the case (default: the folder's).
    """
    files = dict(extra or {})
    files["colon.vtp"] = write_polydata(result.surface, folder / "colon.vtp")
    files["centreline.vtp"] = write_polydata(result.centreline_polydata, folder / "centreline.vtp")
    if result.segmentation is not None:
        path = folder / "segmentation.nrrd"
        sitk.WriteImage(result.segmentation_geometry.to_sitk(result.segmentation.astype(np.uint8)), str(path), True)
        files[path.name] = path
    if result.normal_map is not None:
        files[NORMAL_MAP_NAME] = write_normal_map(result.normal_map, folder / NORMAL_MAP_NAME)
    if report_html:
        for path in write_qc_report(
            folder, report=result.report, lumen=result.lumen, lumen_geometry=result.lumen_geometry, case=case
        ):
            files[path.name] = path
    report = result.report.with_outputs(files, by="run", base=folder)
    report.write(folder)
    return report


def run_to_folder(request: CaseRequest, out_dir: str | os.PathLike, *, report_html: bool = False, bake=None) -> Report:
    """Texture one case and write its outputs; returns the report written.

    Parameters
    ----------
    request
        The case (its ``input`` a file, DICOM folder or image).
    out_dir
        Output folder (created, or its output set replaced, only when everything succeeded: the
        files of the previous set that this run does not write again are removed, every other
        file is kept).
    report_html
        Also write the visual QC report.
    bake
        :class:`~ColonTextureLib.outputs.normal_map.BakeOptions`: also bake ``normal_map.png``.

    Raises
    ------
    InputError
        For input the user can fix; nothing is written then.
    """
    from .pipeline import run  # (looked up at each call: tests stand in for pipeline.run)

    if not isinstance(request, CaseRequest):
        msg = (
            "run_to_folder() takes a CaseRequest, e.g. run_to_folder(CaseRequest('colon.nrrd', mode='mask'), 'out'), "
            f"got {type(request).__name__}"
        )
        raise TypeError(msg)

    from_ct = request.mode != "mask"
    extra = (CT_FILES if from_ct else ()) + (QC_FILES if report_html else ())
    extra += QC_CT_FILES if from_ct and report_html else ()
    extra += ("normal_map.png",) if bake is not None else ()
    out_dir = prepare_output_folder(out_dir, [*RUN_FILES, *extra])
    result = run(request, bake=bake)
    with atomic_output_dir(out_dir, previous=previous_outputs) as staging:
        report = write_run(result, staging, report_html=report_html, case=Path(out_dir).name)
        if request.cancel is not None and request.cancel():  # (asked while writing: keep the old set)
            msg = "cancelled"
            raise CancelledError(msg)
        return report


def _run_lumen(folder: Path, report: Report):
    """The lumen a run folder's mesh was made from, read again: a CT run's ``segmentation.nrrd``, else
    the mask file its report names (checked against the recorded sha256), label, ROI and hole filling
    as the run had them: ``(lumen, geometry, source)``."""
    request = report.request or {}
    if report.input.mode == "ct":
        path = folder / "segmentation.nrrd"
        label = None
        if not path.is_file():
            msg = f"'{folder}' has no segmentation.nrrd, which baking a CT run needs; run 'colontexture run' again"
            raise InputError(msg)
    else:
        path = Path(report.input.path or "")
        label = request.get("label")
        if not report.input.path or not path.is_file():
            msg = (
                f"the run's input mask '{report.input.path}' is not there any more; bake with "
                "'colontexture run ... --bake-normal-map' instead"
            )
            raise InputError(msg)
        if report.input.sha256 and input_sha256(path) != report.input.sha256:
            msg = f"'{path}' changed since the run (its sha256 differs); run 'colontexture run' again"
            raise InputError(msg)
    case = load(CaseRequest(str(path), mode="mask", roi=request.get("roi") if report.input.mode != "ct" else None))
    lumen = case.array != 0 if label is None else case.array == label
    if (report.parameters or {}).get("fill_holes", True):
        lumen = fill_holes(lumen)
    lumen = replay_repairs(np.ascontiguousarray(lumen), report)  # (the strands filled, the pinholes and contacts cut)
    return lumen, case.geometry, f"'{path.name}'"


def bake_run_folder(folder: str | os.PathLike, options=None) -> Path:
    """``colontexture bake DIR``: bake a run folder's normal map into ``DIR/normal_map.png``.

    ``options`` is a :class:`~ColonTextureLib.outputs.normal_map.BakeOptions` (its defaults if None).

    The lumen is read again (:func:`_run_lumen`); ``report.json`` gains ``normal_map`` and names the
    file among its outputs, under the lock a run's install holds. Returns the PNG's path.

    Raises
    ------
    InputError
        When the folder holds no complete run, the run's input is gone or changed, or the atlas
        would exceed ``options.max_size``; nothing is written then.
    """
    options = options or BakeOptions()
    folder = Path(folder)
    report = RunFolder(folder).report
    check_targets(folder, [NORMAL_MAP_NAME])  # a normal_map.png this tool did not write stays
    surface = read_polydata(folder / "colon.vtp")
    atlas_size(surface, options.texel_mm, int(options.max_size))  # refuse before reading anything big
    lumen, geometry, source = _run_lumen(folder, report)
    baked = bake_for_surface(surface, lumen, geometry, options, source=source)
    path = write_normal_map(baked, folder / NORMAL_MAP_NAME)
    with folder_lock(folder):
        current = Report.read(folder)
        current = dataclasses.replace(current, normal_map={**baked.record, "by": "bake"})
        current.with_outputs({NORMAL_MAP_NAME: path}, by="bake", base=folder).write(folder)
    return path
