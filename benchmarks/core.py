"""Per-stage time and peak memory of the mask pipeline against the speed targets, and how it scales.

Cases: the torus at 0.5 mm; the real colon mask in ../shared/data/gca-edin-00090 (with the handle
repair, the default, and with --keep-handles: the repairs' time bound is 1.3 x); the same colon
resampled to 0.4 mm isotropic (about 7 M lumen voxels, a real colon at the size of a fine scan);
the synthetic insufflated-colon lumen of about 8 million voxels at 0.8 x 0.8 x 0.7 mm; a lumen of
that size with 24 handles of each kind (synthetic/handles.py: strands, fold holes, pinholes,
contacts; its walls two voxels thick, so the coarse contour changes its topology); and the
same lumen on coarser grids (1, 2 and 4 M voxels) for the scaling. Each case runs in its own
process; phantom generation and file reading are not counted in the pipeline time.

    .venv/bin/python benchmarks/core.py                      # all cases
    .venv/bin/python benchmarks/core.py torus                # cases whose name holds "torus"
    .venv/bin/python benchmarks/core.py --plot docs/scaling.png lumen   # the scaling series and its plot
    .venv/bin/python benchmarks/core.py --slicer 5.8 lumen   # under Slicer 5.8's Python and packages

``--slicer 5.X`` builds (or reuses) the venv of that release's bundled packages the way
``Testing/Python/test_slicer_releases.py`` does (scipy 1.13.1 and no pyamg for 5.8) and runs the
cases there; ``--python PY`` runs them under any other interpreter.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from pathlib import Path

from common import REPO, SHARED, publish, run_child, table, timed

CASES = {
    "torus 0.5 mm": """
from ColonTextureLib.synthetic import phantoms
from ColonTextureLib import pipeline
p = phantoms.torus_phantom(spacing=(0.5, 0.5, 0.5))
r = pipeline.texture_mask(p.mask, p.geometry, closed=True)
""",
    "real colon mask": f"""
