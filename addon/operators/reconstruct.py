"""Images and reconstructions: the Simulate and Reconstruct jobs and their operators; import
measured images, view them, cancel the running job, keep the results, probe OpenCL again."""
from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np
from bpy.props import CollectionProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ...backend.scene.scene import SceneError
from .. import checks, jobs, paths, results, sync
from .job_operator import JobOperator, Locked

# -- the jobs ----------------------------------------------------------------------------------

class SimulateJob(jobs.Job):
    """Images of the scene's phantom (or volume file) for every camera: into
    ``bpy.data.images`` as ``<camera>.sim`` and onto disk (EXR, PNG preview)."""

    label = "simulate"

    def __init__(self, scene, backend="opencl", device=None, noise=None, out_dir=None):
        self.scene = scene
        self.backend, self.device, self.noise = backend, device, noise
        self.out_dir = Path(out_dir) if out_dir else None
        super().__init__(len(scene.cameras))

    files_note = None           # why no EXR/PNG files are written (no OpenImageIO module)

    @classmethod
    def from_blender(cls, bl_scene):
        from ...backend.simulate import Noise
        s = bl_scene.flametomo
        noise = Noise(s.photons_per_unit, s.read_noise, s.seed) if s.use_noise else None
        backend, device = jobs.backend_args(bl_scene)
        scene = sync.scene_from_blender(bl_scene)
        # what this Blender lacks is found before simulating, not after
        vdb_phantom = bool(scene.phantom.file) and str(scene.phantom.file).lower().endswith(".vdb")
        if vdb_phantom and not checks.have_module("openvdb"):
            raise SceneError(f"phantom file {scene.phantom.file}: this Blender ({bpy.app.version_string.split()[0]}) "
                             f"has no openvdb module to read .vdb files: save the phantom as .npy "
                             f"({checks.module_fix('openvdb')})")
        job = cls(scene, backend, device, noise, jobs.output_dir(bl_scene) / "simulate")
        if not checks.have_module("OpenImageIO"):
            job.files_note = (f"no EXR/PNG files written: this Blender ({bpy.app.version_string.split()[0]}) has no "
                              f"OpenImageIO module ({checks.module_fix('OpenImageIO')}); the images are kept in "
                              f"the .blend")
        return job.bind(bl_scene)

    def step_weights(self):
        """One step per camera, costing about its rays: pixels × angular samples."""
        return [c.pixels[0] * c.pixels[1] * c.model.angular_samples[0] * c.model.angular_samples[1]
                for c in (self.scene.camera(n) for n in self.scene.camera_names)]

    def work(self):
        from ...backend.simulate import image_warnings, simulate, write_outputs
        images, timings = simulate(self.scene, noise=self.noise, backend=self.backend, device=self.device,
                                   progress=self.progress)
        self.reports += [("WARNING", w) for name, image in images.items() for w in image_warnings(name, image)]
        self.written = None
        self.write_error = None
        if self.out_dir is not None and self.files_note is None:
            try:
                self.written = write_outputs(self.scene, images, timings, self.out_dir)
            except Exception as e:             # images still come into Blender
                self.write_error = str(e)
        return images

    def apply(self, context):
        cams = {sync.model_name(ob): ob for ob in sync.camera_objects(context.scene)}
        for name, image in self.result.items():
            path = self.out_dir / f"{name}.exr" if self.written else None
            img = results.array_to_image(f"{name}.sim", image, path)
            ob = cams.get(name)
            if ob is not None:
                c = ob.flametomo.camera
                if c.image is None or c.image.name.endswith(".sim"):
                    c.image = img
        where = f" and written to {paths.describe(self.out_dir)}" if self.written else ""
        self.reports.append(("INFO", f"simulated {len(self.result)} image(s) ({', '.join(self.result)}){where}"))
        if self.files_note:
            self.reports.append(("INFO", self.files_note))
        if self.write_error:
            self.reports.append(("WARNING", f"images not written to disk: {self.write_error}"))


def camera_images(bl_scene, scene):
    """(images, sources) for reconstruction: each camera's chosen image, else ``<camera>.sim``."""
    images, sources, missing = {}, {}, []
    for ob in sync.camera_objects(bl_scene):
        name = sync.model_name(ob)
        img = ob.flametomo.camera.image or bpy.data.images.get(f"{name}.sim")
        if img is None:
            missing.append(name)
            continue
        images[name] = results.image_to_array(img)
        sources[name] = {"image": f"Blender image {img.name!r}"}
    if missing:
        raise SceneError(f"no image for camera(s) {missing}: simulate, or import measured images")
    return images, sources


