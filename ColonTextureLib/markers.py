"""Markers: named places on the colon wall, given in LPS or in (U, V), one JSON format for every front end.

A markers file (``M.json``) is an object with ``markers``, a list of objects that each have a
``name`` and at least one of ``lps`` (``[x, y, z]``, mm) and ``uv`` (``[U, V]``); ``arc_length_mm``
(along the centreline from the rectum) and ``distance_mm`` (from the given LPS point to the wall)
are filled in by :func:`place_markers` and ignored on input. The JSON schema is
:data:`MARKERS_SCHEMA`; ``colontexture locate`` prints one marker's place in the same keys, and
``colontexture unfold --markers`` draws them.

Example::

    {"markers": [
        {"name": "polyp 1", "lps": [12.5, -40.0, 103.2]},
        {"name": "landmark", "uv": [0.25, 0.6]}
    ]}
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["FARTHEST_POINT_MM", "MARKERS_SCHEMA", "MARKER_RADIUS_MM", "Marker", "check_near_wall", "markers_from_json",
           "markers_to_json", "place_markers", "read_markers", "write_markers"]  # fmt: skip

# radius of the disc ``export --markers`` paints round each marker on the wall: a 6 mm polyp, the smallest
# size CT colonography reports (here, without VTK, so the CLI's --help reads it cheaply)
MARKER_RADIUS_MM = 3.0
FARTHEST_POINT_MM = 1000.0  # a point given in LPS this far outside the colon's bounding box is refused (a typo)

_NUMBER = {"type": "number"}
MARKERS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "https://colontexture.org/schemas/markers-1.json",
    "title": "ColonTexture markers",
    "description": "Named places on the colon wall, in LPS mm and/or texture coordinates (U in [0, 2), V in [0, 1]).",
    "type": "object",
    "required": ["markers"],
    "properties": {
        "markers": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["name"],
                "anyOf": [{"required": ["lps"]}, {"required": ["uv"]}],
                "properties": {
                    "name": {"type": "string", "minLength": 1},
                    "lps": {"type": "array", "items": _NUMBER, "minItems": 3, "maxItems": 3,
                            "description": "LPS mm (given, or the wall point of uv)"},
                    "uv": {"type": "array", "items": _NUMBER, "minItems": 2, "maxItems": 2,
                           "description": "texture coordinates (U, V) of the marker's wall point"},
                    "arc_length_mm": {"type": "number", "description": "V x the centreline length (output)"},
                    "distance_mm": {"type": "number", "minimum": 0,
                                    "description": "from the given LPS point to the wall (output)"},
                },
                "additionalProperties": True,
            },
        }
    },
}  # fmt: skip


@dataclass(frozen=True)
class Marker:
    """A named place: its LPS point and/or (U, V); arc length and distance once placed."""

    name: str
    lps: tuple[float, float, float] | None = None
    uv: tuple[float, float] | None = None
    arc_length_mm: float | None = None
    distance_mm: float | None = None

    def to_json(self) -> dict:
        out: dict = {"name": self.name}
        if self.lps is not None:
            out["lps"] = [round(float(c), 4) for c in self.lps]
        if self.uv is not None:
            out["uv"] = [round(float(c), 7) for c in self.uv]
        if self.arc_length_mm is not None:
            out["arc_length_mm"] = round(float(self.arc_length_mm), 4)
        if self.distance_mm is not None:
            out["distance_mm"] = round(float(self.distance_mm), 4)
        return out


def _numbers(value, count: int, where: str, key: str) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != count:
        msg = f"{where}: '{key}' must be a list of {count} numbers, got {json.dumps(value)[:60]}"
        raise InputError(msg)
    if not all(isinstance(c, (int, float)) and not isinstance(c, bool) and _finite(c) for c in value):
        msg = f"{where}: '{key}' must hold finite numbers, got {json.dumps(value)[:60]}"
        raise InputError(msg)
    return tuple(float(c) for c in value)


def _finite(number) -> bool:
    try:
        return math.isfinite(float(number))
    except OverflowError:  # (an integer too large for a float)
        return False


def check_near_wall(wall_points: np.ndarray, points: np.ndarray, names: Sequence[str]) -> None:
    """Refuse a point more than :data:`FARTHEST_POINT_MM` outside the bounding box of ``wall_points``.

    Raises
    ------
    InputError
        Naming the first such point (``names[k]``) and how far outside it lies.
    """
    low, high = wall_points.min(axis=0), wall_points.max(axis=0)
    gap = np.maximum(np.maximum(low - points, points - high), 0.0)
    largest = gap.max(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):  # (scaled: a point 1e200 mm away has a finite distance)
        outside = largest * np.sqrt(np.nan_to_num(np.sum((gap / largest[:, None]) ** 2, axis=1), nan=0.0))
    far = np.flatnonzero(~(outside <= FARTHEST_POINT_MM))
    if far.size:
        k = far[0]
        msg = (f"{names[k]} lies {outside[k]:.4g} mm outside the colon's bounding box (more than "
               f"{FARTHEST_POINT_MM:g} mm: check its units and its coordinate system, LPS)")  # fmt: skip
        raise InputError(msg)


def markers_from_json(value, *, source: str = "markers") -> list[Marker]:
    """Markers from their JSON form (:data:`MARKERS_SCHEMA`; a bare list of markers is taken too).

    Raises
    ------
    InputError
        Naming the marker and what is wrong with it.
    """
    items = value.get("markers") if isinstance(value, dict) else value
    if not isinstance(items, list):
        msg = f"{source}: expected an object with a 'markers' list (see the README's markers format)"
        raise InputError(msg)
    markers, names = [], set()
    for number, item in enumerate(items, start=1):
        where = f"{source}: marker {number}"
        if not isinstance(item, dict):
            msg = f"{where} is not an object"
            raise InputError(msg)
        name = item.get("name")
        if not isinstance(name, str) or not name.strip():
            msg = f"{where} has no 'name'"
            raise InputError(msg)
        where = f"{source}: marker '{name}'"
        if name in names:
            msg = f"{where} appears twice; names must be unique"
            raise InputError(msg)
        names.add(name)
        lps = _numbers(item["lps"], 3, where, "lps") if item.get("lps") is not None else None
        uv = _numbers(item["uv"], 2, where, "uv") if item.get("uv") is not None else None
        if lps is None and uv is None:
            msg = f"{where} has neither 'lps' nor 'uv'"
            raise InputError(msg)
        markers.append(Marker(name, lps, uv))
    return markers


def read_markers(path: str | os.PathLike) -> list[Marker]:
    """Read a markers file (UTF-8 JSON, :data:`MARKERS_SCHEMA`).

    Raises
    ------
    InputError
        An unreadable file, bad JSON or a bad marker.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as error:
        msg = f"cannot read the markers file '{path}': {getattr(error, 'strerror', None) or error}"
        raise InputError(msg) from error
    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        msg = f"the markers file '{path}' is not JSON: {error.msg} at line {error.lineno}"
        raise InputError(msg) from error
    return markers_from_json(value, source=str(path))


