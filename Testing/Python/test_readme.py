"""The README's Python API example, and every marked Python example in the documentation, run as written.

A documentation example is marked by ``<!-- docs-example: NAME -->``, at the start of the line directly above its
```` ```python ```` block (``docs/**/*.md``). Mark only examples that run in seconds without ``../shared`` data
or Slicer; each runs in a fresh folder of its own.
"""

from __future__ import annotations

import re

import pytest
from conftest import REPO

DOCS = REPO / "docs"
MARKER = re.compile(r"^<!-- docs-example: ([\w.-]+) -->", re.MULTILINE)  # at the start of a line
MARKED_BLOCK = re.compile(r"^<!-- docs-example: ([\w.-]+) -->[ \t]*\n```python\n(.*?)^```", re.DOTALL | re.MULTILINE)


def docs_pages():
    return sorted(DOCS.rglob("*.md"))


def docs_examples():
    """``pytest.param(page, code)`` for each marked example, named ``page:NAME``."""
    examples = []
    for page in docs_pages():
        for match in MARKED_BLOCK.finditer(page.read_text(encoding="utf-8")):
            name = f"{page.relative_to(DOCS).as_posix()}:{match.group(1)}"
            examples.append(pytest.param(page, match.group(2), id=name))
    return examples


def test_python_api_example_runs(tmp_path, monkeypatch, capsys):
    text = (REPO / "README.md").read_text()
    match = re.search(r"<!-- readme-example: python-api -->\s*```python\n(.*?)```", text, re.DOTALL)
    assert match, "the README lost its Python API example"
    monkeypatch.chdir(tmp_path)
    exec(compile(match.group(1), "README.md", "exec"), {"__name__": "readme"})
    printed = capsys.readouterr().out
    assert "texture 1" in printed  # the progress callback saw the stages end
    assert (tmp_path / "tube_colon.vtp").stat().st_size > 0 and (tmp_path / "tube_centreline.vtp").is_file()


def test_every_docs_example_marker_sits_directly_above_a_python_block():
    names = [example.id for example in docs_examples()]
    markers = [
        f"{page.relative_to(DOCS).as_posix()}:{name}"
        for page in docs_pages()
        for name in MARKER.findall(page.read_text(encoding="utf-8"))
    ]
    assert names == markers, "a <!-- docs-example: NAME --> marker is not directly above a ```python block"
    assert len(set(names)) == len(names), "two docs examples on one page share a name"
    assert "user/scripting.md:plain-python" in names, "the scripting page lost its plain-Python example"


@pytest.mark.parametrize(("page", "code"), docs_examples())
def test_docs_example_runs(page, code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(code, str(page.relative_to(REPO)), "exec"), {"__name__": "docs_example"})
