"""Cameras as the solver sees them: linear operators, with ordered subsets of angular cells.

``build_operators`` gives one ``CameraOperator`` per camera: a ``LinearOperator``
(backend/model/operators.py) volume → image over all of the camera's angular cells, which
also hands out its restrictions to subsets of cells (``ordered_subsets``, eq. 29).
The cells, their aperture weights and the partition come from the camera's
``SystemModel`` (``subsets``, ``subset_weights``), the one place that defines them.

* ``opencl`` / ``numpy``: the ``SystemModel`` evaluates matrix-free; with OpenCL the
  operator accepts device arrays and they stay on the device.
* ``csr``: ``MatrixCamera``, explicit scipy matrices (``operators.MatrixOperator``)
  assembled once from the float64 reference; with subsets only the subset matrices are
  assembled and the whole camera is their ``Sum``.
* ``assembled``: ``AssembledCamera``, the float32 matrices of ``backend/model/backends/assembled/``
  (built in seconds, kept in the disk cache), applied with scipy or, with a device queue,
  by the OpenCL CSR kernels.
* ``auto`` (the default of ``reconstruct``): per camera, ``assembled.choose`` picks
  matrix-free (``opencl``) or ``assembled`` from estimates of memory and time; each
  operator's ``choice`` says which and why.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import sys

import numpy as np

from ..model.operators import LinearOperator, MatrixOperator, Sum
from ..scene.scene import Scene, SceneError

BACKENDS = ("opencl", "numpy", "csr", "assembled", "auto")


class CellRestriction(LinearOperator):
    """A ``SystemModel`` over a boolean mask of its angular cells (None: all cells); host
    arrays or, with an OpenCL model, pyopencl arrays that never leave the device."""

    def __init__(self, model, cells=None):
        self.model = model
        self.cells = None if cells is None else np.asarray(cells, bool)
        self.domain_shape = tuple(model.volume_shape)
        self.range_shape = tuple(model.image_shape)
        self.dtype = np.dtype(model.dtype)
        self.on_device = model.backend == "opencl"

    def _forward(self, x, out):
        return self.model.forward(x, out=out, cells=self.cells)

    def _adjoint(self, y, out):
        return self.model.adjoint(y, out=out, cells=self.cells)


class CameraOperator(LinearOperator):
    """``A_c`` of one camera (its ``SystemModel`` over all cells) and its restrictions to
    subsets of cells, made once per mask.  ``choice``: the back-end and why (``build_operators``)."""

    choice: dict | None = None

    def __init__(self, model) -> None:
        self.model = model
        self.name = model.camera.name
        self.domain_shape = tuple(model.volume_shape)
        self.range_shape = tuple(model.image_shape)
        self.dtype = np.dtype(model.dtype)
        self.on_device = model.backend == "opencl"
        self._restricted: dict = {}

    @property
    def queue(self):
        """The OpenCL queue of the model (device arrays must live in its context)."""
        return self.model.queue

    def restricted(self, cells) -> LinearOperator:
        """The camera over a boolean mask of ``model.angular_shape`` (None: all cells)."""
        cells = None if cells is None else np.asarray(cells, bool)
        key = None if cells is None else cells.tobytes()
        if key not in self._restricted:
            self._restricted[key] = self._restrict(cells)
        return self._restricted[key]

    def _restrict(self, cells) -> LinearOperator:
        return CellRestriction(self.model, cells)

    def ordered_subsets(self, n: int) -> list[tuple[LinearOperator, float]]:
        """Eq. 29: the ``n`` subsets of ``SystemModel.subsets(n)`` (cells spread over the whole aperture),
        each as ``(A_{c,S}, s)`` with ``s = Σ_k w_k / Σ_{k∈S} w_k`` (aperture weights ``w``:
        the paper's ``K/|S|`` with partly open cells counted by their opening), so that
        ``A_c ≈ s A_{c,S}``."""
        total = float(np.sum(self.model.subset_weights(None)))
        subsets = []
        for cells in self.model.subsets(n):
            part = float(np.sum(self.model.subset_weights(cells)))
            if part <= 0:
                raise SceneError(f"camera {self.name!r}: an ordered subset contains no open angular cell "
                                 f"(reconstruction.subsets is too large for angular_samples "
                                 f"{list(self.model.angular_shape)}); use fewer subsets")
            subsets.append((self.restricted(cells), total / part))
        return subsets

    def _forward(self, x, out):
        return self.restricted(None).forward(x, out)

    def _adjoint(self, y, out):
        return self.restricted(None).adjoint(y, out)


class MatrixCamera(CameraOperator):
    """The ``csr`` back-end: CSR matrices (rows: image pixels, columns: voxels, both in C
    order) of a float64 ``SystemModel``.  ``subsets > 1`` assembles only the matrices of
    that many ordered subsets; the whole camera is then their sum."""

    def __init__(self, model, subsets: int = 1):
        if model.backend != "numpy":
            raise ValueError("MatrixCamera assembles from a backend='numpy' SystemModel")
        super().__init__(model)
        self._resample = None
        if subsets > 1:
            self._restricted[None] = Sum([op for op, _ in self.ordered_subsets(subsets)])
        else:
            self.restricted(None)

    @property
    def matrix(self):
        """The whole camera's CSR matrix."""
        whole = self.restricted(None)
        if isinstance(whole, MatrixOperator):
            return whole.matrix
        return sum(op.matrix for op in whole.ops).tocsr()

    def _restrict(self, cells) -> MatrixOperator:
        import scipy.sparse as sp

        from ..model.backends import reference
        if self._resample is None:
            self._resample = reference.resample_matrix(self.model.resampling)
        # camera_matrix reads the plan's aperture weights: restrict them to the cells
        plan = dataclasses.replace(self.model.plan, weights=self.model.subset_weights(cells))
        M = sp.csr_matrix((reference.camera_matrix(plan) @ self._resample).tocsr(), dtype=np.float64)
        return MatrixOperator(M, self.range_shape, self.domain_shape)


class AssembledCamera(CameraOperator):
    """The ``assembled`` back-end: float32 CSR matrices of ``assembled.assembled_matrix`` (from
    the disk cache when there).  ``queue``: apply them (and their transposes) on that OpenCL
    device (the operator then takes device arrays); None: scipy on the host.  ``subsets > 1``
    assembles only the subset matrices; the whole camera is their sum."""

    def __init__(self, camera, grid, subsets: int = 1, queue=None, cache=None):
        from ..model.backends.assembled.matrices import CameraCells
        cells = CameraCells(camera, grid)
        super().__init__(cells)
        self.camera, self.grid, self.queue_, self.cache = camera, grid, queue, cache
        self.on_device = queue is not None
        self.builds: list[dict] = []            # per matrix: its source (memory, disk, built) and seconds
        if subsets > 1:
            self._restricted[None] = Sum([op for op, _ in self.ordered_subsets(subsets)])
        else:
            self.restricted(None)

    @property
    def queue(self):
        return self.queue_

    def _restrict(self, cells) -> LinearOperator:
        from ..model.backends.assembled.cache import assembled_matrix
        from ..model.backends.assembled.products import AssembledOperator
        info: dict = {}
        M = assembled_matrix(self.camera, self.grid, cells, self.cache, self.model, info)
        self.builds.append(info)
        return AssembledOperator(M, self.range_shape, self.domain_shape, queue=self.queue_)


def _device_queue(device):
    """The OpenCL queue of ``device`` (None where there is no OpenCL)."""
    try:
        from ..model.backends.opencl import context_for
        return context_for(device)[1]
    except Exception:                   # noqa: BLE001 - no OpenCL: host products only
        return None


def build_operators(scene: Scene, names=None, backend: str = "opencl", device=None,
                    subsets: int = 1, iterations: int | None = None, cache=None,
                    choices: dict | None = None) -> dict[str, CameraOperator]:
    """One ``CameraOperator`` per camera (default: all, in scene order).  ``csr`` assembles
    scipy matrices once (small problems: fast on a CPU, slow to build); with
    ``subsets > 1`` only the subset matrices are built.  ``assembled``: the fast float32
    assembly with its disk cache (``cache``: a folder, None for the default, False for
    none); ``auto``: per camera matrix-free or assembled (``assembled.choose``, for
    ``iterations`` iterations), each operator's ``choice`` (and ``choices[name]``) saying which
    and why.  Assembled matrices are applied on the OpenCL device when it is a GPU or when
    another camera is matrix-free (the solver's arrays are then on the device), else with
    scipy on the host."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    names = list(names or scene.camera_names)
    picked: dict[str, tuple[str, str]] = {}
    have_scipy = importlib.util.find_spec("scipy") is not None      # Blender's Python has none
    if backend in ("csr", "assembled") and not have_scipy:
        raise SceneError(f"backend {backend!r} builds scipy sparse matrices, and scipy is not installed in this "
                         f"Python ({sys.executable}): pip install scipy, or use backend 'opencl'")
    if backend == "auto" and not have_scipy:
        why = "matrix-free: the assembled matrix needs scipy, which this Python lacks"
        picked = {n: ("opencl", why) for n in names}
    elif backend == "auto":
        from ..model.backends.assembled.choice import choose
        products = 2 * (iterations if iterations is not None else scene.reconstruction.iterations) + 4
        for name in names:
            ch = choose(scene.camera(name), scene.volume, products, cache=cache, device=device)
            picked[name] = (ch.backend, ch.reason)
    else:
        picked = {n: (backend, f"{backend}: chosen explicitly") for n in names}
    queue = None
    if any(b == "assembled" for b, _ in picked.values()):
        queue = _device_queue(device)
        gpu = queue is not None and _is_gpu(queue)
        if not (gpu or any(b == "opencl" for b, _ in picked.values())):
            queue = None
    ops: dict[str, CameraOperator] = _assembled_cameras(
        scene, [n for n in names if picked[n][0] == "assembled"], subsets, queue, cache)
    for name in names:
        kind, reason = picked[name]
        if kind == "csr":
            ops[name] = MatrixCamera(scene.system_model(name, backend="numpy"), subsets)
        elif kind == "assembled":
            where = "on the device" if queue is not None else "with scipy on the host"
            reason = f"{reason}; applied {where}"
        else:
            ops[name] = CameraOperator(scene.system_model(name, backend=kind, device=device))
        ops[name].choice = {"backend": kind, "reason": reason}
        if choices is not None:
            choices[name] = ops[name].choice
    return {n: ops[n] for n in names}                    # scene order: the first is the reference


def _assembled_cameras(scene: Scene, names, subsets, queue, cache) -> dict[str, CameraOperator]:
    """``AssembledCamera`` of each of ``names``: the largest matrix on the host's threads and,
    beside it, the others one after another on one thread each (one assembly alone leaves a
    core partly idle in its steps that hold the GIL; more threads than cores only contend)."""
    from ..model.backends.assembled.estimates import estimate_nnz
    from ..model.backends.assembled.threads import host_threads, thread_limit

    def make(name):
        return name, AssembledCamera(scene.camera(name), scene.volume, subsets, queue, cache)

    def rest(others):
        with thread_limit(1):
            return [make(n) for n in others]
    order = sorted(names, key=lambda n: -estimate_nnz(scene.camera(n), scene.volume))
    if len(order) < 2 or host_threads() < 2:
        return dict(map(make, order))
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="ft-cameras") as pool:
        beside = pool.submit(rest, order[1:])
        largest = make(order[0])
        return dict([largest] + beside.result())


def _is_gpu(queue) -> bool:
    import pyopencl as cl
    return bool(queue.device.type & cl.device_type.GPU)
