"""The 3D Slicer side of the library: MRML scene nodes in and out, one role per module. No Qt imports.

Functions take MRML nodes from a ``vtkMRMLScene`` (Slicer's, or one built from the ``slicer-core``
wheel) and return numpy arrays and :class:`~ColonTextureLib.geometry.ImageGeometry` in LPS, or
add result nodes in RAS.

- :mod:`~ColonTextureLib.slicer.coordinates`: the one RAS <-> LPS boundary (volumes,
  segmentations, markups and models read in LPS; polydata and grids given back in RAS).
- :mod:`~ColonTextureLib.slicer.scene`: result nodes (model, centreline curve, texture volume,
  colon segmentation).
- :mod:`~ColonTextureLib.slicer.shading`: the two-texture shading and normal map on Slicer's
  actors, kept across scene loads and new views.
- :mod:`~ColonTextureLib.slicer.record`: the run record kept with the model (centreline, report).
- :mod:`~ColonTextureLib.slicer.texturing`: what the module's Logic runs
  (:func:`~ColonTextureLib.slicer.texturing.texture_colon`, automatic endpoints).
- :mod:`~ColonTextureLib.slicer.export`: the run's files written from the scene.
- :mod:`~ColonTextureLib.slicer.dissection`: the virtual dissection in the scene.
- :mod:`~ColonTextureLib.slicer.deps`: what the module installs into Slicer's Python (plain Python).

:mod:`ColonTextureLib.mrml` and :mod:`ColonTextureLib.slicer_deps` re-export these names. This
package imports nothing itself, so that :mod:`~ColonTextureLib.slicer.deps` stays free of numpy
and VTK; inside it, ``import slicer`` is an absolute import and means Slicer's own package.
"""
