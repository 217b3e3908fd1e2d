"""A Slicer 3D view off screen: a view node, and Slicer's camera, view and model displayable managers on a renderer.

The displayable managers are slicer-core's (``vtkMRMLThreeDViewDisplayableManagerFactory``), so what
renders is the actor Slicer itself makes for a model node.
"""

from __future__ import annotations

import numpy as np
import slicer
import vtk
from vtk.util import numpy_support

SIZE = (900, 700)


class View:
    """A Slicer 3D view on ``application_logic``'s scene, rendered off screen."""

    def __init__(self, scene, application_logic, size=SIZE) -> None:
        factory = slicer.vtkMRMLThreeDViewDisplayableManagerFactory.GetInstance()
        factory.SetMRMLApplicationLogic(application_logic)
        for name in (
            "vtkMRMLCameraDisplayableManager",
            "vtkMRMLViewDisplayableManager",
            "vtkMRMLModelDisplayableManager",
        ):
            if not factory.IsDisplayableManagerRegistered(name):
                factory.RegisterDisplayableManager(name)
        self.node = scene.AddNewNodeByClass("vtkMRMLViewNode")
        self.node.SetBoxVisible(False)
        self.node.SetAxisLabelsVisible(False)
        self.node.SetBackgroundColor(0.0, 0.0, 0.0)
        self.node.SetBackgroundColor2(0.0, 0.0, 0.0)
        self.renderer = vtk.vtkRenderer()
        self.window = vtk.vtkRenderWindow()
        self.window.SetOffScreenRendering(True)
        self.window.SetSize(*size)
        self.window.AddRenderer(self.renderer)
        self.interactor = vtk.vtkRenderWindowInteractor()
        self.interactor.SetRenderWindow(self.window)
        self.group = factory.InstantiateDisplayableManagers(self.renderer)
        self.group.SetMRMLDisplayableNode(self.node)
        self.models = self.group.GetDisplayableManagerByClassName("vtkMRMLModelDisplayableManager")

    def render(self, camera=None) -> np.ndarray:
        """The view's pixels (rows top first, RGB); ``camera(renderer)`` places the camera first."""
        self.window.Render()  # the displayable managers make their actors
        if camera is not None:
            camera(self.renderer)
        self.window.Render()
        grab = vtk.vtkWindowToImageFilter()
        grab.SetInput(self.window)
        grab.ReadFrontBufferOff()
        grab.Update()
        image = grab.GetOutput()
        width, height, _ = image.GetDimensions()
        array = numpy_support.vtk_to_numpy(image.GetPointData().GetScalars()).reshape(height, width, -1)
        return array[::-1, :, :3].copy()
