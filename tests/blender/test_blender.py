"""The Blender extension, headless with the ``bpy`` wheel (issue 4).

Every test starts from an empty file with the add-on registered (``fresh``).
Timers and modal operators never run in the ``bpy`` module, so the threaded
path is tested by driving the job objects directly (``start``/``wait``/
``finish``), and the operators by their synchronous ``execute``.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from blender_helpers import have_oiio, write_exr

from flame_tomography.backend.model.cameras import CAMERA_KINDS, ModelSettings
from flame_tomography.backend.scene.scene import Scene

pytestmark = pytest.mark.blender

REPO = Path(__file__).resolve().parents[2]
SAMPLES = sorted((REPO / "sample_scenes").glob("*.toml"))
SMALL3 = REPO / "sample_scenes" / "paper_three_cameras_small.toml"


def _addon():
    from flame_tomography import addon
    return addon


def _objects(bpy, role):
    return [ob for ob in bpy.context.scene.objects if ob.flametomo.role == role]


def _close(a, b, path="", rel=1e-6, abs_=1e-9):
    """Recursive comparison of scene dicts with a float tolerance; returns mismatches."""
    out = []
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{path}.{k}: only in {'first' if k in a else 'second'}")
            else:
                out += _close(a[k], b[k], f"{path}.{k}", rel, abs_)
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            out.append(f"{path}: lengths {len(a)} != {len(b)}")
        else:
            for i, (x, y) in enumerate(zip(a, b)):
                out += _close(x, y, f"{path}[{i}]", rel, abs_)
    elif isinstance(a, float) or isinstance(b, float):
        if not (isinstance(a, (int, float)) and isinstance(b, (int, float))
                and math.isclose(a, b, rel_tol=rel, abs_tol=abs_)):
            out.append(f"{path}: {a!r} != {b!r}")
    elif a != b:
        out.append(f"{path}: {a!r} != {b!r}")
    return out


# -----------------------------------------------------------------------------

def test_register_unregister_twice(bpy):
    import flame_tomography
    addon = _addon()
    for _ in range(2):
        flame_tomography.unregister()
        flame_tomography.unregister()                 # a no-op
        assert not hasattr(bpy.types.Scene, "flametomo") and not hasattr(bpy.types.Object, "flametomo")
        assert not any(cls.is_registered for cls in addon.CLASSES)
        assert not hasattr(bpy.types, "FLAMETOMO_OT_add_camera")
        flame_tomography.register()
        flame_tomography.register()                   # a no-op
        assert all(cls.is_registered for cls in addon.CLASSES)
        assert hasattr(bpy.ops.flametomo, "reconstruct")
        # one menu entry each, however often registered
        from flame_tomography.addon import panels
        for menu, fn in panels.MENUS:
            draws = menu()._dyn_ui_initialize()
            assert draws.count(fn) == 1
    assert len({cls.__name__ for cls in addon.CLASSES}) == len(addon.CLASSES)


@pytest.mark.parametrize("scale", [1.0, 0.001])
def test_add_cameras_and_volume(fresh, scale):
    bpy = fresh
    from flame_tomography.addon import sync
    from flame_tomography.backend.model.cameras import MicrolensArray
    scene = bpy.context.scene
    scene.unit_settings.scale_length = scale
    mm = 1000.0 * scale                                   # mm per Blender unit
    assert bpy.ops.flametomo.add_volume() == {"FINISHED"}
    assert bpy.ops.flametomo.add_camera(kind="SINGLE_LENS") == {"FINISHED"}
    assert bpy.ops.flametomo.add_camera(kind="PLENOPTIC") == {"FINISHED"}

    (vol,) = _objects(bpy, "VOLUME")
    # 32 x 3.125 mm = 100 mm: a 0.1 unit box in a default scene, 100 units in a mm scene
    assert np.allclose(vol.dimensions, [100.0 / mm] * 3, rtol=1e-6)
    vol.flametomo.volume.shape = (40, 32, 16)
    vol.flametomo.volume.voxel_size = (1.0, 2.0, 4.0)
    bpy.context.view_layer.update()
    assert np.allclose(vol.dimensions, np.array([40.0, 64.0, 64.0]) / mm, rtol=1e-6)

    single, plen = sync.camera_objects(scene)
    for ob in (single, plen):
        c, cam = ob.flametomo.camera, ob.data
        assert ob.type == "CAMERA"
        # Blender's view is the model's: its lens is the lens-detector distance D, the view
        # angle the sensor over D, and Cycles' aperture radius lens·1e-3/(2 f-stop) scene
        # units (whatever the unit scale) is the lens radius
        D = c.detector_distance if c.kind == "SINGLE_LENS" else c.mla_distance_from_lens + c.mla_distance_to_detector
        assert cam.lens / cam.sensor_width == pytest.approx(D / (c.pixels[0] * c.pitch), rel=1e-6)
        assert cam.lens == pytest.approx(D * max(1.0, 1.0 / (min(c.pixels) * c.pitch)), rel=1e-6)
        assert cam.dof.use_dof
        assert cam.lens * 1e-3 / (2 * cam.dof.aperture_fstop) == pytest.approx(c.lens_radius / mm, rel=1e-6)
        v = c.detector_distance if c.kind == "SINGLE_LENS" else c.mla_distance_from_lens
        f = c.focal_length
        assert cam.dof.focus_distance == pytest.approx(f * v / (v - f) / mm, rel=1e-5)
        # aimed at the volume centre, in focus: the distance to it is the focus distance
        d = (ob.matrix_world.translation - vol.matrix_world.translation).length
        assert d == pytest.approx(f * v / (v - f) / mm, rel=1e-5)
        forward = -np.array(ob.matrix_world.to_3x3().col[2])
        to_vol = np.array(vol.matrix_world.translation - ob.matrix_world.translation)
        assert np.allclose(forward, to_vol / np.linalg.norm(to_vol), atol=1e-6)

    # the synced Blender camera follows edits
    single.flametomo.camera.pitch = 0.05
    assert single.data.sensor_width == pytest.approx(128 * 0.05, rel=1e-6)
    single.flametomo.camera.detector_distance = 33.0
    assert single.data.lens == pytest.approx(33.0)
    single.flametomo.camera.focal_length = 31.0
    assert single.data.lens == pytest.approx(33.0)
    assert single.data.dof.focus_distance == pytest.approx(31.0 * 33.0 / 2.0 / mm, rel=1e-5)
    assert sync.mla_object(single) is None

    # plenoptic: the microlens array behind the lens, one disk per lenslet over the sensor
    c = plen.flametomo.camera
    mla = sync.mla_object(plen)
    assert mla is not None and mla.parent == plen and mla.flametomo.role == "MLA"
    local = plen.matrix_world.inverted() @ mla.matrix_world.translation
    assert np.allclose(local, [0.0, 0.0, c.mla_distance_from_lens / mm], atol=1e-6 * 1000 / mm)

    def expected(pattern, pitch=None):
        m = MicrolensArray(c.mla_distance_from_lens, c.mla_distance_to_detector, c.mla_radius,
                           (2.8, 3.0, 3.2), pattern, pitch)
        return len(m.lenslets(c.pixels[0] * c.pitch / 2, c.pixels[1] * c.pitch / 2))

    assert mla.data["lenslets"] == expected("hex") > 100
    assert len(mla.data.polygons) == expected("hex") + 1        # + the sensor
    assert len(mla.data.materials) == 4                         # three focal lengths + the sensor
    radius_units = c.mla_radius / mm
    first = np.array([v.co for v in mla.data.vertices[:16]])
    assert np.allclose(np.linalg.norm(first[:, :2] - first[:, :2].mean(axis=0), axis=1), radius_units,
                       rtol=1e-4)
    c.mla_pattern = "rect"
    mla = sync.mla_object(plen)
    assert mla.data["lenslets"] == expected("rect")
    c.mla_pitch = 0.25
    assert sync.mla_object(plen).data["lenslets"] == expected("rect", 0.25)
    c.kind = "SINGLE_LENS"                                       # the array goes with the kind
    assert sync.mla_object(plen) is None
    c.kind = "PLENOPTIC"
    assert sync.mla_object(plen) is not None


RICH = {
    "volume": {"shape": [24, 20, 16], "voxel_size": [2.5, 3.0, 3.5], "center": [1.5, -2.0, 12.25]},
    "phantom": {"kind": "ellipsoids", "supersample": 3},
    "camera": [
        {"name": "plen_a", "kind": "plenoptic", "position": [40.0, 25.0, -820.0], "look_at": [1.5, -2.0, 12.25],
         "up": [0.1, 2.0, 0.0], "lens": {"focal_length": 105.0, "radius": 4.5},
         "detector": {"pixels": [200, 160], "pitch": 0.025},
         "microlens_array": {"distance_from_lens": 112.0, "distance_to_detector": 2.2, "radius": 0.1,
                             "focal_lengths": [2.8, 3.2], "pattern": "rect", "pitch": 0.22},
         "model": {"angular_basis": "dirac", "angular_samples": [6, 4], "array_pitch": 0.01},
         "measurement": {"image": "images/plen_a.exr", "weights": "images/plen_a_w.png", "bayer": "green"}},
        {"name": "side-1", "kind": "single_lens", "position": [-700.0, 100.0, 150.0], "look_at": [0.0, 0.0, 0.0],
         "up": [0.0, 0.0, 1.0], "lens": {"focal_length": 30.0, "radius": 5.0},
         "detector": {"pixels": [96, 64], "pitch": 0.03, "distance": 31.3},
         "model": {"angular_basis": "pillbox", "angular_samples": [8, 8]}},
        {"name": "top", "kind": "single_lens", "position": [0.0, 722.3, 0.0], "look_at": [0.0, 0.0, 0.0],
         "up": [0.0, 0.0, -1.0], "lens": {"focal_length": 30.0, "radius": 2.5},
         "detector": {"pixels": [64, 64], "pitch": 0.04, "distance": 31.3}},
    ],
    "reconstruction": {"iterations": 17, "beta": 0.002, "l1": 0.5, "potential": "huber", "delta": 0.03,
                       "subsets": 2, "estimate_gains": False},
}


@pytest.mark.parametrize("scale", [1.0, 0.001])
def test_export_import_round_trip(fresh, tmp_path, scale):
    """A scene file with every optional setting goes in and comes out the same, in a
    default and in a millimetre scene; cameras sit where the file says, in scene units."""
    bpy = fresh
    from flame_tomography.addon import sync
    scene = bpy.context.scene
    scene.unit_settings.scale_length = scale
    mm = 1000.0 * scale
    src = tmp_path / "rich.toml"
    Scene.from_dict(RICH, base_dir=tmp_path).save(src)
    expected = Scene.load(src).to_dict()
    assert bpy.ops.flametomo.import_scene(filepath=str(src)) == {"FINISHED"}

    cams = sync.camera_objects(scene)
    assert [sync.model_name(o) for o in cams] == ["plen_a", "side-1", "top"]
    for ob, cd in zip(cams, RICH["camera"]):
        assert np.allclose(ob.matrix_world.translation, np.array(cd["position"]) / mm, rtol=1e-6)
    vol = sync.volume_object(scene)
    assert np.allclose(vol.location, np.array(RICH["volume"]["center"]) / mm, rtol=1e-6)

    out = tmp_path / "exported.toml"
    assert bpy.ops.flametomo.export_scene(filepath=str(out)) == {"FINISHED"}
    got = Scene.load(out).to_dict()
    assert _close(expected, got) == []

    # and again: import what was exported, export it elsewhere; paths stay right
    sub = tmp_path / "sub"
    sub.mkdir()
    assert bpy.ops.flametomo.import_scene(filepath=str(out)) == {"FINISHED"}
    assert len(sync.camera_objects(scene)) == 3                     # replaced, not added
    out2 = sub / "again.toml"
    assert bpy.ops.flametomo.export_scene(filepath=str(out2)) == {"FINISHED"}
    again = Scene.load(out2)
    assert again.measurements["plen_a"].image == "../images/plen_a.exr"
    assert again.resolve(again.measurements["plen_a"].image).resolve() == (tmp_path / "images" / "plen_a.exr").resolve()
    d2 = again.to_dict()
    d2["camera"][0]["measurement"] = got["camera"][0]["measurement"]
    assert _close(got, d2) == []


def test_moved_camera_exports_its_new_pose(fresh, tmp_path):
    bpy = fresh
    from mathutils import Matrix

    from flame_tomography.addon import sync
    from flame_tomography.backend.model.rotation import look_at_rotation
    bpy.ops.flametomo.import_scene(filepath=str(SMALL3))
    ob = sync.camera_objects(bpy.context.scene)[1]                 # "left"
    ob.matrix_world = Matrix.Translation((0.0, 0.1, 0.0)) @ Matrix.Rotation(0.2, 4, "Y") @ ob.matrix_world
    bpy.context.view_layer.update()
    out = tmp_path / "moved.toml"
    assert bpy.ops.flametomo.export_scene(filepath=str(out)) == {"FINISHED"}
    cam = Scene.load(out).camera("left")
    R = look_at_rotation(cam.position, cam.look_at, cam.up)
    assert np.allclose(R, np.array(ob.matrix_world.to_3x3()), atol=1e-5)
    assert np.allclose(cam.position, np.array(ob.matrix_world.translation) * 1000.0, atol=1e-3)


def test_bad_scene_file_is_reported(fresh, tmp_path):
    """A scene file error reaches the user as the backend's one-line message; nothing is built."""
    bpy = fresh
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL3.read_text().replace("supersample = 2", "supersampel = 2", 1))
    with pytest.raises(RuntimeError, match="supersampel.*did you mean 'supersample'"):
        bpy.ops.flametomo.import_scene(filepath=str(bad))
    assert not _objects(bpy, "CAMERA") and not _objects(bpy, "VOLUME")
    with pytest.raises(RuntimeError, match="add the voxel volume"):
        bpy.ops.flametomo.export_scene(filepath=str(tmp_path / "empty.toml"))


