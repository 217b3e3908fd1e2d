"""What the Slicer module installs, under the name the module imports: re-exports :mod:`ColonTextureLib.slicer.deps`.

This module holds no code; ``from ColonTextureLib import slicer_deps`` keeps working with every
public name of :mod:`ColonTextureLib.slicer.deps` (plain Python 3.9+, no Slicer, no numpy).
"""

from __future__ import annotations

from .slicer import deps as _deps
from .slicer.deps import *  # noqa: F403 - every public name of slicer.deps, under the module's old name

__all__ = list(_deps.__all__)
