"""Reading images and meshes, and writing meshes and JSON files so that none is left half written.

Images are read with SimpleITK (any format it reads, or a DICOM series folder) and keep their
LPS geometry. The run folder's own contract (staging, lock, recovery) is
:mod:`ColonTextureLib.runfolder`.
"""

from __future__ import annotations

import errno
import gzip
import json
import os
import struct
from pathlib import Path

import numpy as np
import SimpleITK as sitk
import vtk

from .errors import InputError
from .files import atomic_file, input_sha256
from .geometry import ImageGeometry
from .report import json_default

__all__ = [
    "atomic_file",
    "available_memory_bytes",
    "check_memory",
    "crop_to_roi",
    "image_information",
    "image_to_array",
    "input_sha256",
    "read_image",
    "read_polydata",
    "write_json",
    "write_polydata",
]


def _dicom_series(folder: Path) -> sitk.Image:
    """Read the single DICOM series in ``folder`` (error if none or several)."""
    reader = sitk.ImageSeriesReader()
    series = reader.GetGDCMSeriesIDs(str(folder))
    if not series:
        msg = f"'{folder}' is a folder without a DICOM series; give a DICOM series folder or an image file"
        raise InputError(msg)
    if len(series) > 1:
        shown = ", ".join(series[:3]) + (", ..." if len(series) > 3 else "")
        msg = f"'{folder}' holds {len(series)} DICOM series ({shown}); put one series per folder"
        raise InputError(msg)
    files = reader.GetGDCMSeriesFileNames(str(folder), series[0])
    _check_dicom_files(folder, files)
    if len(files) < 2:
        msg = f"the DICOM series in '{folder}' has {len(files)} slice; a 3D volume needs at least 2"
        raise InputError(msg)
    _check_dicom_spacing(files)
    reader.SetFileNames(files)
    reader.MetaDataDictionaryArrayUpdateOn()
    reader.LoadPrivateTagsOff()
    try:
        image = reader.Execute()
    except RuntimeError as error:
        msg = f"cannot read the DICOM series in '{folder}': {_first_line(error)}"
        raise InputError(msg) from error
    position = reader.GetMetaData(0, "0018|5100").strip() if reader.HasMetaDataKey(0, "0018|5100") else ""
    if position:
        image.SetMetaData("0018|5100", position)
    return image


NOT_DICOM_SUFFIXES = (".txt", ".md", ".json", ".xml", ".csv", ".html", ".pdf", ".png", ".jpg", ".jpeg", ".log", ".ini")
NOT_DICOM_NAMES = ("dicomdir", "thumbs.db", "desktop.ini")


def _check_dicom_files(folder: Path, files) -> None:
    """Refuse a series folder holding files GDCM could not read as slices (it leaves them out silently).

    Hidden files, ``DICOMDIR`` and files with a non-image suffix (notes, exports) are ignored.

    Raises
    ------
    InputError
        Naming the unreadable files.
    """
    used = {Path(name).name for name in files}
    unreadable = sorted(
        item.name
        for item in folder.iterdir()
        if item.is_file()
        and item.name not in used
        and not item.name.startswith(".")
        and item.name.lower() not in NOT_DICOM_NAMES
        and not item.name.lower().endswith(NOT_DICOM_SUFFIXES)
    )
    if unreadable:
        shown = ", ".join(unreadable[:5]) + (f" and {len(unreadable) - 5} more" if len(unreadable) > 5 else "")
        msg = (
            f"the DICOM series in '{folder}' has {len(unreadable)} unreadable file(s) ({shown}): damaged or "
            "truncated slices, or files of another kind; export the complete series again (or move them out)"
        )
        raise InputError(msg)


def _check_dicom_spacing(files) -> None:
    """Refuse series with missing slices (uneven gaps) or mixed orientations."""
    positions, orientations = [], set()
    reader = sitk.ImageFileReader()
    for name in files:
        reader.SetFileName(name)
        try:
            reader.ReadImageInformation()
        except RuntimeError as error:
            msg = f"cannot read DICOM file '{name}': {_first_line(error)}"
            raise InputError(msg) from error
        if reader.HasMetaDataKey("0020|0032") and reader.HasMetaDataKey("0020|0037"):
            positions.append([float(x) for x in reader.GetMetaData("0020|0032").split("\\")])
            orientations.add(tuple(round(float(x), 4) for x in reader.GetMetaData("0020|0037").split("\\")))
    if len(orientations) > 1:
        msg = "the DICOM series mixes slice orientations; export one orientation per series"
        raise InputError(msg)
    if len(positions) == len(files) and len(positions) > 2:
        row, col = np.array(next(iter(orientations))).reshape(2, 3)
        normal = np.cross(row, col)
        depth = np.sort(np.asarray(positions) @ normal)
        gaps = np.diff(depth)
        if np.any(gaps <= 1e-4):
            msg = "the DICOM series has duplicate slice positions (mixed or repeated series); put one series per folder"
            raise InputError(msg)
        if gaps.max() > 1.5 * np.median(gaps):
            msg = (
                f"the DICOM series has missing slices (gap of {gaps.max():.2f} mm where the slice step is "
                f"{np.median(gaps):.2f} mm); export the complete series"
            )
            raise InputError(msg)


