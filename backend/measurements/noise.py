"""The noise model of a camera image and the pixel weights it gives (docs/reconstruction.md §5).

A pixel's variance is ``read² + signal / photons_per_unit`` (Gaussian read noise of
``read`` image units rms, and Poisson shot noise of a signal counted in photons of
``1 / photons_per_unit`` image units each).  ``[camera.measurement] read_noise`` and
``photons_per_unit`` give them; what a scene leaves out is estimated from the image
itself (``estimate_noise``):

1. **Residuals that see the noise, not the picture.**  Each 5×5 neighbourhood is
   filtered with ``m ⊗ m``, ``m = (1, −4, 6, −4, 1)`` (the fourth difference along rows
   times the fourth difference along columns, a higher-order form of J. Immerkær's
   1996 estimator): it annihilates anything cubic along either axis, so the smooth
   parts of the picture leave (almost) nothing, while white noise of variance ``σ²_k``
   at the 25 pixels gives ``E r² = Σ_k m_k² σ²_k``.  Beside it, the neighbourhood's mean
   with the weights ``m_k² / Σ m²`` estimates the local signal ``s``, so that for
   ``σ² = a + b·signal`` exactly ``E r² = Σ m² (a + b E s)``.  (The 3×3 second-difference
   form leaves the bumps of plenoptic microimages in the residual: on tracer images it
   mistook picture for shot noise by 50–100 %; the fourth difference by 0–30 %.)
   Where too few complete 5×5 neighbourhoods exist (small images, many dead pixels)
   the 3×3 form is used, then differences of neighbouring pixel pairs (also diagonal).
2. **Maximum likelihood, robust.**  ``r_i / √Σm² ~ N(0, a + b s_i)`` is fitted by
   maximum likelihood with ``a, b >= 0`` (iteratively reweighted least squares of
   ``r²`` on ``(1, s)`` with the weights ``1 / (a + b s)²``), leaving out the
   neighbourhoods beyond 3σ of the current fit (with the Gaussian truncation factor):
   those are where the picture itself is not smooth (edges, rims of microimages).  The
   start: the median absolute residual of the darkest and the brightest pixels.
   ``read = √a``, ``photons_per_unit = 1 / b``; a value the scene gives is held fixed
   and only the other fitted.

With a Bayer channel the estimate runs on that colour's sub-lattices (spacing 2), and
pixels of weight 0 are never used.

**The floor: images that show no read noise.**  A read noise below ``NOISE_FREE_READ`` of
the image's peak (given or fitted) is below what a camera records (a 16-bit file's
quantization alone is 4.4e-6 of its full scale): the image was computed (the model's
simulation, a Cycles render, tracer images without noise).  Its fitted shot noise is then
the picture's own pixel-scale structure or the renderer's sampling noise, and the first
follows the pixel size: on the four-camera simulation of tests/quality/test_added_camera.py
it read as 1.6e7 photons for a camera of 0.04 mm pixels and 6.8e9 for one of 0.02 mm, which
then held 0.97 of the gains' scale condition and came back at 3.8–4.2× its gain (Dice 0.00).
Such an image is never weighted as more precise than an ideal sensor that collected
``FLOOR_PHOTONS`` photons over the whole image: ``photons_per_unit <= FLOOR_PHOTONS /
Σ max(y, 0)`` and ``read_noise >=`` one photon (``1 / photons_per_unit``).  Its information
``Σ w y²`` is then about ``FLOOR_PHOTONS`` at most, whatever its pixels (the same image
block-replicated 2×2: within 1.5 %; the old floor, a read noise of 1e-5 of the peak, gave
1e-4× to 23×), and its weights span about 1 + the photons at its peak (1e3–4e3 measured).
Images that show read noise (recordings) are never floored.  What the scene gives is kept:
a given ``photons_per_unit`` is the photon the read noise is raised to, a given
``read_noise`` (even 0) stays; with both given nothing is estimated or floored.

``FLOOR_PHOTONS`` is measured, with the default relative β (24³ and 32³ set-ups): the
suite's recordings (5000 photons at each camera's peak, read noise 1 % of it) hold 2.2e6 to
4.9e7 photons in all and, weighted by their fitted noise, ``Σ w y²`` of 6.5e5–3.1e6 per
camera, which β was set against.  Dice of the 40 % isosurfaces with the floor at 1e6 / 3e6 /
1e8 / 1e9 photons: the simulated four cameras 0.92 / 0.92 / 0.87 / 0.76 (three: 0.87 / 0.88 /
0.84 / 0.81); the tracer's noise-free torch 0.84 / 0.78 / 0.78 / 0.78 and plume 0.69 / 0.65 /
0.45 / 0.45; Cycles' torch 0.86 / 0.88 / 0.88 / 0.88 (the same recorded with noise: 0.79,
0.68, 0.80).  Above about 1e7 the renders keep their own sampling noise as their weights,
and it is fitted with too little of the prior.

**Weights** (``noise_weights``) are ``1 / variance`` with the signal taken from the mean
of the pixel's weighted neighbours *without the pixel itself* (leave-one-out), clipped at
0: a weight computed from the pixel's own value would be larger where its noise happens
to be negative and bias every weighted fit low (the Neyman χ² bias); leaving the pixel
out makes its weight independent of its own noise.  Weights from the data (not from the
model's prediction) keep the cost a fixed function of ``x``, which the monotone FISTA
and resuming from a checkpoint rely on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: a read noise below this fraction of the image's peak shows a computed image, not a recording
#: (a 16-bit camera's quantization alone is 4.4e-6 of its full scale)
NOISE_FREE_READ = 1e-6
#: such an image is weighted as no more precise than an ideal sensor of this many photons in all (module doc)
FLOOR_PHOTONS = 1e6
#: residuals needed for an estimate
MIN_PIXELS = 200
#: the difference orders tried, best first (tensor binomial differences; 1: neighbour pairs)
ORDERS = (4, 2, 1)
_CLIP = 3.0
_CLIP_FACTOR = 1.0 - 2 * _CLIP * math.exp(-_CLIP ** 2 / 2) / math.sqrt(2 * math.pi) / math.erf(_CLIP / math.sqrt(2))


@dataclass(frozen=True)
class NoiseModel:
    """``variance = read_noise² + signal / photons_per_unit`` (image units; ``photons_per_unit``
    is ``inf`` when no shot noise is seen).  ``*_source``: "given" (the scene) or "estimated"."""

    read_noise: float
    photons_per_unit: float
    read_source: str = "given"
    photons_source: str = "given"
    floor: float = 0.0                # FLOOR_PHOTONS where the floor applied (0: none)
    pixels_used: int = 0              # residuals the estimate used
    order: int = 0                    # the difference order of the residuals (0: nothing estimated)

    def variance(self, signal):
        """Per-pixel variance for a (non-negative) signal."""
        b = 0.0 if not math.isfinite(self.photons_per_unit) else 1.0 / self.photons_per_unit
        return self.read_noise ** 2 + b * np.maximum(signal, 0.0)

    def summary(self) -> dict:
        out: dict = {"read_noise": self.read_noise,
               "photons_per_unit": self.photons_per_unit if math.isfinite(self.photons_per_unit) else None,
               "read_noise_source": self.read_source, "photons_per_unit_source": self.photons_source,
               "variance": "read_noise² + signal / photons_per_unit"}
        if self.floor:
            out["note"] = (f"the image shows no read noise (a simulation or a render?): weighted as no more precise "
                           f"than an ideal sensor of {self.floor:.3g} photons over the image")
        if not math.isfinite(self.photons_per_unit):
            out["note_photons"] = "no shot noise seen in the image (photons_per_unit = infinity)"
        if self.pixels_used:
            out["estimated_from"] = {"residuals": self.pixels_used, "difference_order": self.order}
        return out


# -- small filters (numpy only: Blender's Python has no scipy) ---------------------------------

def _shifts(a: np.ndarray, r: int, fill=0.0):
    """Yield ``(dy, dx, shifted)`` with ``shifted[i, j] = a[i + dy, j + dx]`` (``fill`` outside)."""
    p = np.pad(a, r, constant_values=fill)
    rows, cols = a.shape
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            yield dy, dx, p[r + dy:r + dy + rows, r + dx:r + dx + cols]


def box_sum(a: np.ndarray, r: int, centre: bool = True) -> np.ndarray:
    """Sum over the ``(2r+1)²`` neighbourhood (zero outside), without the centre if not ``centre``."""
    out = np.zeros(a.shape, np.float64)
    for dy, dx, s in _shifts(np.asarray(a, np.float64), r):
        if centre or dy or dx:
            out += s
    return out


def dilate(mask: np.ndarray, r: int) -> np.ndarray:
    """Binary dilation of a 2-D mask by a ``(2r+1)²`` square."""
    out = np.zeros(mask.shape, bool)
    for _, _, s in _shifts(np.asarray(mask, bool), r, False):
        out |= s
    return out


def local_mean(image: np.ndarray, valid: np.ndarray, r: int = 1, centre: bool = True):
    """Mean of the valid pixels of each ``(2r+1)²`` neighbourhood (and their count)."""
    v = np.asarray(valid, np.float64)
    n = box_sum(v, r, centre)
    s = box_sum(np.where(valid, image, 0.0), r, centre)
    return np.where(n > 0, s / np.maximum(n, 1.0), 0.0), n


# -- estimation ----------------------------------------------------------------------------

def _lattices(shape, bayer):
    """Row/column slices of the regular sub-lattices the estimate runs on; ``bayer``: None, a
    colour of an RGGB mosaic, or a boolean mask of the colour's sites (any pattern, turned)."""
    if bayer is None:
        return [(slice(None), slice(None))]
    if not isinstance(bayer, str):
        sites = np.asarray(bayer, bool)
        return [(slice(r, None, 2), slice(c, None, 2)) for r in (0, 1) for c in (0, 1) if sites[r::2, c::2].all()]
    if bayer == "red":
        return [(slice(0, None, 2), slice(0, None, 2))]
    if bayer == "blue":
        return [(slice(1, None, 2), slice(1, None, 2))]
    return [(slice(0, None, 2), slice(1, None, 2)), (slice(1, None, 2), slice(0, None, 2))]


