#!/usr/bin/env python3
"""The README's pictures, made by the add-on itself (not by hand):

* ``setup.png``: the small three-camera sample scene as the add-on builds it:
  the volume box with the torch phantom inside, the cameras with their fields
  of view (Cycles render; the cameras get stand-in bodies, since a Blender
  camera itself does not render);
* ``microlens_array.png``: the plenoptic camera's microlens array, lenslets
  coloured by focal length, seen from the main lens;
* ``plenoptic_image.png``: the simulated plenoptic image (``plenoptic.sim``),
  whole and a zoom on its microimages;
* ``isosurfaces.png``: the reconstruction from the three simulated images, its
  2 %, 40 % and 70 % isosurfaces in blue, green and red.

    python tools/render_readme_figures.py [--out docs/img] [--samples 48] [--iterations 30]
    blender -b --factory-startup --python tools/render_readme_figures.py -- [same options]
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SCENE = "paper_three_cameras_small"


def _args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(ROOT / "docs" / "img"))
    p.add_argument("--samples", type=int, default=48, help="Cycles samples per pixel")
    p.add_argument("--width", type=int, default=960)
    p.add_argument("--iterations", type=int, default=60, help="reconstruction iterations")
    p.add_argument("--backend", default="opencl", choices=("opencl", "numpy"))
    p.add_argument("--pitch", type=float, default=0.0,
                   help="detector pitch (mm) for every camera; 0 (default) keeps the sample file's")
    return p.parse_args(argv)


def _bpy():
    from blender_session import registered_bpy  # tools/, beside this script
    return registered_bpy("flametomo_figures_")


# -----------------------------------------------------------------------------
# Helpers

def _material(bpy, name, colour, alpha=1.0, emission=0.0):
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    mat.diffuse_color = (*colour, alpha)
    bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Base Color"].default_value = (*colour, 1.0)
    bsdf.inputs["Alpha"].default_value = alpha
    bsdf.inputs["Roughness"].default_value = 0.5
    if emission:
        key = "Emission Color" if "Emission Color" in bsdf.inputs else "Emission"
        bsdf.inputs[key].default_value = (*colour, 1.0)
        bsdf.inputs["Emission Strength"].default_value = emission
    return mat


def _mesh_object(bpy, name, verts, edges=(), faces=(), material=None, wire=None, collection=None):
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(map(float, v)) for v in verts], list(edges), list(faces))
    me.update()
    ob = bpy.data.objects.new(name, me)
    (collection or bpy.context.scene.collection).objects.link(ob)
    if material is not None:
        me.materials.append(material)
    if wire:
        mod = ob.modifiers.new("wire", "WIREFRAME")
        mod.thickness = wire
        mod.use_replace = True
        mod.use_even_offset = True
    return ob


def _look(ob, position, target, up=(0.0, 1.0, 0.0)):
    from mathutils import Matrix, Vector

    from flame_tomography.backend.model.rotation import look_at_rotation
    R = look_at_rotation(position, target, up)
    m = Matrix.Identity(4)
    for i in range(3):
        for j in range(3):
            m[i][j] = float(R[i, j])
    m.translation = Vector(position)
    ob.matrix_world = m


def _render_setup(bpy, args, width, height):
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = args.samples
    scene.cycles.use_denoising = False
    scene.cycles.max_bounces = 4
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.render.image_settings.file_format = "PNG"
    scene.view_settings.view_transform = "Standard"
    world = scene.world or bpy.data.worlds.new("World")
    scene.world = world
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    bg = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Color"].default_value = (0.92, 0.93, 0.95, 1.0)
    bg.inputs["Strength"].default_value = 0.9


def _render(bpy, camera, path):
    scene = bpy.context.scene
    scene.camera = camera
    scene.render.filepath = str(path)
    t = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    print(f"rendered {path} ({time.perf_counter() - t:.0f} s)")


def _sun(bpy, direction=(-0.4, 0.8, -0.5), energy=3.0):
    light = bpy.data.lights.new("sun", "SUN")
    light.energy = energy
    light.angle = math.radians(10)
    ob = bpy.data.objects.new("sun", light)
    bpy.context.scene.collection.objects.link(ob)
    _look(ob, (0.0, 0.0, 0.0), tuple(direction), up=(0.0, 0.0, 1.0) if abs(direction[1]) > 0.9 else (0, 1, 0))
    return ob


def _view_camera(bpy, name, position, target, lens=50.0, ortho=None, up=(0.0, 1.0, 0.0)):
    cam = bpy.data.cameras.new(name)
    cam.lens = lens
    cam.clip_start, cam.clip_end = 1e-4, 100.0
    if ortho:
        cam.type = "ORTHO"
        cam.ortho_scale = ortho
    ob = bpy.data.objects.new(name, cam)
    bpy.context.scene.collection.objects.link(ob)
    _look(ob, position, target, up)
    return ob


# -----------------------------------------------------------------------------

def camera_standins(bpy, scene):
    """A body, a lens and field-of-view edges for each model camera (these render)."""
    from flame_tomography.addon import sync
    from flame_tomography.addon.units import to_units
    from flame_tomography.backend.scene import schema
    body_mat = _material(bpy, "fig body", (0.12, 0.13, 0.15))
    lens_mat = _material(bpy, "fig lens", (0.25, 0.45, 0.85))
    fov_mat = _material(bpy, "fig fov", (0.2, 0.2, 0.22))
    vol = sync.volume_object(scene)
    for ob in sync.camera_objects(scene):
        c = ob.flametomo.camera
        plenoptic = sync.mla_object(ob) is not None
        k = to_units(scene, 1.0)
        w = (90.0 if plenoptic else 50.0) * k
        body = [(sx * w / 2, sy * w / 2, sz) for sx in (-1, 1) for sy in (-1, 1)
                for sz in (0.02 * w, 1.6 * w)]
        faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        b = _mesh_object(bpy, f"fig {ob.name} body", body, faces=faces, material=body_mat)
        b.matrix_world = ob.matrix_world
        r = c.lens_radius * k * 2.5
        ring = [(r * math.cos(a), r * math.sin(a), -0.002 * w) for a in np.linspace(0, 2 * math.pi, 32, endpoint=False)]
        ln = _mesh_object(bpy, f"fig {ob.name} lens", ring, faces=[tuple(range(32))], material=lens_mat)
        ln.matrix_world = ob.matrix_world
        # field of view: the sensor's corners through the lens centre, out to the volume
        plane = schema.parse_camera(sync.camera_dict(ob, scene), 0)[0].lens_to_detector
        depth = (ob.matrix_world.translation - vol.matrix_world.translation).length * 1.12
        hs, ht = c.pixels[0] * c.pitch / 2 * k, c.pixels[1] * c.pitch / 2 * k
        far = [(-sx * hs * depth / (plane * k), -sy * ht * depth / (plane * k), -depth)
               for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        verts = [(0.0, 0.0, 0.0)] + far
        edges = [(0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)]
        fov = _mesh_object(bpy, f"fig {ob.name} fov", verts, edges=edges, material=fov_mat, wire=None)
        fov.modifiers.new("skin", "SKIN")
        for v in fov.data.skin_vertices[0].data:
            v.radius = (0.0012, 0.0012)
        fov.matrix_world = ob.matrix_world


def phantom_surface(bpy, scene, tmp):
    """The torch phantom's 30 % isosurface (what the cameras look at)."""
    from flame_tomography.addon import sync
    from flame_tomography.addon.units import to_units
    from flame_tomography.backend.files.io import write_vdb
    from flame_tomography.backend.model.volume import phantom
    sc = sync.scene_from_blender(scene)
    x = phantom("torch", sc.volume, supersample=2)
    path = Path(tmp) / "phantom.vdb"
    write_vdb(path, x, sc.volume.voxel_size, sc.volume.center, grid_name="density")
    vol = bpy.data.volumes.new("phantom")
    vol.filepath = str(path)
    vol_ob = bpy.data.objects.new("phantom", vol)
    scene.collection.objects.link(vol_ob)
    vol_ob.scale = (to_units(scene, 1.0),) * 3
    vol_ob.hide_render = True
    ob = _mesh_object(bpy, "phantom surface", [], material=_material(bpy, "fig flame", (1.0, 0.45, 0.08),
                                                                       emission=0.6))
    mod = ob.modifiers.new("iso", "VOLUME_TO_MESH")
    mod.object = vol_ob
    mod.grid_name = "density"
    mod.threshold = 0.3 * float(x.max())
    mod.use_smooth_shade = True
    return ob


