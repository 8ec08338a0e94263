"""Occluders in Blender: a plane object in front of (or inside) its camera, parented to it or
free in the world naming it; the scene file's [[camera.occluder]] tables become such planes and
come back from them, through save, reopen and a moved project folder; Add Occluder is one undo
step; the simulated image and the preview show the plane's shadow."""
from __future__ import annotations

import math
import shutil

import numpy as np
import pytest

from flame_tomography.backend.scene.scene import Scene

pytestmark = pytest.mark.blender


def _scene_dict() -> dict:
    import scenes
    cam = scenes.single_lens("cam", pixels=32, pitch=0.08, k=2)
    d = scenes.scene(cam, shape=(8, 8, 8), voxel=4.0)
    d["camera"][0]["occluder"] = [
        {"distance": 400.0, "shape": "image", "size": [60.0, 40.0], "file": "masks/port.exr",
         "center": [3.0, -2.0], "rotation": 12.5},
        {"distance": 400.0, "shape": "disc", "radius": 2.5, "center": [-4.0, 1.0], "invert": True},
        {"distance": 400.0, "shape": "holes", "size": [50.0, 50.0], "radius": 0.4, "pitch": 1.5}]
    return d


def _occluders(bpy):
    from flame_tomography.addon import sync
    return sorted(sync.objects_with_role(bpy.context.scene, "OCCLUDER"), key=lambda o: o.name)


def test_occluder_planes_round_trip_save_reopen_and_a_moved_folder(fresh, tmp_path):
    bpy = fresh
    from blender_helpers import write_exr

    from flame_tomography.addon import sync
    project = tmp_path / "project"
    (project / "masks").mkdir(parents=True)
    mask = np.zeros((40, 60), np.float32)
    mask[5:35, 10:50] = 1.0
    write_exr(project / "masks" / "port.exr", mask)
    d = _scene_dict()
    sc = Scene.from_dict(d, base_dir=project)
    scene = bpy.context.scene
    sync.build_scene(scene, sc)
    bpy.context.view_layer.update()
    planes = _occluders(bpy)
    (cam,) = sync.camera_objects(scene)
    assert len(planes) == 3 and all(p.parent == cam for p in planes)
    image_plane = planes[0]
    assert image_plane.data.materials[0].node_tree.nodes.get("Image Texture").image is not None
    assert tuple(round(v * sync.mm_per_unit(scene), 3) for v in image_plane.location) == (3.0, -2.0, -400.0)
    assert sync.scene_dict(scene)["camera"][0]["occluder"] == sc.to_dict()["camera"][0]["occluder"]

    # a free plane naming its camera counts as well; parented or not, it is placed in the world
    free = planes[1]
    world = free.matrix_world.copy()
    free.parent = None
    free.matrix_world = world
    free.flametomo.occluder.camera = cam
    bpy.context.view_layer.update()
    assert sync.scene_dict(scene)["camera"][0]["occluder"] == sc.to_dict()["camera"][0]["occluder"]

    bpy.ops.wm.save_as_mainfile(filepath=str(project / "setup.blend"))
    moved = tmp_path / "moved"
    shutil.move(str(project), str(moved))
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    bpy.ops.wm.open_mainfile(filepath=str(moved / "setup.blend"))
    scene = bpy.context.scene
    again = sync.scene_from_blender(scene)
    assert sync.scene_dict(scene)["camera"][0]["occluder"] == sc.to_dict()["camera"][0]["occluder"]
    # the mask image is found in the moved folder: the model builds with the occluders' transmission
    model = again.system_model("cam", backend="numpy")
    assert len(model.plan.lenslets) > 0
    # a plane made an image occluder shows its image at once (the properties' update)
    disc = _occluders(bpy)[1]
    disc.flametomo.occluder.occluder_file = "masks/port.exr"
    disc.flametomo.occluder.occluder_shape = "image"
    assert disc.data.materials[0].node_tree.nodes.get("Image Texture").image is not None


def test_a_tilted_plane_is_a_one_line_error(fresh, tmp_path):
    bpy = fresh
    from flame_tomography.addon import sync
    from flame_tomography.backend.scene.scene import SceneError
    sync.build_scene(bpy.context.scene, Scene.from_dict(_scene_dict(), base_dir=tmp_path))
    plane = _occluders(bpy)[1]
    plane.rotation_euler = (math.radians(10.0), 0.0, 0.0)
    bpy.context.view_layer.update()
    with pytest.raises(SceneError, match=r"off perpendicular to the camera's optical axis") as e:
        sync.scene_dict(bpy.context.scene)
    assert "\n" not in str(e.value)


