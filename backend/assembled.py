"""The assembled operator: a camera's system matrix built in seconds, cached on disk.

``assemble(model, cells)`` builds the sparse matrix (rows: image pixels, columns: world
voxels, both in C order) of a ``SystemModel`` from the same plan and footprint tables as
the matrix-free stages, by vectorized numpy: a camera is the composition of its stages
(``Camera.stages``) and ``STAGES`` makes each of them as a matrix builder.

* Volume resampling: the quarter turn with the voxel split is a column map; each shear's
  band (``Shear.band``) is one CSR; they are multiplied (scipy ``@``).
* Slice transport to the image (single lens): per slice, each voxel column's support is
  the union over cells of its 1-D footprints, and its entries are ``B_sᵀ W B_t`` (the
  aperture weights mix the cells exactly as the matrix-free path merges them), one batched
  matrix product for all slices at once.
* Lenslets after the slice transport (plenoptic): the per-cell array-plane light field is
  never formed.  For each lenslet μ and slice k the block from the voxels that reach the
  lenslet's patch to its detector patch is

      A_μk[(d_s, j_s), (d_t, j_t)] = Σ_{a, p_s, b, p_t} E_s[(d_s, j_s), (a, p_s)] · c_ab m_μ[p_s, p_t] · E_t[(d_t, j_t), (b, p_t)]

  with ``E_s = L_{μ,a}[d_s, p_s] B_{k,a}[p_s, j_s]`` (lenslet band times slice band, one
  axis at a time) and ``c_ab`` the cell weights: dense products of a few dozen rows,
  batched over lenslets and slices, so the sum over cells costs BLAS time.
* Image layout: a row permutation.

Values are computed in float64 and stored as float32 (``dtype``), indices int32.  The
matrix is exact: the tests hold it against the matrix-free operator (forward and adjoint,
every camera kind, basis and subset of cells) to float32 rounding.

``AssemblyCache`` keeps each matrix on disk under a fingerprint of everything it depends
on (the camera's scene entries, the grid, the cells, the format version), written
atomically; ``assembled_matrix`` is the one call that loads or builds and stores.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cameras import CameraPlan
from .rotation import Resampling
from .transport import _entries

#: bump when the matrix layout or the assembly changes: every cached matrix is rebuilt
FORMAT_VERSION = 1
#: lenslets per batch of the plenoptic product (bounds the dense temporaries to ~100 MB)
LENSLET_BATCH_FLOATS = 12_000_000


def _sparse():
    import scipy.sparse as sp
    return sp


# -- 1-D footprints, stacked ----------------------------------------------------------

def _stacked(transports, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    """Dense entries of several ``Transport1D`` (same cell count), zero-padded to a common
    (rows, cols): (n, n_cells, rows, cols) float64.  Transports that share α, width, height,
    scale and pitches (lenslets of one focal length) are evaluated in one broadcast."""
    n_rows = rows or max(t.dst.n for t in transports)
    n_cols = cols or max(t.src.n for t in transports)
    n_cells = len(transports[0].offsets)
    out = np.zeros((len(transports), n_cells, n_rows, n_cols))
    groups: dict = {}
    for i, t in enumerate(transports):
        key = (t.alpha, t.width, t.height, t.scale, t.src.pitch, t.dst.pitch)
        groups.setdefault(key, []).append(i)
    for (alpha, width, height, scale, sp_, dp), idx in groups.items():
        tr = [transports[i] for i in idx]
        src = np.array([t.src.first for t in tr])[:, None] + np.arange(n_cols) * sp_      # (g, cols)
        dst = np.array([t.dst.first for t in tr])[:, None] + np.arange(n_rows) * dp       # (g, rows)
        off = np.stack([t.offsets for t in tr])                                          # (g, cells)
        E = _entries(alpha, off[:, :, None, None], src[:, None, None, :], dst[:, None, :, None],
                     sp_, dp, width, height, scale)
        valid = (np.arange(n_rows)[None, :, None] < np.array([t.dst.n for t in tr])[:, None, None]) & \
                (np.arange(n_cols)[None, None, :] < np.array([t.src.n for t in tr])[:, None, None])
        out[idx] = np.where(valid[:, None], E, 0.0)
    return out


def _column_support(B: np.ndarray):
    """For dense (…, cells, rows, cols): per column the first row with a non-zero entry in
    any cell and the width covering every column's rows: (lo (…, cols), width)."""
    nz = np.any(B != 0, axis=-3)                               # (…, rows, cols)
    anyc = nz.any(axis=-2)
    rows = nz.shape[-2]
    lo = np.where(anyc, np.argmax(nz, axis=-2), 0)
    hi = np.where(anyc, rows - 1 - np.argmax(nz[..., ::-1, :], axis=-2), -1)
    width = int(max(1, (hi - lo + 1).max()))
    return lo, width


