"""Resampling the volume into a camera's frame (paper §III-A, eq. 19-23).

The camera-frame volume is ``f_r(q) = f(R q)`` with ``R`` the camera axes in
world coordinates and ``q`` measured from the volume centre.  ``R = P M``
with ``P`` a signed permutation (whole quarter turns: an exact transpose and
flip of the array) and ``M`` the remainder, each axis under 45°, factored as
``M = D S_z S_x S_y``: the diagonal ``D`` only rescales voxel sizes (eq. 21),
and each shear is an L2 projection onto the new voxel basis along one axis
with an offset linear in the other two (eq. 22-23).  With the offset taken at
each column's centre (as eq. 23) the projection is a box-box overlap, the
``width = 0`` case of the transport footprint, so the same formula and kernel
serve both.  The adjoint of every step is its transpose.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .lightfield import Grid1D
from .transport import band_taps, footprint, footprint_band

Grid3 = tuple[Grid1D, Grid1D, Grid1D]


def look_at_rotation(position, look_at, up) -> np.ndarray:
    """Columns: camera x (right), y (up), z (toward the camera) in world coordinates."""
    position, look_at, up = (np.asarray(v, dtype=float) for v in (position, look_at, up))
    forward = look_at - position
    if not np.all(np.isfinite(forward)) or not np.all(np.isfinite(up)):
        raise ValueError("position, look_at and up must be finite")
    if np.linalg.norm(forward) < 1e-12:
        raise ValueError("look_at coincides with position")
    # scaled by their largest component first, so huge or tiny vectors neither overflow nor underflow
    forward = forward / np.max(np.abs(forward))
    forward /= np.linalg.norm(forward)
    if not np.any(up):
        raise ValueError("up is parallel to the viewing direction")
    up = up / np.max(np.abs(up))
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9 * float(np.linalg.norm(up)):
        raise ValueError("up is parallel to the viewing direction")
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    return np.column_stack([right, true_up, -forward])


def _rotations_of_cube():
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            P = np.zeros((3, 3))
            for a, (p, s) in enumerate(zip(perm, signs)):
                P[p, a] = s
            if np.linalg.det(P) > 0:
                yield P


QUARTER_TURNS = tuple(_rotations_of_cube())


def split_quarter_turns(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R = P M`` with ``P`` the quarter-turn rotation that leaves ``M`` closest to identity."""
    P = max(QUARTER_TURNS, key=lambda Q: float(np.trace(Q.T @ R)))
    M = P.T @ R
    M[np.abs(M) < 1e-14] = 0.0
    return P, M


def shear_factors(M: np.ndarray):
    """``M = D S_z S_x S_y`` (eq. 19). Returns D (3,), and (a,b), (c,d), (e,g):
    S_z: z += a x + b y;  S_x: x += c y + d z;  S_y: y += e x + g z."""
    Dy = M[1, 1]
    if abs(Dy) < 1e-9:
        raise ValueError("rotation too far from the quarter-turn grid to factor")
    e, g = M[1, 0] / Dy, M[1, 2] / Dy
    Dx = M[0, 0] - M[0, 1] * e
    c = M[0, 1] / Dx
    d = M[0, 2] / Dx - c * g
    AB = np.linalg.solve(np.array([[1 + c * e, e], [c, 1.0]]), np.array([M[2, 0], M[2, 1]]))
    A, B = AB
    Dz = M[2, 2] - A * (c * g + d) - B * g
    D = np.array([Dx, Dy, Dz])
    if np.any(D <= 0):
        raise ValueError("rotation factorization produced a non-positive scale")
    return D, (A / Dz, B / Dz), (c, d), (e, g)


@dataclass(frozen=True)
class Shear:
    """``out(p) = in(p + (offset along ``axis``))`` with offset ``k1*coord[o1] + k2*coord[o2]``,
    projected onto ``out_grid`` (which equals ``in_grid`` except along ``axis``)."""

    axis: int
    coeffs: tuple[float, float]
    in_grid: Grid3
    out_grid: Grid3

    @property
    def others(self) -> tuple[int, int]:
        o1, o2 = (a for a in range(3) if a != self.axis)
        return o1, o2

    def offsets(self) -> np.ndarray:
        """(n_o1, n_o2) shift of each column along ``axis``."""
        o1, o2 = self.others
        c1 = self.in_grid[o1].centers[:, None]
        c2 = self.in_grid[o2].centers[None, :]
        return self.coeffs[0] * c1 + self.coeffs[1] * c2

    def _kernel(self):
        o1, o2 = self.others
        sweep = float(np.hypot(self.coeffs[0] * self.in_grid[o1].pitch, self.coeffs[1] * self.in_grid[o2].pitch))
        out = self.out_grid[self.axis]
        height = 1.0 if sweep <= out.pitch else out.pitch / sweep
        return (1.0, -self.offsets(), self.in_grid[self.axis], out, sweep, height, 1.0 / out.pitch)

    def matrices(self) -> np.ndarray:
        """(n_o1, n_o2, n_out, n_in): the L2 projection of each sheared column."""
        return footprint(*self._kernel())

    def band(self, transpose=False):
        """(start, coeffs, taps) of ``matrices()`` with rows over (n_o1, n_o2, rows)."""
        k = self._kernel()
        taps = band_taps(k[0], k[2], k[3], k[4], transpose)
        start, C = footprint_band(*k, taps, transpose)
        return start, C, taps


