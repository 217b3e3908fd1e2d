"""The library under each supported 3D Slicer release's Python and bundled packages (5.8, 5.10, 5.12).

For every ``Testing/SlicerReleases/constraints-slicer-5.X.txt`` (the release's bundled pins, read
from its ``SuperBuild/`` files) a venv is made with that release's Python minor and the bundled
packages the library touches, at their pins, then the module's glTF requirement is added the way
the module adds it inside Slicer (:mod:`ColonTextureLib.slicer_deps`). The venvs are cached in
``~/.cache/colontexture-slicer/`` (``COLONTEXTURE_SLICER_CACHE``), keyed by a hash of the Python
version, the constraints, the module's requirements and this recipe: a first run downloads
(about 30 s per release), later runs reuse them.

Interpreters: ``SLICER_PYTHON_3_9`` / ``SLICER_PYTHON_3_12``, else pyenv's
``~/.pyenv/versions/3.X.*``; a release whose Python is missing is skipped with that reason.
``COLONTEXTURE_SKIP_SLICER_RELEASES=1`` skips them all (machines without PyPI).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import REPO

RELEASES = {"5.8": "3.9", "5.10": "3.12", "5.12": "3.12"}
HERE = REPO / "Testing" / "SlicerReleases"
REQUIREMENTS = REPO / "ColonTexture" / "Resources" / "requirements.txt"
CACHE = Path(os.environ.get("COLONTEXTURE_SLICER_CACHE", Path.home() / ".cache" / "colontexture-slicer"))
# the bundled packages the library (or pip, or a requirement's resolution) touches; the others stay pinned by -c
SLIM = {
    "numpy", "scipy", "vtk", "simpleitk", "pillow", "packaging", "pyparsing", "python-dateutil", "six",
    "typing-extensions", "setuptools", "wheel",
}  # fmt: skip
RECIPE = "2"  # bump when the way a venv is built changes

if os.environ.get("COLONTEXTURE_SKIP_SLICER_RELEASES"):
    pytest.skip("COLONTEXTURE_SKIP_SLICER_RELEASES is set", allow_module_level=True)


def normalize(name: str) -> str:
    return name.lower().replace("_", "-").replace(".", "-")


def pins(release: str) -> dict[str, str]:
    """``{normalised name: version}`` of a release's constraints file."""
    found = {}
    for line in (HERE / f"constraints-slicer-{release}.txt").read_text().splitlines():
        text = line.split("#", 1)[0].strip()
        if text:
            name, version = text.split("==")
            found[normalize(name)] = version
    return found


def interpreter(minor: str) -> str | None:
    env = os.environ.get("SLICER_PYTHON_" + minor.replace(".", "_"))
    candidates = [env] if env else []
    candidates += [str(p / "bin" / "python") for p in sorted(Path("~/.pyenv/versions").expanduser().glob(f"{minor}.*"))]
    for candidate in candidates:
        probe = subprocess.run([candidate, "-c", "import sys; print(sys.version_info[:2])"], capture_output=True)
        if probe.returncode == 0:
            return candidate
    return None


def run(command, **options) -> subprocess.CompletedProcess:
    done = subprocess.run(command, capture_output=True, text=True, **options)
    if done.returncode != 0:
        pytest.fail(f"{' '.join(map(str, command))} exited {done.returncode}:\n{(done.stderr or done.stdout)[-3000:]}")
    return done


def deps_call(python: Path, code: str, *arguments) -> str:
    """Run ``code`` in the venv's Python with the checkout's ColonTextureLib.slicer_deps imported."""
    prelude = f"import sys; sys.path.insert(0, {str(REPO)!r}); from ColonTextureLib import slicer_deps\n"
    return run([str(python), "-c", prelude + code, *map(str, arguments)]).stdout


