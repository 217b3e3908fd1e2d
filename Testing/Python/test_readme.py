"""The README's Python API example runs as written."""

from __future__ import annotations

import re

from conftest import REPO


def test_python_api_example_runs(tmp_path, monkeypatch, capsys):
    text = (REPO / "README.md").read_text()
    match = re.search(r"<!-- readme-example: python-api -->\s*```python\n(.*?)```", text, re.DOTALL)
    assert match, "the README lost its Python API example"
    monkeypatch.chdir(tmp_path)
    exec(compile(match.group(1), "README.md", "exec"), {"__name__": "readme"})
    printed = capsys.readouterr().out
    assert "texture 1" in printed  # the progress callback saw the stages end
    assert (tmp_path / "tube_colon.vtp").stat().st_size > 0 and (tmp_path / "tube_centreline.vtp").is_file()
