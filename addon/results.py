"""Results in Blender: camera images as float images, reconstructions as a Volume
object with an emission material and isosurfaces (Volume to Mesh); the materials
themselves are made in ``drawing``."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import bpy
import numpy as np

from . import drawing, paths, sync
from .units import mm_per_unit

RESULT_COLLECTION = "Flame Tomography Result"
GRID = "emission"
ISO_COLOURS = ((0.10, 0.35, 1.00), (0.10, 0.80, 0.20), (1.00, 0.10, 0.08))   # blue, green, red
ISO_ALPHA = (0.15, 0.3, 0.5)           # how much each isosurface shows in a render (drawing.surface_material)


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


# The material's haze cut: the flame's emission is the grid value mapped from [cut, 1] x max
# to [0, 1] (the low-level haze below the lowest isosurface is not drawn; the data keep it),
# scaled so that the brightest ray through the box gains ``emission_strength``.  The
# brightest ray is measured on the data, for a table of cuts (``peak_paths``), so the scale
# follows the isosurface settings without the data at hand (after reopening the file).
CUTS = np.round(np.linspace(0.0, 0.9, 91), 4)


def peak_paths(volume, voxel_size_units) -> list[float]:
    """For each cut of ``CUTS``: the largest line integral (scene units) of the mapped
    emission ``clip((v / max - cut) / (1 - cut), 0, 1)`` along the grid's axes."""
    v = np.asarray(volume, np.float64)
    vmax = float(v.max()) if v.size else 0.0
    if vmax <= 0:
        return [0.0] * len(CUTS)
    v = v / vmax
    out = []
    for cut in CUTS:
        m = np.clip((v - cut) / (1.0 - cut), 0.0, 1.0)
        out.append(max(float(m.sum(axis=a).max()) * voxel_size_units[a] for a in range(3)))
    return out


def haze_cut(scene) -> float:
    """The lowest non-zero isosurface fraction: below it the material draws nothing."""
    fractions = [f for f in scene.flametomo.iso_fractions if f > 0]
    return float(min(fractions)) if fractions else 0.0


def update_material(scene, vol_ob):
    """The haze cut and the scale of the result's emission from the isosurface settings and
    the emission strength (the brightest ray gains about ``emission_strength``)."""
    mat = vol_ob.data.materials[0] if len(vol_ob.data.materials) else None
    if mat is None or mat.node_tree is None or "flametomo_scale" not in mat.node_tree.nodes:
        return
    vmax = float(vol_ob.get("flametomo_max", 1.0))
    cut = haze_cut(scene)
    mat.node_tree.nodes["flametomo_cut"].inputs["From Min"].default_value = cut * vmax
    paths_ = list(vol_ob.get("flametomo_paths", []))
    path = float(np.interp(cut, CUTS, paths_)) if len(paths_) == len(CUTS) else \
        float(vol_ob.get("flametomo_extent", 1.0)) * 0.3         # no table: a third of the box's width
    mat.node_tree.nodes["flametomo_scale"].inputs[1].default_value = \
        scene.flametomo.emission_strength / max(path, 1e-30)


# -----------------------------------------------------------------------------
# A camera that frames the flame (F12 shows it)

VIEW_NAME = "Flame View"


