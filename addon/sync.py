"""Blender objects <-> backend scenes.

* ``build_scene`` makes the objects of a ``Scene`` (cameras with their
  microlens arrays, the volume box); ``scene_dict``/``scene_from_blender``
  read them back in the scene-file schema, millimetres throughout.
* ``sync_camera``/``sync_volume`` keep each Blender camera's own settings and
  the drawings in step with the model's properties.

Poses: the model's camera frame is the Blender camera's local frame (local
-Z is the viewing direction, +Y up), so a camera's pose is its
``matrix_world``.  The ``look_at`` and ``up`` of the scene file are kept on the
camera and written back as long as the object still points the same way;
once the camera is moved or turned, they are recomputed from the object.
"""
from __future__ import annotations

import contextlib
import copy
import json
import math
import os
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector

from ..backend.cameras import MicrolensArray
from ..backend.rotation import look_at_rotation
from ..backend.scene import Scene, SceneError
from .units import mm_per_unit, tidy, to_units

COLLECTION = "Flame Tomography"
SAMPLE_DIR = Path(__file__).resolve().parent.parent / "sample_scenes"

# Colours of lenslets by focal length (cyclic), sensor.
LENSLET_COLOURS = ((0.95, 0.55, 0.10, 1.0), (0.15, 0.65, 0.95, 1.0), (0.55, 0.85, 0.20, 1.0),
                   (0.85, 0.25, 0.65, 1.0), (0.95, 0.90, 0.25, 1.0))
SENSOR_COLOUR = (0.08, 0.08, 0.09, 1.0)

_suspended = 0


@contextlib.contextmanager
def suspended():
    """Property updates do not re-sync objects inside this block (bulk edits)."""
    global _suspended
    _suspended += 1
    try:
        yield
    finally:
        _suspended -= 1


# -----------------------------------------------------------------------------
# Finding things

def ensure_collection(scene, name: str) -> bpy.types.Collection:
    """The collection ``name``, created and linked to the scene if needed."""
    coll = bpy.data.collections.get(name)
    if coll is None:
        coll = bpy.data.collections.new(name)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def setup_collection(scene) -> bpy.types.Collection:
    return ensure_collection(scene, COLLECTION)


def objects_with_role(scene, role) -> list:
    return [ob for ob in scene.objects if ob.flametomo.role == role]


def camera_objects(scene) -> list:
    return sorted(objects_with_role(scene, "CAMERA"), key=lambda ob: (ob.flametomo.camera.order, ob.name))


def volume_object(scene):
    vols = objects_with_role(scene, "VOLUME")
    return vols[0] if vols else None


def model_name(ob) -> str:
    """The camera's name in scene files and image names: the object name with
    characters other than letters, digits, '_' and '-' replaced by '_'."""
    return "".join(ch if (ch.isalnum() or ch in "_-") else "_" for ch in ob.name) or "camera"


def camera_for(ob):
    """The camera object an object belongs to (itself, or the parent of a microlens array)."""
    if ob is None:
        return None
    if ob.flametomo.role == "CAMERA":
        return ob
    if ob.flametomo.role == "MLA" and ob.parent is not None and ob.parent.flametomo.role == "CAMERA":
        return ob.parent
    return None


def mla_object(cam_ob):
    for child in cam_ob.children:
        if child.flametomo.role == "MLA":
            return child
    return None


def parse_focal_lengths(text: str):
    """The comma-separated focal lengths, or None when the text is not a list of positive numbers."""
    try:
        values = tuple(float(v) for v in text.replace(";", ",").split(",") if v.strip())
    except ValueError:
        return None
    if not values or any(not math.isfinite(v) or v <= 0 for v in values):
        return None
    return values


# -----------------------------------------------------------------------------
# Poses

def set_pose(ob, scene, position, look_at, up):
    """Place ``ob`` at ``position`` (mm) looking at ``look_at`` with ``up``: the model's
    camera frame becomes the object's local frame."""
    R = look_at_rotation(position, look_at, up)
    m = Matrix.Identity(4)
    for i in range(3):
        for j in range(3):
            m[i][j] = float(R[i, j])
    m.translation = Vector(to_units(scene, [float(v) for v in position]))
    ob.matrix_world = m
    cam = ob.flametomo.camera
    cam.look_at = [float(v) for v in look_at]
    cam.up = [float(v) for v in up]


