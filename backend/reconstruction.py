"""Flame reconstruction (paper §V, Table V, Appendix A): FISTA with camera gains.

Minimize over ``x >= 0`` and per-camera gains ``γ_c`` (the first camera's fixed at 1)

    Ψ(x, γ) = Σ_c ½‖A_c x − γ_c y_c‖²_{W_c} + ν‖x‖₁ + R(x),
    R(x)    = (β/2) Σ_j Σ_{l∈N26(j)} ψ(x_j − x_l),

with ψ ∈ {quadratic, huber(δ), fair(δ)} (even, convex, ψ'' <= 1).  The gains
are eliminated in closed form, ``γ_c(x) = y_cᵀW_c A_c x / y_cᵀW_c y_c``, which
leaves the reduced cost ``F(x) = min_γ Ψ(x, γ)`` (Appendix A); FISTA runs on
``F`` with a diagonal majorizer of its Hessian.

**Majorizer (derived, docs/reconstruction.md §2).**  Data term: with the gains
eliminated its Hessian is ``Σ_c A_cᵀW_c^½ G_c W_c^½ A_c`` with ``G_c`` an
orthogonal projector (identity for camera 1), so it is ``⪯ Σ_c A_cᵀW_cA_c``,
and because every entry of ``A_c`` and ``W_c`` is >= 0,
``Σ_c A_cᵀW_cA_c ⪯ D = diag(Σ_c A_cᵀW_cA_c 1)`` (De Pierro: for ``M >= 0``
elementwise and symmetric, ``vᵀ diag(M1) v − vᵀMv = ½ Σ_ij M_ij (v_i − v_j)² >= 0``).
Regulariser: each unordered neighbour pair ``{j, l}`` appears twice in the
double sum and ψ is even, so ``R = β Σ_{pairs} ψ(x_j − x_l)`` and

    ∇²R(x) = β Σ_{pairs} ψ''(x_j − x_l) (e_j − e_l)(e_j − e_l)ᵀ ⪯ β L,

``L`` the graph Laplacian of the 26-neighbour grid (using ψ'' <= 1).  Two
diagonal bounds of ``βL`` follow:

* Gershgorin / ``(a − b)² <= 2a² + 2b²``: ``vᵀLv <= 2 Σ_j n_j v_j²``, i.e.
  ``βL ⪯ 2β diag(n_j)``, ``n_j <= 26`` the voxel's neighbours in the grid:
  ``52β`` inside the volume.
* Spectral: ``L`` is a restriction of the lattice Laplacian whose symbol is
  ``27 − Π_i (1 + 2 cos θ_i)``; its maximum is ``27 + 9 = 36`` (θ = (0, 0, π)),
  and restricting to a finite box can only lower it (vᵀL_box v is
  ``vᵀL_lattice v`` minus the boundary edges' terms, for v extended by zero), so
  ``βL ⪯ 36β I``.

We use ``D + 36β I`` (tighter than 52β inside the volume, where the object
is).  Table V's ``26β`` is *not* a majorizer of this R: for two voxels,
``R = β ψ(x_1 − x_2)`` has curvature 2β with one neighbour each;
``test_reconstruction.py`` checks all three statements on explicit matrices.

**Update.** ``x⁺ = [z − D_t⁻¹(∇F(z) + ν)]_+`` with ``D_t = D + 36β``: on
``x >= 0`` the ℓ1 term is the linear ``ν 1ᵀx``, so the exact proximal step
shifts the gradient by ν (Table V's ``[w − ν]_+`` equals this when its ν is
read in units of ``ν/D_t``).  Momentum as Table V; if ``F`` rises the new
iterate is rejected, the momentum reset and the step retaken from the last
iterate without momentum (a plain majorize-minimize step, which cannot
increase ``F``), so the cost is monotone (``restarts`` lists the iterations).

**Ordered subsets** (eq. 29): subset ``n`` of ``N`` holds the angular cells
``k ≡ n (mod N)`` (k lexicographic, ``ks·n_kt + kt``), so each cell counts
exactly once per pass.  An *iteration* is one pass over all N subsets (same
projector work as one full iteration); each subset step uses
``A_c ≈ s A_{c,S}``, ``s = Σ_k w_k / Σ_{k∈S} w_k`` (aperture weights: the
paper's ``K/|S|`` with partially open cells counted by their opening),
the gains from the scaled subset projection, and the majorizer of that
surrogate, ``s² diag(A_{c,S}ᵀW_cA_{c,S}1)``.  After each pass ``F`` is
evaluated with one full projection; a rise resets the momentum (subsets are
not monotone; the iterate is kept).

**Arrays.** With the OpenCL backend every volume and image lives on the
device (``pyopencl.array``) across iterations; only the gain inner products
and the cost terms (scalars) come back to the host.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .measurements import CameraMeasurement, MeasurementError, prepare
from .progress import Cancelled, Progress
from .scene import POTENTIALS, ReconstructionSettings, Scene, SceneError

BACKENDS = ("opencl", "numpy", "csr")
POTENTIAL_CODES = {"quadratic": 0, "huber": 1, "fair": 2}
REGULARIZER_CURVATURE = 36.0          # λ_max of the 26-neighbour Laplacian (see module doc)
#: the 13 offsets o > 0 (lexicographic); with their negatives, the 26 neighbours
HALF_NEIGHBOURS = tuple((a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                        if (a, b, c) > (0, 0, 0))


# =====================================================================================
# Potentials and the regulariser (numpy reference; the OpenCL kernels mirror it)

def psi(t, potential: str = "quadratic", delta: float = 1.0):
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
    t = np.asarray(t)
    if potential == "quadratic":
        return t
    if potential == "huber":
        return np.clip(t, -delta, delta)
    if potential == "fair":
        return t / (1.0 + np.abs(t) / delta)
    raise ValueError(f"unknown potential {potential!r}; expected one of {POTENTIALS}")


def ddpsi(t, potential: str = "quadratic", delta: float = 1.0):
    t = np.asarray(t, dtype=float)
    if potential == "quadratic":
        return np.ones_like(t)
    if potential == "huber":
        return (np.abs(t) <= delta).astype(float)
    if potential == "fair":
        return 1.0 / (1.0 + np.abs(t) / delta) ** 2
    raise ValueError(f"unknown potential {potential!r}; expected one of {POTENTIALS}")


def _pair_slices(shape, off):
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
        a, b = _pair_slices(x.shape, off)
        total += float(np.sum(psi(x[a] - x[b], potential, delta)))
    return beta * total


def regularizer_gradient(x, beta, potential="quadratic", delta=1.0, out=None):
    """``∇R(x)_j = β Σ_{l∈N26(j)} ψ'(x_j − x_l)``."""
    g = np.zeros_like(x) if out is None else out
    if beta == 0:
        g[...] = 0
        return g
    for off in HALF_NEIGHBOURS:
        a, b = _pair_slices(x.shape, off)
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
        a, b = _pair_slices(shape, off)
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


