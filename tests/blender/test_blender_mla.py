"""A microlens array turned and shifted on the sensor in Blender (issue 15): the drawn lattice
follows ``microlens_array.rotation``/``offset`` and the plenoptic ``detector.offset`` (the
backend's lenslets, in the camera's frame), the keys import, export, and survive saving and
reopening the .blend."""
from __future__ import annotations

import numpy as np
import pytest
from blender_helpers import have_oiio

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

    from flame_tomography.backend.scene.scene import Scene
    cam = scenes.plenoptic(pixels=96, rotation=ROTATION, offset=OFFSET, detector_offset=DETECTOR)
    path = tmp_path / "scene.toml"
    path.write_text(Scene.from_dict(scenes.scene(cam)).to_toml())
    return path


def test_drawn_lattice_follows_rotation_and_offset(fresh, tmp_path):
    from flame_tomography.addon import sync
    from flame_tomography.backend.scene.scene import Scene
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


TRUE = dict(rotation=0.3, offset=(0.004, -0.003), detector_offset=(0.02, -0.01), pitch=0.2002, distance_from_lens=112.3)


def _raw_files(request, folder):
    """The nominal scene (Table VI small plenoptic camera, raw measurement keys) and a white and
    a dark frame of the true array from the synthetic raw camera, in ``folder``."""
    from flame_tomography.backend.scene.scene import Scene
    from flame_tomography.oracles import raw_camera as rc
    cache = request.config.cache.mkdir("flame_tomography_renders") if getattr(request.config, "cache", None) \
        else folder / "renders"
    cam = rc.RawCamera(**TRUE, seed=3, cache_dir=cache)
    cam.white(folder / "white.tif")
    cam.dark(folder / "dark.tif")
    cam.target(folder / "target.tif", 828.0)
    d = cam.nominal_scene
    d["camera"][0]["measurement"] = {"bayer_pattern": "RGGB", "bit_depth": 12}
    (folder / "scene.toml").write_text(Scene.from_dict(d).to_toml())
    return cam


def test_calibrate_from_white_image(fresh, tmp_path, request):
    """The operator on a plenoptic camera with a white image, a dark frame and a target image: the
    array's settings become the fitted ones (near the truth, the main lens-array distance off its
    nominal 112 mm too), one undo restores them all, the weights image is set (relative to the .blend) and
    the white image with the fitted centres is a packed image; all survive saving, moving the
    folder and reopening."""
    pytest.importorskip("scipy")
    if not have_oiio():
        pytest.skip("the raw camera's test images are TIFFs: Blender 4.2/4.3 have no OpenImageIO")
    import shutil

    from flame_tomography.addon import sync
    from flame_tomography.addon.operators import calibrate
    bpy = fresh
    project = tmp_path / "project"
    project.mkdir()
    _raw_files(request, project)
    assert bpy.ops.flametomo.import_scene(filepath=str(project / "scene.toml")) == {"FINISHED"}
    assert bpy.ops.wm.save_as_mainfile(filepath=str(project / "flame.blend")) == {"FINISHED"}
    (ob,) = sync.camera_objects(bpy.context.scene)
    c = ob.flametomo.camera
    before = (c.mla_rotation, tuple(c.mla_offset), c.mla_pitch, tuple(c.detector_offset), c.measurement_weights)
    assert before == (0.0, (0.0, 0.0), 0.0, (0.0, 0.0), "") and c.mla_distance_from_lens == 112.0
    assert bpy.ops.flametomo.calibrate_white(camera=ob.name, filepath=str(project / "white.tif"),
                                             dark=str(project / "dark.tif"), target=str(project / "target.tif"),
                                             target_distance=828.0) == {"FINISHED"}

    def check():
        (ob,) = sync.camera_objects(bpy.context.scene)
        c = ob.flametomo.camera
        assert c.mla_rotation == pytest.approx(TRUE["rotation"], abs=0.01)
        assert c.mla_pitch == pytest.approx(TRUE["pitch"], rel=3e-3)
        assert c.mla_distance_from_lens == pytest.approx(TRUE["distance_from_lens"], rel=2e-3)   # nominal 112
        assert tuple(c.detector_offset) != (0.0, 0.0)
        assert c.measurement_weights.startswith("//") and c.measurement_white.startswith("//")
        assert bpy.path.abspath(c.measurement_weights) and (Path(bpy.path.abspath(c.measurement_weights))).is_file()
        img = bpy.data.images[f"{sync.model_name(ob)}.white"]
        zoom = img.size[0] // c.pixels[0]                                 # the picture is enlarged
        assert img.packed_file is not None and zoom >= 1 and tuple(img.size) == (zoom * c.pixels[0], zoom * c.pixels[1])
        px = np.array(img.pixels[:]).reshape(img.size[1], img.size[0], 4)
        assert (px[:, :, 0] > 0.9).sum() > 1000 and (px[:, :, 1] < 0.2).sum() > 0     # red crosses: the centres
        return c.mla_rotation, tuple(c.mla_offset), c.mla_pitch, tuple(c.detector_offset)

    from pathlib import Path
    after = check()
    # every change is made inside the one operator call, which is one undo step (the bpy module
    # keeps no undo stack, no window: ``ed.undo`` cannot run here; its option is what can be checked)
    assert {"REGISTER", "UNDO"} <= calibrate.FLAMETOMO_OT_calibrate_white.bl_options
    if bpy.ops.ed.undo.poll():                                  # a real Blender with a window
        assert bpy.ops.ed.undo() == {"FINISHED"}
        c = sync.camera_objects(bpy.context.scene)[0].flametomo.camera
        assert (c.mla_rotation, tuple(c.mla_offset), c.mla_pitch, tuple(c.detector_offset),
                c.measurement_weights) == before                      # one step restores them all
        assert bpy.ops.ed.redo() == {"FINISHED"}
        assert check() == after
    assert bpy.ops.wm.save_mainfile() == {"FINISHED"}
    moved = tmp_path / "moved"
    shutil.copytree(project, moved)
    shutil.rmtree(project)
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    bpy.ops.wm.open_mainfile(filepath=str(moved / "flame.blend"))
    assert check() == after
    assert calibrate.white_calibration_missing() is None


