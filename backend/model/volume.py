"""The voxel volume (pillbox voxels, paper eq. 16), volume files placed on it, and analytic
phantoms."""
from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..files.io import (
    FileFormatError,
    FileFormatWarning,
    check_volume_shape,
    checked_volume,
    read_vdb_block,
    read_volume,
)
from .lightfield import Grid1D


@dataclass(frozen=True)
class VolumeGrid:
    """``shape`` voxels along world x, y, z of size ``voxel_size`` (mm) centred at ``center``."""

    shape: tuple[int, int, int]
    voxel_size: tuple[float, float, float]
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def axes(self) -> tuple[Grid1D, Grid1D, Grid1D]:
        gx, gy, gz = (Grid1D(int(n), float(d), float(c))
                      for n, d, c in zip(self.shape, self.voxel_size, self.center))
        return gx, gy, gz

    @property
    def extent(self) -> np.ndarray:
        return np.asarray(self.shape) * np.asarray(self.voxel_size)

    @property
    def voxel_volume(self) -> float:
        return float(np.prod(self.voxel_size))

    def refined(self, factor: int) -> VolumeGrid:
        nx, ny, nz = self.shape
        dx, dy, dz = self.voxel_size
        return VolumeGrid((int(nx) * factor, int(ny) * factor, int(nz) * factor),
                          (float(dx) / factor, float(dy) / factor, float(dz) / factor), self.center)

    def corners(self) -> np.ndarray:
        half = self.extent / 2
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return np.asarray(self.center) + signs * half


def downsample(x: np.ndarray, factor: int) -> np.ndarray:
    """Average ``factor³`` blocks: the L2 projection of a fine voxel grid onto the coarse one."""
    n = np.asarray(x.shape) // factor
    return x.reshape(n[0], factor, n[1], factor, n[2], factor).mean(axis=(1, 3, 5))


class GridMismatch(ValueError):
    """A block of voxels that cannot be placed on a volume grid (the message says why;
    the caller names the file)."""


def _box_text(lo, hi) -> str:
    return " × ".join(f"[{a:g}, {b:g}]" for a, b in zip(lo, hi)) + " mm"


def _overlap_matrix(src_lo: float, src_pitch: float, n_src: int, grid: Grid1D) -> np.ndarray:
    """``R[m, i]``: the fraction of target cell ``m`` covered by source cell ``i`` (1-D
    box overlaps): the L2 projection of pillbox cells onto pillbox cells."""
    src = src_lo + np.arange(n_src + 1) * src_pitch
    tgt = grid.center - grid.n * grid.pitch / 2 + np.arange(grid.n + 1) * grid.pitch
    lo = np.maximum(tgt[:-1, None], src[None, :-1])
    hi = np.minimum(tgt[1:, None], src[None, 1:])
    return np.clip(hi - lo, 0.0, None) / grid.pitch