# =====================================================================================
# Array back-ends: the solver's vector algebra, on host numpy arrays or OpenCL arrays

class NumpyArrays:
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

    def wresid(self, p, gamma, w, wy):
        return w * p - gamma * wy

    def wcost(self, p, gamma, y, w) -> float:
        r = p.astype(np.float64) - gamma * y.astype(np.float64)
        return float(np.sum(w * r * r))

    def inv_majorizer(self, d, c):
        dt = d + c
        return np.where(dt > 0, 1.0 / np.where(dt > 0, dt, 1.0), 0.0).astype(self.dtype)

    def finish(self):
        pass


_CL_SOURCE = r"""
#define QUADRATIC 0
#define HUBER 1
#define FAIR 2

inline float dpsi(float t, int kind, float delta) {
    if (kind == HUBER) return clamp(t, -delta, delta);
    if (kind == FAIR) return t / (1.0f + fabs(t) / delta);
    return t;
}

inline REAL psi(REAL t, int kind, REAL delta) {
    REAL a = fabs(t);
    if (kind == HUBER) return a <= delta ? (REAL)0.5 * t * t : delta * a - (REAL)0.5 * delta * delta;
    if (kind == FAIR) {
        REAL u = a / delta;
        if (u < (REAL)1e-2)
            return delta * delta * u * u * ((REAL)0.5 - u * ((REAL)1 / 3 - u * ((REAL)0.25 - u * ((REAL)0.2
                   - u * ((REAL)1 / 6 - u * ((REAL)1 / 7 - u * (REAL)0.125))))));
        return delta * delta * (u - log1p(u));
    }
    return (REAL)0.5 * t * t;
}

/* Σ over the 13 neighbours o > 0 (lexicographic) of voxel i: each pair once. */
inline REAL reg_pairs(int i, __global const float *x, int nx, int ny, int nz, int kind, REAL delta) {
    int iz = i % nz, iy = (i / nz) % ny, ix = i / (nz * ny);
    REAL xc = x[i], acc = 0;
    for (int a = 0; a <= 1; a++) {
        int jx = ix + a; if (jx >= nx) continue;
        for (int b = -1; b <= 1; b++) {
            if (a == 0 && b < 0) continue;
            int jy = iy + b; if (jy < 0 || jy >= ny) continue;
            for (int c = -1; c <= 1; c++) {
                if (a == 0 && b == 0 && c <= 0) continue;
                int jz = iz + c; if (jz < 0 || jz >= nz) continue;
                acc += psi(xc - (REAL)x[(jx * ny + jy) * nz + jz], kind, delta);
            }
        }
    }
    return acc;
}

__kernel void ft_lincomb(__global float *out, const float a, __global const float *x, const float b,
                         __global const float *y, const int n) {
    int i = get_global_id(0);
    if (i < n) out[i] = a * x[i] + b * y[i];
}

__kernel void ft_mul(__global float *out, __global const float *x, __global const float *y, const int n) {
    int i = get_global_id(0);
    if (i < n) out[i] = x[i] * y[i];
}

__kernel void ft_prox(__global float *out, __global const float *z, __global const float *g,
                      __global const float *gr, __global const float *inv_d, const float nu, const int n) {
    int i = get_global_id(0);
    if (i < n) out[i] = fmax(z[i] - inv_d[i] * (g[i] + gr[i] + nu), 0.0f);
}

__kernel void ft_wresid(__global float *out, __global const float *w, __global const float *p,
                        const float gamma, __global const float *wy, const int n) {
    int i = get_global_id(0);
    if (i < n) out[i] = w[i] * p[i] - gamma * wy[i];
}

__kernel void ft_reg_grad(__global float *g, __global const float *x, const int nx, const int ny,
                          const int nz, const int kind, const float delta, const float beta) {
    int i = get_global_id(0);
    if (i >= nx * ny * nz) return;
    int iz = i % nz, iy = (i / nz) % ny, ix = i / (nz * ny);
    float xc = x[i], acc = 0.0f;
    for (int a = -1; a <= 1; a++) {
        int jx = ix + a; if (jx < 0 || jx >= nx) continue;
        for (int b = -1; b <= 1; b++) {
            int jy = iy + b; if (jy < 0 || jy >= ny) continue;
            for (int c = -1; c <= 1; c++) {
                int jz = iz + c; if (jz < 0 || jz >= nz) continue;
                if (a == 0 && b == 0 && c == 0) continue;
                acc += dpsi(xc - x[(jx * ny + jy) * nz + jz], kind, delta);
            }
        }
    }
    g[i] = beta * acc;
}

/* Work-group partial sums (grid-stride loop, tree in local memory); the host adds the
   few partials. */
#define PARTIAL_SUM(NAME, ARGS, MAP)                                                   \
__kernel void NAME(ARGS, const int n, __global REAL *out, __local REAL *scratch) {     \
    int lid = get_local_id(0);                                                         \
    REAL acc = 0;                                                                      \
    for (int i = get_global_id(0); i < n; i += get_global_size(0)) acc += (MAP);       \
    scratch[lid] = acc;                                                                \
    barrier(CLK_LOCAL_MEM_FENCE);                                                      \
    for (int s = get_local_size(0) / 2; s > 0; s >>= 1) {                              \
        if (lid < s) scratch[lid] += scratch[lid + s];                                 \
        barrier(CLK_LOCAL_MEM_FENCE);                                                  \
    }                                                                                  \
    if (lid == 0) out[get_group_id(0)] = scratch[0];                                   \
}
#define COMMA ,
PARTIAL_SUM(ft_sum, __global const float *x, (REAL)x[i])
PARTIAL_SUM(ft_dot, __global const float *a COMMA __global const float *b, (REAL)a[i] * (REAL)b[i])
PARTIAL_SUM(ft_wcost, __global const float *p COMMA const REAL g COMMA __global const float *y COMMA
            __global const float *w,
            (REAL)w[i] * ((REAL)p[i] - g * (REAL)y[i]) * ((REAL)p[i] - g * (REAL)y[i]))
PARTIAL_SUM(ft_reg_value, __global const float *x COMMA const int nx COMMA const int ny COMMA const int nz
            COMMA const int kind COMMA const REAL delta, reg_pairs(i, x, nx, ny, nz, kind, delta))
"""


