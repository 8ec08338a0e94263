"""Analytic white images for the calibration's unit tests (not the model, not the tracer):
soft-edged disks at the microimage lattice ``k · (detector offset + array offset +
R(rotation) · pitch · n(a, b)) - detector offset``, integrated over each pixel by 4 × 4
sub-samples, with per-pixel gains, a Bayer colour response, a dark level, Poisson and read
noise, 12-bit counts, and optionally a cluster of dead pixels and hot pixels."""
from __future__ import annotations

import math

import numpy as np

SCENE = "sample_scenes/paper_three_cameras_small.toml"


def lattice_centres(rows, cols, pixel_pitch, pitch, rotation_deg, offset, k, pattern="hex", det_off=(0.0, 0.0)):
    """(N, 2) (s, t) mm of the microimage centres on (and around) the sensor, and their (a, b)."""
    th = math.radians(rotation_deg)
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    basis = np.array([[1.0, 0.5], [0.0, math.sqrt(3) / 2]]) if pattern == "hex" else np.eye(2)
    n = int(max(rows, cols) * pixel_pitch / pitch) + 4
    a, b = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    ab = np.column_stack([a.ravel(), b.ravel()])
    det_off = np.asarray(det_off, float)
    lens = det_off + np.asarray(offset, float) + pitch * (R @ basis @ ab.T).T
    return k * lens - det_off, ab


def white(rows=320, cols=320, pixel_pitch=0.032, pitch=0.2, rotation=0.0, offset=(0.0, 0.0), k=114.2 / 112.0,
          pattern="hex", radius=0.088, edge=0.012, peak=2500.0, dark=64.0, read=2.0, prnu=0.01,
          bayer=(1.0, 0.8, 0.8, 0.6), seed=0, dead=None, hot=0, det_off=(0.0, 0.0), falloff=0.0,
          type_radii=None):
    """(raw uint16 counts (rows, cols), truth dict).  ``dead``: (row, col, size) of a square
    cluster of dead pixels; ``hot``: how many hot pixels; ``falloff``: relative brightness
    lost per mm² from the main lens's axis (cos⁴-like vignetting); ``type_radii``: a disk radius
    per focal-length type ((a - b) mod n for hex, (a + b) mod n for rect) instead of ``radius``."""
    rng = np.random.default_rng(seed)
    centres, ab = lattice_centres(rows, cols, pixel_pitch, pitch, rotation, offset, k, pattern, det_off)
    if type_radii is not None:
        n = len(type_radii)
        types = ((ab[:, 0] - ab[:, 1]) if pattern == "hex" else (ab[:, 0] + ab[:, 1])) % n
        radii = np.asarray(type_radii, float)[types]
    else:
        radii = np.full(len(centres), radius)
    sub = 4
    rr = (np.arange(rows * sub) + 0.5) / sub - 0.5
    cc = (np.arange(cols * sub) + 0.5) / sub - 0.5
    s = ((cols - 1) / 2 - cc) * pixel_pitch
    t = (rr - (rows - 1) / 2) * pixel_pitch
    S, T = np.meshgrid(s, t)                      # (rows*sub, cols*sub)
    from scipy.spatial import cKDTree
    d, i = cKDTree(centres).query(np.column_stack([S.ravel(), T.ravel()]))
    disk = 0.5 * (1 - np.tanh((d - radii[i]) / edge))      # the same flux in each: fainter when larger
    disk *= (radius / radii[i]) ** 2
    axis = -np.asarray(det_off, float)
    c = centres[i]
    bright = 1 - falloff * ((c[:, 0] - axis[0]) ** 2 + (c[:, 1] - axis[1]) ** 2)
    img = (disk * bright).reshape(rows * sub, cols * sub)
    img = img.reshape(rows, sub, cols, sub).mean(axis=(1, 3))
    phase = 2 * (np.arange(rows)[:, None] % 2) + np.arange(cols)[None, :] % 2
    gain = np.asarray(bayer)[phase] * (1 + prnu * rng.standard_normal((rows, cols)))
    signal = peak * img * gain
    dead_mask = np.zeros((rows, cols), bool)
    if dead is not None:
        r0, c0, size = dead
        dead_mask[r0:r0 + size, c0:c0 + size] = True
        signal[dead_mask] = 0
    counts = rng.poisson(np.maximum(signal, 0)) + dark + read * rng.standard_normal((rows, cols))
    hot_mask = np.zeros((rows, cols), bool)
    if hot:
        hot_mask = hot_pixels(rows, cols, hot, seed)
    counts[hot_mask] += 800
    raw = np.clip(np.round(counts), 0, 4095).astype(np.uint16)
    lit = img > 0.5 * img.max()                        # inside the microimages
    return raw, {"dead": dead_mask, "hot": hot_mask, "lit": lit, "pitch": pitch, "rotation": rotation,
                 "offset": offset}