class ReconstructJob(jobs.Job):
    """The scene's volume from the cameras' images; the result comes back as a Volume
    object with isosurfaces (``results.load_volume``)."""

    label = "reconstruct"

    def __init__(self, scene, images, weights=None, backend="opencl", device=None, out_dir=None):
        self.scene = scene
        self.images, self.weights = images, weights
        self.backend, self.device = backend, device
        self.out_dir = Path(out_dir) if out_dir else paths.session_dir() / "reconstruction"
        super().__init__(scene.reconstruction.iterations)

    @classmethod
    def from_blender(cls, bl_scene):
        from ...backend.files.io import FileFormatError
        from ...backend.measurements.images import camera_weights, prepare
        scene = sync.scene_from_blender(bl_scene)
        images, sources = camera_images(bl_scene, scene)
        try:
            weights, weight_sources = camera_weights(scene, images)
        except (SceneError, FileFormatError) as e:
            if "OpenImageIO" not in str(e) or checks.have_module("OpenImageIO"):
                raise
            named = ", ".join(f"{n}: {m.weights}" for n, m in scene.measurements.items() if m.weights)
            raise SceneError(f"weights files ({named}): this Blender ({bpy.app.version_string.split()[0]}) has no "
                             f"OpenImageIO module to read them ({checks.module_fix('OpenImageIO')}), or clear "
                             f"the cameras' Weights setting") from None
        for name, src in weight_sources.items():
            sources[name]["weights"] = src
        bayer = {n: m.bayer for n, m in scene.measurements.items() if m.bayer and n in images}
        # the images are upright already (import turned them); the Bayer sites are the files'
        orientations = {n: m.orientation for n, m in scene.measurements.items() if n in images}
        meas = prepare(scene, images, weights, bayer, sources=sources, orientations=orientations)
        backend, device = jobs.backend_args(bl_scene)
        # the validated measurements go on whole: their weights already hold the noise model's
        return cls(scene, meas, None, backend, device, jobs.output_dir(bl_scene) / "reconstruction").bind(bl_scene)

    def work(self):
        from ...backend.files.outputs import open_output_set, write_reconstruction
        from ...backend.solver import reconstruct
        # the folder is checked (writable, not in use) before the work; the files replace its
        # old set as a whole (backend/files/output_set.py)
        # OpenCL reconstructs with the backend's automatic choice per camera: matrix-free or the
        # assembled matrix (cached on disk), whichever its estimates favour; the reports say which
        backend = "auto" if self.backend == "opencl" else self.backend
        with open_output_set(self.out_dir) as outset:
            result = reconstruct(self.scene, self.images, weights=self.weights,
                                 settings=self.scene.reconstruction, backend=backend, device=self.device,
                                 progress=self.progress)
            self.written = write_reconstruction(self.scene, result, outset)
            outset.commit()
        self.reports += [("WARNING", w) for w in result.info.get("warnings", [])]
        self.reports += [("INFO", f"camera {name}: {choice['reason']}")
                         for name, choice in (result.info.get("operators") or {}).items() if choice]
        if self.written["plots_note"]:          # no matplotlib (no Blender bundles it): no plots
            self.reports.append(("INFO", "report.json written; cost.png and mip.png skipped: this Blender's Python "
                                         f"has no matplotlib ({checks.module_fix('matplotlib')})"))
        if self.written["vdb_note"]:
            self.reports.append(("WARNING", self.written["vdb_note"]))
        return result

    @property
    def vdb_path(self) -> Path:
        return self.out_dir / "recon.vdb"

    def apply(self, context):
        vol = np.asarray(self.result.volume)
        if not self.vdb_path.is_file():
            why = self.written["vdb_note"] if getattr(self, "written", None) else None
            raise RuntimeError(f"no {self.vdb_path} was written ({why or 'see the console'}); the volume is "
                               f"{self.out_dir / 'recon.npy'}")
        grid = self.scene.volume
        vol_ob = results.load_volume(context.scene, self.vdb_path, float(vol.max()), grid.extent, volume=vol,
                                     voxel_size_mm=grid.voxel_size)
        if context.scene.flametomo.render_camera == "FRAME":      # F12 shows the flame
            context.scene.camera = results.frame_flame(context.scene, vol_ob, vol, grid)
        n = getattr(self.result, "iterations_done", None)
        what = "cancelled, kept the last iterate" if self.state == "cancelled" else "finished"
        self.reports.append(("INFO", f"reconstruction {what}" + (f" after {n} iteration(s)" if n is not None else "")
                             + f"; files in {paths.describe(self.out_dir)}"))


# -- the operators -------------------------------------------------------------------------------

class FLAMETOMO_OT_simulate(JobOperator, bpy.types.Operator):
    """Simulate every camera's image of the phantom: float images <camera>.sim in the Image Editor,
    EXR and PNG files in the output folder"""
    bl_idname = "flametomo.simulate"
    bl_label = "Simulate Images"
    bl_options = {"REGISTER", "UNDO"}           # images, objects, materials: one undo step

    def make_job(self, context):
        return SimulateJob.from_blender(context.scene)


