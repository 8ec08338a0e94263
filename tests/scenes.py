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
              focal_lengths=(2.8, 3.0, 3.2), rotation=None, offset=None, detector_offset=None):
    """A Table VI plenoptic camera; ``rotation``, ``offset`` (the array's) and
    ``detector_offset`` are written only when given."""
    cam = {"name": name, "kind": "plenoptic", "position": pose(828.0, yaw), "look_at": [0.0, 0.0, 0.0],
           "up": [0.0, 1.0, 0.0], "lens": {"focal_length": 105.0, "radius": 4.5},
           "detector": {"pixels": [pixels, pixels], "pitch": pitch},
           "microlens_array": {"distance_from_lens": 112.0, "distance_to_detector": 2.2, "radius": 0.1,
                               "focal_lengths": list(focal_lengths), "pattern": pattern},
           "model": {"angular_basis": basis, "angular_samples": [k, k]}}
    if rotation is not None:
        cam["microlens_array"]["rotation"] = float(rotation)
    if offset is not None:
        cam["microlens_array"]["offset"] = list(offset)
    if detector_offset is not None:
        cam["detector"]["offset"] = list(detector_offset)
    return cam


def scene(*cameras, shape=(12, 12, 12), voxel=4.0):
    return {"volume": {"shape": list(shape), "voxel_size": [voxel] * 3, "center": [0.0, 0.0, 0.0]},
            "phantom": {"kind": "torch", "supersample": 1},
            "camera": [copy.deepcopy(c) for c in cameras]}


def full_scene(phantom_file=False) -> dict:
    """A scene that sets every field of the table to a value other than its default (the
    phantom's kind and file exclude each other: ``phantom_file`` picks the file)."""
    return {
        "volume": {"shape": [24, 20, 16], "voxel_size": [2.5, 3.0, 3.5], "center": [1.5, -2.0, 12.25]},
        "phantom": ({"file": "volumes/flame.npy"} if phantom_file else {"kind": "ellipsoids"}) | {"supersample": 3},
        "camera": [
            {"name": "plen_a", "kind": "plenoptic", "position": [40.0, 25.0, -820.0], "look_at": [1.5, -2.0, 12.25],
             "up": [0.1, 2.0, 0.0], "lens": {"focal_length": 104.0, "radius": 4.25},
             "detector": {"pixels": [200, 160], "pitch": 0.025, "offset": [0.012, -0.008]},
             "microlens_array": {"distance_from_lens": 111.0, "distance_to_detector": 2.1, "radius": 0.095,
                                 "focal_lengths": [2.8, 3.25], "pattern": "rect", "pitch": 0.22,
                                 "rotation": 0.35, "offset": [0.004, -0.0025]},
             "model": {"angular_basis": "dirac", "angular_samples": [6, 4], "array_pitch": 0.0125,
                       "rotation_oversample": 3},
             "measurement": {"image": "images/plen_a.exr", "weights": "images/plen_a_w.png", "bayer": "green",
                             "orientation": "rotate180", "read_noise": 0.25, "photons_per_unit": 40.0,
                             "frame_offset": -2, "bayer_pattern": "GBRG", "bit_depth": 12, "dark": "images/dark.tif",
                             "white": "images/white.tif", "saturation": 4000.0}},
            {"name": "side-1", "kind": "single_lens", "position": [-700.0, 100.0, 150.0], "look_at": [0.0, 0.0, 0.0],
             "up": [0.0, 0.0, 1.0], "lens": {"focal_length": 31.0, "radius": 2.5},
             "detector": {"pixels": [96, 64], "pitch": 0.03, "distance": 32.5, "offset": [0.045, -0.02]},
             "model": {"angular_basis": "dirac", "angular_samples": [5, 7], "array_pitch": 0.015,
                       "rotation_oversample": 1},
             "measurement": {"image": "side.tif", "bayer": "red", "channel": "R", "orientation": "transpose",
                             "dark_level": 64.0},
             "occluder": [{"distance": 600.0, "shape": "image", "size": [40.0, 30.0], "file": "masks/port.png",
                           "center": [1.0, -2.0], "rotation": 5.0},
                          {"distance": 600.0, "shape": "holes", "size": [30.0, 30.0], "radius": 0.5, "pitch": 2.0},
                          {"distance": 600.0, "shape": "slit", "width": 20.0, "invert": True}]},
            {"name": "coded", "kind": "coded_mask", "position": [0.0, -700.0, 30.0], "look_at": [0.0, 0.0, 10.0],
             "up": [0.0, 0.0, 1.0], "lens": {"focal_length": 30.0, "radius": 3.0},
             "detector": {"pixels": [64, 48], "pitch": 0.03, "distance": 31.5},
             "coded_mask": {"distance_to_detector": 1.5, "file": "masks/coded.png", "cells": [16, 12], "seed": 7,
                            "open_fraction": 0.4},
             "model": {"angular_basis": "pillbox", "angular_samples": [8, 8], "occluder_pitch": 0.05,
                       "rotation_oversample": 2}, "measurement": {"image": "coded.exr", "orientation": "upright"}},
        ],
        "reconstruction": {"iterations": 17, "beta": 0.002, "l1": 0.5, "potential": "huber", "delta": 0.03,
                           "subsets": 2, "estimate_gains": False,
                           "reference_camera": "side-1", "support": "support.npy"},
        "sequence": {"pattern": "frames/{camera}/{frame:05d}.exr", "first": 3, "last": 40, "step": 2,
                     "gain_frames": 4},
        "window": [{"name": "port_a", "center": [0.0, 0.0, -120.0], "normal": [0.0, 0.0, 1.0], "up": [0.0, 0.5, 0.5],
                    "size": [80.0, 60.0]},
                   {"name": "port-b", "center": [-110.0, 10.0, 20.0], "normal": [-1.0, 0.0, 0.2], "up": [0.0, 1.0, 0.0],
                    "size": [50.0, 40.0]}],
    }


def write_scene_files(root, d: dict):
    """``root/scene.toml`` of the scene dict ``d`` and ``root/images/<camera>.exr`` (+ the
    .png preview) of the torch phantom on a 2x finer grid, as ``simulate`` writes them."""
    from flame_tomography.backend.files.io import write_image
    from flame_tomography.backend.model.volume import phantom
    from flame_tomography.backend.scene.scene import Scene
    from flame_tomography.backend.simulate import image_volume
    sc = Scene.from_dict(d)
    (root / "scene.toml").write_text(sc.to_toml())
    images, _ = image_volume(sc, phantom("torch", sc.volume, 2), backend="numpy")
    for n, y in images.items():
        write_image(root / "images" / f"{n}.exr", y)
        write_image(root / "images" / f"{n}.png", y)
    return root


def folder_with_user_files(out):
    """``out`` created with files of a user's (notes.txt, sub/keep.npy) that no run may touch."""
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / "sub").mkdir()
    (out / "sub" / "keep.npy").write_bytes(b"x")
    return out
