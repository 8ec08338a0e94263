"""Array back-ends: the solver's vector algebra on host numpy arrays or on OpenCL arrays.

Both classes offer the same methods; the problem and FISTA call only these, so the
same code runs on either.  ``forward``/``adjoint`` apply a ``LinearOperator`` to an
array of this back-end: an operator with ``on_device`` takes the OpenCL back-end's
arrays as they are (nothing leaves the device), any other operator gets a host copy
and its result is put back.  This is the one place that knows where arrays live.

The OpenCL kernels are in ``kernels/solver_*.cl``, one file per operation, with the
potentials and the partial-sum reduction shared; they are built per device context with the
project's other programs (``model.backends.opencl.solver_kernels``, which the device probe
builds too).
"""
from __future__ import annotations

import numpy as np

from ..model.backends.opencl import solver_kernels
from .regularizer import POTENTIAL_CODES, regularizer_gradient, regularizer_value


class NumpyArrays:
    """Host arrays of ``dtype`` (float64: the reference)."""

    device = False

    def __init__(self, dtype=np.float64):
        self.dtype = np.dtype(dtype)
        self.name = f"numpy-{self.dtype.name}"

    def put(self, a):
        return np.array(a, dtype=self.dtype, copy=True)

    def get(self, a):
        return np.asarray(a)

    def zeros(self, shape):
        return np.zeros(shape, self.dtype)

    # -- operators ---------------------------------------------------------------
    def forward(self, op, x):
        return np.asarray(op.forward(x), dtype=self.dtype)

    def adjoint(self, op, y):
        return np.asarray(op.adjoint(y), dtype=self.dtype)

    # -- algebra -----------------------------------------------------------------
    def lincomb(self, a, x, b, y):
        return a * x + b * y

    def scale(self, s, x):
        return s * x

    def add(self, x, y):
        return x + y

    def mul(self, x, y):
        return x * y

    def prox(self, z, g, gr, inv_d, nu):
        return np.maximum(z - inv_d * (g + gr + nu), 0.0)

    def reg_grad(self, x, beta, potential, delta):
        return regularizer_gradient(x, beta, potential, delta)

    def reg_value(self, x, beta, potential, delta) -> float:
        return regularizer_value(x, beta, potential, delta)

    def total(self, x) -> float:
        return float(np.sum(x, dtype=np.float64))

    def dot(self, a, b) -> float:
        return float(np.dot(a.ravel().astype(np.float64), b.ravel().astype(np.float64)))

    def wresid(self, p, a, b, w, wy):
        """``a W p − b W y``."""
        return a * w * p - b * wy

    def wcost(self, p, a, b, y, w) -> float:
        """``Σ w (a p − b y)²``."""
        r = a * p.astype(np.float64) - b * y.astype(np.float64)
        return float(np.sum(w * r * r))

    def inv_majorizer(self, d, c, free):
        """``free / (d + c)``, 0 where ``d + c <= 0`` or ``free`` is 0."""
        dt = d + c
        ok = (dt > 0) & (free > 0)
        return np.where(ok, 1.0 / np.where(ok, dt, 1.0), 0.0).astype(self.dtype)

    def finish(self):
        pass


