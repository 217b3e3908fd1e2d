"""Batch throughput: cases per hour for full-size synthetic CT colonography scans on this machine.

Generates N synthetic scans (512 x 512 x 450, 0.7 x 0.7 x 1.0 mm; different seeds, supine and
prone alternating; cached in a temporary folder), writes a manifest with their endpoints, and
runs ``colontexture batch`` with a local Dask cluster of 1 and of 2 worker processes.

    .venv/bin/python benchmarks/batch.py [--cases 4] [--workers 1 2] [--size 512 512 450]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
from common import REPO, table

CACHE = Path(tempfile.gettempdir()) / "colontexture-benchmark-batch"
EXECUTABLE = Path(sys.executable).parent / "colontexture"


def make_cases(count: int, size: tuple[int, int, int]) -> Path:
    CACHE.mkdir(exist_ok=True)
    rows = ["id,input,mode,rectum,caecum,seeds,parameters"]
    for index in range(count):
        position = ("supine", "prone")[index % 2]
        name = f"ct{index}-{position}-{'x'.join(map(str, size))}"
        path = CACHE / f"{name}.nrrd"
        if not path.is_file():
            print(f"generating {path.name} ...", flush=True)
            subprocess.run(
                [
                    str(EXECUTABLE),
                    "phantom",
                    "abdomen",
                    "--out",
                    str(path),
                    "--size",
                    *map(str, size),
                    "--position",
                    position,
                    "--seed",
                    str(index),
                ],
                check=True,
                capture_output=True,
            )
        truth = json.loads(path.with_name(f"{name}.json").read_text())
        rectum, caecum = (" ".join(f"{v:.3f}" for v in truth[f"{k}_lps"]) for k in ("rectum", "caecum"))
        rows.append(f"{name},{path},ct,{rectum},{caecum},,")
    manifest = CACHE / f"manifest-{count}-{'x'.join(map(str, size))}.csv"
    manifest.write_text("\n".join(rows) + "\n")
    return manifest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=4)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--size", type=int, nargs=3, default=(512, 512, 450))
    args = parser.parse_args()
    manifest = make_cases(args.cases, tuple(args.size))
    rows = []
    for workers in args.workers:
        root = Path(tempfile.mkdtemp()) / "root"
        start = time.perf_counter()
        completed = subprocess.run(
            [str(EXECUTABLE), "batch", str(manifest), "--out", str(root), "--workers", str(workers), "--quiet"],
            cwd=REPO,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - start
        summary = json.loads((root / "summary.json").read_text())
        seconds = sorted(case["seconds"] for case in summary["cases"] if case["status"] == "done")
        rows.append(
            {
                "workers": summary["cluster"]["workers"],
                "cases": len(summary["cases"]),
                "done": summary["counts"]["done"],
                "exit": completed.returncode,
                "wall_s": wall,
                "median_case_s": seconds[len(seconds) // 2] if seconds else float("nan"),
                "cases_per_hour": 3600 * summary["counts"]["done"] / wall,
            }
        )
        shutil.rmtree(root.parent)
    cores = os.cpu_count()
    print(f"\nBatch throughput, {'x'.join(map(str, args.size))} synthetic CT -> colon.vtp, {cores} cores\n")
    print(
        table(
            rows,
            [
                ("workers", "workers"),
                ("cases", "cases"),
                ("done", "done"),
                ("exit", "exit"),
                ("wall_s", "wall [s]"),
                ("median_case_s", "median case [s]"),
                ("cases_per_hour", "cases / hour"),
            ],
        )
    )


if __name__ == "__main__":
    main()
