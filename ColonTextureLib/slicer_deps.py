"""What the Slicer module installs, under the name the module imports: re-exports :mod:`ColonTextureLib.slicer.deps`.

This module holds no code; ``from ColonTextureLib import slicer_deps`` keeps working with every
public name of :mod:`ColonTextureLib.slicer.deps` (plain Python 3.9+, no Slicer, no numpy).
"""

from __future__ import annotations

from .slicer.deps import (
    Requirement,
    constraints_text,
    installed_versions,
    missing,
    normalize,
    parse_requirements,
    pip_arguments,
    requirements_for,
    write_constraints,
)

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
