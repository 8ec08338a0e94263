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


# -- Evaluate Set-up, Optimize Placement ----------------------------------------------------------

def _design(scene):
    from flame_tomography.addon.operators import design
    return {ob.name: ob for ob in design.design_objects(scene)}


def test_evaluate_setup_brings_back_volumes_slabs_and_summary_that_survive_a_moved_project(quick, tmp_path):
    import shutil

    from flame_tomography.addon import checks, panels
    from flame_tomography.addon.operators import design
    if not checks.have_module("openvdb"):
        pytest.skip("this Blender has no openvdb module")
    bpy = __import__("bpy")
    scene = quick(shape=12)
    scene.flametomo.design_points = 8
    project = tmp_path / "project"
    project.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(project / "design.blend"))
    assert bpy.ops.flametomo.evaluate_setup() == {"FINISHED"}
    obs = _design(scene)
    assert {"Design coverage", "Design fwhm_depth"} <= set(obs)
    slabs = {ob["flametomo_camera"]: ob for ob in obs.values() if ob.flametomo.role == "SLAB"}
    assert set(slabs) <= {"plenoptic", "left", "right"} and slabs
    cov = obs["Design coverage"]
    assert [g.name for g in cov.data.grids] and "coverage" in [g.name for g in cov.data.grids]
    lo, hi = cov["flametomo_range"]
    assert lo >= 0 and hi == 3.0                              # the three cameras see the centre
    assert design.legend_ramp(cov) is not None
    rows = dict(panels.summary_rows(scene))
    assert "Depth FWHM worst" in rows and rows["Seen by ≥ 1"].endswith("%")
    # each slab: a box along its camera's axis, centred (near + far)/2 in front of the lens, holding
    # the distance the camera is focused at (the centre of the volume for these cameras)
    from flame_tomography.addon.units import mm_per_unit
    k = mm_per_unit(scene)
    for name, ob in slabs.items():
        near, far = ob["flametomo_slab_mm"]
        cam = _cameras(scene)[name]
        lens = np.array(cam.matrix_world.translation) * k
        centre = np.array(ob.matrix_world.translation) * k
        axis = -np.array(cam.matrix_world.to_3x3().normalized().col[2])
        assert np.linalg.norm(centre - lens) == pytest.approx((near + far) / 2, rel=1e-4)
        assert np.allclose((centre - lens) / np.linalg.norm(centre - lens), axis, atol=1e-4)
        assert near < np.linalg.norm(lens) < far
    bpy.ops.wm.save_mainfile()

    moved = tmp_path / "moved"
    shutil.copytree(project, moved)
    shutil.rmtree(project)
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    bpy.ops.wm.open_mainfile(filepath=str(moved / "design.blend"))
    scene = bpy.context.scene
    obs = _design(scene)
    cov = obs["Design coverage"]
    assert cov.data.filepath.startswith("//")
    assert cov.data.grids.load() and "coverage" in [g.name for g in cov.data.grids]
    assert len([o for o in obs.values() if o.flametomo.role == "SLAB"]) == len(slabs)
    assert dict(panels.summary_rows(scene)) == rows


def test_evaluate_and_optimize_without_cameras_are_clear_errors(fresh):
    bpy = fresh
    assert bpy.ops.flametomo.add_volume() == {"FINISHED"}
    with pytest.raises(RuntimeError, match="camera"):
        bpy.ops.flametomo.evaluate_setup()
    from flame_tomography.addon.operators import design
    if design.have_scipy():
        with pytest.raises(RuntimeError, match="camera"):
            bpy.ops.flametomo.optimize_placement(move="left")


