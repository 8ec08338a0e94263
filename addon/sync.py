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

from ..backend.model.cameras import SingleLensCamera
from ..backend.model.rotation import look_at_rotation
from ..backend.scene import schema
from ..backend.scene.scene import Scene, SceneError
from . import paths
from .props import NONE_ITEM, excluded_item, format_numbers, kind_class, kind_id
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
    return paths.absolute(path, base_dir)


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
    """The folder the scene's relative file names refer to: the imported scene file's
    (kept relative to the .blend), else the .blend's, else the working folder."""
    s = scene.flametomo.base_dir
    if s:
        return paths.absolute(s)
    return paths.blend_dir() or os.getcwd()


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


# -----------------------------------------------------------------------------
# Properties <-> scene-file values, by the schema's field types

def _replacing(f: schema.Field):
    """The choice field that ``f`` stands in for when chosen (the phantom's file), or None."""
    return next((g for g in schema.fields(f.section, f.table) if g.excluded_by == f.key), None)


def property_value(f: schema.Field, value):
    """A scene-file value as the Blender property of ``f`` holds it."""
    if f.type == schema.NUMBER:
        return 0.0 if value is None else float(value)
    if f.type == schema.INTEGER:
        return int(value)
    if f.type == schema.VECTOR:
        return [int(v) if f.integers else float(v) for v in value]
    if f.type == schema.NUMBERS:
        return format_numbers(value)
    if f.type == schema.CHOICE:
        return NONE_ITEM if value is None else value
    if f.type in (schema.STRING, schema.PATH):
        return value or ""
    return value


def file_value(f: schema.Field, holder, where: str, scene=None, target_dir=None):
    """The scene-file value of the Blender property of ``f`` on ``holder`` (None: left out)."""
    v = getattr(holder, schema.prop_name(f))
    if f.excluded_by is not None and v == excluded_item(f):
        return None
    other = _replacing(f)
    if other is not None and getattr(holder, schema.prop_name(other)) != excluded_item(other):
        return None
    if f.type == schema.NUMBER:
        return None if f.default is None and v <= 0 else tidy(v)
    if f.type == schema.INTEGER:
        return int(v)
    if f.type == schema.VECTOR:
        return [int(e) if f.integers else tidy(e) for e in v]
    if f.type == schema.NUMBERS:
        values = parse_focal_lengths(v)
        if values is None:
            raise SceneError(f"{where}.{f.key} = {v!r}: expected comma-separated positive numbers")
        return [tidy(e) for e in values]
    if f.type == schema.CHOICE:
        return None if v == NONE_ITEM else v
    if f.type == schema.PATH:
        return _rebase(v, base_dir(scene), target_dir) if v else None
    if f.type == schema.STRING:
        return v or None
    if f.type == schema.BOOLEAN:
        return bool(v)
    return v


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
    return merge_unknown(d, c.extra)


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


def new_volume(scene, volume=None, phantom=None, name="Volume"):
    """The volume box, from the scene-file tables ``volume`` and ``phantom`` (missing keys:
    their presets)."""
    ob = bpy.data.objects.new(name, _unit_cube(name))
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
    # lens centre shifts the other way, in units of the fitted sensor side (README "Images")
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


MAX_LENSLETS = 40000        # drawn; a larger array is drawn over its central part


def _lattice(c, fls):
    """The backend's microlens array of the camera's settings (no lenslets listed yet)."""
    lenslets = schema.MICROLENS_ARRAY
    values = {f.attr: file_value(f, c, "") for f in schema.fields(lenslets.section, lenslets.key)
              if f.type != schema.NUMBERS}                   # the focal lengths: ``fls``, already checked
    return lenslets.build(focal_lengths=fls, **values)


def _ring(seg: int, radius: float) -> np.ndarray:
    angles = -np.linspace(0.0, 2 * np.pi, seg, endpoint=False)      # clockwise: disks face the lens
    return np.stack([np.cos(angles), np.sin(angles)], axis=1) * radius


def drawing_keys(scene, c, fls) -> tuple[str, dict]:
    """(topology, shape) of the lenslet mesh: the topology (which lenslets, how many corners,
    which material each) changes with the lattice and the sensor; the shape (disk radius,
    sensor distance, the focal lengths' colours) with the rest.  The array's place behind the
    lens is in neither: a slider step that changes neither (the main lens, the array's
    distance, the model's settings) leaves the mesh alone, one that changes only the shape
    changes that part in place."""
    mla = _lattice(c, fls)
    index_of = {f: i for i, f in enumerate(fls)}
    topology = repr((mla.pattern, mla.lattice_pitch, mla.rotation, tuple(mla.offset), tuple(c.detector_offset),
                     tuple(c.pixels), c.pitch, mm_per_unit(scene), MAX_LENSLETS, [index_of[f] for f in fls]))
    return topology, {"radius": repr(c.mla_radius), "sensor": repr(c.mla_distance_to_detector),
                      "focal_lengths": repr(fls)}


