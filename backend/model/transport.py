"""Light transport between two planes for one axis and every angular cell
(paper §II-C; docs/model.md, *Footprint*), and the same 1-D footprint
for volume shears.

For a ray leaving plane q at ``s`` that lands on the angular plane at ``w``
and on plane p at ``s_p = α s + γ w + δ``, the transport entry between pixel
j of q and pixel i of p in angular cell k is

    B_ij = scale · h · (1/|α|) ∫_{x ∈ α·pixel_j + c_k − s_i} T(x) dx,

with ``c_k = γ w_k + δ`` and ``T`` the unit-height trapezoid that is the box
of the target pixel (width P) convolved with the box swept by the cell
(width W = |γ|Δ0 for the pillbox basis, 0 for Dirac).  ``h`` is the height of
``g_k`` (``min(Δ0, P/|γ|)`` pillbox, ``Δ0`` Dirac) and ``scale = 1/|b_q|``.
The integral is a difference of the trapezoid's piecewise-quadratic
antiderivative, so each entry costs O(1); it stays exact as γ → 0 (in focus)
and for α < 0 (inverted images).  The OpenCL path uses these same entries:
``kernels/camera.cl`` (``footprint_entry``, in double precision where the device has it)
tabulates them on the device as bands (``band_table``, the layout of ``footprint_band``)
that the gather kernels apply, and computes the rotation's shear entries on the fly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .lightfield import Grid1D
from .optics import RayMap

# Below this |α|·Δq (relative to P) the pixel is a point and the mean of T over it is T(mid).
ALPHA_EPS = 1e-9


def trapezoid_integral(x0, x1, plateau, ramp):
    """∫_{x0}^{x1} T(x) dx for the unit trapezoid with half plateau ``plateau`` and ramp ``ramp``."""
    b = plateau + ramp

    def F(x):  # antiderivative from -inf
        x = np.clip(x, -b, b)
        left = np.where(ramp > 0, (x + b) ** 2 / (2 * np.where(ramp > 0, ramp, 1.0)), 0.0)
        mid = 0.5 * ramp + (x + plateau)
        right = 2 * plateau + ramp - np.where(ramp > 0, (b - x) ** 2 / (2 * np.where(ramp > 0, ramp, 1.0)), 0.0)
        return np.where(x < -plateau, left, np.where(x <= plateau, mid, right))

    return F(x1) - F(x0)


def trapezoid_value(x, plateau, ramp):
    ax = np.abs(x)
    return np.where(ax <= plateau, 1.0,
                    np.where(ax < plateau + ramp, (plateau + ramp - ax) / np.where(ramp > 0, ramp, 1.0), 0.0))


def _entries(alpha, offset, sj, si, src_pitch, P, width, height, scale):
    """The entry formula, elementwise over broadcast source/target centres."""
    plateau = 0.5 * abs(P - width)
    ramp = min(P, width)
    if abs(alpha) * src_pitch > ALPHA_EPS * P:
        xa = alpha * (sj - 0.5 * src_pitch) + offset - si
        xb = alpha * (sj + 0.5 * src_pitch) + offset - si
        integral = trapezoid_integral(np.minimum(xa, xb), np.maximum(xa, xb), plateau, ramp) / abs(alpha)
    else:
        integral = src_pitch * trapezoid_value(alpha * sj + offset - si, plateau, ramp)
    return scale * height * integral


def footprint(alpha, offset, src: Grid1D, dst: Grid1D, width, height, scale):
    """Dense entries ``[..., i, j]`` (target i, source j) for each leading offset."""
    offset = np.asarray(offset, dtype=float)[..., None, None]
    return _entries(alpha, offset, src.centers[None, :], dst.centers[:, None],
                    src.pitch, dst.pitch, width, height, scale)


def band_taps(alpha, src: Grid1D, dst: Grid1D, width, transpose=False) -> int:
    """Entries per row that can be non-zero (rows: targets, or sources if ``transpose``)."""
    reach = 0.5 * (dst.pitch + width) + 0.5 * abs(alpha) * src.pitch
    if transpose:
        return min(int(np.ceil(2 * reach / dst.pitch)) + 2, dst.n)
    if abs(alpha) * src.pitch <= ALPHA_EPS * dst.pitch:
        return src.n
    return min(int(np.ceil(2 * reach / (abs(alpha) * src.pitch))) + 2, src.n)


def footprint_band(alpha, offset, src: Grid1D, dst: Grid1D, width, height, scale, taps,
                   transpose=False):
    """The same entries as ``footprint``, only ``taps`` per row: (start[..., row],
    coeffs[..., row, tap]).  Rows are targets (forward gathers) or, with
    ``transpose``, sources (adjoint gathers); columns outside the grid are zero."""
    offset = np.asarray(offset, dtype=float)[..., None]
    reach = 0.5 * (dst.pitch + width) + 0.5 * abs(alpha) * src.pitch
    if transpose:
        rows, cols = src, dst
        centre = alpha * src.centers + offset              # where source j lands
        lo = np.floor((centre - reach - cols.first) / cols.pitch)
    else:
        rows, cols = dst, src
        if abs(alpha) * src.pitch > ALPHA_EPS * dst.pitch:
            centre = (dst.centers - offset) / alpha        # source position imaged onto target i
            lo = np.floor((centre - reach / abs(alpha) - cols.first) / cols.pitch)
        else:
            lo = np.zeros(np.broadcast_shapes(offset.shape, (dst.n,)))
    taps = min(int(taps), cols.n)
    start = np.clip(lo, 0, max(cols.n - taps, 0)).astype(np.int64)
    idx = start[..., None] + np.arange(taps)
    col_centres = cols.first + idx * cols.pitch
    row_centres = rows.centers[:, None]
    if transpose:
        C = _entries(alpha, offset[..., None], row_centres, col_centres, src.pitch, dst.pitch,
                     width, height, scale)
    else:
        C = _entries(alpha, offset[..., None], col_centres, row_centres, src.pitch, dst.pitch,
                     width, height, scale)
    C = np.where(idx < cols.n, C, 0.0)
    return start.astype(np.int32), C


def transport_parameters(to_target: RayMap, to_angular: RayMap, cell_centers, cell_width: float, basis: str,
                         dst_pitch):
    """(alpha, offsets[..., cell], width, height, scale) of ``Transport1D.between``, elementwise
    where the maps' fields are arrays (many lenslets at once, the same arithmetic)."""
    a_q, b_q, c_q = to_angular.A, to_angular.B, to_angular.C
    if np.any(np.abs(b_q) < 1e-12):
        raise ValueError("source plane is conjugate to the angular plane")
    E, F, G = to_target.A, to_target.B, to_target.C
    alpha = E - F * a_q / b_q
    gamma = F / b_q
    delta = G - F * c_q / b_q
    width: np.ndarray
    height: np.ndarray
    if basis == "pillbox":
        width = np.abs(gamma) * cell_width
        with np.errstate(divide="ignore"):
            height = np.where(width <= dst_pitch, cell_width, dst_pitch / np.abs(gamma))
    else:
        width, height = np.asarray(0.0 * gamma), np.asarray(cell_width + 0.0 * gamma)
    offsets = np.multiply.outer(gamma, np.asarray(cell_centers, dtype=float)) + np.expand_dims(delta, -1)
    return alpha, offsets, width, height, 1.0 / np.abs(b_q)


