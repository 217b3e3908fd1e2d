"""The warning table: every warning the code gives is in it, the report holds them as objects, and a
report of an older version (warnings as plain lines) still reads."""

from __future__ import annotations

import json
import re
import string
from pathlib import Path

import pytest

from ColonTextureLib import warning_table
from ColonTextureLib.report import Report

PACKAGE = Path(__file__).resolve().parents[2] / "ColonTextureLib"


def test_every_code_the_code_gives_is_in_the_table_and_every_entry_is_given():
    given = set()
    for path in PACKAGE.rglob("*.py"):
        given |= set(re.findall(r"warning_table\.make\(\s*\"([a-z-]+)\"", path.read_text(encoding="utf-8")))
    assert given == set(warning_table.WARNINGS)


@pytest.mark.parametrize("code", sorted(warning_table.WARNINGS))
def test_each_message_formats_from_its_named_values(code):
    spec = warning_table.WARNINGS[code]
    fields = {name for _, name, _, _ in string.Formatter().parse(spec.message) if name}
    entry = warning_table.make(code, **dict.fromkeys(fields, 1))
    assert entry["code"] == code and "{" not in entry["message"]
    assert ("threshold" in entry) == (spec.threshold is not None)


def test_an_older_report_with_warning_lines_reads_and_prints(tmp_path, capsys):
    from ColonTextureLib.cli.common import print_warnings

    old = {"report_version": 2, "input": {"size": [1, 1, 1], "spacing": [1, 1, 1], "origin": [0, 0, 0],
           "direction": [1, 0, 0, 0, 1, 0, 0, 0, 1]}, "warnings": ["an old line"]}  # fmt: skip
    for name in ("parameters", "endpoints", "components", "counts", "centreline_extension", "laplace", "quality"):
        old[name] = {}
    old.update(closed=False, centreline_length_mm=1.0, centreline_grid_factor=1, texture_v_repeats=1.0,
               centreline_holonomy_deg=0.0, timings_s={})  # fmt: skip
    (tmp_path / "report.json").write_text(json.dumps(old), encoding="utf-8")
    report = Report.read(tmp_path)
    assert report.warnings == [{"code": None, "message": "an old line"}]
    assert report.warning_messages == ["an old line"]
    print_warnings(report)
    assert capsys.readouterr().err == "warning: an old line\n"
    again = Report.from_dict(json.loads(json.dumps(report.to_dict())))  # and a new one reads as written
    assert again.warnings == report.warnings


def test_a_run_with_folds_left_tells_a_nearly_perfect_map_from_a_perfect_one():
    from ColonTextureLib.pipeline import _quality_warnings

    assert _quality_warnings({"folded_triangles": 0, "tears": 0}, 100_000) == []
    (nearly,) = _quality_warnings({"folded_triangles": 3, "tears": 0}, 100_000)
    (bad,) = _quality_warnings({"folded_triangles": 300, "tears": 0}, 100_000)
    assert nearly["code"] == "map-defects-left" and bad["code"] == "map-defects"
    assert bad["threshold"] == warning_table.WARNINGS["map-defects"].threshold


def test_the_outputs_page_lists_every_warning():
    page = (PACKAGE.parent / "docs" / "user" / "outputs.md").read_text(encoding="utf-8")
    assert all(f"| `{code}` |" in page for code in warning_table.WARNINGS)
