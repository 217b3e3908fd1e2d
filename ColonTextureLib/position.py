"""Patient position: where gravity points, so the vertical filter knows which way fluid settles.

One place for the names, the DICOM Patient Position codes (0018,5100) and the gravity vectors;
the CT segmentation, the run folder's reader, the CLI, batch manifests, the Slicer module and the
synthetic CT phantom all use it.

Examples
--------
>>> from ColonTextureLib import position
>>> position.canonical("HFP")
'prone'
>>> position.gravity_lps("supine").tolist()
[0.0, 1.0, 0.0]
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = [
    "DEFAULT",
    "DICOM_CODES",
    "DICOM_TAG",
    "GRAVITY_LPS",
    "POSITIONS",
    "canonical",
    "choose",
    "gravity_lps",
    "image_position_code",
]

# gravity as a unit vector in LPS for each patient position (LPS: +x left, +y posterior, +z superior)
GRAVITY_LPS = {
    "supine": (0.0, 1.0, 0.0),  # lying on the back: fluid pools posteriorly
    "prone": (0.0, -1.0, 0.0),  # on the front: anteriorly
    "left-decubitus": (1.0, 0.0, 0.0),  # on the left side: towards patient left
    "right-decubitus": (-1.0, 0.0, 0.0),
}
POSITIONS = tuple(GRAVITY_LPS)
DEFAULT = "supine"

DICOM_TAG = "0018|5100"  # Patient Position, as SimpleITK names it
DICOM_CODES = {
    "HFS": "supine",
    "FFS": "supine",
    "HFP": "prone",
    "FFP": "prone",
    "HFDL": "left-decubitus",
    "FFDL": "left-decubitus",
    "HFDR": "right-decubitus",
    "FFDR": "right-decubitus",
}


def canonical(position: str) -> str:
    """The position's name (``supine``, ...) from a name or a DICOM Patient Position code.

    Raises
    ------
    InputError
        For anything else, naming what is accepted.
    """
    text = str(position).strip()
    name = DICOM_CODES.get(text.upper(), text.lower())
    if name not in GRAVITY_LPS:
        msg = f"unknown patient position {position!r} (use {', '.join(POSITIONS)} or a DICOM code like HFS)"
        raise InputError(msg)
    return name


def gravity_lps(position: str) -> np.ndarray:
    """Unit gravity vector (LPS) for a position name or DICOM code."""
    return np.asarray(GRAVITY_LPS[canonical(position)])


def image_position_code(image) -> str:
    """The DICOM Patient Position code a SimpleITK image (or image reader) carries, or ``""``."""
    return image.GetMetaData(DICOM_TAG).strip() if image.HasMetaDataKey(DICOM_TAG) else ""


def choose(requested: str | None, dicom_code: str = "") -> tuple[str, str]:
    """The position to use and where it came from: the request, else the DICOM tag, else the default."""
    if requested:
        return canonical(requested), "--position"
    if dicom_code.upper() in DICOM_CODES:
        return DICOM_CODES[dicom_code.upper()], "DICOM Patient Position"
    return DEFAULT, f"default ({DEFAULT})"