@pytest.mark.parametrize("bad", ["wrong size", "no lattice"])
def test_calibrate_from_bad_white_image_is_one_message(fresh, tmp_path, bad):
    pytest.importorskip("scipy")
    if not have_oiio():
        pytest.skip("the raw camera's test images are TIFFs: Blender 4.2/4.3 have no OpenImageIO")
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import scenes

    from flame_tomography.addon import sync
    from flame_tomography.backend.scene.scene import Scene
    from flame_tomography.oracles import raw_camera as rc
    bpy = fresh
    (tmp_path / "scene.toml").write_text(Scene.from_dict(scenes.scene(scenes.plenoptic(pixels=96))).to_toml())
    rng = np.random.default_rng(0)
    shape = (80, 96) if bad == "wrong size" else (96, 96)
    rc.write_tiff16(tmp_path / "white.tif", rng.integers(1000, 1100, shape).astype(np.uint16))
    assert bpy.ops.flametomo.import_scene(filepath=str(tmp_path / "scene.toml")) == {"FINISHED"}
    (ob,) = sync.camera_objects(bpy.context.scene)
    with pytest.raises(RuntimeError) as err:
        bpy.ops.flametomo.calibrate_white(camera=ob.name, filepath=str(tmp_path / "white.tif"))
    text = str(err.value)
    assert "Traceback" not in text and ("96" in text if bad == "wrong size" else "lattice" in text), text
    assert ob.flametomo.camera.mla_rotation == 0.0 and ob.flametomo.camera.measurement_weights == ""


def test_calibrate_from_white_image_without_scipy_says_what_to_do(fresh, tmp_path, monkeypatch):
    """In a Blender whose Python lacks SciPy (the bpy 5.2 extension) the operator refuses with
    the fix in one message, and nothing changes."""
    import importlib.util

    from flame_tomography.addon import sync
    from flame_tomography.addon.operators import calibrate
    bpy = fresh
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "scipy" else real(name, *a))
    assert "pip install scipy" in calibrate.white_calibration_missing()
    assert bpy.ops.flametomo.import_scene(filepath=str(_scene_file(tmp_path))) == {"FINISHED"}
    (ob,) = sync.camera_objects(bpy.context.scene)
    with pytest.raises(RuntimeError, match="needs scipy, which this Blender's Python lacks"):
        bpy.ops.flametomo.calibrate_white(camera=ob.name, filepath=str(tmp_path / "white.tif"))
    assert ob.flametomo.camera.mla_rotation == pytest.approx(ROTATION)


@pytest.mark.parametrize("kind", ["single_lens", "plenoptic"])
def test_blender_view_follows_the_detector_offset(fresh, tmp_path, kind):
    """A point on the optical axis lands at the principal point the README's "Images" puts at
    column (cols - 1)/2 + s0/pitch, row (rows - 1)/2 - t0/pitch: in Blender's view (camera
    shift) as in the model."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import scenes
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    from flame_tomography.addon import sync
    from flame_tomography.addon.units import to_units
    from flame_tomography.backend.scene.scene import Scene
    bpy = fresh
    s0, t0 = 0.31, -0.17
    if kind == "plenoptic":
        cam = scenes.plenoptic(pixels=96, detector_offset=(s0, t0))
    else:
        cam = scenes.single_lens(pixels=96, pitch=0.02)
        cam["detector"]["offset"] = [s0, t0]
    path = tmp_path / "scene.toml"
    path.write_text(Scene.from_dict(scenes.scene(cam)).to_toml())
    assert bpy.ops.flametomo.import_scene(filepath=str(path)) == {"FINISHED"}
    (ob,) = sync.camera_objects(bpy.context.scene)
    c = ob.flametomo.camera
    cols, rows = c.pixels
    width, height = cols * c.pitch, rows * c.pitch
    render = bpy.context.scene.render                 # the frame of the camera's pixels (as Render Through)
    render.resolution_x, render.resolution_y, render.resolution_percentage = cols, rows, 100
    axis = ob.matrix_world @ Vector((0.0, 0.0, -to_units(bpy.context.scene, 800.0)))     # 800 mm ahead
    x, y, _ = world_to_camera_view(bpy.context.scene, ob, axis)
    # Blender's view: x from the left edge, y from the bottom edge, 0..1 over the frame
    assert x == pytest.approx(0.5 + s0 / width, abs=1e-5) and y == pytest.approx(0.5 + t0 / height, abs=1e-5)
