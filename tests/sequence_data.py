"""A flame that rises and flickers, imaged frame by frame (the sequence tests and bench).

Three single-lens cameras (head-on, −40°, +45°; 32² pixels, in focus at the centre) around
a 12³ grid of 0.5 mm voxels.  Frame ``k``'s flame is two ellipsoids moved up by
``RISE_MM · k`` and scaled by ``1 + 0.3 sin(1.3 k)`` (the flicker), voxelized on a grid
twice as fine (2³ midpoints per fine voxel) and imaged by the independent Monte Carlo
tracer (``oracles/mc_tracer.py``), never by the project's model; then recorded as cameras
record it (``experiments/recorded.record``): gains 1, 0.8, 1.25, Poisson shot noise and
Gaussian read noise (negative pixels).  Tracer images are cached in a folder under a hash of
their inputs (``recorded.trace``), so only the first run traces them (~0.2 s a camera).
``write_sequence`` writes the frames as a user brings them: ``images/<camera>/<nnnn>.tif``
(float32) and a scene with ``[sequence]``.
"""
from __future__ import annotations

import copy
from pathlib import Path

import mc_study
import numpy as np

from flame_tomography.backend.model.volume import Ellipsoid, VolumeGrid, downsample, voxelize
from flame_tomography.experiments import recorded

SHAPE, VOXEL = (12, 12, 12), 0.5
FRAMES = 6
RISE_MM = 0.25
GAINS = {"front": 1.0, "left": 0.8, "right": 1.25}
YAWS = {"front": 0.0, "left": -40.0, "right": 45.0}
SPP = 32
#: a small problem: few iterations (every frame the same number)
RECONSTRUCTION = {"iterations": 15}


def single_lens(name: str, yaw_deg: float, distance: float = 300.0, pixels: int = 32, field: float = 8.0) -> dict:
    """A single-lens camera in focus at the volume's centre, yawed about +y, ``field`` mm across."""
    return recorded.focused_single_lens(name, yaw_deg, distance, pixels, field)


def scene_dict(pattern: str = "images/{camera}/{frame:04d}.tif", last: int = FRAMES - 1, **sequence) -> dict:
    cams = [single_lens(n, yaw) for n, yaw in YAWS.items()]
    return {"volume": mc_study.volume_section(SHAPE, VOXEL), "camera": cams,
            "reconstruction": dict(RECONSTRUCTION),
            "sequence": {"pattern": pattern, "first": 0, "last": last} | sequence}


def fine_grid() -> VolumeGrid:
    return VolumeGrid(tuple(2 * n for n in SHAPE), (VOXEL / 2,) * 3)


def flame(k: int, grid: VolumeGrid | None = None) -> np.ndarray:
    """Frame ``k``'s emission on ``grid`` (default: the fine grid)."""
    rise, amp = RISE_MM * k, 1.0 + 0.3 * np.sin(1.3 * k)
    shapes = [Ellipsoid((0.0, -1.0 + rise, 0.0), (0.9, 1.3, 0.9), amp),
              Ellipsoid((0.5, -0.2 + rise, 0.2), (0.5, 0.7, 0.5), 0.6 * amp)]
    return voxelize(shapes, grid or fine_grid(), 2)


def truth(k: int) -> np.ndarray:
    """Frame ``k``'s flame averaged onto the reconstruction grid."""
    return downsample(flame(k), 2)


def recorded_frames(cache_dir: Path | None, frames: int = FRAMES) -> list[dict]:
    """Per frame: camera -> the recorded upright image (gain, shot and read noise)."""
    d = scene_dict()
    fine = fine_grid()
    out = []
    for k in range(frames):
        vol = flame(k)
        rng = np.random.default_rng(1000 + k)
        images = {}
        for i, cam in enumerate(d["camera"]):
            y, _, _, _ = recorded.trace(d, cam["name"], vol, fine, SPP, 17 * k + i, cache_dir)
            images[cam["name"]] = recorded.record(recorded.camera_file(y, cam), GAINS[cam["name"]], rng,
                                                  read_noise=0.01, peak_photons=3000.0)[0]
        out.append(images)
    return out


def write_sequence(root: Path, frames: list[dict], multi_page: bool = False, **sequence) -> Path:
    """``root/scene.toml`` and the frames' files; returns the scene's path."""
    from flame_tomography.backend.files.io import write_image
    from flame_tomography.backend.scene.scene import Scene
    root = Path(root)
    pattern = "images/{camera}.tif" if multi_page else "images/{camera}/{frame:04d}.tif"
    d = scene_dict(pattern, last=len(frames) - 1, **sequence)
    for cam in d["camera"]:
        name = cam["name"]
        if multi_page:
            write_pages(root / "images" / f"{name}.tif", [f[name] for f in frames])
        else:
            for k, f in enumerate(frames):
                write_image(root / "images" / name / f"{k:04d}.tif", f[name])
    (root / "scene.toml").write_text(Scene.from_dict(copy.deepcopy(d)).to_toml())
    return root / "scene.toml"


def write_pages(path: Path, images: list) -> None:
    """A multi-page float32 TIFF (one page per image), as high-speed cameras' software writes one."""
    from flame_tomography.backend.files.io import _oiio
    oiio = _oiio()
    path.parent.mkdir(parents=True, exist_ok=True)
    out = oiio.ImageOutput.create(str(path))
    specs = [oiio.ImageSpec(im.shape[1], im.shape[0], 1, "float") for im in images]
    if out is None or not out.open(str(path), specs):
        raise OSError(f"{path}: {oiio.geterror()}")
    for k, im in enumerate(images):
        if k and not out.open(str(path), specs[k], "AppendSubimage"):
            raise OSError(f"{path}: {oiio.geterror()}")
        if not out.write_image(np.ascontiguousarray(im, np.float32)[:, :, None]):
            raise OSError(f"{path}: {out.geterror()}")
    out.close()
