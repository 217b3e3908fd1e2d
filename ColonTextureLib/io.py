"""Reading images and meshes, writing results atomically.

Images are read with SimpleITK (any format it reads, or a DICOM series folder) and keep their
LPS geometry. Results go to a hidden staging folder (inside the output folder, or beside a new one)
and are moved in only when everything succeeded, so a failed run leaves nothing partial behind;
a run killed on the way leaves a staging folder that the next run cleans up or finishes.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import SimpleITK as sitk
import vtk

from .errors import InputError
from .geometry import ImageGeometry
from .report import REPORT_NAME, json_default

__all__ = [
    "atomic_output_dir",
    "available_memory_bytes",
    "check_memory",
    "check_output_file",
    "check_output_folder",
    "crop_to_roi",
    "folder_lock",
    "image_information",
    "image_to_array",
    "input_sha256",
    "read_image",
    "read_polydata",
    "recover_output_dir",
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
    import gzip
    import struct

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


def input_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file, or of a folder's files in name order (a DICOM series)."""
    path = Path(path)
    digest = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for name in files:
        if path.is_dir():
            digest.update(name.relative_to(path).as_posix().encode())
        with open(name, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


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


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); on success it replaces ``path``, on
    failure it is removed, so an existing file is never left truncated or half written."""
    path = Path(path)
    if path.is_dir():
        msg = f"'{path}' is a folder; give a file name"
        raise InputError(msg)
    temporary = path.with_name(f".{path.stem}.partial-{os.getpid()}{''.join(path.suffixes[-1:])}")
    try:
        yield temporary
        if not temporary.is_file() or temporary.stat().st_size == 0:  # (VTK's writers only log a failure)
            msg = f"could not write '{path}'; check that its folder exists and is writable"
            raise InputError(msg)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


STAGING_PREFIX = ".colontexture-staging-"  # + 8 random characters: never near a file system's name limit
PROBE_PREFIX = ".colontexture-probe-"  # the empty folder that tests, before a run, that it can write
LOCK_NAME = ".colontexture-lock"  # inside a staging folder: held (flock) by the run that writes it
COMMIT_NAME = ".colontexture-commit.json"  # inside a staging folder: the set is complete, what to install
LEGACY_STAGING_AGE_S = 600.0  # older versions' ".DIR.partial-*" folders (no lock) older than this are stale
UNLOCKED_STAGING_AGE_S = 60.0  # a staging folder without its lock file (killed at birth) older than this is stale


def check_output_folder(out_dir: str | os.PathLike, flag: str = "--out") -> Path:
    """Refuse, before any work, an output folder that could not be written (its absolute path).

    ``flag`` names the option in messages. Checks that each name in the path fits the file
    system, that ``out_dir`` is a folder or can be made, and that the folder the run stages in
    (``out_dir`` itself, else its nearest existing parent) takes a new entry.

    Raises
    ------
    InputError
        Saying which name or folder is the problem.
    """
    if str(out_dir).strip() == "":
        msg = f"{flag} is empty; give an output folder"
        raise InputError(msg)
    out_dir = Path(out_dir).absolute()
    existing, name_max, reached = Path(out_dir.anchor), 255, True
    for part in out_dir.parts[1:]:  # (asking whether a too long name exists is an error: lengths first)
        if reached:
            with contextlib.suppress(OSError, ValueError):
                name_max = os.pathconf(existing, "PC_NAME_MAX")
        if len(os.fsencode(part)) > name_max:
            msg = (
                f"the folder name '{part[:40]}...' is {len(os.fsencode(part))} bytes long, too long: more than the "
                f"{name_max} this file system allows; choose a shorter {flag}"
            )
            raise InputError(msg)
        reached = reached and (existing / part).exists()
        existing = existing / part if reached else existing
    if len(os.fsencode(str(out_dir))) > 4000:
        msg = f"{flag} is {len(os.fsencode(str(out_dir)))} bytes long, too long a path; choose a shorter {flag}"
        raise InputError(msg)
    if out_dir.exists() and not out_dir.is_dir():
        msg = f"'{out_dir}' exists and is not a folder; choose another {flag}"
        raise InputError(msg)
    if not existing.is_dir():
        msg = f"'{out_dir}' cannot be made: '{existing}' is a file, not a folder; choose another {flag}"
        raise InputError(msg)
    try:
        Path(tempfile.mkdtemp(prefix=PROBE_PREFIX, dir=existing)).rmdir()
    except OSError as error:
        msg = f"cannot write into '{existing}' ({error.strerror or error}); choose another {flag}"
        raise InputError(msg) from error
    return out_dir


def check_output_file(path: str | os.PathLike, flag: str) -> Path:
    """Refuse, before any work, a file target that could not be written (a folder, too long a name,
    a folder that cannot be made or written, such as ``/proc``); returns the path.

    Raises
    ------
    InputError
        Saying what is wrong with ``flag``'s value.
    """
    path = Path(path)
    if path.is_dir():
        msg = f"{flag} '{path}' is a folder; give a file name"
        raise InputError(msg)
    if len(os.fsencode(path.name)) > 200:  # (its temporary twin beside it is a little longer)
        msg = f"{flag} file name '{path.name[:40]}...' is too long (at most 200 bytes); choose a shorter one"
        raise InputError(msg)
    check_output_folder(path.parent, flag)
    return path


@contextlib.contextmanager
def _flock(path: Path, *, blocking: bool = True) -> Iterator[bool]:
    """Hold an exclusive ``flock`` on ``path`` (a file or a folder); yields False if not blocking and taken."""
    import fcntl

    handle = os.open(path, os.O_RDONLY | (os.O_CREAT if not path.is_dir() else 0), 0o644)
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(handle)


def folder_lock(folder: str | os.PathLike):
    """The lock (an exclusive ``flock`` on the folder) a run holds while it installs its set in ``folder``;
    whoever rewrites the folder's ``report.json`` takes it too."""
    return _flock(Path(folder))