@dataclass(frozen=True)
class Transport1D:
    """One axis of the transport from plane q (``src``) to plane p (``dst``) for every
    angular cell: ``offsets[k] = γ w_k + δ``."""

    src: Grid1D
    dst: Grid1D
    alpha: float
    offsets: np.ndarray
    width: float
    height: float
    scale: float

    @staticmethod
    def between(src: Grid1D, dst: Grid1D, to_target: RayMap, to_angular: RayMap,
                cell_centers: np.ndarray, cell_width: float, basis: str) -> Transport1D:
        """From the ray maps q→p (``to_target``) and q→angular plane (``to_angular``)."""
        alpha, offsets, width, height, scale = transport_parameters(to_target, to_angular, cell_centers,
                                                                    cell_width, basis, dst.pitch)
        return Transport1D(src, dst, float(alpha), offsets, float(width), float(height), float(scale))

    def matrices(self) -> np.ndarray:
        """(n_cells, dst.n, src.n) float64."""
        return footprint(self.alpha, self.offsets, self.src, self.dst, self.width, self.height, self.scale)

    def taps(self, transpose=False) -> int:
        return band_taps(self.alpha, self.src, self.dst, self.width, transpose)

    def band(self, taps: int, transpose=False):
        """(start (n_cells, rows), coeffs (n_cells, rows, taps)) of ``matrices()``."""
        return footprint_band(self.alpha, self.offsets, self.src, self.dst, self.width, self.height,
                              self.scale, taps, transpose)

    def reach(self) -> float:
        """Half-width in target coordinates beyond which an entry is zero."""
        return 0.5 * (self.dst.pitch + self.width) + 0.5 * abs(self.alpha) * self.src.pitch

    def target_range(self) -> tuple[float, float]:
        """Interval of the target plane this transport can reach (over all cells)."""
        lo = self.alpha * np.array([self.src.lo, self.src.hi])
        return (float(lo.min() + self.offsets.min() - 0.5 * self.width),
                float(lo.max() + self.offsets.max() + 0.5 * self.width))

