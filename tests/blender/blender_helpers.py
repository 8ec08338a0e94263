"""Helpers of the Blender tests (imported by the test modules and conftest.py)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
SMALL3 = REPO / "sample_scenes" / "paper_three_cameras_small.toml"


def have_oiio() -> bool:
    from flame_tomography.addon import checks
    return checks.have_module("OpenImageIO")


def write_exr(path, array):
    """A one-value-per-pixel float EXR: through OpenImageIO where this Blender has it, else
    (Blender 4.2/4.3) through Blender's own writer (grey RGBA, float32, exact)."""
    if have_oiio():
        from flame_tomography.backend.files.io import write_image
        write_image(path, array)
        return
    import bpy
    a = np.asarray(array, np.float32)
    rows, cols = a.shape
    img = bpy.data.images.new("flametomo_test_write", width=cols, height=rows, alpha=False, float_buffer=True,
                              is_data=True)
    try:
        rgba = np.ones((rows, cols, 4), np.float32)
        rgba[..., :3] = a[::-1, :, None]
        img.pixels.foreach_set(rgba.ravel())
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        img.filepath_raw = str(path)
        img.file_format = "OPEN_EXR"
        img.save()
    finally:
        bpy.data.images.remove(img)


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


def render(bpy, scene, path, width=120, height=90, samples=8):
    """F12 headless: Cycles on the CPU, a small PNG through the scene's view transform;
    returns the (rows, cols, 3) display values in 0..1, row 0 the top."""
    r = scene.render
    r.engine = "CYCLES"
    scene.cycles.samples = samples
    scene.cycles.device = "CPU"
    if hasattr(scene.cycles, "use_denoising"):
        scene.cycles.use_denoising = False
    r.resolution_x, r.resolution_y, r.resolution_percentage = width, height, 100
    r.image_settings.file_format = "PNG"
    r.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(path), check_existing=False)
    try:
        img.colorspace_settings.is_data = True            # the PNG's stored values
        px = np.empty(img.size[0] * img.size[1] * img.channels, np.float32)
        img.pixels.foreach_get(px)
        return px.reshape(img.size[1], img.size[0], img.channels)[::-1, :, :3].copy()
    finally:
        bpy.data.images.remove(img)


def display(array, gamma=1 / 2.2):
    """A camera image as display values 0..1 (scaled to its maximum, gamma for the eye)."""
    a = np.asarray(array, np.float64)
    peak = float(a.max()) if a.size and a.max() > 0 else 1.0
    return np.clip(a / peak, 0.0, 1.0) ** gamma


def save_png(bpy, path, rgb):
    """(rows, cols) or (rows, cols, 3) display values 0..1 (row 0 the top) as an 8-bit PNG
    through Blender's image writer."""
    a = np.asarray(rgb, np.float32)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    rows, cols = a.shape[:2]
    img = bpy.data.images.new("flametomo_picture", width=cols, height=rows, alpha=False)
    try:
        rgba = np.ones((rows, cols, 4), np.float32)
        rgba[..., :3] = a[::-1]
        img.pixels.foreach_set(rgba.ravel())
        img.filepath_raw = str(path)
        img.file_format = "PNG"
        img.save()
    finally:
        bpy.data.images.remove(img)


def first_session(bpy, folder, backend="opencl", iterations=2, shape=16, angular=2, size=(96, 72), samples=4):
    """The walk-through of docs/blender.md "Your first session", with the operators only (so
    it runs the installed extension as well as this checkout): in an empty file Add Volume
    and Add Camera; Load Sample Scene (the small three-camera set-up replaces them); Add
    Camera (a fourth, single-lens camera); Simulate; Reconstruct; save; reopen; F12.
    ``iterations``, ``shape`` (voxels per axis), ``angular`` (samples per axis) and the
    render's ``size``/``samples`` set the cost.  Returns what a caller checks or shows:
    the simulated images, the renders before and after reopening, the .blend's path."""
    from pathlib import Path
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    assert bpy.ops.flametomo.add_volume() == {"FINISHED"}
    assert bpy.ops.flametomo.add_camera(kind="PLENOPTIC") == {"FINISHED"}
    out["added"] = sorted(ob.flametomo.role for ob in scene.objects)
    assert bpy.ops.flametomo.load_sample_scene(name=SMALL3.stem) == {"FINISHED"}
    assert bpy.ops.flametomo.add_camera(kind="SINGLE_LENS", name="fourth") == {"FINISHED"}
    box = next(ob for ob in scene.objects if ob.flametomo.role == "VOLUME").flametomo.volume
    box.shape, box.voxel_size, box.supersample = (shape,) * 3, (100.0 / shape,) * 3, 1
    for ob in scene.objects:
        if ob.flametomo.role == "CAMERA":
            ob.flametomo.camera.angular_samples = (angular, angular)
    scene.flametomo.backend = backend
    scene.flametomo.iterations = iterations
    assert bpy.ops.wm.save_as_mainfile(filepath=str(folder / "first.blend")) == {"FINISHED"}
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    out["images"] = {img.name: _pixels(img) for img in bpy.data.images if img.name.endswith(".sim")}
    assert bpy.ops.flametomo.reconstruct() == {"FINISHED"}
    out["camera"] = scene.camera.name
    out["render"] = render(bpy, scene, folder / "f12.png", *size, samples=samples)
    assert bpy.ops.wm.save_mainfile() == {"FINISHED"}
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    bpy.ops.wm.open_mainfile(filepath=str(folder / "first.blend"))
    out["reopened"] = render(bpy, bpy.context.scene, folder / "f12_reopened.png", *size, samples=samples)
    out["blend"] = folder / "first.blend"
    return out


def _pixels(img):
    px = np.empty(img.size[0] * img.size[1] * img.channels, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(img.size[1], img.size[0], img.channels)[::-1, :, 0].copy()


def check_operators(bpy, addon):
    """Each FLAMETOMO operator of ``addon`` (the add-on package: the development or an installed
    copy): its own ``poll``, a description (the tooltip), a description on every property; the
    ones that change the file are one undo step."""
    root = addon.__name__.rsplit(".addon", 1)[0]
    ops = [cls for cls in addon.CLASSES if issubclass(cls, bpy.types.Operator)]
    assert len(ops) >= 21
    no_undo = {"cancel_job", "check_opencl", "view_image"}        # change no Blender data
    for cls in ops:
        name = cls.bl_idname.split(".")[1]
        assert any("poll" in vars(c) for c in cls.__mro__ if c.__module__.startswith(root)), name
        rna = getattr(bpy.ops.flametomo, name).get_rna_type()
        assert rna.description.strip(), name
        for prop in rna.properties:
            if prop.identifier != "rna_type":
                assert prop.description.strip(), f"{name}.{prop.identifier}"
        if name not in no_undo:
            assert {"REGISTER", "UNDO"} <= set(getattr(cls, "bl_options", ())), name