@pytest.mark.parametrize("path", SAMPLES, ids=[p.stem for p in SAMPLES])
def test_load_sample_scene(fresh, path):
    bpy = fresh
    from flame_tomography.addon import sync
    assert bpy.ops.flametomo.load_sample_scene(name=path.stem) == {"FINISHED"}
    sc = Scene.load(path)
    scene = bpy.context.scene
    cams = sync.camera_objects(scene)
    assert [sync.model_name(o) for o in cams] == sc.camera_names
    for ob, cam in zip(cams, sc.cameras):
        assert ob.flametomo.camera.kind == cam.kind.upper()
        assert np.allclose(ob.matrix_world.translation, np.array(cam.position) / 1000.0, rtol=1e-6)
        assert (sync.mla_object(ob) is not None) == (cam.kind == "plenoptic")
    assert np.allclose(sync.volume_object(scene).dimensions, sc.volume.extent / 1000.0, rtol=1e-6)
    assert _close(sc.to_dict(), sync.scene_dict(scene)) == []
    assert scene.camera is not None


def test_simulate_images_match_backend(fresh, tmp_path, backend):
    """The small three-camera scene (phantom supersampling 1 to keep it quick): float images
    ``<camera>.sim`` holding exactly the backend's arrays, and the files on disk."""
    bpy = fresh
    from flame_tomography.addon import results, sync
    from flame_tomography.backend.files.io import read_image
    from flame_tomography.backend.simulate import simulate
    scene = bpy.context.scene
    bpy.ops.flametomo.load_sample_scene(name=SMALL3.stem)
    sync.volume_object(scene).flametomo.volume.supersample = 1
    scene.flametomo.backend = backend
    scene.flametomo.output_dir = str(tmp_path / "out")
    t0 = time.perf_counter()
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    print(f"simulate ({backend}): {time.perf_counter() - t0:.1f} s")

    d = Scene.load(SMALL3).to_dict()
    d["phantom"]["supersample"] = 1
    ref, _ = simulate(Scene.from_dict(d), backend=backend)
    for ob in sync.camera_objects(scene):
        name = sync.model_name(ob)
        img = bpy.data.images[f"{name}.sim"]
        rows, cols = ref[name].shape
        assert tuple(img.size) == (cols, rows) and img.is_float
        assert ob.flametomo.camera.image == img
        got = results.image_to_array(img)
        peak = float(ref[name].max())
        assert peak > 0
        np.testing.assert_allclose(got, ref[name], rtol=1e-5, atol=1e-6 * peak)
        # the raw buffer: rows bottom-up in Blender, grey in R, G, B
        raw = np.empty(rows * cols * 4, np.float32)
        img.pixels.foreach_get(raw)
        raw = raw.reshape(rows, cols, 4)
        assert np.array_equal(raw[-1, :, 0], got[0]) and np.array_equal(raw[..., 1], raw[..., 0])
        if have_oiio():                   # the EXR files (Blender 4.2/4.3 have no module to write them)
            np.testing.assert_array_equal(read_image(tmp_path / "out" / "simulate" / f"{name}.exr"), got)
        else:
            assert not (tmp_path / "out" / "simulate").exists()