import json, numpy as np
from ColonTextureLib import io, pipeline
d = json.load(open('{SHARED}/data/gca-edin-00090/path.json')); pts = np.array(d['points']); lm = d['landmarks']
mask, g = io.image_to_array(io.read_image('{SHARED}/data/gca-edin-00090/mask.nrrd'))
r = pipeline.texture_mask(mask, g, rectum=pts[0], caecum=pts[(lm['ICVc'] + lm['AO']) // 2])
""",
    "real colon mask --keep-handles": f"""
import json, numpy as np
from ColonTextureLib import io, pipeline
d = json.load(open('{SHARED}/data/gca-edin-00090/path.json')); pts = np.array(d['points']); lm = d['landmarks']
mask, g = io.image_to_array(io.read_image('{SHARED}/data/gca-edin-00090/mask.nrrd'))
r = pipeline.texture_mask(mask, g, rectum=pts[0], caecum=pts[(lm['ICVc'] + lm['AO']) // 2],
                          parameters=pipeline.Parameters(keep_handles=True))
""",
    "real colon at 0.4 mm": f"""
import json, sys, numpy as np
sys.path.insert(0, 'benchmarks')
from common import real_colon_resampled
from ColonTextureLib import io, pipeline
d = json.load(open('{SHARED}/data/gca-edin-00090/path.json')); pts = np.array(d['points']); lm = d['landmarks']
mask, g = io.image_to_array(io.read_image(real_colon_resampled(0.4)))
r = pipeline.texture_mask(mask, g, rectum=pts[0], caecum=pts[(lm['ICVc'] + lm['AO']) // 2])
""",
    "8M-voxel lumen": """
from ColonTextureLib.synthetic import phantoms
from ColonTextureLib import pipeline
p = phantoms.colon_frame_phantom()
r = pipeline.texture_mask(p.mask, p.geometry, rectum=p.truth['rectum_lps'], caecum=p.truth['caecum_lps'])
""",
    "8M-voxel lumen with 96 handles": """
from ColonTextureLib.synthetic.handles import handles_phantom
from ColonTextureLib import pipeline
p = handles_phantom(**HANDLES_PHANTOM)
r = pipeline.texture_mask(p.mask, p.geometry, rectum=p.truth['rectum_lps'], caecum=p.truth['caecum_lps'])
""".replace("**HANDLES_PHANTOM", "radius_mm=21.5, limb_mm=200.0, limbs=5, per_kind=24"),
}
BASE_SPACING = (0.8, 0.8, 0.7)  # the 8M-voxel lumen's grid
for _millions in (4, 2, 1):  # the same lumen on coarser grids: voxels scale as 1 / spacing^3
    _factor = (8 / _millions) ** (1 / 3)
    CASES[f"{_millions}M-voxel lumen"] = f"""
from ColonTextureLib.synthetic import phantoms
from ColonTextureLib import pipeline
p = phantoms.colon_frame_phantom(spacing={tuple(round(s * _factor, 4) for s in BASE_SPACING)})
r = pipeline.texture_mask(p.mask, p.geometry, rectum=p.truth['rectum_lps'], caecum=p.truth['caecum_lps'])
"""
SUFFIX = """
import numpy as np
from scipy.spatial import cKDTree
t = r.report['timings_s']
error = float('nan')
if 'p' in dir() and 'centreline_lps' in p.truth:
    c = r.centreline
    e = r.report['centreline_extension']
    keep = (c.arc_length >= e['rectum_mm'] + 1) & (c.arc_length <= c.length - e['caecum_mm'] - 1)
    error = float(cKDTree(np.asarray(p.truth['centreline_lps'])).query(c.points[keep])[0].mean())
RESULT = {'voxels': r.report['counts']['lumen_voxels'], 'triangles': r.report['counts']['triangles'],
          'total_s': sum(t.values()), 'end_to_end_s': end_to_end_s, **{k + '_s': v for k, v in t.items()},
          'folded': r.report['quality']['folded_triangles'], 'tears': r.report['quality']['tears'],
          'centreline_error_mm': error, 'grid': r.report['centreline_grid_factor'],
          'genus': f"{r.report['topology']['before_repair']['genus']:g} -> {r.report['topology']['genus']:g}",
          'surface_grid': r.report['surface']['grid_factor'], 'patch': r.report['surface'].get('patch')}
RESULT['patch'] = '' if not RESULT['patch'] else (
    'whole: ' + RESULT['patch']['refused'] if 'refused' in RESULT['patch'] else f"{RESULT['patch']['boxes']} boxes")
"""


def pipeline_stages() -> tuple[str, ...]:
    from ColonTextureLib.pipeline import STAGES

    return STAGES


def slicer_python(release: str) -> str:
    """The Python of a Slicer release's venv, built as the release tests build it."""
    sys.path.insert(0, str(REPO / "Testing" / "Python"))
    from test_slicer_releases import release_venv

    return str(release_venv(release) / "bin" / "python")


def main(selected: list[str], *, python: str | None = None, plot: str | None = None, huge_pages=None) -> None:
    rows = []
    for name, code in CASES.items():
        if selected and not any(s in name for s in selected):
            continue
        if "real" in name and not (SHARED / "data" / "gca-edin-00090").is_dir():
            print(f"skipping {name}: ../shared is absent")
            continue
        result = run_child(timed(code) + SUFFIX, python=python, huge_pages=huge_pages)
        rows.append({"case": name, **result, "peak_gb": result["peak_rss_mb"] / 1024})
        print(f"{name}: {result['end_to_end_s']:.1f} s, peak {result['peak_rss_mb'] / 1024:.2f} GB", flush=True)
    stages = pipeline_stages()
    on = python is None if huge_pages is None else huge_pages
    print(f"(each case's process: glibc malloc on transparent huge pages {'on' if on else 'off'})")
    for row in rows:
        row["s_per_million"] = row["end_to_end_s"] / (row["voxels"] / 1e6)
        for stage in stages:
            row[f"{stage}_share"] = f"{100 * row.get(f'{stage}_s', 0.0) / row['total_s']:.0f} %"
    columns = [("case", "case"), ("voxels", "lumen voxels"), ("triangles", "triangles")]
    columns += [(f"{s}_s", s) for s in stages]
    columns += [
        ("total_s", "total s"),
        ("end_to_end_s", "end to end s"),
        ("s_per_million", "s per M voxels"),
        ("peak_gb", "peak GB"),
        ("grid", "centreline grid"),
        ("centreline_error_mm", "centreline error mm"),
        ("folded", "folded"),
        ("tears", "tears"),
        ("genus", "genus"),
        ("surface_grid", "surface grid"),
        ("patch", "cut meshed"),
    ]
    shares = table(rows, [("case", "case"), *((f"{s}_share", s) for s in stages)])
    publish("core", f"{table(rows, columns)}\n\nShare of each stage in the total (the same runs):\n\n{shares}")
    series = sorted((r for r in rows if r["case"].endswith("M-voxel lumen")), key=lambda r: r["voxels"])
    if len(series) >= 2:
        ratio = series[-1]["s_per_million"] / series[0]["s_per_million"]
        print(f"\nseconds per million voxels: {series[-1]['s_per_million']:.2f} at {series[-1]['voxels'] / 1e6:.1f} M, "
              f"{series[0]['s_per_million']:.2f} at {series[0]['voxels'] / 1e6:.1f} M ({ratio:.2f} x)")  # fmt: skip
    if plot and series:
        _plot(series, stages, plot)


def _plot(series: list[dict], stages, path: str) -> None:
    """Total and per-stage seconds against lumen voxels (stacked), written to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    voxels = [r["voxels"] / 1e6 for r in series]
    figure, axes = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    bottom = [0.0] * len(series)
    for stage in stages:
        values = [r.get(f"{stage}_s", 0.0) for r in series]
        axes.fill_between(voxels, bottom, [b + v for b, v in zip(bottom, values)], label=stage, alpha=0.8, step=None)
        bottom = [b + v for b, v in zip(bottom, values)]
    axes.plot(voxels, bottom, "k.-", label="total")
    axes.set_xlabel("lumen voxels (millions)")
    axes.set_ylabel("seconds (2 cores)")
    axes.set_title("Mask -> colon.vtp: time against lumen size (stages stacked)")
    axes.set_xlim(0, max(voxels) * 1.05)
    axes.set_ylim(0, max(bottom) * 1.1)
    axes.legend(fontsize=7, ncol=2, loc="upper left")
    figure.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    print(f"wrote {path}")


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cases", nargs="*", help="run the cases whose names hold one of these")
    parser.add_argument("--python", help="run the cases under this interpreter")
    parser.add_argument("--slicer", choices=["5.8", "5.10", "5.12"], help="run under this Slicer release's packages")
    parser.add_argument("--plot", help="write the scaling plot of the N-M-voxel lumens to this PNG")
    parser.add_argument("--huge-pages", choices=["on", "off"],
                        help="glibc malloc on huge pages in the case's process (default: on as the colontexture "
                             "command runs, off under --slicer/--python as Slicer runs)")  # fmt: skip
    arguments = parser.parse_args()
    interpreter = slicer_python(arguments.slicer) if arguments.slicer else arguments.python
    chosen = None if arguments.huge_pages is None else arguments.huge_pages == "on"
    main(arguments.cases, python=interpreter, plot=arguments.plot, huge_pages=chosen)
