"""One case from an image file to an output folder: what ``colontexture run`` and ``colontexture batch`` do.

Reads the image (checking the memory it will need from its header first), runs the mask or CT
pipeline, and writes ``colon.vtp``, ``centreline.vtp``, ``report.json`` (and ``segmentation.nrrd``
for CT input, ``report.html`` on request) into the folder atomically.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["BYTES_PER_VOXEL", "estimate_memory_bytes", "looks_binary", "run_to_folder", "write_outputs"]

# processing needs about this many bytes per input voxel (measured peaks with headroom; benchmarks/)
BYTES_PER_VOXEL = {"ct": 40.0, "mask": 45.0}


def estimate_memory_bytes(path: str | os.PathLike, mode: str = "ct") -> float | None:
    """Peak memory a case will need, from the image header (None if the header gives no size)."""
    from .io import image_information

    size = image_information(path)["size"]
    return None if size is None else float(np.prod(size)) * BYTES_PER_VOXEL[mode]


def looks_binary(array: np.ndarray) -> bool:
    """A segmentation rather than a CT: at most two values, none negative."""
    values = np.unique(array[:: max(1, array.shape[0] // 8)])
    return values.size <= 2 and values.min() >= 0


def write_outputs(result, folder: Path) -> None:
    """``colon.vtp``, ``centreline.vtp`` and ``report.json`` of a pipeline result."""
    from .io import write_json, write_polydata

    write_polydata(result.surface, folder / "colon.vtp")
    write_polydata(result.centreline_polydata, folder / "centreline.vtp")
    write_json(result.report, folder / "report.json")


def run_to_folder(
    input_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    mask: bool | None = False,
    rectum=None,
    caecum=None,
    seeds: Sequence = (),
    closed: bool = False,
    position: str | None = None,
    roi=None,
    parameters=None,
    segmentation_parameters=None,
    report_html: bool = False,
    progress: Callable[[Sequence[str]], Callable | None] | None = None,
) -> dict:
    """Texture one case and write its outputs; returns the report.

    Parameters
    ----------
    input_path
        Image file or DICOM series folder.
    out_dir
        Output folder (created, or its outputs replaced, only when everything succeeded).
    mask
        True: the input is a lumen mask; False: a CT; None: decide from the voxel values.
    rectum, caecum, seeds
        Points in LPS mm (seeds: CT input only).
    closed
        The lumen is a loop (mask input only).
    position
        Patient position for CT input (default: the DICOM Patient Position, else supine).
    roi
        Optional LPS box ``(x0, y0, z0, x1, y1, z1)`` to process.
    parameters, segmentation_parameters
        Pipeline and CT segmentation parameters.
    report_html
        Also write the visual QC report.
    progress
        ``progress(stages)`` returns the per-stage callback (or None).

    Raises
    ------
    InputError
        For input the user can fix; nothing is written then.
    """
    from .io import (
        atomic_output_dir,
        check_memory,
        crop_to_roi,
        image_information,
        image_to_array,
        input_sha256,
        read_image,
    )
    from .pipeline import CT_STAGES, STAGES, texture_ct, texture_mask

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        msg = f"--out '{out_dir}' exists and is not a folder"
        raise InputError(msg)
    header = image_information(input_path)
    worst = BYTES_PER_VOXEL["mask" if mask else "ct"]
    if header["size"] is not None and roi is None:
        check_memory(int(np.prod(header["size"])), worst, f"'{input_path}'")
    image = read_image(input_path)
    if roi is not None:
        image = crop_to_roi(image, roi)
        check_memory(int(np.prod(image.GetSize())), worst, "the --roi box")
    array, geometry = image_to_array(image)
    if mask is None:
        mask = looks_binary(array)
    if mask:
        if seeds:
            msg = "--seed is for CT input; with --mask the lumen is given"
            raise InputError(msg)
        callback = progress(STAGES) if progress else None
        result = texture_mask(
            array, geometry, rectum=rectum, caecum=caecum, closed=closed, parameters=parameters, progress=callback
        )
        mode = "mask"
    else:
        if closed:
            msg = "--closed needs a mask (--mask); CT input is an open colon"
            raise InputError(msg)
        from .ct_phantom import DICOM_POSITIONS

        dicom_position = (
            image.GetMetaData("0018|5100").strip() if image.HasMetaDataKey("0018|5100") else header.get("position", "")
        )
        chosen = position or DICOM_POSITIONS.get(dicom_position.upper(), "supine")
        callback = progress(CT_STAGES) if progress else None
        result = texture_ct(
            array,
            geometry,
            rectum=rectum,
            caecum=caecum,
            seeds=list(seeds),
            position=chosen,
            parameters=parameters,
            segmentation_parameters=segmentation_parameters,
            progress=callback,
        )
        result.report["segmentation"]["position_source"] = (
            "--position"
            if position
            else ("DICOM Patient Position" if dicom_position in DICOM_POSITIONS else "default (supine)")
        )
        result.report["segmentation"]["seeds_lps"] = [list(map(float, s)) for s in seeds]
        mode = "ct"
    result.report["input"].update(
        {
            "path": str(Path(input_path).absolute()),
            "sha256": input_sha256(input_path),
            "mode": mode,
            "roi_lps": list(roi) if roi is not None else None,
        }
    )
    with atomic_output_dir(out_dir) as staging:
        write_outputs(result, staging)
        if result.segmentation is not None:
            import SimpleITK as sitk

            sitk.WriteImage(
                geometry.to_sitk(result.segmentation.astype(np.uint8)), str(staging / "segmentation.nrrd"), True
            )
        if report_html:
            from .qc import write_qc_report

            write_qc_report(staging, lumen=result.lumen, lumen_geometry=result.lumen_geometry)
    return result.report
