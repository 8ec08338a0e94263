"""Operators: build the set-up, exchange scene files, simulate, import images, reconstruct."""
from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty, CollectionProperty, EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..backend.scene.scene import Scene, SceneError
from . import checks, jobs, paths, results, sync
from .props import CAMERA_KIND_ITEMS, kind_class


def _report_all(op, reports):
    for level, text in reports:
        op.report({level}, text)


def _redraw(context):
    wm = context.window_manager
    for window in wm.windows:
        for area in window.screen.areas:
            if area.type in ("VIEW_3D", "STATUSBAR", "IMAGE_EDITOR"):
                area.tag_redraw()


class _Locked:
    """``poll`` refuses while a job runs that uses what the operator changes (``uses``), with
    the reason in the tooltip, as Blender greys out what would change a render in progress."""

    uses = "its set-up (cameras, volume, scene file)"

    @classmethod
    def poll(cls, context):
        return not jobs.refuse_while_running(cls, cls.uses)


class _AddOperator:
    """Adds objects to the set-up's collection and selects them: in Object Mode (an Edit Mode
    is left first, as Blender's Add menu does), and only while that collection is in the view
    layer (a new object there could not be selected); not while a job runs."""

    @classmethod
    def poll(cls, context):
        if jobs.refuse_while_running(cls, "its set-up (cameras, volume, scene file)"):
            return False
        mode = context.mode
        if mode != "OBJECT" and not mode.startswith("EDIT"):
            jobs.poll_message(cls, f"switch to Object Mode first (now {mode.replace('_', ' ').title()})")
            return False
        why = sync.collection_unusable(context.view_layer, sync.COLLECTION)
        if why:
            jobs.poll_message(cls, why[0].upper() + why[1:])
            return False
        return True

    def execute(self, context):
        sync.leave_edit_mode(context)
        try:
            with sync.all_or_nothing():
                ob = self.add(context)
                sync.select_only(context, ob)
                sync.setup_token(context.scene)     # made with the set-up: in its undo step
        except (SceneError, ValueError, RuntimeError) as e:
            self.report({"ERROR"}, f"{self.bl_label}: {e}; nothing was added")
            return {"CANCELLED"}
        return {"FINISHED"}


class FLAMETOMO_OT_add_camera(_AddOperator, bpy.types.Operator):
    """Add a model camera (single lens or plenoptic) aimed at the volume"""
    bl_idname = "flametomo.add_camera"
    bl_label = "Add Camera"
    bl_options = {"REGISTER", "UNDO"}

    kind: EnumProperty(name="Kind", items=CAMERA_KIND_ITEMS, default=CAMERA_KIND_ITEMS[0][0],
                       description="The camera model: single lens or plenoptic (with a microlens array)")
    name: StringProperty(name="Name", default="", description="Object name (default: from the kind)")

    def add(self, context):
        scene = context.scene
        kind = kind_class(self.kind)
        position, look_at, up = sync.default_pose(scene, kind)
        ob = sync.new_camera(scene, self.name or None, kind)
        sync.set_pose(ob, scene, position, look_at, up)
        if scene.camera is None:
            scene.camera = ob
        return ob


class FLAMETOMO_OT_add_volume(_AddOperator, bpy.types.Operator):
    """Add the voxel volume: a box of shape × voxel size at the origin, with the phantom choice"""
    bl_idname = "flametomo.add_volume"
    bl_label = "Add Volume"
    bl_options = {"REGISTER", "UNDO"}

    def add(self, context):
        existing = sync.volume_object(context.scene)
        if existing is not None:
            self.report({"WARNING"}, f"the scene already has a volume ({existing.name}); only one is used")
        return sync.new_volume(context.scene)


def _sample_items():
    files = sorted(sync.SAMPLE_DIR.glob("*.toml")) if sync.SAMPLE_DIR.is_dir() else []
    return tuple((p.stem, p.stem.replace("_", " ").capitalize(), f"Build {p.name}") for p in files) \
        or (("NONE", "None", "No sample scenes found"),)


SAMPLE_ITEMS = _sample_items()


def default_cube(scene):
    """The General template's 2 m "Cube" (a mesh of 8 vertices, not part of the set-up) while
    it is shown and encloses the volume box, else None: it would hide the set-up in the
    viewport and, rendered, wall in every camera."""
    from mathutils import Vector
    vol = sync.volume_object(scene)
    if vol is None:
        return None
    centre = vol.matrix_world.translation
    for ob in scene.objects:
        if (ob.type != "MESH" or not ob.name.startswith("Cube") or ob.flametomo.role != "NONE"
                or len(ob.data.vertices) != 8 or (ob.hide_render and ob.hide_viewport)):
            continue
        corners = [ob.matrix_world @ Vector(c) for c in ob.bound_box]
        if all(min(c[i] for c in corners) < centre[i] < max(c[i] for c in corners) for i in range(3)):
            return ob
    return None


