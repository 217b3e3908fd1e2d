"""One way in: a :class:`CaseRequest` says what to texture and how; :func:`load` turns it into voxels.

Every front end (``colontexture run``, ``batch``, ``demo``, the Slicer module) only builds a
request and hands it to :func:`ColonTextureLib.pipeline.run` (or
:func:`ColonTextureLib.runner.run_to_folder`, which also writes the run folder).

Examples
--------
>>> from ColonTextureLib.request import CaseRequest
>>> CaseRequest("colon.nrrd", mode="ct", closed=True)  # doctest: +IGNORE_EXCEPTION_DETAIL
Traceback (most recent call last):
InputError: --closed needs a mask (--mask); CT input is an open colon
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__, position
from .arrays import looks_binary
from .errors import InputError
from .geometry import ImageGeometry
from .parameters import Parameters, SegmentationParameters
from .progress import Progress
from .report import InputRecord

__all__ = [
    "BYTES_PER_VOXEL",
    "MODES",
    "CaseRequest",
    "LoadedCase",
    "estimate_memory_bytes",
    "load",
]

MODES = ("mask", "ct")
# processing needs about this many bytes per input voxel (measured peaks with headroom; benchmarks/)
BYTES_PER_VOXEL = {"ct": 40.0, "mask": 45.0}
READ_BYTES_PER_VOXEL = 4.0  # reading a file: its voxels once, at most 32 bits each


def _point(value, name: str) -> list[float] | None:
    if value is None:
        return None
    point = [float(x) for x in np.asarray(value, dtype=float).reshape(-1)]
    if len(point) != 3:
        msg = f"the {name} point needs three numbers (LPS mm), got {len(point)}"
        raise InputError(msg)
    return point


def _label(value) -> int:
    """A label value: a whole number (a manifest may give it as text)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if isinstance(value, bool) or not np.isfinite(number) or number != int(number):
        msg = f"--label must be a whole number (the label value of the lumen), got {value!r}"
        raise InputError(msg)
    return int(number)


@dataclass
class CaseRequest:
    """What to texture and how.

    Parameters
    ----------
    input
        An image file or DICOM folder (path), a 3D SimpleITK image, or a ``[z, y, x]`` numpy
        array with ``geometry``.
    geometry
        Grid of a numpy ``input``.
    mode
        ``"mask"`` (nonzero = lumen), ``"ct"`` (HU), or None: decided from the voxels.
    rectum, caecum, seeds
        Points in LPS mm (seeds: CT only).
    position
        Patient position for CT input (a name or DICOM code); None: the image's DICOM Patient
        Position, else supine.
    closed
        The lumen is a loop (mask input only).
    roi
        LPS box ``(x0, y0, z0, x1, y1, z1)`` to process (file or SimpleITK input).
    parameters, segmentation_parameters
        Stage parameters.
    node
        Name of the Slicer node the input came from (recorded in the report).
    description
        Where an in-memory input came from, for the report's ``input.path``.
    label
        Mask input: the one label value that is the lumen (a label map of several organs); None:
        every nonzero voxel.
    progress
        ``progress(stage, fraction)``, called with 0 and 1 round each stage.
    cancel
        Called between stages (and inside the long ones); returning True stops the run with
        :class:`CancelledError`.
    """

    input: str | os.PathLike | object
    geometry: ImageGeometry | None = None
    mode: str | None = None
    rectum: Sequence[float] | None = None
    caecum: Sequence[float] | None = None
    seeds: Sequence[Sequence[float]] = ()
    position: str | None = None
    closed: bool = False
    roi: Sequence[float] | None = None
    parameters: Parameters = field(default_factory=Parameters)
    segmentation_parameters: SegmentationParameters = field(default_factory=SegmentationParameters)
    node: str | None = None
    description: str | None = None
    label: int | None = None
    progress: Progress | None = field(default=None, repr=False, compare=False)
    cancel: Callable[[], bool] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.mode not in (None, *MODES):
            msg = f"mode must be one of {', '.join(MODES)} or None, got {self.mode!r}"
            raise InputError(msg)
        self.rectum = _point(self.rectum, "rectum")
        self.caecum = _point(self.caecum, "caecum")
        self.seeds = [_point(s, "seed") for s in self.seeds]
        self.closed = bool(self.closed)
        if self.position is not None:
            self.position = position.canonical(self.position)
        if self.roi is not None:
            roi = [float(x) for x in np.asarray(self.roi, dtype=float).reshape(-1)]
            shown = " ".join(f"{x:g}" for x in roi)
            if len(roi) != 6 or not np.all(np.isfinite(roi)):
                msg = f"--roi needs six finite numbers X0 Y0 Z0 X1 Y1 Z1 (LPS mm), got {shown}"
                raise InputError(msg)
            flat = [axis for axis, low, high in zip("XYZ", roi[:3], roi[3:]) if low == high]
            if flat:
                msg = (
                    f"the --roi box {shown} has zero volume ({', '.join(flat)} from = to); give two opposite "
                    "corners X0 Y0 Z0 X1 Y1 Z1 (LPS mm)"
                )
                raise InputError(msg)
            self.roi = roi
        if self.label is not None:
            self.label = _label(self.label)
        self.parameters = self.parameters or Parameters()
        self.segmentation_parameters = self.segmentation_parameters or SegmentationParameters()
        self.check_mode(self.mode)

    def check_mode(self, mode: str | None) -> None:
        """Refuse options that do not fit ``mode``."""
        if mode == "mask" and self.seeds:
            msg = "--seed is for CT input; with --mask the lumen is given"
            raise InputError(msg)
        if mode == "ct" and self.closed:
            msg = "--closed needs a mask (--mask); CT input is an open colon"
            raise InputError(msg)
        if mode == "ct" and self.label is not None:
            msg = "--label picks a label of a mask (--mask); CT input is segmented, not labelled"
            raise InputError(msg)

    @property
    def path(self) -> Path | None:
        """The input file or folder, when the input is one."""
        return Path(self.input) if isinstance(self.input, (str, os.PathLike)) else None

    def fingerprint(self, input_sha256: str | None = None, mode: str | None = None) -> dict:
        """Every input that changes the result; ``report.json`` stores it as ``request``.

        ``mode`` is the mode the run used (for a request that lets the voxels decide: the same
        input checksum decides the same way). A run folder is up to date for a request when its
        report's ``request`` equals this.
        """
        mode = self.mode or mode
        chosen = {"label": self.label} if self.label is not None else {}  # (absent: reports from before --label)
        return {
            "colontexture_version": __version__,
            "input_sha256": input_sha256,
            "mode": mode,
            "rectum": self.rectum,
            "caecum": self.caecum,
            "seeds": list(self.seeds),
            "position": self.position,
            "closed": self.closed,
            "roi": self.roi,
            "parameters": self.parameters.to_dict(),
            "segmentation_parameters": self.segmentation_parameters.to_dict() if mode == "ct" else None,
            **chosen,
        }


