"""The extension in real use (issue 10): a project that is saved, reopened and moved.

Images and results belong to the .blend, file names are kept relative to it, operators
leave nothing half-made, the default render shows the flame.
"""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from blender_helpers import SMALL3, write_exr
from test_blender import _Layout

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
    scene = quick()
    bpy = __import__("bpy")
    project = tmp_path / "project"
    (project / "data").mkdir(parents=True)
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    rng = np.random.default_rng(3)
    measured = (rng.random((128, 128)) * 1e-3).astype(np.float32)       # not a simulation
    write_exr(project / "data" / "left.exr", measured)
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


def _quick_scene_file(folder, measured: dict):
    """The small three-camera sample made quick (as ``quick_setup``), written to
    ``folder/scene.toml`` with measurement images (relative to the scene file)."""
    from flame_tomography.backend.scene.scene import Scene
    d = Scene.load(SMALL3).to_dict()
    d["volume"].update(shape=[16, 16, 16], voxel_size=[6.25] * 3)
    d["phantom"]["supersample"] = 1
    d["reconstruction"]["iterations"] = 2
    for cam in d["camera"]:
        cam["model"]["angular_samples"] = [2, 2]
        if cam["name"] in measured:
            cam["measurement"] = {"image": measured[cam["name"]]}
    Scene.from_dict(d, base_dir=folder).save(folder / "scene.toml")
    return folder / "scene.toml"


def _result(bpy):
    (ob,) = [ob for ob in bpy.context.scene.objects if ob.flametomo.role == "RESULT"]
    return ob


def _isosurface_vertices(bpy):
    dg = bpy.context.evaluated_depsgraph_get()
    return [len(ob.evaluated_get(dg).data.vertices) for ob in bpy.context.scene.objects
            if ob.flametomo.role == "ISOSURFACE"]


def test_project_folder_can_be_moved(fresh, backend, tmp_path):
    """Scene file, measurement, .blend and results in one folder: saved, the folder copied
    elsewhere and the original deleted, the reopened file finds everything: the Volume's
    grid and its isosurfaces load, the measurement is imported again from the new place,
    and Reconstruct runs and writes beside the moved .blend."""
    import shutil

    from flame_tomography.addon import sync
    bpy = fresh
    project = tmp_path / "project"
    (project / "data").mkdir(parents=True)
    write_exr(project / "data" / "left.exr", (np.random.default_rng(1).random((128, 128)) * 1e-3)
                .astype(np.float32))
    scene_file = _quick_scene_file(project, {"left": "data/left.exr"})
    assert bpy.ops.flametomo.import_scene(filepath=str(scene_file)) == {"FINISHED"}
    scene = bpy.context.scene
    scene.flametomo.backend = backend
    assert scene.flametomo.base_dir == str(project)                 # unsaved: absolute
    assert bpy.ops.wm.save_as_mainfile(filepath=str(project / "flame.blend")) == {"FINISHED"}
    assert scene.flametomo.base_dir == "//" and scene.flametomo.scene_file == "//scene.toml"
    assert bpy.ops.flametomo.import_images() == {"FINISHED"}       # the scene's measurement
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    assert bpy.ops.flametomo.reconstruct() == {"FINISHED"}
    assert _result(bpy).data.filepath == "//flame_tomography_out/flame/reconstruction/recon.vdb"
    assert all(n > 0 for n in _isosurface_vertices(bpy))
    bpy.ops.wm.save_mainfile()

    moved = tmp_path / "elsewhere" / "moved"
    shutil.copytree(project, moved)
    shutil.rmtree(project)
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    bpy.ops.wm.open_mainfile(filepath=str(moved / "flame.blend"))
    scene = bpy.context.scene
    vol = _result(bpy).data
    assert vol.grids.load() and "emission" in [g.name for g in vol.grids], vol.grids.error_message
    counts = _isosurface_vertices(bpy)
    assert len(counts) == 3 and all(n > 0 for n in counts)
    assert sync.base_dir(scene) == str(moved)
    cams = {sync.model_name(ob): ob for ob in sync.camera_objects(scene)}
    bpy.data.images.remove(bpy.data.images["left.measured"])
    assert bpy.ops.flametomo.import_images() == {"FINISHED"}       # found in the moved folder
    assert cams["left"].flametomo.camera.image.name == "left.measured"
    assert bpy.ops.flametomo.reconstruct() == {"FINISHED"}
    assert (moved / "flame_tomography_out" / "flame" / "reconstruction" / "recon.vdb").is_file()
    assert not project.exists()
    from flame_tomography.addon import results
    assert results.result_notes(scene) == []