def hot_pixels(rows, cols, n, seed):
    """The sensor's ``n`` hot pixels (the same for its white and dark frames)."""
    mask = np.zeros((rows, cols), bool)
    mask.ravel()[np.random.default_rng(seed + 1000).choice(rows * cols, n, replace=False)] = True
    return mask


def dark(rows=320, cols=320, dark=64.0, read=2.0, seed=0, hot=0):
    """A dark frame of the same sensor (the same hot pixels for the same seed and count)."""
    rng = np.random.default_rng(seed + 1)
    counts = dark + read * rng.standard_normal((rows, cols))
    if hot:
        counts[hot_pixels(rows, cols, hot, seed)] += 800
    return np.clip(np.round(counts), 0, 4095).astype(np.uint16)


def texture(x, y, seed=5, n=40, shortest=0.3, longest=1.2):
    """A random smooth texture (sum of ``n`` sinusoids, wavelengths ``shortest``..``longest`` mm)."""
    rng = np.random.default_rng(seed)
    out = np.zeros(np.shape(x))
    for _ in range(n):
        lam = rng.uniform(shortest, longest)
        ang, ph = rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)
        out += np.cos(2 * np.pi / lam * (np.cos(ang) * x + np.sin(ang) * y) + ph)
    return np.clip(0.5 + 0.25 * out / np.sqrt(n / 2), 0.02, 1.0)


def target(distance_from_lens=112.0, z=743.0, f=105.0, dd=2.2, rows=320, cols=320, pixel_pitch=0.032, pitch=0.2,
           rotation=0.0, offset=(0.0, 0.0), pattern="hex", radius=0.088, edge=0.012, peak=2500.0, dark=64.0,
           read=2.0, seed=0, focal_lengths=(2.8, 3.0, 3.2), bayer=(1.0, 0.8, 0.8, 0.6)):
    """(raw counts, truth): the analytic white's microimages filled with a textured plane ``z``
    mm in front of a main lens of focal length ``f``: pixel P of the microimage of lenslet L
    sees the intermediate image at X = L + (P - L) a / dd (a = v - distance), each lenslet
    type's microimage blurred by its defocus (a Gaussian of its blur circle's radius)."""
    from scipy import ndimage
    rng = np.random.default_rng(seed)
    v = f * z / (z - f)
    a = v - distance_from_lens
    k = (distance_from_lens + dd) / distance_from_lens
    centres, ab = lattice_centres(rows, cols, pixel_pitch, pitch, rotation, offset, k, pattern)
    types = ((ab[:, 0] - ab[:, 1]) if pattern == "hex" else (ab[:, 0] + ab[:, 1])) % len(focal_lengths)
    lens = centres / k
    sub = 3
    rr = (np.arange(rows * sub) + 0.5) / sub - 0.5
    cc = (np.arange(cols * sub) + 0.5) / sub - 0.5
    S, T = np.meshgrid(((cols - 1) / 2 - cc) * pixel_pitch, (rr - (rows - 1) / 2) * pixel_pitch)
    from scipy.spatial import cKDTree
    d, i = cKDTree(centres).query(np.column_stack([S.ravel(), T.ravel()]))
    disk = (0.5 * (1 - np.tanh((d - radius) / edge))).reshape(S.shape)
    L = lens[i]
    X = L[:, 0] + (S.ravel() - L[:, 0]) * a / dd
    Y = L[:, 1] + (T.ravel() - L[:, 1]) * a / dd
    tex = texture(X, Y).reshape(S.shape)
    out = np.zeros(S.shape)
    ty = types[i].reshape(S.shape)
    for t, fl in enumerate(focal_lengths):
        blur_mm = 0.1 * abs(1 - dd * (1 / fl + 1 / a))           # the blur circle's radius (lenslet radius 0.1)
        sig = blur_mm / pixel_pitch * sub / 2
        layer = ndimage.gaussian_filter(tex, sig) if sig > 0.05 else tex
        out[ty == t] = layer[ty == t]
    img = (out * disk).reshape(rows, sub, cols, sub).mean(axis=(1, 3))
    phase = 2 * (np.arange(rows)[:, None] % 2) + np.arange(cols)[None, :] % 2
    img = img * np.asarray(bayer)[phase]                 # the same colour response as the white image
    counts = rng.poisson(peak * img) + dark + read * rng.standard_normal((rows, cols))
    return np.clip(np.round(counts), 0, 4095).astype(np.uint16), {"a": a, "v": v}