def pose(ob, scene):
    """(position, look_at, up) in mm as lists, from the object's placement."""
    k = mm_per_unit(scene)
    mw = ob.matrix_world
    position = np.array([tidy(v * k) for v in mw.translation])
    R = np.array(mw.to_3x3().normalized())
    stored_look = np.array(ob.flametomo.camera.look_at, dtype=float)
    stored_up = np.array(ob.flametomo.camera.up, dtype=float)
    try:
        R_file = look_at_rotation(position, stored_look, stored_up)
    except ValueError:
        R_file = None
    if R_file is not None and np.allclose(R, R_file, atol=2e-5):
        look, up = stored_look, stored_up
    else:
        distance = float(np.linalg.norm(stored_look - position)) or 1000.0
        look = position - R[:, 2] * distance
        up = R[:, 1]
    return [float(v) for v in position], [tidy(v) for v in look], [tidy(v) for v in up]


# -----------------------------------------------------------------------------
# Reading the set-up as a scene file

def _abspath(path: str, base_dir) -> str:
    p = bpy.path.abspath(path) if path.startswith("//") else path
    if not os.path.isabs(p) and base_dir:
        p = os.path.join(base_dir, p)
    return os.path.normpath(p)


def _rebase(path: str, old_base, new_base) -> str:
    """A file name of the scene as it should appear in a scene file in ``new_base``."""
    if not path:
        return path
    if new_base is None and not path.startswith("//"):
        return path
    full = _abspath(path, old_base)
    if new_base is None:
        return full
    try:
        return os.path.relpath(full, new_base).replace(os.sep, "/")
    except ValueError:          # another drive (Windows)
        return full


def base_dir(scene) -> str:
    s = scene.flametomo.base_dir
    if s:
        return bpy.path.abspath(s)
    if bpy.data.filepath:
        return os.path.dirname(bpy.data.filepath)
    return os.getcwd()


# Scene-file keys the add-on reads and writes itself; anything else in an imported file
# (a newer schema) is kept as JSON and written back unchanged on export.
KNOWN_CAMERA = {"name": None, "kind": None, "position": None, "look_at": None, "up": None,
                "lens": {"focal_length", "radius"}, "detector": {"pixels", "pitch", "distance"},
                "microlens_array": {"distance_from_lens", "distance_to_detector", "radius", "focal_lengths",
                                    "pattern", "pitch"},
                "model": {"angular_basis", "angular_samples", "array_pitch", "rotation_oversample"},
                "measurement": {"image", "weights", "bayer"}}
KNOWN_SCENE = {"volume": {"shape", "voxel_size", "center"}, "phantom": {"kind", "file", "supersample"},
               "camera": None,
               "reconstruction": {"iterations", "beta", "l1", "potential", "delta", "subsets", "estimate_gains"}}


def unknown_keys(d: dict, known: dict) -> dict:
    """The parts of ``d`` (two levels deep) that ``known`` does not list."""
    out = {}
    for key, value in d.items():
        if key not in known:
            out[key] = copy.deepcopy(value)
        elif isinstance(known[key], set) and isinstance(value, dict):
            rest = {k: copy.deepcopy(v) for k, v in value.items() if k not in known[key]}
            if rest:
                out[key] = rest
    return out


def merge_unknown(d: dict, extra_json: str) -> dict:
    if not extra_json:
        return d
    try:
        extra = json.loads(extra_json)
    except ValueError:
        return d
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(d.get(key), dict):
            for k, v in value.items():
                d[key].setdefault(k, v)
        elif key not in d:
            d[key] = value
    return d


