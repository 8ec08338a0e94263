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

      A_μk[(d_s, j_s), (d_t, j_t)] = Σ_{a, p_s, b, p_t} E_s[(d_s, j_s), (a, p_s)] · c_ab m_μ[p_s, p_t]
                                                         · E_t[(d_t, j_t), (b, p_t)]

  with ``E_s = L_{μ,a}[d_s, p_s] B_{k,a}[p_s, j_s]`` (lenslet band times slice band, one
  axis at a time) and ``c_ab`` the cell weights: dense products of a few dozen rows,
  batched over lenslets and slices, so the sum over cells costs BLAS time.  Only the rows
  (d_s, j_s) and columns (d_t, j_t) that some cell connects are multiplied (their 0/1
  patterns first); batches of lenslets in the order of their detector rows run on the
  host's threads.
* Image layout: a row permutation, separable (a part per s plus a part per t).
* The CSR: blocks of rows, each put in order by two counting sorts and its duplicates
  summed (``_csr_from_parts``), on the host's threads; no global sort.

Values are computed in float64 and stored as float32 (``dtype``), indices int32.  The
matrix is exact: the tests hold it against the matrix-free operator (forward and adjoint,
every camera kind, basis and subset of cells) to float32 rounding.

``AssemblyCache`` keeps each matrix on disk under a fingerprint of everything it depends
on (the camera's scene entries, the grid, the cells, the format version), written
atomically on a background thread; ``assembled_matrix`` is the one call that loads or builds
and stores.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..cameras import AngularCells, CameraPlan, StageFactory
from ..operators import LinearOperator
from ..rotation import Resampling
from ..transport import _entries

#: bump when the matrix layout or the assembly changes: every cached matrix is rebuilt
FORMAT_VERSION = 3
#: lenslets per batch of the plenoptic product: its dense temporaries (~16 MB each) stay below
#: glibc's 32 MB mmap threshold, so freed memory is reused instead of mapped and touched afresh
LENSLET_BATCH_FLOATS = 4_000_000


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
    """A stage of ``Camera.stages`` made by ``STAGES``: its shapes and its matrix.  ``maps``:
    (row map, column map) applied to the triplets the stage assembles (``assemble`` sets them
    where the stages after and before it are renumberings)."""
    weights: np.ndarray | None = None
    maps: tuple | None = None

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
    for sh, (start, C) in zip(rs.shears, [_shear_band(sh) for sh in rs.shears]):
        in_shape = tuple(g.n for g in sh.in_grid)
        out_shape = tuple(g.n for g in sh.out_grid)
        out_idx = np.moveaxis(np.arange(int(np.prod(out_shape)), dtype=np.int32).reshape(out_shape), sh.axis, -1)
        # source index of tap j of each output: the output's two other coordinates, j along the axis
        in_base = np.moveaxis(np.arange(int(np.prod(in_shape)), dtype=np.int32).reshape(in_shape), sh.axis, -1)[..., 0]
        stride = int(np.prod(in_shape[sh.axis + 1:]))
        j = start[..., None] + np.arange(C.shape[-1], dtype=np.int32)   # (o1, o2, n_out, taps)
        ok = (j < in_shape[sh.axis]) & (C != 0)
        cols = in_base[:, :, None, None] + j * np.int32(stride)
        rows = np.broadcast_to(out_idx[..., None], j.shape)
        S = _canonical_csr(C[ok], rows[ok], cols[ok], (out_idx.size, int(np.prod(in_shape))))
        M = S @ M
    return M.tocsr()


#: entries per piece of a shear's band (its float64 temporaries stay in reused memory)
BAND_PIECE_ENTRIES = 1 << 17


def _shear_band(sh):
    """``Shear.band()`` (start, coeffs) computed in pieces of the first other axis on the
    host's threads: the same elementwise formula, so the same numbers, without the
    gigabyte of float64 temporaries one call over the whole volume makes."""
    from ..transport import band_taps, footprint_band
    alpha, offsets, src, dst, width, height, scale = sh._kernel()
    taps = band_taps(alpha, src, dst, width)
    per_row = int(np.prod(offsets.shape[1:])) * dst.n * taps
    n = max(1, min(offsets.shape[0], offsets.size * dst.n * taps // max(BAND_PIECE_ENTRIES, per_row)))
    pieces = _map_threads(lambda o: footprint_band(alpha, o, src, dst, width, height, scale, taps),
                          np.array_split(offsets, n, axis=0))
    return np.concatenate([p[0] for p in pieces]), np.concatenate([p[1] for p in pieces])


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

    def matrix(self, weights=None, dtype=np.float64):
        """``dtype``: of the dense blocks (float32 to float32 rounding, float64 exact)."""
        plan = self.plan
        w = self.weights if weights is None else np.asarray(weights, float)
        vs, vt, vz = plan.volume_shape
        ns, nt = self.range_shape
        idx = np.array([s.index for s in plan.slices])
        Bs = ColumnBands.of([s.s for s in plan.slices])           # entries (nz, ks, vs, ws)
        Bt = ColumnBands.of([s.t for s in plan.slices])
        nz, ws_, wt_ = len(idx), Bs.width, Bt.width
        row_map, col_map = self.maps or (None, None)
        part_s, part_t = _separable(row_map, ns, nt)
        n_cols = vs * vt * vz if col_map is None else int(col_map.max()) + 1
        W = (w * plan.slice_thickness).astype(dtype)
        js, i = np.divmod(np.arange(vs * ws_), ws_)
        jt, i2 = np.divmod(np.arange(vt * wt_), wt_)

        def slices(k):
            # entry (i, i2) of voxel column (js, jt): Σ_ab Bs[a, js, i] w_ab Bt[b, jt, i2]
            Gs = Bs.entries[k].transpose(0, 2, 3, 1).reshape(k.size, vs * ws_, -1).astype(dtype)
            Gt = Bt.entries[k].reshape(k.size, -1, vt * wt_).astype(dtype)
            V = (Gs @ W) @ Gt                                                   # (nz, vs·ws, vt·wt)
            # each entry's row and column: a part per (slice, voxel row) plus a part per place in the block
            row_s = part_s[np.minimum(Bs.lo[k][:, js] + i, ns - 1)]             # (nz, vs·ws)
            row_t = part_t[np.minimum(Bt.lo[k][:, jt] + i2, nt - 1)]            # (nz, vt·wt)
            col_s = (js * vt * vz + idx[k, None]).astype(np.int32)
            col_t = (jt * vz).astype(np.int32)
            keep = V != 0
            rows = (row_s[:, :, None] + row_t[:, None, :])[keep]
            cols = (col_s[:, :, None] + col_t[None, None, :])[keep]
            return _canonical_csr(V[keep], rows, cols if col_map is None else col_map[cols], (ns * nt, n_cols))

        # slices on the host's threads; their columns are disjoint, so the sum is a merge
        parts = _map_threads(slices, np.array_split(np.arange(nz), min(nz, host_threads())))
        M = parts[0]
        for P in parts[1:]:
            M = M + P
        return M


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
        """``dtype``: of the dense block products (float32 to float32 rounding, float64 exact).
        Batches of lenslets, in the order of their detector rows, on the host's threads."""
        plan = self.plan
        lens = plan.lenslets
        vs, vt, vz = plan.volume_shape
        ns, nt = plan.detector_shape
        c = (np.asarray(light_field.weights) * plan.array_norm * plan.slice_thickness).astype(dtype)   # (ks, kt)
        idx = np.array([s.index for s in plan.slices])
        PS = max(l.src_s.stop - l.src_s.start for l in lens)
        PT = max(l.src_t.stop - l.src_t.start for l in lens)
        DS = max(l.dst_s.stop - l.dst_s.start for l in lens)
        DT = max(l.dst_t.stop - l.dst_t.start for l in lens)
        # the footprint tables of both axes, the slices' (array plane ← voxel columns) and the lenslets'
        Bs, Bt, Ls, Lt = _map_threads(lambda f: f(), [
            lambda: ColumnBands.of([s.s for s in plan.slices]), lambda: ColumnBands.of([s.t for s in plan.slices]),
            lambda: _stacked([l.s for l in lens], DS, PS), lambda: _stacked([l.t for l in lens], DT, PT)])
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
        g = _LensletGeometry(
            c=c, Ls=Ls.astype(dtype).transpose(0, 2, 1, 3),                    # (μ, DS, ks, PS)
            Lt=Lt.astype(dtype).transpose(0, 1, 3, 2),                         # (μ, kt, PT, DT)
            mask=mask, Ts=_PatchTable(Bs, PS, dtype), Tt=_PatchTable(Bt, PT, dtype),
            s0=s0, t0=t0, j0s=j0s, js_n=js_n, j0t=j0t, jt_n=jt_n,
            JS=max(int(js_n.max()), 1), JT=max(int(jt_n.max()), 1), vt=vt, vz=vz,
            d0s=d0s, d0t=d0t,
            vox_base=((j0s * vt + j0t) * vz + idx[None, :]).astype(np.int32), dtype=dtype)
        row_map, col_map = self.maps or (None, None)
        n_rows = ns * nt if row_map is None else row_map.size
        n_cols = vs * vt * vz if col_map is None else int(col_map.max()) + 1
        g.row_s, g.row_t = _separable(row_map, ns, nt)
        # lenslets in the order of their first row, so that a batch's rows are a narrow range
        rows = g.row_s[np.minimum(d0s[:, None] + np.arange(DS), ns - 1)].min(axis=1) + \
            g.row_t[np.minimum(d0t[:, None] + np.arange(DT), nt - 1)].min(axis=1)
        order = np.argsort(rows, kind="stable")

        def part(sl):
            v, r, cc = g.triplets(sl)
            return v, r, (cc if col_map is None else col_map[cc].astype(np.int32))

        parts = _map_threads(part, np.array_split(order, max(1, -(-len(lens) // g.batch))))
        # neighbouring lenslets' detector patches overlap: the CSR sums their entries
        return _csr_from_parts(parts, (n_rows, n_cols), dtype)


@dataclass
class _LensletGeometry:
    """The per-lenslet tables of ``LensletsMatrix.matrix_after`` and the non-zero triplets of a
    batch of lenslets.  Only the (detector pixel, voxel column) pairs that some cell connects
    are multiplied: per lenslet and slice, the rows (d_s, j_s) of the s side and the columns
    (d_t, j_t) of the t side that can be non-zero (from the patterns of the lenslet bands and
    the slice bands), about 40 % of each padded block."""
    c: np.ndarray; Ls: np.ndarray; Lt: np.ndarray; mask: np.ndarray          # noqa: E702
    Ts: _PatchTable; Tt: _PatchTable                                            # noqa: E702
    s0: np.ndarray; t0: np.ndarray; j0s: np.ndarray; js_n: np.ndarray          # noqa: E702
    j0t: np.ndarray; jt_n: np.ndarray; JS: int; JT: int; vt: int; vz: int       # noqa: E702
    d0s: np.ndarray; d0t: np.ndarray; vox_base: np.ndarray; dtype: Any            # noqa: E702
    row_s: Any = None; row_t: Any = None                                        # noqa: E702

    @property
    def batch(self) -> int:
        _, DS, nks, PS = self.Ls.shape
        _, nkt, PT, DT = self.Lt.shape
        nzs = self.j0s.shape[1]
        F = nzs * DT * self.JT
        per_lenslet = nzs * DS * self.JS * nks * PS + 3 * nkt * PT * F + nzs * DS * self.JS * DT * self.JT
        return max(1, LENSLET_BATCH_FLOATS // max(per_lenslet, 1))

    def triplets(self, sl: np.ndarray):
        """(values, detector rows, voxel columns) of the lenslets ``sl`` (indices, any order)."""
        dtype = self.dtype
        _, DS, nks, PS = self.Ls.shape
        _, nkt, PT, DT = self.Lt.shape
        JS, JT = self.JS, self.JT
        mu, nzs = len(sl), self.j0s.shape[1]
        Gs = self.Ts.patch(self.s0[sl], self.j0s[sl], self.js_n[sl], JS)      # (μ, nz, JS, ks, PS)
        Gt = self.Tt.patch(self.t0[sl], self.j0t[sl], self.jt_n[sl], JT)      # (μ, nz, JT, kt, PT)
        Ls, Lt, mask = self.Ls[sl], self.Lt[sl], self.mask[sl]
        # which (d_s, j_s) and (d_t, j_t) some term reaches, per lenslet and slice: products of
        # 0/1 patterns (exact), cells without weight and array pixels outside the mask left out
        on_a = np.any(self.c != 0, axis=1).astype(dtype)
        on_b = np.any(self.c != 0, axis=0).astype(dtype)
        ps_on = np.any(mask != 0, axis=2).astype(dtype)                        # (μ, PS)
        pt_on = np.any(mask != 0, axis=1).astype(dtype)                        # (μ, PT)
        ls_pat = (Ls != 0) * on_a[None, None, :, None] * ps_on[:, None, None, :]
        lt_pat = (Lt != 0) * on_b[None, :, None, None] * pt_on[:, None, :, None]
        gs_pat = (Gs != 0).astype(dtype).reshape(mu, nzs, JS, nks * PS)
        gt_pat = (Gt != 0).astype(dtype).reshape(mu, nzs, JT, nkt * PT)
        pat_s = ls_pat.reshape(mu, 1, DS, nks * PS) @ gs_pat.transpose(0, 1, 3, 2)          # (μ, nz, DS, JS)
        pat_t = gt_pat @ lt_pat.reshape(mu, 1, nkt * PT, DT)                               # (μ, nz, JT, DT)
        rs_i, NR = _nonzero_first(pat_s.reshape(mu, nzs, DS * JS))             # (μ, nz, NR): d_s·JS + j_s
        ct_i, NC = _nonzero_first(pat_t.transpose(0, 1, 3, 2).reshape(mu, nzs, DT * JT))   # d_t·JT + j_t
        d_s, j_s = np.divmod(rs_i, JS)
        d_t, j_t = np.divmod(ct_i, JT)
        m_i = np.arange(mu)[:, None, None]
        k_i = np.arange(nzs)[None, :, None]
        # t side, Z[μ, (b, p_t), (d_t, k, j_t)] = L_t[μ, b, d_t, p_t] G_t[μ, k, j_t, b, p_t]
        Z = np.multiply(Lt[:, :, :, :, None, None], Gt.transpose(0, 3, 4, 1, 2)[:, :, :, None], order="C")
        F = DT * nzs * JT
        Z = self.c @ Z.reshape(mu, nkt, PT * F)                                 # Σ_b c_ab: (μ, ks, PT·F)
        R = mask[:, None] @ Z.reshape(mu, nks, PT, F)                           # Σ_pt m: (μ, ks, PS, F)
        Rc = R.reshape(mu, nks * PS, DT, nzs, JT)[m_i, :, d_t, k_i, j_t]        # (μ, nz, NC, ks·PS)
        # s side, E[μ, k, (d_s, j_s), (a, p_s)] = L_s[μ, a, d_s, p_s] G_s[μ, k, j_s, a, p_s]
        Ec = np.multiply(Ls[m_i, d_s], Gs[m_i, k_i, j_s]).reshape(mu, nzs, NR, nks * PS)
        blocks = Ec @ Rc.transpose(0, 1, 3, 2)                                  # (μ, nz, NR, NC)
        keep = blocks != 0
        # detector rows after the image layout: a sum of a part per s and a part per t
        row_s = self.row_s[np.minimum(self.d0s[sl][:, None, None] + d_s, self.row_s.size - 1)]   # (μ, nz, NR)
        row_t = self.row_t[np.minimum(self.d0t[sl][:, None, None] + d_t, self.row_t.size - 1)]   # (μ, nz, NC)
        col_s = self.vox_base[sl][:, :, None] + j_s * (self.vt * self.vz)
        rows = (row_s[..., None] + row_t[:, :, None, :])[keep]
        cols = (col_s[..., None] + (j_t * self.vz)[:, :, None, :])[keep]
        return blocks[keep], rows.astype(np.int32), cols.astype(np.int32)


def _nonzero_first(pattern: np.ndarray):
    """Per leading index, the positions of the last axis where ``pattern`` is non-zero, first
    (ascending), padded with zero positions to the largest count: (positions, count)."""
    n = max(1, int(np.count_nonzero(pattern, axis=-1).max()))
    return np.argsort(pattern == 0, axis=-1, kind="stable")[..., :n], n


def _map_threads(f, items):
    """``[f(i) for i in items]`` on ``host_threads`` threads (numpy's and scipy's large loops
    release the GIL)."""
    items = list(items)
    if len(items) < 2 or host_threads() < 2:
        return [f(i) for i in items]
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=min(len(items), host_threads()), thread_name_prefix="ft-asm") as pool:
        return list(pool.map(f, items))


def _separable(row_map, ns: int, nt: int):
    """(part per s, part per t) with ``row_map[s·nt + t] = part_s[s] + part_t[t]`` (the image
    layout is a transpose with a flip; None: the identity)."""
    if row_map is None:
        return (np.arange(ns) * nt).astype(np.int32), np.arange(nt, dtype=np.int32)
    m = row_map.reshape(ns, nt).astype(np.int64)
    part_s, part_t = m[:, 0] - m[0, 0], m[0, :]
    if not np.array_equal(m, part_s[:, None] + part_t[None, :]):
        raise ValueError("the image layout is not a sum of a row part and a column part")
    return part_s.astype(np.int32), part_t.astype(np.int32)


#: triplets per block of rows of ``_csr_from_parts`` (its counting sorts stay in the caches)
CSR_BLOCK_TRIPLETS = 1 << 20


def _csr_from_parts(parts, shape, dtype):
    """Canonical CSR from lists of triplets (values, rows, columns), each part's rows a narrow
    range: the rows are cut into blocks of about ``CSR_BLOCK_TRIPLETS``, each block gathers the
    parts that reach it and is sorted on its own (``_sort_triplets``, on the host's threads)
    straight into its place in the matrix's arrays, which are then closed up: the arrays are
    allocated once (fresh memory is slow to touch)."""
    sp = _sparse()
    n_rows, n_cols = shape
    parts = [p for p in parts if p[0].size]
    if not parts:
        return sp.csr_matrix(shape, dtype=dtype)
    spans = np.array([(int(p[1].min()), int(p[1].max())) for p in parts])
    total = sum(p[0].size for p in parts)
    step = -(-n_rows // max(1, min(n_rows, total // CSR_BLOCK_TRIPLETS)))
    n_blocks = -(-n_rows // step)
    counts = np.zeros(n_blocks, np.int64)
    for (v, r, _), (lo, hi) in zip(parts, spans):
        if lo // step == hi // step:
            counts[lo // step] += v.size
        else:
            counts += np.bincount(r // step, minlength=n_blocks)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    if offsets[-1] >= 2**31:
        raise ValueError(f"a matrix of {offsets[-1]} non-zeros does not fit int32 indices")
    data, indices = np.empty(offsets[-1], parts[0][0].dtype), np.empty(offsets[-1], np.int32)

    def block(i):
        a, b = i * step, min(n_rows, (i + 1) * step)
        vals, rows, cols = [], [], []
        for (v, r, c), (lo, hi) in zip(parts, spans):
            if hi < a or lo >= b:
                continue
            if lo < a or hi >= b:
                sel = (r >= a) & (r < b)
                v, r, c = v[sel], r[sel], c[sel]
            vals.append(v)
            rows.append(r - a)
            cols.append(c)
        out = slice(offsets[i], offsets[i + 1])
        if not vals:
            return np.zeros(b - a + 1, np.int32)
        return _sort_triplets(np.concatenate(vals), np.concatenate(rows), np.concatenate(cols), (b - a, n_cols),
                              data[out], indices[out])

    indptrs = _map_threads(block, range(n_blocks))
    # close up the gaps the summed duplicates left
    pointers, at = [np.zeros(1, np.int32)], 0
    for i, ip in enumerate(indptrs):
        n = int(ip[-1])
        if at != offsets[i]:
            data[at:at + n] = data[offsets[i]:offsets[i] + n]
            indices[at:at + n] = indices[offsets[i]:offsets[i] + n]
        pointers.append(ip[1:] + at)
        at += n
    # views: the few per cent of slack are not worth a copy into fresh memory
    M = sp.csr_matrix((data[:at], indices[:at], np.concatenate(pointers).astype(np.int32)), shape=shape)
    M.has_sorted_indices = True
    M.has_canonical_format = True
    return M


def _sort_triplets(vals, rows, cols, shape, data, indices):
    """Sort triplets into CSR order by two counting sorts, no comparison sort: by column into
    the transpose's CSR, then back by row, which leaves each row's columns ascending and its
    duplicates adjacent; the duplicates are then summed.  Writes ``data`` and ``indices`` (of
    the triplets' size; the first ``indptr[-1]`` are the matrix's) and returns ``indptr``."""
    from scipy.sparse import _sparsetools as st
    n_rows, n_cols = (int(n) for n in shape)
    nnz = int(vals.size)
    rows, cols = rows.astype(np.int32, copy=False), cols.astype(np.int32, copy=False)
    tp, ti, tv = np.empty(n_cols + 1, np.int32), np.empty(nnz, np.int32), np.empty(nnz, vals.dtype)
    st.coo_tocsr(n_cols, n_rows, nnz, cols, rows, vals, tp, ti, tv)
    indptr = np.empty(n_rows + 1, np.int32)
    st.csr_tocsc(n_cols, n_rows, tp, ti, tv, indptr, indices, data)
    st.csr_sum_duplicates(n_rows, n_cols, indptr, indices, data)
    return indptr


def _canonical_csr(vals, rows, cols, shape):
    """Sorted CSR (duplicates summed) from triplets (``_sort_triplets``)."""
    sp = _sparse()
    if vals.size >= 2**31:
        raise ValueError(f"a matrix of {vals.size} non-zeros does not fit int32 indices")
    data, indices = np.empty(vals.size, vals.dtype), np.empty(vals.size, np.int32)
    indptr = _sort_triplets(vals, rows, cols, shape, data, indices)
    n = int(indptr[-1])
    if n < vals.size:
        data, indices = data[:n].copy(), indices[:n].copy()
    M = sp.csr_matrix((data, indices, indptr), shape=tuple(int(k) for k in shape))
    M.has_sorted_indices = True
    M.has_canonical_format = True
    return M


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


class _PatchTable:
    """The entries of a ``ColumnBands`` by target row: ``D[k, j, a, r]`` (a zero column after
    the last source column, zero rows after the last target row), read as windows of ``P``
    consecutive rows, so that a lenslet's patch is one gather of whole (cells, P) tiles."""

    def __init__(self, B: ColumnBands, P: int, dtype):
        nz, cells, n_src, width = B.entries.shape
        D = np.zeros((nz, n_src + 1, cells, B.n_dst + max(P, width)), dtype)
        k, j, i = np.meshgrid(np.arange(nz), np.arange(n_src), np.arange(width), indexing="ij")
        D[k[:, :, None], j[:, :, None], np.arange(cells)[:, None], (B.lo[k, j] + i)[:, :, None]] = \
            B.entries.transpose(0, 2, 1, 3)                                     # (nz, n_src, cells, width)
        self.windows = np.lib.stride_tricks.sliding_window_view(D, P, axis=3)   # (nz, n_src+1, cells, rows, P)
        self.n_src = n_src

    def patch(self, start, j0, jn, J):
        """G[μ, k, j, a, p] = entry of target row start_μ + p, source column j0_μk + j, cell a, slice k
        (0 beyond the grid, the band or the ``jn`` columns that reach the patch)."""
        j = j0[:, :, None] + np.arange(J)                                      # (μ, nz, J)
        j = np.where((np.arange(J) < jn[:, :, None]) & (j < self.n_src), j, self.n_src)
        k = np.arange(j.shape[1])[None, :, None]
        return self.windows[k, j, :, start[:, None, None]]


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


class AssemblyStages(StageFactory):
    """The stage factory of ``Camera.stages`` whose stages are matrix builders (the lenslets'
    matrix is built after, and summed over, the light field's cells: no light field is held)."""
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
    rs = model.resampling
    # the image layout and a quarter turn renumber rows and columns: applied to the triplets
    row_map = col_map = None
    if ops and isinstance(ops[0], ImageLayoutMatrix):
        order = ops.pop(0).row_order()
        row_map = np.empty_like(order)
        row_map[order] = np.arange(order.size)
    if rs.is_permutation:
        world = np.arange(int(np.prod(rs.world_shape))).reshape(rs.world_shape)
        col_map = np.ascontiguousarray(rs.permute(world)).ravel()
    pending = None
    if not rs.is_permutation and host_threads() > 1:      # the resampling's matrix beside the camera's stages
        from concurrent.futures import ThreadPoolExecutor
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ft-asm-rs")
        pending = pool.submit(resampling_matrix, rs)
        pool.shutdown(wait=False)
    M = None
    i = 0
    while i < len(ops):
        op = ops[i]
        last = i + (2 if (i + 1 < len(ops) and hasattr(op, "matrix_after")) else 1) == len(ops)
        op.maps = (row_map if M is None else None, col_map if last else None)
        if i + 1 < len(ops) and hasattr(op, "matrix_after"):
            block, i = op.matrix_after(ops[i + 1], dtype), i + 2
        else:
            block, i = (op.matrix(dtype=dtype) if isinstance(op, SlicesToImageMatrix) else op.matrix()), i + 1
        M = block if M is None else M @ block
    assert M is not None, "a camera has at least one stage besides its layout"
    if not rs.is_permutation:
        M = M @ (pending.result() if pending is not None else resampling_matrix(rs))
    return _compact(M, dtype)


def _compact(M, dtype):
    """Sorted CSR with ``dtype`` values and int32 indices."""
    sp = _sparse()
    M = M.tocsr()
    M.sum_duplicates()
    M.sort_indices()
    out = sp.csr_matrix((M.data.astype(dtype, copy=False), M.indices.astype(np.int32, copy=False),
                         M.indptr.astype(np.int32, copy=False)), shape=M.shape)
    out.has_sorted_indices = True
    return out


# -- the cells of a camera without its plan ----------------------------------------------

class CameraCells(AngularCells):
    """What the solver asks of a camera besides its products (shapes, angular cells, their
    aperture weights and ordered subsets), from the camera alone: a matrix loaded from the
    cache needs no plan.  ``model()`` builds the float64 plan when a matrix must be
    assembled."""

    backend = "assembled"
    dtype = np.dtype(np.float32)

    def __init__(self, camera, grid, model=None):
        """``model``: a ``SystemModel`` of the camera whose plan is used (else built when needed)."""
        self.camera, self.grid = camera, grid
        self._model = model

    def model(self):
        if self._model is None:
            from ..system import SystemModel
            self._model = SystemModel(self.camera, self.grid, backend="numpy", check_memory=False)
        return self._model


# -- fingerprint and disk cache ---------------------------------------------------------

CACHE_ENV = "FLAME_TOMOGRAPHY_CACHE"


def default_cache_dir() -> Path:
    """``$FLAME_TOMOGRAPHY_CACHE``, else ``$XDG_CACHE_HOME/flame_tomography``, else
    ``~/.cache/flame_tomography``."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "flame_tomography"


def _camera_entries(camera) -> dict:
    """Everything about a camera the matrix depends on (its name does not: cameras of
    other scenes, frames and workers with the same optics share one matrix)."""
    import dataclasses
    d = dataclasses.asdict(camera)
    d.pop("name", None)
    d["kind"] = camera.kind
    return d


def fingerprint(camera, grid, cells=None, dtype=np.float32) -> str:
    """sha256 of the camera's entries, the grid, the cells and the format version."""
    cells = None if cells is None else np.asarray(cells, bool).astype(int).tolist()
    doc = {"format": FORMAT_VERSION, "camera": _camera_entries(camera),
           "grid": {"shape": [int(n) for n in grid.shape], "voxel_size": [float(v) for v in grid.voxel_size],
                    "center": [float(v) for v in grid.center]},
           "cells": cells, "dtype": np.dtype(dtype).name}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=_json_default).encode()).hexdigest()


def _json_default(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"cannot fingerprint {type(v).__name__}")


class CacheError(ValueError):
    """A cached matrix that cannot be used (truncated, corrupt, another key); it is rebuilt."""


#: a cache file is a stream of .npy records: header (format, rows, columns, non-zeros), key
#: (ASCII bytes), data, indices, indptr; plain records, so writing and reading are a copy each
#: (no zip CRC over hundreds of megabytes)
CACHE_SUFFIX = ".csr"
#: temporary files of writes that a killed process left are removed after this many seconds
STALE_WRITE_S = 3600.0

_WRITES: dict[Path, Any] = {}        # path -> the Future of its background write (this process)
_WRITER: list = []                   # the one background writer thread (made on first use)
_HELD: list[list] = []               # writes held by ``cache_writes_after`` blocks, innermost last
_LOCK = threading.Lock()


def _read_header(fh, key: str, path: Path) -> np.ndarray:
    head = np.load(fh, allow_pickle=False)
    stored = np.load(fh, allow_pickle=False)
    if head.shape != (4,) or stored.dtype != np.uint8 or stored.tobytes() != key.encode() \
            or int(head[0]) != FORMAT_VERSION:
        raise CacheError(f"{path}: written for another camera or format")
    return head


@dataclass
class AssemblyCache:
    """Matrices on disk, one ``<key>.csr`` per camera and cell subset, under ``folder``
    (default ``default_cache_dir()/matrices``).  ``enabled=False``: build, never store."""
    folder: Path | None = None
    enabled: bool = True

    def __post_init__(self):
        self.folder = Path(self.folder) if self.folder is not None else default_cache_dir() / "matrices"

    @staticmethod
    def of(cache) -> AssemblyCache:
        """``cache``: an ``AssemblyCache``, a folder, None (the default folder) or False (off)."""
        if isinstance(cache, AssemblyCache):
            return cache
        if cache is False:
            return AssemblyCache(enabled=False)
        return AssemblyCache(None if cache in (None, True) else Path(cache) / "matrices")

    def path(self, key: str) -> Path:
        assert self.folder is not None
        return self.folder / f"{key}{CACHE_SUFFIX}"

    def load(self, key: str):
        """The matrix stored under ``key``; None when there is none; ``CacheError`` when the
        file is unusable."""
        path = self.path(key)
        _wait_for_write(path)
        if not self.enabled or not path.is_file():
            return None
        sp = _sparse()
        try:
            with open(path, "rb") as fh:
                head = _read_header(fh, key, path)
                data, indices, indptr = (np.load(fh, allow_pickle=False) for _ in range(3))
        except CacheError:
            raise
        except (OSError, ValueError, EOFError) as e:
            raise CacheError(f"{path}: unreadable ({e})") from None
        shape = (int(head[1]), int(head[2]))
        if (indptr.shape != (shape[0] + 1,) or indptr[0] != 0 or indptr[-1] != data.size or data.size != head[3]
                or indices.size != data.size or data.dtype != np.float32 or np.any(np.diff(indptr) < 0)
                or (indices.size and (indices.min() < 0 or indices.max() >= shape[1]))
                or not np.all(np.isfinite(data))):
            raise CacheError(f"{path}: inconsistent matrix")
        M = sp.csr_matrix((data, indices, indptr), shape=shape)
        M.has_sorted_indices = True
        return M

    def nnz(self, key: str) -> int | None:
        """The non-zeros of the matrix stored under ``key`` (its header only), or None."""
        path = self.path(key)
        _wait_for_write(path)
        if not self.enabled or not path.is_file():
            return None
        try:
            with open(path, "rb") as fh:
                return int(_read_header(fh, key, path)[3])
        except (OSError, ValueError, EOFError):
            return None

    def store(self, key: str, M, wait: bool = False) -> Path | None:
        """Write ``M`` under ``key`` atomically (a temporary file renamed into place once it is
        on disk, so a reader never sees half a file), on a background thread unless ``wait``:
        the solver starts while the file is written (``wait_for_cache_writes``; the process
        waits for it at exit).  A cache that cannot be written is skipped; matrices are never
        changed in place, so the thread reads what was built."""
        if not self.enabled:
            return None
        path = self.path(key)
        head = np.array([FORMAT_VERSION, M.shape[0], M.shape[1], M.nnz], np.int64)

        def write(tmp: Path):
            with open(tmp, "wb") as fh:
                for a in (head, np.frombuffer(key.encode(), np.uint8), M.data, M.indices, M.indptr):
                    np.save(fh, np.ascontiguousarray(a), allow_pickle=False)

        def job():
            from ...files import io
            if not path.parent.is_dir():     # a temporary cache folder already removed
                return None
            try:
                io.atomic_write(path, write)
            except io.OutputError:
                return None
            self._tidy()
            return path

        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError:
            return None
        if wait or not BACKGROUND_WRITES:
            return job()
        with _LOCK:
            running = _WRITES.get(path)
            if (running is not None and not running.done()) or any(path == p for held in _HELD for p, _ in held):
                return path                  # already on its way
            if _HELD:
                _HELD[-1].append((path, job))
            else:
                _submit(path, job)
        return path

    def _tidy(self):
        """Remove what is never read again: temporary files a killed process left and the
        files of older cache formats (``.npz``)."""
        assert self.folder is not None
        now = time.time()
        for f in list(self.folder.glob(".*")) + list(self.folder.glob("*.npz")):
            try:
                if f.suffix == ".npz" or now - f.stat().st_mtime > STALE_WRITE_S:
                    f.unlink()
            except OSError:
                pass


def _submit(path: Path, job):
    """Queue ``job`` on the background writer (caller holds ``_LOCK``)."""
    if not _WRITER:
        from concurrent.futures import ThreadPoolExecutor
        _WRITER.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="ft-cache",
                                          initializer=_lower_priority))
    _WRITES[path] = _WRITER[0].submit(job)


#: cache files written on a background thread (False: by the thread that built the matrix; a
#: host application whose main thread must not run beside another Python thread sets it)
BACKGROUND_WRITES = True
#: Linux runs the writer thread at idle priority: it then takes only what the solver leaves
IDLE_WRITER = sys.platform.startswith("linux") and hasattr(os, "SCHED_IDLE")


@contextmanager
def cache_writes_after():
    """Where the writer cannot run at idle priority, hold the cache writes of matrices built
    inside the block until it ends, so the solver's iterations run without a file being
    copied beside them (the copy of a 433 MB matrix into the page cache slowed the first
    iterations by half on this CPU at normal priority); the process waits for them at exit.
    At idle priority (``IDLE_WRITER``) the write goes on at once, in the solver's gaps."""
    if IDLE_WRITER:
        yield
        return
    with _LOCK:
        _HELD.append([])
    try:
        yield
    finally:
        with _LOCK:
            for path, job in _HELD.pop():
                _submit(path, job)


def _lower_priority():
    """The writer thread at idle priority (Linux: pid 0 is the calling thread, not the process)."""
    if IDLE_WRITER:
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except OSError:
            pass


def _wait_for_write(path: Path):
    with _LOCK:
        pending = _WRITES.pop(path, None)
    if pending is not None:
        pending.result()


def wait_for_cache_writes():
    """Wait until every matrix this process stored is on disk (or was skipped)."""
    with _LOCK:
        pending = list(_WRITES.values())
        _WRITES.clear()
    for f in pending:
        f.result()


_MEMORY: dict[str, Any] = {}     # key -> matrix, this process (cleared by ``clear_memory``)
_MEMORY_LIMIT_BYTES = 2e9            # the oldest matrices are forgotten beyond this (the disk keeps them)


def _nbytes(M) -> int:
    return int(M.data.nbytes + M.indices.nbytes + M.indptr.nbytes)


def clear_memory():
    """Forget the matrices held in this process (the disk cache stays)."""
    with _LOCK:
        _MEMORY.clear()


def assembled_matrix(camera, grid, cells=None, cache=None, cameras: CameraCells | None = None,
                     info: dict | None = None):
    """The float32 CSR matrix of ``camera`` on ``grid`` over ``cells``: from this process,
    else from the disk cache (``cache``: see ``AssemblyCache.of``), else assembled (and
    stored).  ``info`` (a dict) receives ``source`` ("memory", "disk" or "built"), the
    seconds it took and, where a cache file was unusable, why."""
    store = AssemblyCache.of(cache)
    key = fingerprint(camera, grid, cells)
    t0 = time.perf_counter()
    info = {} if info is None else info
    info["key"] = key
    M = _MEMORY.get(key)
    if M is not None:
        if store.enabled and not store.path(key).is_file():  # another folder (a write on its way is not redone)
            store.store(key, M)
        info.update(source="memory", seconds=time.perf_counter() - t0, nnz=int(M.nnz))
        return M
    M = None
    try:
        M = store.load(key)
        source = "disk"
    except CacheError as e:
        info["cache_problem"] = str(e)
    if M is None:
        cells_of = cameras or CameraCells(camera, grid)
        M = assemble(cells_of.model(), cells)
        source = "built"
        store.store(key, M)
    with _LOCK:                      # cameras may be assembled on several threads at once
        _MEMORY[key] = M
        while len(_MEMORY) > 1 and sum(_nbytes(m) for m in _MEMORY.values()) > _MEMORY_LIMIT_BYTES:
            _MEMORY.pop(next(iter(_MEMORY)))
    info.update(source=source, seconds=time.perf_counter() - t0, nnz=int(M.nnz))
    return M


# -- applying the matrix ------------------------------------------------------------------

_SPMV: dict = {}                     # context -> the solver_spmv.cl kernels


def _spmv_kernels(context):
    key = context.int_ptr
    if key not in _SPMV:
        import pyopencl as cl
        src = (Path(__file__).resolve().parents[3] / "kernels" / "solver_spmv.cl").read_text()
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
        self.kernels = _spmv_kernels(queue.context)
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


_LOCAL = threading.local()              # ``threads``: this thread's own limit (``thread_limit``)


@contextmanager
def thread_limit(n: int):
    """Within the block, this thread's assembly uses at most ``n`` threads (a camera assembled
    beside a larger one: its own threads would only contend for the cores the other has)."""
    old = getattr(_LOCAL, "threads", None)
    _LOCAL.threads = max(1, int(n))
    try:
        yield
    finally:
        _LOCAL.threads = old


def host_threads() -> int:
    """Threads of a host product or assembly: this thread's ``thread_limit``, else
    ``$FLAME_TOMOGRAPHY_THREADS``, else the cores this process may use."""
    limit = getattr(_LOCAL, "threads", None)
    if limit:
        return limit
    env = os.environ.get("FLAME_TOMOGRAPHY_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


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
        if self._dev is not None and not isinstance(a, np.ndarray):
            flat = a.reshape(-1) if a.flags.c_contiguous else a.copy().reshape(-1)
            y = self._dev[which].apply(flat)
            y = y.reshape(out_shape)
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



# -- estimates from counts (nothing built) ------------------------------------------------

#: depth layers of ``estimate_nnz``: a footprint changes slowly with depth (its defocus), so
#: each layer's voxels share the footprints of the layer's sample voxels
ESTIMATE_LAYERS = 8
#: sample voxels per layer, near the optical axis: their footprints differ by the voxel's place
#: against the lenslet lattice (plenoptic) or against the camera-frame voxels (rotated)
ESTIMATE_SAMPLES = 8
#: at most this many voxels are placed on the sensor one by one (more: every k-th per axis)
ESTIMATE_VOXELS = 1 << 18


def _open_range(centre, half, grid):
    """Indices of the cells of ``grid`` whose centre lies strictly within ``half`` of
    ``centre`` (elementwise): where a footprint entry is non-zero.  Unclamped."""
    lo = np.floor((centre - half - grid.first) / grid.pitch).astype(np.int64) + 1
    hi = np.ceil((centre + half - grid.first) / grid.pitch).astype(np.int64) - 1
    return lo, hi


def _paint(lo_s, hi_s, lo_t, hi_t):
    """The union of the index rectangles [lo_s, hi_s] × [lo_t, hi_t] (inclusive; empty ones
    skipped): (boolean window, its first s index, its first t index)."""
    keep = (hi_s >= lo_s) & (hi_t >= lo_t)
    lo_s, hi_s, lo_t, hi_t = lo_s[keep], hi_s[keep], lo_t[keep], hi_t[keep]
    if not lo_s.size:
        return np.zeros((1, 1), bool), 0, 0
    s0, t0 = int(lo_s.min()), int(lo_t.min())
    shape = (int(hi_s.max()) - s0 + 2, int(hi_t.max()) - t0 + 2)
    corners = [(lo_s, lo_t, 1), (hi_s + 1, lo_t, -1), (lo_s, hi_t + 1, -1), (hi_s + 1, hi_t + 1, 1)]
    flat = np.concatenate([(i - s0) * shape[1] + (j - t0) for i, j, _ in corners])
    sign = np.repeat([1, -1, -1, 1], lo_s.size)
    D = np.bincount(flat, sign, shape[0] * shape[1]).reshape(shape)
    return (D.cumsum(0).cumsum(1) > 0)[:-1, :-1], s0, t0


class _FootprintGeometry:
    """What ``estimate_nnz`` needs of a camera, without its plan: the camera-frame grid, the
    cells, the grid the slices land on and (plenoptic) the lenslets and their transports;
    ``footprint`` gives the exact non-zero pattern of one voxel's column by the rules the
    assembly's entries follow (an entry is non-zero where the footprint's trapezoid overlaps)."""

    def __init__(self, camera, grid, camera_frame: bool):
        from ..cameras import (
            PlenopticCamera,
            _array_grids,
            _lenslet_footprints,
            _lenslet_parameters,
            _reaching_lenslets,
        )
        from ..lightfield import Grid1D
        from ..rotation import Resampling, look_at_rotation
        self.camera, self.grid = camera, grid
        self.R = look_at_rotation(camera.position, camera.look_at, camera.up)
        self.rs = Resampling.build(self.R, grid.shape, grid.voxel_size, camera.model.rotation_oversample)
        self.lens = self.R.T @ (np.asarray(camera.position, float) - np.asarray(grid.center, float))
        self.camera_frame = camera_frame and not self.rs.is_permutation
        ang = camera.angular_grid
        self.cells = np.argwhere(ang.weights != 0)                         # (cells, 2): (a, b)
        self.cell_centres = (ang.s_grid.centers, ang.t_grid.centers)
        self.cell_widths = ang.cell_widths
        self.detector = camera.detector_grids
        self.plenoptic = isinstance(camera, PlenopticCamera)
        self.to_detector = 1.0
        if self.plenoptic:
            # the lattice and the array-plane grid a sensor's width beyond the sensor on every side:
            # a sample voxel's pattern is found whole and then clipped where other voxels lie
            reaching = _reaching_lenslets(camera)
            real = _array_grids(camera, reaching)
            det_s, det_t = self.detector
            lenslets = camera.microlens_array.lenslets(1.5 * det_s.n * det_s.pitch, 1.5 * det_t.n * det_t.pitch,
                                                        origin=(det_s.center, det_t.center)) or reaching
            self.target = tuple(Grid1D.covering(g.lo - g.n * g.pitch, g.hi + g.n * g.pitch, g.pitch,
                                                anchor=-g.pitch / 2) for g in real)
            self.cs, self.ct, self.f = (np.array(v, float) for v in zip(*lenslets))
            self.lens_params = _lenslet_parameters(camera, self.cs, self.ct, self.f)   # per axis
            (s0, s1), (t0, t1) = _lenslet_footprints(camera, self.cs, self.ct, self.f)
            self.lens_dst = [(np.floor((a - g.lo) / g.pitch), np.ceil((b - g.lo) / g.pitch) - 1)
                             for (a, b), g in zip(((s0, s1), (t0, t1)), self.detector)]
            self.to_detector = camera.lens_to_detector / camera.image_plane_distance
        else:
            self.target = self.detector

    def slice_parameters(self, distance: float):
        """Per axis (α, offsets per cell, width) of the slice transport at ``distance``."""
        from ..cameras import _axis_maps
        from ..transport import transport_parameters
        to_target, to_angular = _axis_maps(self.camera, float(distance), self.camera.image_plane_distance)
        out = []
        for axis in range(2):
            a, off, w, _, _ = transport_parameters(to_target, to_angular, self.cell_centres[axis],
                                                   self.cell_widths[axis], self.camera.model.angular_basis,
                                                   self.target[axis].pitch)
            out.append((float(a), np.asarray(off, float), float(w)))
        return out

    def support(self, q: np.ndarray):
        """The camera-frame voxels (lens-axis s, t, distance in front of the lens, and their
        pitches) that the world voxel centred at camera-frame ``q`` reaches: itself after a
        quarter turn, else its split voxels carried through the three shears (an output takes
        from every input whose sheared box it overlaps, as ``Shear.band``)."""
        from ..rotation import shear_factors
        rs = self.rs
        if rs.is_permutation or self.camera_frame:
            g = rs.out_grid
            pts = np.array([q])
        else:
            m = rs.oversample
            grid = rs.shears[0].in_grid
            # the split voxels of the world voxel, on the first shear's grid (the quarter-turned
            # frame, axes scaled by D: coordinates (M q) / D)
            at = (rs.M @ q) / shear_factors(rs.M)[0]
            idx = [np.flatnonzero(np.abs(g.centers - c) < 0.5 * g.pitch * m) for g, c in zip(grid, at)]
            cur = np.array(np.meshgrid(*idx, indexing="ij")).reshape(3, -1).T
            for sh in rs.shears:
                o1, o2 = sh.others
                src, dst = sh.in_grid[sh.axis], sh.out_grid[sh.axis]
                pit = [sh.in_grid[i].pitch for i in range(3)]
                sweep = float(np.hypot(sh.coeffs[0] * pit[o1], sh.coeffs[1] * pit[o2]))
                off = (sh.coeffs[0] * sh.in_grid[o1].centers[cur[:, o1]]
                       + sh.coeffs[1] * sh.in_grid[o2].centers[cur[:, o2]])
                lo, hi = _open_range(src.centers[cur[:, sh.axis]] - off, 0.5 * (dst.pitch + sweep + src.pitch), dst)
                lo, hi = np.maximum(lo, 0), np.minimum(hi, dst.n - 1)
                n = np.maximum(hi - lo + 1, 0)
                rows = np.repeat(cur, n, axis=0)
                rows[:, sh.axis] = np.repeat(lo, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
                cur = np.unique(rows, axis=0)
            g = rs.out_grid
            pts = np.stack([g[i].centers[cur[:, i]] for i in range(3)], axis=1)
        return (pts[:, 0] - self.lens[0], pts[:, 1] - self.lens[1], self.lens[2] - pts[:, 2],
                (g[0].pitch, g[1].pitch))

    def footprint(self, q: np.ndarray):
        """The detector pixels of the column of the voxel at camera-frame ``q``, unclipped by
        the sensor: (boolean window, first s index, first t index)."""
        s, t, z, pitches = self.support(q)
        parts = []                               # per depth: (cell, lo_s, hi_s, lo_t, hi_t) over cells × voxels
        for depth in np.unique(z):
            at = z == depth
            ranges = []
            for axis, (alpha, off, width), x, k in zip(range(2), self.slice_parameters(depth), (s[at], t[at]),
                                                     self.cells.T):
                half = 0.5 * (self.target[axis].pitch + width) + 0.5 * abs(alpha) * pitches[axis]
                ranges += list(_open_range(alpha * x[None, :] + off[k][:, None], half, self.target[axis]))
            cell = np.broadcast_to(np.arange(len(self.cells))[:, None], ranges[0].shape)
            parts.append([cell.ravel()] + [r.ravel() for r in ranges])
        cell, lo_s, hi_s, lo_t, hi_t = (np.concatenate(p) for p in zip(*parts))
        if not self.plenoptic:
            return _paint(lo_s, hi_s, lo_t, hi_t)
        return self._through_lenslets(cell, lo_s, hi_s, lo_t, hi_t)

    def _through_lenslets(self, cell, lo_s, hi_s, lo_t, hi_t):
        """The detector pixels that the array-plane pixels lit in each cell reach through every
        lenslet whose disk they overlap (its mask is non-zero there)."""
        gs, gt = self.target
        ns, nt = gs.n, gt.n
        lo_s, hi_s = np.maximum(lo_s, 0), np.minimum(hi_s, ns - 1)      # the array-plane grid's rows
        lo_t, hi_t = np.maximum(lo_t, 0), np.minimum(hi_t, nt - 1)
        base = int(lo_s.min())
        width = int(hi_s.max()) - base + 1
        # one window for all cells: each cell's rows stacked along s
        lit, s0, t0 = _paint(cell * width + lo_s - base, cell * width + hi_s - base, lo_t, hi_t)
        row, p_t = np.nonzero(lit)
        c_i, p_s, p_t = (row + s0) // width, (row + s0) % width + base, p_t + t0
        if not c_i.size:
            return lit[:0], 0, 0
        r = self.camera.microlens_array.radius
        # the lenslets whose mask opens each lit array pixel (its square comes within r of the centre)
        pix, where = np.unique(p_s * nt + p_t, return_inverse=True)
        us, ut = gs.first + (pix // nt) * gs.pitch, gt.first + (pix % nt) * gt.pitch
        near = np.flatnonzero((self.cs >= us.min() - r - gs.pitch) & (self.cs <= us.max() + r + gs.pitch) &
                              (self.ct >= ut.min() - r - gt.pitch) & (self.ct <= ut.max() + r + gt.pitch))
        ds = np.maximum(np.abs(us[:, None] - self.cs[near][None, :]) - 0.5 * gs.pitch, 0)
        dt = np.maximum(np.abs(ut[:, None] - self.ct[near][None, :]) - 0.5 * gt.pitch, 0)
        px, j = np.nonzero(np.hypot(ds, dt) < r)
        # join (cell, pixel) with (pixel, lenslet)
        order = np.argsort(where, kind="stable")
        start = np.searchsorted(where[order], np.arange(pix.size))
        count = np.bincount(where, minlength=pix.size)
        n = count[px]
        e = order[np.repeat(start[px], n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))]
        m, c = np.repeat(near[j], n), c_i[e]
        us, ut = us[np.repeat(px, n)], ut[np.repeat(px, n)]
        out = []
        for axis, u, k in ((0, us, self.cells[c, 0]), (1, ut, self.cells[c, 1])):
            alpha, off, width, _, _ = self.lens_params[axis]
            det = self.detector[axis]
            half = 0.5 * (det.pitch + width[m]) + 0.5 * np.abs(alpha[m]) * self.target[axis].pitch
            lo, hi = _open_range(alpha[m] * u + off[m, k], half, det)
            first, last = self.lens_dst[axis]
            out += [np.maximum(lo, first[m]).astype(np.int64), np.minimum(hi, last[m]).astype(np.int64)]
        return _paint(*out)

    def chief_pixel(self, s, t, depth: float):
        """Where the chief rays of voxels at lens-axis (s, t) and ``depth`` meet the detector, in
        (fractional) pixel indices: the image-plane point carried on to the sensor (plenoptic:
        the microimages lie about their lenslets, which sit on the chief rays)."""
        out = []
        for (alpha, off, _), x, det in zip(self.slice_parameters(depth), (s, t), self.detector):
            out.append(((alpha * x + off.mean()) * self.to_detector - det.first) / det.pitch)
        return out


def _voxel_centres(geo: _FootprintGeometry, limit: int):
    """Camera-frame centres (n, 3) of the matrix's columns (every k-th per axis beyond
    ``limit``) and how many columns each stands for."""
    if geo.camera_frame:
        axes = [g.centers for g in geo.rs.out_grid]
    else:
        axes = [g.centers for g in geo.grid.axes]
    total = float(np.prod([len(a) for a in axes]))
    step = max(1, int(np.ceil((total / limit) ** (1 / 3))))
    axes = [a[(len(a) % step) // 2::step] for a in axes]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    if not geo.camera_frame:
        p = (p - np.asarray(geo.grid.center, float)) @ geo.R      # world → camera frame: Rᵀ (p - centre)
    return p, total / len(p)


_NNZ_ESTIMATES: dict[tuple[str, bool], float] = {}   # (fingerprint, camera_frame) -> estimate, this process


def estimate_nnz(camera, grid, camera_frame: bool = False) -> float:
    """``_estimate_nnz``, once per camera optics and grid in a process (the choice, the memory
    checks and the assembly order all ask for it; a large plenoptic camera takes about a second)."""
    key = (fingerprint(camera, grid), camera_frame)
    if key not in _NNZ_ESTIMATES:
        _NNZ_ESTIMATES[key] = _estimate_nnz(camera, grid, camera_frame)
    return _NNZ_ESTIMATES[key]


def _estimate_nnz(camera, grid, camera_frame: bool = False) -> float:
    """Non-zeros of the camera's matrix from its geometry, nothing assembled (milliseconds):
    the voxels fall into ``ESTIMATE_LAYERS`` depth layers; in each, the exact column pattern of
    ``ESTIMATE_SAMPLES`` voxels near the optical axis is found by the entries' own support rules
    (``_FootprintGeometry.footprint``: each cell's trapezoid footprint on the image plane, for a
    plenoptic camera through every lenslet whose mask the lit array pixels open, for a rotated
    camera over the camera-frame voxels its shears spread a voxel to), and every voxel of the
    layer counts that pattern moved to its chief ray and clipped by the sensor.  ``camera_frame``:
    of the matrix from the camera-frame volume a rotated camera is assembled through (its finer,
    padded voxels: ``rotation_oversample``)."""
    geo = _FootprintGeometry(camera, grid, camera_frame)
    q, weight = _voxel_centres(geo, ESTIMATE_VOXELS)
    lateral = np.hypot(q[:, 0] - geo.lens[0], q[:, 1] - geo.lens[1])
    depth = geo.lens[2] - q[:, 2]
    edges = np.linspace(depth.min(), depth.max(), ESTIMATE_LAYERS + 1)
    layer = np.clip(np.searchsorted(edges, depth, side="right") - 1, 0, ESTIMATE_LAYERS - 1)
    n_s, n_t = (g.n for g in geo.detector)
    total = 0.0
    pick = np.random.default_rng(0)             # the same samples every time
    for k in np.unique(layer):
        members = np.flatnonzero(layer == k)
        # samples whose chief ray lands in the sensor's middle half: their footprints lie whole on
        # the sensor (a plenoptic footprint needs the lenslets around it); at random places, so
        # that their places against the pixels and lenslets spread
        ms, mt = geo.chief_pixel(q[members, 0] - geo.lens[0], q[members, 1] - geo.lens[1], float(edges[k:k + 2].mean()))
        central = members[(np.abs(ms - (n_s - 1) / 2) <= n_s / 4) & (np.abs(mt - (n_t - 1) / 2) <= n_t / 4)]
        if central.size:
            samples = pick.choice(central, min(ESTIMATE_SAMPLES, central.size), replace=False)
        else:
            samples = members[np.argsort(lateral[members], kind="stable")[:ESTIMATE_SAMPLES]]
        counts = []
        for i in samples:
            F, f_s, f_t = geo.footprint(q[i])
            if not F.any():
                counts.append(0.0)
                continue
            sat = np.zeros((F.shape[0] + 1, F.shape[1] + 1), np.int64)
            sat[1:, 1:] = F.cumsum(0).cumsum(1)
            # every voxel of the layer: the sample's pattern moved by the difference of their chief rays
            ref_s, ref_t = geo.chief_pixel(q[i, 0] - geo.lens[0], q[i, 1] - geo.lens[1], depth[i])
            vs, vt = geo.chief_pixel(q[members, 0] - geo.lens[0], q[members, 1] - geo.lens[1], depth[i])
            a_s = f_s + np.rint(vs - ref_s).astype(np.int64)
            a_t = f_t + np.rint(vt - ref_t).astype(np.int64)
            i0, i1 = np.clip(-a_s, 0, F.shape[0]), np.clip(n_s - a_s, 0, F.shape[0])
            j0, j1 = np.clip(-a_t, 0, F.shape[1]), np.clip(n_t - a_t, 0, F.shape[1])
            inside = sat[i1, j1] - sat[i0, j1] - sat[i1, j0] + sat[i0, j0]
            counts.append(float(np.where((i1 > i0) & (j1 > j0), inside, 0).sum()))
        total += float(np.mean(counts))
    return total * weight


def build_bytes(camera, grid, nnz: float | None = None) -> float:
    """Host bytes at the peak of assembling the camera's matrix: its triplets and CSR
    (``BUILD_BYTES_PER_NNZ``), or for a rotated camera the larger camera-frame matrix and its
    dense blocks (``FRAME_BYTES_PER_NNZ``) before the resampling folds it onto the voxels."""
    from ..resources import camera_frame_shape
    nnz = estimate_nnz(camera, grid) if nnz is None else nnz
    if not camera_frame_shape(camera, grid)[2]:       # a quarter turn: no camera-frame matrix
        return BUILD_BYTES_PER_NNZ * nnz
    return max(BUILD_BYTES_PER_NNZ * nnz, FRAME_BYTES_PER_NNZ * estimate_nnz(camera, grid, camera_frame=True))


def product_work(camera, grid) -> float:
    """Multiply-adds of one matrix-free forward plus adjoint (the gathers of the slice
    transport, the cell mix, the lenslets and the shears), from counts: the time of a
    matrix-free product is this times a rate measured once per device (``Rates``)."""
    from .. import resources as rsc
    from ..cameras import PlenopticCamera
    from ..lightfield import Grid1D
    (ns, nt, nz), m, rotated = rsc.camera_frame_shape(camera, grid)
    nks, nkt = (int(k) for k in camera.model.angular_samples)
    Ns, Nt = (int(n) for n in camera.pixels)
    pitch = float(np.mean(grid.voxel_size)) / m
    src = (Grid1D(ns, pitch), Grid1D(nt, pitch))
    plen = isinstance(camera, PlenopticCamera)
    nas, nat, lenslets, dst = rsc.image_plane_grids(camera)
    depth = float(np.linalg.norm(np.subtract(camera.position, grid.center)))
    widths = (2 * camera.lens_radius / nks, 2 * camera.lens_radius / nkt)
    ts, tt, _, _ = rsc._slice_taps(camera, [depth], src, dst, widths)
    if plen:
        mla = camera.microlens_array
        patch = 2 * mla.radius / dst[0].pitch + 2
        det_patch = max(mla.lattice_pitch, 2 * camera.lens_radius * mla.distance_to_detector
                        / mla.distance_from_lens) / camera.pitch + 3
        per_slice = nkt * ns * nat * tt + nks * nkt * nas * nat * ts
        extra = nks * nkt * lenslets * patch * det_patch * min(patch, rsc.SHEAR_TAPS)
    else:
        per_slice = nkt * ns * Nt * tt + nks * nkt * ns * Nt + nks * Ns * Nt * ts
        extra = 0.0
    shears = 3.0 * ns * nt * nz * rsc.SHEAR_TAPS if rotated else 0.0
    return 2.0 * (float(nz) * per_slice + extra + shears)


# -- the automatic choice ----------------------------------------------------------------

#: host bytes per non-zero while a matrix is assembled (the triplets and the CSR;
#: measured 26-35 for the plenoptic cameras of ``bench --assembled``, 52 before the blocked sort)
BUILD_BYTES_PER_NNZ = 56
#: ... per non-zero of a rotated camera's camera-frame matrix (its dense blocks with their zeros,
#: their indices, the product with the resampling; measured 105 in float64 for the small problem)
FRAME_BYTES_PER_NNZ = 100
#: bytes per non-zero of a matrix kept for the solver (float32 value, int32 index); applied on a
#: device, the CSR of its transpose is held too (twice this)
HELD_BYTES_PER_NNZ = 8
#: used until this device's rates are measured (this project's 2-core CPU, PoCL)
DEFAULT_RATES: dict[str, Any] = {"mf_s_per_unit": {"single_lens": 2e-9, "plenoptic": 2e-9}, "csr_s_per_nnz": 4e-9,
                                 "device_csr_s_per_nnz": None,
                                 "assembly_s_per_nnz": {"single_lens": 5e-7, "plenoptic": 1.5e-7}}
#: the layout of rates.json (rates of another layout are measured again)
RATES_FORMAT = 3
#: runs a cached matrix is expected to serve: a reconstruct is rarely run once (its repeats with
#: other settings, the frames of a sequence, a design study's variants reuse the same matrix), so
#: with a writable cache ``choose`` charges each run this share of the assembly
CACHED_RUNS = 3


def device_key(device=None) -> str:
    """Names the hardware the rates belong to: the OpenCL device (platform, name, driver,
    compute units) and the host's processor count."""
    parts = [f"cpus={os.cpu_count()}"]
    try:
        import pyopencl as cl

        from .opencl import choose_device
        dev = device if isinstance(device, cl.Device) else choose_device(device)
        parts += [dev.platform.name.strip(), dev.name.strip(), dev.driver_version.strip(),
                  f"units={dev.max_compute_units}"]
    except Exception:                   # noqa: BLE001 - no OpenCL: the host alone
        parts.append("no-opencl")
    return "|".join(parts)


@dataclass
class Rates:
    """Seconds per unit of work on one device: matrix-free (per ``product_work`` unit, per
    camera kind), a CSR forward plus adjoint per non-zero (host scipy, and on the device),
    assembly per non-zero (the plan, which both paths build, not counted).  Measured once per
    device (``measure``) and kept in the cache
    folder (``rates.json``)."""
    mf_s_per_unit: dict
    csr_s_per_nnz: float
    device_csr_s_per_nnz: float | None
    assembly_s_per_nnz: dict          # per camera kind (a rotated camera pays for its camera-frame matrix)
    measured: bool = False

    @staticmethod
    def for_device(device=None, cache=None, measure: bool = True) -> Rates:
        """This device's rates: from this process, else ``rates.json`` in the cache folder, else
        measured (``measure``; else ``DEFAULT_RATES``) and kept in both."""
        folder = _cache_root(cache)
        key = device_key(device)
        path = folder / "rates.json" if folder is not None else None
        if (key, path) in _RATES:
            return _RATES[key, path]
        table = {}
        if path is not None and path.is_file():
            try:
                table = json.loads(path.read_text())
            except (OSError, ValueError):
                table = {}
        entry = table.get(key) if isinstance(table, dict) else None
        if isinstance(entry, dict) and entry.get("format") == RATES_FORMAT:
            rates = Rates(entry["mf_s_per_unit"], entry["csr_s_per_nnz"], entry.get("device_csr_s_per_nnz"),
                          entry["assembly_s_per_nnz"], True)
            _RATES[key, path] = rates
            return rates
        if not measure:
            return Rates(**DEFAULT_RATES)
        rates = Rates.measure(device)
        if path is None:                      # no cache folder: kept for this process only
            _RATES[key, path] = rates
        if path is not None:
            from ...files.io import OutputError, write_json
            table = table if isinstance(table, dict) else {}
            table[key] = {"format": RATES_FORMAT, "mf_s_per_unit": rates.mf_s_per_unit,
                          "csr_s_per_nnz": rates.csr_s_per_nnz,
                          "device_csr_s_per_nnz": rates.device_csr_s_per_nnz,
                          "assembly_s_per_nnz": rates.assembly_s_per_nnz}
            try:
                write_json(path, table)
            except OutputError:
                pass
        return rates

    @staticmethod
    def measure(device=None) -> Rates:
        """Time a probe set-up (a 24³ volume, a 96² single-lens camera at 30°, a 128²
        plenoptic camera; 8² cells) matrix-free and assembled, a few seconds."""
        from ...scene.scene import Scene
        scene = Scene.from_dict(_probe_scene())
        mf, csr, dev_csr, asm = {}, [], [], {}
        for cam in scene.cameras:
            r = _probe_camera(cam, scene.volume, device)
            asm[cam.kind] = r["assembly"]
            csr.append(r["csr"])
            mf[cam.kind] = r["mf"]
            if r["device_csr"] is not None:
                dev_csr.append(r["device_csr"])
        return Rates(mf, float(np.median(csr)), float(np.median(dev_csr)) if dev_csr else None, asm, True)


_RATES: dict = {}                       # (device key, rates.json or None) -> rates read or measured in this process


def _probe_camera(cam, grid, device) -> dict:
    """Seconds per unit of one probe camera: assembly and CSR products per non-zero (host and
    device), matrix-free products per ``product_work`` unit (inf without OpenCL)."""
    rng = np.random.default_rng(0)
    cells = CameraCells(cam, grid)
    model = cells.model()             # the plan: both paths build it (a cached matrix needs none)
    t0 = time.perf_counter()
    M = assemble(model)
    out = {"assembly": (time.perf_counter() - t0) / max(M.nnz, 1), "mf": float("inf"), "device_csr": None}
    x = rng.random(cells.volume_shape).astype(np.float32)
    y = rng.random(cam.image_shape).astype(np.float32)
    out["csr"] = _product_time(AssembledOperator(M, cam.image_shape, cells.volume_shape), x, y) / M.nnz
    try:
        from ..system import SystemModel
        A = SystemModel(cam, grid, device=device, check_memory=False)
    except Exception:                   # noqa: BLE001 - no OpenCL device: the matrix-free path is not offered
        return out
    if not A.on_device:                 # the host path: no matrix-free products either
        return out
    import pyopencl.array as cla
    out["mf"] = _product_time(A, x, y) / product_work(cam, grid)
    dop = AssembledOperator(M, cam.image_shape, cells.volume_shape, queue=A.queue)
    out["device_csr"] = _product_time(dop, cla.to_device(A.queue, x), cla.to_device(A.queue, y), A.queue) / M.nnz
    return out


def _product_time(op, x, y, queue=None, repeats=3) -> float:
    """Best time of ``op.forward(x)`` and ``op.adjoint(y)`` (waiting for ``queue``)."""
    def product():
        op.forward(x)
        op.adjoint(y)
        if queue is not None:
            queue.finish()
    return _best(product, repeats)


def _best(f, repeats=3) -> float:
    f()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def _probe_scene() -> dict:
    def cam(name, kind, yaw, pixels, pitch):
        y = np.radians(yaw)
        c = {"name": name, "kind": kind, "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0],
             "detector": {"pixels": [pixels, pixels], "pitch": pitch},
             "model": {"angular_basis": "pillbox", "angular_samples": [8, 8]}}
        if kind == "single_lens":
            d = 1.0 / (1.0 / 30.0 - 1.0 / 31.3)
            c.update(position=[d * np.sin(y), 0.0, -d * np.cos(y)], lens={"focal_length": 30.0, "radius": 5.0})
            c["detector"]["distance"] = 31.3
        else:
            c.update(position=[0.0, 0.0, -828.0], lens={"focal_length": 105.0, "radius": 4.5},
                     microlens_array={"distance_from_lens": 112.0, "distance_to_detector": 2.2, "radius": 0.1,
                                      "focal_lengths": [2.8, 3.0, 3.2], "pattern": "hex"})
        return c
    return {"volume": {"shape": [24, 24, 24], "voxel_size": [2.0] * 3, "center": [0.0, 0.0, 0.0]},
            "camera": [cam("single", "single_lens", 30.0, 96, 0.04), cam("plenoptic", "plenoptic", 0.0, 128, 0.032)]}


def _cache_root(cache) -> Path | None:
    if cache is False or (isinstance(cache, AssemblyCache) and not cache.enabled):
        return None
    if isinstance(cache, AssemblyCache):
        assert cache.folder is not None
        return cache.folder.parent
    return default_cache_dir() if cache in (None, True) else Path(cache)


@dataclass
class Choice:
    """What ``backend = "auto"`` picked for one camera and why (one line)."""
    camera: str
    backend: str                     # "assembled" or "opencl"
    reason: str
    nnz_estimate: float
    seconds_assembled: float
    seconds_matrix_free: float


def choose(camera, grid, products: int = 200, cache=None, device=None, rates: Rates | None = None,
           host_bytes: float | None = None, device_bytes: float | None = None, on_device: bool = False,
           cells=None) -> Choice:
    """Matrix-free or assembled for one camera: the matrix must fit (``BUILD_BYTES_PER_NNZ``
    per estimated non-zero on the host while it is built; ``HELD_BYTES_PER_NNZ``, twice on a
    device with its transpose), then the faster to ``products`` forward+adjoint pairs.  A matrix
    in the cache costs no assembly; one to be built into a writable cache costs this run a
    ``CACHED_RUNS``-th of its assembly (the later runs load it), without a cache the whole."""
    from ..resources import gib, host_available
    store = AssemblyCache.of(cache)
    key = fingerprint(camera, grid, cells)
    cached_nnz = _cached_nnz(store, key)
    nnz = float(cached_nnz) if cached_nnz is not None else estimate_nnz(camera, grid)
    rates = rates or Rates.for_device(device, cache)
    have = host_available() if host_bytes is None else host_bytes
    mf_rate = rates.mf_s_per_unit.get(camera.kind, max(rates.mf_s_per_unit.values()))
    t_mf = products * mf_rate * product_work(camera, grid)
    csr_rate = rates.device_csr_s_per_nnz if (on_device and rates.device_csr_s_per_nnz) else rates.csr_s_per_nnz
    asm_rate = rates.assembly_s_per_nnz.get(camera.kind, max(rates.assembly_s_per_nnz.values()))
    t_build = 0.0 if cached_nnz is not None else asm_rate * nnz
    runs = CACHED_RUNS if cached_nnz is None and _cache_writable(store) else 1
    t_asm = t_build / runs + products * csr_rate * nnz
    held = HELD_BYTES_PER_NNZ * nnz * (2 if on_device else 1)
    need = held if cached_nnz is not None else build_bytes(camera, grid, nnz)
    size = f"{nnz / 1e6:.3g}M non-zeros{' (cached)' if cached_nnz is not None else ' (estimated)'}"
    if have is not None and need > 0.8 * have:
        return Choice(camera.name, "opencl", f"matrix-free: the matrix ({size}) needs about {gib(need)} of "
                      f"host memory, {gib(have)} available", nnz, t_asm, t_mf)
    if on_device and device_bytes is not None and held > 0.8 * device_bytes:
        return Choice(camera.name, "opencl", f"matrix-free: the matrix ({size}) needs about "
                      f"{gib(held)} of device memory, {gib(device_bytes)} there", nnz, t_asm, t_mf)
    if cached_nnz is not None:
        how = "from the cache"
    elif runs > 1:
        how = f"assembly ≈ {t_build:.1f} s shared by the {runs} runs the cached matrix serves"
    else:
        how = f"assembly ≈ {t_build:.1f} s counted whole ({'cache off' if not store.enabled else 'cache not writable'})"
    if t_asm < t_mf:
        return Choice(camera.name, "assembled", f"assembled: {size}, {how}, ≈ {t_asm:.1f} s for {products} "
                      f"products against ≈ {t_mf:.1f} s matrix-free", nnz, t_asm, t_mf)
    return Choice(camera.name, "opencl", f"matrix-free: ≈ {t_mf:.1f} s for {products} products against "
                  f"≈ {t_asm:.1f} s assembled ({size}, {how})", nnz, t_asm, t_mf)


def _cache_writable(store: AssemblyCache) -> bool:
    """Whether a matrix built now would be stored: the cache is on and its folder (or the
    nearest folder above it that exists, where it would be made) is writable."""
    if not store.enabled or store.folder is None:
        return False
    folder = Path(store.folder)
    while not folder.exists():
        if folder.parent == folder:
            return False
        folder = folder.parent
    return folder.is_dir() and os.access(folder, os.W_OK | os.X_OK)


def _cached_nnz(store: AssemblyCache, key: str) -> int | None:
    """The non-zeros of a matrix in this process or in the cache (its header only), or None."""
    M = _MEMORY.get(key)
    return int(M.nnz) if M is not None else store.nnz(key)
