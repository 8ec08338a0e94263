"""Widths of a local impulse response: the FWHM, the equivalent width and whether the box
cuts it, of a sampled profile, through a response's peak along the axes and along any
direction (trilinear samples, numpy only).
"""
from __future__ import annotations

import math

import numpy as np


def profile_width(profile, step: float, centre: int) -> tuple[float, float, bool]:
    """(FWHM, equivalent width = area of the positive part / peak, cut) of a sampled 1-D profile
    (samples ``step`` mm apart) about its sample ``centre`` (its peak): the half-maximum
    crossings found by linear interpolation on each side; ``cut`` when the profile does not
    fall to half its peak before an end (the volume's box cuts it), where the FWHM is then the
    equivalent width.  Negative lobes (a regularized response rings) do not count against the
    area: with them a width could come out small or negative."""
    y = np.asarray(profile, np.float64)
    peak = y[centre]
    if not peak > 0:
        return math.nan, math.nan, True
    equivalent = float(np.sum(np.clip(y, 0.0, None)) * step / peak)
    half = peak / 2
    edges = []
    for direction in (-1, 1):
        i = centre
        while 0 <= i + direction < len(y) and y[i + direction] > half:
            i += direction
        j = i + direction
        if not 0 <= j < len(y):
            return equivalent, equivalent, True
        frac = (y[i] - half) / (y[i] - y[j])
        edges.append(i + direction * frac)
    return float((edges[1] - edges[0]) * step), equivalent, False


def axis_profiles(response: np.ndarray, peak, voxel_size):
    """``profile_width`` of ``response`` along x, y and z through ``peak``."""
    out = []
    for axis in range(3):
        sl = list(peak)
        sl[axis] = slice(None)
        out.append(profile_width(response[tuple(sl)], float(voxel_size[axis]), int(peak[axis])))
    return out


def direction_profile(response: np.ndarray, peak, direction, voxel_size, step_voxels: float = 0.25):
    """(FWHM, equivalent, cut) along the unit world ``direction`` through ``peak`` (trilinear)."""
    d = np.asarray(direction, float) / np.asarray(voxel_size, float)      # index units per mm
    d_step = d / np.linalg.norm(d) * step_voxels                          # one step in index units
    step_mm = float(np.linalg.norm(d_step * np.asarray(voxel_size, float)))
    shape = np.asarray(response.shape)
    # steps to the box's faces in each direction (the last voxel centres)
    with np.errstate(divide="ignore"):
        t_hi = np.where(d_step > 0, (shape - 1 - np.asarray(peak)) / d_step,
                        np.where(d_step < 0, -np.asarray(peak) / d_step, np.inf))
        t_lo = np.where(d_step > 0, np.asarray(peak) / d_step,
                        np.where(d_step < 0, (np.asarray(peak) - shape + 1) / d_step, np.inf))
    n_hi, n_lo = int(np.floor(np.min(t_hi))), int(np.floor(np.min(t_lo)))
    t = np.arange(-n_lo, n_hi + 1)
    coords = np.asarray(peak, float)[:, None] + d_step[:, None] * t[None, :]
    prof = trilinear(response, coords)
    return profile_width(prof, step_mm, n_lo)


def trilinear(volume: np.ndarray, coords) -> np.ndarray:
    """``volume`` at fractional voxel indices ``coords`` (3, m), trilinear, clamped to the box
    (numpy only: Blender's Python has no scipy, and Evaluate Set-up runs there)."""
    v = np.asarray(volume, float)
    n = np.asarray(v.shape)
    c = np.clip(np.asarray(coords, float), 0, (n - 1)[:, None])
    base = np.minimum(np.floor(c).astype(int), np.maximum(n - 2, 0)[:, None])
    f = c - base
    out = np.zeros(c.shape[1])
    for corner in np.ndindex(2, 2, 2):
        off = np.asarray(corner)[:, None]
        k = np.minimum(base + off, (n - 1)[:, None])
        w = np.prod(np.where(off == 1, f, 1 - f), axis=0)
        out += w * v[k[0], k[1], k[2]]
    return out