class OpenCLArrays:
    """The same algebra on ``pyopencl.array.Array`` (float32, one queue, buffers from a
    memory pool).  Reductions accumulate in double where the device has it; only their
    few work-group partial sums reach the host."""

    device = True
    GROUPS = 64

    def __init__(self, queue):
        import pyopencl as cl
        import pyopencl.array as cla
        self.cl, self.cla, self.queue = cl, cla, queue
        self.dtype = np.dtype(np.float32)
        try:                                   # reuse device buffers across iterations
            from pyopencl.tools import ImmediateAllocator, MemoryPool
            self.alloc = MemoryPool(ImmediateAllocator(queue))
        except Exception:                      # noqa: BLE001 - plain allocation still works
            self.alloc = None
        dev = queue.device
        self.double = bool(dev.double_fp_config)
        self.real = np.float64 if self.double else np.float32
        self.name = f"opencl ({dev.name.strip()})"
        self.k = solver_kernels(cl, queue.context, self.double)
        ls = 1
        limit = min(256, dev.max_work_group_size)
        while ls * 2 <= limit:
            ls *= 2
        self.local = ls
        self._partials = cla.empty(queue, (self.GROUPS,), self.real)

    # -- helpers -------------------------------------------------------------------
    def _run(self, name, n, *args):
        ls = min(self.local, 64)
        gs = (int(n) + ls - 1) // ls * ls
        self.k[name](self.queue, (gs,), (ls,), *args)

    def _reduce(self, name, n, *args) -> float:
        self.k[name](self.queue, (self.GROUPS * self.local,), (self.local,), *args, n,
                     self._partials.data, self.cl.LocalMemory(self.local * np.dtype(self.real).itemsize))
        return float(np.sum(self._partials.get(), dtype=np.float64))

    def put(self, a):
        return self.cla.to_device(self.queue, np.ascontiguousarray(a, dtype=np.float32), allocator=self.alloc)

    def get(self, a):
        return a.get()

    def zeros(self, shape):
        return self.cla.zeros(self.queue, tuple(int(s) for s in shape), np.float32, allocator=self.alloc)

    def _empty_like(self, a):
        return self.cla.empty(self.queue, a.shape, np.float32, allocator=self.alloc)

    # -- operators ---------------------------------------------------------------
    def forward(self, op, x):
        if op.on_device:
            return op.forward(x)
        return self.put(op.forward(x.get()))

    def adjoint(self, op, y):
        if op.on_device:
            return op.adjoint(y)
        return self.put(op.adjoint(y.get()))

    # -- algebra -------------------------------------------------------------------
    def lincomb(self, a, x, b, y):
        out = self._empty_like(x)
        self._run("ft_lincomb", x.size, out.data, a, x.data, b, y.data, x.size)
        return out

    def scale(self, s, x):
        return self.lincomb(s, x, 0.0, x)

    def add(self, x, y):
        return self.lincomb(1.0, x, 1.0, y)

    def mul(self, x, y):
        out = self._empty_like(x)
        self._run("ft_mul", x.size, out.data, x.data, y.data, x.size)
        return out

    def prox(self, z, g, gr, inv_d, nu):
        out = self._empty_like(z)
        self._run("ft_prox", z.size, out.data, z.data, g.data, gr.data, inv_d.data, nu, z.size)
        return out

    def reg_grad(self, x, beta, potential, delta):
        out = self._empty_like(x)
        nx, ny, nz = x.shape
        self._run("ft_reg_grad", x.size, out.data, x.data, nx, ny, nz, POTENTIAL_CODES[potential], delta, beta)
        return out

    def reg_value(self, x, beta, potential, delta) -> float:
        if beta == 0:
            return 0.0
        nx, ny, nz = x.shape
        return beta * self._reduce("ft_reg_value", x.size, x.data, nx, ny, nz, POTENTIAL_CODES[potential], delta)

    def total(self, x) -> float:
        return self._reduce("ft_sum", x.size, x.data)

    def dot(self, a, b) -> float:
        return self._reduce("ft_dot", a.size, a.data, b.data)

    def wresid(self, p, a, b, w, wy):
        out = self._empty_like(p)
        self._run("ft_wresid", p.size, out.data, w.data, p.data, a, b, wy.data, p.size)
        return out

    def wcost(self, p, a, b, y, w) -> float:
        return self._reduce("ft_wcost", p.size, p.data, a, b, y.data, w.data)

    def inv_majorizer(self, d, c, free):
        out = self._empty_like(d)
        self._run("ft_inv_majorizer", d.size, out.data, d.data, c, free.data, d.size)
        return out

    def finish(self):
        self.queue.finish()


def arrays_for(backend: str, operators, arrays=None):
    """The array back-end for ``operators``: ``arrays`` when given ("numpy" or an instance),
    else OpenCL arrays on the operators' queue for ``backend="opencl"`` (and for ``assembled``
    or ``auto`` when an operator works on the device), else float64 numpy."""
    on_device = any(op.on_device for op in operators)
    if arrays == "numpy" or (arrays is None and backend != "opencl"
                             and not (backend in ("assembled", "auto") and on_device)):
        return NumpyArrays(np.float64)
    if isinstance(arrays, (NumpyArrays, OpenCLArrays)):
        return arrays
    queue = None
    for op in operators:
        q = getattr(op, "queue", None) if op.on_device else None
        if q is None:
            continue
        if queue is None:
            queue = q
        elif q.context != queue.context:
            raise RuntimeError("the cameras' OpenCL models live in different contexts; build them on one device")
    if queue is None:                   # no operator on a device: the host path (system.HOST)
        return NumpyArrays(np.float64)
    return OpenCLArrays(queue)