def test_simulate_without_a_working_device_runs_on_the_host(fresh, tmp_path, monkeypatch):
    """Every OpenCL build made to fail: the panel's status names the host path and the fix,
    and Simulate (backend OpenCL) gives the device's images from the assembled matrices."""
    pytest.importorskip("scipy")
    bpy = fresh
    from flame_tomography.addon import checks, results, sync
    from flame_tomography.backend.model.backends import opencl as opencl_model
    from flame_tomography.backend.simulate import simulate
    d = Scene.load(SMALL3).to_dict()
    d["phantom"]["supersample"] = 1
    ref, _ = simulate(Scene.from_dict(d))                       # on the device where one works
    scene = bpy.context.scene
    bpy.ops.flametomo.load_sample_scene(name=SMALL3.stem)
    sync.volume_object(scene).flametomo.volume.supersample = 1
    scene.flametomo.backend = "opencl"
    scene.flametomo.output_dir = str(tmp_path / "out")
    monkeypatch.setenv(opencl_model.FAIL_BUILDS_ENV, "all")
    try:
        ok, text = checks.opencl_status(refresh=True)
        assert not ok and "runs on the host" in text and "pocl-opencl-icd" in text
        assert bpy.ops.flametomo.simulate() == {"FINISHED"}
        for ob in sync.camera_objects(scene):
            name = sync.model_name(ob)
            got = results.image_to_array(bpy.data.images[f"{name}.sim"])
            np.testing.assert_allclose(got, ref[name], rtol=0, atol=1e-5 * float(ref[name].max()))
    finally:
        monkeypatch.delenv(opencl_model.FAIL_BUILDS_ENV)
        checks.opencl_status(refresh=True)


