"""Run the library's phantom pipeline under one Python and record, per stage, pass or where it failed.

Runs inside a venv that holds one Slicer release's bundled packages (``test_slicer_releases.py``
builds it); Python 3.9 syntax on purpose (Slicer 5.8). The working tree given by ``--src`` is put
first on ``sys.path``: what is tested is the checkout, not an installed copy.

    python run_phantoms.py --src REPO --out result.json

Stages: ``imports`` (every ColonTextureLib module), ``tube`` (open tube with its endpoints),
``torus`` (``closed=True``), ``ct`` (a small synthetic CT colonography through segmentation),
``export`` (glb and obj of the tube), ``normal map`` (the tube's normal map baked, and in a glb).
Each failure is recorded with ``file:line`` of the innermost frame inside the checkout. Exit status 0
when every stage passed, 1 otherwise.
"""

import argparse
import importlib
import json
import os
import platform
import sys
import tempfile
import time
import traceback


def _where(error, src):
    frames = traceback.extract_tb(error.__traceback__)
    inside = [f for f in frames if os.path.abspath(f.filename).startswith(src + os.sep)]
    frame = (inside or frames or [None])[-1]
    if frame is None:
        return "?"
    path = os.path.relpath(frame.filename, src) if inside else frame.filename
    return f"{path}:{frame.lineno} in {frame.name}: {(frame.line or '').strip()}"


def _modules(src):
    names = []
    for root, _dirs, files in os.walk(os.path.join(src, "ColonTextureLib")):
        for name in sorted(files):
            if name.endswith(".py"):
                dotted = os.path.relpath(os.path.join(root, name), src)[:-3].replace(os.sep, ".")
                names.append(dotted[: -len(".__init__")] if dotted.endswith(".__init__") else dotted)
    return sorted(names)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--src", required=True, help="the checkout (holds ColonTextureLib/)")
    parser.add_argument("--out", required=True, help="JSON result file")
    args = parser.parse_args(argv)
    src = os.path.abspath(args.src)
    sys.path.insert(0, src)
    work = tempfile.mkdtemp(prefix="colontexture-release-")
    stages = []
    shared = {}

    def stage(name, func):
        started = time.perf_counter()
        record = {"stage": name}
        try:
            record["detail"] = func()
            record["ok"] = True
        except Exception as error:
            record.update(ok=False, error=f"{type(error).__name__}: {error}", where=_where(error, src))
            record["traceback"] = traceback.format_exc()
        record["seconds"] = round(time.perf_counter() - started, 2)
        stages.append(record)
        status = "PASS" if record["ok"] else "FAIL"
        failure = "" if record["ok"] else record["error"] + " @ " + record["where"]
        print(f"{status} {name:<7} {record['seconds']:5.1f}s {failure}", flush=True)

    def imports():
        for name in _modules(src):
            importlib.import_module(name)
        return {"modules": len(_modules(src))}

    def tube():
        from ColonTextureLib.pipeline import run
        from ColonTextureLib.request import CaseRequest
        from ColonTextureLib.synthetic import phantoms

        phantom = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
        truth = phantom.truth
        result = run(
            CaseRequest(
                phantom.mask, phantom.geometry, mode="mask", rectum=truth["rectum_lps"], caecum=truth["caecum_lps"]
            )
        )
        shared["tube"] = result
        return {
            "points": result.surface.GetNumberOfPoints(),
            "tears": result.report["quality"]["tears"],
            "folded": result.report["quality"]["folded_triangles"],
        }

    def torus():
        from ColonTextureLib.pipeline import run
        from ColonTextureLib.request import CaseRequest
        from ColonTextureLib.synthetic import phantoms

        phantom = phantoms.torus_phantom(spacing=(1.5, 1.5, 1.5))
        result = run(CaseRequest(phantom.mask, phantom.geometry, mode="mask", closed=True))
        return {"points": result.surface.GetNumberOfPoints(), "tears": result.report["quality"]["tears"]}

    def ct():
        from ColonTextureLib.pipeline import run
        from ColonTextureLib.request import CaseRequest
        from ColonTextureLib.synthetic import ct_phantom

        phantom = ct_phantom.abdomen_phantom(size=(128, 128, 113), spacing=(2.8, 2.8, 4.0), seed=1)
        truth = phantom.truth
        result = run(
            CaseRequest(
                phantom.mask, phantom.geometry, mode="ct", rectum=truth["rectum_lps"], caecum=truth["caecum_lps"]
            )
        )
        return {"points": result.surface.GetNumberOfPoints(), "tears": result.report["quality"]["tears"]}

    def export():
        from ColonTextureLib.outputs import export as exports

        surface = shared["tube"].surface
        glb = exports.write_glb(surface, os.path.join(work, "colon.glb"))
        obj = exports.write_obj(surface, os.path.join(work, "colon.obj"))
        return {"glb_bytes": os.path.getsize(str(glb)), "obj": [os.path.basename(str(p)) for p in obj]}

    def normal_map():
        from ColonTextureLib.outputs import export as exports
        from ColonTextureLib.outputs import normal_map as maps

        result = shared["tube"]
        baked = maps.bake_normal_map(result.surface, result.lumen, result.lumen_geometry, texel_mm=1.0)
        png = maps.write_normal_map(baked, os.path.join(work, "normal_map.png"))
        glb = exports.write_glb(result.surface, os.path.join(work, "relief.glb"), normal_map=maps.read_normal_map(png))
        return {"hit_fraction": baked.record["hit_fraction"], "glb_bytes": os.path.getsize(str(glb))}

    stage("imports", imports)
    stage("tube", tube)
    stage("torus", torus)
    stage("ct", ct)
    if "tube" in shared:
        stage("export", export)
        stage("normal map", normal_map)
    versions = {"python": platform.python_version()}
    for dist in ("numpy", "scipy", "vtk", "SimpleITK", "pygltflib"):
        try:
            from importlib import metadata

            versions[dist] = metadata.version(dist)
        except Exception:
            versions[dist] = None
    with open(args.out, "w") as handle:
        json.dump({"versions": versions, "stages": stages}, handle, indent=1, default=str)
    return 0 if all(s["ok"] for s in stages) else 1


if __name__ == "__main__":
    sys.exit(main())
