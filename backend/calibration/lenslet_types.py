"""Which lattice sites carry which focal length (``microlens`` module doc): the index origin
of a fitted lattice is ambiguous by whole lattice steps, which move the types; the white
image's microimage sizes (``types_from_white``), or a target image's sharpness per type
(``type_sharpness``), ranked against each focal length's prediction, give the types, and the
origin moves by the smallest lattice step that puts them right (``shift_types``).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .lattice import LatticeFit, lattice_basis, rotation_2d, site_type, windows

#: the focal-length types are told apart by their microimages' sizes when their predicted
#: radii differ by at least this fraction
MIN_SIZE_CONTRAST = 0.02
SIZE_SIGMAS = 5.0


def types_from_white(img, centres_rc, ab, cam, spacing_px, rotation) -> dict:
    """The cyclic type shift from the white image's microimage sizes (``type_sizes``) against
    each focal length's predicted microimage radius."""
    mla = cam.microlens_array
    dm, dd = mla.distance_from_lens, mla.distance_to_detector
    n = len(mla.focal_lengths)
    radius = [mla.radius * abs(1 + dd / dm - dd / f) + cam.lens_radius * dd / dm for f in mla.focal_lengths]
    out: dict = {"predicted_radius_mm_by_focal_length": radius, "shift": 0, "decided": False,
                 "source": "white image sizes"}
    if n < 2:
        out.update(decided=True, note="one focal length")
        return out
    sizes, se = type_sizes(img, centres_rc, ab, mla.pattern, n, spacing_px, rotation)
    gaps = np.diff(np.sort(radius)) / np.mean(radius)
    order = np.argsort(sizes)
    # the measured sizes must be told apart: consecutive ones SIZE_SIGMAS standard errors apart
    apart = bool(np.all(np.diff(sizes[order]) > SIZE_SIGMAS * np.hypot(se[order][1:], se[order][:-1])))
    shift, agree = best_type_shift(sizes, radius)
    out.update(rim_brightness_by_index_type=[float(v) for v in sizes], rim_brightness_se=[float(v) for v in se],
               sizes_distinct=apart, ranked_as_predicted=bool(agree))
    if shift is not None and gaps.min() >= MIN_SIZE_CONTRAST and apart and agree:
        out.update(shift=int(shift), decided=True)
    else:
        out["note"] = "the types' microimages are too alike in size; a target image decides"
    return out


def shift_types(fit: LatticeFit, shift: int, pattern: str, n: int) -> LatticeFit:
    """``fit`` with its index origin moved by the smallest lattice step ``m`` that makes index
    type ``t`` the focal length ``(t + shift) mod n`` (``site_type`` of the new indices)."""
    if shift % n == 0:
        return fit
    ts, tt, sp, th = fit.params
    cands = [(ma, mb) for ma in range(-n, n + 1) for mb in range(-n, n + 1)
             if ((ma - mb) if pattern == "hex" else (ma + mb)) % n == (-shift) % n]
    step = lambda m: sp * (rotation_2d(th) @ lattice_basis(pattern) @ np.asarray(m, float))      # noqa: E731
    m = min(cands, key=lambda m: float(np.linalg.norm(step(m))))        # the smallest move
    params = fit.params.copy()
    params[:2] += step(m)
    return replace(fit, params=params, ab=fit.ab - np.asarray(m))


def type_sizes(img: np.ndarray, centres_rc: np.ndarray, ab: np.ndarray, pattern: str, n: int,
               spacing_px: float, rotation: float) -> tuple[np.ndarray, np.ndarray]:
    """The white image's microimages' rim brightness by index type (median, and its standard
    error): a lenslet of focal length ``f`` images its disk ``r |1 + D_μd/D_μm - D_μd/f|`` wide,
    so the types' microimages reach out differently.  Measured as the mean at 0.38–0.56
    spacings from the centre, in the directions between neighbours (where no neighbour's light
    reaches), over the mean within 0.25 spacings."""
    r, q = windows(img.shape, centres_rc, int(math.ceil(0.6 * spacing_px)))
    yr, yc = r - centres_rc[:, 0, None, None], q - centres_rc[:, 1, None, None]
    dist = np.hypot(yr, yc) / spacing_px
    period = math.pi / 3 if pattern == "hex" else math.pi / 2
    phi = np.mod(np.arctan2(yr, -yc) - rotation, period)            # (s, t) = (-col, row) directions
    gap = np.abs(phi - period / 2) < 0.2 * period
    rim = gap & (dist >= 0.38) & (dist <= 0.56)
    core = dist <= 0.25
    v = img[r, q]
    ratio = (v * rim).sum(axis=(1, 2)) / np.maximum(rim.sum(axis=(1, 2)), 1)
    ratio = ratio / np.maximum((v * core).sum(axis=(1, 2)) / np.maximum(core.sum(axis=(1, 2)), 1), 1e-30)
    types = site_type(pattern, ab, n)
    med = np.array([float(np.median(ratio[types == t])) if (types == t).any() else np.nan for t in range(n)])
    # standard error of each median (1.2533 σ/√N for a normal spread, σ from the MAD)
    se = np.array([1.2533 * 1.4826 * float(np.median(np.abs(ratio[types == t] - med[t])))
                   / math.sqrt(max(int((types == t).sum()), 1)) for t in range(n)])
    return med, se


def type_sharpness(q, core, pr, pc, ab, pattern: str, n: int) -> np.ndarray:
    """Mean sharpness (squared Laplacian over variance, in each microimage's core) by the
    sites' index type ``site_type``."""
    from scipy import ndimage
    filled = np.where(np.isfinite(q), q, np.nanmedian(q))
    lap = ndimage.laplace(ndimage.gaussian_filter(filled, 0.5))
    L = np.where(core, lap[pr, pc], np.nan)
    V = np.where(core, filled[pr, pc], np.nan)
    per = np.nanmean(L ** 2, axis=1) / np.maximum(np.nanvar(V, axis=1), 1e-30)
    types = site_type(pattern, ab, n)
    return np.array([float(np.nanmedian(per[types == t])) if (types == t).any() else np.nan for t in range(n)])


def best_type_shift(measured, predicted) -> tuple[int | None, bool]:
    """The cyclic shift ``c`` (index type ``t`` is focal length ``(t + c) mod n``) for which the
    ``predicted`` values by focal length rank the index types as their ``measured`` values do
    (and whether the ranks agree exactly); None for one focal length."""
    n = len(predicted)
    if n < 2:
        return None, True
    order = np.argsort(np.argsort(np.asarray(measured)))
    best, score = 0, None
    for c in range(n):
        pred = np.argsort(np.argsort([predicted[(t + c) % n] for t in range(n)]))
        d = float(np.sum((order - pred) ** 2))
        if score is None or d < score:
            best, score = c, d
    return best, score == 0