class FLAMETOMO_OT_reconstruct(JobOperator, bpy.types.Operator):
    """Reconstruct the volume from the cameras' images (measured or simulated) in the background;
    Esc or Cancel stops and keeps the last iterate"""
    bl_idname = "flametomo.reconstruct"
    bl_label = "Reconstruct"
    bl_options = {"REGISTER", "UNDO"}           # images, objects, materials: one undo step

    def make_job(self, context):
        return ReconstructJob.from_blender(context.scene)


class FLAMETOMO_OT_cancel_job(bpy.types.Operator):
    """Stop the running job after its current step (a reconstruction keeps its last iterate)"""
    bl_idname = "flametomo.cancel_job"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        job = jobs.running()
        if job is None:
            jobs.poll_message(cls, "no job is running")
            return False
        if job.progress.cancelled:
            jobs.poll_message(cls, f"{job.title} is stopping already: it ends after its current step")
            return False
        return True

    def execute(self, context):
        jobs.active().cancel()
        return {"FINISHED"}


def _read_with_blender(path, channel=None, colour_default=None):
    """(rows, cols) float32 through Blender's image reader (no OpenImageIO module, as in
    Blender 4.2/4.3), as raw data (no colour transform); integer formats come normalized to
    0..1 (OpenImageIO keeps stored units).  A colour image gives the channel asked for
    ("R", "G", "B" or 0-2, else ``colour_default``), as ``io.read_image`` does; None when
    Blender cannot read the file, a ``FileFormatError`` when the channel is missing."""
    from ...backend.files.io import FileFormatError
    try:
        img = bpy.data.images.load(str(path), check_existing=False)
    except RuntimeError:
        return None
    try:
        img.colorspace_settings.is_data = True
        cols, rows = img.size
        ch = img.channels
        buf = np.empty(rows * cols * ch, dtype=np.float32)
        img.pixels.foreach_get(buf)
        rgb = buf.reshape(rows, cols, ch)[::-1, :, :min(3, ch)]
    finally:
        bpy.data.images.remove(img)
    if rgb.shape[2] == 1 or all(np.array_equal(rgb[..., 0], rgb[..., i]) for i in range(1, rgb.shape[2])):
        return np.ascontiguousarray(rgb[..., 0])           # grey
    pick = colour_default if channel is None else channel
    index = {"R": 0, "G": 1, "B": 2}.get(str(pick).upper(), pick) if pick is not None else None
    if not isinstance(index, int) or not 0 <= index < rgb.shape[2]:
        raise FileFormatError(f"{path}: {rgb.shape[2]} colour channels and no channel chosen: set the camera's "
                              f"Channel (R, G or B) or Bayer setting, or save a one-channel image")
    return np.ascontiguousarray(rgb[..., index])


