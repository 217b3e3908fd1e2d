"""ColonTexture: seam-free texture coordinates for colon surface meshes from CT.

Implements "Texture coordinate generation of colonic surface meshes for surgical simulation":
a lumen mask is meshed (2.2), its centreline extracted (2.3), every surface voxel mapped to the
centreline through Laplace's equation (2.4), and U (around, [0, 2)) and V (along, [0, 1])
texture coordinates interpolated onto the mesh (2.5). One module per stage; ``pipeline``
composes them. Physical space is LPS millimetres; numpy volumes are indexed ``[z, y, x]``.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .errors import InputError
from .geometry import ImageGeometry

__all__ = ["ImageGeometry", "InputError", "__version__"]
