"""Blender objects <-> backend scenes.

* ``build_scene`` makes the objects of a ``Scene`` (cameras with their
  microlens arrays, the volume box); ``scene_dict``/``scene_from_blender``
  read them back in the scene-file schema, millimetres throughout.
* ``sync_camera``/``sync_volume`` keep each Blender camera's own settings and
  the drawings in step with the model's properties (the meshes and materials
  themselves are made in ``drawing``; single values converted in ``schema_values``).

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
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector

from ..backend.model.cameras import SingleLensCamera
from ..backend.model.rotation import look_at_rotation
from ..backend.scene import schema
from ..backend.scene.scene import Scene, SceneError
from . import drawing, paths
from .schema_values import base_dir, excluded_item, file_value, kind_class, kind_id, parse_focal_lengths, property_value
from .units import mm_per_unit, tidy, to_units

COLLECTION = "Flame Tomography"
SAMPLE_DIR = Path(__file__).resolve().parent.parent / "sample_scenes"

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


def _layer_states(layer, excluded=False, hidden=False):
    """(collection, excluded, hidden) of every layer collection below ``layer``, with what its
    parents pass down."""
    for child in layer.children:
        ex = excluded or child.exclude
        hid = hidden or child.hide_viewport or child.collection.hide_viewport or child.collection.hide_select
        yield child.collection, ex, hid
        yield from _layer_states(child, ex, hid)


def collection_unusable(view_layer, name: str) -> str | None:
    """Why a new object in collection ``name`` could not be selected in ``view_layer`` (the
    collection excluded, hidden or unselectable there, with the fix), or None."""
    coll = bpy.data.collections.get(name)
    if coll is None:
        return None                                  # made (and included) when needed
    states = [(ex, hid) for c, ex, hid in _layer_states(view_layer.layer_collection) if c == coll]
    if not states or any(not ex and not hid for ex, hid in states):
        return None                                  # not in this scene yet (linked when needed), or usable
    if all(ex for ex, _ in states):
        return (f"the '{name}' collection is excluded from view layer '{view_layer.name}': tick its checkbox "
                f"in the Outliner")
    return f"the '{name}' collection is hidden or unselectable: show it (eye icon) in the Outliner"


def leave_edit_mode(context):
    """Back to Object Mode (Blender's own Add menu does the same), so no object is left in
    Edit Mode while a new one becomes the active one."""
    if context.mode != "OBJECT" and context.view_layer.objects.active is not None:
        bpy.ops.object.mode_set(mode="OBJECT")


def select_only(context, ob):
    for other in context.selected_objects:
        other.select_set(False)
    ob.select_set(True)
    context.view_layer.objects.active = ob


@contextlib.contextmanager
def replacing(objects):
    """Replace ``objects`` by what the block makes, all or nothing: they are set aside while
    it runs (renamed out of the new ones' way, their role cleared), removed when it succeeds,
    and put back as they were when it fails (what it made is removed, ``all_or_nothing``)."""
    saved = [(ob, ob.name, ob.data.name if ob.data is not None else None, ob.flametomo.role) for ob in objects]
    # materials only the replaced objects use step aside too, so the new ones get their names
    mats = {m.as_pointer(): m for ob in objects if ob.data is not None
            for m in getattr(ob.data, "materials", ()) if m is not None and m.users == 1}
    mat_names = [(m, m.name) for m in mats.values()]
    for ob, name, data_name, _ in saved:
        ob.name = f"{name}.replaced"
        if data_name is not None:
            ob.data.name = f"{data_name}.replaced"
        ob.flametomo.role = "NONE"
    for m, name in mat_names:
        m.name = f"{name}.replaced"
    try:
        with all_or_nothing():
            yield
    except BaseException:
        for ob, name, data_name, role in reversed(saved):
            ob.name, ob.flametomo.role = name, role
            if data_name is not None:
                ob.data.name = data_name
        for m, name in mat_names:
            m.name = name
        raise
    for ob, *_ in saved:
        _remove_object(ob)


NEW_DATA = ("objects", "meshes", "cameras", "volumes", "materials", "collections", "images")


@contextlib.contextmanager
def all_or_nothing():
    """Objects and data made inside the block are removed again when it raises, so a failed
    operation leaves nothing half-made behind."""
    before = {name: {d.as_pointer() for d in getattr(bpy.data, name)} for name in NEW_DATA}
    try:
        yield
    except BaseException:
        made = [d for name in NEW_DATA for d in getattr(bpy.data, name) if d.as_pointer() not in before[name]]
        if made:
            bpy.data.batch_remove(made)
        raise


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

# Scene-file keys the add-on reads and writes itself (the schema's); anything else in an
# imported file (a newer schema) is kept as JSON and written back unchanged on export.
KNOWN_CAMERA = schema.known_keys("camera")
#: what the panel shows of a scene file; the tables no Blender property holds (the chamber's
#: [[window]]s) stay in the scene's ``extra`` and go back to the file as they came
KNOWN_SCENE = {k: v for k, v in schema.known_keys(None).items()
               if k == "camera" or any(f.in_blender for f in schema.fields(k, None))}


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


def _table_dict(flds, holder, where, scene=None, target_dir=None, placement=None) -> dict:
    """A scene-file dict of ``flds`` (one section, sub-tables nested) from the properties of
    ``holder``; ``placement``: the values the object itself keeps, by attribute."""
    d: dict = {}
    for f in flds:
        if f.in_blender:
            v = file_value(f, holder, where + (f".{f.table}" if f.table else ""), scene, target_dir)
        else:
            v = placement[f.attr]
        if v is not None and not (f.omit_default and v == schema._plain(f.default)):   # vectors: lists
            (d.setdefault(f.table, {}) if f.table else d)[f.key] = v
    return d


def apply_values(holder, flds, d: dict, kind=None):
    """Set the properties of ``flds`` on ``holder`` from the scene-file dict ``d`` (one
    section, sub-tables nested); a key ``d`` lacks gets its preset for ``kind``."""
    for f in flds:
        if not f.in_blender:
            continue
        if f.excluded_by is not None and schema.value_in(d, schema.field_at(f.section, f.table, f.excluded_by)):
            setattr(holder, schema.prop_name(f), excluded_item(f))
        else:
            setattr(holder, schema.prop_name(f), property_value(f, schema.value_in(d, f, kind)))


def camera_dict(ob, scene, target_dir=None) -> dict:
    c = ob.flametomo.camera
    kind = kind_class(c)
    position, look_at, up = pose(ob, scene)
    name = model_name(ob)
    placement = dict(name=name, kind=kind.kind, position=position, look_at=look_at, up=up)
    d = _table_dict(schema.camera_fields(kind), c, f"camera[{name}]", scene, target_dir, placement)
    occluders = [occluder_dict(o, ob, scene, target_dir) for o in occluder_objects(scene, ob)]
    if occluders:
        d[schema.OCCLUDER.key] = occluders
    return merge_unknown(d, c.extra)


# -----------------------------------------------------------------------------
# Occluders: plane objects across a camera's light path

#: the length of the plane that draws a slit (unbounded along t), and the side of one that draws
#: a grid of holes over the whole plane (a table without size), mm
SLIT_LENGTH = HOLES_EXTENT = 1000.0
#: an occluder plane may be turned this far off perpendicular to its camera's axis (rounding)
TILT_TOLERANCE_DEG = 1e-3


def occluder_objects(scene, cam_ob) -> list:
    """The occluder planes of camera ``cam_ob``: its children of that role and the free ones
    that name it, by name."""
    return sorted((ob for ob in objects_with_role(scene, "OCCLUDER")
                   if ob.parent == cam_ob or (ob.parent is None and ob.flametomo.occluder.camera == cam_ob)),
                  key=lambda o: o.name)


def _occluder_fields(in_blender: bool):
    return [f for f in schema.fields("camera", schema.OCCLUDER.key) if f.in_blender == in_blender]


def occluder_dict(ob, cam_ob, scene, target_dir=None) -> dict:
    """The [[camera.occluder]] table of the plane ``ob`` in front of (or inside) ``cam_ob``:
    its placement in the camera's frame gives distance, center and rotation, its dimensions the
    opening's size (a disc's diameter, a slit's width); the rest are its properties."""
    k = mm_per_unit(scene)
    where = f"camera[{model_name(cam_ob)}].occluder[{ob.name}]"
    # in double precision, from the placement relative to the parent where it is the camera (the
    # numbers the user typed), else from both world matrices
    if ob.parent == cam_ob:
        rel = np.array(ob.matrix_parent_inverse, float) @ np.array(ob.matrix_basis, float)
    else:
        rel = np.linalg.inv(np.array(cam_ob.matrix_world, float)) @ np.array(ob.matrix_world, float)
    R = rel[:3, :3] / np.linalg.norm(rel[:3, :3], axis=0)        # the plane's axes in the camera frame
    tilt = math.degrees(math.acos(min(1.0, abs(float(R[2, 2])))))
    if tilt > TILT_TOLERANCE_DEG:
        raise SceneError(f"{where}: the plane is turned {tilt:.3g}° off perpendicular to the camera's optical axis; "
                         "occluders are perpendicular to it: turn the plane about its own Z axis only")
    if R[2, 2] < 0:
        raise SceneError(f"{where}: the plane faces away from the camera (its +Z against the camera's); turn it "
                         "180° about its X axis")
    key = schema.OCCLUDER.key
    d = _table_dict(_occluder_fields(True), ob.flametomo.occluder, where, scene, target_dir).get(key, {})
    shape = d.get("shape", schema.field_at("camera", key, "shape").default)
    s, t, z = (_snapped(v * k) for v in rel[:3, 3])
    width, height = (_snapped(v * k) for v in ob.dimensions[:2])
    placed = {"distance": -z, "center": [s, t], "rotation": _snapped(math.degrees(math.atan2(R[1, 0], R[0, 0])))}
    if shape in ("rectangle", "image", "holes"):
        placed["size"] = [width, height]
    elif shape == "disc":
        placed["radius"] = tidy(width / 2)
    elif shape == "slit":
        placed["width"] = width
    if shape != "holes":
        d.pop("radius", None)
        d.pop("pitch", None)
    if shape != "image":
        d.pop("file", None)
    d.update(placed)
    defaults = {f.key: schema._plain(f.default) for f in schema.fields("camera", key) if f.omit_default}
    return {f.key: d[f.key] for f in schema.fields("camera", key)                 # in the schema's order
            if f.key in d and not (f.key in defaults and d[f.key] == defaults[f.key])}


def _snapped(v) -> float:
    """A length or angle read from Blender, tidied; single-precision noise of a product of
    matrices (below 1e-6) is no offset."""
    v = float(v)
    return 0.0 if abs(v) < 1e-6 else tidy(v)


def new_occluder(scene, cam_ob, table: dict, name=None):
    """A plane of the [[camera.occluder]] table ``table`` parented to ``cam_ob``."""
    k = mm_per_unit(scene)
    name = name or f"{cam_ob.name}.occluder"
    ob = bpy.data.objects.new(name, drawing.unit_square(name))
    for coll in cam_ob.users_collection:
        coll.objects.link(ob)
    ob.flametomo.role = "OCCLUDER"
    ob.hide_render = False
    p = ob.flametomo.occluder
    with suspended():
        apply_values(p, _occluder_fields(True), {schema.OCCLUDER.key: table})
    shape = table.get("shape", "rectangle")
    size = {"disc": lambda: [2 * table["radius"]] * 2, "slit": lambda: [table["width"], SLIT_LENGTH],
            "holes": lambda: table.get("size", [HOLES_EXTENT] * 2)}.get(shape, lambda: table["size"])()
    ob.parent = cam_ob
    ob.matrix_parent_inverse = Matrix.Identity(4)
    s, t = table.get("center", (0.0, 0.0))
    ob.location = to_units(scene, [float(s), float(t), -float(table["distance"])])
    ob.rotation_euler = (0.0, 0.0, math.radians(float(table.get("rotation", 0.0))))
    ob.scale = (float(size[0]) / k, float(size[1]) / k, 1.0)
    sync_occluder(ob, scene)
    return ob


def sync_occluder(ob, scene=None):
    """The plane's material: its transmission image where it has one (what Cycles renders: the
    image's value passes, the rest is black), else a dark translucent plane."""
    if _suspended or ob is None or ob.flametomo.role != "OCCLUDER":
        return
    p = ob.flametomo.occluder
    image = None
    if p.occluder_shape == "image" and p.occluder_file:
        path = paths.absolute(p.occluder_file, base_dir(scene or bpy.context.scene))
        image = bpy.data.images.load(path, check_existing=True) if Path(path).is_file() else None
    mat = drawing.occluder_material(f"FlameTomo occluder {ob.name}", image)
    if len(ob.data.materials) == 0:
        ob.data.materials.append(mat)
    elif ob.data.materials[0] != mat:
        ob.data.materials[0] = mat


def volume_dict(ob, scene, target_dir=None) -> tuple[dict, dict]:
    v = ob.flametomo.volume
    k = mm_per_unit(scene)
    vol = _table_dict(schema.fields("volume"), v, "volume", scene, target_dir,
                      dict(center=[tidy(x * k) for x in ob.matrix_world.translation]))
    return vol, _table_dict(schema.fields("phantom"), v, "phantom", scene, target_dir)


def reconstruction_dict(scene) -> dict:
    return _table_dict(schema.fields("reconstruction"), scene.flametomo, "reconstruction")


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
    if scene.flametomo.sequence_pattern:           # [sequence]: only when a pattern is set
        d["sequence"] = _table_dict(schema.fields("sequence"), scene.flametomo, "sequence")
    return merge_unknown(d, scene.flametomo.extra)


def scene_from_blender(scene) -> Scene:
    """A validated backend ``Scene`` of the set-up (raises ``SceneError``)."""
    return Scene.from_dict(scene_dict(scene), base_dir=base_dir(scene))


# -----------------------------------------------------------------------------
# Making objects

def new_volume(scene, volume=None, phantom=None, name="Volume"):
    """The volume box, from the scene-file tables ``volume`` and ``phantom`` (missing keys:
    their presets)."""
    ob = bpy.data.objects.new(name, drawing.unit_cube(name))
    setup_collection(scene).objects.link(ob)
    ob.flametomo.role = "VOLUME"
    ob.display_type = "WIRE"
    ob.show_bounds = True
    ob.hide_render = True
    ob.lock_rotation = (True, True, True)
    ob.lock_scale = (True, True, True)
    with suspended():
        apply_values(ob.flametomo.volume, schema.fields("volume"), volume or {})
        apply_values(ob.flametomo.volume, schema.fields("phantom"), phantom or {})
    (center,) = [f for f in schema.fields("volume") if not f.in_blender]      # the object's location
    ob.location = to_units(scene, [float(c) for c in schema.value_in(volume or {}, center)])
    sync_volume(ob, scene)
    return ob


def sync_volume(ob, scene):
    if _suspended or ob is None or ob.flametomo.role != "VOLUME":
        return
    v = ob.flametomo.volume
    extent = [n * s for n, s in zip(v.shape, v.voxel_size)]
    ob.rotation_euler = (0.0, 0.0, 0.0)
    ob.scale = to_units(scene, extent)


def new_camera(scene, name=None, kind=SingleLensCamera, camera=None):
    """A Blender camera object of the camera class ``kind`` with the model's properties
    from the [[camera]] table ``camera`` (missing keys: the presets of ``kind``, the same a
    minimal scene file gets), synced.  ``name``: default the kind's preset name."""
    name = name or schema.preset_camera(kind).name
    data = bpy.data.cameras.new(name)
    ob = bpy.data.objects.new(name, data)
    setup_collection(scene).objects.link(ob)
    ob.flametomo.role = "CAMERA"
    ob.lock_scale = (True, True, True)
    c = ob.flametomo.camera
    with suspended():
        c.kind = kind_id(kind)
        apply_values(c, schema.camera_fields(kind), camera or {}, kind)
        c.order = max((o.flametomo.camera.order for o in camera_objects(scene) if o != ob), default=-1) + 1
    sync_camera(ob, scene)
    return ob


def _thin_lens_focus(f: float, v: float) -> float:
    return f * v / (v - f) if v > f else math.inf


def focus_distance_mm(c) -> float:
    """Object distance in focus on the camera's image plane (the detector of a single lens,
    the microlens array of a plenoptic camera), thin-lens equation; infinity when the image
    plane is at or inside f."""
    v = getattr(c, schema.prop_name(schema.image_plane_field(kind_class(c))))
    return _thin_lens_focus(c.focal_length, v)


def sync_camera(ob, scene):
    """The Blender camera's own settings and the microlens-array drawing from the model's."""
    if _suspended or ob is None or ob.flametomo.role != "CAMERA" or ob.type != "CAMERA":
        return
    c = ob.flametomo.camera
    cam = ob.data
    cam.type = "PERSP"
    cam.lens_unit = "MILLIMETERS"
    # The model images at the lens-detector distance D, not at f: Blender's pinhole
    # "lens" is D, so its view is the model's chief rays (settings that are no valid
    # camera yet fall back to the image plane's distance).
    try:
        D = schema.parse_camera(camera_dict(ob, scene), 0)[0].lens_to_detector
    except SceneError:
        D = getattr(c, schema.prop_name(schema.image_plane_field(kind_class(c))))
    width, height = c.pixels[0] * c.pitch, c.pixels[1] * c.pitch
    # Blender's lens and sensor are at least 1 mm: scale both alike (the view is their ratio)
    grow = max(1.0, 1.0 / max(D, 1e-9), 1.0 / max(min(width, height), 1e-9))
    cam.lens = D * grow
    cam.sensor_fit = "HORIZONTAL" if width >= height else "VERTICAL"
    cam.sensor_width = width * grow
    cam.sensor_height = height * grow
    # a detector shifted off the optical axis (detector.offset, both kinds): the view through the
    # lens centre shifts the other way, in units of the fitted sensor side (docs/model.md "Images")
    fit = max(width, height, 1e-12)
    cam.shift_x, cam.shift_y = (-float(v) / fit for v in c.detector_offset)
    cam.dof.use_dof = True
    d = focus_distance_mm(c)
    cam.dof.focus_distance = to_units(scene, d if math.isfinite(d) else 1e7)
    # Cycles' aperture radius is lens [mm] · 1e-3 / (2 f-stop) in scene units, whatever the
    # unit scale (intern/cycles/blender/camera.cpp): make it the lens radius R.
    cam.dof.aperture_fstop = cam.lens * 1e-3 * mm_per_unit(scene) / (2.0 * c.lens_radius)
    cam.dof.aperture_blades = 0
    cam.clip_start = to_units(scene, 10.0)
    cam.clip_end = to_units(scene, 1e5)
    cam.display_size = to_units(scene, 60.0)
    ob.scale = (1.0, 1.0, 1.0)
    sync_mla(ob, scene)


def sync_mla(ob, scene):
    child = mla_object(ob)
    c = ob.flametomo.camera
    if not schema.applies(schema.MICROLENS_ARRAY, kind_class(c)):
        if child is not None:
            _remove_object(child)
        return
    fls = parse_focal_lengths(c.mla_focal_lengths)
    if fls is None:
        return                              # the panel shows the error; keep the last drawing
    name = f"{ob.name}.mla"
    topology, shape = drawing.drawing_keys(scene, c, fls)
    me = child.data if child is not None else None
    if me is None or me.get("flametomo_topology") != topology:
        me = drawing.lenslet_mesh(name, scene, c, fls)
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
        me["flametomo_topology"] = topology
    else:
        changed = {part for part, key in shape.items() if me.get(f"flametomo_{part}") != key}
        if changed:
            drawing.reshape_lenslets(me, scene, c, fls, changed)
    for part, key in shape.items():
        me[f"flametomo_{part}"] = key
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
    """Remove ``ob``, its data when nothing else uses it, and then that data's materials
    when nothing else uses them (no orphans left behind)."""
    data = ob.data
    bpy.data.objects.remove(ob, do_unlink=True)
    if data is not None and data.users == 0:
        mats = [m for m in getattr(data, "materials", ()) if m is not None]
        for kind, coll in ((bpy.types.Mesh, bpy.data.meshes), (bpy.types.Camera, bpy.data.cameras),
                           (bpy.types.Volume, bpy.data.volumes)):
            if isinstance(data, kind):
                coll.remove(data)
                break
        for m in {m.as_pointer(): m for m in mats}.values():
            if m.users == 0:
                bpy.data.materials.remove(m)


def remove_setup(scene):
    """Remove the cameras, their microlens arrays and occluders, and the volume boxes of ``scene``."""
    for role in ("MLA", "OCCLUDER", "CAMERA", "VOLUME"):
        for ob in objects_with_role(scene, role):
            _remove_object(ob)


def default_pose(scene, kind) -> tuple[list, list, list]:
    """Where a new camera of class ``kind`` goes: in focus on the volume centre (or the
    origin), from -z, each further camera 30 degrees further round the vertical (y) axis."""
    vol = volume_object(scene)
    k = mm_per_unit(scene)
    target = np.array([v * k for v in vol.matrix_world.translation]) if vol is not None else np.zeros(3)
    preset = schema.preset_camera(kind)
    distance = _thin_lens_focus(preset.focal_length, schema.value_of(preset, schema.image_plane_field(kind)))
    n = len(camera_objects(scene))
    yaw = math.radians(30.0) * ((n + 1) // 2) * (1 if n % 2 else -1)
    position = target + distance * np.array([math.sin(yaw), 0.0, -math.cos(yaw)])
    return [tidy(x) for x in position], [float(x) for x in target], [0.0, 1.0, 0.0]


def build_scene(scene, sc: Scene, replace=True):
    """Objects for the backend scene ``sc`` in the Blender ``scene``; ``replace``: instead of
    the current set-up.  All or nothing (``replacing``).  A new set-up token
    (``setup_token``): a job made from the set-up before does not bring its result in."""
    old = [ob for role in ("MLA", "OCCLUDER", "CAMERA", "VOLUME") for ob in objects_with_role(scene, role)] \
        if replace else []
    with replacing(old):
        _build(scene, sc)
        new_setup_token(scene)


def setup_token(scene) -> str:
    """The scene's set-up token (made on first use): which set-up a job was made from."""
    s = scene.flametomo
    if not s.setup_token:
        s.setup_token = new_setup_token(scene)
    return s.setup_token


def new_setup_token(scene) -> str:
    """A new set-up token for ``scene`` (its set-up was replaced)."""
    import uuid
    scene.flametomo.setup_token = uuid.uuid4().hex
    return scene.flametomo.setup_token


def _build(scene, sc: Scene):
    full = sc.to_dict()
    scene.flametomo.base_dir = paths.stored(sc.base_dir)     # first: the objects' file names refer to it
    new_volume(scene, *(full[section] for section in ("volume", "phantom")))
    for i, cam in enumerate(sc.cameras):
        d = full["camera"][i]
        extra = unknown_keys(d, KNOWN_CAMERA)
        ob = new_camera(scene, cam.name, type(cam), d)
        ob.flametomo.camera.extra = json.dumps(extra) if extra else ""
        ob.flametomo.camera.order = i
        set_pose(ob, scene, cam.position, cam.look_at, cam.up)
        for j, table in enumerate(d.get(schema.OCCLUDER.key, [])):
            new_occluder(scene, ob, table, f"{ob.name}.occluder.{j:02d}")
    s = scene.flametomo
    apply_values(s, schema.fields("reconstruction"), full["reconstruction"])
    apply_values(s, schema.fields("sequence"), full.get("sequence", {}))
    extra = unknown_keys(full, KNOWN_SCENE)
    s.extra = json.dumps(extra) if extra else ""