def camera_dict(ob, scene, target_dir=None) -> dict:
    c = ob.flametomo.camera
    position, look_at, up = pose(ob, scene)
    d = {"name": model_name(ob), "kind": c.kind.lower(), "position": position, "look_at": look_at, "up": up,
         "lens": {"focal_length": tidy(c.focal_length), "radius": tidy(c.lens_radius)},
         "detector": {"pixels": [int(v) for v in c.pixels], "pitch": tidy(c.pitch)}}
    if c.kind == "SINGLE_LENS":
        d["detector"]["distance"] = tidy(c.detector_distance)
    else:
        fl = parse_focal_lengths(c.mla_focal_lengths)
        if fl is None:
            raise SceneError(f"camera[{d['name']}].microlens_array.focal_lengths = {c.mla_focal_lengths!r}: "
                             f"expected comma-separated positive numbers")
        d["microlens_array"] = {"distance_from_lens": tidy(c.mla_distance_from_lens),
                                "distance_to_detector": tidy(c.mla_distance_to_detector),
                                "radius": tidy(c.mla_radius), "focal_lengths": [tidy(v) for v in fl],
                                "pattern": c.mla_pattern}
        if c.mla_pitch > 0:
            d["microlens_array"]["pitch"] = tidy(c.mla_pitch)
    d["model"] = {"angular_basis": c.angular_basis, "angular_samples": [int(v) for v in c.angular_samples]}
    if c.array_pitch > 0:
        d["model"]["array_pitch"] = tidy(c.array_pitch)
    d["model"]["rotation_oversample"] = int(c.rotation_oversample)
    meas = {}
    old = base_dir(scene)
    if c.measurement_image:
        meas["image"] = _rebase(c.measurement_image, old, target_dir)
    if c.measurement_weights:
        meas["weights"] = _rebase(c.measurement_weights, old, target_dir)
    if c.measurement_bayer != "NONE":
        meas["bayer"] = c.measurement_bayer
    if meas:
        d["measurement"] = meas
    return merge_unknown(d, c.extra)


def volume_dict(ob, scene, target_dir=None) -> tuple[dict, dict]:
    v = ob.flametomo.volume
    k = mm_per_unit(scene)
    vol = {"shape": [int(n) for n in v.shape], "voxel_size": [tidy(s) for s in v.voxel_size],
           "center": [tidy(c * k) for c in ob.matrix_world.translation]}
    if v.phantom == "FILE":
        ph = {"file": _rebase(v.phantom_file, base_dir(scene), target_dir)}
    else:
        ph = {"kind": v.phantom}
    ph["supersample"] = int(v.supersample)
    return vol, ph


def reconstruction_dict(scene) -> dict:
    s = scene.flametomo
    return {"iterations": int(s.iterations), "beta": tidy(s.beta), "l1": tidy(s.l1), "potential": s.potential,
            "delta": tidy(s.delta), "subsets": int(s.subsets), "estimate_gains": bool(s.estimate_gains)}


def scene_dict(scene, target_dir=None) -> dict:
    """The set-up in ``scene`` in the scene-file schema (mm).  ``target_dir``: file names
    are written relative to it (the folder of the file being exported)."""
    vol_ob = volume_object(scene)
    if vol_ob is None:
        raise SceneError("scene.volume: missing: add the voxel volume (Flame Tomography > Add Volume)")
    cams = camera_objects(scene)
    if not cams:
        raise SceneError("scene.camera: missing: add at least one camera (Flame Tomography > Add Camera)")
    vol, ph = volume_dict(vol_ob, scene, target_dir)
    d = {"volume": vol, "phantom": ph, "camera": [camera_dict(ob, scene, target_dir) for ob in cams],
         "reconstruction": reconstruction_dict(scene)}
    return merge_unknown(d, scene.flametomo.extra)


def scene_from_blender(scene) -> Scene:
    """A validated backend ``Scene`` of the set-up (raises ``SceneError``)."""
    return Scene.from_dict(scene_dict(scene), base_dir=base_dir(scene))


# -----------------------------------------------------------------------------
# Making objects

