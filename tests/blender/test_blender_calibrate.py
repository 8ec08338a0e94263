"""*Calibrate Cameras* in Blender (issue 12): the operator moves the camera objects to the
poses the backend finds from ray-cast images of a checkerboard (tests/target_render.py), adds
the board as a checkered plane, and both survive saving and reopening the .blend."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "calibration"))

from blender_helpers import have_oiio

pytestmark = pytest.mark.blender


def test_calibrate_cameras_moves_the_cameras_and_shows_the_target(fresh, tmp_path):
    pytest.importorskip("cv2")
    if not have_oiio():
        pytest.skip("the target's renders are read as image files: Blender 4.2/4.3 have no OpenImageIO")
    from calib_setup import BOARD, nominal_dict, render_all, target_table, true_dict, write_target

    from flame_tomography.addon import sync
    from flame_tomography.addon.operators import calibrate
    from flame_tomography.backend.scene.scene import Scene
    bpy = fresh
    nominal = nominal_dict()
    truth = Scene.from_dict(true_dict(nominal))
    (tmp_path / "scene.toml").write_text(Scene.from_dict(nominal).to_toml())
    write_target(tmp_path / "target.toml", target_table())
    render_all(true_dict(nominal), BOARD, tmp_path / "images")
    assert bpy.ops.flametomo.import_scene(filepath=str(tmp_path / "scene.toml")) == {"FINISHED"}
    scene = bpy.context.scene
    assert bpy.ops.flametomo.calibrate_cameras(target=str(tmp_path / "target.toml"),
                                               images=str(tmp_path / "images")) == {"FINISHED"}

    def check():
        cams = {sync.model_name(ob): ob for ob in sync.camera_objects(bpy.context.scene)}
        assert set(cams) == {"center", "left", "right"}
        for name, ob in cams.items():
            position, look_at, up = sync.pose(ob, bpy.context.scene)
            # Blender keeps the placement in single precision: a few µm at 722 mm
            assert np.linalg.norm(np.subtract(position, truth.camera(name).position)) < 0.5
        board = bpy.data.objects[calibrate.TARGET_OBJECT]
        assert len(board.data.polygons) == 12 * 9
        centre = np.array(board.matrix_world.translation) * 1000.0 * bpy.context.scene.unit_settings.scale_length
        np.testing.assert_allclose(centre, BOARD["center"], atol=1e-3)
        assert {m.name for m in board.data.materials} == {"Calibration Target White", "Calibration Target Black"}

    check()
    # the exported scene carries the calibrated poses
    sc = sync.scene_from_blender(scene)
    assert np.linalg.norm(np.subtract(sc.camera("left").position, truth.camera("left").position)) < 0.5
    assert bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "calibrated.blend")) == {"FINISHED"}
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "calibrated.blend"))
    check()


def test_calibrate_cameras_bad_target_is_one_message(fresh, tmp_path):
    from calib_setup import nominal_dict

    from flame_tomography.backend.scene.scene import Scene
    bpy = fresh
    (tmp_path / "scene.toml").write_text(Scene.from_dict(nominal_dict()).to_toml())
    (tmp_path / "target.toml").write_text('[target]\nkind = "checkerboard"\nsqaures = [12, 9]\n')
    assert bpy.ops.flametomo.import_scene(filepath=str(tmp_path / "scene.toml")) == {"FINISHED"}
    with pytest.raises(RuntimeError, match="sqaures"):
        bpy.ops.flametomo.calibrate_cameras(target=str(tmp_path / "target.toml"), images=str(tmp_path))
