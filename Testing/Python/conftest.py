"""Shared fixtures: phantom pipeline runs are made once per session (each takes seconds)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

REPO = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("COLONTEXTURE_SHARED", REPO.parent / "shared"))
REAL_COLON = SHARED / "data" / "gca-edin-00090"
REAL_CT = SHARED / "data" / "totalseg-example"


# End to end: whole runs, real data, subprocesses, Slicer releases' venvs. `pytest -m "not slow"` leaves
# the unit and phantom tests, the developer's loop; the full suite (scripts/test, CI) runs them all.
SLOW_MODULES = {
    "test_batch",
    "test_cli",
    "test_ct",
    "test_ct_fluid",
    "test_degenerate_input",
    "test_export",
    "test_export_markers",
    "test_hostile_input",
    "test_interrupted_runs",
    "test_normal_map",
    "test_qc_baselines",
    "test_readme",
    "test_request_report",
    "test_slicer_module",
    "test_slicer_releases",
    "test_topology_repair",
    "test_unfold",
}


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if item.module.__name__ in SLOW_MODULES or item.get_closest_marker("real_data"):
            item.add_marker(pytest.mark.slow)


def circular_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Absolute difference of angles (radians) after removing their best constant offset."""
    difference = np.angle(np.exp(1j * (a - b)))
    offset = np.angle(np.mean(np.exp(1j * difference)))
    return np.abs(np.angle(np.exp(1j * (difference - offset))))


@pytest.fixture(scope="session")
def torus_phantom():
    from ColonTextureLib.synthetic import phantoms

    return phantoms.torus_phantom(spacing=(0.7, 0.7, 1.0))


@pytest.fixture(scope="session")
def torus_result(torus_phantom):
    from ColonTextureLib import pipeline

    return pipeline.texture_mask(torus_phantom.mask, torus_phantom.geometry, closed=True)


@pytest.fixture(scope="session")
def tube_phantom():
    from ColonTextureLib.synthetic import phantoms

    return phantoms.tube_phantom(spacing=(0.7, 0.7, 1.0))


@pytest.fixture(scope="session")
def tube_result(tube_phantom):
    from ColonTextureLib import pipeline

    truth = tube_phantom.truth
    return pipeline.texture_mask(
        tube_phantom.mask, tube_phantom.geometry, rectum=truth["rectum_lps"], caecum=truth["caecum_lps"]
    )


@pytest.fixture(scope="session")
def real_colon():
    if not (REAL_COLON / "mask.nrrd").is_file():
        pytest.skip(f"real colon data not found at {REAL_COLON} (needs ../shared beside the repository)")
    path = json.loads((REAL_COLON / "path.json").read_text())
    return {"mask": REAL_COLON / "mask.nrrd", "points": np.asarray(path["points"]), "landmarks": path["landmarks"]}


@pytest.fixture(scope="session")
def real_colon_result(real_colon):
    """The shared real colon through the default pipeline, with the reference endpoints."""
    from ColonTextureLib import io, pipeline

    points, landmarks = real_colon["points"], real_colon["landmarks"]
    mask, geometry = io.image_to_array(io.read_image(real_colon["mask"]))
    caecum = points[(landmarks["ICVc"] + landmarks["AO"]) // 2]
    return pipeline.texture_mask(mask, geometry, rectum=points[0], caecum=caecum)


def tcoords_of(polydata) -> tuple[np.ndarray, np.ndarray]:
    from vtk.util import numpy_support

    uv = numpy_support.vtk_to_numpy(polydata.GetPointData().GetTCoords()).astype(float)
    return uv[:, 0], uv[:, 1]


def points_of(polydata) -> np.ndarray:
    from vtk.util import numpy_support

    return numpy_support.vtk_to_numpy(polydata.GetPoints().GetData()).astype(float)