def place_block(block: np.ndarray, first_center, voxel_size, grid: VolumeGrid, refine: bool = False,
                resample: bool = True) -> tuple[np.ndarray, VolumeGrid, bool]:
    """The axis-aligned block of voxels ``block`` (voxel ``(0, 0, 0)`` centred at
    ``first_center``, voxels of ``voxel_size``, mm) as a volume on ``grid``, zero outside
    the block.  Returns ``(volume, its grid, resampled)``.

    A block on the grid (same voxel size, centres aligned) is placed as is; with
    ``refine`` so is one on an integer refinement of it (voxel size an integer fraction,
    aligned), on ``grid.refined(f)``.  Anything else is resampled conservatively
    (``resample``: each voxel the box average of the block over it, which keeps the
    total emission) onto ``grid``, or with ``refine`` onto the finest integer
    refinement no finer than the block; without ``resample`` it is a ``GridMismatch``.
    Non-zero voxels outside the grid's box are a ``GridMismatch`` (they would be lost)."""
    block = np.asarray(block)
    v = np.asarray(voxel_size, float)
    first = np.asarray(first_center, float)
    d = np.asarray(grid.voxel_size, float)
    box_lo = np.asarray(grid.center, float) - grid.extent / 2
    box_hi = box_lo + grid.extent
    nonzero = np.argwhere(block != 0)
    if nonzero.size:
        lo = first + (nonzero.min(axis=0) - 0.5) * v
        hi = first + (nonzero.max(axis=0) + 0.5) * v
        slack = 1e-6 * v
        if (lo < box_lo - slack).any() or (hi > box_hi + slack).any():
            raise GridMismatch(f"its non-zero voxels span {_box_text(lo, hi)}, beyond the scene's volume box "
                               f"{_box_text(box_lo, box_hi)} ([volume] shape {list(grid.shape)}, voxel_size "
                               f"{list(grid.voxel_size)}, center {list(grid.center)})")
    ratio = d / v
    factor = int(round(float(ratio[0])))
    if factor >= 1 and np.allclose(ratio, factor, rtol=1e-6, atol=0) and (factor == 1 or refine):
        target = grid.refined(factor)
        t_first = np.asarray(target.center) - (np.asarray(target.shape) - 1) / 2 * np.asarray(target.voxel_size)
        offset = (first - t_first) / v
        start = np.round(offset).astype(int)
        if np.allclose(offset, start, atol=1e-3, rtol=0):
            return _placed(block, start, target), target, False
    if not resample:
        shift = np.mod((first - box_lo) / v - 0.5, 1.0)
        what = (f"its voxel centres are shifted from the scene's by {np.round(shift, 4).tolist()} voxel"
                if factor >= 1 and np.allclose(ratio, factor, rtol=1e-6, atol=0) else
                f"voxel size {v.tolist()} mm, the scene's is {d.tolist()} mm"
                + (" or an integer fraction of it" if refine else ""))
        raise GridMismatch(what)
    finest = int(np.floor(float(ratio.min()) * (1 + 1e-9))) if refine else 1
    target = grid.refined(max(1, finest))
    out = block.astype(np.float64)
    rx, ry, rz = (_overlap_matrix(float(first[a] - v[a] / 2), float(v[a]), block.shape[a], target.axes[a])
                  for a in range(3))
    out = np.tensordot(rx, out, axes=(1, 0))              # (Mx, ny, nz)
    out = np.tensordot(ry, out, axes=(1, 1))              # (My, Mx, nz)
    out = np.tensordot(rz, out, axes=(1, 2))              # (Mz, My, Mx)
    return np.ascontiguousarray(out.transpose(2, 1, 0)), target, True


def _placed(block: np.ndarray, start: np.ndarray, target: VolumeGrid) -> np.ndarray:
    """``block`` put at index ``start`` of a zero volume of ``target``'s shape; the parts
    outside are all zero (``place_block`` checked)."""
    out = np.zeros(target.shape, dtype=np.float64)
    src, dst = [], []
    for a in range(3):
        lo, hi = int(start[a]), int(start[a]) + block.shape[a]
        c_lo, c_hi = max(lo, 0), min(hi, target.shape[a])
        if c_hi <= c_lo:
            return out
        dst.append(slice(c_lo, c_hi))
        src.append(slice(c_lo - lo, c_hi - lo))
    out[tuple(dst)] = block[tuple(src)]
    return out


def read_volume_on_grid(path, grid: VolumeGrid, refine: bool = False) -> np.ndarray:
    """A volume file (.npy or .vdb) as float64 on ``grid``, or with ``refine`` on
    ``grid.refined(f)`` for an integer ``f`` (the caller reads ``f`` from the shape): a .npy
    by its shape, a .vdb by its transform, its active region placed in the box (resampled
    conservatively, with a ``FileFormatWarning``, when its voxels are not those of the grid;
    refused when it reaches outside the box).  Checked as ``files.io.read_volume`` checks."""
    if Path(path).suffix.lower() != ".vdb":
        arr = read_volume(path)
        check_volume_shape(path, arr.shape, grid.shape, refine)
        return arr
    block, first, voxel = read_vdb_block(path)
    if not np.isfinite(block).all():                 # before any arithmetic on it
        bad = np.argwhere(~np.isfinite(block))
        raise FileFormatError(f"{path}: {len(bad)} NaN/inf voxel(s) in its active region")
    try:
        arr, target, resampled = place_block(block, first, voxel, grid, refine=refine)
    except GridMismatch as e:
        raise FileFormatError(f"{path}: {e}") from None
    if resampled:
        warnings.warn(f"{path}: voxel size {voxel.tolist()} mm, first voxel centre {np.round(first, 6).tolist()} mm "
                      f"is not on the scene's grid (voxel size {list(grid.voxel_size)} mm, centre "
                      f"{list(grid.center)} mm); resampled conservatively onto {list(target.shape)} voxels of "
                      f"{list(target.voxel_size)} mm (box averages, total emission kept)",
                      FileFormatWarning, stacklevel=2)
    return checked_volume(path, arr)