def _load(op, context, path, replace=True, sample=False):
    try:
        sc = Scene.load(path)
    except SceneError as e:
        op.report({"ERROR"}, str(e))
        return {"CANCELLED"}
    try:
        sync.build_scene(context.scene, sc, replace=replace)
    except (SceneError, ValueError, RuntimeError) as e:
        op.report({"ERROR"}, f"{Path(path).name}: the set-up could not be built ({e}); nothing was changed")
        return {"CANCELLED"}
    # a sample names no files: it is not the project's scene file, and the extension's
    # folder is no base for the project's relative names
    context.scene.flametomo.scene_file = "" if sample else paths.stored(path)
    if sample:
        context.scene.flametomo.base_dir = ""
    cams = sync.camera_objects(context.scene)
    if cams and (context.scene.camera is None or context.scene.camera.name not in context.scene.objects):
        context.scene.camera = cams[0]
    op.report({"INFO"}, f"loaded {Path(path).name}: {len(sc.cameras)} camera(s), volume "
                        f"{'×'.join(map(str, sc.volume.shape))}")
    cube = default_cube(context.scene)
    if cube is not None:
        cube.hide_viewport = cube.hide_render = True
        op.report({"INFO"}, f"hid the default {cube.name!r}: it enclosed the set-up (show it again in the Outliner)")
    return {"FINISHED"}


class FLAMETOMO_OT_load_sample_scene(_Locked, bpy.types.Operator):
    """Build one of the sample scenes shipped with the extension (replaces the current set-up)"""
    bl_idname = "flametomo.load_sample_scene"
    bl_label = "Load Sample Scene"
    bl_options = {"REGISTER", "UNDO"}

    name: EnumProperty(name="Sample", items=SAMPLE_ITEMS, description="The sample scene file to build")

    def execute(self, context):
        path = sync.SAMPLE_DIR / f"{self.name}.toml"
        if not path.is_file():
            self.report({"ERROR"}, f"no sample scene {self.name!r} in {sync.SAMPLE_DIR}")
            return {"CANCELLED"}
        return _load(self, context, path, sample=True)


class FLAMETOMO_OT_import_scene(_Locked, bpy.types.Operator, ImportHelper):
    """Build the cameras and the volume of a scene file (TOML, millimetres)"""
    bl_idname = "flametomo.import_scene"
    bl_label = "Import Scene File"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".toml"
    filter_glob: StringProperty(default="*.toml", options={"HIDDEN"}, description="Files the browser shows")
    replace: BoolProperty(name="Replace", default=True, description="Remove the current cameras and volume first")

    def execute(self, context):
        return _load(self, context, self.filepath, self.replace)


class FLAMETOMO_OT_export_scene(_Locked, bpy.types.Operator, ExportHelper):
    """Write the cameras, the volume and the reconstruction settings as a scene file (TOML, millimetres);
    it becomes the set-up's scene file"""
    bl_idname = "flametomo.export_scene"
    bl_label = "Export Scene File"
    bl_options = {"REGISTER", "UNDO"}           # the scene's Scene file setting: one undo step
    uses = "its scene file"

    filename_ext = ".toml"
    filter_glob: StringProperty(default="*.toml", options={"HIDDEN"}, description="Files the browser shows")

    def execute(self, context):
        path = Path(self.filepath)
        try:
            data = sync.scene_dict(context.scene, target_dir=str(path.parent.resolve()))
            sc = Scene.from_dict(data, base_dir=path.parent)
        except SceneError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        path.parent.mkdir(parents=True, exist_ok=True)
        sc.save(path)
        context.scene.flametomo.scene_file = paths.stored(path)
        self.report({"INFO"}, f"wrote {path}")
        return {"FINISHED"}


