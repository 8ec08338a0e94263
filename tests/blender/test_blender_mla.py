"""A microlens array turned and shifted on the sensor in Blender (issue 15): the drawn lattice
follows ``microlens_array.rotation``/``offset`` and the plenoptic ``detector.offset`` (the
backend's lenslets, in the camera's frame), the keys import, export, and survive saving and
reopening the .blend."""
from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.blender

ROTATION, OFFSET, DETECTOR = 7.0, (0.031, -0.017), (0.044, 0.029)


def _centres(mla) -> np.ndarray:
    """(n, 2) lenslet disk centres of the drawn array, mm in the array's local frame."""
    import bpy

    from flame_tomography.addon.units import mm_per_unit
    n, seg = int(mla.data["lenslets"]), int(mla.data["segments"])
    co = np.array([v.co[:2] for v in mla.data.vertices[:n * seg]], dtype=float)
    return co.reshape(n, seg, 2).mean(axis=1) * mm_per_unit(bpy.context.scene)


def _scene_file(tmp_path):
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import scenes

    from flame_tomography.backend.scene import Scene
    cam = scenes.plenoptic(pixels=96, rotation=ROTATION, offset=OFFSET, detector_offset=DETECTOR)
    path = tmp_path / "scene.toml"
    path.write_text(Scene.from_dict(scenes.scene(cam)).to_toml())
    return path


def test_drawn_lattice_follows_rotation_and_offset(fresh, tmp_path):
    from flame_tomography.addon import sync
    from flame_tomography.backend.scene import Scene
    bpy = fresh
    assert bpy.ops.flametomo.import_scene(filepath=str(_scene_file(tmp_path))) == {"FINISHED"}
    (ob,) = sync.camera_objects(bpy.context.scene)
    c = ob.flametomo.camera
    assert c.mla_rotation == pytest.approx(ROTATION) and tuple(c.mla_offset) == pytest.approx(OFFSET)
    assert tuple(c.detector_offset) == pytest.approx(DETECTOR)

    def check(expect_rotation, expect_offset):
        model = Scene.from_dict({"volume": {"shape": [4, 4, 4], "voxel_size": [1.0] * 3},
                                 "camera": [sync.camera_dict(ob, bpy.context.scene)]}).cameras[0]
        m = model.microlens_array
        assert m.rotation == pytest.approx(expect_rotation) and m.offset == pytest.approx(expect_offset)
        want = np.array([l[:2] for l in m.lenslets(96 * 0.02 / 2, 96 * 0.02 / 2, origin=model.detector_offset)])
        got = _centres(sync.mla_object(ob))
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, atol=1e-5)       # float32 vertices
        return got

    turned = check(ROTATION, OFFSET)
    # back to a perfect array: the disks move (the lattice's own frame, centred on the axis)
    c.mla_rotation, c.mla_offset, c.detector_offset = 0.0, (0.0, 0.0), (0.0, 0.0)
    straight = check(0.0, (0.0, 0.0))
    assert np.min(np.abs(straight[:, 1] - 0.2 * np.sqrt(3) / 2 * np.round(straight[:, 1] / (0.2 * np.sqrt(3) / 2)))) \
        < 1e-6 and not np.allclose(np.sort(turned[:, 1])[:5], np.sort(straight[:, 1])[:5])
    exported = sync.camera_dict(ob, bpy.context.scene)
    assert "rotation" not in exported["microlens_array"] and "offset" not in exported["detector"]   # defaults left out
    c.mla_rotation, c.mla_offset, c.detector_offset = ROTATION, OFFSET, DETECTOR
    check(ROTATION, OFFSET)

    # save and reopen: the settings and the drawing with them
    path = tmp_path / "mla.blend"
    assert bpy.ops.wm.save_as_mainfile(filepath=str(path)) == {"FINISHED"}
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    (ob,) = sync.camera_objects(bpy.context.scene)
    c = ob.flametomo.camera
    assert c.mla_rotation == pytest.approx(ROTATION) and tuple(c.mla_offset) == pytest.approx(OFFSET)
    np.testing.assert_allclose(_centres(sync.mla_object(ob)), turned, atol=1e-6)
    exported = sync.camera_dict(ob, bpy.context.scene)
    assert exported["microlens_array"]["rotation"] == pytest.approx(ROTATION)
    assert exported["microlens_array"]["offset"] == pytest.approx(list(OFFSET))
    assert exported["detector"]["offset"] == pytest.approx(list(DETECTOR))