def _material(name, colour, alpha=1.0):
    mat = bpy.data.materials.get(name)
    if mat is None:
        mat = bpy.data.materials.new(name)
    mat.diffuse_color = (colour[0], colour[1], colour[2], alpha)
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    if mat.node_tree is not None:
        bsdf = next((n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = (colour[0], colour[1], colour[2], 1.0)
            bsdf.inputs["Alpha"].default_value = alpha
    return mat


def _unit_cube(name):
    me = bpy.data.meshes.new(name)
    v = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    me.from_pydata(v, [], faces)
    me.update()
    return me


def new_volume(scene, shape=(32, 32, 32), voxel_size=(3.125, 3.125, 3.125), center=(0.0, 0.0, 0.0),
               phantom="torch", phantom_file="", supersample=2, name="Volume"):
    ob = bpy.data.objects.new(name, _unit_cube(name))
    setup_collection(scene).objects.link(ob)
    ob.flametomo.role = "VOLUME"
    ob.display_type = "WIRE"
    ob.show_bounds = True
    ob.hide_render = True
    ob.lock_rotation = (True, True, True)
    ob.lock_scale = (True, True, True)
    with suspended():
        v = ob.flametomo.volume
        v.shape = [int(n) for n in shape]
        v.voxel_size = [float(s) for s in voxel_size]
        v.phantom = phantom if phantom else "FILE"
        v.phantom_file = phantom_file or ""
        v.supersample = int(supersample)
    ob.location = to_units(scene, [float(c) for c in center])
    sync_volume(ob, scene)
    return ob


def sync_volume(ob, scene):
    if _suspended or ob is None or ob.flametomo.role != "VOLUME":
        return
    v = ob.flametomo.volume
    extent = [n * s for n, s in zip(v.shape, v.voxel_size)]
    ob.rotation_euler = (0.0, 0.0, 0.0)
    ob.scale = to_units(scene, extent)


CAMERA_DEFAULTS = {
    "SINGLE_LENS": dict(focal_length=30.0, lens_radius=5.0, detector_distance=31.3, pixels=(128, 128),
                        pitch=0.02),
    "PLENOPTIC": dict(focal_length=105.0, lens_radius=4.5, pixels=(256, 256), pitch=0.02,
                      mla_distance_from_lens=112.0, mla_distance_to_detector=2.2, mla_radius=0.1,
                      mla_focal_lengths="2.8, 3.0, 3.2", mla_pattern="hex", mla_pitch=0.0),
}


def new_camera(scene, name, kind="SINGLE_LENS", settings=None):
    """A Blender camera object with the model's properties (defaults of ``kind``,
    overridden by ``settings``), synced."""
    data = bpy.data.cameras.new(name)
    ob = bpy.data.objects.new(name, data)
    setup_collection(scene).objects.link(ob)
    ob.flametomo.role = "CAMERA"
    ob.lock_scale = (True, True, True)
    c = ob.flametomo.camera
    with suspended():
        c.kind = kind
        for key, value in (CAMERA_DEFAULTS[kind] | (settings or {})).items():
            setattr(c, key, value)
        c.order = max((o.flametomo.camera.order for o in camera_objects(scene) if o != ob), default=-1) + 1
    sync_camera(ob, scene)
    return ob


def focus_distance_mm(c) -> float:
    """Object distance in focus on the detector (single lens) or on the microlens array
    (plenoptic), thin-lens equation; infinity when the image plane is at or inside f."""
    v = c.detector_distance if c.kind == "SINGLE_LENS" else c.mla_distance_from_lens
    f = c.focal_length
    return f * v / (v - f) if v > f else math.inf


def sync_camera(ob, scene):
    """The Blender camera's own settings and the microlens-array drawing from the model's."""
    if _suspended or ob is None or ob.flametomo.role != "CAMERA" or ob.type != "CAMERA":
        return
    c = ob.flametomo.camera
    cam = ob.data
    cam.type = "PERSP"
    cam.lens_unit = "MILLIMETERS"
    cam.lens = max(c.focal_length, 1.0)           # Blender's minimum is 1 mm
    width, height = c.pixels[0] * c.pitch, c.pixels[1] * c.pitch
    cam.sensor_fit = "HORIZONTAL" if width >= height else "VERTICAL"
    cam.sensor_width = max(width, 1.0)            # Blender's minimum is 1 mm
    cam.sensor_height = max(height, 1.0)
    cam.dof.use_dof = True
    d = focus_distance_mm(c)
    cam.dof.focus_distance = to_units(scene, d if math.isfinite(d) else 1e7)
    cam.dof.aperture_fstop = c.focal_length / (2.0 * c.lens_radius)
    cam.dof.aperture_blades = 0
    cam.clip_start = to_units(scene, 10.0)
    cam.clip_end = to_units(scene, 1e5)
    cam.display_size = to_units(scene, 60.0)
    ob.scale = (1.0, 1.0, 1.0)
    sync_mla(ob, scene)


MAX_LENSLETS = 40000        # drawn; a larger array is drawn over its central part


def _lenslet_mesh(name, scene, c, fls):
    """Disks of the lenslets over the sensor (plus the sensor itself, ``distance_to_detector``
    behind), in the array's local frame (s, t) = (x, y), Blender units."""
    mla = MicrolensArray(c.mla_distance_from_lens, c.mla_distance_to_detector, c.mla_radius, fls,
                         c.mla_pattern, c.mla_pitch if c.mla_pitch > 0 else None)
    half_s, half_t = c.pixels[0] * c.pitch / 2, c.pixels[1] * c.pitch / 2
    p = mla.lattice_pitch
    cell = p * p * (math.sqrt(3) / 2 if mla.pattern == "hex" else 1.0)
    total = 4 * half_s * half_t / cell                       # about how many cover the sensor
    shrink = min(1.0, math.sqrt(MAX_LENSLETS / total)) if total > 0 else 1.0
    lenslets = mla.lenslets(half_s * shrink, half_t * shrink)
    n = len(lenslets)
    seg = 16 if n <= 5000 else 8
    k = 1.0 / mm_per_unit(scene)
    angles = -np.linspace(0.0, 2 * np.pi, seg, endpoint=False)      # clockwise: disks face the lens
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1) * c.mla_radius
    centres = np.array([(cs, ct) for cs, ct, _ in lenslets], dtype=float).reshape(-1, 2)
    index_of = {f: i for i, f in enumerate(fls)}
    mat_index = np.array([index_of.get(f, 0) for _, _, f in lenslets] + [len(fls)], dtype=np.int32)
    verts = np.zeros((n * seg + 4, 3))
    verts[:n * seg, :2] = (centres[:, None, :] + ring[None, :, :]).reshape(-1, 2) * k
    z = c.mla_distance_to_detector * k
    verts[n * seg:] = [(-half_s * k, -half_t * k, z), (-half_s * k, half_t * k, z),
                       (half_s * k, half_t * k, z), (half_s * k, -half_t * k, z)]   # facing the lens (-z)
    loop_start = np.append(np.arange(n) * seg, n * seg).astype(np.int32)
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(verts))
    me.vertices.foreach_set("co", verts.astype(np.float32).ravel())
    me.loops.add(len(verts))
    me.loops.foreach_set("vertex_index", np.arange(len(verts), dtype=np.int32))
    me.polygons.add(n + 1)
    me.polygons.foreach_set("loop_start", loop_start)
    if not bpy.types.MeshPolygon.bl_rna.properties["loop_total"].is_readonly:       # Blender < 4.0
        me.polygons.foreach_set("loop_total", np.append(np.full(n, seg), 4).astype(np.int32))
    me.update(calc_edges=True)
    me.validate()
    for i, f in enumerate(fls):
        me.materials.append(_material(f"FlameTomo lenslet f={tidy(f):g}",
                                      LENSLET_COLOURS[i % len(LENSLET_COLOURS)]))
    me.materials.append(_material("FlameTomo sensor", SENSOR_COLOUR))
    me.polygons.foreach_set("material_index", mat_index)
    me["lenslets"] = n
    me["lenslets_total"] = n if shrink >= 1.0 else int(round(total))
    return me


