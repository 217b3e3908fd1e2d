"""Normal maps as files: ``normal_map.png`` written and read (16-bit RGB, the (T, B, N) components).

The baking itself (paper section 2.2) is the pipeline's stage :mod:`ColonTextureLib.stages.normal_map`;
its public names are re-exported here, where the outputs have always been found.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..stages import normal_map as _stage
from ..stages.normal_map import *  # noqa: F403 - the baking's public names, where they were documented
from ..stages.normal_map import NormalMap, decode, encode
from .textures import read_png, write_png

__all__ = sorted([*_stage.__all__, "read_normal_map", "write_normal_map"])


def write_normal_map(normal_map: NormalMap | np.ndarray, path: str | Path) -> Path:
    """Write ``normal_map.png`` (RGB, 16 bit, row 0 = V 0 at the top), atomically."""
    normals = normal_map.normals if isinstance(normal_map, NormalMap) else np.asarray(normal_map)
    return write_png(encode(normals), path)


def read_normal_map(path: str | Path) -> np.ndarray:
    """``normal_map.png`` as ``(height, width, 3)`` float32 (T, B, N) components, row 0 at V = 0."""
    path = Path(path)
    if not path.is_file():
        msg = f"'{path}' does not exist; bake it with 'colontexture bake DIR'"
        raise InputError(msg)
    image = read_png(path)
    if image.ndim != 3 or image.shape[2] != 3:
        msg = f"'{path}' is not an RGB normal map"
        raise InputError(msg)
    return decode(image)
