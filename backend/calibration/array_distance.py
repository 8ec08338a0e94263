"""The main lens–array distance from a target image (``microlens`` module doc): an image of a
textured plane at a known distance in front of the main lens, whose neighbouring microimages
see the same point shifted by ``(1 - D_μd/a)`` times the lenslet spacing; the shift that makes
them agree best gives ``a``, the intermediate image's distance behind the array, hence the
distance, and the target's sharpness per lattice type the focal-length types.
"""
from __future__ import annotations

import math

import numpy as np

from .lattice import (
    MIN_MICROIMAGES,
    LatticeFit,
    MicrolensCalibrationError,
    lattice_basis,
    lattice_points,
    magnification,
    rotation_2d,
    st_to_pixels,
)
from .lenslet_types import best_type_shift, type_sharpness

#: the ratio of a point's shift between neighbouring microimages to their lenslets' spacing is
#: searched this far either side of its nominal value, in this many steps
TARGET_SEARCH, TARGET_STEPS = 0.3, 41
#: a microimage's core, where its white image is bright enough to divide by (a fraction of the spacing)
CORE = 0.3


def _neighbour_pairs(ab: np.ndarray, pattern: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, n): index pairs of neighbouring sites in ``ab`` (each pair once) and their index step."""
    steps = [(1, 0), (0, 1), (-1, 1)] if pattern == "hex" else [(1, 0), (0, 1)]
    where = {tuple(v): i for i, v in enumerate(ab.tolist())}
    I, J, N = [], [], []
    for i, (a, b) in enumerate(ab.tolist()):
        for da, db in steps:
            j = where.get((a + da, b + db))
            if j is not None:
                I.append(i)
                J.append(j)
                N.append((da, db))
    return np.array(I, int), np.array(J, int), np.array(N, float).reshape(-1, 2)


def distance_from_target(cam, fit: LatticeFit, target: np.ndarray, white: np.ndarray, z: float,
                         bad: np.ndarray, spacing_px: float) -> dict:
    """Main lens–array distance and the focal-length types from the image of a textured plane
    ``z`` mm in front of the main lens (``microlens`` module doc); ``white``: the
    dark-subtracted white image."""
    mla = cam.microlens_array
    f, dd = cam.focal_length, mla.distance_to_detector
    v = f * z / (z - f)                               # the plane's image behind the main lens
    ab = fit.ab[fit.inliers]
    centres = st_to_pixels(lattice_points(fit.params, ab, fit.pattern), cam)
    lit = white > 0.3 * float(np.percentile(white, 95))
    q = np.where(lit & ~bad, target / np.where(lit, white, 1.0), np.nan)
    offsets, pr, pc, core = _core_pixels(centres, q.shape, spacing_px)
    pairs = _neighbour_pairs(ab, fit.pattern)
    if len(pairs[0]) < MIN_MICROIMAGES:
        raise MicrolensCalibrationError(f"camera {cam.name!r}: target image: too few neighbouring microimages "
                                        f"({len(pairs[0])} pairs) to compare")
    cost = _disagreement(cam, fit, q, centres, pairs, offsets, spacing_px)
    ratio, ratio_se, best_cost, costs = _best_ratio(cost, 1 - dd / (v - mla.distance_from_lens), cam.name, z)
    # the shift was in lenslet spacings σ/k at the nominal k; at the distance found k is a little other
    a = dd / (1 - ratio)
    k_new = (v - a + dd) / (v - a)
    ratio *= k_new / magnification(cam)
    a = dd / (1 - ratio)
    distance = v - a
    distance_se = dd / (1 - ratio) ** 2 * ratio_se                        # |dD/dratio| × its error
    sharp = type_sharpness(q, core, pr, pc, ab, fit.pattern, len(mla.focal_lengths))
    blur = [abs(1 - dd * (1 / fl + 1 / a)) for fl in mla.focal_lengths]
    shift, agree = best_type_shift(-sharp, blur)
    return {"target_distance_mm": z, "image_distance_mm": float(v), "disparity_ratio": ratio,
            "distance_from_lens": float(distance), "distance_sigma_mm": float(distance_se),
            "intermediate_image_behind_array_mm": float(a),
            "nominal_distance_from_lens": mla.distance_from_lens,
            "sharpness_by_index_type": [float(x) for x in sharp], "predicted_blur_by_focal_length": blur,
            "type_shift": shift, "types_ranked_as_predicted": agree,
            "cost_min": best_cost, "cost_median": float(np.median(costs))}


def _core_pixels(centres: np.ndarray, shape, spacing_px: float):
    """The core pixels of every microimage: their offsets (rows, cols) from its centre's pixel,
    the pixels' rows and columns (N, n, clipped to the image) and whether each lies in the core."""
    h = int(math.ceil(CORE * spacing_px))
    dr, dc = (x.ravel() for x in np.mgrid[-h:h + 1, -h:h + 1])
    base = np.round(centres).astype(int)
    pr, pc = base[:, 0, None] + dr[None], base[:, 1, None] + dc[None]
    rows, cols = shape
    on = (pr >= 0) & (pr < rows) & (pc >= 0) & (pc < cols)
    pr, pc = np.clip(pr, 0, rows - 1), np.clip(pc, 0, cols - 1)
    core = on & (((pr - centres[:, 0, None]) ** 2 + (pc - centres[:, 1, None]) ** 2) <= (CORE * spacing_px) ** 2)
    return (dr, dc), pr, pc, core