def test_unsaved_file_writes_into_its_session_folder(quick, tmp_path):
    """An unsaved file's outputs go to a folder of this Blender session (made by mkdtemp
    under the temporary folder, named with the process id: never one shared folder), and
    the panel and the reports say so.  Save As moves nothing: the result still reads its
    files from the session folder, the panel says so, and Keep Results copies them beside
    the .blend (the originals stay)."""
    import os
    import tempfile

    from flame_tomography.addon import jobs, panels, paths, results
    from flame_tomography.addon.operators import reconstruct
    scene = quick()
    bpy = __import__("bpy")
    out = jobs.output_dir(scene)
    assert out == paths.session_dir() and out.parent == Path(tempfile.gettempdir())
    assert str(os.getpid()) in out.name and out != Path(tempfile.gettempdir()) / "flame_tomography_out"
    log = []
    panels.FLAMETOMO_PT_simulate.draw(SimpleNamespace(layout=_Layout(log)), bpy.context)
    assert "session's folder" in " ".join(text for kind, text in log if kind == "label")     # wrapped lines

    reports = []
    job = reconstruct.SimulateJob.from_blender(scene).run()
    reports += job.finish(bpy.context)
    job = reconstruct.ReconstructJob.from_blender(scene).run()
    reports += job.finish(bpy.context)
    assert any("session's folder" in text for _, text in reports), reports
    session_vdb = out / "reconstruction" / "recon.vdb"
    assert results.result_file(_result(bpy)) == session_vdb

    project = tmp_path / "project"
    project.mkdir()
    before = sorted(p.name for p in (out / "reconstruction").iterdir())
    assert bpy.ops.wm.save_as_mainfile(filepath=str(project / "flame.blend")) == {"FINISHED"}
    assert sorted(p.name for p in project.iterdir()) == ["flame.blend"]          # nothing moved
    assert sorted(p.name for p in (out / "reconstruction").iterdir()) == before
    assert results.result_file(_result(bpy)) == session_vdb
    (note,) = results.result_notes(scene)
    assert "temporary folder" in note and "Keep Results" in note
    assert paths.output_note(scene) is None

    assert bpy.ops.flametomo.keep_results() == {"FINISHED"}
    kept = project / "flame_tomography_out" / "flame" / "reconstruction"
    assert (kept / "recon.vdb").is_file() and (kept / "report.json").is_file() and session_vdb.is_file()
    assert _result(bpy).data.filepath == "//flame_tomography_out/flame/reconstruction/recon.vdb"
    assert _result(bpy).data.grids.load() and results.result_notes(scene) == []
    assert not bpy.ops.flametomo.keep_results.poll()


def test_save_a_copy_keeps_the_open_files_names(quick, tmp_path):
    """Save As with copy=True writes names relative to the copy into the copy, while the
    open file keeps its own."""
    from flame_tomography.addon import sync
    scene = quick()
    bpy = __import__("bpy")
    a, b = tmp_path / "a", tmp_path / "b" / "deeper"
    a.mkdir()
    b.mkdir(parents=True)
    (a / "scene.toml").write_text("")
    scene.flametomo.scene_file = str(a / "scene.toml")
    bpy.ops.wm.save_as_mainfile(filepath=str(a / "flame.blend"))
    assert scene.flametomo.scene_file == "//scene.toml"
    bpy.ops.wm.save_as_mainfile(filepath=str(b / "copy.blend"), copy=True)
    assert scene.flametomo.scene_file == "//scene.toml" and bpy.data.filepath == str(a / "flame.blend")
    bpy.ops.wm.open_mainfile(filepath=str(b / "copy.blend"))
    assert bpy.context.scene.flametomo.scene_file == "//../../a/scene.toml"
    assert sync.base_dir(bpy.context.scene) == str(b)