# --------------------------------------------------------------------------
# Phantoms: analytic emission densities in units of the volume's half-extent (a point
# p in [-1, 1]³), each a shape with ``density(p)``; a phantom is a list of shapes whose
# densities add.  ``voxelize`` box-integrates them at any resolution.

@dataclass(frozen=True)
class Ellipsoid:
    center: tuple[float, float, float]      # in half-extents, [-1, 1]
    semi_axes: tuple[float, float, float]   # in half-extents
    value: float
    tilt: tuple[float, float] = (0.0, 0.0)  # rotation about z then about x, radians

    def density(self, pts: np.ndarray) -> np.ndarray:
        return self.value * self.inside(pts)

    def inside(self, pts: np.ndarray) -> np.ndarray:
        local = (pts - np.asarray(self.center)) @ _tilt_matrix(self.tilt)
        return np.sum((local / np.asarray(self.semi_axes)) ** 2, axis=-1) <= 1.0


@dataclass(frozen=True)
class _RotatedEllipsoid:
    center: tuple[float, float, float]
    semi_axes: tuple[float, float, float]
    azimuth: float                           # rotation of the local x axis toward +z, radians

    def inside(self, pts: np.ndarray) -> np.ndarray:
        d = pts - np.asarray(self.center)
        c, s = np.cos(self.azimuth), np.sin(self.azimuth)
        radial = d[..., 0] * c + d[..., 2] * s
        tangential = -d[..., 0] * s + d[..., 2] * c
        a, b, t = self.semi_axes
        return (radial / a) ** 2 + (d[..., 1] / b) ** 2 + (tangential / t) ** 2 <= 1.0


@dataclass(frozen=True)
class Lobe:
    """A bulge on the plume's cone: an ellipsoid centred ``offset`` outside the cone's
    mid-surface at height ``height`` and azimuth ``azimuth`` (radians from +x toward +z),
    semi-axes (radial, vertical, tangential)."""
    azimuth: float
    height: float
    semi_axes: tuple[float, float, float]
    offset: float = 0.18


@dataclass(frozen=True)
class Plume:
    """A non-convex plume rising along +y: a hollow cone (emission in a shell about the
    mid-surface of radius ``r(y) = base_radius + spread·(y − bottom)``, ``thickness`` thick;
    nothing on the axis above the narrow foot) with lobes bulging out of it, inside a dim
    outer mantle (``mantle_value``, a few % of the peak) that wraps the shell and lobes
    ``mantle`` further out.  The lobes break every symmetry a camera could confuse: 180°
    about the axis, mirrors, upside down."""
    bottom: float = -0.80
    top: float = 0.60
    base_radius: float = 0.08
    spread: float = 0.32
    thickness: float = 0.17
    value: float = 1.0
    lobe_value: float = 0.8
    lobes: tuple[Lobe, ...] = (Lobe(np.radians(15.0), -0.30, (0.15, 0.17, 0.14)),
                               Lobe(np.radians(130.0), 0.12, (0.17, 0.20, 0.16)),
                               Lobe(np.radians(245.0), -0.08, (0.13, 0.15, 0.12)),
                               Lobe(np.radians(310.0), 0.36, (0.12, 0.14, 0.12)))
    mantle: float = 0.18
    mantle_value: float = 0.03

    def radius(self, y: np.ndarray) -> np.ndarray:
        return self.base_radius + self.spread * (y - self.bottom)

    def lobe_ellipsoid(self, lobe: Lobe, grow: float = 0.0) -> _RotatedEllipsoid:
        r = float(self.radius(np.asarray(lobe.height))) + lobe.offset
        c, s = np.cos(lobe.azimuth), np.sin(lobe.azimuth)
        a, b, t = lobe.semi_axes
        # local axes (radial, vertical, tangential) = (x, y, z) rotated by the azimuth about y
        return _RotatedEllipsoid((r * c, lobe.height, r * s), (a + grow, b + grow, t + grow), lobe.azimuth)

    def density(self, pts: np.ndarray) -> np.ndarray:
        x, y, z = pts[..., 0], pts[..., 1], pts[..., 2]
        rho = np.hypot(x, z)
        gap = np.abs(rho - self.radius(y))
        within = (y >= self.bottom) & (y <= self.top)
        shell = within & (gap <= self.thickness / 2)
        lobes = np.zeros(shell.shape, dtype=bool)
        near = np.zeros(shell.shape, dtype=bool)
        for lobe in self.lobes:
            lobes |= self.lobe_ellipsoid(lobe).inside(pts)
            near |= self.lobe_ellipsoid(lobe, self.mantle).inside(pts)
        # the mantle: around the shell's outside and the lobes, never in the hollow
        outside = rho >= self.radius(y) - self.thickness / 2
        band = (y >= self.bottom - self.mantle) & (y <= self.top + self.mantle) & \
            (gap <= self.thickness / 2 + self.mantle)
        mantle = outside & (band | near)
        return np.where(shell, self.value, np.where(lobes, self.lobe_value, np.where(mantle, self.mantle_value, 0.0)))