def test_import_images(fresh, tmp_path):
    bpy = fresh
    from flame_tomography.addon import results, sync
    bpy.ops.flametomo.load_sample_scene(name=SMALL3.stem)
    rng = np.random.default_rng(0)
    left = rng.random((128, 128)).astype(np.float32)
    right = rng.random((128, 128)).astype(np.float32)
    write_exr(tmp_path / "left.exr", left)
    right_name = "right.exr"
    if have_oiio():                       # float TIFF: OpenImageIO only (Blender writes 8/16-bit TIFF)
        from flame_tomography.backend.files.io import write_image
        right_name = "right.tif"
        write_image(tmp_path / right_name, right)
    else:
        write_exr(tmp_path / right_name, right)
    write_exr(tmp_path / "other.exr", right)
    r = bpy.ops.flametomo.import_images(directory=str(tmp_path),
                                        files=[{"name": "left.exr"}, {"name": right_name}, {"name": "other.exr"}])
    assert r == {"FINISHED"}
    cams = {sync.model_name(o): o for o in sync.camera_objects(bpy.context.scene)}
    assert cams["left"].flametomo.camera.image.name == "left.measured"
    np.testing.assert_array_equal(results.image_to_array(bpy.data.images["left.measured"]), left)
    np.testing.assert_array_equal(results.image_to_array(bpy.data.images["right.measured"]), right)
    assert cams["left"].flametomo.camera.measurement_image == str(tmp_path / "left.exr")
    # a file of the wrong size for the camera is refused
    write_exr(tmp_path / "small.exr", left[:50])
    with pytest.raises(RuntimeError, match="50 rows"):
        bpy.ops.flametomo.import_images(filepath=str(tmp_path / "small.exr"), camera="plenoptic")