@dataclass
class LoadedCase:
    """A request's voxels, with what was decided on the way."""

    array: np.ndarray
    geometry: ImageGeometry
    mode: str
    position: str
    position_source: str
    source: InputRecord


def estimate_memory_bytes(path: str | os.PathLike, mode: str = "ct") -> float | None:
    """Peak memory a case will need, from the image header (None if the header gives no size)."""
    from .io import image_information  # (heavy: SimpleITK, only when a file is read)

    size = image_information(path)["size"]
    return None if size is None else float(np.prod(size)) * BYTES_PER_VOXEL[mode]


def _read(request: CaseRequest):
    """The request's image as a SimpleITK image (memory checked first), its path's sha256 and DICOM code."""
    from .io import (  # (heavy: SimpleITK, only when a file is read)
        check_memory,
        crop_to_roi,
        image_information,
        input_sha256,
        read_image,
    )

    worst = BYTES_PER_VOXEL["mask" if request.mode == "mask" else "ct"]
    path, sha256, code = request.path, None, ""
    if path is not None:
        header = image_information(path)
        if header["size"] is not None and request.roi is None:
            check_memory(int(np.prod(header["size"])), worst, f"'{path}'")
        elif header["size"] is not None:  # the whole image is read before --roi crops it
            check_memory(int(np.prod(header["size"])), READ_BYTES_PER_VOXEL, f"'{path}'", roi_helps=False)
        image = read_image(path)
        sha256, code = input_sha256(path), header.get("position", "")
    else:
        image = request.input
    if request.roi is not None:
        image = crop_to_roi(image, request.roi)
        check_memory(int(np.prod(image.GetSize())), worst, "the --roi box")
    return image, sha256, position.image_position_code(image) or code


PLAUSIBLE_SPACING_MM = (0.05, 20.0)  # CT voxels: finer is microscopy or metres read as millimetres


def _check_spacing(geometry: ImageGeometry) -> None:
    low, high = PLAUSIBLE_SPACING_MM
    spacing = np.asarray(geometry.spacing)
    if spacing.min() < low or spacing.max() > high:
        shown = " x ".join(f"{s:g}" for s in spacing)
        hint = " (metres? the file must give millimetres)" if spacing.max() < low else ""
        msg = f"the voxel spacing {shown} mm is outside {low:g}-{high:g} mm, implausible for a CT{hint}"
        raise InputError(msg)


def load(request: CaseRequest) -> LoadedCase:
    """Read (or take) the request's voxels, decide the mode and the patient position.

    Raises
    ------
    InputError
        For an unreadable or too large input, or options that do not fit the input.
    """
    from .io import image_to_array  # (heavy: SimpleITK, only when a file is read)

    if request.geometry is not None:
        if request.roi is not None:
            msg = "--roi needs a file or SimpleITK image input; crop the array instead"
            raise InputError(msg)
        array, geometry, sha256, code = np.asarray(request.input), request.geometry, None, ""
        if tuple(array.shape) != geometry.shape:
            msg = f"image shape {array.shape} does not match geometry shape {geometry.shape}"
            raise InputError(msg)
    else:
        import SimpleITK as sitk  # (heavy: SimpleITK, only for an image or file input)

        if request.path is None and not isinstance(request.input, sitk.Image):
            msg = "give the geometry of a numpy input (or pass a SimpleITK image or a file)"
            raise TypeError(msg)
        image, sha256, code = _read(request)
        array, geometry = image_to_array(image)
    _check_spacing(geometry)
    mode = request.mode or ("mask" if looks_binary(array) else "ct")
    request.check_mode(mode)
    if mode == "ct" and array.size and array.min() == array.max():
        msg = (
            f"the image holds one value ({array.flat[0]:g}) in every voxel: no contrast, nothing to segment; "
            "give the CT scan itself (or, for a segmentation, --mask)"
        )
        raise InputError(msg)
    chosen, source = position.choose(request.position, code)
    record = InputRecord(
        size=list(geometry.shape[::-1]),
        spacing=list(geometry.spacing),
        origin=list(geometry.origin),
        direction=list(geometry.direction),
        mode=mode,
        path=str(request.path.absolute()) if request.path is not None else request.description,
        sha256=sha256,
        roi_lps=request.roi,
        node=request.node,
    )
    return LoadedCase(array, geometry, mode, chosen, source, record)