def _first_line(error: Exception) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    useful = [line for line in lines if not line.startswith(("Exception thrown", "/"))]
    return (useful or lines or ["unknown error"])[-1][:300]


def _existing_input(path: str | os.PathLike) -> Path:
    """An input path that exists and is a regular file or a folder (a FIFO or device would hang a reader)."""
    path = Path(path)
    if not path.exists():
        if path.is_symlink():
            what = "a broken symbolic link (what it points to does not exist)"
            if _is_link_loop(path):
                what = "a symbolic link loop (it points, in the end, to itself)"
            msg = f"'{path}' is {what}; give the image file or DICOM folder itself"
            raise InputError(msg)
        msg = f"'{path}' does not exist"
        raise InputError(msg)
    if not (path.is_file() or path.is_dir()):
        msg = f"'{path}' is not a regular file or a folder (a pipe or device?); give an image file or a DICOM folder"
        raise InputError(msg)
    return path


def _is_link_loop(path: Path) -> bool:
    try:
        path.resolve(strict=True)
    except RuntimeError:  # (Python before 3.13 says a loop so)
        return True
    except OSError as error:
        return error.errno == errno.ELOOP
    return False


NIFTI_HEADER_BYTES = 348


def _check_nifti_payload(path: Path) -> None:
    """Refuse a truncated NIfTI-1 file: SimpleITK fills the missing voxels with zeros and says nothing."""
    opener = gzip.open if path.name.lower().endswith(".gz") else open
    try:
        with opener(path, "rb") as handle:
            header = handle.read(NIFTI_HEADER_BYTES)
            if len(header) < NIFTI_HEADER_BYTES:
                msg = f"'{path}' is truncated: its NIfTI header is incomplete"
                raise InputError(msg)
            order = "<" if struct.unpack("<i", header[:4])[0] == NIFTI_HEADER_BYTES else ">"
            dims = struct.unpack(order + "8h", header[40:56])
            bitpix = struct.unpack(order + "h", header[72:74])[0]
            offset = int(struct.unpack(order + "f", header[108:112])[0])
            count = int(np.prod([max(d, 1) for d in dims[1 : 1 + max(0, min(dims[0], 7))]]))
            need = offset + count * bitpix // 8
            have = NIFTI_HEADER_BYTES
            for block in iter(lambda: handle.read(1 << 22), b""):
                have += len(block)
    except (OSError, EOFError, struct.error) as error:  # a truncated .gz stream ends early
        msg = f"'{path}' is truncated or damaged ({type(error).__name__}); export it again"
        raise InputError(msg) from error
    _check_payload(path, need, have)


def _check_payload(path: Path, need: int, have: int) -> None:
    """Refuse a file holding fewer bytes than its header promises."""
    if have < need:
        msg = f"'{path}' is truncated: its header promises {need} bytes of image, the file holds {have}; export again"
        raise InputError(msg)


METAIMAGE_VECTORS = ("offset", "origin", "position", "elementspacing", "transformmatrix", "rotation", "orientation")


METAIMAGE_BYTES = {"char": 1, "uchar": 1, "short": 2, "ushort": 2, "int": 4, "uint": 4, "long": 8, "ulong": 8,
                   "longlong": 8, "ulonglong": 8, "float": 4, "double": 8}  # fmt: skip


def _check_metaimage_header(path: Path) -> None:
    """Refuse a MetaImage header whose origin, spacing or directions are not finite numbers
    (MetaIO reads ``nan`` as 0 and says nothing), and a ``.mha`` whose uncompressed voxels are cut
    short (MetaIO then says "No such file or directory")."""
    with open(path, "rb") as handle:
        head = handle.read(1 << 16).split(b"\n")
    fields, offset = {}, 0
    for raw in head:
        offset += len(raw) + 1
        key, equals, value = raw.decode("latin-1").partition("=")
        key = key.strip().lower()
        fields[key] = value.strip()
        if key == "elementdatafile":
            _check_metaimage_payload(path, fields, offset)
            return
        if equals and key in METAIMAGE_VECTORS:
            try:
                numbers = [float(x) for x in value.split()]
            except ValueError:
                numbers = [float("nan")]
            if not numbers or not np.all(np.isfinite(numbers)):
                shown = _metaimage_key(key)
                msg = f"the header of '{path}' gives {shown} as '{value.strip()}', not finite numbers; fix it"
                raise InputError(msg)