class _JobOperator:
    """Shared by simulate/reconstruct: ``execute`` runs synchronously (scripts, tests);
    ``invoke`` runs a worker thread polled by a modal timer, Esc cancels."""

    _timer = None
    _job = None

    @classmethod
    def poll(cls, context):
        return not jobs.refuse_while_running(cls, "the compute device (one job at a time)")

    def make_job(self, context):
        raise NotImplementedError

    def _make(self, context):
        try:
            job = self.make_job(context)
        except (SceneError, ValueError, RuntimeError, OSError) as e:
            self.report({"ERROR"}, str(e))
            return None
        return job if job.setup is not None else job.bind(context.scene)

    def execute(self, context):
        job = self._make(context)
        if job is None:
            return {"CANCELLED"}
        job.run()
        reports = job.finish(context)
        _report_all(self, reports)
        return {"CANCELLED"} if job.state in ("failed", "discarded") else {"FINISHED"}

    def invoke(self, context, event):
        job = self._make(context)
        if job is None:
            return {"CANCELLED"}
        try:
            job.start()
        except RuntimeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self._job = job
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        _redraw(context)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
            _redraw(context)
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        _redraw(context)
        if job.running:
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        self._timer = None
        _report_all(self, job.finish(context))
        _redraw(context)
        return {"CANCELLED"} if job.state in ("failed", "discarded") else {"FINISHED"}

    def cancel(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if self._job is not None:
            self._job.cancel()


class FLAMETOMO_OT_simulate(_JobOperator, bpy.types.Operator):
    """Simulate every camera's image of the phantom: float images <camera>.sim in the Image Editor,
    EXR and PNG files in the output folder"""
    bl_idname = "flametomo.simulate"
    bl_label = "Simulate Images"
    bl_options = {"REGISTER", "UNDO"}           # images, objects, materials: one undo step

    def make_job(self, context):
        return jobs.SimulateJob.from_blender(context.scene)


class FLAMETOMO_OT_reconstruct(_JobOperator, bpy.types.Operator):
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
    from ..backend.files.io import FileFormatError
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


class FLAMETOMO_OT_import_images(_Locked, bpy.types.Operator, ImportHelper):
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
        from ..backend.files.io import FileFormatError
        from ..backend.measurements.image_files import read_channels, read_counts, to_upright
        from ..backend.scene import schema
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
                    pairs.append((name, Path(sync._abspath(p, base)), False))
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
        from ..backend.files.io import FileFormatError
        try:
            folder = results.keep_results(context.scene)
        except (RuntimeError, FileFormatError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"the reconstruction's files are now read from {paths.describe(folder)}")
        return {"FINISHED"}


class FLAMETOMO_OT_render_through(bpy.types.Operator):
    """Render (F12) through this model camera: it becomes the scene camera and the render
    gets its sensor's aspect ratio"""
    bl_idname = "flametomo.render_through"
    bl_label = "Render Through This Camera"
    bl_options = {"REGISTER", "UNDO"}

    camera: StringProperty(name="Camera", description="The model camera (object name); empty: the active one")

    @classmethod
    def poll(cls, context):
        if not sync.camera_objects(context.scene):
            jobs.poll_message(cls, "no model camera in the scene: add a camera or load a set-up")
            return False
        return True

    def execute(self, context):
        ob = context.scene.objects.get(self.camera) if self.camera else sync.camera_for(context.active_object)
        if ob is None or ob.flametomo.role != "CAMERA":
            self.report({"ERROR"}, f"no model camera {self.camera!r}" if self.camera else "select a model camera")
            return {"CANCELLED"}
        scene = context.scene
        scene.camera = ob
        c = ob.flametomo.camera
        r = scene.render
        aspect = c.pixels[1] / c.pixels[0] * r.pixel_aspect_x / r.pixel_aspect_y
        r.resolution_y = max(1, round(r.resolution_x * aspect))
        scene.flametomo.render_camera = "KEEP"
        self.report({"INFO"}, f"F12 renders through {ob.name} ({r.resolution_x} × {r.resolution_y})")
        return {"FINISHED"}


class FLAMETOMO_OT_check_opencl(_Locked, bpy.types.Operator):
    """Look for OpenCL devices again (after installing a driver)"""
    bl_idname = "flametomo.check_opencl"
    bl_label = "Check OpenCL"
    uses = "the compute device"

    def execute(self, context):
        ok, text = checks.opencl_status(refresh=True)
        self.report({"INFO" if ok else "WARNING"}, text)
        return {"FINISHED"}


class FLAMETOMO_OT_sync(_Locked, bpy.types.Operator):
    """Re-sync the Blender cameras, microlens arrays and the volume box with the model
    (after changing the unit scale)"""
    bl_idname = "flametomo.sync"
    bl_label = "Sync"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        sync.sync_all(context.scene)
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


CLASSES = (FLAMETOMO_OT_add_camera, FLAMETOMO_OT_add_volume, FLAMETOMO_OT_load_sample_scene,
           FLAMETOMO_OT_import_scene, FLAMETOMO_OT_export_scene, FLAMETOMO_OT_simulate,
           FLAMETOMO_OT_reconstruct, FLAMETOMO_OT_cancel_job, FLAMETOMO_OT_import_images,
           FLAMETOMO_OT_check_opencl, FLAMETOMO_OT_sync, FLAMETOMO_OT_view_image, FLAMETOMO_OT_keep_results,
           FLAMETOMO_OT_render_through)
