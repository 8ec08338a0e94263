"""*Calibrate Cameras*: a thin face over ``backend.calibration`` (docs/calibration.md). It reads
the set-up as a scene, lets the backend find the board's corners and the poses, then moves the
camera objects (and, with intrinsics, their detector distance and offset) in one undo step and
shows the board as a checkered plane where the target file puts it.

*Calibrate from White Image*: a thin face over ``backend.calibration.microlens``
(docs/calibration.md) for one plenoptic camera: the array's fitted settings and the weights
image in one undo step, and the white image with the fitted centres as an image datablock
(packed into the .blend)."""
from __future__ import annotations

import importlib.util
import sys

import bpy
from bpy.props import BoolProperty, FloatProperty, StringProperty
from mathutils import Matrix, Vector

from ...backend.scene import schema
from ...backend.scene.scene import SceneError
from .. import drawing, jobs, paths, sync
from ..units import to_units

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
    me.materials.append(drawing.material("Calibration Target White", (0.9, 0.9, 0.9)))
    me.materials.append(drawing.material("Calibration Target Black", (0.02, 0.02, 0.02)))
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

    @classmethod
    def poll(cls, context):
        return not jobs.refuse_while_running(cls, "its set-up (the cameras this moves)")

    def execute(self, context):
        from ...backend.calibration.poses import calibrate_cameras
        from ...backend.calibration.target import load_target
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
        for w in cal.warnings():                  # an uncertain pose, the volume partly out of view
            self.report({"WARNING"}, w)
        worst = max((c.reprojection_rms for c in cal.cameras.values()), default=0.0)
        self.report({"INFO"}, f"calibrated {len(cal.cameras)} camera(s), reprojection rms at most {worst:.3f} px"
                    + (f"; left as they were: {', '.join(cal.skipped)}" if cal.skipped else ""))
        return {"FINISHED"}

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)


#: what the white-image calibration needs beyond the extension's own dependencies (the bpy 5.2
#: extension ships without SciPy)
WHITE_MODULES = ("scipy",)
WHITE_FIX = (f"install it into this Blender's Python: {sys.executable} -m pip install scipy; or run `flame-tomography "
             f"calibrate WHITE --scene SCENE --camera NAME --out OUT.toml` outside Blender and import OUT.toml")
#: the camera's settings a white-image calibration changes (docs/calibration.md)
WHITE_KEYS = {"microlens_array": ("distance_from_lens", "pitch", "rotation", "offset", "focal_lengths"),
              "detector": ("offset",)}


def white_calibration_missing() -> str | None:
    """Why *Calibrate from White Image* cannot run in this Blender (a module it lacks), else None."""
    missing = [m for m in WHITE_MODULES if importlib.util.find_spec(m) is None]
    if missing:
        return f"Calibrate from White Image needs {', '.join(missing)}, which this Blender's Python lacks: {WHITE_FIX}"
    return None


def white_picture(name: str, rgb, stored_path: str):
    """The picture (rows, cols, 3 uint8, top row first) as the image datablock ``name``,
    packed into the .blend (it survives a moved folder) and named after ``stored_path``."""
    import numpy as np
    rows, cols = rgb.shape[:2]
    img = bpy.data.images.get(name)
    if img is not None and tuple(img.size) != (cols, rows):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(name, cols, rows, alpha=False)
    rgba = np.ones((rows, cols, 4), np.float32)
    rgba[:, :, :3] = np.asarray(rgb, np.float32)[::-1] / 255.0       # Blender's rows run bottom-up
    img.pixels.foreach_set(rgba.ravel())
    img.filepath_raw = stored_path
    img.file_format = "PNG"
    img.pack()
    img.use_fake_user = True            # kept in the .blend though nothing displays it yet
    return img