def _support_bounds(A: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Bounding box of {p : A p ∈ box}, given the box's corners."""
    pts = np.linalg.solve(A, corners.T).T
    return np.stack([pts.min(axis=0), pts.max(axis=0)], axis=1)


@dataclass(frozen=True)
class Resampling:
    """World volume (array along world axes) → camera-frame volume."""

    R: np.ndarray
    P: np.ndarray
    M: np.ndarray
    permuted_grid: Grid3
    shears: tuple[Shear, ...]
    out_grid: Grid3
    world_shape: tuple[int, int, int]
    oversample: int = 1

    @property
    def is_permutation(self) -> bool:
        return not self.shears

    @staticmethod
    def build(R: np.ndarray, shape, voxel_size, oversample: int = 1) -> Resampling:
        """``oversample``: split each voxel into ``oversample³`` (an exact change of
        basis) before shearing, so a rotated camera sees finer camera-aligned boxes;
        ignored for pure quarter turns, which need no resampling."""
        R = np.asarray(R, dtype=float)
        P, M = split_quarter_turns(R)
        perm = [int(np.argmax(np.abs(P[:, a]))) for a in range(3)]
        g0, g1, g2 = (Grid1D(int(shape[p]), float(voxel_size[p])) for p in perm)
        pgrid: Grid3 = (g0, g1, g2)
        n0, n1, n2 = (int(n) for n in shape)
        world_shape = (n0, n1, n2)
        if np.allclose(M, np.eye(3), atol=1e-12):
            return Resampling(R, P, np.eye(3), pgrid, (), pgrid, world_shape)
        m = int(oversample)
        fine = tuple(Grid1D(g.n * m, g.pitch / m) for g in pgrid)
        D, (a, b), (c, d), (e, g) = shear_factors(M)
        half = np.array([gr.n * gr.pitch / 2 for gr in fine])
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        Dm = np.diag(D)
        Sz = np.array([[1, 0, 0], [0, 1, 0], [a, b, 1.0]])
        Sx = np.array([[1, c, d], [0, 1, 0], [0, 0, 1.0]])
        Sy = np.array([[1, 0, 0], [e, 1, g], [0, 0, 1.0]])
        g0, g1, g2 = (Grid1D(gr.n, gr.pitch / Di, gr.center / Di) for gr, Di in zip(fine, D))
        grid: Grid3 = (g0, g1, g2)
        shears = []
        acc = Dm
        for axis, S, coeffs in ((2, Sz, (a, b)), (0, Sx, (c, d)), (1, Sy, (e, g))):
            acc = acc @ S
            if coeffs == (0.0, 0.0) or np.allclose(coeffs, 0.0, atol=1e-15):
                continue
            lo, hi = _support_bounds(acc, corners)[axis]
            pitch = grid[axis].pitch
            new = Grid1D.covering(lo - pitch, hi + pitch, pitch)
            new = Grid1D(new.n, pitch, 0.0 if abs(new.center) < 1e-9 * pitch else new.center)
            o0, o1, o2 = (new if i == axis else grid[i] for i in range(3))
            out: Grid3 = (o0, o1, o2)
            shears.append(Shear(axis, (float(coeffs[0]), float(coeffs[1])), grid, out))
            grid = out
        return Resampling(R, P, M, pgrid, tuple(shears), grid, world_shape, m)

    # -- quarter turns ------------------------------------------------------
    def _axes(self):
        perm = [int(np.argmax(np.abs(self.P[:, a]))) for a in range(3)]
        return perm, [a for a in range(3) if self.P[perm[a], a] < 0]

    def quarter_turn(self, x: np.ndarray) -> np.ndarray:
        """Array along world axes → array along the permuted axes ``g(p') = f(P p')``."""
        perm, flips = self._axes()
        y = np.transpose(x, perm)
        return np.flip(y, axis=flips) if flips else y

    def quarter_turn_adjoint(self, y: np.ndarray) -> np.ndarray:
        perm, flips = self._axes()
        return np.transpose(np.flip(y, axis=flips) if flips else y, np.argsort(perm))

    def permute(self, x: np.ndarray) -> np.ndarray:
        """Quarter turns, then each voxel split ``oversample³`` times."""
        y = self.quarter_turn(x)
        for a in range(3) if self.oversample > 1 else ():
            y = np.repeat(y, self.oversample, axis=a)
        return y

    def unpermute(self, y: np.ndarray) -> np.ndarray:
        """The adjoint of ``permute``."""
        m = self.oversample
        if m > 1:
            n = [s // m for s in y.shape]
            y = y.reshape(n[0], m, n[1], m, n[2], m).sum(axis=(1, 3, 5))
        return self.quarter_turn_adjoint(y)
