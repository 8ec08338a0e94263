"""Tiny set-ups for the design tests (scene dicts, the schema's keys)."""
from __future__ import annotations

import scenes


def two_cameras(shape=(8, 8, 8), voxel=4.0, pixels=24, k=2, yaw=30.0) -> dict:
    """Two single-lens cameras at ±``yaw`` about y, focused on the centre of a small volume."""
    a = scenes.single_lens("left", pixels=pixels, pitch=0.08, yaw=-yaw, k=k)
    b = scenes.single_lens("right", pixels=pixels, pitch=0.08, yaw=yaw, k=k)
    d = scenes.scene(a, b, shape=shape, voxel=voxel)
    d["phantom"] = {"kind": "torch", "supersample": 1}
    # β: the schema's default (reconstruct's); known gains and every voxel free keep the explicit
    # matrices of the dense checks the whole problem
    d["reconstruction"] = {"potential": "quadratic", "support": "none", "estimate_gains": False}
    return d


def one_plenoptic(shape=(8, 8, 8), voxel=4.0) -> dict:
    d = scenes.scene(scenes.plenoptic("plen", pixels=64, pitch=0.02, k=3), shape=shape, voxel=voxel)
    d["phantom"] = {"kind": "torch", "supersample": 1}
    return d


def three_cameras(shape=(8, 8, 8), voxel=2.0) -> dict:
    """The paper's set-up in small: a plenoptic camera head-on (its field of view covers the
    box) and two single-lens cameras at ±30° about y, with reconstruct's defaults."""
    d = scenes.scene(scenes.plenoptic("plen", pixels=96, pitch=0.02, k=3),
                     scenes.single_lens("left", pixels=24, pitch=0.08, yaw=-30.0, k=2),
                     scenes.single_lens("right", pixels=24, pitch=0.08, yaw=30.0, k=2), shape=shape, voxel=voxel)
    d["phantom"] = {"kind": "torch", "supersample": 1}
    return d
