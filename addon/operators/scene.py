"""Operators of the set-up: add cameras and the volume, load a sample, import and export
scene files, re-sync the drawings, render through a model camera."""
from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ...backend.scene import schema
from ...backend.scene.scene import Scene, SceneError
from .. import jobs, paths, sync
from ..schema_values import CAMERA_KIND_ITEMS, kind_class
from ..units import mm_per_unit, tidy
from .job_operator import Locked


class AddOperator:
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


class FLAMETOMO_OT_add_camera(AddOperator, bpy.types.Operator):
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


class FLAMETOMO_OT_add_volume(AddOperator, bpy.types.Operator):
    """Add the voxel volume: a box of shape × voxel size at the origin, with the phantom choice"""
    bl_idname = "flametomo.add_volume"
    bl_label = "Add Volume"
    bl_options = {"REGISTER", "UNDO"}

    def add(self, context):
        existing = sync.volume_object(context.scene)
        if existing is not None:
            self.report({"WARNING"}, f"the scene already has a volume ({existing.name}); only one is used")
        return sync.new_volume(context.scene)


class FLAMETOMO_OT_add_occluder(AddOperator, bpy.types.Operator):
    """Add an occluder plane in front of the active camera (a port, a window frame, a mesh, a bluff
    body), parented to it: a rectangular opening over the whole view, halfway to the volume"""
    bl_idname = "flametomo.add_occluder"
    bl_label = "Add Occluder"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        cam = sync.camera_for(context.active_object)
        if cam is None or not schema.applies(schema.OCCLUDER, kind_class(cam.flametomo.camera)):
            jobs.poll_message(cls, "select a camera first")
            return False
        return True

    def add(self, context):
        scene = context.scene
        cam_ob = sync.camera_for(context.active_object)
        camera = Scene.from_dict(sync.scene_dict(scene), base_dir=sync.base_dir(scene)).camera(sync.model_name(cam_ob))
        vol = sync.volume_object(scene)
        target = np.array(vol.matrix_world.translation) * mm_per_unit(scene) if vol is not None else np.zeros(3)
        distance = 0.5 * float(np.linalg.norm(target - np.asarray(camera.position)))
        # the view's half extents at that distance, plus the lens: the whole cone of light passes
        half = [h * distance / camera.image_plane_distance + camera.lens_radius for h in camera.image_plane_half_size]
        table = {"distance": tidy(distance), "shape": "rectangle", "size": [tidy(2.2 * h) for h in half]}
        n = len(sync.occluder_objects(scene, cam_ob))
        return sync.new_occluder(scene, cam_ob, table, f"{cam_ob.name}.occluder.{n:02d}")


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


class FLAMETOMO_OT_load_sample_scene(Locked, bpy.types.Operator):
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


class FLAMETOMO_OT_import_scene(Locked, bpy.types.Operator, ImportHelper):
    """Build the cameras and the volume of a scene file (TOML, millimetres)"""
    bl_idname = "flametomo.import_scene"
    bl_label = "Import Scene File"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".toml"
    filter_glob: StringProperty(default="*.toml", options={"HIDDEN"}, description="Files the browser shows")
    replace: BoolProperty(name="Replace", default=True, description="Remove the current cameras and volume first")

    def execute(self, context):
        return _load(self, context, self.filepath, self.replace)


class FLAMETOMO_OT_export_scene(Locked, bpy.types.Operator, ExportHelper):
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


class FLAMETOMO_OT_sync(Locked, bpy.types.Operator):
    """Re-sync the Blender cameras, microlens arrays and the volume box with the model
    (after changing the unit scale)"""
    bl_idname = "flametomo.sync"
    bl_label = "Sync"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        sync.sync_all(context.scene)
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