def _gather_columns(B: np.ndarray, lo: np.ndarray, width: int) -> np.ndarray:
    """(n, cells, rows, cols) → (n, cols, width, cells): the entries of rows lo..lo+width-1 of
    each column (zero beyond the grid)."""
    n, cells, rows, cols = B.shape
    r = lo[:, :, None] + np.arange(width)                      # (n, cols, width)
    ok = r < rows
    r = np.minimum(r, rows - 1)
    k = np.arange(n)[:, None, None, None]
    c = np.arange(cols)[None, :, None, None]
    a = np.arange(cells)[None, None, None, :]
    G = B[k, a, r[..., None], c]                               # (n, cols, width, cells)
    return np.where(ok[..., None], G, 0.0)


# -- the stages as matrix builders -----------------------------------------------------

class _Stage:
    """A stage of ``Camera.stages`` made by ``STAGES``: its shapes and its matrix."""
    weights: np.ndarray | None = None

    def matrix(self, weights=None):
        raise NotImplementedError


class ResamplingMatrix(_Stage):
    def __init__(self, rs: Resampling):
        self.rs = rs
        self.domain_shape = tuple(rs.world_shape)
        self.range_shape = tuple(g.n for g in rs.out_grid)

    def matrix(self, weights=None):
        return resampling_matrix(self.rs)


def resampling_matrix(rs: Resampling):
    """CSR of world volume (C order) → camera-frame volume (C order), from the shear bands."""
    sp = _sparse()
    world = np.arange(int(np.prod(rs.world_shape))).reshape(rs.world_shape)
    fine = np.ascontiguousarray(rs.permute(world)).ravel()      # world voxel of each split voxel
    M = sp.csr_matrix((np.ones(fine.size), (np.arange(fine.size), fine)), shape=(fine.size, world.size))
    for sh in rs.shears:
        start, C, taps = sh.band()
        in_shape = tuple(g.n for g in sh.in_grid)
        out_shape = tuple(g.n for g in sh.out_grid)
        out_idx = np.moveaxis(np.arange(int(np.prod(out_shape))).reshape(out_shape), sh.axis, -1)
        in_idx = np.moveaxis(np.arange(int(np.prod(in_shape))).reshape(in_shape), sh.axis, -1)
        j = start[..., None] + np.arange(C.shape[-1])           # (o1, o2, n_out, taps)
        ok = (j < in_shape[sh.axis]) & (C != 0)
        o1, o2 = np.meshgrid(np.arange(out_idx.shape[0]), np.arange(out_idx.shape[1]), indexing="ij")
        cols = in_idx[o1[..., None, None], o2[..., None, None], np.minimum(j, in_shape[sh.axis] - 1)]
        rows = np.broadcast_to(out_idx[..., None], j.shape)
        S = sp.csr_matrix((C[ok], (rows[ok], cols[ok])), shape=(out_idx.size, in_idx.size))
        M = S @ M
    return M.tocsr()


class _SliceStage(_Stage):
    def __init__(self, plan: CameraPlan, weights=None):
        self.plan = plan
        self.weights = np.asarray(plan.weights if weights is None else weights, float)
        self.domain_shape = plan.volume_shape

    def with_weights(self, weights):
        return type(self)(self.plan, weights)


