"""Cycles renders of a model camera, in the model's units: images the project's model did not
make, for the tests that need independent data of single-lens cameras.

The Blender camera is the one the add-on makes from the model camera (``sync.build_scene``:
lens = the lens-detector distance D, focus on the thin-lens conjugate, aperture radius R), so
Cycles traces the model's ray geometry exactly: every ray from a point of the pixel passes a
point of the lens disk and the conjugate point on the plane in focus.  The emitter is the
volume as an OpenVDB grid (``io.write_vdb``) with an emission-only material.  Cycles then
returns, per pixel, the radiance averaged over the pixel (box filter of one pixel) and the
aperture disk, ``L̄``; the model's pixel (docs/model.md "Images") is

    y = ∫_pixel ∫ L du dv ds dt = L̄ · pitch² · πR²/D²

because at a fixed detector point the ray slopes ``u' = (s_d - s_L)/D`` sweep ``dA_lens/D²``
(``model_units``).  Blender lengths are scene units of ``mm_per_unit`` mm, so an emission
density of ``x`` per mm is ``x · mm_per_unit`` per scene unit (the material's strength).
Cycles differs from the model where it should: it samples a trilinear interpolation of the
voxel values (the model: boxes), traces exact perspective rather than paraxial rays, and
marches the volume in steps (``step_rate``, a fraction of a voxel).

``render_camera`` runs Blender (the ``bpy`` module) in a subprocess, so any test can call
it; ``render_in_blender`` does the same inside a process that has the add-on registered.
Images are upright (row 0 the top), as Blender writes files.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

GRID = "emission"
THREADS = 2
#: seconds of the last ``render_camera``: "render" (Cycles alone) and "total" (with Blender's start)
LAST_TIMES: dict[str, float] = {}


def model_units(radiance: np.ndarray, camera) -> np.ndarray:
    """Cycles' pixel values (mean radiance over pixel and aperture, per mm of the model's
    emission) → the model's pixel values: × pitch² · πR²/D² (see the module doc)."""
    D = camera.lens_to_detector
    return np.asarray(radiance, np.float64) * camera.pitch ** 2 * math.pi * camera.lens_radius ** 2 / D ** 2


def render_camera(scene, camera_name: str, volume: np.ndarray, grid=None, samples: int = 128, seed: int = 0,
                  step_rate: float = 0.25, unit_scale: float = 1.0, timeout: float = 300.0) -> np.ndarray:
    """Cycles image (rows, cols), float64, upright, in the model's units, of ``volume`` (an
    emission density per mm on ``grid``, default the scene's) seen by the scene's camera
    ``camera_name``.  ``step_rate``: the volume step as a fraction of a voxel; ``unit_scale``:
    Blender's unit scale (metres per scene unit).  Blender runs in a subprocess."""
    import flame_tomography
    from flame_tomography.backend.files.io import write_vdb
    from flame_tomography.backend.model.cameras import SingleLensCamera
    grid = grid or scene.volume
    if not isinstance(scene.camera(camera_name), SingleLensCamera):
        raise ValueError(f"camera {camera_name!r}: Cycles renders single-lens cameras only (no microlens arrays)")
    if tuple(np.shape(volume)) != tuple(grid.shape):
        raise ValueError(f"volume of shape {np.shape(volume)} on a grid of {tuple(grid.shape)} voxels")
    with tempfile.TemporaryDirectory(prefix="flametomo_cycles_") as tmp:
        tmp = Path(tmp)
        if not write_vdb(tmp / "volume.vdb", volume, grid.voxel_size, grid.center, grid_name=GRID):
            raise RuntimeError("no OpenVDB module: Cycles renders need the bpy wheel")
        job = {"scene": scene.to_dict(), "base_dir": str(scene.base_dir), "camera": camera_name,
               "vdb": str(tmp / "volume.vdb"), "voxel": float(min(grid.voxel_size)), "samples": int(samples),
               "seed": int(seed),
               "step_rate": float(step_rate), "unit_scale": float(unit_scale), "out": str(tmp / "render.npy")}
        (tmp / "job.json").write_text(json.dumps(job))
        root = str(Path(flame_tomography.__file__).resolve().parent.parent)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])),
                   BLENDER_USER_RESOURCES=str(tmp / "blender_user"))
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, str(Path(__file__).resolve()), str(tmp / "job.json")], env=env,
                              capture_output=True, text=True, timeout=timeout)
        if done.returncode != 0:
            raise RuntimeError(f"Cycles render failed ({done.returncode}):\n{done.stdout[-3000:]}\n"
                               f"{done.stderr[-3000:]}")
        radiance = np.load(tmp / "render.npy")
        LAST_TIMES["total"] = time.perf_counter() - t0
        LAST_TIMES["render"] = float(json.loads((tmp / "render.json").read_text())["render_s"])
    return model_units(radiance, scene.camera(camera_name))


