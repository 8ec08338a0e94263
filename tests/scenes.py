"""Small scene dicts for tests (the scene-file schema), with thin-lens focusing."""
from __future__ import annotations

import copy

import numpy as np


def focus_distance(f, v):
    return 1.0 / (1.0 / f - 1.0 / v)


def pose(distance, yaw_deg=0.0, pitch_deg=0.0, target=(0.0, 0.0, 0.0)):
    """Camera position ``distance`` from ``target``, looking at it; yaw about +y, pitch about x."""
    y, p = np.radians(yaw_deg), np.radians(pitch_deg)
    d = np.array([np.sin(y) * np.cos(p), np.sin(p), -np.cos(y) * np.cos(p)])
    return [float(v) for v in np.asarray(target) + distance * d]


def single_lens(name="cam", pixels=48, pitch=0.04, yaw=0.0, pitch_deg=0.0, basis="pillbox", k=8,
                defocus=0.0, target=(0.0, 0.0, 0.0)):
    f, D = 30.0, 31.3
    dist = focus_distance(f, D) + defocus
    return {"name": name, "kind": "single_lens", "position": pose(dist, yaw, pitch_deg, target),
            "look_at": list(target), "up": [0.0, 1.0, 0.0],
            "lens": {"focal_length": f, "radius": 5.0},
            "detector": {"pixels": [pixels, pixels], "pitch": pitch, "distance": D},
            "model": {"angular_basis": basis, "angular_samples": [k, k]}}


def plenoptic(name="plen", pixels=64, pitch=0.02, yaw=0.0, basis="pillbox", k=8, pattern="hex",
              focal_lengths=(2.8, 3.0, 3.2)):
    return {"name": name, "kind": "plenoptic", "position": pose(828.0, yaw), "look_at": [0.0, 0.0, 0.0],
            "up": [0.0, 1.0, 0.0], "lens": {"focal_length": 105.0, "radius": 4.5},
            "detector": {"pixels": [pixels, pixels], "pitch": pitch},
            "microlens_array": {"distance_from_lens": 112.0, "distance_to_detector": 2.2, "radius": 0.1,
                                "focal_lengths": list(focal_lengths), "pattern": pattern},
            "model": {"angular_basis": basis, "angular_samples": [k, k]}}


def scene(*cameras, shape=(12, 12, 12), voxel=4.0):
    return {"volume": {"shape": list(shape), "voxel_size": [voxel] * 3, "center": [0.0, 0.0, 0.0]},
            "phantom": {"kind": "torch", "supersample": 1},
            "camera": [copy.deepcopy(c) for c in cameras]}
