"""Paraxial affine ray optics (paper Table I), one transverse axis at a time.

A ray crossing a plane normal to the optical axis is ``(s, u)``: position in
mm and slope ``u = ds/dz``.  The transverse axes are independent, so every map
here acts on one axis; the same map (with that axis's lens centre) serves the
other.  Maps compose by 3x3 homogeneous matrices and invert exactly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RayMap:
    """``s' = A s + B u + C``, ``u' = D s + E u + F``."""

    A: float = 1.0
    B: float = 0.0
    C: float = 0.0
    D: float = 0.0
    E: float = 1.0
    F: float = 0.0

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.A, self.B, self.C], [self.D, self.E, self.F], [0.0, 0.0, 1.0]])

    @staticmethod
    def from_matrix(m: np.ndarray) -> RayMap:
        return RayMap(*(float(v) for v in (m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2])))

    def then(self, other: RayMap) -> RayMap:
        """The map that applies ``self`` first, then ``other`` (``other.matrix @ self.matrix``,
        written out: model building composes tens of thousands of these)."""
        a, b, c, d, e, f = self.A, self.B, self.C, self.D, self.E, self.F
        return RayMap(other.A * a + other.B * d, other.A * b + other.B * e, other.A * c + other.B * f + other.C,
                      other.D * a + other.E * d, other.D * b + other.E * e, other.D * c + other.E * f + other.F)

    def inverse(self) -> RayMap:
        """The inverse map (elementwise where the fields are arrays: many maps at once)."""
        det = self.A * self.E - self.B * self.D
        if np.any(np.abs(det) < 1e-300):
            raise ValueError("ray map is singular and has no inverse")
        a, b, d, e = self.E / det, -self.B / det, -self.D / det, self.A / det
        return RayMap(a, b, -(a * self.C + b * self.F), d, e, -(d * self.C + e * self.F))

    def __call__(self, s, u):
        return self.A * s + self.B * u + self.C, self.D * s + self.E * u + self.F


def propagation(d: float) -> RayMap:
    """Free-space propagation by ``d`` mm along the axis."""
    return RayMap(B=float(d))


def thin_lens(f: float, center: float = 0.0) -> RayMap:
    """Refraction by an ideal thin lens of focal length ``f`` centred at ``center``."""
    if f == 0 or not np.isfinite(f):
        raise ValueError(f"focal length must be finite and non-zero, got {f}")
    return RayMap(D=-1.0 / f, F=float(center) / f)


def compose(*maps: RayMap) -> RayMap:
    """Compose maps in the order light meets them (first argument first)."""
    out = RayMap()
    for m in maps:
        out = out.then(m)
    return out


def focus_distance(f: float, image_distance: float) -> float:
    """Object distance in front of a thin lens that images onto ``image_distance`` behind it."""
    inv = 1.0 / f - 1.0 / image_distance
    if abs(inv) < 1e-15:
        return float("inf")
    return 1.0 / inv


# --------------------------------------------------------------------------
# Exact areas of rectangles intersected with disks (aperture weights, masks).

def _disk_strip_integral(x0: float, x1: float, y0: float, y1: float, r: float) -> float:
    """∫_{x0}^{x1} |[y0, y1] ∩ [-h(x), h(x)]| dx with h = sqrt(r² - x²), for [x0, x1] ⊂ [-r, r]."""

    def H(x):  # antiderivative of h
        x = min(max(x, -r), r)
        return 0.5 * (x * np.sqrt(max(r * r - x * x, 0.0)) + r * r * np.arcsin(x / r))

    cuts = {x0, x1}
    for y in (y0, y1):
        if abs(y) < r:
            xc = np.sqrt(r * r - y * y)
            for c in (-xc, xc):
                if x0 < c < x1:
                    cuts.add(c)
    pts = sorted(cuts)
    total = 0.0
    for a, b in zip(pts[:-1], pts[1:]):
        if b <= a:
            continue
        hm = np.sqrt(max(r * r - (0.5 * (a + b)) ** 2, 0.0))
        top_is_h = hm < y1
        bot_is_h = -hm > y0
        # integrand = min(y1, h) - max(y0, -h), when positive
        if min(y1, hm) - max(y0, -hm) <= 0:
            continue
        top = (H(b) - H(a)) if top_is_h else y1 * (b - a)
        bot = -(H(b) - H(a)) if bot_is_h else y0 * (b - a)
        total += top - bot
    return total


def disk_rect_areas(x0, x1, y0, y1, r: float) -> np.ndarray:
    """``disk_rect_area`` elementwise over arrays (disk at the origin), in closed form:
    the overlap of [y0, y1] with [-h(u), h(u)] is clip(y1, ±h) - clip(y0, ±h), and
    ``∫ clip(y, ±h(u)) du`` is piecewise the antiderivative of h or a line."""
    x0, x1, y0, y1 = (np.asarray(v, dtype=float) for v in (x0, x1, y0, y1))
    a, b = np.clip(x0, -r, r), np.clip(x1, -r, r)
    return np.maximum(_clip_integral(y1, a, b, r) - _clip_integral(y0, a, b, r), 0.0)


def _clip_integral(y, a, b, r):
    """∫_a^b clip(y, -h(u), h(u)) du, h = sqrt(r² - u²), for -r <= a <= b <= r."""
    def H(x):
        return 0.5 * (x * np.sqrt(np.maximum(r * r - x * x, 0.0)) + r * r * np.arcsin(np.clip(x / r, -1.0, 1.0)))

    xc = np.sqrt(np.maximum(r * r - y * y, 0.0))       # |y| >= r: xc = 0, clip is ±h everywhere
    sg = np.sign(y)
    # u < -xc and u > xc: clip = sign(y)·h;  |u| <= xc: clip = y
    outer = (H(np.minimum(b, -xc)) - H(np.minimum(a, -xc))) + (H(np.maximum(b, xc)) - H(np.maximum(a, xc)))
    inner = np.clip(b, -xc, xc) - np.clip(a, -xc, xc)
    return sg * outer + np.where(np.abs(y) < r, y, 0.0) * inner


def disk_rect_area(x0: float, x1: float, y0: float, y1: float, r: float,
                   cx: float = 0.0, cy: float = 0.0) -> float:
    """Exact area of the rectangle [x0,x1]×[y0,y1] inside the disk of radius r at (cx, cy)."""
    x0, x1, y0, y1 = x0 - cx, x1 - cx, y0 - cy, y1 - cy
    a, b = max(x0, -r), min(x1, r)
    if b <= a or y1 <= -r or y0 >= r:
        return 0.0
    return _disk_strip_integral(a, b, y0, y1, r)
