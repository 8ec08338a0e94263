"""Linear operators that compose (in the manner of CIL and ODL).

A ``LinearOperator`` maps arrays of ``domain_shape`` to arrays of
``range_shape`` and has an exact adjoint.  Every stage of a camera (volume
resampling, slice transport, the lenslet stage) is one, a camera is their
``Composition``, and the solver only ever sees operators.

Arrays are numpy arrays on the host or, for operators with ``on_device``,
pyopencl arrays that never leave the device: ``forward``/``adjoint`` take
either and return the same kind.  ``out=`` writes into a given array.
"""
from __future__ import annotations

from typing import Any

import numpy as np


class LinearOperator:
    """``A``: ``domain_shape`` → ``range_shape``.  Subclasses implement ``_forward`` and
    ``_adjoint`` (``out`` may be None) and set the shapes and ``dtype``."""

    domain_shape: tuple[int, ...]
    range_shape: tuple[int, ...]
    dtype: np.dtype[Any] = np.dtype(np.float64)     # subclasses: float32 (OpenCL), or their data's
    on_device = False          # accepts pyopencl arrays

    # -- to implement -------------------------------------------------------------
    def _forward(self, x, out):
        raise NotImplementedError

    def _adjoint(self, y, out):
        raise NotImplementedError

    # -- application --------------------------------------------------------------
    def forward(self, x, out=None):
        return self._forward(_checked(x, self.domain_shape, "input"), out)

    def adjoint(self, y, out=None):
        return self._adjoint(_checked(y, self.range_shape, "input of the adjoint"), out)

    @property
    def shape(self) -> tuple[int, int]:
        return (int(np.prod(self.range_shape)), int(np.prod(self.domain_shape)))

    def __matmul__(self, other: LinearOperator) -> Composition:
        """``A @ B``: first ``B``, then ``A``."""
        return Composition([self, other])

    @property
    def T(self) -> Adjoint:
        return Adjoint(self)

    def as_scipy(self):
        """A ``scipy.sparse.linalg.LinearOperator`` on flattened host arrays."""
        from scipy.sparse.linalg import LinearOperator as ScipyOperator
        return ScipyOperator(self.shape, dtype=self.dtype,
                             matvec=lambda v: np.ravel(self.forward(np.reshape(v, self.domain_shape))),
                             rmatvec=lambda v: np.ravel(self.adjoint(np.reshape(v, self.range_shape))))


class Composition(LinearOperator):
    """``ops[0] ∘ ops[1] ∘ …``: applied right to left, adjoint left to right."""

    def __init__(self, ops):
        flat = []
        for op in ops:
            flat += op.ops if isinstance(op, Composition) else [op]
        for a, b in zip(flat, flat[1:]):
            if tuple(a.domain_shape) != tuple(b.range_shape):
                raise ValueError(f"cannot compose {type(a).__name__} (domain {a.domain_shape}) after "
                                 f"{type(b).__name__} (range {b.range_shape})")
        self.ops = flat
        self.domain_shape = tuple(flat[-1].domain_shape)
        self.range_shape = tuple(flat[0].range_shape)
        self.dtype = np.result_type(*(op.dtype for op in flat))
        self.on_device = all(op.on_device for op in flat)

    def _forward(self, x, out):
        for op in reversed(self.ops[1:]):
            x = op.forward(x)
        return self.ops[0].forward(x, out=out)

    def _adjoint(self, y, out):
        for op in self.ops[:-1]:
            y = op.adjoint(y)
        return self.ops[-1].adjoint(y, out=out)

    def map(self, fn) -> Composition:
        """The composition of ``fn(op)`` for each stage (e.g. one stage swapped for a
        restricted copy); the stages themselves are never changed."""
        return Composition([fn(op) for op in self.ops])


class Adjoint(LinearOperator):
    """``Aᵀ`` as an operator of its own."""

    def __init__(self, op: LinearOperator):
        self.op = op
        self.domain_shape, self.range_shape = tuple(op.range_shape), tuple(op.domain_shape)
        self.dtype, self.on_device = op.dtype, op.on_device

    def _forward(self, x, out):
        return self.op.adjoint(x, out=out)

    def _adjoint(self, y, out):
        return self.op.forward(y, out=out)


class MatrixOperator(LinearOperator):
    """A (sparse or dense) matrix acting on C-ordered arrays of the given shapes."""

    def __init__(self, matrix, range_shape, domain_shape):
        self.matrix = matrix
        self.matrix_t = matrix.T.tocsr() if hasattr(matrix, "tocsr") else np.ascontiguousarray(matrix.T)
        self.range_shape, self.domain_shape = tuple(range_shape), tuple(domain_shape)
        self.dtype = np.dtype(matrix.dtype)
        if matrix.shape != self.shape:
            raise ValueError(f"matrix has shape {matrix.shape}, expected {self.shape}")

    def _forward(self, x, out):
        return _into(out, (self.matrix @ np.ravel(x)).reshape(self.range_shape))

    def _adjoint(self, y, out):
        return _into(out, (self.matrix_t @ np.ravel(y)).reshape(self.domain_shape))


def dot_test(op: LinearOperator, rng=None, x=None, y=None) -> float:
    """Relative mismatch of ``<A x, y>`` and ``<x, Aᵀ y>`` for random (or given) host
    arrays; a correct adjoint gives rounding error only."""
    rng = np.random.default_rng(0) if rng is None else rng
    x = rng.random(op.domain_shape) if x is None else x
    y = rng.random(op.range_shape) if y is None else y
    x = np.asarray(x, dtype=op.dtype)
    y = np.asarray(y, dtype=op.dtype)
    ax = np.asarray(_host(op.forward(x)), dtype=np.float64)
    aty = np.asarray(_host(op.adjoint(y)), dtype=np.float64)
    lhs = float(np.vdot(ax, y.astype(np.float64)))
    rhs = float(np.vdot(x.astype(np.float64), aty))
    scale = max(abs(lhs), abs(rhs), float(np.finfo(float).tiny))
    return abs(lhs - rhs) / scale


def _host(a):
    return a.get() if hasattr(a, "get") and not isinstance(a, np.ndarray) else a


def _checked(a, shape, what):
    if tuple(a.shape) != tuple(shape):
        raise ValueError(f"{what} has shape {tuple(a.shape)}, expected {tuple(shape)}")
    return a


def _into(out, value):
    if out is None:
        return value
    out[...] = value
    return out


class Sum(LinearOperator):
    """``ops[0] + ops[1] + …`` (operators of equal shapes), e.g. a camera as the sum of its
    cell subsets."""

    def __init__(self, ops):
        self.ops = list(ops)
        if not self.ops:
            raise ValueError("a Sum needs at least one operator")
        first = self.ops[0]
        for op in self.ops[1:]:
            if (tuple(op.domain_shape), tuple(op.range_shape)) != (tuple(first.domain_shape),
                                                                   tuple(first.range_shape)):
                raise ValueError(f"cannot add {type(op).__name__} ({op.domain_shape} -> {op.range_shape}) to "
                                 f"{type(first).__name__} ({first.domain_shape} -> {first.range_shape})")
        self.domain_shape, self.range_shape = tuple(first.domain_shape), tuple(first.range_shape)
        self.dtype = np.result_type(*(op.dtype for op in self.ops))
        self.on_device = all(op.on_device for op in self.ops)

    def _forward(self, x, out):
        return _into(out, sum(op.forward(x) for op in self.ops))

    def _adjoint(self, y, out):
        return _into(out, sum(op.adjoint(y) for op in self.ops))