class OpenCLArrays:
    """The same algebra on ``pyopencl.array.Array`` (float32, one queue).  Reductions
    accumulate in double where the device has it; only their few work-group partial
    sums reach the host."""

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
        head = ("#pragma OPENCL EXTENSION cl_khr_fp64 : enable\n#define REAL double\n" if self.double
                else "#define REAL float\n")
        self.prg = cl.Program(queue.context, head + _CL_SOURCE).build()
        self.k = {k.function_name: k for k in self.prg.all_kernels()}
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
        self.k[name](self.queue, (self.GROUPS * self.local,), (self.local,), *args, np.int32(n),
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

    # -- algebra -------------------------------------------------------------------
    def lincomb(self, a, x, b, y):
        out = self._empty_like(x)
        self._run("ft_lincomb", x.size, out.data, np.float32(a), x.data, np.float32(b), y.data,
                  np.int32(x.size))
        return out

    def scale(self, s, x):
        return self.lincomb(s, x, 0.0, x)

    def add(self, x, y):
        return self.lincomb(1.0, x, 1.0, y)

    def mul(self, x, y):
        out = self._empty_like(x)
        self._run("ft_mul", x.size, out.data, x.data, y.data, np.int32(x.size))
        return out

    def prox(self, z, g, gr, inv_d, nu):
        out = self._empty_like(z)
        self._run("ft_prox", z.size, out.data, z.data, g.data, gr.data, inv_d.data, np.float32(nu),
                  np.int32(z.size))
        return out

    def reg_grad(self, x, beta, potential, delta):
        out = self._empty_like(x)
        nx, ny, nz = x.shape
        self._run("ft_reg_grad", x.size, out.data, x.data, np.int32(nx), np.int32(ny), np.int32(nz),
                  np.int32(POTENTIAL_CODES[potential]), np.float32(delta), np.float32(beta))
        return out

    def reg_value(self, x, beta, potential, delta) -> float:
        if beta == 0:
            return 0.0
        nx, ny, nz = x.shape
        return beta * self._reduce("ft_reg_value", x.size, x.data, np.int32(nx), np.int32(ny), np.int32(nz),
                                   np.int32(POTENTIAL_CODES[potential]), self.real(delta))

    def total(self, x) -> float:
        return self._reduce("ft_sum", x.size, x.data)

    def dot(self, a, b) -> float:
        return self._reduce("ft_dot", a.size, a.data, b.data)

    def wresid(self, p, gamma, w, wy):
        out = self._empty_like(p)
        self._run("ft_wresid", p.size, out.data, w.data, p.data, np.float32(gamma), wy.data, np.int32(p.size))
        return out

    def wcost(self, p, gamma, y, w) -> float:
        return self._reduce("ft_wcost", p.size, p.data, self.real(gamma), y.data, w.data)

    def inv_majorizer(self, d, c):
        dh = d.get().astype(np.float64) + c
        return self.put(np.where(dh > 0, 1.0 / np.where(dh > 0, dh, 1.0), 0.0))

    def finish(self):
        self.queue.finish()


# =====================================================================================
# Camera operators as the solver sees them

class CameraOperator:
    """``A_c`` of one camera for the solver: ``forward``/``adjoint`` on the back-end's
    arrays, optionally restricted to a mask of angular cells."""

    name: str
    image_shape: tuple
    volume_shape: tuple
    angular_weights: np.ndarray | None = None
    arrays = None

    def bind(self, arrays):
        self.arrays = arrays
        return self

    def partition(self, n: int) -> list:
        """``n`` disjoint cell masks covering every cell once (k lexicographic, k mod n)."""
        if self.angular_weights is None:
            raise ValueError(f"camera {self.name!r}: this operator has no angular cells to split")
        shape = self.angular_weights.shape
        k = np.arange(int(np.prod(shape))).reshape(shape)
        return [(k % n) == i for i in range(n)]

    def subset_scale(self, cells) -> float:
        w = self.angular_weights
        part = float(np.sum(w[cells]))
        if part <= 0:
            raise SceneError(f"camera {self.name!r}: an ordered subset contains no open angular cell "
                             f"(reconstruction.subsets is too large for angular_samples "
                             f"{list(w.shape)}); use fewer subsets")
        return float(np.sum(w)) / part


class ModelOperator(CameraOperator):
    """A ``SystemModel`` (OpenCL: device-resident; numpy: float64 reference on the host)."""

    def __init__(self, model):
        self.A = model
        self.name = model.camera.name
        self.image_shape = tuple(model.image_shape)
        self.volume_shape = tuple(model.volume_shape)
        self.angular_weights = np.asarray(model.plan.weights)
        self.backend = model.backend

    def partition(self, n):
        return self.A.subsets(n)

    def _host_forward(self, x, cells):
        A = self.A
        if cells is not None and A.backend == "numpy":
            # reference.camera_forward ignores its weights (see docs/reconstruction.md,
            # open problems): restrict the cells through the plan instead.
            from . import reference
            plan = dataclasses.replace(A.plan, weights=A.subset_weights(cells))
            return reference.camera_forward(plan, reference.resample_forward(A.resampling, x))
        return A.forward(x, cells=cells)

    def forward(self, x, cells=None):
        if self.arrays.device and self.backend == "opencl":
            return self.A.forward_device(x, cells=cells)
        return self.arrays.put(self._host_forward(self.arrays.get(x), cells))

    def adjoint(self, y, cells=None):
        if self.arrays.device and self.backend == "opencl":
            return self.A.adjoint_device(y, cells=cells)
        return self.arrays.put(self.A.adjoint(self.arrays.get(y), cells=cells))


class MatrixOperator(CameraOperator):
    """An explicit sparse matrix (rows: image pixels in C order, columns: voxels in C order),
    optionally with a builder of the matrix of a subset of cells."""

    def __init__(self, name, matrix, image_shape, volume_shape, angular_weights=None, cell_matrix=None):
        self.name = name
        self.image_shape, self.volume_shape = tuple(image_shape), tuple(volume_shape)
        self.angular_weights = None if angular_weights is None else np.asarray(angular_weights)
        self._full = None if matrix is None else self._pair(matrix)
        self._cell_matrix = cell_matrix
        self._parts: dict = {}

    @staticmethod
    def _pair(M):
        import scipy.sparse as sp
        M = sp.csr_matrix(M, dtype=np.float64)
        return M, M.T.tocsr()

    @classmethod
    def from_model(cls, model, full=True):
        """CSR of a (numpy) ``SystemModel``; subset matrices are assembled on demand."""
        from . import reference
        R = {}

        def resample():
            if "R" not in R:
                R["R"] = reference.resample_matrix(model.resampling)
            return R["R"]

        def cell_matrix(cells):
            plan = dataclasses.replace(model.plan, weights=model.subset_weights(cells))
            return (reference.camera_matrix(plan) @ resample()).tocsr()

        M = cell_matrix(None) if full else None
        return cls(model.camera.name, M, model.image_shape, model.volume_shape, model.plan.weights, cell_matrix)

    def _get(self, cells):
        if cells is None:
            if self._full is None:
                self._full = self._pair(self._cell_matrix(None))
            return self._full
        key = np.asarray(cells, bool).tobytes()
        if key not in self._parts:
            if self._cell_matrix is None:
                raise ValueError(f"camera {self.name!r}: no subset matrices for this operator")
            self._parts[key] = self._pair(self._cell_matrix(np.asarray(cells, bool)))
        return self._parts[key]

    def forward(self, x, cells=None):
        xh = self.arrays.get(x).ravel()
        if cells is None and self._full is None and self._parts:
            y = sum(M @ xh for M, _ in self._parts.values())
        else:
            y = self._get(cells)[0] @ xh
        return self.arrays.put(np.reshape(y, self.image_shape))

    def adjoint(self, y, cells=None):
        yh = self.arrays.get(y).ravel()
        if cells is None and self._full is None and self._parts:
            x = sum(MT @ yh for _, MT in self._parts.values())
        else:
            x = self._get(cells)[1] @ yh
        return self.arrays.put(np.reshape(x, self.volume_shape))


def build_operators(scene: Scene, names=None, backend: str = "opencl", device=None,
                    subsets: int = 1) -> dict[str, CameraOperator]:
    """One operator per camera.  ``csr`` assembles scipy matrices once (small problems: fast
    on a CPU, slow to build); with ``subsets > 1`` only the subset matrices are built."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    names = list(names or scene.camera_names)
    ops = {}
    for name in names:
        if backend == "csr":
            A = scene.system_model(name, backend="numpy")
            op = MatrixOperator.from_model(A, full=subsets == 1)
            if subsets > 1:
                for cells in A.subsets(subsets):
                    op._get(cells)
            ops[name] = op
        else:
            ops[name] = ModelOperator(scene.system_model(name, backend=backend, device=device))
    return ops


# =====================================================================================
# The problem: data, weights, majorizers, cost, gradient

@dataclass
class _Cam:
    name: str
    op: CameraOperator
    y: object
    w: object
    wy: object
    ywy: float
    masks: list | None = None
    scales: list | None = None


def validate_settings(s: ReconstructionSettings) -> ReconstructionSettings:
    """The scene parser's checks, for settings built in code."""
    def bad(key, value, expected):
        raise SceneError(f"reconstruction.{key} = {value!r}: expected {expected}")
    if not isinstance(s.iterations, int) or isinstance(s.iterations, bool) or s.iterations < 1:
        bad("iterations", s.iterations, "an integer >= 1")
    for key in ("beta", "l1"):
        v = getattr(s, key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            bad(key, v, "a number >= 0")
    if s.potential not in POTENTIALS:
        bad("potential", s.potential, "one of " + ", ".join(repr(p) for p in POTENTIALS))
    if isinstance(s.delta, bool) or not isinstance(s.delta, (int, float)) or not s.delta > 0:
        bad("delta", s.delta, "a number > 0")
    if not isinstance(s.subsets, int) or isinstance(s.subsets, bool) or s.subsets < 1:
        bad("subsets", s.subsets, "an integer >= 1")
    if not isinstance(s.estimate_gains, bool):
        bad("estimate_gains", s.estimate_gains, "true or false")
    return s


class ReconstructionProblem:
    """Cameras, data and majorizers on one array back-end; evaluates cost and gradient."""

    def __init__(self, operators: list[CameraOperator], data: list[CameraMeasurement],
                 settings: ReconstructionSettings, arrays=None, volume_shape=None):
        self.settings = validate_settings(settings)
        if not operators:
            raise MeasurementError("no cameras to reconstruct from")
        self.arrays = arrays or NumpyArrays(np.float64)
        self.volume_shape = tuple(volume_shape or operators[0].volume_shape)
        a = self.arrays
        self.cams = []
        for op, m in zip(operators, data):
            op.bind(a)
            if tuple(op.volume_shape) != self.volume_shape:
                raise ValueError(f"camera {op.name!r}: volume shape {op.volume_shape} != {self.volume_shape}")
            if tuple(m.image.shape) != tuple(op.image_shape):
                raise MeasurementError(f"camera {op.name!r}: image {m.image_source} is {m.image.shape}, "
                                       f"the camera gives {op.image_shape}")
            w = np.asarray(m.weights, np.float64)
            y = np.where(w > 0, np.asarray(m.image, np.float64), 0.0)
            ywy = float(np.sum(w * y * y))
            self.cams.append(_Cam(op.name, op, a.put(y), a.put(w), a.put(w * y), ywy))
        self.names = [c.name for c in self.cams]
        self.n_subsets = self.settings.subsets
        if self.n_subsets > 1:
            for c in self.cams:
                c.masks = [np.asarray(m, bool) for m in c.op.partition(self.n_subsets)]
                c.scales = [c.op.subset_scale(m) for m in c.masks]
        self._zero = a.zeros(self.volume_shape)
        self.inv_d = None

    # -- majorizers ---------------------------------------------------------------
    def setup_majorizers(self):
        a, s = self.arrays, self.settings
        ones = a.put(np.ones(self.volume_shape))
        c_r = regularizer_bound(s.beta)
        self.coverage = {}
        if self.n_subsets == 1:
            D = None
            for c in self.cams:
                d = c.op.adjoint(a.mul(c.w, c.op.forward(ones)))
                dh = np.asarray(a.get(d))
                self.coverage[c.name] = float(np.mean(dh > 1e-3 * dh.max())) if dh.max() > 0 else 0.0
                D = d if D is None else a.add(D, d)
            self.inv_d = [a.inv_majorizer(D, c_r)]
            self.D = [D]
        else:
            self.inv_d, self.D = [], []
            for n in range(self.n_subsets):
                D = None
                for c in self.cams:
                    sc, m = c.scales[n], c.masks[n]
                    d = c.op.adjoint(a.mul(c.w, c.op.forward(ones, m)), m)
                    d = a.scale(sc * sc, d)
                    D = d if D is None else a.add(D, d)
                self.inv_d.append(a.inv_majorizer(D, c_r))
                self.D.append(D)

    def data_curvature(self) -> float:
        """Median over the seen voxels of the data majorizer ``D`` (the scale to set β against:
        the regulariser's curvature bound is ``36β``)."""
        if self.inv_d is None:
            self.setup_majorizers()
        D = np.mean([np.asarray(self.arrays.get(d), np.float64) for d in self.D], axis=0)
        return float(np.median(D[D > 0])) if (D > 0).any() else 0.0

    def retune(self, **changes):
        """Change β, ν, ψ, δ or the gain switch without recomputing ``D``."""
        if "subsets" in changes and changes["subsets"] != self.n_subsets:
            raise ValueError("the number of subsets is fixed when the problem is built")
        self.settings = validate_settings(dataclasses.replace(self.settings, **changes))
        if self.inv_d is not None:
            c_r = regularizer_bound(self.settings.beta)
            self.inv_d = [self.arrays.inv_majorizer(d, c_r) for d in self.D]
        return self

    def info(self) -> dict:
        med = self.data_curvature()
        s = self.settings
        return {"median_D": med, "regularizer_bound": regularizer_bound(s.beta),
                "beta_over_median_D": s.beta / med if med else None,
                "voxels_seen": getattr(self, "coverage", {}),
                "relative_settings": getattr(self, "relative_settings", None)}

    # -- pieces ---------------------------------------------------------------------
    def project(self, x, subset=None):
        if subset is None:
            return [c.op.forward(x) for c in self.cams]
        return [self.arrays.scale(c.scales[subset], c.op.forward(x, c.masks[subset])) for c in self.cams]

    def gains(self, P) -> list[float]:
        """Closed-form ``γ_c = y_cᵀW_c p_c / y_cᵀW_c y_c`` (camera 1: 1)."""
        if not self.settings.estimate_gains:
            return [1.0] * len(self.cams)
        return [1.0] + [self.arrays.dot(c.wy, p) / c.ywy for c, p in zip(self.cams[1:], P[1:])]

    def cost(self, x, P, gains=None) -> float:
        a, s = self.arrays, self.settings
        gains = self.gains(P) if gains is None else gains
        data = sum(0.5 * a.wcost(p, g, c.y, c.w) for c, p, g in zip(self.cams, P, gains))
        return data + s.l1 * a.total(x) + a.reg_value(x, s.beta, s.potential, s.delta)

    def data_gradient(self, P, gains, subset=None):
        a = self.arrays
        g = None
        for c, p, gam in zip(self.cams, P, gains):
            r = a.wresid(p, gam, c.w, c.wy)
            if subset is None:
                gc = c.op.adjoint(r)
            else:
                gc = a.scale(c.scales[subset], c.op.adjoint(r, c.masks[subset]))
            g = gc if g is None else a.add(g, gc)
        return g

    def gradient(self, x) -> np.ndarray:
        """Host ``∇F(x)`` of the reduced cost without the ℓ1 term (tests, KKT)."""
        a, s = self.arrays, self.settings
        xd = a.put(x)
        P = self.project(xd)
        g = a.add(self.data_gradient(P, self.gains(P)), a.reg_grad(xd, s.beta, s.potential, s.delta))
        return np.asarray(a.get(g), np.float64)

    def evaluate(self, x) -> tuple[float, dict]:
        a = self.arrays
        xd = a.put(x)
        P = self.project(xd)
        gains = self.gains(P)
        return self.cost(xd, P, gains), dict(zip(self.names, gains))

    def kkt_residual(self, x) -> dict:
        """KKT of ``min F(x) + ν1ᵀx, x >= 0``: ``g = ∇F + ν``; ``g_j = 0`` where ``x_j > 0``,
        ``g_j >= 0`` where ``x_j = 0``.  Returns the worst violation relative to
        ``max|g(0)|`` (the gradient scale at the start) and its parts."""
        x = np.asarray(x, np.float64)
        g = self.gradient(x) + self.settings.l1
        g0 = self.gradient(np.zeros(self.volume_shape)) + self.settings.l1
        scale = float(np.max(np.abs(g0))) or 1.0
        pos = x > 0
        stationarity = float(np.max(np.abs(g[pos]))) if pos.any() else 0.0
        dual = float(max(0.0, -np.min(g[~pos]))) if (~pos).any() else 0.0
        return {"relative": max(stationarity, dual) / scale, "stationarity": stationarity / scale,
                "dual_feasibility": dual / scale, "complementarity": float(np.max(np.abs(x * g))) / scale,
                "scale": scale}


# =====================================================================================
# Results, state, checkpoints

@dataclass
class ReconstructionResult:
    volume: np.ndarray                    # float32 (nx, ny, nz)
    gains: dict                           # camera -> γ_c (A_c x ≈ γ_c y_c; first camera 1)
    cost: list                            # F after each iteration (all iterations, resumed ones too)
    iteration_times: list                 # seconds per iteration
    iterations_done: int
    cancelled: bool
    settings: ReconstructionSettings
    restarts: list = field(default_factory=list)   # iterations whose momentum was reset
    initial_cost: float | None = None
    cameras: list = field(default_factory=list)
    backend: str = ""
    timings: dict = field(default_factory=dict)    # setup_s, forward_s, adjoint_s, update_s, cost_s
    measurements: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)      # median_D, β/median(D), voxels seen per camera

    def report(self) -> dict:
        t = self.iteration_times
        return {"cameras": self.cameras, "backend": self.backend,
                "settings": dataclasses.asdict(self.settings),
                "iterations_done": self.iterations_done, "cancelled": self.cancelled,
                "initial_cost": self.initial_cost, "cost": self.cost,
                "gains": self.gains,
                "camera_sensitivity": {k: (1.0 / v if v else None) for k, v in self.gains.items()},
                "iteration_times_s": t, "mean_iteration_s": float(np.mean(t)) if t else None,
                "restarts": self.restarts, "timings": self.timings, "measurements": self.measurements,
                "problem": self.info}


@dataclass
class ReconstructionState:
    """Everything a resumed run needs to continue exactly where this one stopped."""
    iteration: int
    x: np.ndarray
    x_prev: np.ndarray
    t: float
    momentum: float
    cost_x: float
    cost: list
    iteration_times: list
    restarts: list
    initial_cost: float
    meta: dict = field(default_factory=dict)
    final: bool = False          # the last call of a run (done, cancelled or interrupted)


def _meta(settings, names, shape) -> dict:
    s = dataclasses.asdict(settings)
    s.pop("iterations")
    return {"settings": s, "cameras": list(names), "volume_shape": list(shape)}


def save_checkpoint(path, state: ReconstructionState):
    from .io import atomic_write

    def write(tmp: Path):
        with open(tmp, "wb") as fh:
            np.savez(fh, x=state.x, x_prev=state.x_prev,
                     scalars=np.array([state.iteration, state.t, state.momentum, state.cost_x,
                                       state.initial_cost], np.float64),
                     cost=np.asarray(state.cost, np.float64),
                     iteration_times=np.asarray(state.iteration_times, np.float64),
                     restarts=np.asarray(state.restarts, np.int64),
                     meta=np.array(json.dumps(state.meta)))
    atomic_write(Path(path), write)


def load_checkpoint(path) -> ReconstructionState:
    path = Path(path)
    if not path.is_file():
        raise MeasurementError(f"no checkpoint {str(path)!r} to resume from; run without --resume")
    try:
        with np.load(path, allow_pickle=False) as z:
            sc = z["scalars"]
            return ReconstructionState(int(sc[0]), z["x"], z["x_prev"], float(sc[1]), float(sc[2]),
                                       float(sc[3]), z["cost"].tolist(), z["iteration_times"].tolist(),
                                       [int(r) for r in z["restarts"]], float(sc[4]),
                                       json.loads(str(z["meta"])))
    except (OSError, KeyError, ValueError) as e:
        raise MeasurementError(f"{path}: not a readable reconstruction checkpoint ({e})") from None


def check_resume(state: ReconstructionState, settings, names, shape):
    want = _meta(settings, names, shape)
    diff = [k for k in want if state.meta.get(k) != want[k]]
    if diff:
        detail = "; ".join(f"{k}: checkpoint {state.meta.get(k)} vs now {want[k]}" for k in diff)
        raise MeasurementError(f"the checkpoint does not match this reconstruction ({detail}); "
                               f"start afresh without --resume (or in another --out folder)")


# =====================================================================================
# FISTA

@dataclass
class _It:
    """One complete iterate (swapped in as a whole, so an interrupt never splits it)."""
    n: int
    x: object
    x_prev: object
    t: float
    m: float
    cost: float
    Px: list | None = None
    Pxp: list | None = None


def solve(problem: ReconstructionProblem, progress: Progress | None = None, x0=None,
          start_iteration: int = 0, resume: ReconstructionState | None = None, checkpoint=None,
          checkpoint_every: int = 5, rise_tolerance: float | None = None) -> ReconstructionResult:
    """Run FISTA (Table V, with the corrections in the module doc) on a prepared problem."""
    P_ = problem
    a, s = P_.arrays, P_.settings
    timers = dict.fromkeys(("setup_s", "forward_s", "adjoint_s", "update_s", "cost_s"), 0.0)
    t_setup = time.perf_counter()
    if P_.inv_d is None:
        P_.setup_majorizers()
    shape = P_.volume_shape
    tol = rise_tolerance if rise_tolerance is not None else (1e-12 if a.dtype == np.float64 else 2e-6)
    meta = _meta(s, P_.names, shape)

    if resume is not None:
        check_resume(resume, s, P_.names, shape)
        x, x_prev = a.put(resume.x), a.put(resume.x_prev)
        it = _It(resume.iteration, x, x_prev, resume.t, resume.momentum, resume.cost_x)
        hist, times, restarts = list(resume.cost), list(resume.iteration_times), list(resume.restarts)
        initial_cost = resume.initial_cost
        it.Px = P_.project(x)
        if P_.n_subsets == 1:
            it.Pxp = P_.project(x_prev) if it.m != 0 else it.Px
    else:
        if x0 is None:
            x = a.zeros(shape)
            Px = [a.zeros(c.op.image_shape) for c in P_.cams]
        else:
            x0 = np.asarray(x0)
            if x0.shape != shape:
                raise ValueError(f"x0 has shape {x0.shape}, expected {shape}")
            x = a.put(np.maximum(x0, 0))
            Px = P_.project(x)
        cost0 = P_.cost(x, Px)
        it = _It(int(start_iteration), x, x, 1.0, 0.0, cost0, Px, Px)
        hist, times, restarts = [], [], []
        initial_cost = cost0
    a.finish()
    timers["setup_s"] = time.perf_counter() - t_setup
    total = s.iterations
    progress = progress or Progress(max(total - it.n, 0), "reconstruct", enabled=False)
    cancelled = False

    def state_of(cur: _It) -> ReconstructionState:
        return ReconstructionState(cur.n, a.get(cur.x).copy(), a.get(cur.x_prev).copy(), cur.t, cur.m,
                                   cur.cost, list(hist), list(times), list(restarts), initial_cost, meta)

    def clock(key, t0):
        a.finish()
        t1 = time.perf_counter()
        timers[key] += t1 - t0
        return t1

    try:
        while it.n < total:
            t_start = time.perf_counter()
            t_new = (1.0 + math.sqrt(1.0 + 4.0 * it.t * it.t)) / 2.0
            if P_.n_subsets == 1:
                z = it.x if it.m == 0 else a.lincomb(1 + it.m, it.x, -it.m, it.x_prev)
                Pz = it.Px if it.m == 0 else [a.lincomb(1 + it.m, p, -it.m, q) for p, q in zip(it.Px, it.Pxp)]
                gains = P_.gains(Pz)
                t0 = time.perf_counter()
                g = P_.data_gradient(Pz, gains)
                t0 = clock("adjoint_s", t0)
                gr = a.reg_grad(z, s.beta, s.potential, s.delta) if s.beta else P_._zero
                x_new = a.prox(z, g, gr, P_.inv_d[0], s.l1)
                t0 = clock("update_s", t0)
                Px_new = P_.project(x_new)
                t0 = clock("forward_s", t0)
                c_new = P_.cost(x_new, Px_new)
                clock("cost_s", t0)
                if c_new > it.cost + tol * abs(it.cost) and it.m != 0:
                    # reject: reset the momentum, keep the last iterate (MM step next)
                    new = _It(it.n + 1, it.x, it.x, 1.0, 0.0, it.cost, it.Px, it.Px)
                    restarts.append(it.n + 1)
                else:
                    new = _It(it.n + 1, x_new, it.x, t_new, (it.t - 1.0) / t_new, c_new, Px_new, it.Px)
            else:
                x, x_prev, t, m = it.x, it.x_prev, it.t, it.m
                for n in range(P_.n_subsets):
                    z = x if m == 0 else a.lincomb(1 + m, x, -m, x_prev)
                    t0 = time.perf_counter()
                    Pz = P_.project(z, n)
                    t0 = clock("forward_s", t0)
                    g = P_.data_gradient(Pz, P_.gains(Pz), n)
                    t0 = clock("adjoint_s", t0)
                    gr = a.reg_grad(z, s.beta, s.potential, s.delta) if s.beta else P_._zero
                    x_new = a.prox(z, g, gr, P_.inv_d[n], s.l1)
                    clock("update_s", t0)
                    t_next = (1.0 + math.sqrt(1.0 + 4.0 * t * t)) / 2.0
                    x, x_prev, t, m = x_new, x, t_next, (t - 1.0) / t_next
                t0 = time.perf_counter()
                Px = P_.project(x)
                t0 = clock("forward_s", t0)
                c_new = P_.cost(x, Px)
                clock("cost_s", t0)
                if c_new > it.cost + tol * abs(it.cost):
                    restarts.append(it.n + 1)
                    t, m = 1.0, 0.0
                new = _It(it.n + 1, x, x_prev, t, m, c_new, Px, None)
            a.finish()
            dt = time.perf_counter() - t_start
            hist.append(new.cost)
            times.append(dt)
            it = new
            if checkpoint is not None and (it.n % max(1, checkpoint_every) == 0):
                checkpoint(state_of(it))
            try:
                progress.step(f"cost {it.cost:.5g}")
            except Cancelled:               # cancelled during the iteration
                cancelled = True
                break
            if progress.cancelled:          # cancelled by a step callback
                cancelled = True
                break
    except KeyboardInterrupt:
        cancelled = True
    # the lists may hold one entry of an interrupted iteration: trim to the committed iterate
    done_here = it.n - (resume.iteration if resume is not None else int(start_iteration))
    n_before = len(resume.cost) if resume is not None else 0
    del hist[n_before + done_here:]
    del times[n_before + done_here:]
    restarts[:] = [r for r in restarts if r <= it.n]
    if checkpoint is not None:
        st = state_of(it)
        st.final = True
        checkpoint(st)
    Px = it.Px if it.Px is not None else P_.project(it.x)
    gains = dict(zip(P_.names, P_.gains(Px)))
    return ReconstructionResult(np.asarray(a.get(it.x), np.float32), gains, hist, times, it.n, cancelled, s,
                                restarts, initial_cost, list(P_.names), a.name, timers,
                                measurements=getattr(P_, "measurements", {}), info=P_.info())


def _arrays_for(backend, operators, arrays=None):
    if arrays == "numpy" or (arrays is None and backend != "opencl"):
        return NumpyArrays(np.float64)
    if isinstance(arrays, (NumpyArrays, OpenCLArrays)):
        return arrays
    queue = None
    for op in operators:
        if isinstance(op, ModelOperator) and op.backend == "opencl":
            if queue is None:
                queue = op.A.queue
            elif op.A.queue.context != queue.context:
                raise RuntimeError("the cameras' OpenCL models live in different contexts; build them "
                                   "on one device")
    if queue is None:
        from .opencl_model import context_for
        queue = context_for(None)[1]
    return OpenCLArrays(queue)


def build_problem(scene: Scene, images: dict, weights: dict | None = None,
                  settings: ReconstructionSettings | None = None, backend: str = "opencl", device=None,
                  operators: dict | None = None, bayer: dict | None = None, allow_negative: bool = False,
                  arrays=None, relative: bool = True) -> ReconstructionProblem:
    """Validate the data (``measurements.prepare``) and set up the problem on a back-end.
    ``images`` maps camera names to arrays or to ``CameraMeasurement`` (from
    ``load_measurements``); only those cameras are used, in scene order.  ``relative``:
    read β and ν in units of the data curvature ``median(D)`` (so β = 1e-3 means a
    regulariser bound of 3.6% of the typical data curvature, whatever the image units)."""
    settings = validate_settings(settings or scene.reconstruction)
    if images and all(isinstance(v, CameraMeasurement) for v in images.values()):
        if weights:
            raise ValueError("weights come with CameraMeasurement objects; do not pass them twice")
        data = {n: images[n] for n in scene.camera_names if n in images}
        unknown = [n for n in images if n not in scene.camera_names]
        if unknown:
            raise MeasurementError(f"images for unknown camera(s) {unknown}; the scene has {scene.camera_names}")
    else:
        data = prepare(scene, images, weights, bayer, allow_negative)
    names = list(data)
    if operators is None:
        operators = build_operators(scene, names, backend, device, settings.subsets)
    missing = [n for n in names if n not in operators]
    if missing:
        raise ValueError(f"no operator for camera(s) {missing}")
    ops = [operators[n] for n in names]
    arr = _arrays_for(backend, ops, arrays)
    problem = ReconstructionProblem(ops, [data[n] for n in names], settings, arr, tuple(scene.volume.shape))
    problem.measurements = {n: d.summary() for n, d in data.items()}
    if relative:
        med = problem.data_curvature()
        problem.relative_settings = {"beta": settings.beta, "l1": settings.l1, "median_D": med}
        problem.retune(beta=settings.beta * med, l1=settings.l1 * med)
    return problem


def reconstruct(scene: Scene, images: dict, weights: dict | None = None,
                settings: ReconstructionSettings | None = None, backend: str = "opencl", device=None,
                progress: Progress | None = None, x0=None, start_iteration: int = 0, checkpoint=None,
                *, resume: ReconstructionState | None = None, checkpoint_every: int = 5,
                operators: dict | None = None, bayer: dict | None = None, allow_negative: bool = False,
                arrays=None, relative: bool = True) -> ReconstructionResult:
    """Reconstruct the emission volume from camera images (module doc for the algorithm).

    ``images``: camera name -> image array (or ``CameraMeasurement``); ``weights``: name ->
    weight image (default 1).  ``settings``: default ``scene.reconstruction``.
    ``progress``: steps once per iteration; ``cancel()`` stops after the current one,
    keeping the last complete iterate (``cancelled=True``; Ctrl-C does the same).
    ``x0``: warm start (momentum starts afresh); ``start_iteration``: iterations already
    done (the run stops at ``settings.iterations``).  ``checkpoint(state)`` is called every
    ``checkpoint_every`` iterations and at the end; ``resume=state`` continues such a state
    exactly.  ``operators`` reuses ``build_operators`` output (e.g. assembled CSR).
    ``relative=True`` reads β and ν in units of ``median(D)`` (``result.settings`` then holds
    the absolute values used)."""
    t0 = time.perf_counter()
    problem = build_problem(scene, images, weights, settings, backend, device, operators, bayer,
                            allow_negative, arrays, relative)
    t_build = time.perf_counter() - t0
    result = solve(problem, progress, x0, start_iteration, resume, checkpoint, checkpoint_every)
    result.timings["build_s"] = t_build
    result.backend = f"{backend} / {result.backend}"
    return result


# =====================================================================================
# Quality measures

def relative_l2(x, truth) -> float:
    x, truth = np.asarray(x, np.float64), np.asarray(truth, np.float64)
    return float(np.linalg.norm(x - truth) / np.linalg.norm(truth))


def dice(x, truth, level: float = 0.4) -> float:
    """Dice of the ``level``-of-maximum isosurfaces (each volume against its own maximum)."""
    a = np.asarray(x) >= level * np.max(x)
    b = np.asarray(truth) >= level * np.max(truth)
    return float(2 * np.sum(a & b) / max(np.sum(a) + np.sum(b), 1))


def correlation(x, truth) -> float:
    return float(np.corrcoef(np.ravel(x), np.ravel(truth))[0, 1])


def quality(x, truth) -> dict:
    return {"relative_l2": relative_l2(x, truth), "dice_40": dice(x, truth, 0.4),
            "correlation": correlation(x, truth)}


def fwhm(profile, spacing: float = 1.0) -> float:
    """Full width at half maximum of a 1-D profile (linear interpolation at the crossings)."""
    p = np.asarray(profile, np.float64)
    i = int(np.argmax(p))
    half = p[i] / 2
    if half <= 0:
        return float("nan")
    lo = i
    while lo > 0 and p[lo - 1] > half:
        lo -= 1
    hi = i
    while hi < len(p) - 1 and p[hi + 1] > half:
        hi += 1
    left = lo - (p[lo] - half) / (p[lo] - p[lo - 1]) if lo > 0 else -0.5
    right = hi + (p[hi] - half) / (p[hi] - p[hi + 1]) if hi < len(p) - 1 else len(p) - 0.5
    return float((right - left) * spacing)


# =====================================================================================
# Outputs

def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save_fig(fig, path):
    from .io import atomic_write
    atomic_write(Path(path), lambda tmp: fig.savefig(tmp, format="png", dpi=110))


def plot_cost(result: ReconstructionResult, path, title="reconstruction cost"):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    c = np.asarray(result.cost, np.float64)
    its = np.arange(1, len(c) + 1)
    if result.initial_cost is not None:
        its, c = np.r_[0, its], np.r_[result.initial_cost, c]
    ax.plot(its, c, "-", lw=1.5)
    for r in result.restarts:
        ax.axvline(r, color="0.7", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost F(x)")
    ax.set_title(title + (" (dotted: momentum restarts)" if result.restarts else ""), fontsize=9)
    ax.grid(alpha=0.3)
    _save_fig(fig, path)
    plt.close(fig)


def plot_mip(volume, grid, path, title="maximum-intensity projections", truth=None):
    """MIPs along x, y, z (rows: reconstruction, and the truth when given)."""
    plt = _plt()
    vols = [("reconstruction", volume)] + ([("truth", truth)] if truth is not None else [])
    fig, axes = plt.subplots(len(vols), 3, figsize=(11, 3.4 * len(vols)), squeeze=False, layout="constrained")
    ext = [(c - n * d / 2, c + n * d / 2) for n, d, c in zip(grid.shape, grid.voxel_size, grid.center)]
    names = "xyz"
    for row, (label, v) in enumerate(vols):
        v = np.asarray(v)
        vmax = float(v.max()) or 1.0
        for ax_i, axis in enumerate(range(3)):
            h, w_ = [i for i in range(3) if i != axis]     # image axes: (first, second) remaining
            img = v.max(axis=axis)                          # [h, w]
            ax = axes[row, ax_i]
            im = ax.imshow(img.T, origin="lower", cmap="inferno", vmin=0, vmax=vmax,
                           extent=(*ext[h], *ext[w_]), aspect="equal")
            ax.set_xlabel(f"{names[h]} (mm)")
            ax.set_ylabel(f"{names[w_]} (mm)")
            ax.set_title(f"{label}: max along {names[axis]}", fontsize=9)
        fig.colorbar(im, ax=axes[row, :].tolist(), shrink=0.9, label="emission")
    fig.suptitle(title, fontsize=10)
    _save_fig(fig, path)
    plt.close(fig)


VDB_MISSING = ("no recon.vdb written: the openvdb Python module is not available (it ships with "
               "Blender 4.4 and later; outside Blender `pip install bpy` provides it); "
               "recon.npy holds the same volume")


def write_reconstruction(scene: Scene, result: ReconstructionResult, out_dir, extra: dict | None = None,
                         truth=None) -> dict:
    """recon.npy, recon.vdb (float grid ``emission``, mm transform), report.json, cost.png,
    mip.png in ``out_dir``.  Only these files are replaced (each atomically); nothing else in
    the folder is touched.  Returns {name: path} and ``vdb_note`` when no .vdb was written."""
    from .io import atomic_write, write_json, write_vdb
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    g = scene.volume
    vol = np.ascontiguousarray(result.volume, np.float32)
    written = {}

    def save_npy(tmp):
        with open(tmp, "wb") as fh:
            np.save(fh, vol)
    atomic_write(out / "recon.npy", save_npy)
    written["recon.npy"] = str(out / "recon.npy")
    note = None
    try:
        ok = write_vdb(out / "recon.vdb", vol, g.voxel_size, g.center, grid_name="emission")
    except Exception as e:                       # a broken openvdb install must not lose the result
        ok, note = False, f"no recon.vdb written: writing it failed ({e}); recon.npy holds the volume"
    if ok:
        written["recon.vdb"] = str(out / "recon.vdb")
    else:
        note = note or VDB_MISSING
    plot_cost(result, out / "cost.png")
    written["cost.png"] = str(out / "cost.png")
    plot_mip(vol, g, out / "mip.png", truth=truth)
    written["mip.png"] = str(out / "mip.png")
    report = result.report() | {"volume": {"shape": list(g.shape), "voxel_size": list(g.voxel_size),
                                           "center": list(g.center), "units": "mm"},
                                "files": sorted(written), "vdb_note": note} | (extra or {})
    write_json(out / "report.json", report)
    written["report.json"] = str(out / "report.json")
    return {"files": written, "vdb_note": note}
