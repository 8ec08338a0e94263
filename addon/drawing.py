"""Meshes and materials the add-on draws: the lenslets of a microlens array over its
sensor, the volume box, plain coloured materials, the reconstruction's emission and its
isosurfaces' materials, the design volumes' colour ramp.

The lenslet mesh is made in one go from arrays (``foreach_set``), and changed in place when
only its shape changes (``drawing_keys`` tells which); ``sync.sync_mla`` decides which.
"""
from __future__ import annotations

import math

import bpy
import numpy as np

from ..backend.scene import schema
from .schema_values import file_value
from .units import mm_per_unit, tidy

# Colours of lenslets by focal length (cyclic), sensor.
LENSLET_COLOURS = ((0.95, 0.55, 0.10, 1.0), (0.15, 0.65, 0.95, 1.0), (0.55, 0.85, 0.20, 1.0),
                   (0.85, 0.25, 0.65, 1.0), (0.95, 0.90, 0.25, 1.0))
SENSOR_COLOUR = (0.08, 0.08, 0.09, 1.0)
ISO_BLOCK = 0.3             # an isosurface stops this much of the flame's light, times its alpha
ISO_EMISSION = 0.4          # and glows this much, times its alpha (the flame's brightest ray: ~1)
RAMP = ((0.0, (0.27, 0.00, 0.33, 1.0)), (0.5, (0.13, 0.57, 0.55, 1.0)), (1.0, (0.99, 0.91, 0.14, 1.0)))  # viridis


def material(name, colour, alpha=1.0):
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


def unit_cube(name):
    me = bpy.data.meshes.new(name)
    v = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    me.from_pydata(v, [], faces)
    me.update()
    return me


def unit_square(name):
    """A 1 × 1 plane in local XY centred on the origin, +Z its normal, UVs (0, 0) at (-x, -y)."""
    me = bpy.data.meshes.new(name)
    me.from_pydata([(-0.5, -0.5, 0.0), (0.5, -0.5, 0.0), (0.5, 0.5, 0.0), (-0.5, 0.5, 0.0)], [], [(0, 1, 2, 3)])
    uv = me.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", [0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0])
    me.update()
    return me


def occluder_material(name, image=None):
    """An occluder plane: where it has a transmission ``image``, the image's value passes the
    light (transparent) and the rest is black; without one, a dark translucent drawing."""
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    mat.diffuse_color = (0.05, 0.05, 0.06, 0.6)
    nt = _empty_node_tree(mat)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    mix = nt.nodes.new("ShaderNodeMixShader")
    black = nt.nodes.new("ShaderNodeEmission")
    black.inputs["Strength"].default_value = 0.0
    clear = nt.nodes.new("ShaderNodeBsdfTransparent")
    nt.links.new(black.outputs[0], mix.inputs[1])
    nt.links.new(clear.outputs[0], mix.inputs[2])
    nt.links.new(mix.outputs[0], out.inputs["Surface"])
    if image is not None:
        tex = nt.nodes.new("ShaderNodeTexImage")
        tex.image = image
        tex.interpolation = "Closest"             # the model's transmission is the image's pixels
        image.colorspace_settings.name = "Non-Color"
        nt.links.new(tex.outputs["Color"], mix.inputs["Fac"])
    else:
        mix.inputs["Fac"].default_value = 0.4
    if hasattr(mat, "surface_render_method"):
        mat.surface_render_method = "BLENDED"
    return mat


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
    mats = [material(f"FlameTomo lenslet f={tidy(f):g}", LENSLET_COLOURS[i % len(LENSLET_COLOURS)])
            for i, f in enumerate(fls)] + [material("FlameTomo sensor", SENSOR_COLOUR)]
    if len(me.materials) != len(mats):
        me.materials.clear()
        for m in mats:
            me.materials.append(m)
    else:
        for i, m in enumerate(mats):
            if me.materials[i] != m:
                me.materials[i] = m


def lenslet_mesh(name, scene, c, fls):
    """Disks of the lenslets over the sensor (plus the sensor itself, ``distance_to_detector``
    behind), in the array's local frame (s, t) = (x, y) about the main lens's axis, Blender
    units: the sensor's centre at ``detector.offset``, the lattice turned by the array's
    ``rotation`` and shifted by its ``offset`` from there (docs/model.md "Microlens arrays")."""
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


def reshape_lenslets(me, scene, c, fls, changed):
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


# -----------------------------------------------------------------------------
# Materials of results and design volumes

def _empty_node_tree(mat):
    """``mat``'s node tree, emptied (nodes are always on from Blender 5.0, whose setter is deprecated)."""
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    mat.node_tree.nodes.clear()
    return mat.node_tree