# -- operators that cannot leave a mess ----------------------------------------------------------

def _data_counts(bpy):
    return {name: len(getattr(bpy.data, name)) for name in ("objects", "meshes", "cameras", "volumes",
                                                             "materials", "images")}


def test_add_with_the_collection_excluded_or_hidden(fresh):
    """Add Camera / Add Volume while the set-up's collection is excluded from the view layer
    (or hidden): refused by poll with the fix, nothing made (no stray camera, no error at
    select_set); included again, they work."""
    bpy = fresh
    from flame_tomography.addon import sync
    assert bpy.ops.flametomo.add_volume() == {"FINISHED"}
    layer = bpy.context.view_layer.layer_collection.children[sync.COLLECTION]
    for attr in ("exclude", "hide_viewport"):
        setattr(layer, attr, True)
        before = _data_counts(bpy)
        for op in (bpy.ops.flametomo.add_camera, bpy.ops.flametomo.add_volume):
            assert not op.poll()
            with pytest.raises(RuntimeError, match="poll"):
                op()
        assert _data_counts(bpy) == before
        why = sync.collection_unusable(bpy.context.view_layer, sync.COLLECTION)
        assert ("tick its checkbox" if attr == "exclude" else "show it") in why
        setattr(layer, attr, False)
    assert bpy.ops.flametomo.add_camera(kind="PLENOPTIC") == {"FINISHED"}
    assert bpy.context.active_object.flametomo.role == "CAMERA" and bpy.context.active_object.select_get()


def test_add_camera_with_the_box_in_edit_mode(fresh):
    """Add Camera with the volume box in Edit Mode: the box leaves Edit Mode (as with
    Blender's own Add menu), the new camera is the active, selected object."""
    bpy = fresh
    from flame_tomography.addon import sync
    bpy.ops.flametomo.add_volume()
    box = sync.volume_object(bpy.context.scene)
    bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.context.mode == "EDIT_MESH" and box.mode == "EDIT"
    assert bpy.ops.flametomo.add_camera(kind="SINGLE_LENS") == {"FINISHED"}
    assert bpy.context.mode == "OBJECT" and box.mode == "OBJECT"
    cam = bpy.context.active_object
    assert cam.flametomo.role == "CAMERA" and cam.select_get() and not box.select_get()
    # sculpting (no Edit Mode to leave): refused, with the fix
    bpy.context.view_layer.objects.active = box
    bpy.ops.object.mode_set(mode="SCULPT")
    assert not bpy.ops.flametomo.add_camera.poll()
    bpy.ops.object.mode_set(mode="OBJECT")