def test_reconstruct_volume_and_isosurfaces(fresh, tmp_path, backend):
    """In a millimetre scene (4² angular samples to keep it quick): simulate, reconstruct in a
    worker thread, cancel after the first iterations (the last iterate is kept), and find the
    Volume object (grid ``emission``, over the volume box) and three isosurface meshes with
    vertices; then once more through the operator's synchronous path."""
    bpy = fresh
    from flame_tomography.addon import jobs, results, sync
    from flame_tomography.addon.operators import reconstruct
    scene = bpy.context.scene
    scene.unit_settings.scale_length = 0.001
    bpy.ops.flametomo.load_sample_scene(name=SMALL3.stem)
    box = sync.volume_object(scene)
    box.flametomo.volume.supersample = 1
    for ob in sync.camera_objects(scene):                   # a coarser model: quicker, same paths
        ob.flametomo.camera.angular_samples = (4, 4)
    s = scene.flametomo
    s.backend = backend
    s.output_dir = str(tmp_path / "out")
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}

    s.iterations = 40
    t0 = time.perf_counter()
    job = reconstruct.ReconstructJob.from_blender(scene).start()
    assert jobs.active() is job and job.running
    deadline = time.time() + 120
    while job.status()["done"] < 2 and job.running and time.time() < deadline:
        time.sleep(0.05)
    job.cancel()
    assert job.wait(60)
    print(f"reconstruct ({backend}), {job.result.iterations_done} iterations: {time.perf_counter() - t0:.1f} s")
    assert job.state == "cancelled", job.error
    assert 2 <= job.result.iterations_done < 40 and job.result.cancelled
    reports = job.finish(bpy.context)
    assert ("INFO" in {lvl for lvl, _ in reports}) and jobs.active() is None
    assert any("last iterate" in text for _, text in reports)

    (vol_ob,) = _objects(bpy, "RESULT")
    assert vol_ob.type == "VOLUME"
    assert "emission" in [g.name for g in vol_ob.data.grids]
    mat = vol_ob.data.materials[0]
    assert any(n.type == "EMISSION" for n in mat.node_tree.nodes)
    assert mat.node_tree.nodes["Material Output"].inputs["Volume"].is_linked
    assert not mat.node_tree.nodes["Material Output"].inputs["Surface"].is_linked
    # at the volume's place: the grid's transform is in mm (voxel size, first voxel centre),
    # the object scales it into scene units; its active voxels lie inside the volume box
    from mathutils import Vector
    grid = vol_ob.data.grids["emission"]
    m = np.array(grid.matrix_object)
    assert np.allclose(np.diag(m)[:3], [3.125] * 3, rtol=1e-6)
    assert np.allclose(m[:3, 3], -50.0 + 3.125 / 2, atol=1e-4)
    assert np.allclose(vol_ob.scale, [1.0] * 3)                 # 1 unit = 1 mm here
    corners = np.array([vol_ob.matrix_world @ Vector(c) for c in vol_ob.bound_box])
    box_corners = np.array([box.matrix_world @ Vector(c) for c in box.bound_box])
    assert np.all(corners.min(0) >= box_corners.min(0) - 1e-3)
    assert np.all(corners.max(0) <= box_corners.max(0) + 1e-3)
    assert np.ptp(corners, axis=0).max() > 30.0                 # not a point

    isos = sorted(_objects(bpy, "ISOSURFACE"), key=lambda o: o.flametomo.fraction)
    assert [round(o.flametomo.fraction, 3) for o in isos] == [0.02, 0.4, 0.7]
    vmax = float(np.max(job.result.volume))
    dg = bpy.context.evaluated_depsgraph_get()
    counts = []
    for ob, colour in zip(isos, results.ISO_COLOURS):
        mod = ob.modifiers["Isosurface"]
        assert mod.type == "VOLUME_TO_MESH" and mod.object == vol_ob and mod.grid_name == "emission"
        assert mod.threshold == pytest.approx(ob.flametomo.fraction * vmax, rel=1e-5)
        assert np.allclose(ob.data.materials[0].diffuse_color[:3], colour)
        counts.append(len(ob.evaluated_get(dg).data.vertices))
    assert all(n > 0 for n in counts), counts
    assert counts[0] > counts[2]                 # the 2 % surface encloses the 70 % one

    # the user changes the levels: the surfaces follow
    s.iso_fractions = (0.1, 0.0, 0.5)
    isos = _objects(bpy, "ISOSURFACE")
    assert sorted(round(o.flametomo.fraction, 3) for o in isos) == [0.1, 0.5]

    # the synchronous path of the operator (scripts), one iteration
    s.iterations = 1
    assert bpy.ops.flametomo.reconstruct() == {"FINISHED"}
    assert len(_objects(bpy, "RESULT")) == 1 and len(_objects(bpy, "ISOSURFACE")) == 2
    assert (tmp_path / "out" / "reconstruction" / "recon.vdb").is_file()


