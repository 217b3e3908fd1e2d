"""Every warning a run can give, in one table: its code, its message and the threshold it fires at.

A run's ``report.json`` holds its warnings as objects ``{"code", "message", "threshold"}`` (the
threshold only where the warning has one); the command line prints each as a ``warning:`` line,
the Slicer module lists them. Reports written before the table (``report_version`` 2 or older)
held plain lines: :func:`normalise` reads those as warnings with no code.

Examples
--------
>>> entry = make("handles-left", left=2.0, genus=2.0, target=0.0)
>>> entry["code"], entry["threshold"], entry["message"][:44]
('handles-left', 0.0, 'the surface keeps 2 handles (genus 2, target')
>>> message_of("an old report's line")
"an old report's line"
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["WARNINGS", "WarningSpec", "code_of", "make", "message_of", "messages", "normalise"]


@dataclass(frozen=True)
class WarningSpec:
    """One warning: a stable ``code``, its ``message`` (a format string of the values it reports)
    and the ``threshold`` it fires above (None: it fires whenever its condition holds)."""

    code: str
    message: str
    threshold: float | None = None
    unit: str = ""


WARNINGS = {
    spec.code: spec
    for spec in (
        WarningSpec(
            "several-labels",
            "the mask holds {count} label values ({shown}); all nonzero voxels were taken as the lumen: "
            "give --label N to texture one label",
        ),
        WarningSpec(
            "small-part-kept",
            "the part of the lumen textured holds only {percent:.0f} % of the mask's {total} lumen voxels ({parts} "
            "separate parts, the rest discarded); check the segmentation, or put --rectum and --caecum in the part "
            "to texture",
            0.5,
            "of the lumen voxels",
        ),
        WarningSpec(
            "second-part-left",
            "a second separate part of the lumen ({voxels} voxels, {percent:.0f} % of the part textured) was left "
            "untextured; check the segmentation, or put --rectum and --caecum in the part to texture",
            0.1,
            "of the part textured",
        ),
        WarningSpec(
            "loop-run-open",
            "the lumen looks like a closed loop (one handle, joining the centreline's two ends, was cut to open "
            "it); if it is one, run with --closed",
        ),
        WarningSpec(
            "surface-beyond-ends",
            "the centreline is {length:.0f} mm long but {percent:.0f} % of the surface lies beyond its ends "
            "(rectum and caecum {apart:.0f} mm apart): it follows only part of the lumen; place --rectum and "
            "--caecum at the colon's two ends",
            0.25,
            "of the surface",
        ),
        WarningSpec(
            "short-centreline",
            "the centreline is {length:.0f} mm long, less than half the lumen's longest path ({diameter:.0f} mm): "
            "it follows only part of the lumen; place the rectum and caecum points (--rectum, --caecum) at the "
            "colon's two ends",
            0.5,
            "of the lumen's longest geodesic path",
        ),
        WarningSpec(
            "map-defects",
            "the texture map folds on {folded} triangles ({folded_percent:.2f} %) and tears on {tears} edges "
            "({tears_percent:.2f} %): check the rectum and caecum points and the segmentation",
            0.001,
            "of the triangles (folds) or edges (tears)",
        ),
        WarningSpec(
            "map-defects-left",
            "the texture map still folds on {folded} triangles and tears on {tears} edges after its repair (a "
            "nearly perfect map: the texture is discontinuous there)",
            0.0,
            "triangles or edges",
        ),
        WarningSpec(
            "handles-left",
            "the surface keeps {left:g} handles (genus {genus:g}, target {target:g}): the map is not continuous "
            "across them; check the segmentation",
            0.0,
            "handles",
        ),
        WarningSpec(
            "cut-refused",
            "{refused} handle cuts were refused (each would disconnect the rectum from the caecum): the surface "
            "keeps those handles",
            0.0,
            "cuts",
        ),
        WarningSpec(
            "mesh-defects",
            "colon.vtp is not one closed, consistently oriented 2-manifold: {defects}",
            0.0,
            "defects",
        ),
    )
}


def make(code: str, **values) -> dict:
    """The report's object for warning ``code`` with the values its message reports."""
    spec = WARNINGS[code]
    entry = {"code": code, "message": spec.message.format(**values)}
    if spec.threshold is not None:
        entry["threshold"] = spec.threshold
    return entry


def normalise(entry) -> dict:
    """A report's warning as an object (an older report's plain line: no code)."""
    if isinstance(entry, str):
        return {"code": None, "message": entry}
    return dict(entry)


def message_of(entry) -> str:
    """The line a warning prints (an object's message, or an older report's plain line)."""
    return entry if isinstance(entry, str) else str(entry.get("message", ""))


def code_of(entry) -> str | None:
    """A warning's code (None for an older report's plain line)."""
    return None if isinstance(entry, str) else entry.get("code")


def messages(entries) -> list[str]:
    """The lines of a report's warnings, in order."""
    return [message_of(entry) for entry in entries or []]