def markers_to_json(markers: Sequence[Marker]) -> dict:
    """The JSON form of markers (:data:`MARKERS_SCHEMA`)."""
    return {"markers": [marker.to_json() for marker in markers]}


def write_markers(markers: Sequence[Marker], path: str | os.PathLike) -> Path:
    """Write markers as JSON, atomically (an existing file is replaced whole or not at all)."""
    from .files import atomic_file  # (imported here: the command line loads markers at start-up)

    path = Path(path)
    with atomic_file(path) as temporary:
        temporary.write_text(json.dumps(markers_to_json(markers), indent=1) + "\n", encoding="utf-8")
    return path


def place_markers(surface, markers: Sequence[Marker]) -> list[Marker]:
    """Each marker with both its wall point and its (U, V), its arc length and distance to the wall.

    A marker given in LPS is carried to the closest wall point (its ``lps`` stays the point given;
    ``distance_mm`` says how far it was from the wall); one given only in (U, V) gets the wall
    point of that (U, V) (distance 0). A marker with both is placed by its LPS point.

    Parameters
    ----------
    surface
        The textured surface or its :class:`~ColonTextureLib.unfold.WallChart`.
    markers
        As read by :func:`read_markers`.

    Raises
    ------
    InputError
        A (U, V) that no wall point has (V outside the colon's range).
    """
    from .unfold import (  # (heavy: VTK and SciPy; the command line loads markers at start-up)
        lps_to_uv,
        uv_to_lps,
        wall_chart,
    )

    chart = wall_chart(surface)
    placed = []
    by_lps = [m for m in markers if m.lps is not None]
    by_uv = [m for m in markers if m.lps is None]
    if by_lps:
        given = np.array([m.lps for m in by_lps], dtype=float)
        check_near_wall(chart.points, given, [f"marker '{m.name}'" for m in by_lps])
        uv, distance = lps_to_uv(chart, given)
        for m, value, d in zip(by_lps, uv, distance):
            placed.append(Marker(m.name, m.lps, tuple(value), float(value[1] * chart.length_mm), float(d)))
    if by_uv:
        wanted = np.array([m.uv for m in by_uv])
        low, high = chart.v_range
        for m, (_, v) in zip(by_uv, wanted):
            if not chart.closed and not -1e-9 <= v <= 1.0 + 1e-9:
                msg = f"marker '{m.name}': V must be between 0 and 1 (this colon's wall spans {low:.4f} to {high:.4f})"
                raise InputError(msg)
        wall = uv_to_lps(chart, wanted, nearest=True)
        for m, point, value in zip(by_uv, wall.points, wanted):
            u, v = float(np.mod(value[0], 2.0)), float(np.mod(value[1], 1.0) if chart.closed else value[1])
            placed.append(Marker(m.name, tuple(point), (u, v), v * chart.length_mm, 0.0))
    order = {m.name: i for i, m in enumerate(markers)}
    return sorted(placed, key=lambda m: order[m.name])
