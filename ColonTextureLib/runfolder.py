"""The run folder: the contract every command that writes or reads one keeps.

A run's files go to a hidden staging folder (inside the output folder, or beside a new one) and
are moved in only when everything succeeded, ``report.json`` last, so a failed run leaves nothing
partial behind; a run killed on the way leaves a staging folder that the next run cleans up or
finishes. The report names every file of the set with its checksum: that is how a later command
knows a folder holds a complete run, and which files are the tool's to replace.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import InputError
from .files import input_sha256
from .report import REPORT_NAME, Report

if TYPE_CHECKING:
    import numpy as np
    import SimpleITK as sitk
    import vtk

    from .unfold import WallChart

__all__ = [
    "RUN_FILES",
    "RunFolder",
    "atomic_output_dir",
    "check_output_file",
    "check_output_folder",
    "check_targets",
    "folder_lock",
    "prepare_output_folder",
    "previous_outputs",
    "read_complete_run",
    "record_outputs",
    "recover_output_dir",
    "remove_dead_partials",
    "replay_repairs",
]

STAGING_PREFIX = ".colontexture-staging-"  # + 8 random characters: never near a file system's name limit
# a staging folder until its lock is held: then renamed to STAGING_PREFIX and the same characters, so
# a staging folder is never seen without its run's lock (a kill or a reader between the two steps)
PENDING_PREFIX = ".colontexture-pending-"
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
    import fcntl  # (POSIX only: the module imports where fcntl is missing)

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
    installed (its set was complete), any other is deleted, as is a folder a run made and was
    killed before naming it for staging; staging folders of runs still going are left alone. Also
    removes the tool's leftover lock and temporary report files, and older versions'
    ``.DIR.partial-*`` folders beside ``out_dir``. Best effort: a folder that cannot be
    written is left as it is.
    """
    out_dir = Path(out_dir).absolute()
    places = [out_dir.parent, out_dir] if out_dir.is_dir() else [out_dir.parent]
    for place in places:
        if not place.is_dir() or not os.access(place, os.W_OK):
            continue
        with contextlib.suppress(OSError), _flock(place):
            for staging in [*place.glob(STAGING_PREFIX + "*"), *place.glob(PENDING_PREFIX + "*")]:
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
    """The lock file a killed first run leaves in its new folder, old write probes, the temporary files
    of dead processes (``.NAME.partial-PID``: reports, baked maps)."""
    lock = out_dir / LOCK_NAME
    if lock.is_file():
        with _flock(lock, blocking=False) as free:
            if free:
                lock.unlink(missing_ok=True)
    for probe in out_dir.glob(PROBE_PREFIX + "*"):
        with contextlib.suppress(OSError):
            if time.time() - probe.stat().st_mtime > UNLOCKED_STAGING_AGE_S:
                probe.rmdir()
    remove_dead_partials(out_dir, ".*.partial-*")  # report.json's and every atomic_file's (a baked map's)


def remove_dead_partials(folder: Path, pattern: str) -> None:
    """Remove the temporary files ``.NAME.partial-PID[.suffix]`` matching ``pattern`` in ``folder``
    whose process is gone (a command killed while writing; a live one's stay)."""
    for partial in Path(folder).glob(pattern):
        pid = re.match(r"\d+", partial.name.rsplit(".partial-", 1)[-1])
        if pid and partial.is_file() and not partial.is_symlink() and not _process_alive(int(pid[0])):
            with contextlib.suppress(OSError):
                partial.unlink()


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
    pending = Path(tempfile.mkdtemp(prefix=PENDING_PREFIX, dir=home))
    staging = home / (STAGING_PREFIX + pending.name[len(PENDING_PREFIX) :])
    umask = os.umask(0)
    os.umask(umask)
    try:
        with _flock(pending / LOCK_NAME):
            pending.rename(staging)  # (the lock is held on the open file: it moves with the folder)
            staging.chmod(0o777 & ~umask)  # mkdtemp makes it private; the result should not be
            yield staging
            with _signals_deferred():
                _commit(staging, out_dir, previous)
    finally:
        shutil.rmtree(pending, ignore_errors=True)  # (where the rename never happened)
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