def _check_metaimage_payload(path: Path, fields: dict, offset: int) -> None:
    """The voxels of a MetaImage with local, uncompressed data must all be there."""
    element = fields.get("elementtype", "").lower().removeprefix("met_")
    if fields.get("elementdatafile", "").upper() != "LOCAL" or fields.get("compresseddata", "").lower() == "true":
        return
    try:
        size = [int(x) for x in fields.get("dimsize", "").split()]
        channels = int(fields.get("elementnumberofchannels", "1") or 1)
    except ValueError:
        return  # (MetaIO says what is wrong with the header)
    if size and element in METAIMAGE_BYTES:
        _check_payload(path, int(np.prod(size)) * channels * METAIMAGE_BYTES[element], path.stat().st_size - offset)


def _metaimage_key(key: str) -> str:
    """A MetaImage header key as a reader would say it."""
    return {"offset": "the origin (Offset)", "position": "the origin (Position)"}.get(key, f"'{key}'")


def read_image(path: str | os.PathLike) -> sitk.Image:
    """Read a 3D scalar image (any SimpleITK format) or a DICOM series folder.

    Raises
    ------
    InputError
        When the path is missing or unreadable, not 3D, not scalar, or holds non-finite values.

    Examples
    --------
    >>> read_image("/no/such/file.nrrd")  # doctest: +IGNORE_EXCEPTION_DETAIL
    Traceback (most recent call last):
    InputError: '/no/such/file.nrrd' does not exist
    """
    path = _existing_input(path)
    if path.is_dir():
        image = _dicom_series(path)
    else:
        if path.name.lower().endswith((".nii", ".nii.gz")):
            _check_nifti_payload(path)
        if path.name.lower().endswith((".mha", ".mhd")):
            _check_metaimage_header(path)
        try:
            image = sitk.ReadImage(str(path))
        except RuntimeError as error:
            raise _read_error(path, error) from error
    size = image.GetSize()
    if image.GetDimension() == 3 and min(size) == 1:
        axis = "xyz"[size.index(1)]
        msg = (
            f"'{path}' has one slice along {axis} (size {' x '.join(map(str, size))}); a 3D volume of several "
            "slices is needed (for a DICOM series give the folder, not one file)"
        )
        raise InputError(msg)
    if image.GetDimension() != 3:
        msg = f"'{path}' is a {image.GetDimension()}D image of size {size}; a 3D volume is needed"
        raise InputError(msg)
    if image.GetNumberOfComponentsPerPixel() != 1:
        msg = f"'{path}' has {image.GetNumberOfComponentsPerPixel()} components per voxel; a scalar volume is needed"
        raise InputError(msg)
    return image


def _read_error(path: Path, error: RuntimeError) -> InputError:
    """What a reader's failure means, in the user's terms."""
    text = str(error)
    if "determinant is 0" in text:
        msg = f"the direction matrix in '{path}' is singular (two axes point the same way); fix its header's directions"
    elif "No such file or directory" in text and path.is_file():  # (MetaIO's word for voxels cut short)
        msg = f"'{path}' cannot be read: truncated or damaged (its voxel data are incomplete); export it again"
    else:
        msg = f"cannot read '{path}' as an image: {_first_line(error)}"
    return InputError(msg)


def image_to_array(image: sitk.Image) -> tuple[np.ndarray, ImageGeometry]:
    """Voxels ``[z, y, x]`` and geometry of an image; non-finite voxels are an error."""
    array = sitk.GetArrayFromImage(image)
    if np.issubdtype(array.dtype, np.floating) and not np.all(np.isfinite(array)):
        bad = int(np.count_nonzero(~np.isfinite(array)))
        msg = f"the image has {bad} non-finite (NaN or infinite) voxels; fix or mask them"
        raise InputError(msg)
    try:
        return array, ImageGeometry.from_sitk(image)
    except ValueError as error:  # a non-orthonormal direction, a NaN origin, a zero spacing
        msg = f"the image's geometry is not usable: {error}"
        raise InputError(msg) from error


_WRITERS = {
    ".vtp": vtk.vtkXMLPolyDataWriter,
    ".vtk": vtk.vtkPolyDataWriter,
    ".stl": vtk.vtkSTLWriter,
    ".ply": vtk.vtkPLYWriter,
}
_READERS = {
    ".vtp": vtk.vtkXMLPolyDataReader,
    ".vtk": vtk.vtkPolyDataReader,
    ".stl": vtk.vtkSTLReader,
    ".ply": vtk.vtkPLYReader,
}