def emission_material(name, vmax, grid):
    """Emission only: the value of ``grid`` mapped from [cut, 1] x ``vmax`` to [0, 1]
    (``flametomo_cut``), coloured by a flame ramp and times ``flametomo_scale``
    (``results.update_material`` sets both)."""
    mat = bpy.data.materials.new(name)          # a new one: an earlier result keeps its own (replacing
    #                                             sets the earlier one aside and removes it with it)
    nt = _empty_node_tree(mat)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (600, 0)
    attr = nt.nodes.new("ShaderNodeAttribute")
    attr.attribute_name = grid
    attr.location = (-700, 0)
    cut = nt.nodes.new("ShaderNodeMapRange")
    cut.name = "flametomo_cut"
    cut.clamp = True
    cut.inputs["From Max"].default_value = max(vmax, 1e-30)
    cut.location = (-450, 0)
    scale = nt.nodes.new("ShaderNodeMath")
    scale.name = "flametomo_scale"
    scale.operation = "MULTIPLY"
    scale.location = (-150, -150)
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    ramp.location = (-150, 200)
    els = ramp.color_ramp.elements
    els[0].position, els[0].color = 0.0, (0.9, 0.15, 0.02, 1.0)
    els[1].position, els[1].color = 1.0, (1.0, 0.85, 0.45, 1.0)
    emit = nt.nodes.new("ShaderNodeEmission")
    emit.location = (250, 0)
    links = nt.links
    links.new(attr.outputs["Fac"], cut.inputs["Value"])
    links.new(cut.outputs["Result"], ramp.inputs["Fac"])
    links.new(cut.outputs["Result"], scale.inputs[0])
    links.new(ramp.outputs["Color"], emit.inputs["Color"])
    links.new(scale.outputs[0], emit.inputs["Strength"])
    links.new(emit.outputs["Emission"], out.inputs["Volume"])
    return mat


def surface_material(name, colour, alpha):
    """An isosurface that shows in a render without lights (the flame is the only light) and
    does not hide the flame: a faint glow of its colour added to a surface that lets most
    light through (``alpha`` sets both: the inner surfaces show more); the viewport shows
    its colour."""
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    mat.diffuse_color = (*colour, alpha)
    nt = _empty_node_tree(mat)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (400, 0)
    clear = nt.nodes.new("ShaderNodeBsdfTransparent")
    clear.inputs["Color"].default_value = (*([1.0 - ISO_BLOCK * alpha] * 3), 1.0)
    clear.location = (0, 100)
    emit = nt.nodes.new("ShaderNodeEmission")
    emit.inputs["Color"].default_value = (*colour, 1.0)
    emit.inputs["Strength"].default_value = ISO_EMISSION * alpha
    emit.location = (0, -100)
    add = nt.nodes.new("ShaderNodeAddShader")
    add.location = (200, 0)
    nt.links.new(clear.outputs[0], add.inputs[0])
    nt.links.new(emit.outputs[0], add.inputs[1])
    nt.links.new(add.outputs[0], out.inputs["Surface"])
    if hasattr(mat, "surface_render_method"):          # EEVEE Next (4.2+)
        mat.surface_render_method = "BLENDED"
    return mat


def ramp_material(name: str, grid: str, lo: float, hi: float):
    """A design volume's colour ramp (viridis, ``RAMP``) over ``grid`` from ``lo`` to ``hi``;
    the ramp node is named ``legend`` (the panel draws it)."""
    mat = bpy.data.materials.new(name)
    nt = _empty_node_tree(mat)
    attr = nt.nodes.new("ShaderNodeAttribute")
    attr.attribute_name = grid
    rng = nt.nodes.new("ShaderNodeMapRange")
    rng.inputs["From Min"].default_value, rng.inputs["From Max"].default_value = lo, hi
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    ramp.name = "legend"
    els = ramp.color_ramp.elements
    els[0].position, els[0].color = RAMP[0]
    els[1].position, els[1].color = RAMP[-1]
    mid = els.new(RAMP[1][0])
    mid.color = RAMP[1][1]
    shader = nt.nodes.new("ShaderNodeVolumePrincipled")
    shader.inputs["Density"].default_value = 0.02
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(attr.outputs["Fac"], rng.inputs["Value"])
    nt.links.new(rng.outputs["Result"], ramp.inputs["Fac"])
    nt.links.new(ramp.outputs["Color"], shader.inputs["Emission Color"])
    nt.links.new(ramp.outputs["Color"], shader.inputs["Color"])
    shader.inputs["Emission Strength"].default_value = 1.0
    nt.links.new(shader.outputs["Volume"], out.inputs["Volume"])
    mat["flametomo_range"] = [lo, hi]
    return mat