def _binomial(order: int) -> np.ndarray:
    return np.array([(-1.0) ** k * math.comb(order, k) for k in range(order + 1)])


def _residuals(img: np.ndarray, valid: np.ndarray, order: int):
    """(r, s) of every complete neighbourhood: the residual scaled to ``E r² = a + b E s`` and
    the ``m²``-weighted local mean.  ``order`` 2 or 4: the ``m ⊗ m`` filter of that binomial
    difference; 1: differences of neighbouring pixels (rows, columns, diagonals)."""
    if order == 1:
        rs, ss = [], []
        for a, b, va, vb in ((img[:, 1:], img[:, :-1], valid[:, 1:], valid[:, :-1]),
                             (img[1:, :], img[:-1, :], valid[1:, :], valid[:-1, :]),
                             (img[1:, 1:], img[:-1, :-1], valid[1:, 1:], valid[:-1, :-1]),
                             (img[1:, :-1], img[:-1, 1:], valid[1:, :-1], valid[:-1, 1:])):
            ok = va & vb
            rs.append(((a - b) / math.sqrt(2.0))[ok])
            ss.append(((a + b) / 2.0)[ok])
        return np.concatenate(rs), np.concatenate(ss)
    m = _binomial(order)
    k = order // 2
    gain = float(np.sum(m * m)) ** 2
    r = np.zeros(img.shape)
    s = np.zeros(img.shape)
    ok = np.ones(img.shape, bool)
    y = np.where(valid, img, 0.0)
    for (dy, dx, sy), (_, _, sv) in zip(_shifts(y, k), _shifts(valid, k, False)):
        c = m[dy + k] * m[dx + k]
        r += c * sy
        s += c * c * sy
        ok &= sv
    return r[ok] / math.sqrt(gain), s[ok] / gain


