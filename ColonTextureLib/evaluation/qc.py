"""A visual quality-control report per case: ``DIR/report.html`` with PNG figures beside it.

It shows the colon from outside and from two endoscopic positions with a checkerboard, the
flattened chart (triangles in U, V coloured by conformality K), histograms of stretch and K,
the centreline over a projection of the lumen, and the numbers with a verdict per check, so a
person sees at once whether a case is fit for the simulator. The page references only the
files beside it.
"""

from __future__ import annotations

import html
import string
from pathlib import Path

import numpy as np
import vtk
from vtk.util import numpy_support

from ..arrays import polydata_points, polydata_triangles
from ..outputs.render import render_png, resources_dir
from ..report import Report
from . import quality

__all__ = ["CHECKS", "QC_FILES", "write_qc_report"]

# (report key, label, limit, how to compare): what "fit for the simulator" means here
CHECKS = (
    ("folded_fraction", "folded triangles", 0.001, "at most 0.1 % of the triangles fold in (U, V)"),
    ("tears", "tears", 0, "no edge jumps in U or V"),
    ("unresolved_surface_voxels", "unresolved surface voxels", 0, "every surface voxel reaches the centreline"),
    ("conformality_above_2_fraction", "triangles with K > 2", 0.25, "at most a quarter of the triangles stretch 2:1"),
)

_FIGURES = (
    "qc_outside.png",
    "qc_endoscopic_1.png",
    "qc_endoscopic_2.png",
    "qc_chart.png",
    "qc_histograms.png",
    "qc_centreline.png",
)
QC_FILES = ("report.html", *_FIGURES)  # what write_qc_report writes into a run folder


def _arrays(surface: vtk.vtkPolyData):
    uv = numpy_support.vtk_to_numpy(surface.GetPointData().GetTCoords()).astype(float)
    return polydata_points(surface), polydata_triangles(surface), uv[:, 0], uv[:, 1]