def test_failures_leave_nothing_half_made(fresh, monkeypatch, tmp_path):
    """An error while adding a camera, importing a scene or bringing in a result removes what
    was made, and what was there before stays as it was."""
    bpy = fresh
    from flame_tomography.addon import results, sync
    scene = bpy.context.scene
    assert bpy.ops.flametomo.load_sample_scene(name="paper_plenoptic_small") == {"FINISHED"}
    setup = sorted(ob.name for ob in scene.objects)
    before = _data_counts(bpy)

    def broken(*a, **k):
        raise RuntimeError("broken on purpose")

    monkeypatch.setattr(sync, "set_pose", broken)
    with pytest.raises(RuntimeError, match="broken on purpose.*nothing was added"):
        bpy.ops.flametomo.add_camera(kind="PLENOPTIC")
    assert _data_counts(bpy) == before and sorted(ob.name for ob in scene.objects) == setup
    # importing a file fails at its first camera: the volume made before goes again, the old set-up stays
    with pytest.raises(RuntimeError, match="could not be built.*nothing was changed"):
        bpy.ops.flametomo.import_scene(filepath=str(SMALL3))
    monkeypatch.undo()
    assert _data_counts(bpy) == before and sorted(ob.name for ob in scene.objects) == setup
    assert [sync.model_name(ob) for ob in sync.camera_objects(scene)] == ["plenoptic"]

    # a result that cannot be read: the earlier result stays
    bad = tmp_path / "bad.vdb"
    bad.write_bytes(b"not a vdb")
    from flame_tomography.backend.files.io import write_vdb
    good = tmp_path / "good" / "recon.vdb"
    vol = np.zeros((8, 8, 8), np.float32)
    vol[2:6, 2:6, 2:6] = 1.0
    assert write_vdb(good, vol, (12.5,) * 3, (0.0, 0.0, 0.0))
    first = results.load_volume(scene, good, 1.0, (100.0,) * 3)
    before = _data_counts(bpy)
    with pytest.raises(RuntimeError, match="cannot read"):
        results.load_volume(scene, bad, 1.0, (100.0,) * 3)
    assert _data_counts(bpy) == before
    assert [ob.name for ob in scene.objects if ob.flametomo.role == "RESULT"] == [first.name] == ["Flame"]
    assert len([ob for ob in scene.objects if ob.flametomo.role == "ISOSURFACE"]) == 3


def test_operators_make_one_undo_step_each(bpy):
    """The bpy module keeps no undo stack (no window), so the operators' options are what can
    be checked: every operator that changes the file is one undo step (Simulate and
    Reconstruct: their images, objects and materials with it; Export: the Scene file setting);
    the others change nothing."""
    from flame_tomography.addon import CLASSES
    from flame_tomography.addon.operators import reconstruct, scene
    operators = [cls for cls in CLASSES if cls.__module__ in (scene.__name__, reconstruct.__name__)]
    changes = {"add_camera", "add_volume", "add_occluder", "load_sample_scene", "import_scene", "export_scene",
               "simulate", "reconstruct", "import_images", "keep_results", "sync", "render_through"}
    for cls in operators:
        name = cls.bl_idname.split(".")[1]
        if name in changes:
            assert {"REGISTER", "UNDO"} <= set(getattr(cls, "bl_options", ())), name
        else:
            assert "UNDO" not in getattr(cls, "bl_options", set()), name
    assert changes <= {cls.bl_idname.split(".")[1] for cls in operators}


def test_unregister_does_not_wait_for_a_running_job(bpy):
    """Disabling the extension while a job runs cancels it and returns at once: the worker
    (blocked inside a step here, as in a long model build) is not waited for; it stops
    later by itself."""
    import threading

    import flame_tomography
    from flame_tomography.addon import jobs
    release = threading.Event()

    class Stuck(jobs.Job):
        label = "reconstruct"

        def work(self):
            release.wait(60)                  # one step that ignores cancel
            self.progress.step("done")
            return SimpleNamespace(cancelled=False)

    job = Stuck(3).start()
    # the step ends by itself after 5 s: an unregister that waited for the worker (it used to,
    # for up to 10 s) would find it finished
    watchdog = threading.Timer(5.0, release.set)
    watchdog.start()
    try:
        flame_tomography.unregister()
        assert job._thread.is_alive() and job.progress.cancelled       # asked to stop, not waited for
        assert jobs.active() is None and not hasattr(bpy.types.Scene, "flametomo")
    finally:
        release.set()
        watchdog.cancel()
        flame_tomography.register()
    assert job.wait(30)


# -- property callbacks rebuild only what changed -----------------------------------------------------

def _mesh_state(me):
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    idx = np.empty(len(me.polygons), np.int32)
    me.polygons.foreach_get("material_index", idx)
    return co.reshape(-1, 3), idx, [m.name for m in me.materials]