def _disagreement(cam, fit: LatticeFit, q: np.ndarray, centres: np.ndarray, pairs, offsets, spacing_px: float):
    """``cost(ratio, sel)``: how much neighbouring microimages of the target ``q`` (over the
    white) disagree when a point seen in one is seen ``ratio`` lenslet spacings on in the other,
    over the pairs ``sel`` of ``pairs`` (the mean squared difference over the variance)."""
    from scipy import ndimage
    I, J, N = pairs
    dr, dc = offsets
    sp, th = fit.params[2], fit.params[3]
    step_st = sp * (rotation_2d(th) @ lattice_basis(fit.pattern) @ N.T).T    # microimage spacing, (s, t) mm
    step_px = np.column_stack([step_st[:, 1], -step_st[:, 0]]) / cam.pitch    # as (row, col)
    # each pair is compared on a pixel grid about the midpoint of its two centres, both sides
    # interpolated alike (half the shift each way), so interpolation blurs both the same
    mid = (centres[I] + centres[J]) / 2
    u = np.column_stack([dr, dc]).astype(float)
    radius2 = (CORE * spacing_px) ** 2
    valid = np.isfinite(q)
    # cubic-spline interpolation (bilinear blurs by how far between pixels a point falls, which
    # differs between the two sides of a pair and pulls the shift); unlit pixels are invalid
    coeffs = ndimage.spline_filter(np.where(valid, q, float(np.nanmedian(q))), order=3)
    invalid = ndimage.binary_dilation(~valid)

    def sample(p):
        vals = ndimage.map_coordinates(coeffs, [p[..., 0].ravel(), p[..., 1].ravel()], order=3,
                                       prefilter=False, mode="nearest").reshape(p.shape[:-1])
        r = np.clip(np.round(p[..., 0]).astype(int), 0, q.shape[0] - 1)
        c = np.clip(np.round(p[..., 1]).astype(int), 0, q.shape[1] - 1)
        return np.where(invalid[r, c], np.nan, vals)

    def cost(ratio: float, sel=slice(None)) -> float:
        # a point seen at P in microimage i is seen at P + ratio · (lenslet spacing) in microimage j
        shift = ratio * step_px[sel] / magnification(cam)
        pi = mid[sel, None, :] + u[None] - shift[:, None, :] / 2
        pj = mid[sel, None, :] + u[None] + shift[:, None, :] / 2
        ok = ((((pi - centres[I[sel], None, :]) ** 2).sum(-1) <= radius2)
              & (((pj - centres[J[sel], None, :]) ** 2).sum(-1) <= radius2))
        vi, vj = sample(pi), sample(pj)
        ok &= np.isfinite(vi) & np.isfinite(vj)
        if ok.sum() < 50:
            return np.inf
        return float(np.mean((vi - vj)[ok] ** 2) / np.var(np.concatenate([vi[ok], vj[ok]])))
    return cost


def _best_ratio(cost, r_nom: float, camera: str, z: float):
    """(ratio, its standard error, its cost, the coarse scan's costs): the shift ratio where
    ``cost`` is least, scanned about the nominal ``r_nom``, then refined by a parabola."""
    ratios = r_nom + np.linspace(-TARGET_SEARCH, TARGET_SEARCH, TARGET_STEPS)
    costs = np.array([cost(r, slice(None, None, 4)) for r in ratios])       # coarse: a quarter of the pairs
    best = int(np.nanargmin(costs))
    if not np.isfinite(costs[best]) or best in (0, len(ratios) - 1) or costs[best] > 0.8 * float(np.median(costs)):
        raise MicrolensCalibrationError(
            f"camera {camera!r}: target image: neighbouring microimages do not agree at any shift (best "
            f"{costs[best]:.3g} of the median {float(np.median(costs)):.3g}): check that it shows a textured plane "
            f"{z:g} mm in front of the lens, in the microimages' depth of field")
    fine = ratios[best] + np.linspace(-1.5, 1.5, 13) * (ratios[1] - ratios[0])

    def refined(sel) -> tuple[float, float]:
        """(ratio, its cost): a parabola through a finer scan about the minimum, over pairs ``sel``."""
        fcost = np.array([cost(r, sel) for r in fine])
        m = int(np.argmin(fcost))
        near = slice(max(m - 4, 0), min(m + 5, len(fine)))
        c2, c1, _ = np.polyfit(fine[near], fcost[near], 2)
        return (float(-c1 / (2 * c2)) if c2 > 0 else float(fine[m])), float(fcost[m])

    ratio, best_cost = refined(slice(None))
    # the two halves of the pairs apart give the ratio's standard error (half their difference)
    halves = [refined(slice(h, None, 2))[0] for h in (0, 1)]
    ratio_se = abs(halves[0] - halves[1]) / 2
    return ratio, ratio_se, best_cost, costs
