"""*Calibrate Cameras*: a thin face over ``backend.calibration`` (README, "Calibrating the
cameras").  It reads the set-up as a scene, lets the backend find the board's corners and
the poses, then moves the camera objects (and, with intrinsics, their detector distance and
offset) in one undo step and shows the board as a checkered plane where the target file
puts it."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, StringProperty
from mathutils import Matrix, Vector

from ..backend import schema
from ..backend.scene import SceneError
from . import sync
from .units import to_units

TARGET_OBJECT = "Calibration Target"
#: the intrinsic keys a calibration may change, besides the pose
INTRINSIC_KEYS = ("distance", "offset")


def target_object(scene, target):
    """The board as a plane of ``nx x ny`` square faces (dark where ``i + j`` is even, as
    ``Target.square_is_dark``) placed by the target's centre and axes; replaces an earlier one."""
    old = bpy.data.objects.get(TARGET_OBJECT)
    if old is not None:
        bpy.data.objects.remove(old, do_unlink=True)
    nx, ny = target.squares
    s = target.square_size
    verts, faces, dark = [], [], []
    for j in range(ny + 1):
        for i in range(nx + 1):
            verts.append(tuple(to_units(scene, [(i - nx / 2) * s, (j - ny / 2) * s, 0.0])))
    for j in range(ny):
        for i in range(nx):
            a = j * (nx + 1) + i
            faces.append((a, a + 1, a + nx + 2, a + nx + 1))
            dark.append(bool(target.square_is_dark(i, j)))
    me = bpy.data.meshes.new(TARGET_OBJECT)
    me.from_pydata(verts, [], faces)
    me.materials.append(sync._material("Calibration Target White", (0.9, 0.9, 0.9)))
    me.materials.append(sync._material("Calibration Target Black", (0.02, 0.02, 0.02)))
    for poly, d in zip(me.polygons, dark):
        poly.material_index = 1 if d else 0
    me.update()
    ob = bpy.data.objects.new(TARGET_OBJECT, me)
    sync.setup_collection(scene).objects.link(ob)
    m = Matrix.Identity(4)
    for r in range(3):
        m[r][0], m[r][1], m[r][2] = target.x_axis[r], target.y_axis[r], float(target.normal[r])
    m.translation = Vector(to_units(scene, list(target.center)))
    ob.matrix_world = m
    return ob


class FLAMETOMO_OT_calibrate_cameras(bpy.types.Operator):
    """Each single-lens camera's pose (and with Intrinsics its detector distance and offset) from images of a
    checkerboard or ChArUco target; shows the target in the scene"""
    bl_idname = "flametomo.calibrate_cameras"
    bl_label = "Calibrate Cameras"
    bl_options = {"REGISTER", "UNDO"}           # every camera and the target: one undo step

    target: StringProperty(name="Target File", subtype="FILE_PATH", description="The target's TOML file")
    images: StringProperty(name="Images", subtype="DIR_PATH",
                           description="Folder of <camera>.png|tif|exr showing the target in the pose of [target]")
    intrinsics: BoolProperty(name="Intrinsics", default=False,
                             description="Also the detector distance and offset, from every pose of the target")

    def execute(self, context):
        from ..backend.calibration import calibrate_cameras, load_target
        scene = context.scene
        try:
            sc = sync.scene_from_blender(scene)
            target = load_target(bpy.path.abspath(self.target))
            settings = scene.flametomo       # a plenoptic camera's refocused image is the model's adjoint
            cal = calibrate_cameras(sc, bpy.path.abspath(self.images), target, intrinsics=self.intrinsics,
                                    backend=settings.backend, device=settings.device or None)
        except (SceneError, OSError, RuntimeError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        objects = {sync.model_name(ob): ob for ob in sync.camera_objects(scene)}
        for name, c in cal.cameras.items():
            ob, new = objects[name], c.calibrated
            with sync.suspended():
                sync.set_pose(ob, scene, new.position, new.look_at, new.up)
                if c.intrinsics is not None:
                    kind = type(new)
                    flds = [f for f in schema.camera_fields(kind) if f.table == "detector" and f.key in INTRINSIC_KEYS]
                    sync.apply_values(ob.flametomo.camera, flds, schema.camera_dict(new), kind)
            sync.sync_camera(ob, scene)
        target_object(scene, target)
        worst = max((c.reprojection_rms for c in cal.cameras.values()), default=0.0)
        self.report({"INFO"}, f"calibrated {len(cal.cameras)} camera(s), reprojection rms at most {worst:.3f} px"
                    + (f"; left as they were: {', '.join(cal.skipped)}" if cal.skipped else ""))
        return {"FINISHED"}

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)


CLASSES = (FLAMETOMO_OT_calibrate_cameras,)
