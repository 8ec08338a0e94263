"""The regulariser ``R(x) = (β/2) Σ_j Σ_{l∈N26(j)} ψ(x_j − x_l)`` and its potentials ψ.

The float64 numpy reference; the OpenCL kernels in ``kernels/solver_potentials.cl``,
``solver_reg_grad.cl`` and ``solver_reg_value.cl`` mirror it.  Each unordered neighbour
pair appears twice in the double sum and ψ is even, so ``R = β Σ_{pairs} ψ``; the pairs
are the 13 offsets ``o > 0`` of ``HALF_NEIGHBOURS``.  ``regularizer_bound`` is the
diagonal majorizer of ``∇²R`` (derivation: docs/reconstruction.md §2).
"""
from __future__ import annotations

import numpy as np

from ..scene.scene import POTENTIALS

POTENTIAL_CODES = {"quadratic": 0, "huber": 1, "fair": 2}     # as #defined in solver_potentials.cl
REGULARIZER_CURVATURE = 36.0          # λ_max of the 26-neighbour Laplacian (docs/reconstruction.md §2)
#: the 13 offsets o > 0 (lexicographic); with their negatives, the 26 neighbours
HALF_NEIGHBOURS = tuple((a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                        if (a, b, c) > (0, 0, 0))


def psi(t, potential: str = "quadratic", delta: float = 1.0):
    """The potential ψ(t) (docs/reconstruction.md §1)."""
    t = np.asarray(t, dtype=float)
    a = np.abs(t)
    if potential == "quadratic":
        return 0.5 * t * t
    if potential == "huber":
        return np.where(a <= delta, 0.5 * t * t, delta * a - 0.5 * delta * delta)
    if potential == "fair":
        return delta * delta * _u_minus_log1p(a / delta)
    raise ValueError(f"unknown potential {potential!r}; expected one of {POTENTIALS}")


def _u_minus_log1p(u):
    """``u − log(1 + u)`` without cancellation for small ``u`` (series below 1e-2)."""
    u = np.asarray(u, dtype=float)
    series = u * u * (1 / 2 - u * (1 / 3 - u * (1 / 4 - u * (1 / 5 - u * (1 / 6 - u * (1 / 7 - u / 8))))))
    return np.where(u < 1e-2, series, u - np.log1p(u))


def dpsi(t, potential: str = "quadratic", delta: float = 1.0):
    """ψ'(t)."""
    t = np.asarray(t)
    if potential == "quadratic":
        return t
    if potential == "huber":
        return np.clip(t, -delta, delta)
    if potential == "fair":
        return t / (1.0 + np.abs(t) / delta)
    raise ValueError(f"unknown potential {potential!r}; expected one of {POTENTIALS}")


def ddpsi(t, potential: str = "quadratic", delta: float = 1.0):
    """ψ''(t) (at most 1: the majorizer relies on it)."""
    t = np.asarray(t, dtype=float)
    if potential == "quadratic":
        return np.ones_like(t)
    if potential == "huber":
        return (np.abs(t) <= delta).astype(float)
    if potential == "fair":
        return 1.0 / (1.0 + np.abs(t) / delta) ** 2
    raise ValueError(f"unknown potential {potential!r}; expected one of {POTENTIALS}")


def pair_slices(shape, off):
    """Slices ``a``, ``b`` with ``x[b]`` the neighbour at ``+off`` of ``x[a]``."""
    sa, sb = [], []
    for n, o in zip(shape, off):
        if o > 0:
            sa.append(slice(0, n - 1)); sb.append(slice(1, n))
        elif o < 0:
            sa.append(slice(1, n)); sb.append(slice(0, n - 1))
        else:
            sa.append(slice(0, n)); sb.append(slice(0, n))
    return tuple(sa), tuple(sb)


def regularizer_value(x, beta, potential="quadratic", delta=1.0) -> float:
    """``R(x) = (β/2) Σ_j Σ_{l∈N26(j)} ψ(x_j − x_l) = β Σ_{pairs} ψ``."""
    if beta == 0:
        return 0.0
    x = np.asarray(x, dtype=float)
    total = 0.0
    for off in HALF_NEIGHBOURS:
        a, b = pair_slices(x.shape, off)
        total += float(np.sum(psi(x[a] - x[b], potential, delta)))
    return beta * total


def regularizer_gradient(x, beta, potential="quadratic", delta=1.0, out=None):
    """``∇R(x)_j = β Σ_{l∈N26(j)} ψ'(x_j − x_l)``."""
    g = np.zeros_like(x) if out is None else out
    if beta == 0:
        g[...] = 0
        return g
    for off in HALF_NEIGHBOURS:
        a, b = pair_slices(x.shape, off)
        d = dpsi(x[a] - x[b], potential, delta)
        g[a] += d
        g[b] -= d
    g *= beta
    return g


def neighbour_counts(shape) -> np.ndarray:
    """Number of in-grid 26-neighbours of each voxel (26 inside, 7 at a corner)."""
    per_axis = [np.minimum(np.arange(n), 1) + np.minimum(np.arange(n)[::-1], 1) + 1 for n in shape]
    return np.einsum("i,j,k->ijk", *per_axis) - 1


def regularizer_hessian(x, beta, potential="quadratic", delta=1.0):
    """Explicit sparse ``∇²R(x)`` (tests and documentation; small grids)."""
    import scipy.sparse as sp
    shape = x.shape
    idx = np.arange(x.size).reshape(shape)
    rows, cols, vals = [], [], []
    diag = np.zeros(x.size)
    for off in HALF_NEIGHBOURS:
        a, b = pair_slices(shape, off)
        w = beta * ddpsi(x[a] - x[b], potential, delta).ravel()
        ia, ib = idx[a].ravel(), idx[b].ravel()
        rows += [ia, ib]; cols += [ib, ia]; vals += [-w, -w]
        np.add.at(diag, ia, w); np.add.at(diag, ib, w)
    rows.append(np.arange(x.size)); cols.append(np.arange(x.size)); vals.append(diag)
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(x.size, x.size))


def regularizer_bound(beta: float, shape=None, kind: str = "spectral"):
    """Diagonal majorizer of ``∇²R``: ``36β`` (spectral, used) or ``2β n_j`` (Gershgorin)."""
    if kind == "spectral":
        return REGULARIZER_CURVATURE * beta
    if kind == "gershgorin":
        return 2.0 * beta * neighbour_counts(shape)
    raise ValueError(f"kind must be 'spectral' or 'gershgorin', got {kind!r}")