class FLAMETOMO_OT_calibrate_white(bpy.types.Operator):
    """The plenoptic camera's microlens array (pitch, rotation, offset, the main lens's axis) from a white image
    (a uniform diffuser over the main lens), with a target image also its distance from the main lens; shows the
    white image with the fitted microimage centres"""
    bl_idname = "flametomo.calibrate_white"
    bl_label = "Calibrate from White Image"
    bl_options = {"REGISTER", "UNDO"}           # the array's settings and the weights: one undo step

    camera: StringProperty(name="Camera", description="The plenoptic camera object to calibrate")
    filepath: StringProperty(name="White Image", subtype="FILE_PATH",
                             description="The white image: a uniform diffuser filling the main lens, raw "
                                         "(TIFF/PNG/EXR)")
    dark: StringProperty(name="Dark Frame", subtype="FILE_PATH",
                         description="Optional dark frame (same exposure, lens capped); empty: the camera's dark "
                                     "frame or dark level")
    target: StringProperty(name="Target Image", subtype="FILE_PATH",
                           description="Optional image of a textured plane perpendicular to the axis at the Target "
                                       "distance: calibrates the main lens-array distance and the focal-length types")
    target_distance: FloatProperty(name="Target Distance", min=0.0, default=0.0, precision=2,
                                   description="The target plane's distance in front of the main lens (mm); 0: no "
                                               "target")
    filter_glob: StringProperty(default="*.tif;*.tiff;*.png;*.exr", options={"HIDDEN"},
                                description="Files the browser shows")

    @classmethod
    def description(cls, context, properties):
        return white_calibration_missing() or cls.__doc__

    @classmethod
    def poll(cls, context):
        return not jobs.refuse_while_running(cls, "its set-up (the camera settings this changes)")

    def execute(self, context):
        scene = context.scene
        missing = white_calibration_missing()
        ob = bpy.data.objects.get(self.camera) if self.camera else sync.camera_for(context.active_object)
        try:
            if missing:
                raise SceneError(missing)
            if ob is None or ob.flametomo.role != "CAMERA":
                raise SceneError("Calibrate from White Image: choose a plenoptic camera (none given)")
            name = sync.model_name(ob)
            if not self.filepath:
                raise SceneError(f"camera {name!r}: no white image given; choose the white image file")
            white = paths.absolute(self.filepath)
            dark = paths.absolute(self.dark) if self.dark else None
            target = paths.absolute(self.target) if self.target else None
            from ...backend.calibration.microlens import calibrate_white
            from ...backend.files.io import write_image, write_json
            from ...backend.files.output_set import OutputSet
            folder = paths.output_dir(scene) / "calibration"
            weights = folder / f"{name}_weights.exr"
            # the camera's two files as one set (backend/files/output_set.py), the folder checked before the work
            outset = OutputSet(folder, {weights.name, f"{name}_report.json"}).open()
            try:
                cal = calibrate_white(sync.scene_from_blender(scene), name, white, dark=dark, target=target,
                                      target_distance=self.target_distance if target else None)
                report = cal.report()
                report.pop("_unused_rc", None)
                outset.write(weights.name, lambda p: write_image(p, cal.weights))
                outset.write(f"{name}_report.json", lambda p: write_json(p, report))
                outset.commit()
            finally:
                outset.close()
        except (SceneError, OSError, ValueError) as e:   # the backend's messages: one line each
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        new = cal.scene.camera(name)
        kind = type(new)
        d = schema.camera_dict(new)
        flds = [f for f in schema.camera_fields(kind) if f.key in WHITE_KEYS.get(f.table, ())]
        c = ob.flametomo.camera
        with sync.suspended():
            sync.apply_values(c, flds, d, kind)
            for key, path in (("weights", weights), ("white", white), ("dark", dark)):
                if path is not None:
                    setattr(c, schema.prop_name(schema.field_at("camera", "measurement", key)), paths.stored(str(path)))
        sync.sync_camera(ob, scene)
        img = white_picture(f"{name}.white", cal.picture(), paths.stored(str(folder / f"{name}_white.png")))
        for area in context.screen.areas if context.screen else ():
            if area.type == "IMAGE_EDITOR":
                area.spaces.active.image = img
        m = new.microlens_array
        rms = (report.get("residual_px") or {}).get("rms", float("nan"))
        self.report({"INFO"}, f"{name}: pitch {m.lattice_pitch:.6g} mm, rotation {m.rotation:.4f}°, offset "
                    f"({m.offset[0] * 1000:.2f}, {m.offset[1] * 1000:.2f}) µm, distance {m.distance_from_lens:.5g} mm "
                    f"from {len(cal.centres)} microimages, residual {rms:.3f} px rms; picture: image {img.name!r}")
        return {"FINISHED"}

    def invoke(self, context, event):
        missing = white_calibration_missing()
        if missing:
            self.report({"ERROR"}, missing)
            return {"CANCELLED"}
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

