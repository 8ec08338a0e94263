"""Discrete light fields: spatial pixel grids on a plane and the angular grid
on the angular plane (the main lens), with the lens aperture as cell weights.

A light field at plane p is a sum of basis elements, one per angular cell k and
pixel i: ``a((w(s,u) - w_k)/Δ0) · rect((s - s_i)/Δp)`` where ``w`` is where the
ray lands on the angular plane and ``a`` is ``rect`` (pillbox basis) or
``Δ0·δ`` (Dirac basis).  Coefficients are stored per cell as images.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .optics import disk_rect_areas

ANGULAR_BASES = ("pillbox", "dirac")


@dataclass(frozen=True)
class Grid1D:
    """``n`` cells of width ``pitch`` whose centres are symmetric about ``center``."""

    n: int
    pitch: float
    center: float = 0.0

    @property
    def centers(self) -> np.ndarray:
        return self.center + (np.arange(self.n) - (self.n - 1) / 2.0) * self.pitch

    @property
    def first(self) -> float:
        """Centre of cell 0."""
        return self.center - (self.n - 1) / 2.0 * self.pitch

    @property
    def lo(self) -> float:
        return self.center - self.n * self.pitch / 2.0

    @property
    def hi(self) -> float:
        return self.center + self.n * self.pitch / 2.0

    def shifted(self, offset: float) -> Grid1D:
        return Grid1D(self.n, self.pitch, self.center + offset)

    @staticmethod
    def covering(lo: float, hi: float, pitch: float, anchor: float | None = None) -> Grid1D:
        """The smallest grid of ``pitch`` covering [lo, hi]; with ``anchor``, cell edges
        fall on ``anchor + m * pitch``."""
        if anchor is None:
            n = max(1, int(np.ceil((hi - lo) / pitch - 1e-9)))
            return Grid1D(n, pitch, 0.5 * (lo + hi))
        m0 = np.floor((lo - anchor) / pitch + 1e-9)
        m1 = np.ceil((hi - anchor) / pitch - 1e-9)
        n = max(1, int(m1 - m0))
        return Grid1D(n, pitch, anchor + (m0 + n / 2.0) * pitch)


def basis_volume(pitch: float, cell_width: float, b: float) -> float:
    """Squared norm of one basis element per axis, ``Δp·Δ0/|b_p|`` (both bases).

    ``b`` is ``∂w/∂u`` of the map from this plane to the angular plane; it is
    zero when the plane is the angular plane or conjugate to it, where no
    light-field discretization exists."""
    if abs(b) < 1e-12:
        raise ValueError("a plane conjugate to the angular plane cannot carry a light-field "
                         "discretization (∂w/∂u = 0)")
    return pitch * cell_width / abs(b)


@dataclass(frozen=True)
class AngularGrid:
    """Square cells tiling the lens's bounding square [-R, R]², weighted by the
    fraction of each cell inside the lens disk (cells wholly outside have weight 0)."""

    radius: float
    samples: tuple[int, int]
    basis: str = "pillbox"

    def __post_init__(self):
        if self.basis not in ANGULAR_BASES:
            raise ValueError(f"angular basis must be one of {ANGULAR_BASES}, got {self.basis!r}")

    @property
    def cell_widths(self) -> tuple[float, float]:
        return (2 * self.radius / self.samples[0], 2 * self.radius / self.samples[1])

    @property
    def s_grid(self) -> Grid1D:
        return Grid1D(self.samples[0], self.cell_widths[0])

    @property
    def t_grid(self) -> Grid1D:
        return Grid1D(self.samples[1], self.cell_widths[1])

    @property
    def weights(self) -> np.ndarray:
        """(n_s, n_t) open fraction of each cell."""
        return disk_coverage(self.s_grid, self.t_grid, 0.0, 0.0, self.radius)


def disk_coverage(grid_s: Grid1D, grid_t: Grid1D, cs: float, ct: float, r: float) -> np.ndarray:
    """(n_s, n_t) fraction of each pixel of a plane covered by a disk (an occluder's opening).

    Pixels wholly inside or outside are decided in bulk; only the pixels the
    rim crosses get the exact area."""
    hs, ht = grid_s.pitch / 2, grid_t.pitch / 2
    s = grid_s.centers[:, None] - cs
    t = grid_t.centers[None, :] - ct
    near = np.hypot(np.maximum(np.abs(s) - hs, 0), np.maximum(np.abs(t) - ht, 0))
    far = np.hypot(np.abs(s) + hs, np.abs(t) + ht)
    out = np.where(far <= r, 1.0, 0.0)
    a, b = np.nonzero((near < r) & (far > r))
    out[a, b] = disk_rect_areas(s[a, 0] - hs, s[a, 0] + hs, t[0, b] - ht, t[0, b] + ht, r) / (4 * hs * ht)
    return out


def spread_subsets(weights: np.ndarray, n: int) -> list[np.ndarray]:
    """``n`` disjoint boolean masks of the angular cells, covering each cell once, each
    spread evenly over the whole aperture (ordered subsets, docs/reconstruction.md §4).

    Cell ``(i, j)`` goes to subset ``(q·i + j) mod n``: every subset is a translate of
    one lattice of cells whose shortest vector is as long as ``n`` allows (a rank-1
    lattice: ``q`` maximises it; for 8×8 cells and n = 4 the 2×2 polyphase-like grid,
    n = 8 a near-hexagonal one).  Any ``n`` consecutive cells of a row fall in ``n``
    different subsets, so every compact patch of the aperture holds about the same
    share of each subset: each subset sees the flame through the whole lens, not from
    one side.  Among equally spread lattices ``q`` is picked to balance the subsets'
    aperture weight (open area; the solver scales each subset by total/part anyway)."""
    w = np.asarray(weights, dtype=np.float64)
    n = int(n)
    i, j = np.indices(w.shape)
    if n >= w.size:                     # a cell per subset (the rest stay empty)
        k = np.arange(w.size).reshape(w.shape)
        return [k == m for m in range(n)]
    # squared shortest vector of each lattice {(a, b): q·a + b ≡ 0 (mod n)}: it is at most
    # about 2n/√3 long, so rows a <= √(2n) suffice, each with its shortest b
    q = np.arange(n)[:, None]
    a = np.arange(int(np.sqrt(2 * n)) + 2)[None, :]
    r = (q * a) % n
    b = np.minimum(r, n - r)
    lengths = np.where(a == 0, n * n, a * a + b * b)
    shortest = lengths.min(axis=1)

    def imbalance(q):
        parts = np.bincount(((q * i + j) % n).ravel(), weights=w.ravel(), minlength=n)
        return float(parts.max() - parts.min())

    best = np.flatnonzero(shortest == shortest.max())
    q_best = min((int(c) for c in best), key=lambda c: (imbalance(c), c))
    label = (q_best * i + j) % n
    return [label == m for m in range(n)]
