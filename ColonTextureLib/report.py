"""``report.json``: one typed record of a run, built in one place, read back through the same type.

The pipeline builds a :class:`Report` once, from what the stages return
(:func:`ColonTextureLib.pipeline.run`); front ends never edit it. Writers that add files to a run
folder (``run``, ``export``, ``report``) record them with :meth:`Report.with_outputs`, and readers
(``batch``'s skip test, the QC page, ``render``/``export``) go through :meth:`Report.read`.

Schema, version :data:`REPORT_VERSION` (keys in this order; all lengths in mm, times in s):

- ``report_version``, ``colontexture_version``, ``created_utc``
- ``input``: ``size`` (x, y, z voxels), ``spacing``, ``origin``, ``direction`` (LPS), ``mode``
  (``mask``/``ct``), ``path``, ``sha256``, ``roi_lps``, and ``node`` for a Slicer node
- ``parameters`` (every pipeline parameter), ``closed``, ``endpoints`` (per end: ``source``,
  ``requested_lps``, ``snapped_mm``, ``used_lps``), ``components``, ``counts`` (of the lumen as
  meshed: after the handle cuts)
- ``centreline_length_mm``, ``centreline_grid_factor``, ``centreline_extension``,
  ``texture_v_repeats``, ``centreline_holonomy_deg``, ``laplace``, ``surface`` (``grid_factor``:
  the grid contoured, 1 or 2, and ``grid_factor_requested``; ``walls_held``; ``contour_triangles``; ``decimation``,
  the fraction of them removed; ``defects``, what keeps the mesh from being one closed, consistently
  oriented 2-manifold, each counted (all 0 but where a warning says so); ``mesh_repair``, how the
  surface stage repaired one, or null; ``patch``: null where the lumen was meshed whole, else how
  the surface of a lumen cut after its mesh was begun was made from that mesh, ``boxes`` meshed
  again round the cuts and ``replaced_triangles``, or ``refused``, why it was meshed whole instead),
  ``quality`` (of the map written, after the map repair; the paper's map's counts are
  ``repairs.map.before``), ``timings_s``,
  ``peak_rss_mb`` (each stage's largest resident memory of the process, MB; sampled every 20 ms, on
  Linux; empty elsewhere; and ``total``, the operating system's peak for the process and its
  children, ``ru_maxrss`` or ``VmHWM``, which no stage's exceeds; where the system keeps one)
- ``topology`` of ``colon.vtp``: ``components``, ``euler_characteristic``, ``genus``,
  ``boundary_edges``, ``boundary_loops``, ``non_manifold_edges``, the same ``before_repair`` (the
  mask's surface before the handle cuts) and ``target_genus`` (0, or 1 for a closed loop)
- ``repairs``: ``handles`` (``applied``; ``repairs``: every handle repaired, each ``kind``
  (``strand``, ``pinhole``, ``contact`` or ``shortcut``), ``repair`` (``cut``: lumen voxels removed,
  or ``fill``: background voxels added), ``voxels``, ``position_lps``, ``s_mm`` and ``v`` (its
  place along the centreline; a cut's two sides); ``counts`` per kind; ``cuts``: the contact cuts,
  each ``kind`` (``contact`` or ``shortcut``), ``position_lps``, ``s_mm``, ``v``, ``voxels``, or
  ``refused``; ``removed_voxels``, ``added_voxels``, ``refused``, ``detached_voxels``) and ``map``
  (defect counts ``before`` and ``after``, ``changed_vertices``, ``regions``, ``dv_mm``/``du_mm``
  (how far the changed vertices moved along V and around U), largest jumps per mm before and after)
- ``segmentation`` (CT input only: thresholds, position and where it came from, seeds, parameters)
- ``normal_map`` (only when one was baked: ``run --bake-normal-map`` or ``bake``): ``file``, ``width``,
  ``height``, ``texel_mm``, ``bits``, ``covered_texels``, ``hit_texels``, ``hit_fraction``,
  ``no_hit_texels``, ``source_surface`` (in words), ``source_smoothing_mm``, ``detail_gate``,
  ``ray_mm``, ``ray_step_mm``, ``frame``, ``closed``, ``by`` (the command that baked it)
- ``warnings``: one object each, ``code``, ``message`` and ``threshold`` (where it has one), the
  codes those of :data:`ColonTextureLib.warning_table.WARNINGS`: input that textured but maybe not
  as meant (a kept part holding less than half the lumen, several label values without a label
  chosen, a loop run open, a centreline that follows only part of the lumen) and what the repairs
  left (handles, refused cuts, folds or tears, mesh defects); empty when the map is perfect
- ``request``: every input that changes the result (see
  :meth:`ColonTextureLib.request.CaseRequest.fingerprint`); a run folder is up to date for a
  request when they are equal
- ``outputs``: the files the tool wrote, ``{name: {"sha256", "bytes", "by"}}`` (names relative to
  the run folder, or absolute for files written elsewhere)

Version 3 holds the warnings as objects and the handles' ``repairs``; a version 2 report's warning
lines read as warnings with no code. Version 1 (no ``report_version``, ``topology``, ``repairs``,
``request`` or ``outputs``) reads as version 1 with those empty; a report without ``warnings``
(written before they were) reads with none, and one without ``surface`` (written before the surface
could be contoured on a coarser grid) with that section empty.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__, warning_table
from .errors import InputError
from .files import input_sha256

__all__ = ["REPORT_NAME", "REPORT_VERSION", "InputRecord", "Report", "file_record", "json_default"]

REPORT_VERSION = 3
REPORT_NAME = "report.json"


@dataclass(frozen=True)
class InputRecord:
    """The input image: its grid (LPS) and where it came from."""

    size: list[int]
    spacing: list[float]
    origin: list[float]
    direction: list[float]
    mode: str = "mask"
    path: str | None = None
    sha256: str | None = None
    roi_lps: list[float] | None = None
    node: str | None = None  # the Slicer node it came from

    def to_dict(self) -> dict:
        values = dataclasses.asdict(self)
        if values["node"] is None:
            del values["node"]
        return values


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


@dataclass(frozen=True)
class Report(Mapping):
    """A run's record. Reads like the JSON mapping it writes (``report["quality"]``), and is never edited."""

    input: InputRecord
    parameters: dict
    closed: bool
    endpoints: dict
    components: dict
    counts: dict
    centreline_length_mm: float
    centreline_grid_factor: int
    centreline_extension: dict
    texture_v_repeats: float
    centreline_holonomy_deg: float
    laplace: dict
    surface: dict
    quality: dict
    timings_s: dict
    peak_rss_mb: dict = field(default_factory=dict)
    topology: dict = field(default_factory=dict)
    repairs: dict = field(default_factory=dict)
    segmentation: dict | None = None
    normal_map: dict | None = None
    conformal: dict | None = None
    warnings: list = field(default_factory=list)
    request: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)
    report_version: int = REPORT_VERSION
    colontexture_version: str = __version__
    created_utc: str = field(default_factory=_now)

    _FIRST = ("report_version", "colontexture_version", "created_utc")
    _OPTIONAL = ("segmentation", "normal_map", "conformal")  # sections written only when there is something in them

    def to_dict(self) -> dict:
        """The JSON form (sections in schema order; ``segmentation`` only for CT input)."""
        values = {name: getattr(self, name) for name in self._FIRST}
        for spec in dataclasses.fields(self):
            if spec.name in self._FIRST or (spec.name in self._OPTIONAL and getattr(self, spec.name) is None):
                continue
            value = getattr(self, spec.name)
            values[spec.name] = value.to_dict() if isinstance(value, InputRecord) else value
        return json.loads(json.dumps(values, default=json_default))

    # read-only mapping over the JSON form, so readers index it as they index report.json
    def __getitem__(self, key: str):
        return self.to_dict()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.to_dict())

    def __len__(self) -> int:
        return len(self.to_dict())

    @classmethod
    def from_dict(cls, values: dict) -> Report:
        known = {f.name for f in dataclasses.fields(cls)}
        given = {k: v for k, v in values.items() if k in known}
        given["input"] = InputRecord(**{k: v for k, v in values.get("input", {}).items() if k in _INPUT_FIELDS})
        given.setdefault("report_version", 1)
        given.setdefault("surface", {})  # older reports have no surface section
        given["warnings"] = [warning_table.normalise(w) for w in given.get("warnings") or []]  # (older: lines)
        return cls(**given)

    @property
    def warning_messages(self) -> list[str]:
        """The warnings' messages, one line each."""
        return warning_table.messages(self.warnings)

    @classmethod
    def read(cls, folder_or_file: str | os.PathLike) -> Report:
        """The report of a run folder (or a ``report.json`` path).

        Raises
        ------
        InputError
            When it is missing or not a report this tool wrote.
        """
        path = Path(folder_or_file)
        if not path.exists():
            msg = f"'{path}' does not exist; give a folder written by 'colontexture run'"
            raise InputError(msg)
        if path.is_dir():
            path = path / REPORT_NAME
        try:
            values = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(values, dict):
                msg = f"holds a JSON {type(values).__name__}, not an object"
                raise TypeError(msg)
            return cls.from_dict(values)
        except FileNotFoundError:
            msg = f"'{path.parent}' has no {REPORT_NAME}; give a folder written by 'colontexture run'"
            raise InputError(msg) from None
        except (OSError, ValueError, TypeError, KeyError, AttributeError) as error:
            msg = f"'{path}' is not a ColonTexture report ({type(error).__name__}); run 'colontexture run' again"
            raise InputError(msg) from error

    def write(self, folder: str | os.PathLike) -> Path:
        """Write ``folder/report.json`` atomically (a temporary file beside it, then a rename)."""
        target = Path(folder) / REPORT_NAME
        temporary = target.with_name(f".{REPORT_NAME}.partial-{os.getpid()}")
        temporary.write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")
        os.replace(temporary, target)
        return target

    def with_outputs(self, files: dict[str, Path], *, by: str, base: str | os.PathLike | None = None) -> Report:
        """A copy that also names ``files`` (``{name: path}``) as outputs written ``by`` a command.

        Names are relative to ``base`` (the run folder) when the file lies inside it.
        """
        outputs = dict(self.outputs)
        for name, path in files.items():
            key = name
            if base is not None:
                with_base = Path(path).absolute()
                try:
                    key = str(with_base.relative_to(Path(base).absolute()))
                except ValueError:
                    key = str(with_base)
            outputs[key] = {**file_record(path), "by": by}
        return dataclasses.replace(self, outputs=outputs)


_INPUT_FIELDS = {f.name for f in dataclasses.fields(InputRecord)}


def file_record(path: str | os.PathLike) -> dict:
    """``{"sha256", "bytes"}`` of a file."""
    return {"sha256": input_sha256(path), "bytes": Path(path).stat().st_size}


def json_default(value):
    """JSON form of NumPy scalars and arrays, paths and reports (``json.dumps(..., default=json_default)``)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (Report, InputRecord)):
        return value.to_dict()
    msg = f"{type(value).__name__} is not JSON serialisable"
    raise TypeError(msg)
