"""The voxel volume (pillbox voxels, paper eq. 16) and analytic phantoms."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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


# --------------------------------------------------------------------------
# Phantoms: sums of uniform ellipsoids, in units of the volume's half-extent.

@dataclass(frozen=True)
class Ellipsoid:
    center: tuple[float, float, float]      # in half-extents, [-1, 1]
    semi_axes: tuple[float, float, float]   # in half-extents
    value: float
    tilt: tuple[float, float] = (0.0, 0.0)  # rotation about z then about x, radians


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


def voxelize(ellipsoids: list[Ellipsoid], grid: VolumeGrid, supersample: int = 2) -> np.ndarray:
    """Box integrals of the phantom over each voxel, by ``supersample³`` midpoints per voxel."""
    ss = max(1, int(supersample))
    fine = grid.refined(ss)
    half = grid.extent / 2
    coords = [((g.centers - c) / h) for g, c, h in zip(fine.axes, grid.center, half)]
    X, Y, Z = np.meshgrid(*coords, indexing="ij")
    pts = np.stack([X, Y, Z], axis=-1)
    out = np.zeros(fine.shape)
    for e in ellipsoids:
        local = (pts - np.asarray(e.center)) @ _tilt_matrix(e.tilt)
        out += e.value * (np.sum((local / np.asarray(e.semi_axes)) ** 2, axis=-1) <= 1.0)
    return downsample(out, ss) if ss > 1 else out


PHANTOMS = {"torch": torch_ellipsoids, "ellipsoids": random_ellipsoids}


def phantom(kind: str, grid: VolumeGrid, supersample: int = 2) -> np.ndarray:
    if kind not in PHANTOMS:
        raise ValueError(f"unknown phantom {kind!r}; expected one of {sorted(PHANTOMS)}")
    return voxelize(PHANTOMS[kind](), grid, supersample)
