"""Quality of a parameterisation (folds, tears, stretch, conformality, topology): the measures live in
:mod:`ColonTextureLib.stages.quality`, the pipeline's ``quality`` stage, which the other stages use
too; this module keeps their documented place among the evaluation tools."""

from __future__ import annotations

from ..stages import quality as _stage
from ..stages.quality import *  # noqa: F403 - the stage's public names, where they were documented

__all__ = list(_stage.__all__)