def test_warnings(fresh):
    bpy = fresh
    from flame_tomography.addon import checks, sync
    scene = bpy.context.scene
    bpy.ops.flametomo.add_volume()
    bpy.ops.flametomo.add_camera(kind="PLENOPTIC")
    (cam,) = sync.camera_objects(scene)
    c = cam.flametomo.camera
    c.pixels = (2048, 2048)
    c.pitch = 0.01                                    # a 20 mm sensor sees the whole 100 mm box
    assert checks.scene_warnings(scene) == []
    c.lens_radius = 6.0                               # microimages 0.236 mm across, 0.204 mm apart
    assert any("microimages overlap" in w for w in checks.microimages(cam))
    c.lens_radius = 4.5
    c.pitch = 0.1                                     # 1.8 px microimages
    assert any("pixels across" in w for w in checks.microimages(cam))
    c.pitch = 0.01
    c.mla_focal_lengths = "3, x"
    assert any("focal lengths" in w for w in checks.microimages(cam))
    c.mla_focal_lengths = "3.0"
    c.pixels = (256, 256)                             # 2.56 mm: sees only the centre of the box
    assert any("field of view" in w for w in checks.scene_warnings(scene))
    cam.rotation_euler[0] += math.radians(90)         # looking away
    bpy.context.view_layer.update()
    assert any("behind the lens" in w or "outside the field" in w for w in checks.scene_warnings(scene))
    ok, text = checks.opencl_status(refresh=True)
    assert isinstance(ok, bool) and text
    if not ok:
        assert "host" in text or "NumPy" in text      # the fallback and the fix


class _Layout:
    """Records what a panel draws; checks every property it shows exists."""

    def __init__(self, log):
        self.log = log

    def prop(self, data, name, **kw):
        assert name in data.bl_rna.properties, f"{type(data).__name__} has no property {name!r}"
        self.log.append(("prop", name))
        return self

    def operator(self, idname, **kw):
        mod, op = idname.split(".")
        assert hasattr(getattr(__import__("bpy").ops, mod), op), idname
        self.log.append(("operator", idname))
        return SimpleNamespace()

    def label(self, text="", **kw):
        self.log.append(("label", text))

    def __getattr__(self, name):                    # row(), column(), box(), menu(), progress(), ...
        return lambda *a, **k: self


def test_panels_draw(fresh):
    """Every panel's draw runs against the set-up (with a job running, too) and only shows
    existing properties and operators."""
    bpy = fresh
    from flame_tomography.addon import CLASSES, jobs, panels, sync
    bpy.ops.flametomo.load_sample_scene(name=SMALL3.stem)
    scene = bpy.context.scene
    plen = sync.camera_objects(scene)[0]
    bpy.context.view_layer.objects.active = plen
    fake = jobs.Job(10)
    fake.label = "reconstruct"
    fake.state = "running"
    fake._on_step(3, 10, "cost 1.0")
    for job in (None, fake):
        jobs._set_active(job)
        log = []
        for cls in CLASSES:
            if issubclass(cls, bpy.types.Panel) and (not hasattr(cls, "poll") or cls.poll(bpy.context)):
                cls.draw(SimpleNamespace(layout=_Layout(log)), bpy.context)
        panels._status_bar(SimpleNamespace(layout=_Layout(log)), bpy.context)
        names = [n for kind, n in log if kind == "operator"]
        assert "flametomo.add_camera" in names and "flametomo.import_scene" in names
        if job is None:
            assert "flametomo.reconstruct" in names and "flametomo.simulate" in names
        else:
            assert "flametomo.cancel_job" in names and "flametomo.reconstruct" not in names
        assert ("prop", "mla_focal_lengths") in log
    jobs._set_active(None)
    assert fake.text().startswith("Reconstruct 3/10, cost 1.0")


