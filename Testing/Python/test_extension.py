"""The Slicer extension's distribution files: what the Extensions Index checks before it lists an extension.

The catalog entries are validated against Slicer's own catalog-entry schema (read in place from
``../shared/slicer-python/Schemas``); the top-level ``CMakeLists.txt`` metadata is checked as the
Index's reviewers and its build read it.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from conftest import REPO, SHARED

SCHEMAS = SHARED / "slicer-python" / "Schemas"
RELEASES = ("5.8", "5.10", "5.12")
RAW = "https://raw.githubusercontent.com/colontexture/ColonTexture/main/"


def catalog_entries() -> list[Path]:
    return [REPO / "ColonTexture.json", *(REPO / "Catalog" / release / "ColonTexture.json" for release in RELEASES)]


def cmake_settings() -> dict[str, str]:
    text = (REPO / "CMakeLists.txt").read_text()
    return dict(re.findall(r'set\((EXTENSION_[A-Z_]+) +"?(.*?)"?\)(?: *#.*)?$', text, re.MULTILINE))


@pytest.mark.parametrize("path", catalog_entries(), ids=lambda p: str(p.relative_to(REPO)))
def test_each_catalog_entry_validates_against_slicers_schema(path):
    jsonschema = pytest.importorskip("jsonschema")
    if not SCHEMAS.is_dir():
        pytest.skip(f"Slicer's catalog schemas not found at {SCHEMAS} (needs ../shared beside the repository)")
    entry = json.loads(path.read_text())
    schema_file = SCHEMAS / entry["$schema"].rstrip("#").rsplit("/", 1)[-1]
    assert schema_file.is_file(), f"{path.name} names a schema Slicer does not have: {entry['$schema']}"
    jsonschema.validate(entry, json.loads(schema_file.read_text()))
    assert entry["category"] == cmake_settings()["EXTENSION_CATEGORY"]
    assert entry["scm_url"] == cmake_settings()["EXTENSION_HOMEPAGE"] + ".git"


def test_one_catalog_entry_per_supported_release_branch():
    revisions = {json.loads(path.read_text())["scm_revision"] for path in catalog_entries()}
    assert revisions == {"main", *(f"slicer-{release}" for release in RELEASES)}


def test_cmake_metadata_is_what_the_index_asks_for():
    settings = cmake_settings()
    assert settings["EXTENSION_HOMEPAGE"].startswith("https://")
    assert settings["EXTENSION_STATUS"] in ("Experimental", "Beta", "Stable", "Production")
    assert settings["EXTENSION_DEPENDS"] == "NA"
    assert 50 <= len(settings["EXTENSION_DESCRIPTION"]) <= 1000
    # contributors: "Name (Affiliation)", comma separated; the project's name as the affiliation
    for contributor in settings["EXTENSION_CONTRIBUTORS"].split(","):
        assert re.fullmatch(r"[^()]+ \([^()]+\)", contributor.strip()), contributor
    assert "(ColonTexture)" in settings["EXTENSION_CONTRIBUTORS"]
    # the icon and the screenshots are files of this repository, at the URLs the catalog shows
    for url in [settings["EXTENSION_ICONURL"], *settings["EXTENSION_SCREENSHOTURLS"].split()]:
        assert url.startswith(RAW), url
        assert (REPO / url[len(RAW) :]).is_file(), url
    assert any("slicer_3d" in url for url in settings["EXTENSION_SCREENSHOTURLS"].split()), (
        "the screenshots should be of Slicer's own 3D view (scripts/slicer_screenshots.py)"
    )


def test_the_module_help_links_to_the_documentation_and_names_its_contributors():
    source = (REPO / "ColonTexture" / "ColonTexture.py").read_text()
    assert re.search(r"self\.parent\.helpText \+= _\(.<p>Documentation: <a href=", source)
    link = re.search(r'url="([^"]+)"', source).group(1)
    homepage = cmake_settings()["EXTENSION_HOMEPAGE"]
    assert link.startswith(homepage + "/blob/main/"), link
    assert (REPO / link[len(homepage + "/blob/main/") :]).is_file(), link
    assert "(ColonTexture)" in re.search(r"self\.parent\.contributors = \[(.*?)\]", source).group(1)


def test_the_readme_says_why_the_name_does_not_start_with_slicer():
    readme = (REPO / "README.md").read_text()
    assert "The extension's name" in readme and "exception" in readme