def test_lenslet_mesh_is_rebuilt_only_when_it_changes(fresh):
    """A setting that does not change the array's drawing (the main lens, the model, the
    array's distance from the lens) leaves the lenslet mesh alone (only the array object
    moves); one that changes only its shape (disk radius at a set pitch, sensor distance,
    focal lengths) changes the mesh in place, giving what a rebuild gives; one that changes
    the lattice or the sensor rebuilds it.  The mesh is valid without me.validate()."""
    bpy = fresh
    from flame_tomography.addon import sync
    bpy.ops.flametomo.add_volume()
    bpy.ops.flametomo.add_camera(kind="PLENOPTIC")
    (cam,) = sync.camera_objects(bpy.context.scene)
    c = cam.flametomo.camera
    c.mla_pitch = 0.25
    mla = sync.mla_object(cam)
    assert mla.data.validate(verbose=False) is False            # nothing to fix
    mla.data["marker"] = 1
    for prop, value in (("focal_length", 100.0), ("lens_radius", 4.0), ("angular_samples", (6, 6)),
                        ("rotation_oversample", 1), ("mla_distance_from_lens", 115.0)):
        setattr(c, prop, value)
        assert "marker" in sync.mla_object(cam).data, prop
    assert sync.mla_object(cam).location.z == pytest.approx(0.115)

    for prop, value in (("mla_radius", 0.09), ("mla_distance_to_detector", 2.5),
                        ("mla_focal_lengths", "2.9, 3.0, 3.3")):
        setattr(c, prop, value)
        assert "marker" in sync.mla_object(cam).data, prop               # changed in place
    in_place = _mesh_state(sync.mla_object(cam).data)
    sync.mla_object(cam).data["flametomo_topology"] = ""                 # force a rebuild
    sync.sync_camera(cam, bpy.context.scene)
    rebuilt = _mesh_state(sync.mla_object(cam).data)
    assert "marker" not in sync.mla_object(cam).data
    np.testing.assert_allclose(in_place[0], rebuilt[0], atol=1e-7)
    assert np.array_equal(in_place[1], rebuilt[1]) and in_place[2] == rebuilt[2]
    assert "FlameTomo lenslet f=3.3" in rebuilt[2]

    for prop, value in (("mla_pattern", "rect"), ("pixels", (300, 256)), ("mla_pitch", 0.3)):
        sync.mla_object(cam).data["marker"] = 1
        setattr(c, prop, value)
        assert "marker" not in sync.mla_object(cam).data, prop


# -- Blender 4.2/4.3: no openvdb, no OpenImageIO; no matplotlib in any Blender ----------------------

def test_vdb_writer_without_openvdb(bpy, tmp_path, monkeypatch):
    """The add-on's own VDB writer (no openvdb module) makes a file that the openvdb module and
    Blender read as the same grid: values, active voxels, mm transform, name and class."""
    import sys

    from flame_tomography.backend.files import io
    vdb = io.openvdb_module()
    if vdb is None:
        pytest.skip("no openvdb module to check the file against")
    rng = np.random.default_rng(5)
    vol = rng.random((20, 9, 130)).astype(np.float32)
    vol[vol < 0.7] = 0.0
    monkeypatch.setitem(sys.modules, "openvdb", None)
    monkeypatch.setitem(sys.modules, "pyopenvdb", None)
    assert io.openvdb_module() is None
    path = tmp_path / "own.vdb"
    assert io.write_vdb(path, vol, (1.5, 2.0, 3.0), (4.0, -5.0, 6.0))
    monkeypatch.undo()
    grid = vdb.read(str(path), "emission")
    back = np.zeros(vol.shape, np.float32)
    grid.copyToArray(back, ijk=(0, 0, 0))
    assert np.array_equal(back, vol) and grid.activeVoxelCount() == int((vol != 0).sum())
    assert grid.gridClass == vdb.GridClass.FOG_VOLUME and grid.background == 0.0
    first = np.array([4.0, -5.0, 6.0]) - (np.array(vol.shape) - 1) / 2 * np.array([1.5, 2.0, 3.0])
    assert np.allclose(grid.transform.indexToWorld((0, 0, 0)), first)
    assert np.allclose(grid.transform.indexToWorld((1, 1, 1)), first + [1.5, 2.0, 3.0])
    arr, voxel, center = io.read_vdb(path)                    # the backend's reader: the active block
    (i0, j0, k0), (i1, j1, k1) = grid.evalActiveVoxelBoundingBox()
    assert np.array_equal(arr, vol[i0:i1 + 1, j0:j1 + 1, k0:k1 + 1]) and np.allclose(voxel, (1.5, 2.0, 3.0))
    blender_vol = bpy.data.volumes.new("probe")
    try:
        blender_vol.filepath = str(path)
        assert blender_vol.grids.load(), blender_vol.grids.error_message
        assert [g.name for g in blender_vol.grids] == ["emission"]
        assert np.allclose(np.diag(np.array(blender_vol.grids["emission"].matrix_object))[:3], (1.5, 2.0, 3.0))
    finally:
        bpy.data.volumes.remove(blender_vol)


