"""Float64 numpy evaluation of camera plans and volume resampling.

This is the reference the OpenCL path is held against: dense 1-D transport
matrices per slice/lenslet and axis, applied with einsum.  It is meant for
small problems and tests, not speed.
"""
from __future__ import annotations

import numpy as np

from .cameras import CameraPlan
from .rotation import Resampling, Shear


# -- volume resampling ---------------------------------------------------------

def shear_forward(sh: Shear, x: np.ndarray) -> np.ndarray:
    xm = np.moveaxis(x, sh.axis, -1)
    y = np.einsum("abij,abj->abi", sh.matrices(), xm)
    return np.moveaxis(y, -1, sh.axis)


def shear_adjoint(sh: Shear, y: np.ndarray) -> np.ndarray:
    ym = np.moveaxis(y, sh.axis, -1)
    x = np.einsum("abij,abi->abj", sh.matrices(), ym)
    return np.moveaxis(x, -1, sh.axis)


def resample_forward(rs: Resampling, x: np.ndarray) -> np.ndarray:
    y = np.ascontiguousarray(rs.permute(np.asarray(x, dtype=float)))
    for sh in rs.shears:
        y = shear_forward(sh, y)
    return y


def resample_adjoint(rs: Resampling, y: np.ndarray) -> np.ndarray:
    x = np.asarray(y, dtype=float)
    for sh in reversed(rs.shears):
        x = shear_adjoint(sh, x)
    return np.ascontiguousarray(rs.unpermute(x))


# -- cameras -------------------------------------------------------------------
# Internal detector/array arrays are indexed [s, t]; images are (rows, cols) with
# rows running along -t (README, "Conventions").

def to_image(internal: np.ndarray) -> np.ndarray:
    return internal.T[::-1, :]


def from_image(image: np.ndarray) -> np.ndarray:
    return image[::-1, :].T


def _slices_forward(plan: CameraPlan, xr: np.ndarray, merged: bool, w: np.ndarray) -> np.ndarray:
    """Sum over slices of the per-cell transports; ``merged`` sums the cells with their
    weights ``w`` (single lens), else returns every cell: (n_ks, n_kt, n_s, n_t)."""
    dz = plan.slice_thickness
    out = None
    for sp in plan.slices:
        Bs, Bt = sp.s.matrices(), sp.t.matrices()
        T = np.einsum("kij,sj->kis", Bt, xr[:, :, sp.index] * dz)      # [kt, it, js]
        if merged:
            U = np.einsum("ab,bij->aij", w, T)                           # [ks, it, js]
            contrib = np.einsum("kis,kts->it", Bs, U)                    # [is, it]
        else:
            contrib = np.einsum("ais,bts->abit", Bs, T)                  # [ks, kt, is, it]
        out = contrib if out is None else out + contrib
    if not merged:
        out *= w[:, :, None, None]
    return out


def _slices_adjoint(plan: CameraPlan, g: np.ndarray, merged: bool, shape, w: np.ndarray) -> np.ndarray:
    dz = plan.slice_thickness
    xr = np.zeros(shape)
    if not merged:
        g = g * w[:, :, None, None]
    for sp in plan.slices:
        Bs, Bt = sp.s.matrices(), sp.t.matrices()
        if merged:
            U = np.einsum("kis,it->kts", Bs, g)
            T = np.einsum("ab,aij->bij", w, U)
        else:
            T = np.einsum("ais,abit->bts", Bs, g)
        xr[:, :, sp.index] = dz * np.einsum("kij,kis->sj", Bt, T)
    return xr