def _robust_variance(r: np.ndarray) -> float:
    """Variance of the Gaussian core of ``r`` (zero mean): MAD, then an iterated 3σ clip."""
    sigma = 1.482602218505602 * float(np.median(np.abs(r)))
    if sigma == 0:
        return float(np.mean(r * r))
    for _ in range(6):
        kept = r[np.abs(r) < _CLIP * sigma]
        if kept.size < 10:
            break
        new = math.sqrt(float(np.mean(kept * kept)) / _CLIP_FACTOR)
        done = abs(new - sigma) <= 1e-4 * sigma
        sigma = new
        if done:
            break
    return sigma * sigma


def _fit_variance(r, s, a_fixed=None, b_fixed=None):
    """Maximum likelihood of ``r_i ~ N(0, a + b s_i)`` with ``a, b >= 0``, the residuals
    beyond 3σ of the current model left out (with the Gaussian truncation factor): the
    score equations are a least-squares fit of ``r²`` on ``(1, s)`` weighted by
    ``1 / (a + b s)²``, iterated."""
    s = np.maximum(s, 0.0)
    e2 = r * r
    dark = s <= np.quantile(s, 0.2)
    bright = s >= np.quantile(s, 0.9)
    a = a_fixed if a_fixed is not None else _robust_variance(r[dark])
    if b_fixed is not None:
        b = b_fixed
    else:
        sb = float(np.mean(s[bright]))
        b = max(_robust_variance(r[bright]) - a, 0.0) / sb if sb > 0 else 0.0
    scale = float(np.median(e2)) or float(np.mean(e2)) or 1.0
    for _ in range(50):
        v = np.maximum(a + b * s, 1e-12 * scale)
        keep = e2 < _CLIP ** 2 * v
        a_new, b_new = _weighted_nonnegative_line(s[keep], e2[keep] / _CLIP_FACTOR, 1.0 / v[keep] ** 2,
                                                  a_fixed, b_fixed)
        done = abs(a_new - a) <= 1e-6 * max(a_new, 1e-300) and abs(b_new - b) <= 1e-6 * max(b_new, 1e-300)
        a, b = a_new, b_new
        if done:
            break
    return a, b


