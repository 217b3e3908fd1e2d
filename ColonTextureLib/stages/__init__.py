"""The paper's stages, one module each: segmentation (2.1), surface (2.2), centreline (2.3),
correspondence (2.4: Laplace and the Eulerian PDE) and tcoords (2.5)."""
