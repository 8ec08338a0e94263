"""The system model of one camera: volume → camera frame → image, with its adjoint.

``SystemModel`` is the linear operator ``A`` the rest of the product uses.
It evaluates on an OpenCL device (float32, the default) or with the float64
numpy reference (``backend="numpy"``); both share one geometric plan.
"""
from __future__ import annotations

import numpy as np

from . import reference
from .cameras import Camera, CameraPlan, build_plan
from .rotation import Resampling, look_at_rotation
from .volume import VolumeGrid


class SystemModel:
    """``A``: float32 volume ``(nx, ny, nz)`` → float32 image ``(rows, cols)``."""

    def __init__(self, camera: Camera, grid: VolumeGrid, backend: str = "opencl", device=None):
        if backend not in ("opencl", "numpy"):
            raise ValueError(f"backend must be 'opencl' or 'numpy', got {backend!r}")
        self.camera = camera
        self.grid = grid
        R = look_at_rotation(camera.position, camera.look_at, camera.up)
        self.resampling = Resampling.build(R, grid.shape, grid.voxel_size)
        lens = R.T @ (np.asarray(camera.position, float) - np.asarray(grid.center, float))
        self.plan: CameraPlan = build_plan(camera, self.resampling.out_grid, lens)
        self.backend = backend
        self._cl = None
        if backend == "opencl":
            from .opencl_model import OpenCLCameraModel
            self._cl = OpenCLCameraModel(self.resampling, self.plan, device=device)

    # -- shapes ------------------------------------------------------------
    @property
    def volume_shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.grid.shape)

    @property
    def image_shape(self) -> tuple[int, int]:
        return self.camera.image_shape

    @property
    def shape(self) -> tuple[int, int]:
        return (int(np.prod(self.image_shape)), int(np.prod(self.volume_shape)))

    @property
    def dtype(self):
        return np.dtype(np.float32) if self.backend == "opencl" else np.dtype(np.float64)

    # -- application --------------------------------------------------------
    def _check(self, a, shape, what):
        a = np.asarray(a)
        if a.shape != tuple(shape):
            raise ValueError(f"{what} has shape {a.shape}, expected {tuple(shape)}")
        return a

    def forward(self, x, out=None) -> np.ndarray:
        x = self._check(x, self.volume_shape, "volume")
        if self._cl is not None:
            y = self._cl.forward(x)
        else:
            y = reference.camera_forward(self.plan, reference.resample_forward(self.resampling, x))
        return _into(out, y, self.dtype)

    def adjoint(self, y, out=None) -> np.ndarray:
        y = self._check(y, self.image_shape, "image")
        if self._cl is not None:
            x = self._cl.adjoint(y)
        else:
            x = reference.resample_adjoint(self.resampling, reference.camera_adjoint(self.plan, y))
        return _into(out, x, self.dtype)

    # -- views -------------------------------------------------------------
    def as_linear_operator(self):
        from scipy.sparse.linalg import LinearOperator
        return LinearOperator(self.shape, dtype=self.dtype,
                              matvec=lambda v: self.forward(np.reshape(v, self.volume_shape)).ravel(),
                              rmatvec=lambda v: self.adjoint(np.reshape(v, self.image_shape)).ravel())

    def to_sparse(self):
        """Explicit CSR of the same operator, assembled from the same plan (small problems)."""
        return (reference.camera_matrix(self.plan) @ reference.resample_matrix(self.resampling)).tocsr()


def _into(out, value, dtype):
    if out is None:
        return np.ascontiguousarray(value, dtype=dtype)
    out[...] = value
    return out