def write_polydata(polydata: vtk.vtkPolyData, path: str | os.PathLike) -> Path:
    """Write polydata by extension (``.vtp`` keeps every array, binary and compressed)."""
    path = Path(path)
    writer_type = _WRITERS.get(path.suffix.lower())
    if writer_type is None:
        msg = f"cannot write '{path.suffix}' meshes (use one of {', '.join(_WRITERS)})"
        raise ValueError(msg)
    with atomic_file(path) as temporary:
        writer = writer_type()
        writer.SetFileName(str(temporary))
        writer.SetInputData(polydata)
        if isinstance(writer, vtk.vtkXMLPolyDataWriter):
            writer.SetDataModeToBinary()
            writer.SetCompressorTypeToZLib()
        elif isinstance(writer, (vtk.vtkPolyDataWriter, vtk.vtkSTLWriter, vtk.vtkPLYWriter)):
            writer.SetFileTypeToBinary()
        if not writer.Write():
            msg = f"could not write '{path}'"
            raise OSError(msg)
    return path


def read_polydata(path: str | os.PathLike) -> vtk.vtkPolyData:
    """Read polydata by extension."""
    path = Path(path)
    reader_type = _READERS.get(path.suffix.lower())
    if reader_type is None or not path.is_file():
        msg = f"cannot read mesh '{path}'"
        raise InputError(msg)
    reader = reader_type()
    reader.SetFileName(str(path))
    reader.Update()
    output = vtk.vtkPolyData()
    output.DeepCopy(reader.GetOutput())
    if output.GetNumberOfPoints() == 0:
        msg = f"'{path}' holds no points"
        raise InputError(msg)
    return output


def write_json(value, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.write_text(json.dumps(value, indent=2, sort_keys=False, default=json_default) + "\n", encoding="utf-8")
    return path


def image_information(path: str | os.PathLike) -> dict:
    """Size, spacing and the DICOM patient position of an image, from its header alone (no pixels read)."""
    path = _existing_input(path)
    reader = sitk.ImageFileReader()
    if path.is_dir():
        series = sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(path))
        files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path), series[0]) if series else ()
        if not files:
            return {"size": None, "position": ""}
        reader.SetFileName(files[0])
        count = len(files)
    else:
        reader.SetFileName(str(path))
        count = None
    try:
        reader.ReadImageInformation()
    except RuntimeError as error:
        raise _read_error(path, error) from error
    size = list(reader.GetSize())
    if count is not None:
        size = [*size[:2], count]
    position = reader.GetMetaData("0018|5100").strip() if reader.HasMetaDataKey("0018|5100") else ""
    return {"size": size, "spacing": list(reader.GetSpacing()), "position": position}


def available_memory_bytes() -> int | None:
    """Memory the system can still give this process (Linux MemAvailable), or None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def check_memory(voxels: int, bytes_per_voxel: float, what: str, *, roi_helps: bool = True) -> None:
    """Refuse a volume whose processing would not fit in the available memory (before allocating it).

    ``roi_helps=False`` is for reading the whole file, which ``--roi`` does not avoid: the message
    then says to crop or resample the file with another tool instead.
    """
    available = available_memory_bytes()
    need = voxels * bytes_per_voxel
    if available is not None and need > 0.9 * available:
        advice = (
            "crop it to a region of interest round the colon with --roi X0 Y0 Z0 X1 Y1 Z1 (LPS mm)"
            if roi_helps
            else "--roi cannot help, as the whole file is read before it is cropped: crop or resample the file "
            "with another tool (e.g. 3D Slicer's Crop Volume) first"
        )
        msg = (
            f"{what} has {voxels / 1e6:.0f} million voxels and needs about {need / 2**30:.1f} GB, but only "
            f"{available / 2**30:.1f} GB are available; {advice}"
        )
        raise InputError(msg)


def crop_to_roi(image: sitk.Image, roi_lps) -> sitk.Image:
    """The part of ``image`` inside the LPS box ``(x0, y0, z0, x1, y1, z1)``."""
    roi = np.asarray(roi_lps, dtype=float).reshape(2, 3)
    corners = np.array([[x, y, z] for x in roi[:, 0] for y in roi[:, 1] for z in roi[:, 2]])
    index = np.array([image.TransformPhysicalPointToContinuousIndex(tuple(c)) for c in corners])
    lower = np.clip(np.floor(index.min(axis=0)).astype(int), 0, np.asarray(image.GetSize()) - 1)
    upper = np.clip(np.ceil(index.max(axis=0)).astype(int) + 1, 1, np.asarray(image.GetSize()))
    if np.any(upper - lower < 2):
        shown = " ".join(f"{x:g}" for x in roi.ravel())
        msg = f"--roi {shown} does not overlap the image"
        raise InputError(msg)
    return sitk.RegionOfInterest(image, [int(n) for n in upper - lower], [int(i) for i in lower])