def _lenslet_materials(me, fls):
    mats = [_material(f"FlameTomo lenslet f={tidy(f):g}", LENSLET_COLOURS[i % len(LENSLET_COLOURS)])
            for i, f in enumerate(fls)] + [_material("FlameTomo sensor", SENSOR_COLOUR)]
    if len(me.materials) != len(mats):
        me.materials.clear()
        for m in mats:
            me.materials.append(m)
    else:
        for i, m in enumerate(mats):
            if me.materials[i] != m:
                me.materials[i] = m


def _lenslet_mesh(name, scene, c, fls):
    """Disks of the lenslets over the sensor (plus the sensor itself, ``distance_to_detector``
    behind), in the array's local frame (s, t) = (x, y) about the main lens's axis, Blender
    units: the sensor's centre at ``detector.offset``, the lattice turned by the array's
    ``rotation`` and shifted by its ``offset`` from there (README "Microlens arrays")."""
    mla = _lattice(c, fls)
    half_s, half_t = c.pixels[0] * c.pitch / 2, c.pixels[1] * c.pitch / 2
    o_s, o_t = (float(v) for v in c.detector_offset)
    p = mla.lattice_pitch
    cell = p * p * (math.sqrt(3) / 2 if mla.pattern == "hex" else 1.0)
    total = 4 * half_s * half_t / cell                       # about how many cover the sensor
    shrink = min(1.0, math.sqrt(MAX_LENSLETS / total)) if total > 0 else 1.0
    lenslets = mla.lenslets(half_s * shrink, half_t * shrink, origin=(o_s, o_t))
    n = len(lenslets)
    seg = 16 if n <= 5000 else 8
    k = 1.0 / mm_per_unit(scene)
    centres = np.array([(cs, ct) for cs, ct, _ in lenslets], dtype=float).reshape(-1, 2)
    index_of = {f: i for i, f in enumerate(fls)}
    mat_index = np.array([index_of.get(f, 0) for _, _, f in lenslets] + [len(fls)], dtype=np.int32)
    verts = np.zeros((n * seg + 4, 3))
    verts[:n * seg, :2] = (centres[:, None, :] + _ring(seg, c.mla_radius)[None, :, :]).reshape(-1, 2) * k
    z = c.mla_distance_to_detector * k
    verts[n * seg:] = [((o_s - half_s) * k, (o_t - half_t) * k, z), ((o_s - half_s) * k, (o_t + half_t) * k, z),
                       ((o_s + half_s) * k, (o_t + half_t) * k, z),
                       ((o_s + half_s) * k, (o_t - half_t) * k, z)]   # facing the lens (-z)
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
    me.update(calc_edges=True)          # valid by construction: no me.validate() (a third of the time)
    _lenslet_materials(me, fls)
    me.polygons.foreach_set("material_index", mat_index)
    me["lenslets"] = n
    me["segments"] = seg
    me["lenslets_total"] = n if shrink >= 1.0 else int(round(total))
    return me


def _reshape_lenslets(me, scene, c, fls, changed):
    """The same lattice with another disk radius, sensor distance or focal lengths: that part
    of the mesh changed in place (a disk's centre is the mean of its corners)."""
    k = 1.0 / mm_per_unit(scene)
    n, seg = int(me["lenslets"]), int(me["segments"])
    if "radius" in changed:
        co = np.empty(len(me.vertices) * 3, dtype=np.float32)
        me.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3)
        centres = co[:n * seg, :2].astype(np.float64).reshape(n, seg, 2).mean(axis=1)
        co[:n * seg, :2] = (centres[:, None, :] + _ring(seg, c.mla_radius * k)[None, :, :]).reshape(-1, 2)
        me.vertices.foreach_set("co", co.ravel())
    if "sensor" in changed:
        for v in me.vertices[n * seg:]:
            v.co.z = c.mla_distance_to_detector * k
    if "focal_lengths" in changed:
        _lenslet_materials(me, fls)
    me.update()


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
    topology, shape = drawing_keys(scene, c, fls)
    me = child.data if child is not None else None
    if me is None or me.get("flametomo_topology") != topology:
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
        me["flametomo_topology"] = topology
    else:
        changed = {part for part, key in shape.items() if me.get(f"flametomo_{part}") != key}
        if changed:
            _reshape_lenslets(me, scene, c, fls, changed)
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
    """Remove the cameras, microlens arrays and volume boxes of ``scene``."""
    for role in ("MLA", "CAMERA", "VOLUME"):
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
    old = [ob for role in ("MLA", "CAMERA", "VOLUME") for ob in objects_with_role(scene, role)] if replace else []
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
    new_volume(scene, *(full[section] for section in ("volume", "phantom")))
    for i, cam in enumerate(sc.cameras):
        d = full["camera"][i]
        extra = unknown_keys(d, KNOWN_CAMERA)
        ob = new_camera(scene, cam.name, type(cam), d)
        ob.flametomo.camera.extra = json.dumps(extra) if extra else ""
        ob.flametomo.camera.order = i
        set_pose(ob, scene, cam.position, cam.look_at, cam.up)
    s = scene.flametomo
    apply_values(s, schema.fields("reconstruction"), full["reconstruction"])
    apply_values(s, schema.fields("sequence"), full.get("sequence", {}))
    s.base_dir = paths.stored(sc.base_dir)
    extra = unknown_keys(full, KNOWN_SCENE)
    s.extra = json.dumps(extra) if extra else ""