def _weighted_nonnegative_line(s, v, w, a_fixed, b_fixed):
    """Minimize Σ w (v − a − b s)² over a, b >= 0 (one of them possibly fixed)."""
    def only_a(b):
        return max(float(np.sum(w * (v - b * s)) / np.sum(w)), 0.0)

    def only_b(a):
        ss = float(np.sum(w * s * s))
        return max(float(np.sum(w * s * (v - a))) / ss, 0.0) if ss > 0 else 0.0
    if a_fixed is not None and b_fixed is not None:
        return a_fixed, b_fixed
    if a_fixed is not None:
        return a_fixed, only_b(a_fixed)
    if b_fixed is not None:
        return only_a(b_fixed), b_fixed
    sw, ss_, sv = np.sum(w), np.sum(w * s), np.sum(w * v)
    sss, ssv = np.sum(w * s * s), np.sum(w * s * v)
    det = sw * sss - ss_ * ss_
    if det > 0:
        a = float((sss * sv - ss_ * ssv) / det)
        b = float((sw * ssv - ss_ * sv) / det)
        if a >= 0 and b >= 0:
            return a, b
    # the unconstrained optimum has a negative part: the best of the two edges
    cands = [(only_a(0.0), 0.0), (0.0, only_b(0.0))]
    return min(cands, key=lambda ab: float(np.sum(w * (v - ab[0] - ab[1] * s) ** 2)))