def test_add_occluder_is_one_undo_step_and_the_images_show_its_shadow(quick):
    from flame_tomography.addon import results, sync
    bpy = __import__("bpy")
    scene = quick()
    cams = {sync.model_name(ob): ob for ob in sync.camera_objects(scene)}
    left = cams["left"]
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    open_image = results.image_to_array(left.flametomo.camera.image).copy()
    sync.select_only(bpy.context, left)
    # Blender pushes an UNDO operator's step when it finishes in the UI; the bpy module does not,
    # so the test pushes it: one step back, the plane is gone
    bpy.ops.ed.undo_push(message="before")
    assert bpy.ops.flametomo.add_occluder() == {"FINISHED"}
    assert len(_occluders(bpy)) == 1
    bpy.ops.ed.undo_push(message="Add Occluder")
    bpy.ops.ed.undo()
    assert not _occluders(bpy)
    scene = bpy.context.scene
    left = {sync.model_name(ob): ob for ob in sync.camera_objects(scene)}["left"]
    sync.select_only(bpy.context, left)
    assert bpy.ops.flametomo.add_occluder() == {"FINISHED"}
    (plane,) = _occluders(bpy)
    assert plane.parent == left
    # the opening over the whole view blocks nothing; moved by half its width, it hides one side
    table = sync.occluder_dict(plane, left, scene)
    assert "shape" not in table and table["distance"] > 0             # a rectangle: the default shape
    plane.location.x += plane.scale.x / 2
    bpy.context.view_layer.update()
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    shadowed = results.image_to_array(left.flametomo.camera.image)
    cols = open_image.shape[1]
    # the opening moved toward +s (the camera's right): the left of its view is hidden, the
    # left half of the upright image
    hidden, seen = slice(None, cols // 2 - 2), slice(cols // 2 + 2, None)
    assert shadowed[:, hidden].sum() < 0.2 * open_image[:, hidden].sum()
    assert shadowed[:, seen].sum() > 0.8 * open_image[:, seen].sum()
    # the preview (the model cameras' quick images) shows the same shadow, and images the camera
    # anew when only its occluder moves
    from flame_tomography.addon import preview
    preview.clear()
    assert bpy.ops.flametomo.preview() == {"FINISHED"}
    before = results.image_to_array(bpy.data.images["left.preview"]).copy()
    assert before[:, hidden].sum() < 0.2 * before[:, seen].sum() * (open_image[:, hidden].sum()
                                                                     / open_image[:, seen].sum())
    plane.location.x -= plane.scale.x                 # the opening over the other side
    bpy.context.view_layer.update()
    assert bpy.ops.flametomo.preview() == {"FINISHED"}
    after = results.image_to_array(bpy.data.images["left.preview"])
    assert after[:, seen].sum() < 0.2 * before[:, seen].sum()


def test_a_plenoptic_camera_takes_an_occluder_too(quick, tmp_path):
    """Add Occluder with the plenoptic camera selected: its plane goes into the scene file under
    that camera, comes back after save and reopen, and the simulated image loses the light the
    moved opening hides."""
    from flame_tomography.addon import results, sync
    bpy = __import__("bpy")
    scene = quick()
    plen = {sync.model_name(ob): ob for ob in sync.camera_objects(scene)}["plenoptic"]
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    open_sum = float(results.image_to_array(plen.flametomo.camera.image).sum())
    sync.select_only(bpy.context, plen)
    assert bpy.ops.flametomo.add_occluder() == {"FINISHED"}
    (plane,) = _occluders(bpy)
    assert plane.parent == plen
    cam_table = next(c for c in sync.scene_dict(scene)["camera"] if c["name"] == "plenoptic")
    assert cam_table["occluder"] == [sync.occluder_dict(plane, plen, scene)]
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    through = float(results.image_to_array(plen.flametomo.camera.image).sum())
    assert through == pytest.approx(open_sum, rel=0.05)             # the opening covers the whole view
    plane.location.x += plane.scale.x / 2
    bpy.context.view_layer.update()
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    shadowed = float(results.image_to_array(plen.flametomo.camera.image).sum())
    assert 0.2 * open_sum < shadowed < 0.8 * open_sum
    table = sync.occluder_dict(plane, plen, scene)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "plenoptic.blend"))
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "plenoptic.blend"))
    scene = bpy.context.scene
    plen = {sync.model_name(ob): ob for ob in sync.camera_objects(scene)}["plenoptic"]
    (plane,) = _occluders(bpy)
    assert plane.parent == plen and sync.occluder_dict(plane, plen, scene) == table
