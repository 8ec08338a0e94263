"""Products with an assembled matrix: ``AssembledOperator`` (forward ``M x``, adjoint
``Mᵀ y``) on the host's cores (``HostCSR``, scipy's sparsetools in blocks of rows) or on an
OpenCL device (``DeviceCSR``, the ``kernels/solver_spmv.cl`` kernels)."""
from __future__ import annotations

from typing import Any

import numpy as np

from ...operators import LinearOperator
from ..opencl import KERNEL_DIR
from .threads import host_threads

_SPMV: dict = {}                     # context -> the solver_spmv.cl kernels


def spmv_kernels(context):
    key = context.int_ptr
    if key not in _SPMV:
        import pyopencl as cl
        src = (KERNEL_DIR / "solver_spmv.cl").read_text()
        prg = cl.Program(context, src).build()
        k = {kn.function_name: kn for kn in prg.all_kernels()}
        k["ft_csr_spmv"].set_scalar_arg_dtypes([None, None, None, None, None, np.int32])
        k["ft_csr_spmv_group"].set_scalar_arg_dtypes([None, None, None, None, None, np.int32, None])
        _SPMV[key] = k
    return _SPMV[key]


class DeviceCSR:
    """A CSR matrix on an OpenCL device and its product with device vectors."""

    def __init__(self, queue, M):
        import pyopencl.array as cla
        self.queue, self.rows, self.cols, self.nnz = queue, int(M.shape[0]), int(M.shape[1]), int(M.nnz)
        self.indptr = cla.to_device(queue, np.ascontiguousarray(M.indptr, np.int32))
        self.indices = cla.to_device(queue, np.ascontiguousarray(M.indices, np.int32))
        self.data = cla.to_device(queue, np.ascontiguousarray(M.data, np.float32))
        self.kernels = spmv_kernels(queue.context)
        dev = queue.device
        import pyopencl as cl
        # a work-group per row where rows are long and the device is wide (a GPU)
        self.group = 0
        if dev.type & cl.device_type.GPU and self.nnz > 16 * self.rows:
            self.group = 64 if self.nnz > 128 * self.rows else 32

    @property
    def nbytes(self) -> int:
        return int(self.indptr.nbytes + self.indices.nbytes + self.data.nbytes)

    def apply(self, x, out=None, allocator=None):
        import pyopencl as cl
        import pyopencl.array as cla
        y = out if out is not None else cla.empty(self.queue, (self.rows,), np.float32, allocator=allocator)
        args = (y.data, self.indptr.data, self.indices.data, self.data.data, x.data, np.int32(self.rows))
        if self.group:
            g = self.group
            self.kernels["ft_csr_spmv_group"](self.queue, (self.rows * g,), (g,), *args,
                                              cl.LocalMemory(4 * g))
        else:
            ls = 64
            self.kernels["ft_csr_spmv"](self.queue, ((self.rows + ls - 1) // ls * ls,), (ls,), *args)
        return y


_SPMV_POOL: Any = None
#: below this many non-zeros a product is not worth splitting across threads
SPLIT_NNZ = 1 << 20


class HostCSR:
    """``M @ x`` and ``Mᵀ @ y`` for a float32 CSR matrix on all the host's cores: rows in blocks
    of about equal non-zeros, each block one scipy sparsetools product (it releases the GIL).
    Forward, each block fills its slice of ``y`` and every row's sum is formed as ``M @ x``
    forms it (bit-identical). The adjoint reads the same CSR as the CSC of ``Mᵀ`` (no transpose
    built or held): each block scatters into its own copy of the voxels, summed in block order,
    so it equals ``M.T @ y`` to float32 rounding and is the same for the same number of blocks.
    scipy's products are single-threaded and memory-bound; the cores' combined bandwidth is
    what the solver's products need."""

    def __init__(self, M, threads: int | None = None):
        self.M = M
        n = threads or host_threads()
        self.blocks: list[tuple[int, int]] = []
        try:
            from scipy.sparse import _sparsetools
            self._matvec, self._rmatvec = _sparsetools.csr_matvec, _sparsetools.csc_matvec
        except (ImportError, AttributeError):      # a scipy without them: the plain products
            n = 1
        if n > 1 and M.nnz >= SPLIT_NNZ:
            cuts = np.searchsorted(M.indptr, np.linspace(0, M.nnz, n + 1)[1:-1])
            edges = [0, *sorted({int(c) for c in cuts}), M.shape[0]]
            self.blocks = [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]

    def _on_blocks(self, work):
        global _SPMV_POOL
        if _SPMV_POOL is None:
            from concurrent.futures import ThreadPoolExecutor
            _SPMV_POOL = ThreadPoolExecutor(max_workers=host_threads(), thread_name_prefix="ft-spmv")
        return [f.result() for f in [_SPMV_POOL.submit(work, blk) for blk in self.blocks]]

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        M = self.M
        if len(self.blocks) < 2:
            return M @ x
        y = np.zeros(M.shape[0], np.float32)
        x = np.ascontiguousarray(x, np.float32)

        def rows(block):
            a, b = block
            self._matvec(b - a, M.shape[1], M.indptr[a:b + 1], M.indices, M.data, x, y[a:b])

        self._on_blocks(rows)
        return y

    def rmatvec(self, y: np.ndarray) -> np.ndarray:
        """``Mᵀ @ y``."""
        M = self.M
        if len(self.blocks) < 2:
            return M.T @ y
        y = np.ascontiguousarray(y, np.float32)

        def rows(block):
            a, b = block
            part = np.zeros(M.shape[1], np.float32)
            self._rmatvec(M.shape[1], b - a, M.indptr[a:b + 1], M.indices, M.data, y[a:b], part)
            return part

        parts = self._on_blocks(rows)
        out = parts[0]
        for part in parts[1:]:
            out += part
        return out


class AssembledOperator(LinearOperator):
    """``A`` as its assembled matrix: forward ``M x``, adjoint ``Mᵀ y``.  On the host (scipy,
    float32, ``HostCSR``: the adjoint reads the same CSR, no transpose is built) or, with
    ``queue``, on that OpenCL device, which holds the transpose's CSR too, so that neither
    product needs atomics or a scatter: it then takes and returns pyopencl arrays
    (``on_device``) and nothing leaves the device."""

    def __init__(self, M, range_shape, domain_shape, queue=None):
        self.domain_shape, self.range_shape = tuple(domain_shape), tuple(range_shape)
        self.dtype = np.dtype(np.float32)
        self.matrix = M
        self.queue = queue
        self.on_device = queue is not None
        self._dev = None
        if queue is not None:
            M_T = M.T.tocsr()
            M_T.sort_indices()
            self._dev = (DeviceCSR(queue, M), DeviceCSR(queue, M_T))
            self._held = (M, M_T)
        else:
            self._host = HostCSR(M)
            self._held = (M,)

    @property
    def nbytes(self) -> int:
        """Bytes of the matrices held (the matrix; on a device also its transpose, and the same
        again there)."""
        return int(sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes for m in self._held))

    def _apply(self, which: int, a, out, out_shape):
        if self._dev is not None:
            if isinstance(a, np.ndarray):   # a host array (the design tools'): through the device
                import pyopencl.array as cla
                y = self._dev[which].apply(cla.to_device(self.queue, np.ascontiguousarray(a, np.float32).ravel()))
                y = y.get().reshape(out_shape)
            else:
                flat = a.reshape(-1) if a.flags.c_contiguous else a.copy().reshape(-1)
                y = self._dev[which].apply(flat).reshape(out_shape)
            if out is not None:
                out[...] = y
                return out
            return y
        v = np.asarray(a, np.float32).ravel()
        y = (self._host @ v if which == 0 else self._host.rmatvec(v)).reshape(out_shape)
        if out is not None:
            out[...] = y
            return out
        return y

    def _forward(self, x, out):
        return self._apply(0, x, out, self.range_shape)

    def _adjoint(self, y, out):
        return self._apply(1, y, out, self.domain_shape)