class SlicesToImageMatrix(_SliceStage):
    """Camera-frame volume → image plane [s, t], cells mixed by the aperture weights."""

    def __init__(self, plan, weights=None):
        super().__init__(plan, weights)
        self.range_shape = plan.image_plane_shape

    def matrix(self, weights=None):
        sp = _sparse()
        plan = self.plan
        w = self.weights if weights is None else np.asarray(weights, float)
        vs, vt, vz = plan.volume_shape
        ns, nt = self.range_shape
        idx = np.array([s.index for s in plan.slices])
        Bs = _stacked([s.s for s in plan.slices])               # (nz, ks, ns, vs)
        Bt = _stacked([s.t for s in plan.slices])               # (nz, kt, nt, vt)
        los, ws_ = _column_support(Bs)
        lot, wt_ = _column_support(Bt)
        Gs = _gather_columns(Bs, los, ws_)                      # (nz, vs, ws, ks)
        Gt = _gather_columns(Bt, lot, wt_)                      # (nz, vt, wt, kt)
        nz = len(idx)
        left = (Gs.reshape(nz, vs * ws_, -1) @ (w * plan.slice_thickness))     # (nz, vs·ws, kt)
        V = left @ Gt.reshape(nz, vt * wt_, -1).transpose(0, 2, 1)           # (nz, vs·ws, vt·wt)
        V = V.reshape(nz, vs, ws_, vt, wt_)
        k, js, i, jt, i2 = np.nonzero(V)
        rows = (los[k, js] + i) * nt + (lot[k, jt] + i2)
        cols = (js * vt + jt) * vz + idx[k]
        return sp.csr_matrix((V[k, js, i, jt, i2], (rows, cols)), shape=(ns * nt, vs * vt * vz))


class SlicesToLightFieldMatrix(_SliceStage):
    """Camera-frame volume → the light field at the array plane; only ever assembled
    together with the lenslet stage that follows it (``LensletsMatrix.matrix_after``)."""

    def __init__(self, plan, weights=None):
        super().__init__(plan, weights)
        self.range_shape = plan.light_field_shape


