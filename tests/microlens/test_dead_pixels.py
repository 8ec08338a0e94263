"""Dead pixels of a plenoptic white image down the microimages' rims
(``measurements.dead_pixels``): an analytic white image — not the model's, not the tracer's —
of the small Table VI array, turned, with the three focal-length types' microimages of three
sizes, soft-edged disks integrated over the pixels, vignetting, Poisson and read noise; dead
pixels placed in the cores and on the rims at 12–40 % of the peak.  Every one is found and
(almost) nothing else."""
from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from flame_tomography.backend import Scene
from flame_tomography.backend.measurements.raw import bayer_phases, dead_pixels, white_prediction

ROTATION = 0.3                  # deg
RADII = (2.9, 2.55, 2.2)        # px: the three types' microimages
PEAK, GAIN, READ = 3000.0, 0.4, 2.8     # DN, DN per photo-electron, DN rms (image and dark)
SHAPE, SUB = (160, 160), 4


def _camera():
    with open(Path(__file__).resolve().parents[2] / "sample_scenes" / "paper_plenoptic_small.toml", "rb") as fh:
        d = tomllib.load(fh)
    d["camera"][0]["microlens_array"]["rotation"] = ROTATION
    return Scene.from_dict(d).camera(d["camera"][0]["name"])


def _clean_white(cam) -> np.ndarray:
    """The noise-free white (DN): the hex microimage lattice (spacing k · pitch, turned), type
    (a − b) mod 3, each a disk with a one-pixel linear edge, averaged over SUB² points a pixel."""
    mla = cam.microlens_array
    k = (mla.distance_from_lens + mla.distance_to_detector) / mla.distance_from_lens
    spacing = k * mla.lattice_pitch / cam.pitch
    a, b = (g.ravel() for g in np.mgrid[-20:21, -20:21])
    th = np.radians(ROTATION)
    x, y = spacing * (a + b / 2), spacing * b * np.sqrt(3) / 2
    s, t = np.cos(th) * x - np.sin(th) * y, np.sin(th) * x + np.cos(th) * y
    centres = np.stack([(SHAPE[0] - 1) / 2 + t + 0.3, (SHAPE[1] - 1) / 2 - s - 0.2], axis=1)   # (row, col)
    radius = np.array(RADII)[(a - b) % 3]
    r, c = np.mgrid[0:SHAPE[0] * SUB, 0:SHAPE[1] * SUB]
    pts = np.stack([(r.ravel() + 0.5) / SUB - 0.5, (c.ravel() + 0.5) / SUB - 0.5], axis=1)
    dist, i = cKDTree(centres).query(pts)
    disk = np.clip(radius[i] - dist + 0.5, 0.0, 1.0).reshape(SHAPE[0], SUB, SHAPE[1], SUB).mean(axis=(1, 3))
    off_centre = np.mgrid[0:SHAPE[0], 0:SHAPE[1]] - (np.array(SHAPE)[:, None, None] - 1) / 2
    rho2 = ((off_centre / (SHAPE[0] / 2)) ** 2).sum(0)
    return PEAK * disk * (1.0 - 0.25 * rho2)


def test_dead_pixels_on_the_rims_found():
    cam = _camera()
    clean = _clean_white(cam)
    rng = np.random.default_rng(5)
    level = clean / clean.max()
    away = np.zeros(SHAPE, bool)
    away[10:-10, 10:-10] = True
    rim = np.flatnonzero(away & (level > 0.12) & (level < 0.4))
    core = np.flatnonzero(away & (level > 0.8))
    dead = np.zeros(SHAPE, bool)
    dead.flat[rng.choice(rim, 12, replace=False)] = True
    dead.flat[rng.choice(core, 4, replace=False)] = True
    white = GAIN * rng.poisson(np.where(dead, 0.0, clean) / GAIN) + READ * rng.standard_normal(SHAPE)
    found = dead_pixels(*white_prediction(white, cam, bayer_phases(SHAPE)))
    assert found[dead].all(), f"missed at {np.round(level[dead & ~found], 3)} of the peak"
    # the old rule (only where the prediction is 40 % of the peak) missed these
    assert (level[dead] < 0.4).sum() == 12
    false = found & ~dead
    assert false.sum() <= 2, f"{int(false.sum())} live pixels called dead at {np.round(level[false], 3)} of the peak"
