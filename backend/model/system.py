"""The system model of one camera: volume → camera frame → image, with its adjoint.

``SystemModel`` is the linear operator ``A`` the rest of the product uses: the
composition of the volume resampling and the stages the camera's kind names
(``Camera.stages``).  It evaluates on an OpenCL device (float32, the default)
or with the float64 numpy reference (``backend="numpy"``); both share one
geometric plan and the same stages.  Where no OpenCL device works (and none was
named), ``backend="opencl"`` runs on the host instead: the camera's float32 matrix,
assembled from the same plan (and cached), applied on the host's threads, which
gives the device's results to float32 rounding (``backend`` then reads "host").
"""
from __future__ import annotations

import contextlib
import signal
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from . import resources
from .backends import reference
from .backends.opencl import HOST  # what backend="opencl" becomes where no OpenCL device works
from .cameras import AngularCells, Camera, CameraPlan, with_aperture_weights
from .operators import Composition, LinearOperator
from .rotation import Resampling, look_at_rotation
from .volume import VolumeGrid

if TYPE_CHECKING:
    from .backends.opencl_stages import DeviceStages as _DeviceStages  # imported when used: needs OpenCL

BACKENDS = ("opencl", "numpy")
_RESTRICTED_CACHE = 64          # subset operators kept per model (one per cells mask)


@contextlib.contextmanager
def interruptible():
    """Ctrl-C stops model building at once (there is nothing to keep yet), whatever SIGINT
    handler the caller set for later work (the reconstruct verb's first Ctrl-C only asks to
    stop after the current iteration).  Only the main thread owns SIGINT."""
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is not threading.main_thread() or previous in (None, signal.SIG_IGN):
        yield
        return
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class SystemModel(AngularCells, LinearOperator):
    """``A``: volume ``(nx, ny, nz)`` → image ``(rows, cols)`` (float32 on OpenCL, float64
    with numpy).  ``forward``/``adjoint`` take host arrays or, on OpenCL, pyopencl arrays;
    ``cells`` (a boolean mask of ``angular_shape``) restricts to a subset of angular cells."""

    def __init__(self, camera: Camera, grid: VolumeGrid, backend: str = "opencl", device=None,
                 check_memory: bool = True):
        """``check_memory``: refuse at once (``resources.ResourceError``, with the estimate and
        the fix) a model that would not fit in host or device memory, before building it."""
        if backend not in BACKENDS:
            raise ValueError(f"backend must be 'opencl' or 'numpy', got {backend!r}")
        backend = on_host_or_device(backend, device)
        self.camera = camera
        self.grid = grid
        self.backend = backend
        self.estimate: resources.ModelEstimate | None = None
        if check_memory:
            self.estimate = resources.check_model(camera, grid, backend, device)
        with interruptible():
            self._build(camera, grid, backend, device)

    def _build(self, camera: Camera, grid: VolumeGrid, backend: str, device):
        clock = time.perf_counter
        t = {"start": clock()}
        R = look_at_rotation(camera.position, camera.look_at, camera.up)
        self.resampling = Resampling.build(R, grid.shape, grid.voxel_size,
                                           camera.model.rotation_oversample)
        t["resampling"] = clock()
        lens = R.T @ (np.asarray(camera.position, float) - np.asarray(grid.center, float))
        self.plan: CameraPlan = camera.build_plan(self.resampling.out_grid, lens)
        t["plan"] = clock()
        factory: _DeviceStages | reference.ReferenceStages
        self._matrices: dict[bytes, LinearOperator] = {}
        if backend == "opencl":
            from .backends.opencl_stages import DeviceStages
            factory = DeviceStages(device)
            self._device = factory.dc
        else:
            factory = reference.STAGES
            self._device = None
        t["device"] = clock()
        stages = camera.stages(self.plan, factory)
        t["camera stages"] = clock()
        self.stages = Composition(stages + [factory.resampling(self.resampling)])
        t["resampling stage"] = clock()
        #: seconds per step of the build (docs/benchmarks.md): rotation factors, plan, device
        #: context (and program build, first time), the camera's stages, the resampling stage
        self.build_timings = {k: t[k] - t[p] for p, k in zip(list(t), list(t)[1:])}
        self.domain_shape = self.volume_shape
        self.range_shape = self.image_shape
        self.dtype = np.dtype(np.float64) if backend == "numpy" else np.dtype(np.float32)
        self.on_device = backend == "opencl"
        self._restricted: dict[bytes, Composition] = {}

    @property
    def cell_weights(self) -> np.ndarray:
        return self.plan.weights

    def restricted(self, cells=None) -> LinearOperator:
        """The stages with the aperture-weighted one restricted to ``cells`` (None: all);
        the restricted copies share every table and are kept per mask."""
        if self.backend == HOST:
            return self._matrix(cells)
        if cells is None:
            return self.stages
        key = np.asarray(cells, dtype=bool).tobytes()
        op = self._restricted.get(key)
        if op is None:
            w = self.subset_weights(cells)
            op = with_aperture_weights(self.stages, w)
            if len(self._restricted) >= _RESTRICTED_CACHE:
                self._restricted.pop(next(iter(self._restricted)))
            self._restricted[key] = op
        return op

    def _matrix(self, cells=None) -> LinearOperator:
        """The host path's operator over ``cells``: the assembled matrix (from this process,
        the disk cache, or built from this model's plan), kept per mask."""
        from .backends.assembled.cache import assembled_matrix
        from .backends.assembled.matrices import CameraCells
        from .backends.assembled.products import AssembledOperator
        key = b"" if cells is None else np.asarray(cells, dtype=bool).tobytes()
        op = self._matrices.get(key)
        if op is None:
            M = assembled_matrix(self.camera, self.grid, cells, cameras=CameraCells(self.camera, self.grid, self))
            op = AssembledOperator(M, self.image_shape, self.volume_shape)
            if len(self._matrices) >= _RESTRICTED_CACHE:
                self._matrices.pop(next(iter(self._matrices)))
            self._matrices[key] = op
        return op

    # -- application --------------------------------------------------------
    def forward(self, x, out=None, cells=None):
        """``A x``; with ``cells`` (a boolean mask of ``angular_shape``), only those cells."""
        if _is_device_array(x):
            return self.forward_device(x, out, cells)
        return self._on_host(self.restricted(cells).forward, _checked(x, self.volume_shape, "volume"), out)

    def adjoint(self, y, out=None, cells=None):
        if _is_device_array(y):
            return self.adjoint_device(y, out, cells)
        return self._on_host(self.restricted(cells).adjoint, _checked(y, self.image_shape, "image"), out)

    def _on_host(self, apply, a, out):
        """``apply`` to a host array: float64 in numpy, float32 on the host path, or through the
        device and back."""
        if self._device is None:
            result = apply(np.asarray(a, dtype=self.dtype))
        else:
            result = apply(self._device.upload(a, np.float32)).get()
        return _into(out, result, self.dtype)

    def _forward(self, x, out):
        return self.forward(x, out)

    def _adjoint(self, y, out):
        return self.adjoint(y, out)

    # -- device-resident application (OpenCL backend only) --------------------
    @property
    def queue(self):
        return self._require_device().queue

    def forward_device(self, x_dev, out=None, cells=None):
        """``A x`` on pyopencl arrays (float32, C order), nothing copied to the host."""
        self._require_device()
        return self.restricted(cells).forward(_shaped(x_dev, self.volume_shape), out=out)

    def adjoint_device(self, y_dev, out=None, cells=None):
        self._require_device()
        return self.restricted(cells).adjoint(_shaped(y_dev, self.image_shape), out=out)

    def _require_device(self):
        if self._device is None:
            raise RuntimeError("device-resident operations need backend='opencl'")
        return self._device

    def device_bytes(self) -> int:
        """Device memory the model needs: every table and work buffer it holds, plus one
        output array per stage (what a call takes from the memory pool)."""
        if self._device is None:
            return 0
        seen: set = set()
        held = 0
        for op in self.stages.ops:
            for a in op.device_arrays():
                if id(a) not in seen:
                    seen.add(id(a))
                    held += a.nbytes
        return held + sum(4 * int(np.prod(op.range_shape)) for op in self.stages.ops)

    # -- views -------------------------------------------------------------
    def as_linear_operator(self):
        """A ``scipy.sparse.linalg.LinearOperator`` on flattened host arrays."""
        return self.as_scipy()

    def to_sparse(self):
        """Explicit CSR of the same operator, assembled from the same plan (small problems)."""
        return reference.sparse_matrix(Composition(self.camera.stages(self.plan, reference.STAGES)
                                                   + [reference.STAGES.resampling(self.resampling)]))