def _figure_chart(points, triangles, u, v, length, mean_radius, closed, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import colors, pyplot
    from matplotlib.collections import PolyCollection

    chart = quality.chart_coordinates(triangles, u, v, radius_mm=mean_radius, length_mm=length, closed=closed)
    k = quality.triangle_distortion(points, triangles, chart)["conformality"]
    folded, _, _ = quality.folded_triangles(chart)
    figure, axis = pyplot.subplots(figsize=(12, 3.6), dpi=110)
    polygons = chart / np.array([np.pi * mean_radius, length])  # back to (U, V) units
    collection = PolyCollection(
        polygons[:, :, ::-1],
        array=np.nan_to_num(k, nan=50.0),
        cmap="viridis",
        norm=colors.LogNorm(vmin=1.0, vmax=4.0),
        edgecolors="none",
    )
    axis.add_collection(collection)
    if folded.any():
        axis.add_collection(PolyCollection(polygons[folded][:, :, ::-1], facecolors="red", edgecolors="red"))
    axis.set_xlim(0, 1)
    axis.set_ylim(0, 2)
    axis.set_xlabel("V (rectum 0 -> caecum 1)")
    axis.set_ylabel("U")
    axis.set_title(f"flattened chart coloured by conformality K ({int(folded.sum())} folded triangles in red)")
    figure.colorbar(collection, ax=axis, label="K")
    figure.tight_layout()
    figure.savefig(path)
    pyplot.close(figure)


def _figure_histograms(points, triangles, u, v, length, mean_radius, closed, path: Path) -> None:
    from matplotlib import pyplot

    chart = quality.chart_coordinates(triangles, u, v, radius_mm=mean_radius, length_mm=length, closed=closed)
    per = quality.triangle_distortion(points, triangles, chart)
    valid = np.isfinite(per["l2"])
    scale = np.sqrt(np.sum(per["area_chart"][valid]) / np.sum(per["area_3d"][valid]))
    figure, axes = pyplot.subplots(1, 2, figsize=(10, 3.4), dpi=110)
    axes[0].hist(np.clip(per["l2"][valid] * scale, 0, 4), bins=80, color="#3b75af")
    axes[0].set_xlabel("L2 stretch per triangle (1 = ideal)")
    axes[1].hist(np.clip(per["conformality"][valid], 1, 6), bins=80, color="#518d3b")
    axes[1].set_xlabel("conformality K per triangle (1 = conformal)")
    for axis in axes:
        axis.set_ylabel("triangles")
        axis.set_yscale("log")
    figure.tight_layout()
    figure.savefig(path)
    pyplot.close(figure)


def _figure_centreline(points: np.ndarray, line: np.ndarray, lumen_lps: np.ndarray | None, path: Path) -> None:
    """Coronal view from the front (patient right on the left, superior up): lumen projection and centreline."""
    from matplotlib import pyplot

    source = lumen_lps if lumen_lps is not None else points
    x, z = source[:, 0], source[:, 2]
    bins = (np.arange(x.min() - 5, x.max() + 5, 1.5), np.arange(z.min() - 5, z.max() + 5, 1.5))
    projection, _, _ = np.histogram2d(x, z, bins=bins)
    from scipy import ndimage

    projection = ndimage.gaussian_filter(projection, 0.8)  # no moire between voxel and pixel grids
    figure, axis = pyplot.subplots(figsize=(6, 7), dpi=110)
    axis.imshow(
        np.log1p(projection.T), origin="lower", cmap="gray", extent=(bins[0][0], bins[0][-1], bins[1][0], bins[1][-1])
    )
    axis.plot(line[:, 0], line[:, 2], color="#ff5a36", linewidth=1.6)
    axis.plot(line[0, 0], line[0, 2], "o", color="#ffd23f", label="V = 0 (rectum)")
    axis.plot(line[-1, 0], line[-1, 2], "s", color="#36c5ff", label="V = 1 (caecum)")
    axis.set_xlabel("patient right  <-  x (mm, LPS)  ->  patient left")
    axis.set_ylabel("z (mm, superior up)")
    kind = "maximum-intensity projection of the lumen" if lumen_lps is not None else "projection of the surface"
    axis.set_title(f"centreline over a {kind}", fontsize=9)
    axis.legend(loc="lower right", fontsize=8)
    figure.tight_layout()
    figure.savefig(path)
    pyplot.close(figure)


def _lumen_points(folder: Path, report: Report, lumen, lumen_geometry) -> np.ndarray | None:
    if lumen is None:
        candidates = [folder / "segmentation.nrrd"]
        if report.input.mode == "mask" and report.input.path:
            candidates.append(Path(report.input.path))
        for candidate in candidates:
            if candidate.is_file():
                from ..io import image_to_array, read_image

                lumen, lumen_geometry = image_to_array(read_image(candidate))
                break
    if lumen is None:
        return None
    voxels = np.argwhere(np.asarray(lumen) != 0)
    if len(voxels) > 2_000_000:  # a projection needs no more
        voxels = voxels[:: len(voxels) // 2_000_000 + 1]
    return lumen_geometry.zyx_to_lps(voxels)


def _verdicts(report: Report) -> list[tuple[str, str, str, bool]]:
    rows = []
    numbers = report.quality
    for key, label, limit, meaning in CHECKS:
        value = numbers.get(key)
        if value is None:
            continue
        ok = value <= limit
        shown = f"{100 * value:.2f} %" if key.endswith("fraction") else f"{value}"
        rows.append((label, shown, meaning, ok))
    return rows


def _repair_rows(report: Report) -> str:
    """Table rows saying where the handle repair cut and what the map repair changed."""
    topology, repairs = report.topology, report.repairs
    rows = []
    if topology:
        before = topology.get("before_repair", topology)
        rows.append(("genus (before → after repair)", f"{before.get('genus')} → {topology.get('genus')}"))
    for cut in repairs.get("handles", {}).get("cuts", []):
        if "position_lps" in cut:
            where = ", ".join(f"{x:.1f}" for x in cut["position_lps"])
            rows.append(
                (f"{cut['kind']} cut at LPS ({where}) mm", f"separates V {cut['v'][0]:.3f} | {cut['v'][1]:.3f}, "
                 f"{cut['voxels']} voxels")
            )  # fmt: skip
    mapped = repairs.get("map", {})
    if mapped.get("before"):
        rows.append(
            ("map repair: folded / torn (before → after)",
             f"{mapped['before']['folded']} / {mapped['before']['torn']} → {mapped['after']['folded']} / "
             f"{mapped['after']['torn']}, {mapped['changed_vertices']} vertices moved")
        )  # fmt: skip
    return "\n".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(v))}</td></tr>" for k, v in rows)


