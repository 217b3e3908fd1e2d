"""The performance page quotes what the benchmark scripts print: each of its tables is a block that a script writes."""

from __future__ import annotations

import re
import sys

import pytest
from conftest import REPO

sys.path.insert(0, str(REPO / "benchmarks"))
import common

PAGE = REPO / "docs" / "performance.md"


def blocks() -> list[str]:
    return re.findall(r"<!-- (?!/)(.+?) table -->", PAGE.read_text())


def test_every_table_block_is_closed_and_written_by_a_script():
    text = PAGE.read_text()
    scripts = {path.name: path.read_text() for path in (REPO / "benchmarks").glob("*.py")}
    assert blocks(), "the performance page has no benchmark tables"
    for name in blocks():
        assert text.count(f"<!-- {name} table -->") == 1 and text.count(f"<!-- /{name} table -->") == 1, name
        writers = [script for script, source in scripts.items() if f'publish(\n        "{name}"' in source
                   or f'publish("{name}"' in source]  # fmt: skip
        assert writers, f"no benchmark script publishes the {name!r} table"


def test_a_block_is_replaced_and_nothing_else(tmp_path):
    page = tmp_path / "performance.md"
    page.write_text("intro\n\n<!-- demo table -->\n\n| a |\n|---|\n| 1 |\n\n<!-- /demo table -->\n\nafter\n")
    common.write_block(page, "demo", "| a |\n|---|\n| 2 |")
    assert page.read_text() == "intro\n\n<!-- demo table -->\n\n| a |\n|---|\n| 2 |\n\n<!-- /demo table -->\n\nafter\n"
    with pytest.raises(ValueError, match="no single block"):
        common.write_block(page, "missing", "x")


def test_publish_writes_only_when_asked(tmp_path, monkeypatch, capsys):
    page = tmp_path / "performance.md"
    page.write_text("<!-- demo table -->\nold\n<!-- /demo table -->\n")
    monkeypatch.delenv(common.DOCS_SWITCH, raising=False)
    common.publish("demo", "new", page)
    assert "old" in page.read_text() and capsys.readouterr().out.startswith("new")
    monkeypatch.setenv(common.DOCS_SWITCH, "1")
    common.publish("demo", "new", page)
    assert "old" not in page.read_text() and "new" in page.read_text()
