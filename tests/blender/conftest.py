"""Fixtures of the Blender tests: the add-on registered once per module, an empty file per
test, the compute backend to use, and a quick set-up of the small sample scene."""
from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SMALL3 = REPO / "sample_scenes" / "paper_three_cameras_small.toml"


@pytest.fixture(scope="module")
def bpy(bpy_module):
    import flame_tomography
    flame_tomography.register()
    yield bpy_module
    flame_tomography.unregister()


@pytest.fixture
def fresh(bpy):
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    return bpy


@pytest.fixture(scope="module")
def backend(bpy):
    from flame_tomography.addon import checks
    return "opencl" if checks.opencl_status()[0] else "numpy"


def quick_setup(bpy, backend, iterations=2, shape=16):
    """The small three-camera sample made quick (same box and optics, a coarser volume,
    2² angular samples, no phantom supersampling, few iterations): the paths under test
    are the same, the numbers cheaper."""
    from flame_tomography.addon import sync
    scene = bpy.context.scene
    assert bpy.ops.flametomo.load_sample_scene(name=SMALL3.stem) == {"FINISHED"}
    v = sync.volume_object(scene).flametomo.volume
    v.shape = (shape,) * 3
    v.voxel_size = (100.0 / shape,) * 3
    v.supersample = 1
    for ob in sync.camera_objects(scene):
        ob.flametomo.camera.angular_samples = (2, 2)
    scene.flametomo.backend = backend
    scene.flametomo.iterations = iterations
    return scene


@pytest.fixture
def quick(fresh, backend):
    """``quick(**kw)``: the quick set-up (``quick_setup``) in the fresh file."""
    return lambda **kw: quick_setup(fresh, backend, **kw)
