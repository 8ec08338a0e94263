"""A camera's system matrix, built in seconds from the plan's footprint tables.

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

``CameraCells`` answers what the solver asks of a camera without its plan (a matrix loaded
from the cache needs none) and builds the plan when a matrix must be assembled.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ...cameras import AngularCells, CameraPlan, StageFactory
from ...rotation import Resampling
from ...transport import _entries
from .threads import host_threads, map_threads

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
    from ...transport import band_taps, footprint_band
    alpha, offsets, src, dst, width, height, scale = sh._kernel()
    taps = band_taps(alpha, src, dst, width)
    per_row = int(np.prod(offsets.shape[1:])) * dst.n * taps
    n = max(1, min(offsets.shape[0], offsets.size * dst.n * taps // max(BAND_PIECE_ENTRIES, per_row)))
    pieces = map_threads(lambda o: footprint_band(alpha, o, src, dst, width, height, scale, taps),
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
        parts = map_threads(slices, np.array_split(np.arange(nz), min(nz, host_threads())))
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
        Bs, Bt, Ls, Lt = map_threads(lambda f: f(), [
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

        parts = map_threads(part, np.array_split(order, max(1, -(-len(lens) // g.batch))))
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

    indptrs = map_threads(block, range(n_blocks))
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


class ThroughPlanesMatrix(_Stage):
    """Camera-frame volume → detector through the occluders' planes (``plan.planes``) and
    the lenslet stage: per angular cell, the lenslets' block times each plane's times the
    slices' (the float64 reference's sparse blocks, scipy's products), summed over the cells."""

    def __init__(self, plan: CameraPlan, weights=None):
        self.plan, self.weights = plan, weights
        self.domain_shape, self.range_shape = plan.volume_shape, plan.detector_shape

    def with_weights(self, weights):
        return ThroughPlanesMatrix(self.plan, weights)

    def matrix(self, weights=None):
        from .. import reference
        sp = _sparse()
        light_field = reference.SlicesToLightField(self.plan, self.weights)
        planes = [reference.PlaneTransferStage(self.plan, i) for i in range(len(self.plan.planes))]
        lenses = reference.Lenslets(self.plan)
        per_lenslet = lenses.lenslet_matrices()
        M = sp.csr_matrix((int(np.prod(self.range_shape)), int(np.prod(self.domain_shape))))
        for (a, b), block in light_field.cell_matrices().items():
            for plane in planes:
                block = plane.cell_matrix(a, b) @ block
            M = M + lenses.cell_matrix(a, b, per_lenslet) @ block
        M = M.tocoo()
        row_map, col_map = self.maps or (None, None)
        rows = M.row if row_map is None else row_map[M.row]
        cols = M.col if col_map is None else col_map[M.col]
        shape = (M.shape[0] if row_map is None else row_map.size,
                 M.shape[1] if col_map is None else int(col_map.max()) + 1)
        return sp.csr_matrix((M.data, (rows, cols)), shape=shape)


class AssemblyStages(StageFactory):
    """The stage factory of ``Camera.stages`` whose stages are matrix builders (the lenslets'
    matrix is built after, and summed over, the light field's cells: no light field is held)."""
    resampling = ResamplingMatrix
    slices_to_image = SlicesToImageMatrix
    slices_to_light_field = SlicesToLightFieldMatrix
    lenslets = LensletsMatrix
    image_layout = ImageLayoutMatrix

    def through_planes(self, plan: CameraPlan) -> list:
        return [ThroughPlanesMatrix(plan)]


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
            from ...system import SystemModel
            self._model = SystemModel(self.camera, self.grid, backend="numpy", check_memory=False)
        return self._model
