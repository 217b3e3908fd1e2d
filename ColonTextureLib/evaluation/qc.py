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
from scipy import ndimage
from vtk.util import numpy_support

from ..arrays import polydata_points, polydata_triangles
from ..fielddata import MEAN_RADIUS_MM, field_value
from ..io import image_to_array, read_image, read_polydata
from ..outputs.render import render_png, resources_dir
from ..report import Report
from ..stages import quality

__all__ = ["CHECKS", "QC_CT_FILES", "QC_FILES", "write_qc_report"]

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
QC_CT_FILES = ("qc_fluid.png",)  # and, for a run from CT, the tagged fluid it kept and refused
FLUID_PANELS = 6  # pools shown on the QC page (the largest of those report.json lists)
FLUID_PANEL_MM = 70.0  # width of each pool's CT panel
CT_WINDOW_HU = (-1100.0, 900.0)  # a CT colonography window: air black, tissue grey, tagging white


def _arrays(surface: vtk.vtkPolyData):
    uv = numpy_support.vtk_to_numpy(surface.GetPointData().GetTCoords()).astype(float)
    return polydata_points(surface), polydata_triangles(surface), uv[:, 0], uv[:, 1]


def _figure_chart(points, triangles, u, v, length, mean_radius, closed, path: Path) -> None:
    import matplotlib  # (heavy: matplotlib, only for the QC figures)

    matplotlib.use("Agg")
    from matplotlib import colors, pyplot  # (heavy: matplotlib, only for the QC figures)
    from matplotlib.collections import PolyCollection  # (heavy: matplotlib, only for the QC figures)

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
    bar = figure.colorbar(collection, ax=axis, label="K")
    _plain_ticks(bar, CHART_K_TICKS)
    figure.tight_layout()
    figure.savefig(path)
    pyplot.close(figure)


CHART_K_TICKS = (1.0, 1.5, 2.0, 3.0, 4.0)  # the chart's colour bar (log scale): plain numbers, no powers of ten
HISTOGRAM_RANGES = {"l2": (0.0, 4.0), "conformality": (1.0, 6.0)}  # what the histograms show; the rest is counted


def _plain_ticks(bar, ticks) -> None:
    """A log colour bar's ticks as plain numbers (matplotlib's default reads 4 as "4×10⁰")."""
    from matplotlib import ticker  # (heavy: matplotlib, only for the QC figures)

    bar.ax.yaxis.set_major_locator(ticker.FixedLocator(ticks))
    bar.ax.yaxis.set_minor_locator(ticker.NullLocator())
    bar.ax.yaxis.set_major_formatter(ticker.FixedFormatter([f"{t:g}" for t in ticks]))


def _histogram(axis, values: np.ndarray, value_range: tuple[float, float], colour: str, label: str) -> int:
    """80 bins over ``value_range`` (values outside it are not piled into the edge bins, which would
    look like a peak); the count outside is written on the axis and returned."""
    low, high = value_range
    inside = (values >= low) & (values <= high)
    axis.hist(values[inside], bins=80, range=value_range, color=colour)
    outside = int(np.count_nonzero(~inside))
    axis.set_xlabel(label)
    if outside:
        axis.text(
            0.98, 0.95, f"{outside} outside [{low:g}, {high:g}], not shown", transform=axis.transAxes, ha="right",
            va="top", fontsize=8,
        )  # fmt: skip
    return outside


def _figure_histograms(points, triangles, u, v, length, mean_radius, closed, path: Path) -> None:
    from matplotlib import pyplot  # (heavy: matplotlib, only for the QC figures)

    chart = quality.chart_coordinates(triangles, u, v, radius_mm=mean_radius, length_mm=length, closed=closed)
    per = quality.triangle_distortion(points, triangles, chart)
    valid = np.isfinite(per["l2"])
    scale = np.sqrt(np.sum(per["area_chart"][valid]) / np.sum(per["area_3d"][valid]))
    figure, axes = pyplot.subplots(1, 2, figsize=(10, 3.4), dpi=110)
    l2_label = "L2 stretch per triangle (1 = ideal)"
    _histogram(axes[0], per["l2"][valid] * scale, HISTOGRAM_RANGES["l2"], "#3b75af", l2_label)
    _histogram(
        axes[1], per["conformality"][valid], HISTOGRAM_RANGES["conformality"], "#518d3b",
        "conformality K per triangle (1 = conformal)",
    )  # fmt: skip
    for axis in axes:
        axis.set_ylabel("triangles")
        axis.set_yscale("log")
    figure.tight_layout()
    figure.savefig(path)
    pyplot.close(figure)


