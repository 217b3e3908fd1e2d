"""Do two checkouts give the same outputs? For re-layouts that must not change a byte.

Runs the torus (closed, with a normal map), a synthetic CT and the shared real colon (with a normal
map) through ``colontexture`` with each tree's ``ColonTextureLib`` (PYTHONPATH), then compares every
file: byte for byte, and ``report.json`` field for field except times, memory and the creation date.

    .venv/bin/python scripts/same_outputs.py OLD_TREE NEW_TREE [--shared ../shared]

``OLD_TREE`` can be made with ``git worktree add /tmp/old REV``. Exit status 1 when anything differs.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VOLATILE = {"created_utc", "timings_s", "peak_rss_mb", "path"}  # (paths: the two runs write to two folders)
SIZE = ("256", "256", "225")  # the synthetic CT, small enough for a quick comparison


def run_cases(tree: Path, out: Path, shared: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    command = [sys.executable, "-m", "ColonTextureLib.cli"]
    path = json.loads((shared / "data" / "gca-edin-00090" / "path.json").read_text())
    points, landmarks = path["points"], path["landmarks"]
    caecum = points[(landmarks["ICVc"] + landmarks["AO"]) // 2]
    colon = shared / "data" / "gca-edin-00090" / "mask.nrrd"
    ends = ["--rectum", *map(str, points[0]), "--caecum", *map(str, caecum)]
    bake = ["--quiet", "--bake-normal-map"]
    steps = [
        ["phantom", "torus", "--out", str(out / "torus.nrrd"), "--spacing", "0.9", "0.8", "1.1"],
        ["run", str(out / "torus.nrrd"), "--mask", "--closed", "--out", str(out / "torus"), *bake],
        ["phantom", "abdomen", "--out", str(out / "ct.nrrd"), "--spacing", "1.4", "1.4", "2.0", "--size", *SIZE],
        ["run", str(out / "ct.nrrd"), "--out", str(out / "ct"), "--quiet"],
        ["run", str(colon), "--mask", "--out", str(out / "colon"), *ends, *bake],
    ]
    for step in steps:
        subprocess.run([*command, *step], env=env, check=True, capture_output=True, cwd=tempfile.gettempdir())


def _stable(value):
    if isinstance(value, dict):
        return {k: _stable(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [_stable(v) for v in value]
    return value


def compare(old: Path, new: Path) -> list[str]:
    differences = []
    for path in sorted(p for p in old.rglob("*") if p.is_file()):
        other = new / path.relative_to(old)
        if path.name == "report.json":
            a, b = (json.loads(p.read_text()) for p in (path, other))
            same = _stable(a) == _stable(b)
        else:
            same = other.is_file() and filecmp.cmp(path, other, shallow=False)
        print(("same    " if same else "DIFFERS ") + str(path.relative_to(old)))
        if not same:
            differences.append(str(path.relative_to(old)))
    return differences


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--shared", type=Path, default=REPO.parent / "shared")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        outputs = [Path(scratch) / "old", Path(scratch) / "new"]
        for tree, out in zip((args.old, args.new), outputs):
            out.mkdir()
            run_cases(tree.resolve(), out, args.shared.resolve())
        return 1 if compare(*outputs) else 0


if __name__ == "__main__":
    raise SystemExit(main())
