"""Quality of a reconstruction against a known volume, and the width of a profile."""
from __future__ import annotations

import numpy as np


def relative_l2(x, truth) -> float:
    """``‖x − truth‖ / ‖truth‖``."""
    x, truth = np.asarray(x, np.float64), np.asarray(truth, np.float64)
    return float(np.linalg.norm(x - truth) / np.linalg.norm(truth))


def dice(x, truth, level: float = 0.4) -> float:
    """Dice of the ``level``-of-maximum isosurfaces (each volume against its own maximum)."""
    a = np.asarray(x) >= level * np.max(x)
    b = np.asarray(truth) >= level * np.max(truth)
    return float(2 * np.sum(a & b) / max(np.sum(a) + np.sum(b), 1))


def correlation(x, truth) -> float:
    """Pearson correlation of the voxel values."""
    return float(np.corrcoef(np.ravel(x), np.ravel(truth))[0, 1])


def sum_ratio(x, truth) -> float:
    """Total emission of ``x`` over the truth's: the absolute scale (1 when the volume comes
    out in the truth's units, e.g. the reference camera's)."""
    return float(np.sum(np.asarray(x, np.float64)) / np.sum(np.asarray(truth, np.float64)))


def quality(x, truth) -> dict:
    """The measures the demo, the studies and the quality tests report (``truth`` on the
    reconstruction's grid: a finer phantom averaged onto it, ``volume.downsample``)."""
    return {"relative_l2": relative_l2(x, truth), "dice_40": dice(x, truth, 0.4),
            "correlation": correlation(x, truth), "sum_ratio": sum_ratio(x, truth)}


def fwhm(profile, spacing: float = 1.0) -> float:
    """Full width at half maximum of a 1-D profile (linear interpolation at the crossings)."""
    p = np.asarray(profile, np.float64)
    i = int(np.argmax(p))
    half = p[i] / 2
    if half <= 0:
        return float("nan")
    lo = i
    while lo > 0 and p[lo - 1] > half:
        lo -= 1
    hi = i
    while hi < len(p) - 1 and p[hi + 1] > half:
        hi += 1
    left = lo - (p[lo] - half) / (p[lo] - p[lo - 1]) if lo > 0 else -0.5
    right = hi + (p[hi] - half) / (p[hi] - p[hi + 1]) if hi < len(p) - 1 else len(p) - 0.5
    return float((right - left) * spacing)
