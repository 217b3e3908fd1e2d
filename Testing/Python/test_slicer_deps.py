"""What the Slicer module installs and the constraints that keep Slicer's packages (no Slicer needed)."""

from __future__ import annotations

import pytest
from conftest import REPO

from ColonTextureLib import slicer_deps
from ColonTextureLib.errors import InputError

REQUIREMENTS = REPO / "ColonTexture" / "Resources" / "requirements.txt"


def test_each_action_needs_only_its_own_packages():
    assert slicer_deps.requirements_for(REQUIREMENTS, ()) == []
    assert [r.spec for r in slicer_deps.requirements_for(REQUIREMENTS, ["glb"])] == ["pygltflib>=1.16,<2"]
    assert [r.name for r in slicer_deps.requirements_for(REQUIREMENTS, ["qc"])] == ["matplotlib"]


def test_missing_checks_name_and_version():
    wanted = slicer_deps.parse_requirements(["pygltflib>=1.16,<2  # for: glb", "Six>=1.10"])
    installed = {"pygltflib": "1.15.0", "six": "1.16.0"}
    assert [r.name for r in slicer_deps.missing(wanted, installed)] == ["pygltflib"]
    assert [r.name for r in slicer_deps.missing(wanted, {"six": "1.16.0", "pygltflib": "1.16.5"})] == []
    assert [r.name for r in slicer_deps.missing(wanted, {})] == ["pygltflib", "Six"]


def test_constraints_pin_every_installed_package_except_those_being_installed():
    installed = {"numpy": "2.0.2", "scipy": "1.13.1", "vtk": "9.2.20230607", "pygltflib": "1.15", "odd": "2.3.1-slicer"}
    text = slicer_deps.constraints_text(installed, exclude=["PyGLTFLib"])
    lines = [line for line in text.splitlines() if not line.startswith("#")]
    assert lines == ["numpy==2.0.2", "odd===2.3.1-slicer", "scipy==1.13.1", "vtk==9.2.20230607"]


def test_this_pythons_constraints_hold_its_numpy_and_scipy(tmp_path):
    import numpy
    import scipy

    path = slicer_deps.write_constraints(tmp_path / "c.txt")
    text = path.read_text()
    assert f"numpy=={numpy.__version__}" in text and f"scipy=={scipy.__version__}" in text
    needed = slicer_deps.parse_requirements(["pygltflib>=1.16,<2"])
    assert slicer_deps.pip_arguments(needed, path) == ["-c", str(path), "pygltflib>=1.16,<2"]


def test_an_unreadable_requirement_is_one_line_input_error():
    with pytest.raises(InputError, match="cannot read the requirement") as error:
        slicer_deps.parse_requirements([">=1.0"])
    assert "\n" not in str(error.value)
