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


# -- 1-D footprints -------------------------------------------------------------------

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


@dataclass
class ColumnBands:
    """The 1-D transports of every slice by source column: source ``j`` of slice ``k``
    reaches targets ``lo[k, j] + i`` (i < width) with ``entries[k, a, j, i]`` in cell ``a``
    (zero beyond the grid): the union over cells of each column's footprint, from the same
    formula as the bands (``transport.footprint_band`` with ``transpose``)."""
    lo: np.ndarray              # (nz, n_src) int64
    entries: np.ndarray         # (nz, cells, n_src, width) float64
    n_dst: int

    @property
    def width(self) -> int:
        return self.entries.shape[-1]

    @staticmethod
    def of(transports) -> ColumnBands:
        los, his = [], []
        for t in transports:
            centre = t.alpha * t.src.centers[None, :] + t.offsets[:, None]        # (cells, n_src)
            reach = t.reach()
            los.append(np.floor((centre.min(axis=0) - reach - t.dst.first) / t.dst.pitch))
            his.append(np.ceil((centre.max(axis=0) + reach - t.dst.first) / t.dst.pitch))
        n_dst = transports[0].dst.n
        lo = np.clip(np.array(los), 0, n_dst - 1).astype(np.int64)
        hi = np.clip(np.array(his), -1, n_dst - 1).astype(np.int64)
        width = int(max(1, (hi - lo + 1).max()))
        E = np.zeros((len(transports), len(transports[0].offsets), transports[0].src.n, width))
        for k, t in enumerate(transports):
            rows = lo[k][:, None] + np.arange(width)                             # (n_src, width)
            e = _entries(t.alpha, t.offsets[:, None, None], t.src.centers[None, :, None],
                         t.dst.first + rows[None] * t.dst.pitch, t.src.pitch, t.dst.pitch,
                         t.width, t.height, t.scale)
            E[k] = np.where((rows <= hi[k][:, None])[None], e, 0.0)
        return ColumnBands(lo, E, n_dst)

    def row_columns(self):
        """Per slice and target row, the first and last source column with a non-zero entry
        in any cell: (first (nz, n_dst), last), first > last where none."""
        nz, _, n_src, width = self.entries.shape
        hit = np.any(self.entries != 0, axis=1)                                   # (nz, n_src, width)
        k, j, i = np.nonzero(hit)
        r = self.lo[k, j] + i
        first = np.full((nz, self.n_dst), n_src, np.int64)
        last = np.full((nz, self.n_dst), -1, np.int64)
        np.minimum.at(first, (k, r), j)
        np.maximum.at(last, (k, r), j)
        return first, last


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
        plan = self.plan
        w = self.weights if weights is None else np.asarray(weights, float)
        vs, vt, vz = plan.volume_shape
        ns, nt = self.range_shape
        idx = np.array([s.index for s in plan.slices])
        Bs = ColumnBands.of([s.s for s in plan.slices])           # entries (nz, ks, vs, ws)
        Bt = ColumnBands.of([s.t for s in plan.slices])
        nz, ws_, wt_ = len(idx), Bs.width, Bt.width
        # entry (i, i2) of voxel column (js, jt): Σ_ab Bs[a, js, i] w_ab Bt[b, jt, i2]
        Gs = Bs.entries.transpose(0, 2, 3, 1).reshape(nz, vs * ws_, -1)
        Gt = Bt.entries.transpose(0, 1, 2, 3).reshape(nz, -1, vt * wt_)
        V = (Gs @ (w * plan.slice_thickness)) @ Gt                        # (nz, vs·ws, vt·wt)
        # each entry's row and column: a part per (slice, voxel row) plus a part per place in the block
        js, i = np.divmod(np.arange(vs * ws_), ws_)
        jt, i2 = np.divmod(np.arange(vt * wt_), wt_)
        row_s = (Bs.lo[:, js] + i) * nt                                    # (nz, vs·ws)
        col_s = js * vt * vz + idx[:, None]
        row_t = Bt.lo[:, jt] + i2                                          # (nz, vt·wt)
        col_t = jt * vz
        keep = V != 0
        rows = (row_s[:, :, None] + row_t[:, None, :])[keep]
        cols = (col_s[:, :, None] + col_t[None, None, :])[keep]
        return _csr(V[keep], rows, cols, (ns * nt, vs * vt * vz))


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

    def matrix_after(self, light_field: SlicesToLightFieldMatrix, dtype=np.float32):
        """``dtype``: of the dense block products (float32 to float32 rounding, float64 exact)."""
        plan = self.plan
        lens = plan.lenslets
        vs, vt, vz = plan.volume_shape
        ns, nt = plan.detector_shape
        c = (light_field.weights * plan.array_norm * plan.slice_thickness).astype(dtype)   # (ks, kt)
        nks, nkt = c.shape
        idx = np.array([s.index for s in plan.slices])
        Bs = ColumnBands.of([s.s for s in plan.slices])           # array plane ← voxel columns
        Bt = ColumnBands.of([s.t for s in plan.slices])
        PS = max(l.src_s.stop - l.src_s.start for l in lens)
        PT = max(l.src_t.stop - l.src_t.start for l in lens)
        DS = max(l.dst_s.stop - l.dst_s.start for l in lens)
        DT = max(l.dst_t.stop - l.dst_t.start for l in lens)
        Ls = _stacked([l.s for l in lens], DS, PS).astype(dtype)    # (μ, ks, DS, PS)
        Lt = _stacked([l.t for l in lens], DT, PT).astype(dtype)    # (μ, kt, DT, PT)
        mask = np.zeros((len(lens), PS, PT), dtype)
        for m, l in enumerate(lens):
            mask[m, :l.mask.shape[0], :l.mask.shape[1]] = l.mask
        s0 = np.array([l.src_s.start for l in lens])
        t0 = np.array([l.src_t.start for l in lens])
        d0s = np.array([l.dst_s.start for l in lens])
        d0t = np.array([l.dst_t.start for l in lens])
        # the voxel columns whose footprint (any cell) meets each lenslet's patch, per slice
        j0s, js_n = _patch_columns(Bs, s0, PS)                   # (μ, nz)
        j0t, jt_n = _patch_columns(Bt, t0, PT)
        JS, JT = max(int(js_n.max()), 1), max(int(jt_n.max()), 1)
        nzs = len(idx)
        F = nzs * DT * JT                                        # columns of the t side per lenslet
        per_lenslet = nzs * DS * JS * nks * PS + 3 * nkt * PT * F + nzs * DS * JS * DT * JT
        batch = max(1, LENSLET_BATCH_FLOATS // max(per_lenslet, 1))
        # an entry (d_s, j_s, d_t, j_t) of block (μ, k): its detector pixel and voxel
        ds, js, dt, jt = (a.ravel() for a in np.meshgrid(np.arange(DS), np.arange(JS), np.arange(DT),
                                                          np.arange(JT), indexing="ij"))
        det_rel = (ds * nt + dt).reshape(DS * JS, DT * JT).astype(np.int32)
        vox_rel = ((js * vt + jt) * vz).reshape(DS * JS, DT * JT).astype(np.int32)
        det_base = (d0s * nt + d0t).astype(np.int32)
        vox_base = ((j0s * vt + j0t) * vz + idx[None, :]).astype(np.int32)
        vals, rows, cols = [], [], []
        for m0 in range(0, len(lens), batch):
            sl = slice(m0, min(m0 + batch, len(lens)))
            mu = sl.stop - sl.start
            Gs = _patch_entries(Bs, s0[sl], j0s[sl], js_n[sl], PS, JS, dtype)           # (μ, nz, JS, ks, PS)
            Gt = _patch_entries(Bt, t0[sl], j0t[sl], jt_n[sl], PT, JT, dtype)           # (μ, nz, JT, kt, PT)
            # t side, Z[μ, (b, p_t), (k, d_t, j_t)] = L_t[μ, b, d_t, p_t] G_t[μ, k, j_t, b, p_t]
            Z = Lt.transpose(0, 1, 3, 2)[sl, :, :, None, :, None] * \
                Gt.transpose(0, 3, 4, 1, 2)[:, :, :, :, None, :]                 # (μ, kt, PT, nz, DT, JT)
            Z = c @ Z.reshape(mu, nkt, PT * F)                                   # Σ_b c_ab: (μ, ks, PT·F)
            R = mask[sl, None] @ Z.reshape(mu, nks, PT, F)                       # Σ_pt m: (μ, ks, PS, F)
            R = R.reshape(mu, nks * PS, nzs, DT * JT).transpose(0, 2, 1, 3)      # (μ, nz, ks·PS, DT·JT)
            # s side, E[μ, k, (d_s, j_s), (a, p_s)] = L_s[μ, a, d_s, p_s] G_s[μ, k, j_s, a, p_s]
            E = Ls.transpose(0, 2, 1, 3)[sl, None, :, None] * Gs[:, :, None]      # (μ, nz, DS, JS, ks, PS)
            blocks = E.reshape(mu, nzs, DS * JS, nks * PS) @ R                   # (μ, nz, DS·JS, DT·JT)
            keep = blocks != 0
            vals.append(blocks[keep])
            rows.append(np.broadcast_to((det_base[sl, None, None] + det_rel)[:, None], keep.shape)[keep])
            cols.append((vox_base[sl, :, None, None] + vox_rel)[keep])
        # neighbouring lenslets' detector patches overlap: the CSR sums their entries
        return _csr(np.concatenate(vals), np.concatenate(rows), np.concatenate(cols), (ns * nt, vs * vt * vz))


def _csr(vals, rows, cols, shape):
    """CSR from triplets (duplicates summed)."""
    sp = _sparse()
    A = sp.coo_matrix((vals, (rows.astype(np.int32), cols.astype(np.int32))),
                      shape=shape).tocsr()
    A.sum_duplicates()
    return A


def _patch_columns(B: ColumnBands, start: np.ndarray, width: int):
    """Per lenslet and slice, the first voxel column whose footprint (any cell) meets the
    target rows start..start+width-1, and how many columns do."""
    first, last = B.row_columns()                             # (nz, rows)
    n_rows = first.shape[1]
    r = start[:, None] + np.arange(width)                     # (μ, width)
    ok = r < n_rows
    r = np.minimum(r, n_rows - 1)
    big = np.iinfo(np.int64).max
    f = np.where(ok[:, None, :], first[:, r].transpose(1, 0, 2), big).min(axis=2)   # (μ, nz)
    la = np.where(ok[:, None, :], last[:, r].transpose(1, 0, 2), -1).max(axis=2)
    n = np.maximum(la - f + 1, 0)
    return np.where(n > 0, f, 0), n


def _patch_entries(B: ColumnBands, start, j0, jn, P, J, dtype):
    """G[μ, k, j, a, p] = entry of target row start_μ + p, source column j0_μk + j, cell a, slice k
    (0 beyond the grid, the band or the ``jn`` columns that reach the patch)."""
    nz, cells, n_src, width = B.entries.shape
    r = start[:, None] + np.arange(P)                          # (μ, P)
    j = j0[:, :, None] + np.arange(J)                          # (μ, nz, J)
    j_ok = (np.arange(J)[None, None, :] < jn[:, :, None]) & (j < n_src)
    j = np.minimum(j, n_src - 1)
    k = np.arange(nz)[None, :, None]
    i = r[:, None, None, :] - B.lo[k, j][..., None]           # (μ, nz, J, P): tap in the column's band
    ok = j_ok[..., None] & (i >= 0) & (i < width)
    i = np.clip(i, 0, width - 1)
    G = B.entries[k[..., None, None], np.arange(cells)[:, None], j[..., None, None], i[:, :, :, None, :]]
    return np.where(ok[:, :, :, None, :], G, 0.0).astype(dtype)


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
            block, i = op.matrix_after(ops[i + 1], dtype), i + 2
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