class _SlowJob:
    """A job of ``n`` short steps (the backend's Progress drives it like a real one)."""

    @staticmethod
    def make(n=50, dt=0.02):
        from flame_tomography.addon import jobs

        class Slow(jobs.Job):
            label = "reconstruct"

            def work(self):
                for i in range(n):
                    time.sleep(dt)
                    self.progress.step(f"cost {1.0 / (i + 1):.3g}")
                return SimpleNamespace(cancelled=False)

            def apply(self, context):
                self.applied = True
                self.reports.append(("INFO", "applied"))

        return Slow(n)


def test_modal_polling_and_cancel(fresh):
    """The modal operator's logic with stand-in events (timers never fire in the bpy
    module): timer ticks pass through while the worker runs, Esc cancels, the job is
    finished in the main thread once the worker stops."""
    bpy = fresh
    from flame_tomography.addon import jobs
    from flame_tomography.addon.operators import job_operator, reconstruct
    wm = SimpleNamespace(windows=[], event_timer_remove=lambda timer: None)
    context = SimpleNamespace(window_manager=wm, scene=bpy.context.scene)
    reports = []
    op = SimpleNamespace(report=lambda level, text: reports.append((level, text)), _timer=object())
    modal = job_operator.JobOperator.modal

    job = _SlowJob.make().start()
    op._job = job
    assert not reconstruct.FLAMETOMO_OT_simulate.poll(bpy.context)          # one job at a time
    assert modal(op, context, SimpleNamespace(type="TIMER", value="NOTHING")) == {"PASS_THROUGH"}
    assert modal(op, context, SimpleNamespace(type="MOUSEMOVE", value="NOTHING")) == {"PASS_THROUGH"}
    while job.status()["done"] < 3:
        time.sleep(0.01)
    assert modal(op, context, SimpleNamespace(type="ESC", value="PRESS")) == {"RUNNING_MODAL"}
    assert job.wait(10)
    assert modal(op, context, SimpleNamespace(type="TIMER", value="NOTHING")) == {"FINISHED"}
    assert job.state == "cancelled" and job.status()["done"] < 50
    assert ({"WARNING"}, "reconstruct cancelled before a result") in reports     # this job keeps nothing
    assert jobs.active() is None and reconstruct.FLAMETOMO_OT_simulate.poll(bpy.context)

    job = _SlowJob.make(n=5, dt=0.0).start()                        # runs to the end
    op._job = job
    assert job.wait(10)
    assert modal(op, context, SimpleNamespace(type="TIMER", value="NOTHING")) == {"FINISHED"}
    assert job.applied and ({"INFO"}, "applied") in reports


# -- the schema table: file -> Blender -> file, and the defaults of Blender-made cameras -----------

@pytest.mark.parametrize("phantom_file", [False, True], ids=["phantom", "phantom_file"])
def test_every_schema_field_round_trips_file_blender_file(fresh, tmp_path, phantom_file):
    """A scene setting every field of the table to a non-default value: built in Blender and
    read back, it is the same scene; every field went through its Blender property."""
    bpy = fresh
    from scenes import full_scene

    from flame_tomography.addon import sync
    from flame_tomography.backend.scene import schema
    scene = bpy.context.scene
    sc = Scene.from_dict(full_scene(phantom_file), base_dir=tmp_path)
    sync.build_scene(scene, sc)
    bpy.context.view_layer.update()                       # the volume's matrix_world from its location
    assert _close(sc.to_dict(), sync.scene_dict(scene)) == []
    again = sync.scene_from_blender(scene)
    assert again.cameras == sc.cameras and again.volume == sc.volume
    assert again.phantom == sc.phantom and again.reconstruction == sc.reconstruction
    assert again.measurements == sc.measurements and again.sequence == sc.sequence

    holders = {"camera": [ob.flametomo.camera for ob in sync.camera_objects(scene)],
               "volume": [sync.volume_object(scene).flametomo.volume],
               "reconstruction": [scene.flametomo], "sequence": [scene.flametomo],
               schema.OCCLUDER.key: [ob.flametomo.occluder for ob in sync.objects_with_role(scene, "OCCLUDER")]}
    holders["phantom"] = holders["volume"]
    for f in schema.FIELDS:
        if not f.in_blender:
            continue
        name = schema.prop_name(f)
        group = holders[f.table if f.table == schema.OCCLUDER.key else f.section]
        rna = group[0].bl_rna.properties[name]
        default = tuple(rna.default_array) if getattr(rna, "is_array", False) else rna.default
        values = [tuple(getattr(h, name)) if getattr(rna, "is_array", False) else getattr(h, name)
                  for h in group]
        if f.section == "phantom" and f.key == ("kind" if phantom_file else "file"):
            continue                                      # the phantom's kind or file: the one not used
        assert any(v != default for v in values), f"{f.path}: Blender property {name} left at its default"


