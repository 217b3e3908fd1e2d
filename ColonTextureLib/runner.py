"""One case into a run folder: what ``colontexture run``, ``batch`` and ``demo`` do after the pipeline.

:func:`run_to_folder` runs a :class:`~ColonTextureLib.request.CaseRequest` and writes ``colon.vtp``,
``centreline.vtp`` (and ``segmentation.nrrd`` for CT input, the QC page on request) into the
folder atomically, ``report.json`` last, naming every file it wrote with its checksum.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import CancelledError, InputError
from .report import REPORT_NAME, Report
from .request import CaseRequest

__all__ = [
    "RUN_FILES",
    "check_targets",
    "prepare_output_folder",
    "previous_outputs",
    "read_complete_run",
    "record_outputs",
    "run_to_folder",
    "write_run",
]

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
    owned = {REPORT_NAME, *previous_outputs(out_dir, check=False)}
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


def prepare_output_folder(out_dir: str | os.PathLike, names) -> Path:
    """Everything checked about ``out_dir`` before a run computes (its absolute path).

    The folder must be writable with names that fit (:func:`~ColonTextureLib.io.check_output_folder`);
    what killed runs left there is cleaned up (:func:`~ColonTextureLib.io.recover_output_dir`); and
    no target ``names`` may be taken by something the tool did not write (:func:`check_targets`).
    """
    from .io import check_output_folder, recover_output_dir

    out_dir = check_output_folder(out_dir)
    recover_output_dir(out_dir)
    check_targets(out_dir, names)
    return out_dir


def previous_outputs(out_dir: str | os.PathLike, *, check: bool = True) -> dict[str, str | None]:
    """The output set a run in ``out_dir`` recorded: ``{name inside out_dir: sha256 or None}``.

    From ``out_dir/report.json`` (a version-1 report, which named no outputs, owns the files every
    run then wrote); files written outside ``out_dir`` are not part of it. With ``check`` the
    recorded checksums are returned (a file changed since is then not the tool's to remove).
    """
    out_dir = Path(out_dir)
    try:
        report = Report.read(out_dir)
    except InputError:
        return {}
    if report.report_version < 2:
        return dict.fromkeys(name for name in VERSION_1_FILES if name != REPORT_NAME)
    owned = {}
    for name, record in report.outputs.items():
        relative = Path(name)
        if relative.is_absolute() or ".." in relative.parts:
            continue
        owned[name] = record.get("sha256") if check and isinstance(record, dict) else None
    return owned


SET_WRITERS = ("run", "slicer")  # the commands that write a whole set (later ones only add files)


def read_complete_run(folder: str | os.PathLike) -> Report:
    """The report of a complete run folder; a folder whose set is incomplete reads as absent.

    Complete: ``report.json`` reads, and the set's data files it names (``colon.vtp``,
    ``centreline.vtp``, ``segmentation.nrrd``, written by ``run`` or the Slicer export; the QC page
    can be made again) are there with the recorded size and sha256 (``run`` writes ``report.json``
    last, so a run cut short never names a set it did not finish). Stale staging folders of killed
    runs are cleaned up (or finished) first, where the folder is writable.

    Raises
    ------
    InputError
        When the folder holds no complete run, saying what is wrong.
    """
    from .io import input_sha256, recover_output_dir

    folder = Path(folder)
    if not (folder / "colon.vtp").is_file():
        msg = f"'{folder}' has no colon.vtp; give a folder written by 'colontexture run'"
        raise InputError(msg)
    recover_output_dir(folder)
    report = Report.read(folder)
    own = {  # (none in a version-1 report, or one written by hand with the API: nothing to check against)
        name: record
        for name, record in report.outputs.items()
        if isinstance(record, dict) and record.get("by") in SET_WRITERS and name in VERSION_1_FILES
    }
    for name, record in own.items():
        path = folder / name
        if not (
            path.is_file() and path.stat().st_size == record.get("bytes") and input_sha256(path) == record.get("sha256")
        ):
            msg = (
                f"'{folder}' holds an incomplete run: {name} is missing or not the file its report.json names "
                "(an interrupted or changed run); run 'colontexture run' again"
            )
            raise InputError(msg)
    return report


def record_outputs(folder: str | os.PathLike, files: dict, *, by: str) -> Report | None:
    """Name ``files`` (``{name: path}``) that a later command (``export``, ``report``) wrote in a run
    folder's ``report.json``; returns the report written.

    Holds the lock a run's install holds (a ``flock`` on the folder), and reads the report under
    it, so a run installing its set meanwhile is neither mixed with nor undone. A folder without a
    ``report.json``, or with a version-1 report (which named no outputs), is left as it is (None).
    """
    from .io import folder_lock

    folder = Path(folder)
    if not (folder / REPORT_NAME).is_file():
        return None
    with folder_lock(folder):
        report = Report.read(folder)
        if report.report_version < 2:
            return None
        report = report.with_outputs(files, by=by, base=folder)
        report.write(folder)
    return report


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
    if result.normal_map is not None:
        from .outputs.normal_map import NORMAL_MAP_NAME, write_normal_map

        files[NORMAL_MAP_NAME] = write_normal_map(result.normal_map, folder / NORMAL_MAP_NAME)
    if report_html:
        from .evaluation.qc import write_qc_report

        for path in write_qc_report(
            folder, report=result.report, lumen=result.lumen, lumen_geometry=result.lumen_geometry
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
    from .io import atomic_output_dir
    from .pipeline import run

    if not isinstance(request, CaseRequest):
        msg = (
            "run_to_folder() takes a CaseRequest, e.g. run_to_folder(CaseRequest('colon.nrrd', mode='mask'), 'out'), "
            f"got {type(request).__name__}"
        )
        raise TypeError(msg)
    from .evaluation.qc import QC_CT_FILES, QC_FILES

    from_ct = request.mode != "mask"
    extra = (CT_FILES if from_ct else ()) + (QC_FILES if report_html else ())
    extra += QC_CT_FILES if from_ct and report_html else ()
    extra += ("normal_map.png",) if bake is not None else ()
    out_dir = prepare_output_folder(out_dir, [*RUN_FILES, *extra])
    result = run(request, bake=bake)
    with atomic_output_dir(out_dir, previous=previous_outputs) as staging:
        report = write_run(result, staging, report_html=report_html)
        if request.cancel is not None and request.cancel():  # (asked while writing: keep the old set)
            msg = "cancelled"
            raise CancelledError(msg)
        return report