def camera_forward(plan: CameraPlan, xr: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """``weights``: the aperture weights, optionally zeroed outside a subset of cells."""
    cam = plan.camera
    w = plan.weights if weights is None else weights
    if cam.kind == "single_lens":
        return to_image(_slices_forward(plan, xr, True, w))
    fa = _slices_forward(plan, xr, False, w) * plan.array_norm   # [ks, kt, as, at]
    det = np.zeros(cam.pixels)
    for lp in plan.lenslets:
        patch = fa[:, :, lp.src_s, lp.src_t] * lp.mask
        Bs, Bt = lp.s.matrices(), lp.t.matrices()
        T = np.einsum("bij,abkj->abki", Bt, patch)          # [ks, kt, js, it]
        det[lp.dst_s, lp.dst_t] += np.einsum("aij,abjk->ik", Bs, T)
    return to_image(det)


def camera_adjoint(plan: CameraPlan, image: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    cam = plan.camera
    w = plan.weights if weights is None else weights
    shape = tuple(g.n for g in plan.volume_grid)
    g = from_image(np.asarray(image, dtype=float))
    if cam.kind == "single_lens":
        return _slices_adjoint(plan, g, True, shape, w)
    ks, kt = plan.weights.shape
    fa = np.zeros((ks, kt, plan.array_grids[0].n, plan.array_grids[1].n))
    for lp in plan.lenslets:
        Bs, Bt = lp.s.matrices(), lp.t.matrices()
        T = np.einsum("aij,ik->ajk", Bs, g[lp.dst_s, lp.dst_t])       # [ks, js, it]
        patch = np.einsum("bij,aki->abkj", Bt, T)                      # [ks, kt, js, jt]
        fa[:, :, lp.src_s, lp.src_t] += patch * lp.mask
    return _slices_adjoint(plan, fa * plan.array_norm, False, shape, w)


# -- explicit sparse matrices (the CSR baseline of the benchmark) ----------------

def _sparse(m: np.ndarray):
    import scipy.sparse as sp
    return sp.csr_matrix(np.where(np.abs(m) > 0, m, 0.0))


def resample_matrix(rs: Resampling):
    """CSR of world volume (C order) → camera-frame volume (C order)."""
    import scipy.sparse as sp
    world_shape = rs.world_shape
    idx = np.arange(int(np.prod(world_shape))).reshape(world_shape)
    fine = np.ascontiguousarray(rs.permute(idx))
    cols = fine.ravel()
    M = sp.csr_matrix((np.ones(cols.size), (np.arange(cols.size), cols)), shape=(cols.size, idx.size))
    cur = fine.shape
    for sh in rs.shears:
        E = sh.matrices()                     # (n_o1, n_o2, n_out, n_in)
        out_shape = tuple(g.n for g in sh.out_grid)
        out_idx = np.moveaxis(np.arange(int(np.prod(out_shape))).reshape(out_shape), sh.axis, -1)
        in_idx = np.moveaxis(np.arange(int(np.prod(cur))).reshape(cur), sh.axis, -1)
        a, b, i, j = np.nonzero(E)
        S = sp.csr_matrix((E[a, b, i, j], (out_idx[a, b, i], in_idx[a, b, j])),
                          shape=(int(np.prod(out_shape)), int(np.prod(cur))))
        M = S @ M
        cur = out_shape
    return M.tocsr()


def camera_matrix(plan: CameraPlan):
    """CSR of camera-frame volume (C order) → image (C order, rows × cols)."""
    import scipy.sparse as sp
    cam = plan.camera
    vs, vt, vz = (g.n for g in plan.volume_grid)
    n_vol = vs * vt * vz
    w = plan.weights
    dz = plan.slice_thickness

    def slice_columns(k):
        return np.arange(vs * vt) * vz + k

    def place(block, k):
        P = sp.csr_matrix((np.ones(vs * vt), (np.arange(vs * vt), slice_columns(k))), shape=(vs * vt, n_vol))
        return block @ P

    cells = [(a, b) for a in range(w.shape[0]) for b in range(w.shape[1]) if w[a, b] > 0]
    if cam.kind == "single_lens":
        ns, nt = cam.pixels
        A = sp.csr_matrix((ns * nt, n_vol))
        for sp_ in plan.slices:
            Bs, Bt = sp_.s.matrices(), sp_.t.matrices()
            blk = sum(w[a, b] * sp.kron(_sparse(Bs[a]), _sparse(Bt[b]), format="csr") for a, b in cells)
            A = A + dz * place(blk, sp_.index)
    else:
        ns, nt = cam.pixels
        gas, gat = plan.array_grids
        n_arr = gas.n * gat.n
        arr_idx = np.arange(n_arr).reshape(gas.n, gat.n)
        det_idx = np.arange(ns * nt).reshape(ns, nt)
        A = sp.csr_matrix((ns * nt, n_vol))
        # the 1-D footprints once, not once per cell
        slice_mats = [(sp_.index, sp_.s.matrices(), sp_.t.matrices()) for sp_ in plan.slices]
        lens_mats = [(lp.s.matrices(), lp.t.matrices()) for lp in plan.lenslets]
        for a, b in cells:
            first = sp.csr_matrix((n_arr, n_vol))
            for index, Bs, Bt in slice_mats:
                first = first + dz * place(sp.kron(_sparse(Bs[a]), _sparse(Bt[b]), format="csr"), index)
            rows, cols, vals = [], [], []
            for lp, (Ls, Lt) in zip(plan.lenslets, lens_mats):
                blk = sp.kron(_sparse(Ls[a]), _sparse(Lt[b]), format="coo")
                src = arr_idx[lp.src_s, lp.src_t].ravel()
                dst = det_idx[lp.dst_s, lp.dst_t].ravel()
                mask = lp.mask.ravel()
                rows.append(dst[blk.row]); cols.append(src[blk.col]); vals.append(blk.data * mask[blk.col])
            second = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                   shape=(ns * nt, n_arr))
            A = A + (w[a, b] * plan.array_norm) * (second @ first)
    # internal [is, it] rows → image rows (r = nt-1-it, c = is)
    ns, nt = cam.pixels
    r = np.arange(ns * nt)
    is_, it = r // nt, r % nt
    img_row = (nt - 1 - it) * ns + is_
    Pr = sp.csr_matrix((np.ones(r.size), (img_row, r)), shape=(r.size, r.size))
    return (Pr @ A).tocsr()