def test_optimize_placement_moves_the_chosen_cameras_in_one_undo_step(quick):
    from flame_tomography.addon import sync
    from flame_tomography.addon.operators import design
    from flame_tomography.backend.design import placement
    if not design.have_scipy():
        pytest.skip("this Blender's Python has no scipy: Optimize Placement is disabled (tested below)")
    bpy = __import__("bpy")
    scene = quick(shape=12)
    cams = _cameras(scene)
    _turn(cams["right"], -27.0)                              # right 3° from plenoptic: built badly
    before = {n: tuple(ob.matrix_world.translation) for n, ob in cams.items()}
    with pytest.raises(RuntimeError, match="no camera named 'nosuch'"):
        bpy.ops.flametomo.optimize_placement(move="nosuch")
    bpy.ops.ed.undo_push(message="before optimizing")
    assert bpy.ops.flametomo.optimize_placement(move="left,right", budget=6, confirm=0,
                                                min_separation=15.0) == {"FINISHED"}
    after = {n: tuple(ob.matrix_world.translation) for n, ob in _cameras(scene).items()}
    assert after["plenoptic"] == before["plenoptic"]
    assert after["right"] != before["right"]
    assert placement.separation_deg(sync.scene_from_blender(scene)) >= 15.0 - 1e-3
    # Blender pushes an UNDO operator's step when it finishes in the UI; the bpy module does not,
    # so the test pushes it: one step back puts both cameras where they were
    assert {"REGISTER", "UNDO"} <= design.FLAMETOMO_OT_optimize_placement.bl_options
    bpy.ops.ed.undo_push(message="Optimize Placement")
    bpy.ops.ed.undo()
    back = {n: tuple(ob.matrix_world.translation) for n, ob in _cameras(bpy.context.scene).items()}
    for n in before:
        assert back[n] == pytest.approx(before[n], abs=1e-5), n


def test_optimize_is_disabled_with_a_clear_message_without_scipy(fresh, monkeypatch):
    from flame_tomography.addon.operators import design
    monkeypatch.setattr(design, "have_scipy", lambda: False)
    assert not design.FLAMETOMO_OT_optimize_placement.poll(fresh.context)
    from flame_tomography.backend.scene.scene import SceneError
    with pytest.raises(SceneError, match="needs scipy"):
        design.FLAMETOMO_OT_optimize_placement.make_job(None, fresh.context)


def test_evaluate_and_optimize_jobs_can_be_cancelled(quick):
    """The operators' jobs in a worker thread (as the modal operators run them): Cancel stops
    them at their next step and nothing is brought into Blender."""
    from flame_tomography.addon import checks
    from flame_tomography.addon.operators import design
    if not checks.have_module("openvdb"):
        pytest.skip("this Blender has no openvdb module")
    bpy = __import__("bpy")
    scene = quick(shape=12)
    jobs = [design.EvaluateJob.from_blender(scene)]
    if design.have_scipy():
        jobs.append(design.FLAMETOMO_OT_optimize_placement.make_job(
            type("Op", (), {"move": "right", "on": "ring", "min_separation": 10.0, "budget": 5,
                            "metric": "worst_depth", "confirm": 0})(), bpy.context))
    for job in jobs:
        job.start()
        job.cancel()
        assert job.wait(120)
        reports = job.finish(bpy.context)
        assert job.state == "cancelled", (job.state, job.error)
        assert any("cancelled" in text for _, text in reports)
    assert not design.design_objects(scene)


def test_preview_shows_the_image_beside_the_cameras_cycles_view(quick):
    """With a window (the bpy module has one, never drawn): Preview of a camera makes it the
    scene camera, a 3D view looks through it in rendered shading, and an Image Editor split
    off beside it shows that camera's preview."""
    bpy = __import__("bpy")
    scene = quick()
    win = bpy.context.window_manager.windows[0]
    areas = lambda kind: [a for a in win.screen.areas if a.type == kind]  # noqa: E731
    if not areas("VIEW_3D"):
        pytest.skip("this file's screen has no 3D view")
    n_editors = len(areas("IMAGE_EDITOR"))
    with bpy.context.temp_override(window=win):
        assert bpy.ops.flametomo.preview(camera="left") == {"FINISHED"}
    assert scene.camera.name == "left"
    view = areas("VIEW_3D")[0].spaces.active
    assert view.region_3d.view_perspective == "CAMERA" and view.shading.type == "RENDERED"
    editors = areas("IMAGE_EDITOR")
    assert len(editors) == max(1, n_editors) and editors[0].spaces.active.image.name == "left.preview"
