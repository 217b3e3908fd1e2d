"""One case into a run folder: what ``colontexture run``, ``batch`` and ``demo`` do after the pipeline.

:func:`run_to_folder` runs a :class:`~ColonTextureLib.request.CaseRequest` and writes ``colon.vtp``,
``centreline.vtp`` (and ``segmentation.nrrd`` for CT input, the QC page on request) into the
folder atomically, ``report.json`` last, naming every file it wrote with its checksum.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import InputError
from .report import REPORT_NAME, Report
from .request import CaseRequest

__all__ = ["RUN_FILES", "check_targets", "run_to_folder", "write_run"]

RUN_FILES = ("colon.vtp", "centreline.vtp", REPORT_NAME)  # every run writes these
CT_FILES = ("segmentation.nrrd",)
VERSION_1_FILES = (*RUN_FILES, *CT_FILES)  # what a run wrote before reports named their outputs


def check_targets(out_dir: str | os.PathLike, names) -> None:
    """Refuse to replace anything in ``out_dir`` that this tool did not write.

    A target taken by a folder, or by a file that the folder's ``report.json`` does not name as
    one of the tool's outputs, stops the run before any work (the user's files stay as they are).

    Raises
    ------
    InputError
        Naming the file or folder in the way.
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return
    try:
        report = Report.read(out_dir)
        owned = {REPORT_NAME, *report.outputs, *(VERSION_1_FILES if report.report_version < 2 else ())}
    except InputError:
        owned = set()
    for name in names:
        target = out_dir / name
        if target.is_dir() and not target.is_symlink():
            msg = f"'{target}' is a folder, where the run would write its {name}; move it or choose another --out"
            raise InputError(msg)
        if (target.exists() or target.is_symlink()) and name not in owned:
            msg = (
                f"'{target}' exists and was not written by colontexture (no report.json in '{out_dir}' names it); "
                "move it or choose another --out"
            )
            raise InputError(msg)


def write_run(result, folder: Path, *, report_html: bool = False, extra: dict[str, Path] | None = None) -> Report:
    """Write a pipeline result's files into ``folder``, then ``report.json`` naming them; returns that report.

    ``extra`` names files the caller already wrote into ``folder`` (the demo's scan and images).
    """
    from .io import write_polydata

    files = dict(extra or {})
    files["colon.vtp"] = write_polydata(result.surface, folder / "colon.vtp")
    files["centreline.vtp"] = write_polydata(result.centreline_polydata, folder / "centreline.vtp")
    if result.segmentation is not None:
        import SimpleITK as sitk

        path = folder / "segmentation.nrrd"
        sitk.WriteImage(result.segmentation_geometry.to_sitk(result.segmentation.astype(np.uint8)), str(path), True)
        files[path.name] = path
    if report_html:
        from .evaluation.qc import write_qc_report

        for path in write_qc_report(
            folder, report=result.report, lumen=result.lumen, lumen_geometry=result.lumen_geometry
        ):
            files[path.name] = path
    report = result.report.with_outputs(files, by="run", base=folder)
    report.write(folder)
    return report


def run_to_folder(request: CaseRequest, out_dir: str | os.PathLike, *, report_html: bool = False) -> Report:
    """Texture one case and write its outputs; returns the report written.

    Parameters
    ----------
    request
        The case (its ``input`` a file, DICOM folder or image).
    out_dir
        Output folder (created, or its outputs replaced, only when everything succeeded).
    report_html
        Also write the visual QC report.

    Raises
    ------
    InputError
        For input the user can fix; nothing is written then.
    """
    from .io import atomic_output_dir
    from .pipeline import run

    if not isinstance(request, CaseRequest):
        msg = (
            "run_to_folder() takes a CaseRequest, e.g. run_to_folder(CaseRequest('colon.nrrd', mode='mask'), 'out'), "
            f"got {type(request).__name__}"
        )
        raise TypeError(msg)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        msg = f"--out '{out_dir}' exists and is not a folder"
        raise InputError(msg)
    from .evaluation.qc import QC_FILES

    extra = (CT_FILES if request.mode != "mask" else ()) + (QC_FILES if report_html else ())
    check_targets(out_dir, [*RUN_FILES, *extra])
    result = run(request)
    with atomic_output_dir(out_dir) as staging:
        return write_run(result, staging, report_html=report_html)
