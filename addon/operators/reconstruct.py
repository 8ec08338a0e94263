"""Operators of images and reconstructions: simulate, import measured images, view them,
reconstruct, cancel the running job, keep the results, probe OpenCL again."""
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


class FLAMETOMO_OT_simulate(JobOperator, bpy.types.Operator):
    """Simulate every camera's image of the phantom: float images <camera>.sim in the Image Editor,
    EXR and PNG files in the output folder"""
    bl_idname = "flametomo.simulate"
    bl_label = "Simulate Images"
    bl_options = {"REGISTER", "UNDO"}           # images, objects, materials: one undo step

    def make_job(self, context):
        return jobs.SimulateJob.from_blender(context.scene)


class FLAMETOMO_OT_reconstruct(JobOperator, bpy.types.Operator):
    """Reconstruct the volume from the cameras' images (measured or simulated) in the background;
    Esc or Cancel stops and keeps the last iterate"""
    bl_idname = "flametomo.reconstruct"
    bl_label = "Reconstruct"
    bl_options = {"REGISTER", "UNDO"}           # images, objects, materials: one undo step

    def make_job(self, context):
        return jobs.ReconstructJob.from_blender(context.scene)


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