def on_host_or_device(backend: str, device=None) -> str:
    """``backend`` as it will run: "opencl" becomes ``HOST`` where no OpenCL device works
    and none was named (said once per process); a named device that fails is an error."""
    if backend != "opencl" or not (device is None or isinstance(device, (str, int))):
        return backend                   # a device object was chosen already
    from .backends.opencl import note_host_path, working_device
    spec = None if device is None else str(device)
    if working_device(spec) is not None:
        return backend
    if (spec or "").lower() != HOST:
        note_host_path()
    return HOST if have_scipy() else "numpy"      # the float64 reference where scipy is missing (Blender)


def have_scipy() -> bool:
    """Whether scipy's sparse matrices can be imported (the host path's matrices need them)."""
    try:
        import scipy.sparse  # noqa: F401
    except ImportError:
        return False
    return True


def _is_device_array(a) -> bool:
    return not isinstance(a, np.ndarray) and hasattr(a, "queue") and hasattr(a, "data")


def _shaped(a, shape):
    return a if tuple(a.shape) == tuple(shape) else a.reshape(shape)


def _checked(a, shape, what):
    a = np.asarray(a)
    if a.shape != tuple(shape):
        raise ValueError(f"{what} has shape {a.shape}, expected {tuple(shape)}")
    return a


def _into(out, value, dtype):
    if out is None:
        return np.ascontiguousarray(value, dtype=dtype)
    out[...] = value
    return out