def release_venv(release: str) -> Path:
    """The cached venv of a release (built on first use, under a lock so parallel sessions share it)."""
    python = interpreter(RELEASES[release])
    if python is None:
        pytest.skip(f"Slicer {release} needs Python {RELEASES[release]}: none found (set SLICER_PYTHON_3_X)")
    key = hashlib.sha256()
    key.update(run([python, "-V"]).stdout.encode() + run([python, "-V"]).stderr.encode())
    for path in (HERE / f"constraints-slicer-{release}.txt", REQUIREMENTS):
        key.update(path.read_bytes())
    key.update(RECIPE.encode())
    CACHE.mkdir(parents=True, exist_ok=True)
    venv = CACHE / f"slicer-{release}-{key.hexdigest()[:12]}"
    with open(CACHE / f"slicer-{release}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (venv / ".complete").is_file():
            return venv
        for old in CACHE.glob(f"slicer-{release}-*"):
            shutil.rmtree(old, ignore_errors=True)  # a venv for other pins or requirements
        run([python, "-m", "venv", str(venv)])
        bin_python = venv / "bin" / "python"
        bundled = pins(release)
        run([str(bin_python), "-m", "pip", "install", "-q", f"pip=={bundled['pip']}"], timeout=600)
        slim = [f"{name}=={version}" for name, version in bundled.items() if name in SLIM]
        # Slicer installs its packages from hash-pinned files, without their PyPI dependencies
        run([str(bin_python), "-m", "pip", "install", "-q", "--only-binary", ":all:", "--no-deps", *slim], timeout=900)
        # what the module does in Slicer before a glTF export: the missing requirement, under constraints
        arguments = json.loads(
            deps_call(
                bin_python,
                "import json\n"
                "needed = slicer_deps.missing(slicer_deps.requirements_for(sys.argv[1], ['glb']))\n"
                "path = slicer_deps.write_constraints(sys.argv[2], exclude=[r.name for r in needed])\n"
                "print(json.dumps(slicer_deps.pip_arguments(needed, path)))",
                REQUIREMENTS,
                venv / "runtime-constraints.txt",
            )
        )
        assert arguments[:2] == ["-c", str(venv / "runtime-constraints.txt")] and len(arguments) > 2, arguments
        release_pins = str(HERE / f"constraints-slicer-{release}.txt")
        run([str(bin_python), "-m", "pip", "install", "-q", "-c", release_pins, *arguments], timeout=900)
        (venv / ".complete").write_text("ok\n")
    return venv


@pytest.mark.parametrize("release", list(RELEASES))
def test_phantom_pipeline_runs_under_the_release(release, tmp_path):
    venv = release_venv(release)
    out = tmp_path / "result.json"
    command = [str(venv / "bin" / "python"), str(HERE / "run_phantoms.py"), "--src", str(REPO), "--out", str(out)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=900, env={**os.environ, "PYTHONPATH": ""})
    assert out.is_file(), f"run_phantoms.py exited {done.returncode}:\n{(done.stderr or done.stdout)[-3000:]}"
    result = json.loads(out.read_text())
    failed = [f"{s['stage']}: {s['error']}\n    at {s['where']}" for s in result["stages"] if not s["ok"]]
    assert not failed, f"Slicer {release} (Python {result['versions']['python']}):\n" + "\n".join(failed)
    bundled = pins(release)
    for name in ("numpy", "scipy", "vtk", "simpleitk"):
        assert result["versions"]["SimpleITK" if name == "simpleitk" else name] == bundled[name]
    assert [s["stage"] for s in result["stages"]] == ["imports", "tube", "torus", "ct", "export", "normal map"]
    tube = next(s for s in result["stages"] if s["stage"] == "tube")["detail"]
    assert tube["tears"] == 0 and tube["points"] > 1000
    assert next(s for s in result["stages"] if s["stage"] == "normal map")["detail"]["hit_fraction"] > 0.99


def resolved(python: Path, *arguments, tmp_path: Path) -> dict[str, str]:
    """``{name: version}`` pip would install for ``arguments`` (``pip install --dry-run --report``)."""
    report = tmp_path / "report.json"
    run([str(python), "-m", "pip", "install", "-q", "--dry-run", "--report", str(report), *arguments], timeout=600)
    plan = json.loads(report.read_text())["install"]
    return {normalize(item["metadata"]["name"]): item["metadata"]["version"] for item in plan}


@pytest.mark.parametrize("release", list(RELEASES))
def test_module_requirements_leave_the_bundled_packages_alone(release, tmp_path):
    venv = release_venv(release)
    python = venv / "bin" / "python"
    bundled = pins(release)
    # every requirement of the module, resolved from scratch against the release's bundled set
    plan = resolved(
        python,
        "--ignore-installed",
        "-c",
        str(HERE / f"constraints-slicer-{release}.txt"),
        "-r",
        str(REQUIREMENTS),
        tmp_path=tmp_path,
    )
    assert {"pygltflib", "matplotlib"} <= set(plan)
    changed = {n: (bundled[n], version) for n, version in plan.items() if bundled.get(n, version) != version}
    assert not changed, f"Slicer {release}: the module's requirements would change bundled packages {changed}"


@pytest.mark.parametrize("release", list(RELEASES))
def test_runtime_constraints_keep_installed_packages_even_for_pyamg(release, tmp_path):
    """The constraints the module writes at run time (from what is installed) stop any upgrade.

    pyamg 5.4 wants scipy >= 1.15: unconstrained, pip would replace Slicer 5.10's scipy 1.13.1.
    """
    venv = release_venv(release)
    python = venv / "bin" / "python"
    constraints = tmp_path / "constraints.txt"
    deps_call(python, f"slicer_deps.write_constraints({str(constraints)!r})")
    installed = {
        normalize(line.split("==")[0]): line.split("==")[1].lstrip("=")
        for line in constraints.read_text().splitlines()
        if "==" in line and not line.startswith("#")
    }
    assert installed["scipy"] == pins(release)["scipy"] and installed["numpy"] == pins(release)["numpy"]
    plan = resolved(python, "-c", str(constraints), "pyamg>=5.0,<6", "matplotlib>=3.7,<4", tmp_path=tmp_path)
    assert "pyamg" in plan and "matplotlib" in plan
    assert not set(plan) & set(installed), f"would replace installed packages: {sorted(set(plan) & set(installed))}"