class FLAMETOMO_OT_import_images(Locked, bpy.types.Operator, ImportHelper):
    """Import measured camera images (EXR, TIFF, PNG): files named after a camera go to that camera,
    or pick the camera; with no file chosen, the images named in the cameras' measurement settings"""
    bl_idname = "flametomo.import_images"
    bl_label = "Import Camera Images"
    bl_options = {"REGISTER", "UNDO"}

    uses = "its images"

    filter_glob: StringProperty(default="*.exr;*.tif;*.tiff;*.png", options={"HIDDEN"},
                                description="Files the browser shows")
    files: CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"},
                              description="The image files chosen")
    directory: StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"},
                              description="The folder of the files chosen")
    camera: StringProperty(name="Camera", default="",
                           description="Camera the (single) file belongs to; empty: match file names")

    def _paths(self):
        if self.files and any(f.name for f in self.files):
            return [Path(self.directory) / f.name for f in self.files if f.name]
        if self.filepath and os.path.isfile(self.filepath):
            return [Path(self.filepath)]
        return []

    def execute(self, context):
        from ...backend.files.io import FileFormatError
        from ...backend.measurements.image_files import read_channels, read_counts, to_upright
        from ...backend.scene import schema
        scene = context.scene
        cams = {sync.model_name(ob): ob for ob in sync.camera_objects(scene)}
        if not cams:
            self.report({"ERROR"}, "no cameras: add or import the set-up first")
            return {"CANCELLED"}
        files = self._paths()
        pairs = []
        if not files:                                   # the scene's [camera.measurement].image files
            base = sync.base_dir(scene)
            for name, ob in cams.items():
                p = ob.flametomo.camera.measurement_image
                if p:
                    pairs.append((name, Path(paths.absolute(p, base)), False))
            if not pairs:
                self.report({"ERROR"}, "no files chosen and no camera names a measured image")
                return {"CANCELLED"}
        elif self.camera:
            if self.camera not in cams or len(files) != 1:
                self.report({"ERROR"}, f"camera {self.camera!r} needs exactly one file; cameras: {list(cams)}")
                return {"CANCELLED"}
            pairs.append((self.camera, files[0], True))
        else:
            for p in files:
                stem = p.name.split(".")[0]
                if stem not in cams:
                    self.report({"WARNING"}, f"{p.name}: no camera named {stem!r} (cameras: {list(cams)})")
                    continue
                pairs.append((stem, p, True))
        loaded = []
        for name, path, remember in pairs:
            ob = cams[name]
            c = ob.flametomo.camera
            try:
                measurement = schema.parse_camera(sync.camera_dict(ob, scene), 0)[1]
                arr = read_counts(path, measurement)       # in sensor counts (bit_depth)
            except SceneError as e:
                self.report({"ERROR"}, str(e))
                return {"CANCELLED"}
            except FileFormatError as e:
                if "OpenImageIO" not in str(e):
                    self.report({"ERROR"}, str(e))
                    return {"CANCELLED"}
                try:                                # no OpenImageIO module: Blender's own reader
                    arr = _read_with_blender(path, **read_channels(measurement))
                except FileFormatError as e2:
                    self.report({"ERROR"}, str(e2))
                    return {"CANCELLED"}
                if arr is None:
                    self.report({"ERROR"}, f"{path}: Blender cannot read this image")
                    return {"CANCELLED"}
            arr = to_upright(arr, measurement.orientation)      # the file as the camera is mounted
            if arr.shape != (c.pixels[1], c.pixels[0]):
                self.report({"ERROR"}, f"{path.name}: {arr.shape[0]} rows × {arr.shape[1]} columns "
                                       f"({measurement.orientation}), but camera "
                                       f"{name!r} has {c.pixels[1]} rows × {c.pixels[0]} columns")
                return {"CANCELLED"}
            c.image = results.array_to_image(f"{name}.measured", arr, path)
            if remember:
                c.measurement_image = paths.stored(path)
            loaded.append(name)
        if not loaded:
            return {"CANCELLED"}
        self.report({"INFO"}, f"imported images for {', '.join(loaded)}")
        return {"FINISHED"}


class FLAMETOMO_OT_keep_results(bpy.types.Operator):
    """Copy the reconstruction's files into the output folder (beside the .blend) and read
    them from there (results made before the .blend was saved live in a temporary folder)"""
    bl_idname = "flametomo.keep_results"
    bl_label = "Keep Results"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if jobs.refuse_while_running(cls, "the output folder"):
            return False
        obs = results.result_objects(context.scene, "RESULT")
        if not obs:
            jobs.poll_message(cls, "no finished reconstruction to keep: Reconstruct first")
            return False
        here = paths.output_dir(context.scene) / "reconstruction"
        if results.result_file(obs[0]).parent == here:
            jobs.poll_message(cls, f"the reconstruction's files are in the output folder already "
                                   f"({paths.describe(here)})")
            return False
        return True

    def execute(self, context):
        from ...backend.files.io import FileFormatError
        try:
            folder = results.keep_results(context.scene)
        except (RuntimeError, FileFormatError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"the reconstruction's files are now read from {paths.describe(folder)}")
        return {"FINISHED"}


class FLAMETOMO_OT_check_opencl(Locked, bpy.types.Operator):
    """Look for OpenCL devices again (after installing a driver)"""
    bl_idname = "flametomo.check_opencl"
    bl_label = "Check OpenCL"
    uses = "the compute device"

    def execute(self, context):
        ok, text = checks.opencl_status(refresh=True)
        self.report({"INFO" if ok else "WARNING"}, text)
        return {"FINISHED"}


class FLAMETOMO_OT_view_image(bpy.types.Operator):
    """Show a camera's image in an Image Editor"""
    bl_idname = "flametomo.view_image"
    bl_label = "View Image"

    image: StringProperty(name="Image", description="The image (its name in the file) to show")

    @classmethod
    def poll(cls, context):
        if not len(bpy.data.images):
            jobs.poll_message(cls, "no images yet: Simulate, Preview or Import Camera Images first")
            return False
        return True

    def execute(self, context):
        img = bpy.data.images.get(self.image)
        if img is None:
            self.report({"ERROR"}, f"no image {self.image!r}")
            return {"CANCELLED"}
        for window in context.window_manager.windows:
            for area in window.screen.areas:
                if area.type == "IMAGE_EDITOR":
                    area.spaces.active.image = img
                    return {"FINISHED"}
        bpy.ops.wm.window_new()
        area = context.window_manager.windows[-1].screen.areas[0]
        area.type = "IMAGE_EDITOR"
        area.spaces.active.image = img
        return {"FINISHED"}
