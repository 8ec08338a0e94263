"""Flame Tomography compute backend (no Blender imports).

Public API::

    from flame_tomography.backend import Scene
    scene = Scene.load("sample_scenes/paper_plenoptic_small.toml")
    A = scene.system_model("plenoptic")
    y = A.forward(x)          # float32 (nx, ny, nz) -> float32 (rows, cols)
    x2 = A.adjoint(y)
"""
from .cameras import Camera, GeometryError, MicrolensArray, ModelSettings
from .scene import Scene, SceneError
from .system import SystemModel
from .volume import VolumeGrid, phantom, voxelize

__all__ = ["Camera", "GeometryError", "MicrolensArray", "ModelSettings", "Scene", "SceneError",
           "SystemModel", "VolumeGrid", "phantom", "voxelize"]