# -- inside Blender -------------------------------------------------------------------------------

def emission_material(bpy, mm_per_unit: float):
    """Emission only, white, of strength (grid value per mm) × mm per scene unit."""
    mat = bpy.data.materials.new("cycles_render emission")
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    attr = nt.nodes.new("ShaderNodeAttribute")
    attr.attribute_name = GRID
    scale = nt.nodes.new("ShaderNodeMath")
    scale.operation = "MULTIPLY"
    scale.inputs[1].default_value = mm_per_unit
    emit = nt.nodes.new("ShaderNodeEmission")
    emit.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(attr.outputs["Fac"], scale.inputs[0])
    nt.links.new(scale.outputs[0], emit.inputs["Strength"])
    nt.links.new(emit.outputs["Emission"], out.inputs["Volume"])
    return mat


def setup_scene(bpy, sc, camera_name: str, vdb_path, voxel_mm: float, samples: int, seed: int,
                step_rate: float, unit_scale: float = 1.0):
    """The current Blender scene made into the render of ``sc``'s camera ``camera_name``
    (the add-on registered): the add-on's objects for ``sc``, the volume, Cycles settings
    for a measurement (box filter, no denoising or adaptive sampling, Standard view, a black
    world).  Returns the Blender camera object."""
    from flame_tomography.addon import sync
    from flame_tomography.addon.units import mm_per_unit
    s = bpy.context.scene
    s.unit_settings.scale_length = unit_scale
    sync.build_scene(s, sc)
    cam_ob = next(ob for ob in sync.camera_objects(s) if sync.model_name(ob) == camera_name)
    k = mm_per_unit(s)
    vol = bpy.data.volumes.new("cycles_render volume")
    vol.filepath = str(Path(vdb_path).resolve())
    vol.render.precision = "FULL"
    vol.render.clipping = 0.0                 # the default (1e-3) drops dim voxels
    # world space: the emission strength is per scene unit of path and the step in scene units
    # (object space would count both in the grid's mm, whatever the object's scale)
    vol.render.space = "WORLD"
    vol.render.step_size = voxel_mm * step_rate / k
    vol.materials.append(emission_material(bpy, k))
    ob = bpy.data.objects.new("cycles_render volume", vol)
    s.collection.objects.link(ob)
    ob.scale = (1.0 / k,) * 3                 # the file's transform is in mm
    world = bpy.data.worlds.new("black")
    s.world = world
    world.color = (0.0, 0.0, 0.0)
    if world.node_tree is not None:
        bg = world.node_tree.nodes.get("Background")
        if bg is not None:
            bg.inputs["Strength"].default_value = 0.0
    cam = sc.camera(camera_name)
    s.camera = cam_ob
    r = s.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y = cam.pixels
    r.resolution_percentage = 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.film_transparent = False
    r.threads_mode = "FIXED"
    r.threads = THREADS
    r.use_persistent_data = False
    c = s.cycles
    c.device = "CPU"
    c.samples = int(samples)
    c.seed = int(seed)
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.pixel_filter_type = "BOX"
    c.filter_width = 1.0
    c.max_bounces = c.volume_bounces = c.diffuse_bounces = c.glossy_bounces = c.transmission_bounces = 0
    c.volume_step_rate = 1.0                 # the volume's own step_size rules
    c.volume_max_steps = 100000
    c.volume_biased = True                   # ray marching: emission integrated along the ray
    v = s.view_settings
    v.view_transform = "Standard"
    v.look = "None"
    v.exposure = 0.0
    v.gamma = 1.0
    im = r.image_settings
    im.file_format = "OPEN_EXR"
    im.color_depth = "32"
    im.color_mode = "RGB"
    return cam_ob


def render_in_blender(bpy, out_dir, name="render") -> np.ndarray:
    """Render the current scene to ``out_dir/<name>.exr`` (linear float) and return its red
    channel (rows, cols) float64, upright (the file's row 0 is the picture's top)."""
    from flame_tomography.backend.files.io import read_image
    path = Path(out_dir) / f"{name}.exr"
    bpy.context.scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    return read_image(path, channel="R").astype(np.float64)


def _main(job_path: str) -> int:
    import bpy

    import flame_tomography
    from flame_tomography.backend.scene.scene import Scene
    job = json.loads(Path(job_path).read_text())
    flame_tomography.register()
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    sc = Scene.from_dict(job["scene"], base_dir=job["base_dir"])
    setup_scene(bpy, sc, job["camera"], job["vdb"], job["voxel"], job["samples"], job["seed"], job["step_rate"],
                job["unit_scale"])
    t0 = time.perf_counter()
    radiance = render_in_blender(bpy, Path(job["out"]).parent)
    np.save(job["out"], radiance)
    Path(job["out"]).with_suffix(".json").write_text(json.dumps({"render_s": time.perf_counter() - t0}))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1]))