RUN_FILES = ("colon.vtp", "centreline.vtp", REPORT_NAME)  # every run writes these
CT_FILES = ("segmentation.nrrd",)
CT_COPY = "ct.nrrd"  # the CT itself, where a run keeps it (the demo)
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

    The folder must be writable with names that fit (:func:`check_output_folder`);
    what killed runs left there is cleaned up (:func:`recover_output_dir`); and
    no target ``names`` may be taken by something the tool did not write (:func:`check_targets`).
    """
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


class RunFolder:
    """A complete run folder, read: the files a command that takes ``DIR`` (a folder written by
    ``run``) works from.

    Each reader refuses a folder that holds no complete run (:func:`read_complete_run`), and a
    missing or changed file, with an :class:`~ColonTextureLib.errors.InputError` that says what to
    do. The report and the surface are read once and kept.

    Parameters
    ----------
    path
        The run folder.

    Examples
    --------
    >>> run = RunFolder("case1")  # doctest: +SKIP
    >>> surface, line = run.surface(), run.centreline("which the endoscopic view needs")  # doctest: +SKIP
    >>> run.report.normal_map is None  # doctest: +SKIP
    True
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._report: Report | None = None
        self._surface: vtk.vtkPolyData | None = None

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    @property
    def report(self) -> Report:
        """The run's ``report.json``, once the set it names is found complete (:func:`read_complete_run`)."""
        return self._complete_report()

    def _complete_report(self) -> Report:
        if self._report is None:
            self._report = read_complete_run(self.path)
        return self._report

    def surface(self) -> vtk.vtkPolyData:
        """The textured surface, ``colon.vtp`` (refused without texture coordinates)."""
        if self._surface is None:
            from .io import read_polydata  # (VTK loads only when a command reads a mesh)

            self._complete_report()  # a folder whose set is incomplete is refused before anything is read
            colon = self.path / "colon.vtp"
            surface = read_polydata(colon)
            if surface.GetPointData().GetTCoords() is None:
                msg = f"'{colon}' has no texture coordinates"
                raise InputError(msg)
            _check_surface(surface, colon)
            self._surface = surface
        return self._surface

    def centreline(self, why: str) -> vtk.vtkPolyData:
        """The centreline, ``centreline.vtp``; ``why`` ends the message when it is missing (what needs it).

        Examples
        --------
        >>> RunFolder("case1").centreline("which the endoscopic view needs")  # doctest: +SKIP
        Traceback (most recent call last):
        InputError: 'case1' has no centreline.vtp, which the endoscopic view needs
        """
        from .io import read_polydata  # (VTK loads only when a command reads a mesh)

        self._complete_report()  # a folder whose set is incomplete is refused before anything is read
        line = self.path / "centreline.vtp"
        if not line.is_file():
            msg = f"'{self.path}' has no centreline.vtp, {why}"
            raise InputError(msg)
        return read_polydata(line)

    def chart(self) -> WallChart:
        """The wall chart of the surface (:func:`~ColonTextureLib.unfold.wall_chart`): (U, V) to the wall and back."""
        from .unfold import wall_chart  # (it loads VTK and SciPy: only the commands that map points need it)

        return wall_chart(self.surface())

    def normal_map(self) -> np.ndarray:
        """The normal map the report names, baked for this ``colon.vtp`` (``(height, width, 3)`` float32).

        Refused when the run was never baked, or ``normal_map.png`` changed since its bake.
        """
        from .outputs.normal_map import NORMAL_MAP_NAME, read_normal_map  # (heavy: VTK and SciPy, to shade with it)

        record = self.report.outputs.get(NORMAL_MAP_NAME)
        path = self.path / NORMAL_MAP_NAME
        if self.report.normal_map is None or not isinstance(record, dict) or not path.is_file():
            msg = f"'{self.path}' has no baked normal map; run 'colontexture bake {self.path}' first"
            raise InputError(msg)
        if input_sha256(path) != record.get("sha256"):
            msg = f"'{path}' is not the file its report.json names (changed since); run 'colontexture bake' again"
            raise InputError(msg)
        return read_normal_map(path)

    def ct(self, path: str | os.PathLike | None = None) -> tuple[sitk.Image, str | None]:
        """The CT the run came from: ``path`` (a file or DICOM folder), or, when None, the one
        ``report.json`` records.

        Returns
        -------
        image : SimpleITK.Image
        warning : str or None
            Says so when the CT read is not the file the run came from (its sha256 differs).

        Raises
        ------
        InputError
            A run from a mask (none recorded) or a recorded CT that is no longer there, when
            ``path`` is None; a CT that cannot be read.
        """
        from .io import read_image  # (SimpleITK loads only when a command reads an image)

        report = self.report
        if path is None:
            if report.input.mode != "ct" or not report.input.path:
                msg = f"'{self.path}' is not a CT run (its report.json records no CT); give the CT: --ct FILE"
                raise InputError(msg)
            path = report.input.path
            if not Path(path).exists() and CT_COPY in report.outputs and (self.path / CT_COPY).is_file():
                path = self.path / CT_COPY  # the run keeps the CT itself (the demo's built-in scan)
            if not Path(path).exists():
                msg = f"the CT the run came from, '{path}', is no longer there; give it: --ct FILE"
                raise InputError(msg)
        image = read_image(path)
        if report.input.sha256 and input_sha256(path) != report.input.sha256:
            return image, f"'{path}' is not the file the run came from (its sha256 differs)"
        return image, None