def _figure_centreline(points: np.ndarray, line: np.ndarray, lumen_lps: np.ndarray | None, path: Path) -> None:
    """Coronal view from the front (patient right on the left, superior up): lumen projection and centreline."""
    from matplotlib import pyplot  # (heavy: matplotlib, only for the QC figures)

    source = lumen_lps if lumen_lps is not None else points
    x, z = source[:, 0], source[:, 2]
    bins = (np.arange(x.min() - 5, x.max() + 5, 1.5), np.arange(z.min() - 5, z.max() + 5, 1.5))
    projection, _, _ = np.histogram2d(x, z, bins=bins)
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


def _axial_slice(volume: np.ndarray, geometry, centre_lps) -> tuple[np.ndarray, tuple[float, float], tuple[int, int]]:
    """The axial slice of ``volume`` through ``centre_lps``, shown as radiologists do (anterior up,
    patient right on the left): the plane, its pixel size (rows, columns) in mm, and where the
    point lies in it (row, column)."""
    image_axis = [int(np.argmax(np.abs(geometry.direction_matrix[world, :]))) for world in range(3)]
    flipped = [geometry.direction_matrix[world, image_axis[world]] < 0 for world in range(3)]
    x_axis, y_axis, z_axis = (2 - a for a in image_axis)  # the numpy axes holding LPS x, y, z
    index = np.rint(geometry.lps_to_zyx(np.asarray([centre_lps], dtype=float))[0]).astype(int)
    index = np.clip(index, 0, np.asarray(volume.shape) - 1)
    plane = np.take(volume, index[z_axis], axis=z_axis)
    rest = [a for a in range(3) if a != z_axis]
    plane = np.transpose(plane, (rest.index(y_axis), rest.index(x_axis)))  # rows: y (anterior first), columns: x
    row, column = int(index[y_axis]), int(index[x_axis])
    if flipped[1]:
        plane, row = plane[::-1], plane.shape[0] - 1 - row
    if flipped[0]:
        plane, column = plane[:, ::-1], plane.shape[1] - 1 - column
    spacing = geometry.spacing_zyx
    return plane, (spacing[y_axis], spacing[x_axis]), (row, column)