def _staging_is_stale(staging: Path) -> bool:
    """Whether a staging folder's run is over (its lock is free, or it never took one long ago)."""
    lock = staging / LOCK_NAME
    if not lock.exists():
        try:
            return time.time() - staging.stat().st_mtime > UNLOCKED_STAGING_AGE_S
        except OSError:
            return False
    with _flock(lock, blocking=False) as free:
        return free


def _install(staging: Path, journal: dict) -> None:
    """Move a committed staging folder's files into its target (``report.json`` last), remove the
    previous set's left-overs, delete the staging folder. Repeating it after an interruption finishes it."""
    target = Path(journal["target"])
    target.mkdir(parents=True, exist_ok=True)
    for name in journal["install"]:
        if (staging / name).is_file():
            os.replace(staging / name, target / name)
    for name in journal["remove"]:
        (target / name).unlink(missing_ok=True)
    shutil.rmtree(staging, ignore_errors=True)


def _recover(staging: Path) -> None:
    """Finish a stale staging folder that was committed; delete one that was not."""
    journal = None
    with contextlib.suppress(OSError, ValueError):
        journal = json.loads((staging / COMMIT_NAME).read_text(encoding="utf-8"))
    if isinstance(journal, dict) and {"target", "install", "remove"} <= set(journal):
        _install(staging, journal)
    else:
        shutil.rmtree(staging, ignore_errors=True)


def recover_output_dir(out_dir: str | os.PathLike) -> None:
    """Clean up after runs into ``out_dir`` that were killed: this tool's stale staging folders.

    A stale staging folder (its run is over: the lock inside it is free) that was committed is
    installed (its set was complete), any other is deleted; staging folders of runs still going
    are left alone. Also removes the tool's leftover lock and temporary report files, and older
    versions' ``.DIR.partial-*`` folders beside ``out_dir``. Best effort: a folder that cannot be
    written is left as it is.
    """
    out_dir = Path(out_dir).absolute()
    places = [out_dir.parent, out_dir] if out_dir.is_dir() else [out_dir.parent]
    for place in places:
        if not place.is_dir() or not os.access(place, os.W_OK):
            continue
        with contextlib.suppress(OSError), _flock(place):
            for staging in place.glob(STAGING_PREFIX + "*"):
                if staging.is_dir() and not staging.is_symlink() and _staging_is_stale(staging):
                    _recover(staging)
            if place == out_dir:
                _remove_leftovers(out_dir)
    now = time.time()
    for legacy in out_dir.parent.glob(f".{out_dir.name}.partial-*"):
        with contextlib.suppress(OSError):
            if legacy.is_dir() and now - legacy.stat().st_mtime > LEGACY_STAGING_AGE_S:
                shutil.rmtree(legacy)


