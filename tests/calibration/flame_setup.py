"""Flame images for the calibration's end-to-end checks: the calibration set-up's cameras
binned to 96² pixels (same sensor, same poses), a 100 mm box on 24³ voxels, the plume
phantom on 48³ imaged by the independent Monte Carlo tracer from the cameras' TRUE poses and
recorded with gains and noise (``experiments/recorded.py``; traced once, then cached)."""
from __future__ import annotations

import copy

import calib_setup

from flame_tomography.backend.model.volume import VolumeGrid, phantom
from flame_tomography.experiments import recorded

N = 24
PIXELS = 96
GAINS = {"center": 1.0, "left": 0.8, "right": 1.25}
SPP = 64


def binned(scene_dict: dict, pixels: int = PIXELS, n: int = N) -> dict:
    """The same cameras (poses, optics, sensor size) with ``pixels``² pixels, on ``n``³ voxels."""
    d = copy.deepcopy(scene_dict)
    d["volume"] = {"shape": [n] * 3, "voxel_size": [100.0 / n] * 3}
    for cam in d["camera"]:
        size = cam["detector"]["pitch"] * cam["detector"]["pixels"][0]
        cam["detector"]["pixels"] = [pixels, pixels]
        cam["detector"]["pitch"] = size / pixels
        if "offset" in cam["detector"]:
            cam["detector"]["offset"] = list(cam["detector"]["offset"])
    return d


def flame(true_dict: dict, cache_dir, kind: str = "plume", seed: int = 8) -> recorded.Recording:
    """Tracer images of phantom ``kind`` by the cameras of ``true_dict`` (binned), recorded."""
    d = binned(true_dict)
    grid = VolumeGrid((N,) * 3, (100.0 / N,) * 3)
    fine_grid = grid.refined(2)
    fine = phantom(kind, fine_grid, supersample=2)
    return recorded.record_with_tracer(d, fine, fine_grid, GAINS, {n: SPP for n in GAINS}, seed=seed,
                                       cache_dir=cache_dir)


__all__ = ["binned", "flame", "calib_setup"]