def sync_mla(ob, scene):
    child = mla_object(ob)
    c = ob.flametomo.camera
    if c.kind != "PLENOPTIC":
        if child is not None:
            _remove_object(child)
        return
    fls = parse_focal_lengths(c.mla_focal_lengths)
    if fls is None:
        return                              # the panel shows the error; keep the last drawing
    name = f"{ob.name}.mla"
    me = _lenslet_mesh(name, scene, c, fls)
    if child is None:
        child = bpy.data.objects.new(name, me)
        for coll in ob.users_collection:
            coll.objects.link(child)
        child.flametomo.role = "MLA"
        child.parent = ob
        child.lock_location = child.lock_rotation = child.lock_scale = (True, True, True)
    else:
        old = child.data
        child.data = me
        if old.users == 0:
            bpy.data.meshes.remove(old)
    child.matrix_parent_inverse = Matrix.Identity(4)
    child.location = (0.0, 0.0, to_units(scene, c.mla_distance_from_lens))   # behind the lens: +z
    child.rotation_euler = (0.0, 0.0, 0.0)
    child.scale = (1.0, 1.0, 1.0)


def sync_all(scene):
    """Re-sync every camera and the volume box (after a change of the unit scale)."""
    for ob in camera_objects(scene):
        sync_camera(ob, scene)
    for ob in objects_with_role(scene, "VOLUME"):
        sync_volume(ob, scene)