def _hide_modules(monkeypatch, request, *names):
    import sys

    from flame_tomography.addon import checks
    for name in names:
        monkeypatch.setitem(sys.modules, name, None)
    checks._module_cache.clear()                         # looked for again, now missing
    request.addfinalizer(checks._module_cache.clear)     # and again once they are back


def test_blender_42_without_openvdb_openimageio_matplotlib(quick, tmp_path, monkeypatch, request):
    """As in Blender 4.2/4.3 (no openvdb, no OpenImageIO) and without matplotlib (no
    Blender has it): the panel says what works differently and names the fix for this
    Blender; Simulate keeps its images in the .blend and says why no EXR files; a measured
    EXR is imported with Blender's reader; Reconstruct still gives a Volume with
    isosurfaces and writes report.json (no plots, with a note); a .vdb phantom is refused
    before anything is computed, naming the fix; no message claims Blender bundles a
    module it does not have."""
    import json

    from flame_tomography.addon import checks
    from flame_tomography.addon.operators import reconstruct
    scene = quick()
    bpy = __import__("bpy")
    scene.flametomo.output_dir = str(tmp_path / "out")
    write_exr(tmp_path / "left.exr", np.full((128, 128), 1e-4, np.float32))       # before hiding the modules
    _hide_modules(monkeypatch, request, "openvdb", "pyopenvdb", "OpenImageIO", "matplotlib")
    notes = checks.module_notes()
    assert any("no OpenImageIO module" in n for n in notes) and any("no openvdb module" in n for n in notes)

    reports = []
    job = reconstruct.SimulateJob.from_blender(scene).run()
    reports += job.finish(bpy.context)
    assert job.state == "done" and all(f"{n}.sim" in bpy.data.images for n in ("left", "right", "plenoptic"))
    assert any("no EXR/PNG files written" in text and "kept in the .blend" in text for _, text in reports)
    assert not (tmp_path / "out" / "simulate").exists()

    assert bpy.ops.flametomo.import_images(filepath=str(tmp_path / "left.exr"), camera="left") == {"FINISHED"}
    from flame_tomography.addon import results
    assert np.array_equal(results.image_to_array(bpy.data.images["left.measured"]), np.full((128, 128), 1e-4,
                                                                                             np.float32))

    job = reconstruct.ReconstructJob.from_blender(scene).run()
    reports += job.finish(bpy.context)
    assert job.state == "done", job.error or reports
    vol = _result(bpy).data
    assert vol.grids.load() and "emission" in [g.name for g in vol.grids]
    assert all(n > 0 for n in _isosurface_vertices(bpy))
    out = tmp_path / "out" / "reconstruction"
    report = json.loads((out / "report.json").read_text())
    assert "recon.vdb" in report["files"] and not (out / "cost.png").exists() and not (out / "mip.png").exists()
    assert "plots_note" in report
    assert any("cost.png and mip.png skipped" in text and "matplotlib" in text for _, text in reports)

    from flame_tomography.addon import schema_values, sync
    from flame_tomography.backend.scene import schema
    v = sync.volume_object(scene).flametomo.volume
    (tmp_path / "phantom.vdb").write_bytes(b"")
    v.phantom = schema_values.excluded_item(schema.field_at("phantom", None, "kind"))
    v.phantom_file = str(tmp_path / "phantom.vdb")
    from flame_tomography.backend.scene.scene import SceneError
    with pytest.raises(SceneError, match="no openvdb module to read .vdb files: save the phantom as .npy"):
        reconstruct.SimulateJob.from_blender(scene)
    texts = [text for _, text in reports] + notes
    assert not any("Blender bundles it" in t for t in texts)