def box_wire(bpy, scene):
    from flame_tomography.addon import sync
    box = sync.volume_object(scene)
    ob = bpy.data.objects.new("fig box", box.data)
    scene.collection.objects.link(ob)
    ob.matrix_world = box.matrix_world
    mod = ob.modifiers.new("wire", "WIREFRAME")
    mod.thickness = 0.012                 # relative to the box's unit mesh (object scale applies)
    mod.use_replace = True
    ob.data.materials.clear()
    ob.data.materials.append(_material(bpy, "fig box", (0.35, 0.35, 0.38)))
    return ob


def hide_all_but(bpy, keep):
    for ob in bpy.context.scene.objects:
        if ob.type in ("MESH", "VOLUME"):
            ob.hide_render = ob not in keep


def save_plenoptic_image(image: np.ndarray, path: Path, zoom_px=64, scale=4):
    """The whole image beside a zoom on its centre (nearest-neighbour), normalized to the
    maximum, as a 16-bit PNG."""
    from flame_tomography.backend.files.io import write_image
    rows, cols = image.shape
    img = image / max(float(image.max()), 1e-30)
    r0, c0 = rows // 2 - zoom_px // 2, cols // 2 - zoom_px // 2
    crop = img[r0:r0 + zoom_px, c0:c0 + zoom_px]
    crop = np.kron(crop, np.ones((scale, scale)))
    full = np.kron(img, np.ones((max(1, crop.shape[0] // rows),) * 2)) if crop.shape[0] > rows else img
    h = max(full.shape[0], crop.shape[0])
    canvas = np.ones((h, full.shape[1] + 16 + crop.shape[1]), np.float32)
    canvas[:full.shape[0], :full.shape[1]] = full
    canvas[:crop.shape[0], full.shape[1] + 16:] = crop
    # mark the zoomed region on the whole image
    f = full.shape[0] / rows
    rr0, rr1, cc0, cc1 = int(r0 * f), int((r0 + zoom_px) * f), int(c0 * f), int((c0 + zoom_px) * f)
    canvas[rr0:rr1, [cc0, cc1 - 1]] = 1.0
    canvas[[rr0, rr1 - 1], cc0:cc1] = 1.0
    write_image(path, canvas)


def main() -> int:
    args = _args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bpy = _bpy()
    from mathutils import Vector

    from flame_tomography.addon import results, sync
    from flame_tomography.addon.operators import reconstruct
    from flame_tomography.addon.units import to_units
    tmp = tempfile.mkdtemp(prefix="flametomo_fig_")
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    assert bpy.ops.flametomo.load_sample_scene(name=SCENE) == {"FINISHED"}
    scene.flametomo.backend = args.backend
    scene.flametomo.output_dir = tmp
    if args.pitch > 0:
        for ob in sync.camera_objects(scene):
            ob.flametomo.camera.pitch = args.pitch
    w = args.width
    _render_setup(bpy, args, w, int(w * 0.5625))
    _sun(bpy)

    # 1. the set-up
    camera_standins(bpy, scene)
    surf = phantom_surface(bpy, scene, tmp)
    box = box_wire(bpy, scene)
    view = _view_camera(bpy, "fig view", (0.75, 0.6, 0.25), (0.0, -0.03, -0.4), lens=30.0)
    setup_objects = [ob for ob in scene.objects if ob.name.startswith("fig ") or ob == surf]
    setup_objects += [ob for ob in scene.objects if ob.flametomo.role == "MLA"]
    hide_all_but(bpy, setup_objects)
    _render(bpy, view, out / "setup.png")

    # 2. the microlens array, from the main lens (orthographic, a few lenslets across)
    plen = next(ob for ob in sync.camera_objects(scene) if sync.mla_object(ob) is not None)
    mla = sync.mla_object(plen)
    hide_all_but(bpy, [mla])
    mw = plen.matrix_world
    c = plen.flametomo.camera
    k = to_units(scene, 1.0)
    eye = mw @ Vector((0.0, 0.0, (c.mla_distance_from_lens - 5.0) * k))
    target = mw @ Vector((0.0, 0.0, c.mla_distance_from_lens * k))
    up = tuple(mw.to_3x3().col[1])
    _render_setup(bpy, args, w, int(w * 0.5625))
    bg = next(n for n in scene.world.node_tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Strength"].default_value = 0.35
    mla_view = _view_camera(bpy, "fig mla view", tuple(eye), tuple(target), ortho=2.4 * k, up=up)
    front = _sun(bpy, direction=tuple(target - eye), energy=1.2)
    _render(bpy, mla_view, out / "microlens_array.png")
    front.hide_render = True
    bg.inputs["Strength"].default_value = 0.9

    # 3. the simulated plenoptic image
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    sim = results.image_to_array(bpy.data.images["plenoptic.sim"])
    save_plenoptic_image(sim, out / "plenoptic_image.png")
    print(f"wrote {out / 'plenoptic_image.png'}")

    # 4. the reconstruction's isosurfaces
    scene.flametomo.iterations = args.iterations
    job = reconstruct.ReconstructJob.from_blender(scene)
    t = time.perf_counter()
    job.run()
    print(f"reconstructed {args.iterations} iterations in {time.perf_counter() - t:.0f} s ({job.state})")
    for level, text in job.finish(bpy.context):
        print(level, text)
    isos = [ob for ob in scene.objects if ob.flametomo.role == "ISOSURFACE"]
    hide_all_but(bpy, isos + [box])
    _render_setup(bpy, args, w, int(w * 0.75))
    iso_view = _view_camera(bpy, "fig iso view", (0.16, 0.11, -0.2), (0.0, 0.0, 0.0), lens=50.0)
    _render(bpy, iso_view, out / "isosurfaces.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
