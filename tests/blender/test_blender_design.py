"""Designing a set-up in Blender (issue 13): Preview and live preview, Evaluate Set-up,
Optimize Placement.  Headless (the ``bpy`` module): timers never run, so the live
preview's debounce is driven through the functions the timer calls."""
from __future__ import annotations

import math

import numpy as np
import pytest

pytestmark = pytest.mark.blender


def _cameras(scene):
    from flame_tomography.addon import sync
    return {sync.model_name(ob): ob for ob in sync.camera_objects(scene)}


def _turn(ob, degrees):
    """The camera turned about the volume's vertical axis (y) through the origin: still aimed
    at the centre."""
    from mathutils import Matrix
    ob.matrix_world = Matrix.Rotation(math.radians(degrees), 4, "Y") @ ob.matrix_world


def _previews(bpy):
    from flame_tomography.addon import results
    return {img.name: results.image_to_array(img) for img in bpy.data.images if img.name.endswith(".preview")}


def test_preview_reimages_only_the_moved_camera_and_survives_reopen(quick, tmp_path):
    from flame_tomography.addon import preview
    bpy = __import__("bpy")
    preview.clear()
    scene = quick()
    assert bpy.ops.flametomo.preview() == {"FINISHED"}
    s = preview.session(scene.flametomo.backend)
    first = _previews(bpy)
    assert sorted(first) == ["left.preview", "plenoptic.preview", "right.preview"] and s.builds == 3
    assert all(a.max() > 0 for a in first.values())

    _turn(_cameras(scene)["left"], 20.0)
    assert bpy.ops.flametomo.preview() == {"FINISHED"}
    second = _previews(bpy)
    assert s.builds == 4 and s.projections == 4               # only the moved camera
    assert np.abs(second["left.preview"] - first["left.preview"]).max() > 0.05 * first["left.preview"].max()
    for name in ("plenoptic.preview", "right.preview"):
        np.testing.assert_array_equal(second[name], first[name])

    # live: an edit notes a change; the preview waits until the edits pause, then runs once
    scene.flametomo.live_preview = True
    _turn(_cameras(scene)["right"], -15.0)
    bpy.context.view_layer.update()                           # the depsgraph handler notes it
    assert preview._pending["since"] is not None
    preview.note_change(scene, now=100.0)
    assert preview.live_tick(now=100.1) > 0 and s.builds == 4  # still editing: nothing yet
    assert preview.live_tick(now=100.0 + preview.DEBOUNCE_S) is None
    assert s.builds == 5 and s.projections == 5
    third = _previews(bpy)
    assert np.abs(third["right.preview"] - second["right.preview"]).max() > 0.05 * second["right.preview"].max()
    assert preview.live_tick(now=200.0) is None and s.builds == 5     # nothing pending: nothing done

    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "p.blend"))
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "p.blend"))
    reopened = _previews(bpy)
    assert sorted(reopened) == sorted(third)
    for name in third:
        np.testing.assert_array_equal(reopened[name], third[name])


def test_preview_without_cameras_is_a_clear_error(fresh):
    bpy = fresh
    assert bpy.ops.flametomo.add_volume() == {"FINISHED"}
    with pytest.raises(RuntimeError, match="add at least one camera"):
        bpy.ops.flametomo.preview()
