"""What the Slicer module installs, and the pip constraints that keep Slicer's own packages as they are.

3D Slicer bundles numpy, scipy, VTK, SimpleITK and more; replacing any of them breaks Slicer.
ColonTexture needs nothing beyond them to texture a colon; an action may need one more package
(``pygltflib`` for glTF export, ``matplotlib`` for the QC page). The module's
``Resources/requirements.txt`` lists those, each tagged with the action that needs it
(``pygltflib>=1.16,<2  # for: glb``). Before installing, :func:`constraints_text` pins every
distribution already installed at its installed version, so pip can add packages but never
upgrade or downgrade one that is there.

Plain Python (3.9+), no Slicer, no numpy: the module calls it inside Slicer; the tests call it
anywhere.

Examples
--------
>>> [r.actions for r in parse_requirements(["# a comment", "pygltflib>=1.16,<2  # for: glb", "six"])]
[('glb',), ()]
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from ..errors import InputError

__all__ = [
    "Requirement",
    "constraints_text",
    "installed_versions",
    "missing",
    "normalize",
    "parse_requirements",
    "pip_arguments",
    "requirements_for",
    "write_constraints",
]

_NAME = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)")
_ACTIONS = re.compile(r"#\s*for:\s*([\w, -]+)")
_PEP440 = re.compile(r"^\d+(\.\d+)*((a|b|rc)\d+)?(\.post\d+)?(\.dev\d+)?(\+[A-Za-z0-9.]+)?$")


@dataclass(frozen=True)
class Requirement:
    """One line of a requirements file.

    Parameters
    ----------
    name
        Distribution name as written.
    spec
        The requirement as pip reads it (``name>=1,<2``), without the comment.
    actions
        Actions that need it (``glb``, ``qc``); empty: every action.
    """

    name: str
    spec: str
    actions: tuple[str, ...] = ()


def normalize(name: str) -> str:
    """PEP 503 normalised distribution name (``Python_Dateutil`` -> ``python-dateutil``).

    Parameters
    ----------
    name
        A distribution name.

    Returns
    -------
    str
        The lower-case name with runs of ``-``, ``_`` and ``.`` replaced by one ``-``.
    """
    return re.sub(r"[-_.]+", "-", name).lower()


def parse_requirements(lines) -> list[Requirement]:
    """Requirements from the lines of a requirements file (comments, blank lines and options skipped).

    Parameters
    ----------
    lines
        The file's lines.

    Returns
    -------
    list of Requirement
        In file order.
    """
    requirements = []
    for line in lines:
        text = line.split("#", 1)[0].strip()
        if not text or text.startswith("-"):
            continue
        match = _NAME.match(text)
        if match is None:
            msg = f"cannot read the requirement {line.strip()!r}"
            raise InputError(msg)
        tag = _ACTIONS.search(line)
        actions = tuple(a.strip() for a in tag.group(1).split(",") if a.strip()) if tag else ()
        requirements.append(Requirement(match.group(1), text, actions))
    return requirements


def requirements_for(path, actions=()) -> list[Requirement]:
    """The requirements in ``path`` that the given actions need (untagged lines are always needed).

    Parameters
    ----------
    path
        A requirements file.
    actions
        Action names (``"glb"``, ``"qc"``); texturing alone is the empty tuple.

    Returns
    -------
    list of Requirement
    """
    wanted = set(actions)
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    return [r for r in parse_requirements(lines) if not r.actions or wanted & set(r.actions)]


def installed_versions() -> dict[str, str]:
    """Every distribution this Python can import from, by normalised name, with its installed version.

    Returns
    -------
    dict
        ``{normalised name: version}``; the first one found wins when a name is installed twice.
    """
    versions: dict[str, str] = {}
    for dist in metadata.distributions():
        name = dist.metadata["Name"]
        if name and dist.version:
            versions.setdefault(normalize(name), dist.version)
    return versions


def _satisfied(spec: str, version: str) -> bool:
    """Whether ``version`` meets the specifiers of ``spec`` (True when ``packaging`` is unavailable)."""
    try:
        from packaging.requirements import Requirement as _Parsed  # (optional: a plain Python may lack it)
        from packaging.version import InvalidVersion  # (optional: a plain Python may lack it)
    except ImportError:  # every Slicer release bundles packaging; without it, being installed is enough
        return True
    try:
        return _Parsed(spec).specifier.contains(version, prereleases=True)
    except InvalidVersion:
        return True


def missing(requirements, installed: dict[str, str] | None = None) -> list[Requirement]:
    """The requirements that are not installed, or installed at a version outside their range.

    Parameters
    ----------
    requirements
        :class:`Requirement` objects.
    installed
        ``{normalised name: version}``; default :func:`installed_versions`.

    Returns
    -------
    list of Requirement
    """
    installed = installed_versions() if installed is None else installed
    return [
        r
        for r in requirements
        if normalize(r.name) not in installed or not _satisfied(r.spec, installed[normalize(r.name)])
    ]


def constraints_text(installed: dict[str, str] | None = None, exclude=()) -> str:
    """A pip constraints file pinning every installed distribution at its version.

    Parameters
    ----------
    installed
        ``{normalised name: version}``; default :func:`installed_versions` (Slicer's bundled
        packages and anything installed since).
    exclude
        Names not to pin: the packages being installed (an old copy may be replaced).

    Returns
    -------
    str
        One ``name==version`` line per distribution (``===`` for a version that is not PEP 440,
        such as a source build's); pip then refuses any plan that would change one.
    """
    installed = installed_versions() if installed is None else installed
    skip = {normalize(n) for n in exclude}
    lines = ["# written by ColonTexture: the packages this Python already has, kept at their versions"]
    for name in sorted(installed):
        if name in skip:
            continue
        version = installed[name]
        lines.append(f"{name}=={version}" if _PEP440.match(version) else f"{name}==={version}")
    return "\n".join(lines) + "\n"


def write_constraints(path, installed: dict[str, str] | None = None, exclude=()) -> Path:
    """Write :func:`constraints_text` to ``path``.

    Parameters
    ----------
    path
        The file to write.
    installed, exclude
        As for :func:`constraints_text`.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    path.write_text(constraints_text(installed, exclude), encoding="utf-8")
    return path


def pip_arguments(requirements, constraints_path) -> list[str]:
    """``pip install`` arguments (after ``install``) for ``slicer.util.pip_install`` on Slicer 5.8 and 5.10.

    Parameters
    ----------
    requirements
        :class:`Requirement` objects to install.
    constraints_path
        The file from :func:`write_constraints`.

    Returns
    -------
    list of str
        ``["-c", constraints_path, spec, ...]``: a list, so that paths with spaces need no quoting.
    """
    return ["-c", str(constraints_path), *(r.spec for r in requirements)]