def _remove_leftovers(out_dir: Path) -> None:
    """The lock file a killed first run leaves in its new folder, old write probes, temporary reports
    of dead processes."""
    lock = out_dir / LOCK_NAME
    if lock.is_file():
        with _flock(lock, blocking=False) as free:
            if free:
                lock.unlink(missing_ok=True)
    for probe in out_dir.glob(PROBE_PREFIX + "*"):
        with contextlib.suppress(OSError):
            if time.time() - probe.stat().st_mtime > UNLOCKED_STAGING_AGE_S:
                probe.rmdir()
    for partial in out_dir.glob(f".{REPORT_NAME}.partial-*"):
        pid = partial.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not _process_alive(int(pid)):
            partial.unlink(missing_ok=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back while a set is installed (they arrive when it is in place)."""
    import signal

    held = {signal.SIGINT, signal.SIGTERM}
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


@contextlib.contextmanager
def atomic_output_dir(out_dir: str | os.PathLike, *, previous=None) -> Iterator[Path]:
    """Yield a staging folder; on success its files become ``out_dir``'s output set, on failure it is deleted.

    The run owns its output set: ``previous(out_dir)`` (when given) names the files of the set
    already in ``out_dir`` (``{relative name: sha256 or None}``, from its ``report.json``); those
    the new set does not write again, and that are still as recorded, are removed; everything else
    in ``out_dir`` is kept. Staging happens inside
    ``out_dir`` when it exists (a parent that is not writable does not matter), else beside it
    (and the folder is renamed into place). The staging folder's name has a fixed length, holds a
    lock while the run is alive, and, once complete, a journal that lets the next run finish an
    install that a kill interrupted (:func:`recover_output_dir`). ``report.json`` goes last.
    """
    out_dir = check_output_folder(out_dir)
    home = out_dir if out_dir.is_dir() else out_dir.parent
    home.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=home))
    umask = os.umask(0)
    os.umask(umask)
    try:
        with _flock(staging / LOCK_NAME):
            staging.chmod(0o777 & ~umask)  # mkdtemp makes it private; the result should not be
            yield staging
            with _signals_deferred():
                _commit(staging, out_dir, previous)
    finally:
        if not (staging / COMMIT_NAME).is_file():  # a committed set cut short is finished by the next run
            shutil.rmtree(staging, ignore_errors=True)
        with contextlib.suppress(OSError):
            (out_dir / LOCK_NAME).unlink(missing_ok=True)  # a new folder renamed into place kept it


def _commit(staging: Path, out_dir: Path, previous) -> None:
    """Install the staging folder's set in ``out_dir`` (see :func:`atomic_output_dir`)."""
    names = sorted(
        (item.name for item in staging.iterdir() if item.is_file() and item.name != LOCK_NAME),
        key=lambda name: name == REPORT_NAME,  # report.json last: it names the set
    )
    if not out_dir.exists():
        with contextlib.suppress(OSError):  # (a run beside this one may have made it meanwhile)
            staging.rename(out_dir)
            return
    with _flock(out_dir):
        recorded = previous(out_dir) if previous is not None else {}
        stale = [
            name
            for name, sha256 in recorded.items()
            if name not in names
            and (out_dir / name).is_file()
            and (sha256 is None or input_sha256(out_dir / name) == sha256)  # changed since: not ours to remove
        ]
        for name in names:
            target = out_dir / name
            if target.is_dir() and not target.is_symlink():  # never delete a folder the tool did not write
                msg = f"'{target}' is a folder where the run would write a file; move it or choose another --out"
                raise InputError(msg)
        journal = {"target": str(out_dir), "install": names, "remove": sorted(set(stale) - set(names))}
        partial = staging / f"{COMMIT_NAME}.partial"
        partial.write_text(json.dumps(journal), encoding="utf-8")
        os.replace(partial, staging / COMMIT_NAME)
        _install(staging, journal)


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