def torch_ellipsoids() -> list[Ellipsoid]:
    """A four-pronged torch (after paper Fig. 4): a stem rising along +y that
    splits into four tilted prongs toward ±x and ±z, with a hot core."""
    out = [Ellipsoid((0.0, -0.45, 0.0), (0.16, 0.40, 0.16), 0.6),
           Ellipsoid((0.0, -0.30, 0.0), (0.08, 0.30, 0.08), 0.4)]
    lean = 0.5  # radians away from vertical
    for dx, dz in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        cx, cz = 0.30 * dx, 0.30 * dz
        tilt = (-lean * dx, lean * dz)
        out.append(Ellipsoid((cx, 0.30, cz), (0.11, 0.42, 0.11), 1.0, tilt))
    return out


def plume_shapes() -> list[Plume]:
    """The non-convex plume (``Plume``): hollow cone, four lobes, dim mantle."""
    return [Plume()]


def random_ellipsoids(n: int = 6, seed: int = 0) -> list[Ellipsoid]:
    rng = np.random.default_rng(seed)
    return [Ellipsoid(tuple(rng.uniform(-0.5, 0.5, 3)), tuple(rng.uniform(0.1, 0.4, 3)),
                      float(rng.uniform(0.2, 1.0)), tuple(rng.uniform(-0.8, 0.8, 2)))
            for _ in range(n)]


def _tilt_matrix(tilt):
    a, b = tilt
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return rx @ rz


def voxelize(shapes: list, grid: VolumeGrid, supersample: int = 2) -> np.ndarray:
    """Box integrals of the phantom (shapes with ``density(p)``, p in half-extents) over
    each voxel, by ``supersample³`` midpoints per voxel."""
    ss = max(1, int(supersample))
    fine = grid.refined(ss)
    half = grid.extent / 2
    coords = [((g.centers - c) / h) for g, c, h in zip(fine.axes, grid.center, half)]
    X, Y, Z = np.meshgrid(*coords, indexing="ij")
    pts = np.stack([X, Y, Z], axis=-1)
    out = np.zeros(fine.shape)
    for shape in shapes:
        out += shape.density(pts)
    return downsample(out, ss) if ss > 1 else out


#: analytic phantoms by name (the scene's ``[phantom] kind``): torch (four-pronged, paper
#: Fig. 4), plume (hollow cone with lobes and a dim mantle, no symmetry), ellipsoids (random)
PHANTOMS: dict[str, Callable[[], list]] = {"torch": torch_ellipsoids, "plume": plume_shapes,
                                           "ellipsoids": random_ellipsoids}


def phantom(kind: str, grid: VolumeGrid, supersample: int = 2) -> np.ndarray:
    if kind not in PHANTOMS:
        raise ValueError(f"unknown phantom {kind!r}; expected one of {sorted(PHANTOMS)}")
    return voxelize(PHANTOMS[kind](), grid, supersample)