class LensletsMatrix(_Stage):
    """Array-plane light field → detector, multiplied with the slice transport before it."""

    def __init__(self, plan: CameraPlan):
        self.plan = plan
        self.domain_shape = plan.light_field_shape
        self.range_shape = plan.detector_shape

    def matrix_after(self, light_field: SlicesToLightFieldMatrix):
        sp = _sparse()
        plan = self.plan
        lens = plan.lenslets
        vs, vt, vz = plan.volume_shape
        ns, nt = plan.detector_shape
        nas, nat = plan.array_grids[0].n, plan.array_grids[1].n
        c = light_field.weights * plan.array_norm * plan.slice_thickness       # (ks, kt)
        nks, nkt = c.shape
        idx = np.array([s.index for s in plan.slices])
        Bs = _stacked([s.s for s in plan.slices])               # (nz, ks, nas, vs)
        Bt = _stacked([s.t for s in plan.slices])               # (nz, kt, nat, vt)
        PS = max(l.src_s.stop - l.src_s.start for l in lens)
        PT = max(l.src_t.stop - l.src_t.start for l in lens)
        DS = max(l.dst_s.stop - l.dst_s.start for l in lens)
        DT = max(l.dst_t.stop - l.dst_t.start for l in lens)
        Ls = _stacked([l.s for l in lens], DS, PS)              # (μ, ks, DS, PS)
        Lt = _stacked([l.t for l in lens], DT, PT)              # (μ, kt, DT, PT)
        mask = np.zeros((len(lens), PS, PT))
        for m, l in enumerate(lens):
            mask[m, :l.mask.shape[0], :l.mask.shape[1]] = l.mask
        s0 = np.array([l.src_s.start for l in lens])
        t0 = np.array([l.src_t.start for l in lens])
        d0s = np.array([l.dst_s.start for l in lens])
        d0t = np.array([l.dst_t.start for l in lens])
        # the voxel columns whose footprint (any cell) reaches each lenslet's patch, per slice
        j0s, js_n = _patch_columns(Bs, s0, PS)                   # (μ, nz)
        j0t, jt_n = _patch_columns(Bt, t0, PT)
        JS, JT = max(int(js_n.max()), 1), max(int(jt_n.max()), 1)
        nzs = len(idx)
        per_lenslet = nzs * (DS * JS * nks * PS + DT * JT * nkt * PT + DS * JS * DT * JT)
        batch = max(1, LENSLET_BATCH_FLOATS // max(per_lenslet, 1))
        parts = []
        for m0 in range(0, len(lens), batch):
            sl = slice(m0, min(m0 + batch, len(lens)))
            Es = _lenslet_side(Ls[sl], Bs, s0[sl], j0s[sl], js_n[sl], PS, JS)   # (μ, nz, DS·JS, ks·PS)
            Et = _lenslet_side(Lt[sl], Bt, t0[sl], j0t[sl], jt_n[sl], PT, JT)   # (μ, nz, DT·JT, kt·PT)
            mu, n_z = Et.shape[:2]
            # Σ_b c_ab E_t[…, b, p_t], then Σ_pt m[p_s, p_t] (…): E_t becomes (…, a, p_s)
            Et = (c @ Et.reshape(mu, n_z, DT * JT, nkt, PT))
            Et = Et @ mask[sl, None, None].transpose(0, 1, 2, 4, 3)
            blocks = Es @ Et.reshape(mu, n_z, DT * JT, nks * PS).transpose(0, 1, 3, 2)
            blocks = blocks.reshape(mu, n_z, DS, JS, DT, JT)
            m, k, ds, js, dt, jt = np.nonzero(blocks)
            g = m + m0
            rows = (d0s[g] + ds) * nt + (d0t[g] + dt)
            cols = ((j0s[g, k] + js) * vt + (j0t[g, k] + jt)) * vz + idx[k]
            parts.append((blocks[m, k, ds, js, dt, jt], rows.astype(np.int64), cols.astype(np.int64)))
        vals = np.concatenate([p[0] for p in parts])
        rows = np.concatenate([p[1] for p in parts])
        cols = np.concatenate([p[2] for p in parts])
        A = sp.csr_matrix((vals, (rows, cols)), shape=(ns * nt, vs * vt * vz))
        A.sum_duplicates()           # neighbouring lenslets' detector patches overlap
        return A


def _patch_columns(B: np.ndarray, start: np.ndarray, width: int):
    """Per lenslet and slice, the first voxel column whose footprint (any cell) meets the
    rows start..start+width-1 of ``B`` (nz, cells, rows, cols), and how many do."""
    nz_rows = np.any(B != 0, axis=1)                          # (nz, rows, cols)
    n_rows, cols = nz_rows.shape[1:]
    has = nz_rows.any(axis=2)
    first = np.where(has, np.argmax(nz_rows, axis=2), cols)   # (nz, rows)
    last = np.where(has, cols - 1 - np.argmax(nz_rows[:, :, ::-1], axis=2), -1)
    r = start[:, None] + np.arange(width)                     # (μ, width)
    ok = r < n_rows
    r = np.minimum(r, n_rows - 1)
    f = np.where(ok[:, None, :], first[:, r].transpose(1, 0, 2), cols).min(axis=2)   # (μ, nz)
    la = np.where(ok[:, None, :], last[:, r].transpose(1, 0, 2), -1).max(axis=2)
    n = np.maximum(la - f + 1, 0)
    return np.where(n > 0, f, 0), n


def _lenslet_side(L, B, start, j0, jn, P, J):
    """E[μ, k, (d, j), (a, p)] = L[μ, a, d, p] · B[k, a, start_μ + p, j0_μk + j] (0 beyond the
    patch, the grid or the ``jn`` columns that reach it)."""
    mu, cells, D, _ = L.shape
    nz, _, rows, cols = B.shape
    r = start[:, None] + np.arange(P)                         # (μ, P)
    r_ok = r < rows
    r = np.minimum(r, rows - 1)
    j = j0[:, :, None] + np.arange(J)                         # (μ, nz, J)
    j_ok = (np.arange(J)[None, None, :] < jn[:, :, None]) & (j < cols)
    j = np.minimum(j, cols - 1)
    k = np.arange(nz)[None, :, None, None, None]
    a = np.arange(cells)[None, None, None, :, None]
    G = B[k, a, r[:, None, None, None, :], j[:, :, :, None, None]]     # (μ, nz, J, cells, P)
    G = np.where(r_ok[:, None, None, None, :] & j_ok[..., None, None], G, 0.0)
    E = L.transpose(0, 2, 1, 3)[:, None, :, None, :, :] * G[:, :, None, :, :, :]   # (μ, nz, D, J, cells, P)
    return E.reshape(mu, nz, D * J, cells * P)


class ImageLayoutMatrix(_Stage):
    """Internal detector [s, t] → upright image (rows along +t, columns along -s)."""

    def __init__(self, plan: CameraPlan):
        self.domain_shape = plan.detector_shape
        self.range_shape = (self.domain_shape[1], self.domain_shape[0])

    def row_order(self) -> np.ndarray:
        """Internal index of each image pixel (C order): ``image[r, c] = internal[ns-1-c, r]``."""
        ns, nt = self.domain_shape
        r, c = np.meshgrid(np.arange(nt), np.arange(ns), indexing="ij")
        return ((ns - 1 - c) * nt + r).ravel()

    def matrix(self, weights=None):
        sp = _sparse()
        order = self.row_order()
        return sp.csr_matrix((np.ones(order.size), (np.arange(order.size), order)), shape=(order.size,) * 2)


class AssemblyStages:
    """The stage factory of ``Camera.stages`` whose stages are matrix builders."""
    resampling = ResamplingMatrix
    slices_to_image = SlicesToImageMatrix
    slices_to_light_field = SlicesToLightFieldMatrix
    lenslets = LensletsMatrix
    image_layout = ImageLayoutMatrix


STAGES = AssemblyStages()


def assemble(model, cells=None, dtype=np.float32):
    """The CSR matrix of ``model`` (a ``SystemModel``, either back-end) over ``cells`` (a
    boolean mask of ``model.angular_shape``; None: all): rows are image pixels, columns
    world voxels, both in C order; ``dtype`` values, int32 indices, sorted."""
    weights = model.subset_weights(cells)
    ops = model.camera.stages(model.plan, STAGES)
    ops = [op.with_weights(weights) if hasattr(op, "with_weights") else op for op in ops]
    M = None
    i = 0
    layout = None
    while i < len(ops):
        op = ops[i]
        if isinstance(op, ImageLayoutMatrix) and M is None:
            layout, i = op, i + 1                                 # a row permutation, applied last
            continue
        if i + 1 < len(ops) and hasattr(op, "matrix_after"):
            block, i = op.matrix_after(ops[i + 1]), i + 2
        else:
            block, i = op.matrix(), i + 1
        M = block if M is None else M @ block
    assert M is not None, "a camera has at least one stage besides its layout"
    rs = model.resampling
    if rs.is_permutation:           # a quarter turn: the columns are renumbered, nothing summed
        world = np.arange(int(np.prod(rs.world_shape))).reshape(rs.world_shape)
        to_world = np.ascontiguousarray(rs.permute(world)).ravel()
        M = M.tocsr()
        M = _sparse().csr_matrix((M.data, to_world[M.indices], M.indptr), shape=(M.shape[0], world.size))
    else:
        M = M @ resampling_matrix(rs)
    M = M.tocsr()
    if layout is not None:
        M = M[layout.row_order()]
    return _compact(M, dtype)


def _compact(M, dtype):
    """Sorted CSR with ``dtype`` values and int32 indices."""
    sp = _sparse()
    M = M.tocsr()
    M.sum_duplicates()
    M.sort_indices()
    out = sp.csr_matrix((M.data.astype(dtype), M.indices.astype(np.int32), M.indptr.astype(np.int32)),
                        shape=M.shape)
    out.has_sorted_indices = True
    return out