def replay_repairs(lumen, report: Report):
    """The input mask's lumen as the run repaired it: each handle cut or filled, on the mask or where
    the correspondence jumped (``repairs.handles.repairs[*].input_voxels``), cut or filled again in
    place, and where a cut had detached lumen from the ends, only the largest part kept (the ends'
    part). Returns the lumen (a new array where parts were dropped). Reports written before the
    voxels were recorded replay nothing."""
    handles = (report.repairs or {}).get("handles") or {}
    flat = lumen.reshape(-1)
    replayed = False
    for repair in handles.get("repairs", []):
        voxels = repair.get("input_voxels")
        if voxels:
            flat[voxels] = repair.get("repair") == "fill"
            replayed = True
    if replayed and handles.get("detached_voxels"):
        import numpy as np  # (NumPy and ITK load only when a bake reads a lumen)

        from .arrays import label_components  # (as NumPy)

        labels, count = label_components(lumen)
        if count > 1:
            sizes = np.bincount(labels.reshape(-1), minlength=count + 1)
            lumen = (labels == 1 + int(sizes[1:].argmax())).astype(lumen.dtype)
    return lumen


def _check_surface(surface: vtk.vtkPolyData, colon: Path) -> None:
    """Refuse a ``colon.vtp`` that breaks its contract: points and point arrays finite, one tuple per
    point, TCoords of 2 components, triangles only (a damaged or hand-edited file)."""
    import numpy as np  # (NumPy and VTK load only when a command reads a mesh)
    import vtk  # (as NumPy)
    from vtk.util.numpy_support import vtk_to_numpy  # (as NumPy)

    count = surface.GetNumberOfPoints()
    problem = None
    if count == 0 or surface.GetNumberOfPolys() == 0 or surface.GetPoints() is None:
        problem = "no triangles"
    elif not np.isfinite(vtk_to_numpy(surface.GetPoints().GetData())).all():
        problem = "points that are not finite numbers"
    elif surface.GetPointData().GetTCoords().GetNumberOfComponents() != 2:
        problem = "texture coordinates without 2 components"
    else:
        data = surface.GetPointData()
        for k in range(data.GetNumberOfArrays()):
            array = data.GetArray(k)
            if array is None:
                continue
            if array.GetNumberOfTuples() != count:
                problem = f"a point array '{array.GetName()}' of {array.GetNumberOfTuples()} values for {count} points"
            elif array.GetDataType() in (vtk.VTK_FLOAT, vtk.VTK_DOUBLE) and not np.isfinite(vtk_to_numpy(array)).all():
                problem = f"a point array '{array.GetName()}' with values that are not finite numbers"
            if problem:
                break
    if problem is None and surface.GetPolys().GetMaxCellSize() != 3:
        problem = "cells that are not triangles"
    if problem:
        msg = f"'{colon}' is damaged: it has {problem}; run 'colontexture run' again"
        raise InputError(msg)