def frame_flame(scene, vol_ob, volume, grid, direction=None, lens=50.0):
    """The "Flame View" camera (made or moved) looking at the flame (the box holding 98 % of
    the emission above the haze cut along each axis), from ``direction`` (from the flame
    to the camera; default: where the first model camera is), at the distance that fits
    that box's bounding sphere into the narrower side of the frame."""
    v = np.asarray(volume, np.float64)
    vmax = float(v.max()) if v.size else 0.0
    m = np.clip(v - haze_cut(scene) * vmax, 0.0, None) if vmax > 0 else np.ones_like(v)
    if not m.any():
        m = np.ones_like(v)
    # the box holding all but 1 % of the drawn emission on each side, along each axis (a few
    # faint voxels far out, reconstruction noise, would otherwise set the framing)
    lo_i, hi_i = [], []
    for a in range(3):
        c = np.cumsum(m.sum(axis=tuple(b for b in range(3) if b != a)))
        c /= c[-1]
        lo_i.append(int(np.searchsorted(c, 0.01)))
        hi_i.append(int(np.searchsorted(c, 0.99)))
    vs, centre_mm = np.asarray(grid.voxel_size, float), np.asarray(grid.center, float)
    first = centre_mm - (np.asarray(v.shape) - 1) / 2.0 * vs
    lo, hi = first + np.array(lo_i) * vs - vs / 2, first + np.array(hi_i) * vs + vs / 2
    k = 1.0 / mm_per_unit(scene)
    centre, radius = (lo + hi) / 2 * k, float(np.linalg.norm(hi - lo)) / 2 * k
    if direction is None:
        cams = sync.camera_objects(scene)
        direction = (np.array(cams[0].matrix_world.translation) - centre) if cams else np.array([0.0, 0.0, -1.0])
    direction = np.asarray(direction, float) / (np.linalg.norm(direction) or 1.0)
    cam_ob = next((ob for ob in result_objects(scene, "VIEW")), None)
    if cam_ob is None:
        cam_ob = bpy.data.objects.new(VIEW_NAME, bpy.data.cameras.new(VIEW_NAME))
        result_collection(scene).objects.link(cam_ob)
        cam_ob.flametomo.role = "VIEW"
    cam = cam_ob.data
    cam.lens, cam.sensor_width, cam.sensor_fit = lens, 36.0, "AUTO"
    r = scene.render
    aspect = (r.resolution_x * r.pixel_aspect_x) / max(r.resolution_y * r.pixel_aspect_y, 1e-9)
    half_fov = np.arctan(18.0 / lens * min(aspect, 1.0 / aspect))     # the narrower side
    distance = radius / np.sin(half_fov) * 1.05
    position = centre + direction * distance
    up = (0.0, 1.0, 0.0) if abs(direction[1]) < 0.9 else (0.0, 0.0, 1.0)
    from ..backend.model.rotation import look_at_rotation
    R = look_at_rotation(position, centre, up)
    from mathutils import Matrix, Vector
    m = Matrix.Identity(4)
    for i in range(3):
        for j in range(3):
            m[i][j] = float(R[i, j])
    m.translation = Vector(position.tolist())
    cam_ob.matrix_world = m
    cam.clip_start, cam.clip_end = max(distance - 2 * radius, distance * 0.01), distance + 4 * radius
    cam.dof.use_dof = False
    return cam_ob


def result_objects(scene, role):
    return [ob for ob in scene.objects if ob.flametomo.role == role]


def load_volume(scene, vdb_path, vmax: float, extent_mm, name="Flame", volume=None, voxel_size_mm=None):
    """The reconstruction ``vdb_path`` as a Volume object (grid ``emission``, an index-to-world
    transform in mm scaled into scene units) with the emission material and isosurfaces at
    ``scene.flametomo.iso_fractions`` of ``vmax``; ``volume`` (the array, with its
    ``voxel_size_mm``) sets the emission's scale from the data (``peak_paths``).  Replaces
    an earlier result, all or nothing: when the new one cannot be made, the earlier one
    stays."""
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
        if volume is not None and voxel_size_mm is not None:
            ob["flametomo_paths"] = peak_paths(volume, [d * k for d in voxel_size_mm])
        vol.display.density = 1.0 / max(vmax, 1e-30)      # the viewport shows the normalized grid
        vol.render.space = "WORLD"             # emission per scene unit (the object's space is mm)
        vol.materials.append(drawing.emission_material(f"{name} emission", vmax, GRID))
        update_isosurfaces(scene)
    return ob


def update_isosurfaces(scene):
    """(Re)make one Volume-to-Mesh isosurface per non-zero fraction of the result's maximum,
    and refresh the emission's haze cut and strength."""
    results = result_objects(scene, "RESULT")
    if not results:
        return
    vol_ob = results[0]
    vmax = float(vol_ob.get("flametomo_max", 1.0))
    update_material(scene, vol_ob)
    existing = {int(ob.get("flametomo_slot", -1)): ob for ob in result_objects(scene, "ISOSURFACE")}
    for slot, (fraction, colour, alpha) in enumerate(zip(scene.flametomo.iso_fractions, ISO_COLOURS, ISO_ALPHA)):
        ob = existing.pop(slot, None)
        if fraction <= 0:
            if ob is not None:
                sync._remove_object(ob)         # with its mesh and material, which nothing else uses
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
            ob.data.materials.append(drawing.surface_material(f"FlameTomo isosurface {slot + 1}", colour, alpha))
        ob.flametomo.fraction = float(fraction)
        ob.modifiers["Isosurface"].threshold = float(fraction) * vmax
        ob.name = f"{vol_ob.name} {fraction * 100:g}%"
    for ob in existing.values():
        sync._remove_object(ob)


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
    from ..backend.files.outputs import RECONSTRUCTION_FILES, open_output_set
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