def _figure_fluid(ct, segmentation, geometry, pools: list, fluid_hu: tuple[float, float], path: Path) -> None:
    """One axial CT panel per pool: the colon found outlined, the tagged fluid kept tinted and, for a
    refused region, its tagged voxels outlined in red, so a reader checks each decision by eye.
    ``fluid_hu`` is the segmentation's (``fluid_low_hu``, ``fluid_threshold_hu``)."""
    from matplotlib import pyplot  # (heavy: matplotlib, only for the QC figures)

    shown = pools[:FLUID_PANELS]
    columns = min(3, len(shown))
    rows = int(np.ceil(len(shown) / columns))
    figure, axes = pyplot.subplots(rows, columns, figsize=(3.6 * columns, 4.4 * rows), dpi=100, squeeze=False)
    for axis in axes.ravel()[len(shown) :]:
        axis.axis("off")
    for axis, pool in zip(axes.ravel(), shown):
        plane, (row_mm, column_mm), (row, column) = _axial_slice(ct, geometry, pool["centre_lps"])
        colon = _axial_slice(segmentation, geometry, pool["centre_lps"])[0] != 0
        half_rows, half_columns = int(FLUID_PANEL_MM / 2 / row_mm), int(FLUID_PANEL_MM / 2 / column_mm)
        window = (
            slice(max(row - half_rows, 0), row + half_rows),
            slice(max(column - half_columns, 0), column + half_columns),
        )
        image, kept = plane[window].astype(float), colon[window]
        extent = (0.0, image.shape[1] * column_mm, image.shape[0] * row_mm, 0.0)
        axis.imshow(image, cmap="gray", vmin=CT_WINDOW_HU[0], vmax=CT_WINDOW_HU[1], extent=extent)
        overlay = np.zeros((*image.shape, 4))
        overlay[kept & (image >= fluid_hu[0])] = (0.1, 0.8, 1.0, 0.45)
        axis.imshow(overlay, extent=extent)
        grid = np.meshgrid((np.arange(image.shape[1]) + 0.5) * column_mm, (np.arange(image.shape[0]) + 0.5) * row_mm)
        if kept.any() and not kept.all():
            axis.contour(*grid, kept, levels=[0.5], colors=["#3ddc4a"], linewidths=0.9)
        tagged = ndimage.gaussian_filter(image, 1.0) >= fluid_hu[1]  # the bright core, not the noise
        if not pool["joined"] and tagged.any() and not tagged.all():
            axis.contour(*grid, tagged, levels=[0.5], colors=["#ff3b30"], linewidths=0.9)
        verdict = "kept" if pool["joined"] else "refused"
        axis.set_title(
            f"{pool['volume_ml']:.1f} mL, median {pool.get('median_hu', 0):.0f} HU: {verdict}\n{pool['rule']}",
            fontsize=8,
            color="#17730f" if pool["joined"] else "#b3261e",
        )
        axis.set_xticks([])
        axis.set_yticks([])
        axis.set_xlabel("centre LPS ({:.0f}, {:.0f}, {:.0f}) mm".format(*pool["centre_lps"]), fontsize=7)
    figure.suptitle(
        "tagged fluid: colon found (green), fluid kept (cyan), refused (red); axial, anterior up, patient right left",
        fontsize=8,
    )
    figure.tight_layout(rect=(0.0, 0.0, 1.0, 0.96))
    figure.savefig(path)
    pyplot.close(figure)


def _fluid_section(folder: Path, report: Report, ct, ct_geometry) -> tuple[str, list[Path]]:
    """The QC page's tagged-fluid section of a run from CT: the figure and a table of the pools that
    ``report.json`` lists; empty for a run from a mask."""
    segmentation = report.segmentation
    if not segmentation:
        return "", []
    pools = [pool for pool in segmentation.get("pools", []) if "centre_lps" in pool]
    rows = "\n".join(
        f"<tr class='{'ok' if pool['joined'] else 'bad'}'><td>{pool['volume_ml']:.2f}</td>"
        f"<td>{'kept' if pool['joined'] else 'refused'}</td><td>{html.escape(pool['rule'])}</td>"
        f"<td>{pool.get('median_hu', float('nan')):.0f}</td>"
        f"<td>{', '.join(f'{x:.1f}' for x in pool['centre_lps'])}</td></tr>"
        for pool in pools
    )
    table = (
        "<table><tr><th>volume (mL)</th><th>decision</th><th>rule</th><th>median HU</th><th>centre (LPS mm)</th></tr>"
        f"{rows}</table>"
    )

    figure = folder / QC_CT_FILES[0]
    segmentation_path = folder / "segmentation.nrrd"
    if ct is None and pools and report.input.path and Path(report.input.path).exists():
        ct, ct_geometry = image_to_array(read_image(report.input.path))
    if ct is None or not pools or not segmentation_path.is_file():
        why = "no tagged fluid region of 0.5 mL or more met the colon" if not pools else "the CT is not at hand"
        return f"<h2>Tagged fluid</h2><p>No figure: {why}.</p>{table if pools else ''}", []
    colon, _ = image_to_array(read_image(segmentation_path))
    parameters = segmentation.get("parameters", {})
    levels = (float(parameters.get("fluid_low_hu", 100.0)), float(parameters.get("fluid_threshold_hu", 200.0)))
    _figure_fluid(ct, colon, ct_geometry, pools, levels, figure)
    page = (
        "<h2>Tagged fluid</h2>"
        f"<img src='{figure.name}' alt='CT slices through the tagged fluid pools' style='max-width: 1100px'>"
        "<p>Each tagged region of 0.5 mL or more that meets the colon's air, kept when it lies in the lumen like "
        "a pool (air on top, or air above where it meets the air: a stretch drowned from wall to wall, a pool under a "
        "fold) or a lump (air round its surface); refused when it meets the air only from the side, as contrast in a "
        "vessel, a kidney, the bladder or bone does through the wall.</p>"
        f"{table}"
    )
    return page, [figure]