# -- render-ready results ------------------------------------------------------------------------------

def test_f12_after_reconstruct_shows_the_flame(quick, tmp_path):
    """After Reconstruct the scene camera is the "Flame View" camera framing the flame, and a
    small headless Cycles render through it shows the flame over a sensible part of the
    frame, not saturated (the emission scale comes from the data's brightest ray), no haze
    towards the edges (emission below the lowest isosurface is cut in the material, the
    data keep it), the isosurfaces visible (bluish pixels of the 2 % surface).  Render
    Through makes a model camera the scene camera with its sensor's aspect."""
    from blender_helpers import render

    from flame_tomography.addon import results, sync
    scene = quick(iterations=8)
    bpy = __import__("bpy")
    scene.flametomo.output_dir = str(tmp_path / "out")
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    assert bpy.ops.flametomo.reconstruct() == {"FINISHED"}
    assert scene.camera is not None and scene.camera.flametomo.role == "VIEW"
    vol_ob = _result(bpy)
    assert vol_ob.data.render.space == "WORLD"
    nodes = vol_ob.data.materials[0].node_tree.nodes
    assert nodes["flametomo_cut"].inputs["From Min"].default_value == pytest.approx(0.02 * vol_ob["flametomo_max"])
    data = np.load(tmp_path / "out" / "reconstruction" / "recon.npy")
    assert (0 < data).mean() > (data > 0.02 * data.max()).mean()            # the haze is in the data

    px = render(bpy, scene, tmp_path / "f12.png")
    lum = px.mean(axis=2)
    assert px.max() < 0.99 and (px >= 0.99).sum() == 0, px.max()              # not blown out
    covered = (lum > 0.05).mean()
    assert 0.05 < covered < 0.6, covered                                       # the flame fills a part
    rows, cols = lum.shape
    edge = np.concatenate([lum[: rows // 10].ravel(), lum[-rows // 10:].ravel(),
                           lum[:, : cols // 10].ravel(), lum[:, -cols // 10:].ravel()])
    assert edge.max() < 0.05, edge.max()                                       # no haze round it
    centre = lum[rows // 4: 3 * rows // 4, cols // 4: 3 * cols // 4]
    assert centre.max() > 0.3                                                  # the core is bright
    bluish = (px[..., 2] > px[..., 0] + 0.05).mean()
    assert bluish > 0.01, bluish                                               # the 2 % isosurface shows

    plen = sync.camera_objects(scene)[0]
    assert bpy.ops.flametomo.render_through(camera=plen.name) == {"FINISHED"}
    assert scene.camera == plen and scene.flametomo.render_camera == "KEEP"
    scene.flametomo.iterations = 1
    assert bpy.ops.flametomo.reconstruct() == {"FINISHED"}
    assert scene.camera == plen and results.result_objects(scene, "VIEW")       # the user's choice kept
    plen.flametomo.camera.pixels = (320, 240)
    assert bpy.ops.flametomo.render_through(camera=plen.name) == {"FINISHED"}
    r = scene.render
    assert r.resolution_y / r.resolution_x == pytest.approx(240 / 320, abs=0.01)
