"""What the tool makes for people and simulators: renders, textures and exports (paper section 2.5's shading).

The choices offered to users live here, once, without importing VTK, so the CLI's ``--help`` and
the Slicer module's parameter node read them cheaply.
"""

from ..parameters import DEFAULT_MAX_SIZE, DEFAULT_TEXEL_MM, RAY_MM  # the bake's defaults, from their one source

METHODS = ("two-texture", "single", "mirrored", "naive")  # render shading: the paper's, seam-free single, baselines
VIEWS = ("outside", "endoscopic")
TEXTURE_NAMES = ("checker", "mucosa", "strips", "noise")  # every generated texture (noise serves the seam measure)
USER_TEXTURES = ("mucosa", "checker", "strips")  # the textures offered for rendering and export


__all__ = ["DEFAULT_MAX_SIZE", "DEFAULT_TEXEL_MM", "METHODS", "RAY_MM", "TEXTURE_NAMES", "USER_TEXTURES", "VIEWS"]