def _lumen_points(folder: Path, report: Report, lumen, lumen_geometry) -> np.ndarray | None:
    if lumen is None:
        candidates = [folder / "segmentation.nrrd"]
        if report.input.mode == "mask" and report.input.path:
            candidates.append(Path(report.input.path))
        for candidate in candidates:
            if candidate.is_file():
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


def _rounded(value, digits: int = 3):
    return round(float(value), digits) if isinstance(value, (int, float)) else value


def write_qc_report(
    folder: str | Path,
    *,
    report: Report | None = None,
    lumen=None,
    lumen_geometry=None,
    ct=None,
    ct_geometry=None,
    size=(640, 480),
    case: str | None = None,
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
    ct, ct_geometry
        For a run from CT: the CT (default: read from the path ``report.json`` gives), for the
        tagged-fluid section (``qc_fluid.png``: a CT slice through each pool with what was kept).
    size
        Rendering size in pixels.
    case
        The case's name on the page (default: the folder's name; a run writing into its staging
        folder gives the folder it will become).

    Returns
    -------
    list of Path
        The HTML file, then its figures.
    """
    folder = Path(folder)
    surface = read_polydata(folder / "colon.vtp")
    centreline = read_polydata(folder / "centreline.vtp")
    report = report if report is not None else Report.read(folder)
    points, triangles, u, v = _arrays(surface)
    line = polydata_points(centreline)
    length = float(report.centreline_length_mm or np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1)))
    mean_radius = float(field_value(surface, MEAN_RADIUS_MM) or report.quality.get("mean_radius_mm") or 10.0)
    closed = report.closed

    render_png(surface, folder / _FIGURES[0], method="single", texture="checker", size=size)
    for name, position in zip(_FIGURES[1:3], (0.33, 0.66)):
        inside = {"view": "endoscopic", "v": position, "centreline": centreline}
        render_png(surface, folder / name, method="single", texture="checker", size=size, **inside)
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
        "mean radius (mm, colon.vtp's MeanRadiusMM)": round(mean_radius, 3),
        "stretch L2 (mesh, 1 = ideal)": _rounded(report.quality.get("stretch_l2_mesh")),
        "conformality K median / p95": "{:.3f} / {:.3f}".format(
            report.quality.get("conformality", {}).get("median", float("nan")),
            report.quality.get("conformality", {}).get("p95", float("nan")),
        ),
        "vertices filled by nearest value": report.quality.get("filled_by_nearest"),
        "total time (s)": round(sum(report.timings_s.values()), 1),
    }
    repair_rows = _repair_rows(report)
    fluid_section, fluid_files = _fluid_section(folder, report, ct, ct_geometry)
    number_rows = "\n".join(
        f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(val))}</td></tr>" for k, val in numbers.items()
    )
    page = string.Template((resources_dir() / "Templates" / "qc_report.html").read_text(encoding="utf-8")).substitute(
        case=html.escape(case or folder.name),
        source=html.escape(str(report.input.path or "")),
        verdict_class="fit" if fit else "unfit",
        verdict="Fit for the simulator" if fit else "Check before use",
        rows=rows,
        number_rows=number_rows,
        repair_rows=repair_rows,
        fluid_section=fluid_section,
    )
    target = folder / "report.html"
    target.write_text(page, encoding="utf-8")
    return [target, *(folder / name for name in _FIGURES), *fluid_files]
