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
        self.resampling = Resampling.build(R, grid.shape, grid.voxel_size,
                                           camera.model.rotation_oversample)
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
    def angular_shape(self) -> tuple[int, int]:
        """(n_ks, n_kt) angular cells; ``cells`` masks of this shape select ordered subsets."""
        return tuple(self.plan.weights.shape)

    def subset_weights(self, cells) -> np.ndarray:
        """Aperture weights restricted to a boolean mask of cells (None: all cells)."""
        if cells is None:
            return self.plan.weights
        cells = np.asarray(cells, dtype=bool)
        if cells.shape != self.angular_shape:
            raise ValueError(f"cells mask has shape {cells.shape}, expected {self.angular_shape}")
        return self.plan.weights * cells

    def subsets(self, n: int) -> list[np.ndarray]:
        """``n`` disjoint masks covering every cell once: cell k (lexicographic) goes to k mod n."""
        k = np.arange(int(np.prod(self.angular_shape))).reshape(self.angular_shape)
        return [(k % n) == i for i in range(n)]

    @property
    def dtype(self):
        return np.dtype(np.float32) if self.backend == "opencl" else np.dtype(np.float64)

    # -- application --------------------------------------------------------
    def _check(self, a, shape, what):
        a = np.asarray(a)
        if a.shape != tuple(shape):
            raise ValueError(f"{what} has shape {a.shape}, expected {tuple(shape)}")
        return a

    def forward(self, x, out=None, cells=None) -> np.ndarray:
        """``A x``; with ``cells`` (a boolean mask of ``angular_shape``), only those cells."""
        x = self._check(x, self.volume_shape, "volume")
        w = self.subset_weights(cells)
        if self._cl is not None:
            y = self._cl.forward(x, w)
        else:
            y = reference.camera_forward(self.plan, reference.resample_forward(self.resampling, x), w)
        return _into(out, y, self.dtype)

    def adjoint(self, y, out=None, cells=None) -> np.ndarray:
        y = self._check(y, self.image_shape, "image")
        w = self.subset_weights(cells)
        if self._cl is not None:
            x = self._cl.adjoint(y, w)
        else:
            x = reference.resample_adjoint(self.resampling, reference.camera_adjoint(self.plan, y, w))
        return _into(out, x, self.dtype)

    # -- device-resident application (OpenCL backend only) --------------------
    @property
    def queue(self):
        return self._require_cl().queue

    def forward_device(self, x_dev, out=None, cells=None):
        """``A x`` on pyopencl arrays (float32, C order), nothing copied to the host."""
        return self._require_cl().forward_device(x_dev, self.subset_weights(cells), out)

    def adjoint_device(self, y_dev, out=None, cells=None):
        return self._require_cl().adjoint_device(y_dev, self.subset_weights(cells), out)

    def _require_cl(self):
        if self._cl is None:
            raise RuntimeError("device-resident operations need backend='opencl'")
        return self._cl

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