def _remove_object(ob):
    data = ob.data
    bpy.data.objects.remove(ob, do_unlink=True)
    if data is not None and data.users == 0:
        for kind, coll in ((bpy.types.Mesh, bpy.data.meshes), (bpy.types.Camera, bpy.data.cameras),
                           (bpy.types.Volume, bpy.data.volumes)):
            if isinstance(data, kind):
                coll.remove(data)
                break


def remove_setup(scene):
    """Remove the cameras, microlens arrays and volume boxes of ``scene``."""
    for role in ("MLA", "CAMERA", "VOLUME"):
        for ob in objects_with_role(scene, role):
            _remove_object(ob)


def default_pose(scene, kind) -> tuple[list, list, list]:
    """Where a new camera goes: in focus on the volume centre (or the origin), from -z,
    each further camera 30 degrees further round the vertical (y) axis."""
    vol = volume_object(scene)
    k = mm_per_unit(scene)
    target = np.array([v * k for v in vol.matrix_world.translation]) if vol is not None else np.zeros(3)
    d = CAMERA_DEFAULTS[kind]
    f = d["focal_length"]
    v = d.get("detector_distance") or d["mla_distance_from_lens"]
    distance = f * v / (v - f)
    n = len(camera_objects(scene))
    yaw = math.radians(30.0) * ((n + 1) // 2) * (1 if n % 2 else -1)
    position = target + distance * np.array([math.sin(yaw), 0.0, -math.cos(yaw)])
    return [tidy(x) for x in position], [float(x) for x in target], [0.0, 1.0, 0.0]


def build_scene(scene, sc: Scene, replace=True):
    """Objects for the backend scene ``sc`` in the Blender ``scene``."""
    if replace:
        remove_setup(scene)
    full = sc.to_dict()
    v = sc.volume
    new_volume(scene, v.shape, v.voxel_size, v.center, phantom=sc.phantom.kind,
               phantom_file=sc.phantom.file or "", supersample=sc.phantom.supersample)
    for i, cam in enumerate(sc.cameras):
        kind = cam.kind.upper()
        settings = dict(focal_length=cam.focal_length, lens_radius=cam.lens_radius, pixels=cam.pixels,
                        pitch=cam.pitch, angular_basis=cam.model.angular_basis,
                        angular_samples=cam.model.angular_samples, array_pitch=cam.model.array_pitch or 0.0,
                        rotation_oversample=getattr(cam.model, "rotation_oversample", 1))
        if cam.kind == "single_lens":
            settings["detector_distance"] = cam.detector_distance
        else:
            m = cam.microlens_array
            settings |= dict(mla_distance_from_lens=m.distance_from_lens,
                             mla_distance_to_detector=m.distance_to_detector, mla_radius=m.radius,
                             mla_focal_lengths=", ".join(repr(float(f)) for f in m.focal_lengths),
                             mla_pattern=m.pattern, mla_pitch=m.pitch or 0.0)
        meas = sc.measurements.get(cam.name)
        if meas is not None:
            settings |= dict(measurement_image=meas.image or "", measurement_weights=meas.weights or "",
                             measurement_bayer=meas.bayer or "NONE")
        extra = unknown_keys(full["camera"][i], KNOWN_CAMERA)
        settings["extra"] = json.dumps(extra) if extra else ""
        ob = new_camera(scene, cam.name, kind, settings)
        ob.flametomo.camera.order = i
        set_pose(ob, scene, cam.position, cam.look_at, cam.up)
    r = sc.reconstruction
    s = scene.flametomo
    s.iterations, s.beta, s.l1, s.potential = r.iterations, r.beta, r.l1, r.potential
    s.delta, s.subsets, s.estimate_gains = r.delta, r.subsets, r.estimate_gains
    s.base_dir = str(sc.base_dir)
    extra = unknown_keys(full, KNOWN_SCENE)
    s.extra = json.dumps(extra) if extra else ""