@pytest.mark.parametrize("kind_name", list(CAMERA_KINDS))
def test_blender_and_file_cameras_have_identical_defaults(fresh, kind_name):
    """Add Camera gives the camera a minimal scene file describes (required keys at the
    table's presets, optional keys left out), for every kind; so do Add Volume and the
    scene's reconstruction settings."""
    bpy = fresh
    from flame_tomography.addon import sync
    from flame_tomography.backend.scene import schema
    from flame_tomography.backend.scene.scene import PhantomSpec, ReconstructionSettings
    kind = CAMERA_KINDS[kind_name]
    scene = bpy.context.scene
    assert bpy.ops.flametomo.add_volume() == {"FINISHED"}
    assert bpy.ops.flametomo.add_camera(kind=kind_name.upper()) == {"FINISHED"}
    made = sync.scene_from_blender(scene)
    (cam,) = made.cameras
    volume = {f.key: list(f.preset) for f in schema.fields("volume") if f.required}
    minimal = {"volume": volume,
               "camera": [schema.example_camera(kind, position=list(cam.position), look_at=list(cam.look_at),
                                                up=list(cam.up))]}
    from_file = Scene.from_dict(minimal)
    assert type(cam) is kind
    assert cam == from_file.cameras[0]
    assert cam.model == ModelSettings()
    assert made.volume == from_file.volume
    assert made.phantom == from_file.phantom == PhantomSpec()
    assert made.reconstruction == from_file.reconstruction == ReconstructionSettings()
    assert made.measurements == from_file.measurements


def test_blender_property_defaults_are_the_tables(bpy):
    """Each scene-file property's Blender default is the table's default (or its preset),
    its description the help text, and 0 stands for an optional number left out."""
    from flame_tomography.addon import properties, schema_values
    from flame_tomography.backend.scene import schema
    groups = {"camera": properties.FLAMETOMO_PG_camera, "volume": properties.FLAMETOMO_PG_volume,
              "phantom": properties.FLAMETOMO_PG_volume, "reconstruction": properties.FLAMETOMO_PG_scene,
              "sequence": properties.FLAMETOMO_PG_scene, schema.OCCLUDER.key: properties.FLAMETOMO_PG_occluder}
    for f in schema.FIELDS:
        if not f.in_blender:
            continue
        group = groups[f.table if f.table == schema.OCCLUDER.key else f.section]
        rna = group.bl_rna.properties[schema.prop_name(f)]
        expected = schema_values.property_value(f, f.preset_for())
        got = list(rna.default_array) if getattr(rna, "is_array", False) else rna.default
        if isinstance(expected, float):
            assert got == pytest.approx(expected, rel=1e-6), f.path
        elif isinstance(expected, list):
            assert got == pytest.approx(expected, rel=1e-6), f.path
        else:
            assert got == expected, f.path
        assert rna.description == f.description, f.path
        if f.type == schema.NUMBER and f.default is None:
            assert rna.hard_min == 0.0 and "0: " in rna.description, f.path
    rot = properties.FLAMETOMO_PG_camera.bl_rna.properties["rotation_oversample"]
    assert rot.default == ModelSettings().rotation_oversample == 2
    assert "angular cells" in properties.FLAMETOMO_PG_scene.bl_rna.properties["subsets"].description


def test_schema_fields_survive_save_reopen_and_a_moved_folder(fresh, tmp_path):
    """Everything the schema puts on Blender objects (every field at a non-default value,
    the microlens arrays, the volume box) is still there after the .blend is saved, its
    folder moved, and the file reopened from the new place."""
    bpy = fresh
    import shutil

    from scenes import full_scene

    from flame_tomography.addon import sync
    project = tmp_path / "project"
    project.mkdir()
    sc = Scene.from_dict(full_scene(), base_dir=project)
    sync.build_scene(bpy.context.scene, sc)
    bpy.context.view_layer.update()
    before = sync.scene_dict(bpy.context.scene)
    bpy.ops.wm.save_as_mainfile(filepath=str(project / "flame.blend"))
    moved = tmp_path / "moved"
    shutil.move(str(project), str(moved))
    bpy.ops.wm.open_mainfile(filepath=str(moved / "flame.blend"))
    scene = bpy.context.scene
    assert _close(before, sync.scene_dict(scene)) == []
    assert [sync.model_name(ob) for ob in sync.camera_objects(scene)] == sc.camera_names
    plenoptic = [sync.model_name(ob) for ob in sync.camera_objects(scene) if sync.mla_object(ob) is not None]
    assert plenoptic == ["plen_a"] and len(_objects(bpy, "VOLUME")) == 1
    again = sync.scene_from_blender(scene)
    assert again.cameras == sc.cameras and again.reconstruction == sc.reconstruction
    assert again.measurements == sc.measurements
