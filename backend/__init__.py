"""Flame Tomography compute backend (no Blender imports).

Packages, each importing only those below it (``tests/test_layers.py``)::

    cli/           the command line, one module per verb
    sequence/      image sequences on Dask
    design/        coverage, predicted resolution, placement search
    calibration/   camera poses, microlens arrays, refinement from the flame
    solver/        FISTA with camera gains, ordered subsets, the regulariser
    measurements/  recorded images, noise and weights, support, quality metrics
    scene/         scene files: the schema table, loading, checks before work
    model/         the camera model and its back-ends
    files/         images, volumes, output folders as whole sets

    simulate.py    simulated images of a volume; preview.py: fast repeated previews
    progress.py    progress and cancellation of long work

Public API::

    from flame_tomography.backend import Scene
    scene = Scene.load("sample_scenes/paper_plenoptic_small.toml")
    A = scene.system_model("plenoptic")
    y = A.forward(x)          # float32 (nx, ny, nz) -> float32 (rows, cols)
    x2 = A.adjoint(y)
"""
from .model.cameras import Camera, GeometryError, MicrolensArray, ModelSettings
from .model.occluders import CodedMask, Occluder
from .model.system import SystemModel
from .model.volume import VolumeGrid, phantom, voxelize
from .scene.scene import Scene, SceneError

__all__ = ["Camera", "CodedMask", "GeometryError", "MicrolensArray", "ModelSettings", "Occluder", "Scene",
           "SceneError", "SystemModel", "VolumeGrid", "phantom", "voxelize"]
