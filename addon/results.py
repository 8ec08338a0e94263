"""Results in Blender: camera images as float images, reconstructions as a Volume
object with an emission material and isosurfaces (Volume to Mesh)."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import bpy
import numpy as np

from . import paths, sync
from .units import mm_per_unit

RESULT_COLLECTION = "Flame Tomography Result"
GRID = "emission"
ISO_COLOURS = ((0.10, 0.35, 1.00), (0.10, 0.80, 0.20), (1.00, 0.10, 0.08))   # blue, green, red
ISO_ALPHA = (0.25, 0.45, 1.0)


# -----------------------------------------------------------------------------
# Images

def array_to_image(name: str, array, filepath: str | None = None) -> bpy.types.Image:
    """A float image ``name`` holding ``array`` (rows, cols; row 0 the top edge) in its
    R, G and B channels, so the Image Editor shows it the way the array prints
    (Blender stores rows bottom-up).

    The image belongs to the .blend: packed into it as a float32 OpenEXR (exact; Blender
    packs float buffers as EXR) and kept with a fake user, so a simulation or a measurement
    survives save and reopen even when no camera points at it.  ``filepath``: the file it
    came from or was written to, kept (relative to the .blend) as ``flametomo_file``."""
    a = np.asarray(array, dtype=np.float32)
    rows, cols = a.shape
    img = bpy.data.images.get(name)
    if img is not None and (tuple(img.size) != (cols, rows) or not img.is_float):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(name, width=cols, height=rows, alpha=False, float_buffer=True, is_data=True)
    img.colorspace_settings.is_data = True
    rgba = np.ones((rows, cols, 4), dtype=np.float32)
    rgba[..., :3] = a[::-1, :, None]
    img.pixels.foreach_set(rgba.ravel())
    img.update()
    img.use_fake_user = True
    img.pack()
    img["flametomo_max"] = float(a.max()) if a.size else 0.0
    if filepath:
        img["flametomo_file"] = paths.stored(filepath)
    elif "flametomo_file" in img:
        del img["flametomo_file"]
    return img


def image_to_array(img: bpy.types.Image) -> np.ndarray:
    """(rows, cols) float32 of a Blender image (mean of its colour channels), row 0 the top."""
    cols, rows = img.size
    ch = img.channels
    buf = np.empty(rows * cols * ch, dtype=np.float32)
    img.pixels.foreach_get(buf)
    buf = buf.reshape(rows, cols, ch)[::-1]
    rgb = buf[..., :min(3, ch)]
    if ch == 1 or all(np.array_equal(rgb[..., 0], rgb[..., i]) for i in range(1, rgb.shape[2])):
        return np.ascontiguousarray(buf[..., 0])         # grey (what array_to_image writes): exact
    return np.ascontiguousarray(rgb.mean(axis=2))


# -----------------------------------------------------------------------------
# Reconstructed volumes

def result_collection(scene) -> bpy.types.Collection:
    return sync.ensure_collection(scene, RESULT_COLLECTION)


def _emission_material(name, vmax, extent_units, strength):
    """Emission only: the grid value, normalized by the maximum, times ``strength`` per
    box width (so the look does not depend on units), as a flame-coloured emission."""
    mat = bpy.data.materials.new(name)          # a new one: an earlier result keeps its own
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (600, 0)
    attr = nt.nodes.new("ShaderNodeAttribute")
    attr.attribute_name = GRID
    attr.location = (-600, 0)
    scale = nt.nodes.new("ShaderNodeMath")
    scale.name = "flametomo_scale"
    scale.operation = "MULTIPLY"
    scale.inputs[1].default_value = strength / max(vmax, 1e-30) / max(extent_units, 1e-30)
    scale.location = (-350, -150)
    norm = nt.nodes.new("ShaderNodeMath")
    norm.operation = "MULTIPLY"
    norm.inputs[1].default_value = 1.0 / max(vmax, 1e-30)
    norm.location = (-350, 150)
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    ramp.location = (-150, 200)
    els = ramp.color_ramp.elements
    els[0].position, els[0].color = 0.0, (0.9, 0.15, 0.02, 1.0)
    els[1].position, els[1].color = 1.0, (1.0, 0.85, 0.45, 1.0)
    emit = nt.nodes.new("ShaderNodeEmission")
    emit.location = (250, 0)
    links = nt.links
    links.new(attr.outputs["Fac"], norm.inputs[0])
    links.new(attr.outputs["Fac"], scale.inputs[0])
    links.new(norm.outputs[0], ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], emit.inputs["Color"])
    links.new(scale.outputs[0], emit.inputs["Strength"])
    links.new(emit.outputs["Emission"], out.inputs["Volume"])
    return mat


def _surface_material(name, colour, alpha):
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    mat.diffuse_color = (*colour, alpha)
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    if mat.node_tree is not None:
        bsdf = next((n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = (*colour, 1.0)
            bsdf.inputs["Alpha"].default_value = alpha
    if hasattr(mat, "surface_render_method"):          # EEVEE Next (4.2+)
        mat.surface_render_method = "BLENDED" if alpha < 1 else "DITHERED"
    return mat


def result_objects(scene, role):
    return [ob for ob in scene.objects if ob.flametomo.role == role]


def load_volume(scene, vdb_path, vmax: float, extent_mm, name="Flame"):
    """The reconstruction ``vdb_path`` as a Volume object (grid ``emission``, an index-to-world
    transform in mm scaled into scene units) with the emission material and isosurfaces at
    ``scene.flametomo.iso_fractions`` of ``vmax``.  Replaces an earlier result, all or
    nothing: when the new one cannot be made, the earlier one stays."""
    old = result_objects(scene, "ISOSURFACE") + result_objects(scene, "RESULT")
    with sync.replacing(old):
        vol = bpy.data.volumes.new(name)
        vol.filepath = paths.stored(Path(vdb_path).resolve())
        if not vol.grids.load():
            raise RuntimeError(f"{vdb_path}: Blender cannot read the volume: {vol.grids.error_message}")
        names = [g.name for g in vol.grids]
        if GRID not in names:
            raise RuntimeError(f"{vdb_path}: no {GRID!r} grid (grids: {names})")
        k = 1.0 / mm_per_unit(scene)
        ob = bpy.data.objects.new(name, vol)
        result_collection(scene).objects.link(ob)
        ob.flametomo.role = "RESULT"
        ob.scale = (k, k, k)                   # the file's transform is in mm
        ob["flametomo_max"] = float(vmax)
        ob["flametomo_files"] = paths.stored(Path(vdb_path).resolve().parent)
        ob["flametomo_extent"] = float(max(extent_mm)) * k
        vol.display.density = 1.0 / max(vmax, 1e-30)      # the viewport shows the normalized grid
        vol.materials.append(_emission_material(f"{name} emission", vmax, float(max(extent_mm)) * k,
                                                scene.flametomo.emission_strength))
        update_isosurfaces(scene)
    return ob


def update_isosurfaces(scene):
    """(Re)make one Volume-to-Mesh isosurface per non-zero fraction of the result's maximum,
    and refresh the emission strength."""
    results = result_objects(scene, "RESULT")
    if not results:
        return
    vol_ob = results[0]
    vmax = float(vol_ob.get("flametomo_max", 1.0))
    mat = vol_ob.data.materials[0] if len(vol_ob.data.materials) else None
    if mat is not None and mat.node_tree is not None and "flametomo_scale" in mat.node_tree.nodes:
        mat.node_tree.nodes["flametomo_scale"].inputs[1].default_value = (
            scene.flametomo.emission_strength / max(vmax, 1e-30) / max(vol_ob.get("flametomo_extent", 1.0), 1e-30))
    existing = {int(ob.get("flametomo_slot", -1)): ob for ob in result_objects(scene, "ISOSURFACE")}
    for slot, (fraction, colour, alpha) in enumerate(zip(scene.flametomo.iso_fractions, ISO_COLOURS, ISO_ALPHA)):
        ob = existing.pop(slot, None)
        if fraction <= 0:
            if ob is not None:
                me = ob.data
                bpy.data.objects.remove(ob, do_unlink=True)
                if me.users == 0:
                    bpy.data.meshes.remove(me)
            continue
        if ob is None:
            name = f"{vol_ob.name} isosurface {slot + 1}"
            ob = bpy.data.objects.new(name, bpy.data.meshes.new(name))
            for coll in vol_ob.users_collection:
                coll.objects.link(ob)
            ob.flametomo.role = "ISOSURFACE"
            ob["flametomo_slot"] = slot
            mod = ob.modifiers.new("Isosurface", "VOLUME_TO_MESH")
            mod.object = vol_ob
            mod.grid_name = GRID
            mod.resolution_mode = "GRID"
            mod.adaptivity = 0.0
            mod.use_smooth_shade = True
            ob.data.materials.append(_surface_material(f"FlameTomo isosurface {slot + 1}", colour, alpha))
        ob.flametomo.fraction = float(fraction)
        ob.modifiers["Isosurface"].threshold = float(fraction) * vmax
        ob.name = f"{vol_ob.name} {fraction * 100:g}%"
    for ob in existing.values():
        bpy.data.objects.remove(ob, do_unlink=True)


# -----------------------------------------------------------------------------
# Where a result's files are

def result_file(ob) -> Path:
    """The .vdb file a result Volume reads (Blender resolves ``//`` against the .blend)."""
    return Path(os.path.normpath(bpy.path.abspath(ob.data.filepath)))


def result_notes(scene) -> list[str]:
    """What the panel says about a result whose files are gone or only temporary (a file
    saved after reconstructing: saving moves no files)."""
    out = []
    for ob in result_objects(scene, "RESULT"):
        vdb = result_file(ob)
        if not vdb.is_file():
            out.append(f"{ob.name}: its file {vdb} is missing (moved or deleted): Reconstruct again")
        elif bpy.data.filepath and paths.in_session_dir(str(vdb)):
            out.append(f"{ob.name}: its files are in this Blender session's temporary folder {vdb.parent}, "
                       f"not with the .blend: Keep Results copies them into the output folder")
    return out


def keep_results(scene) -> Path:
    """Copy the result's files (the whole reconstruction set) into the scene's output folder
    and read them from there; the originals stay.  Returns the folder."""
    from ..backend.outputs import RECONSTRUCTION_FILES, open_output_set
    (ob,) = result_objects(scene, "RESULT")[:1] or (None,)
    if ob is None:
        raise RuntimeError("no reconstruction to keep: Reconstruct first")
    src = result_file(ob).parent
    target = paths.output_dir(scene) / "reconstruction"
    if src.resolve() == target.resolve():
        return target
    if not (src / "recon.vdb").is_file():
        raise RuntimeError(f"{src / 'recon.vdb'} is missing: Reconstruct again")
    with open_output_set(target) as outset:
        for name in RECONSTRUCTION_FILES:
            f = src / name
            if f.is_file():
                outset.write(name, lambda p, f=f: shutil.copy2(f, p))
        outset.commit()
    ob.data.filepath = paths.stored(target / "recon.vdb")
    ob["flametomo_files"] = paths.stored(target)
    ob.data.grids.load()
    return target
