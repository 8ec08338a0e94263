"""The extension in real use (issue 10): a project that is saved, reopened and moved.

Images and results belong to the .blend, file names are kept relative to it, operators
leave nothing half-made, the default render shows the flame.
"""
from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.blender


def _images(bpy):
    from flame_tomography.addon import results
    return {img.name: results.image_to_array(img) for img in bpy.data.images
            if img.name.endswith((".sim", ".measured"))}


def _cameras(bpy):
    from flame_tomography.addon import sync
    return {sync.model_name(ob): ob for ob in sync.camera_objects(bpy.context.scene)}


def test_images_survive_save_and_reopen(quick, tmp_path):
    """Simulated and imported images are packed into the .blend (float EXR, exact): after
    save and reopen they hold the same pixels, the camera still points at its measurement,
    whose source file name is kept relative to the .blend, and Reconstruct runs on them."""
    from flame_tomography.addon import sync
    from flame_tomography.backend.io import write_image
    scene = quick()
    bpy = __import__("bpy")
    project = tmp_path / "project"
    (project / "data").mkdir(parents=True)
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    rng = np.random.default_rng(3)
    measured = (rng.random((128, 128)) * 1e-3).astype(np.float32)       # not a simulation
    write_image(project / "data" / "left.exr", measured)
    assert bpy.ops.flametomo.import_images(filepath=str(project / "data" / "left.exr"),
                                           camera="left") == {"FINISHED"}
    cams = _cameras(bpy)
    assert cams["left"].flametomo.camera.measurement_image == str(project / "data" / "left.exr")  # unsaved
    before = _images(bpy)
    assert sorted(before) == ["left.measured", "left.sim", "plenoptic.sim", "right.sim"]
    assert all(np.abs(a).max() > 0 for a in before.values())

    assert bpy.ops.wm.save_as_mainfile(filepath=str(project / "flame.blend")) == {"FINISHED"}
    # the first save made the kept names relative to the .blend
    assert cams["left"].flametomo.camera.measurement_image == "//data/left.exr"
    assert bpy.data.images["left.measured"]["flametomo_file"] == "//data/left.exr"
    (project / "data" / "left.exr").unlink()                 # the .blend holds the pixels itself

    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    assert not _images(bpy)
    bpy.ops.wm.open_mainfile(filepath=str(project / "flame.blend"))
    after = _images(bpy)
    assert sorted(after) == sorted(before)
    for name, a in before.items():
        assert np.array_equal(after[name], a), name
        img = bpy.data.images[name]
        assert img.packed_file is not None and img.is_float and img.colorspace_settings.is_data
    cams = _cameras(bpy)
    assert cams["left"].flametomo.camera.image.name == "left.measured"
    assert cams["right"].flametomo.camera.image.name == "right.sim"
    assert cams["left"].flametomo.camera.measurement_image == "//data/left.exr"

    scene = bpy.context.scene
    assert bpy.ops.flametomo.reconstruct() == {"FINISHED"}
    (result,) = [ob for ob in scene.objects if ob.flametomo.role == "RESULT"]
    assert "emission" in [g.name for g in result.data.grids]
    # the result was written beside the .blend and is named relative to it
    assert result.data.filepath.startswith("//flame_tomography_out/flame/reconstruction/")
    assert (project / "flame_tomography_out" / "flame" / "reconstruction" / "recon.vdb").is_file()
    assert sync.camera_objects(scene)
