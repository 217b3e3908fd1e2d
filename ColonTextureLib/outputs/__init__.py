"""What the tool makes for people and simulators: renders, textures and exports (paper section 2.5's shading).

The choices offered to users live here, once, without importing VTK, so the CLI's ``--help`` and
the Slicer module's parameter node read them cheaply.
"""

METHODS = ("two-texture", "single", "mirrored", "naive")  # render shading: the paper's, seam-free single, baselines
VIEWS = ("outside", "endoscopic")
TEXTURE_NAMES = ("checker", "mucosa", "strips", "noise")  # every generated texture (noise serves the seam measure)
USER_TEXTURES = ("mucosa", "checker", "strips")  # the textures offered for rendering and export

# normal-map bake defaults (ColonTextureLib.outputs.normal_map), here so the CLI's --help needs no VTK
DEFAULT_TEXEL_MM = 0.25  # mm of wall per texel (half a 0.5 mm voxel: no detail of the mask is lost)
DEFAULT_MAX_SIZE = 8192  # texels along the atlas's longer side (what most GPUs take as one texture)
RAY_MM = 4.0  # rays reach this far either side of the mesh: the decimated wall cuts bumps up to 3 mm high

__all__ = ["DEFAULT_MAX_SIZE", "DEFAULT_TEXEL_MM", "METHODS", "RAY_MM", "TEXTURE_NAMES", "USER_TEXTURES", "VIEWS"]
