"""Simulated camera images of a scene's volume (``flame-tomography simulate``): the source
volume, every camera's image (``model.imaging``) and the output set they are written as."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .files.io import FileFormatError, write_image, write_json
from .files.output_set import OutputSet

# SimulationWarning, image_warnings: a simulation's warnings, which the command line and the add-on catch from here
from .model.imaging import Noise, SimulationWarning, camera_image, camera_model, image_warnings  # noqa: F401
from .model.resources import check_cameras, check_phantom
from .model.volume import VolumeGrid, phantom, read_volume_on_grid
from .progress import Progress
from .scene.scene import Scene

# Emission whose total would overflow the float32 sums of the forward model.
FLOAT32_SAFE_TOTAL = 1e36


def source_volume(scene: Scene, volume_file=None) -> tuple[np.ndarray, VolumeGrid]:
    """The volume to image and its grid: a file on the scene's grid or an integer
    refinement of it (a finer grid over the same box; a .npy by its shape, a .vdb by its
    transform, see ``model.volume.read_volume_on_grid``) or the scene's phantom."""
    if volume_file is None and scene.phantom.file:
        volume_file = scene.resolve(scene.phantom.file)
    if volume_file is not None:
        x = read_volume_on_grid(volume_file, scene.volume, refine=True)
        factor = x.shape[0] // scene.volume.shape[0]
        if x.max() <= 0:
            raise FileFormatError(f"{volume_file}: the volume is empty (no positive voxel)")
        if x.min() < 0:
            raise FileFormatError(f"{volume_file}: negative emission ({x.min():g}); emission must be >= 0")
        total = float(np.sum(x))
        if not total < FLOAT32_SAFE_TOTAL:
            raise FileFormatError(f"{volume_file}: emission values up to {x.max():g} (total {total:g}) would "
                                  f"overflow the model's float32 arithmetic (total limit {FLOAT32_SAFE_TOTAL:g}); "
                                  f"scale the volume down (the images scale with it)")
        return x, scene.volume.refined(factor)
    assert scene.phantom.kind is not None          # the scene has a phantom kind whenever it has no file
    grid = scene.volume.refined(scene.phantom.supersample)
    return phantom(scene.phantom.kind, grid, supersample=2), grid


def simulate(scene: Scene, volume_file=None, noise: Noise | None = None, backend: str = "opencl",
             device=None, cameras=None, progress: Progress | None = None):
    """Images of the source volume (a file or the scene's phantom, see ``source_volume``)
    for each camera. Returns (images, timings).  Work that would not fit in memory is refused
    before any (``resources.ResourceError``); degenerate images warn (``SimulationWarning``)."""
    if volume_file is None and not scene.phantom.file:
        fine = scene.volume.refined(scene.phantom.supersample)
        check_phantom(fine)
        check_cameras([scene.camera(n) for n in (cameras or scene.camera_names)], fine, backend, device)
    x, grid = source_volume(scene, volume_file)
    return image_volume(scene, x, grid, noise, backend=backend, device=device, cameras=cameras,
                        progress=progress)


def image_volume(scene: Scene, x: np.ndarray, grid: VolumeGrid | None = None, noise: Noise | None = None,
                 backend: str = "opencl", device=None, cameras=None, progress: Progress | None = None):
    """Images of the volume ``x`` on ``grid`` (default: the scene's grid refined by the
    integer factor ``x.shape[0] // [volume].shape[0]``) for each camera, float32, with
    ``noise`` if given. Returns (images, timings). The one place that images a volume
    with every camera: ``simulate`` and the experiments call it."""
    if grid is None:
        grid = scene.volume.refined(x.shape[0] // scene.volume.shape[0])
    names = list(cameras or scene.camera_names)
    progress = progress or Progress(len(names), "simulate", enabled=False)
    rng = np.random.default_rng(noise.seed) if noise else None
    images, timings = {}, {}
    check_cameras([scene.camera(n) for n in names], grid, backend, device)    # all, before the first
    for name in names:
        t0 = time.perf_counter()
        A = camera_model(scene.camera(name), grid, backend, device)
        t1 = time.perf_counter()
        images[name] = camera_image(name, A, x, noise, rng)
        timings[name] = {"setup_s": t1 - t0, "forward_s": time.perf_counter() - t1}
        progress.step(name)
    return images, timings


def simulation_family(out_dir) -> set:
    """The files of a simulation's set in ``out_dir``: manifest.json and the images its
    current manifest lists (an old set's cameras are replaced with it)."""
    family = {"manifest.json"}
    try:
        old = json.loads((Path(out_dir) / "manifest.json").read_text())
        for cam in old.get("cameras", []):
            family |= {str(cam[k]) for k in ("image", "preview") if isinstance(cam.get(k), str)
                       and "/" not in cam[k] and "\\" not in cam[k] and not cam[k].startswith(".")}
    except (OSError, ValueError, AttributeError, TypeError):
        pass
    return family


def open_simulation_output(out_dir) -> OutputSet:
    """The output folder of a simulation, checked writable and locked (before any work)."""
    return OutputSet(out_dir, simulation_family(out_dir)).open()


def write_outputs(scene: Scene, images: dict, timings: dict, out_dir, extra: dict | None = None) -> Path:
    """<camera>.exr (float32, exact), <camera>.png (preview) and manifest.json in ``out_dir``,
    replaced as one set (``output_set``): a failed write is an ``OutputError`` naming the
    file and the reason, and the folder keeps its old set.  ``out_dir`` may be an opened
    ``OutputSet`` (``open_simulation_output``, to check the folder before simulating)."""
    own = not isinstance(out_dir, OutputSet)
    outset = open_simulation_output(out_dir) if own else out_dir
    try:
        cams = []
        for name, img in images.items():
            c = scene.camera(name)
            outset.write(f"{name}.exr", lambda p, img=img: write_image(p, img))
            outset.write(f"{name}.png", lambda p, img=img: write_image(p, img))
            cams.append({"name": name, "kind": c.kind, "image": f"{name}.exr", "preview": f"{name}.png",
                         "shape": list(img.shape), "sum": float(img.sum()), "max": float(img.max()),
                         "angular_basis": c.model.angular_basis,
                         "angular_samples": list(c.model.angular_samples), "timings": timings.get(name, {})})
        manifest = {"cameras": cams, "volume": scene.to_dict()["volume"]} | (extra or {})
        path = outset.write("manifest.json", lambda p: write_json(p, manifest))
        outset.commit()
    finally:
        if own:
            outset.close()
    return path