def estimate_noise(image, valid=None, bayer=None, read_noise: float | None = None,
                   photons_per_unit: float | None = None) -> NoiseModel:
    """The noise model of ``image`` (module doc); ``read_noise`` / ``photons_per_unit``
    when given are kept and only the other is estimated.  ``valid``: the pixels to use
    (weight > 0; default all finite ones).  Raises ``ValueError`` when the image has too
    few usable pixels to estimate from."""
    img = np.asarray(image, np.float64)
    valid = np.isfinite(img) if valid is None else (np.asarray(valid, bool) & np.isfinite(img))
    img = np.where(valid, img, 0.0)
    if read_noise is not None and photons_per_unit is not None:
        return NoiseModel(float(read_noise), float(photons_per_unit), "given", "given")
    for order in ORDERS:
        parts = [_residuals(img[rows, cols], valid[rows, cols], order) for rows, cols in _lattices(img.shape, bayer)]
        r = np.concatenate([p[0] for p in parts])
        s = np.concatenate([p[1] for p in parts])
        if r.size >= MIN_PIXELS:
            break
    else:
        raise ValueError(f"only {r.size} pairs of neighbouring weighted pixels: too few to estimate the noise "
                         f"(at least {MIN_PIXELS})")
    given_a = None if read_noise is None else float(read_noise) ** 2
    given_b = None if photons_per_unit is None else 1.0 / float(photons_per_unit)
    a, b = _fit_variance(r, s, given_a, given_b)
    read = float(read_noise) if read_noise is not None else math.sqrt(max(a, 0.0))
    ppu = float(photons_per_unit) if photons_per_unit is not None else (1.0 / b if b > 0 else math.inf)
    lit = img[valid]
    peak = float(np.max(lit, initial=0.0))
    light = float(np.sum(np.maximum(lit, 0.0)))
    applied = 0.0
    if light > 0 and read < NOISE_FREE_READ * peak:      # a computed image: the floor (module doc)
        applied = FLOOR_PHOTONS
        if photons_per_unit is None:
            ppu = min(ppu, FLOOR_PHOTONS / light)
        if read_noise is None:
            read = max(read, 1.0 / ppu)
    return NoiseModel(read, ppu, "given" if given_a is not None else "estimated",
                      "given" if given_b is not None else "estimated", applied, int(r.size), order)


def noise_weights(image, model: NoiseModel, valid) -> np.ndarray:
    """``1 / variance`` per pixel, the signal the leave-one-out mean of the pixel's valid
    3×3 neighbours (5×5 where none is valid, e.g. red or blue Bayer sites), clipped at 0;
    0 where ``valid`` is False.  float64."""
    img = np.asarray(image, np.float64)
    valid = np.asarray(valid, bool)
    s, n = local_mean(img, valid, 1, centre=False)
    if (valid & (n == 0)).any():
        s5, n5 = local_mean(img, valid, 2, centre=False)
        s = np.where(n > 0, s, np.where(n5 > 0, s5, img))
    var = model.variance(np.maximum(s, 0.0))
    # never below one photon's variance (a read noise given as 0); with no photon either (read 0 and
    # no shot noise, both given) the photon of the ideal sensor of FLOOR_PHOTONS over the image
    if math.isfinite(model.photons_per_unit):
        floor = 1.0 / model.photons_per_unit ** 2
    elif model.read_noise > 0:
        floor = 0.0
    else:
        floor = (float(np.sum(np.maximum(img[valid], 0.0))) / FLOOR_PHOTONS) ** 2 or 1.0
    return np.where(valid, 1.0 / np.maximum(var, floor), 0.0)


def lit_pixels(image, model: NoiseModel, valid, k: float = 4.0) -> np.ndarray:
    """Pixels whose 3×3 mean of valid pixels lies more than ``k`` standard deviations (of
    that mean, at zero signal: ``read / √n``) above zero: where the camera saw light."""
    img = np.asarray(image, np.float64)
    valid = np.asarray(valid, bool)
    m, n = local_mean(img, valid, 1, centre=True)
    return valid & (n > 0) & (m > k * model.read_noise / np.sqrt(np.maximum(n, 1.0)))