def write_qc_report(
    folder: str | Path, *, report: Report | None = None, lumen=None, lumen_geometry=None, size=(640, 480)
) -> list[Path]:
    """Write ``report.html`` and its figures into a run folder.

    Parameters
    ----------
    folder
        A folder with ``colon.vtp`` and ``centreline.vtp``.
    report
        The run's report (default: the folder's ``report.json``).
    lumen, lumen_geometry
        Optional lumen mask for the projection (else ``segmentation.nrrd`` or the input mask
        named in the report, else a projection of the surface).
    size
        Rendering size in pixels.

    Returns
    -------
    list of Path
        The HTML file, then its figures.
    """
    from ..io import read_polydata

    folder = Path(folder)
    surface = read_polydata(folder / "colon.vtp")
    centreline = read_polydata(folder / "centreline.vtp")
    report = report if report is not None else Report.read(folder)
    points, triangles, u, v = _arrays(surface)
    line = polydata_points(centreline)
    length = float(report.centreline_length_mm or np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1)))
    mean_radius = float(report.quality.get("mean_radius_mm") or 10.0)
    closed = report.closed

    render_png(surface, folder / _FIGURES[0], method="single", texture="checker", size=size)
    for name, position in zip(_FIGURES[1:3], (0.33, 0.66)):
        render_png(
            surface,
            folder / name,
            method="single",
            texture="checker",
            view="endoscopic",
            v=position,
            centreline=centreline,
            size=size,
        )
    _figure_chart(points, triangles, u, v, length, mean_radius, closed, folder / _FIGURES[3])
    _figure_histograms(points, triangles, u, v, length, mean_radius, closed, folder / _FIGURES[4])
    _figure_centreline(points, line, _lumen_points(folder, report, lumen, lumen_geometry), folder / _FIGURES[5])

    verdicts = _verdicts(report)
    fit = all(ok for *_, ok in verdicts)
    rows = "\n".join(
        f"<tr class='{'ok' if ok else 'bad'}'><td>{html.escape(label)}</td><td>{html.escape(value)}</td>"
        f"<td>{'pass' if ok else 'check'}</td><td>{html.escape(meaning)}</td></tr>"
        for label, value, meaning, ok in verdicts
    )
    numbers = {
        "centreline length (mm)": report.centreline_length_mm,
        "triangles": report.counts.get("triangles"),
        "vertices": report.counts.get("vertices"),
        "lumen voxels": report.counts.get("lumen_voxels"),
        "mean radius (mm)": report.quality.get("mean_radius_mm"),
        "stretch L2 (mesh, 1 = ideal)": report.quality.get("stretch_l2_mesh"),
        "conformality K median / p95": "{:.3f} / {:.3f}".format(
            report.quality.get("conformality", {}).get("median", float("nan")),
            report.quality.get("conformality", {}).get("p95", float("nan")),
        ),
        "vertices filled by nearest value": report.quality.get("filled_by_nearest"),
        "total time (s)": round(sum(report.timings_s.values()), 1),
    }
    repair_rows = _repair_rows(report)
    number_rows = "\n".join(
        f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(val))}</td></tr>" for k, val in numbers.items()
    )
    page = string.Template((resources_dir() / "Templates" / "qc_report.html").read_text(encoding="utf-8")).substitute(
        case=html.escape(folder.name),
        source=html.escape(str(report.input.path or "")),
        verdict_class="fit" if fit else "unfit",
        verdict="Fit for the simulator" if fit else "Check before use",
        rows=rows,
        number_rows=number_rows,
        repair_rows=repair_rows,
    )
    target = folder / "report.html"
    target.write_text(page, encoding="utf-8")
    return [target, *(folder / name for name in _FIGURES)]
