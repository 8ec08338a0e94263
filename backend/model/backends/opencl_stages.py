"""OpenCL evaluation of the camera stages and the volume resampling (float32).

Each stage of a camera (``Camera.stages``) is a ``LinearOperator`` on
``pyopencl.array.Array``: ``DeviceStages`` makes them on one device, the
same set of stages as ``reference.STAGES`` makes in float64 numpy.  The 1-D
footprints of every slice, lenslet and angular cell are tabulated once as
bands (a few MB: O(K·N_z·N_s·taps), never the 3-D system matrix), computed
on the device from the reference's formula (``band_table``) and compacted to
their non-zero taps; the kernels in ``kernels/camera.cl`` gather through
them.  The rotation's shears tabulate their entries too where the tables fit
(``SHEAR_TABLE_FLOATS``, 2-4× faster on a CPU: ``shear_table``), else compute
them on the fly (``shear_axis``: at the paper's size the tables would be GBs).
Tables and work buffers live in
one small dataclass per stage; the arrays a call returns come from the
device's memory pool, so chaining stages allocates nothing new in steady
state and nothing goes through the host.  Host arrays given to a stage are
uploaded and the result downloaded (tests, ``dot_test``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..cameras import CameraPlan, StageFactory
from ..operators import LinearOperator
from ..resources import LIGHT_FIELD_FLOATS, SHEAR_TABLE_FLOATS, WORK_BUFFER_FLOATS
from ..rotation import Grid3, Resampling
from ..transport import band_taps
from .opencl import DeviceContext, _cl, device_context

# -- tables ----------------------------------------------------------------------

@dataclass
class Band:
    """A stack of 1-D band operators: output row ``r`` of block ``b`` is
    ``Σ_{tap < count[b, …, r]} coeffs[b, …, r, tap] · in[start[b, …, r] + tap]`` (camera.cl)."""
    start: object                   # int32 device array
    coeffs: object                  # float32 device array, ``taps`` entries per row
    taps: int
    count: object = None            # int32 device array: the row's taps up to its last non-zero one
                                    # (None: ``taps`` in every row, as the shear tables)


@dataclass
class BandPair:
    """A band operator and its transpose (rows over the sources), from the same entries."""
    forward: Band
    adjoint: Band


def _stacked_bands(transports, dc: DeviceContext, rows=None, rows_T=None) -> BandPair:
    """Forward and transposed bands of several ``Transport1D`` (one per slice or
    lenslet) with common tap counts, stacked; ``rows``/``rows_T`` pad each block's
    rows (lenslet patches differ in size; padded rows are zero).  The entries are
    computed on the device (``band_table``, the formula of ``transport.footprint_band``)."""
    tr = list(transports)
    alpha = np.array([t.alpha for t in tr])
    width = np.array([t.width for t in tr])
    sp, dp = np.array([t.src.pitch for t in tr]), np.array([t.dst.pitch for t in tr])
    sn, dn = np.array([t.src.n for t in tr]), np.array([t.dst.n for t in tr])
    reach = 0.5 * (dp + width) + 0.5 * np.abs(alpha) * sp
    # transport.band_taps, elementwise
    taps_T = np.minimum(np.ceil(2 * reach / dp).astype(np.int64) + 2, dn)
    point = np.abs(alpha) * sp <= 1e-9 * dp
    taps_F = np.where(point, sn, np.minimum(np.ceil(2 * reach / np.where(point, 1.0, np.abs(alpha) * sp))
                                            .astype(np.int64) + 2, sn))
    params = np.stack([alpha, width, np.array([t.height * t.scale for t in tr]), sp,
                       np.array([t.src.center for t in tr]), sn, dp, np.array([t.dst.center for t in tr]), dn,
                       np.zeros(len(tr)), np.zeros(len(tr))], axis=1)
    offsets = dc.upload_table(np.stack([np.asarray(t.offsets, float) for t in tr]).astype(dc.real))
    n_cells = offsets.shape[1]

    def stack(transpose, n_rows, taps) -> Band:
        own = np.minimum(taps, dn if transpose else sn)
        n_rows = int(n_rows or (sn if transpose else dn).max())
        P = params.copy()
        P[:, 9], P[:, 10] = own, int(transpose)
        P = dc.upload_table(P.astype(dc.real))
        size = (n_rows, n_cells, len(tr))
        # the footprint's tap count allows a cell of slack either side: the widest run of
        # non-zeros (S) is the width the band is compacted to; gathers then do only the work
        # the entries need and sum the same non-zero terms in the same order
        W = int(own.max())
        J = dc.work_buffer((len(tr), n_cells, n_rows), np.int32)
        S = dc.work_buffer((len(tr), n_cells, n_rows), np.int32)
        C = dc.work_buffer((len(tr), n_cells, n_rows, W))
        dc.launch("band_table", size, J, C, S, P, offsets, n_cells, n_rows, W)
        w = max(int(S.get().max()), 1)
        Jc = dc.work_buffer((len(tr), n_cells, n_rows), np.int32)
        Cc = dc.work_buffer((len(tr), n_cells, n_rows, w))
        dc.launch("band_compact", size, J, C, Jc, Cc, S, P, n_cells, n_rows, W, w)   # S: the counts now
        return Band(Jc, Cc, w, S)

    return BandPair(stack(False, rows, int(taps_F.max())), stack(True, rows_T, int(taps_T.max())))


@dataclass(frozen=True)
class StridedCopy:
    """``out[i0][i1][i2] = in[base + (i0/refine)·st0 + (i1/refine)·st1 + (i2/refine)·st2]``
    (quarter turns, transposes, flips; ``refine`` also splits each voxel refine³ times)."""
    shape: tuple[int, int, int]     # of the output, before refinement
    base: int
    strides: tuple[int, int, int]
    refine: int = 1

    @staticmethod
    def of(index_array: np.ndarray, refine: int = 1) -> StridedCopy:
        """The copy that reproduces ``in.ravel()[index_array]`` (a strided view of indices)."""
        a = np.asarray(index_array)
        base = int(a[0, 0, 0])
        st = []
        for ax in range(3):
            e = [0, 0, 0]
            if a.shape[ax] > 1:
                e[ax] = 1
                st.append(int(a[tuple(e)]) - base)
            else:
                st.append(0)
        n0, n1, n2 = (int(n) for n in a.shape)
        st0, st1, st2 = st
        return StridedCopy((n0, n1, n2), base, (st0, st1, st2), refine)

    @property
    def out_shape(self) -> tuple[int, int, int]:
        n0, n1, n2 = (n * self.refine for n in self.shape)
        return n0, n1, n2

    def run(self, dc: DeviceContext, src, out):
        n0, n1, n2 = self.out_shape
        st0, st1, st2 = self.strides
        if self.refine == 1 and abs(st2) != 1 and 1 in (abs(st0), abs(st1)):
            a = 0 if abs(st0) == 1 else 1      # a transpose: VEC x VEC tiles (camera.cl transpose3)
            v = dc.vector
            dc.launch("transpose3", (-(-(n0, n1)[a] // v), -(-n2 // v), (n1, n0)[a]), src, out, n0, n1, n2,
                      self.base, st0, st1, st2, a)
        else:
            dc.launch("permute3", (n1, n0), src, out, n1, n2, self.base, *self.strides, self.refine,
                      local0=dc.vector_local0)
        return out


# -- stages ----------------------------------------------------------------------

class DeviceStage(LinearOperator):
    """A float32 stage on one device.  ``_forward``/``_adjoint`` get device arrays and an
    optional device ``out`` of the right shape; host arrays are uploaded here."""
    dtype = np.dtype(np.float32)
    on_device = True

    def __init__(self, dc: DeviceContext):
        self.dc = dc

    def forward(self, x, out=None):
        return self._apply(super().forward, x, out, self.range_shape)

    def adjoint(self, y, out=None):
        return self._apply(super().adjoint, y, out, self.domain_shape)

    def _apply(self, method, a, out, out_shape):
        if isinstance(a, np.ndarray):
            return _into_host(out, method(self.dc.upload(a, np.float32), None).get())
        if out is not None and not (out.dtype == np.float32 and out.flags.c_contiguous
                                    and tuple(out.shape) == tuple(out_shape)):
            r = method(a, None)
            out[...] = r.reshape(out.shape)
            return out
        return method(a, out)

    def _out(self, out, shape):
        if out is None:
            return self.dc.empty(shape)
        return out

    def device_arrays(self):
        """The device arrays this stage holds (tables, work buffers), for memory reports."""
        return _arrays_in({k: v for k, v in vars(self).items() if k not in ("dc", "plan")})


def _grid_shape(grid: Grid3) -> tuple[int, int, int]:
    g0, g1, g2 = grid
    return (g0.n, g1.n, g2.n)


@dataclass
class ShearTables:
    """One shear of the resampling: its axis, the array shapes before/after, the geometry its
    entries are computed from (on the fly by ``shear_axis``, or once into ``band`` by
    ``shear_table``), the taps per row and, where they fit, the tabulated entries."""
    axis: int
    in_shape: tuple[int, int, int]
    out_shape: tuple[int, int, int]
    geometry: object                # device array of 12 reals (camera.cl shear_axis)
    n2: int                         # cells of the second of the two other axes
    taps: int                       # forward (rows: output cells)
    taps_T: int                     # adjoint (rows: input cells)
    band: BandPair | None = None    # the entries as tables, where they fit (shear_table)


def _shear_tables(dc: DeviceContext, sh) -> ShearTables:
    o1, o2 = sh.others
    g1, g2 = sh.in_grid[o1], sh.in_grid[o2]
    alpha, _, src, dst, sweep, height, scale = sh._kernel()
    G = np.array([sh.coeffs[0], g1.first, g1.pitch, sh.coeffs[1], g2.first, g2.pitch,
                  src.first, src.pitch, dst.first, dst.pitch, sweep, height * scale])
    return ShearTables(sh.axis, _grid_shape(sh.in_grid), _grid_shape(sh.out_grid), dc.upload_table(G.astype(dc.real)),
                       g2.n, band_taps(alpha, src, dst, sweep), band_taps(alpha, src, dst, sweep, transpose=True))


def _shear_table_floats(sh: ShearTables) -> int:
    return int(np.prod(sh.out_shape)) * (sh.taps + 1) + int(np.prod(sh.in_shape)) * (sh.taps_T + 1)


def _with_band(dc: DeviceContext, sh: ShearTables) -> ShearTables:
    """The shear with its entries tabulated on the device (the same values ``shear_axis``
    computes on the fly, so either path gives the same sums)."""
    a = sh.axis
    outer, inner = int(np.prod(sh.in_shape[:a])), int(np.prod(sh.in_shape[a + 1:]))
    bands = []
    for transpose, rows, taps in ((0, sh.out_shape[a], sh.taps), (1, sh.in_shape[a], sh.taps_T)):
        J = dc.work_buffer((outer * inner * rows,), np.int32)
        C = dc.work_buffer((outer * inner * rows, taps))
        dc.launch("shear_table", (inner, rows, outer), J, C, sh.geometry, sh.in_shape[a], sh.out_shape[a], inner,
                  sh.n2, taps, transpose)
        bands.append(Band(J, C, taps))
    return dataclasses.replace(sh, band=BandPair(bands[0], bands[1]))


@dataclass
class ResamplingTables:
    """The quarter turn with the voxel split (``turn``), its transpose after the block sum
    (``turn_back``) and the shears, in application order."""
    turn: StridedCopy
    turn_back: StridedCopy
    oversample: int
    coarse_shape: tuple[int, int, int]
    shears: list[ShearTables]


class DeviceResampling(DeviceStage):
    """World volume (x, y, z) → camera-frame volume (s, t, z).

    Forward reads the world volume, writes the turned and split volume (``permute3``),
    then one new array per shear (``shear_axis``).  Adjoint: the transposed shears,
    ``block_sum3`` when voxels were split, and the inverse turn."""

    def __init__(self, dc: DeviceContext, rs: Resampling):
        super().__init__(dc)
        idx = np.arange(int(np.prod(rs.world_shape))).reshape(rs.world_shape)
        turned = np.ascontiguousarray(rs.quarter_turn(idx))
        back = np.ascontiguousarray(rs.quarter_turn_adjoint(np.arange(idx.size).reshape(turned.shape)))
        shears = [_shear_tables(dc, sh) for sh in rs.shears]
        # tables where they fit (a product then reads its entries instead of computing them:
        # 2-4× faster shears on a CPU); the paper's rotated cameras compute them on the fly
        if sum(_shear_table_floats(sh) for sh in shears) <= SHEAR_TABLE_FLOATS:
            shears = [_with_band(dc, sh) for sh in shears]
        c0, c1, c2 = turned.shape
        self.tables = ResamplingTables(StridedCopy.of(turned, rs.oversample), StridedCopy.of(back),
                                       rs.oversample, (c0, c1, c2), shears)
        self.domain_shape = tuple(rs.world_shape)
        self.range_shape = tuple(g.n for g in rs.out_grid)

    def _shear(self, src, sh: ShearTables, adjoint: bool, out=None):
        out_shape = sh.in_shape if adjoint else sh.out_shape
        a = sh.axis
        outer, inner = int(np.prod(out_shape[:a])), int(np.prod(out_shape[a + 1:]))
        out = self._out(out, out_shape)
        if sh.band is not None:
            b = sh.band.adjoint if adjoint else sh.band.forward
            n_in, n_out = (sh.out_shape[a], sh.in_shape[a]) if adjoint else (sh.in_shape[a], sh.out_shape[a])
            self.dc.launch("shear_table_apply", (inner, out_shape[a], outer), src, out, b.coeffs, b.start,
                           n_in, n_out, inner, b.taps)
            return out
        self.dc.launch("shear_axis", (inner, out_shape[a], outer), src, out, sh.geometry,
                       sh.in_shape[a], sh.out_shape[a], inner, sh.n2, sh.taps_T if adjoint else sh.taps,
                       int(adjoint))
        return out

    def _forward(self, x, out):
        tb = self.tables
        shears = tb.shears
        v = tb.turn.run(self.dc, x, self._out(None if shears else out, tb.turn.out_shape))
        for i, sh in enumerate(shears):
            v = self._shear(v, sh, False, out if i == len(shears) - 1 else None)
        return v

    def _adjoint(self, v, out):
        tb = self.tables
        for sh in reversed(tb.shears):
            v = self._shear(v, sh, True)
        if tb.oversample > 1:
            coarse = self.dc.empty(tb.coarse_shape)
            n0, n1, n2 = tb.coarse_shape
            self.dc.launch("block_sum3", (n2, n1, n0), v, coarse, n1, n2, tb.oversample)
            v = coarse
        return tb.turn_back.run(self.dc, v, self._out(out, self.domain_shape))


@dataclass
class SliceTables:
    """The slice transports of a camera plan: bands along s and t (one block per slice,
    rows per cell), the transposes between the (s, t, z) volume and the z-major
    (z, s, t) layout the kernels read, and the slice thickness."""
    s: BandPair
    t: BandPair
    to_zmajor: StridedCopy
    from_zmajor: StridedCopy
    thickness: float
    cells: tuple[int, int]               # (n_ks, n_kt)
    image_plane: tuple[int, int]         # (n_s, n_t) of the target grid


@dataclass
class SliceWork:
    """Work buffers for ``z_chunk`` slices at a time: ``T`` (z, n_kt, n_s, n_t_out), the
    t-transported slices; ``U`` (z, n_ks, n_s, n_t_out), their cells mixed by the aperture
    weights (single lens only)."""
    z_chunk: int
    T: object
    U: object | None


def _slice_tables(dc: DeviceContext, plan: CameraPlan) -> SliceTables:
    ns, nt, nz = plan.volume_shape
    idx = np.arange(ns * nt * nz).reshape(ns, nt, nz)
    idxz = np.arange(ns * nt * nz).reshape(nz, ns, nt)
    nks, nkt = plan.weights.shape
    return SliceTables(_stacked_bands([sp.s for sp in plan.slices], dc),
                       _stacked_bands([sp.t for sp in plan.slices], dc),
                       StridedCopy.of(np.transpose(idx, (2, 0, 1))), StridedCopy.of(np.transpose(idxz, (1, 2, 0))),
                       float(plan.slice_thickness), (nks, nkt), plan.image_plane_shape)


def _slice_work(dc: DeviceContext, plan: CameraPlan, mixed: bool) -> SliceWork:
    ns, nt, nz = plan.volume_shape
    nks, nkt = plan.weights.shape
    nt_out = plan.image_plane_shape[1]
    # slices go through in chunks so the per-slice work buffers stay bounded
    per_slice = max(nks, nkt) * ns * nt_out
    z_chunk = int(max(1, min(nz, WORK_BUFFER_FLOATS // per_slice)))
    T = dc.work_buffer((z_chunk, nkt, ns, nt_out))
    U = dc.work_buffer((z_chunk, max(nks, nkt), ns, nt_out)) if mixed else None
    return SliceWork(z_chunk, T, U)


class _DeviceSliceTransport(DeviceStage):
    """Shared by the two slice transports: the camera-frame volume (s, t, z) is the
    domain; it is turned z-major, then the slices go through in chunks."""

    mixes_cells = False             # needs the work buffer U (cells merged before the s-transport)

    def __init__(self, dc, plan: CameraPlan, weights=None, tables=None, work=None):
        super().__init__(dc)
        self.plan = plan
        self.weights = np.asarray(plan.weights if weights is None else weights, np.float64)
        self.tables = tables or _slice_tables(dc, plan)
        self.work = work or _slice_work(dc, plan, self.mixes_cells)
        self.domain_shape = plan.volume_shape
        self._upload_weights()

    def _upload_weights(self):
        raise NotImplementedError

    def with_weights(self, weights):
        """The same transport with other aperture weights (a subset of cells); it shares
        every table and work buffer with this one."""
        return type(self)(self.dc, self.plan, weights, self.tables, self.work)

    def _chunks(self):
        nz = self.domain_shape[2]
        for z0 in range(0, nz, self.work.z_chunk):
            yield z0, min(self.work.z_chunk, nz - z0)

    def _zmajor(self, x):
        tb = self.tables
        return tb.to_zmajor.run(self.dc, x, self.dc.empty(tb.to_zmajor.out_shape))

    def _t_filter(self, xz, z0, nzc):
        ns, nt_in = self.domain_shape[:2]
        nkt, nt_out = self.tables.cells[1], self.tables.image_plane[1]
        b = self.tables.t.forward
        v = self.dc.vector                              # VEC columns by VEC rows a work-item
        self.dc.launch("t_filter", (-(-nt_out // v), -(-ns // v), nzc), xz, self.work.T, b.coeffs, b.start,
                       b.count, nkt, ns, nt_in, nt_out, b.taps, self.tables.thickness, z0)

    def _t_filter_adjoint(self, xz, z0, nzc, accumulate=False):
        ns, nt_in = self.domain_shape[:2]
        nkt, nt_out = self.tables.cells[1], self.tables.image_plane[1]
        b = self.tables.t.adjoint
        v = self.dc.vector                              # VEC columns by VEC rows a work-item
        self.dc.launch("t_filter_adjoint", (-(-nt_in // v), -(-ns // v), nzc), self.work.T, xz, b.coeffs, b.start,
                       b.count, nkt, ns, nt_in, nt_out, b.taps, self.tables.thickness, z0, int(accumulate))

    def _from_zmajor(self, xz, out):
        tb = self.tables
        return tb.from_zmajor.run(self.dc, xz, self._out(out, self.domain_shape))


class DeviceSlicesToImage(_DeviceSliceTransport):
    """Camera-frame volume → image plane [s, t], cells summed with the aperture weights.

    Forward per chunk of slices: ``t_filter`` (volume → ``work.T``), ``mix_cells``
    (``T`` → ``work.U`` with the weights ``W``), ``s_gather_sum`` (``U`` → the image,
    accumulated over chunks).  Adjoint: ``s_scatter`` (image → ``U``), ``mix_cells``
    with ``Wᵀ`` (``U`` → ``T``), ``t_filter_adjoint`` (``T`` → volume)."""

    mixes_cells = True

    def __init__(self, dc, plan, weights=None, tables=None, work=None):
        super().__init__(dc, plan, weights, tables, work)
        self.range_shape = plan.image_plane_shape

    def _upload_weights(self):
        self.W = self.dc.upload_table(self.weights.astype(np.float32))
        self.WT = self.dc.upload_table(self.weights.T.astype(np.float32))

    def _forward(self, x, out):
        xz = self._zmajor(x)
        ns_in = self.domain_shape[0]
        nks, nkt = self.tables.cells
        ns_out, nt_out = self.range_shape
        m = ns_in * nt_out
        b = self.tables.s.forward
        w = self.work
        y = self._out(out, self.range_shape)
        for z0, nzc in self._chunks():
            self._t_filter(xz, z0, nzc)
            self.dc.launch("mix_cells", (m, nks, nzc), w.T, w.U, self.W, nks, nkt, m)
            self.dc.launch_rows("s_gather_sum", (nt_out, ns_out), w.U, y, b.coeffs, b.start, b.count,
                                nzc, nks, ns_in, ns_out, nt_out, b.taps, z0, int(z0 > 0))
        return y

    def _adjoint(self, y, out):
        ns_in, nt_in, nz = self.domain_shape
        nks, nkt = self.tables.cells
        ns_out, nt_out = self.range_shape
        m = ns_in * nt_out
        b = self.tables.s.adjoint
        w = self.work
        xz = self.dc.empty((nz, ns_in, nt_in))
        for z0, nzc in self._chunks():
            self.dc.launch_rows("s_scatter", (nt_out, ns_in, nzc * nks), y, w.U, b.coeffs, b.start, b.count,
                                ns_in, ns_out, nt_out, b.taps, nks, z0)
            self.dc.launch("mix_cells", (m, nkt, nzc), w.U, w.T, self.WT, nkt, nks, m)
            self._t_filter_adjoint(xz, z0, nzc)
        return self._from_zmajor(xz, out)


class DeviceSlicesToLightField(_DeviceSliceTransport):
    """Camera-frame volume → light field at the image plane (n_ks, n_kt, n_s, n_t), each
    cell weighted by its aperture weight times ``plan.array_norm``.

    Forward per chunk: ``t_filter`` (volume → ``work.T``), ``s_gather_cells`` (``T`` →
    the light field, accumulated over chunks).  Adjoint: ``s_scatter_cells`` (light
    field → ``T``), ``t_filter_adjoint`` (``T`` → volume)."""

    def __init__(self, dc, plan, weights=None, tables=None, work=None):
        super().__init__(dc, plan, weights, tables, work)
        self.range_shape = plan.light_field_shape

    def _upload_weights(self):
        self.W = self.dc.upload_table((self.weights * self.plan.array_norm).astype(np.float32))

    def _forward(self, x, out):
        f = self._out(out, self.range_shape)
        self.forward_cells(self._zmajor(x), f, 0, self.range_shape[0])
        return f

    def forward_cells(self, xz, f, g0: int, ng: int):
        """The light field of the s-cells g0 .. g0+ng-1 (all their t-cells) into ``f`` (which
        holds those cells only), from the z-major volume ``xz``."""
        ns_in = self.domain_shape[0]
        nks, nkt, nas, nat = self.range_shape
        b = self.tables.s.forward
        for z0, nzc in self._chunks():
            self._t_filter(xz, z0, nzc)
            self.dc.launch_rows("s_gather_cells", (nat, nas, ng * -(-nkt // 2)), self.work.T, f, b.coeffs, b.start,
                                b.count, self.W, nzc, nks, nkt, ns_in, nas, nat, b.taps, z0, int(z0 > 0), g0 * nkt)

    def _adjoint(self, f, out):
        ns_in, nt_in, nz = self.domain_shape
        xz = self.dc.empty((nz, ns_in, nt_in))
        self.adjoint_cells(f, xz, 0, self.range_shape[0], False)
        return self._from_zmajor(xz, out)

    def adjoint_cells(self, f, xz, g0: int, ng: int, accumulate: bool):
        """The adjoint from the light field of the s-cells g0 .. g0+ng-1 (``f`` holds those
        only) into the z-major volume ``xz``, added to it with ``accumulate``."""
        ns_in = self.domain_shape[0]
        nks, nkt, nas, nat = self.range_shape
        b = self.tables.s.adjoint
        for z0, nzc in self._chunks():
            self.dc.launch_rows("s_scatter_cells", (nat, nzc, nkt * ns_in), f, self.work.T, b.coeffs,
                                b.start, b.count, self.W, nks, nkt, ns_in, nas, nat, b.taps, z0, g0, ng)
            self._t_filter_adjoint(xz, z0, nzc, accumulate)


@dataclass
class LensletTables:
    """Every lenslet μ: its source patch of the array plane at (``src_s0[μ]``,
    ``src_t0[μ]``), ``patch`` (p_s, p_t) padded, with the open ``mask``; its detector
    patch at (``dst_s0[μ]``, ``dst_t0[μ]``), ``det_patch`` (d_s, d_t) padded; the bands
    along s and t; per detector and per array pixel the lenslets covering it (-1
    padded, ``*_cover_max`` wide)."""
    count: int
    array_shape: tuple[int, int]
    patch: tuple[int, int]
    det_patch: tuple[int, int]
    s: BandPair
    t: BandPair
    mask: object
    mask_t: object                  # the mask transposed, (μ, p_t, p_s rounded up to whole vectors)
    src_s0: object
    src_t0: object
    dst_s0: object
    dst_t0: object
    det_rows: tuple                 # (R0, Rmu): per detector row the lenslets whose patch holds it
    src_columns: tuple              # (C0, Cmu): per array-plane column the lenslets whose patch holds it


class DeviceLenslets(DeviceStage):
    """The lenslet stage: light field at the array plane (n_ks, n_kt, n_as, n_at) →
    detector [s, t].

    Forward: ``lenslet_t`` (light field, masked → ``Q`` (μ, n_ks, p_s, d_t), the t-axis
    transport summed over t-cells), ``lenslet_s`` (``Q`` → detector, each pixel gathering
    from the lenslets covering it).  Adjoint: ``lenslet_s_adjoint`` (detector → ``Q``),
    ``lenslet_t_adjoint`` (``Q`` → light field)."""

    def __init__(self, dc: DeviceContext, plan: CameraPlan):
        super().__init__(dc)
        lens = plan.lenslets
        ps = max(l.src_s.stop - l.src_s.start for l in lens)
        pt = max(l.src_t.stop - l.src_t.start for l in lens)
        ds = max(l.dst_s.stop - l.dst_s.start for l in lens)
        dt = max(l.dst_t.stop - l.dst_t.start for l in lens)
        assert plan.array_grids is not None, "the lenslet stage needs a plenoptic plan (array_grids)"
        nas, nat = plan.array_grids[0].n, plan.array_grids[1].n
        ns, nt = plan.detector_shape
        M = np.zeros((len(lens), ps, pt), np.float32)
        for m, l in enumerate(lens):
            M[m, :l.mask.shape[0], :l.mask.shape[1]] = l.mask
        S0 = np.array([l.src_s.start for l in lens], np.int32)
        T0 = np.array([l.src_t.start for l in lens], np.int32)
        if np.any(S0 + ps > nas) or np.any(T0 + pt > nat):
            raise AssertionError("array-plane grid too small for padded lenslet patches")
        ps_pad = -(-ps // dc.vector) * dc.vector
        MT = np.zeros((len(lens), pt, ps_pad), np.float32)
        MT[:, :, :ps] = M.transpose(0, 2, 1)
        u = dc.upload_table
        R0, Rmu = _row_lists([l.dst_s for l in lens], ns)
        C0, Cmu = _row_lists([l.src_t for l in lens], nat)
        self.tables = LensletTables(
            len(lens), (nas, nat), (ps, pt), (ds, dt),
            _stacked_bands([l.s for l in lens], dc, rows=ds, rows_T=ps),
            _stacked_bands([l.t for l in lens], dc, rows=dt, rows_T=pt),
            u(M), u(MT), u(S0), u(T0), u(np.array([l.dst_s.start for l in lens], np.int32)),
            u(np.array([l.dst_t.start for l in lens], np.int32)),
            (u(R0), u(Rmu)), (u(C0), u(Cmu)))
        self.cells = tuple(plan.weights.shape)
        # Q (μ, n_ks, p_s, d_t padded); in the adjoint its rows fastest: (μ, n_ks, d_t, p_s padded)
        self.dt_pad, self.ps_pad = -(-dt // dc.vector) * dc.vector, ps_pad
        self.Q = dc.work_buffer((len(lens), self.cells[0], max(ps * self.dt_pad, dt * ps_pad)))
        self.domain_shape = plan.array_light_field_shape
        self.range_shape = plan.detector_shape

    def _forward(self, f, out):
        self.t_forward(f, 0, self.cells[0])
        return self.s_forward(out)

    def t_forward(self, f, g0: int, ng: int):
        """``Q`` of the s-cells g0 .. g0+ng-1 from their light field ``f`` (those cells only)."""
        L, (nks, nkt) = self.tables, self.cells
        (nas, nat), (ps, pt) = L.array_shape, L.patch
        b, ps_pad = L.t.adjoint, self.ps_pad         # the transposed band: each entry used once (camera.cl)
        n, tile = L.count * ng, 4 * self.dc.vector     # outputs along t per work-item (camera.cl TILE)
        self.dc.launch("lenslet_t", (n, -(-ps // self.dc.vector), -(-self.dt_pad // tile)), f, self.Q, b.coeffs,
                       b.start, b.count, L.mask_t, L.src_s0, L.src_t0, nks, nkt, nas, nat, ps, ps_pad, pt,
                       self.dt_pad, b.taps, g0, ng, n, local0=self.dc.vector_local0)

    def s_forward(self, out):
        """The detector image from ``Q``."""
        L, nks = self.tables, self.cells[0]
        ps, ds = L.patch[0], L.det_patch[0]
        ns, nt = self.range_shape
        y = self._out(out, self.range_shape)
        b = L.s.forward
        self.dc.launch("lenslet_s", (ns,), self.Q, y, b.coeffs, b.start, b.count, *L.det_rows, L.dst_s0, L.dst_t0,
                       nks, ps, ds, self.dt_pad, ns, nt, b.taps)
        return y

    def _adjoint(self, y, out):
        self.s_adjoint(y)
        f = self._out(out, self.domain_shape)
        self.t_adjoint(f, 0, self.cells[0])
        return f

    def s_adjoint(self, y):
        """``Q`` from the detector image."""
        L, nks = self.tables, self.cells[0]
        ps, dt, ps_pad = L.patch[0], L.det_patch[1], self.ps_pad
        ns, nt = self.range_shape
        self.dc.launch("lenslet_s_adjoint", (ps_pad, L.count * nks), y, self.Q, L.s.adjoint.coeffs,
                       L.s.adjoint.start, L.s.adjoint.count, L.dst_s0, L.dst_t0, nks, ps, ps_pad, dt, ns, nt,
                       L.s.adjoint.taps)

    def t_adjoint(self, f, g0: int, ng: int):
        """The light field of the s-cells g0 .. g0+ng-1 (``f`` holds those only) from ``Q``."""
        L, (nks, nkt) = self.tables, self.cells
        (nas, nat), (ps, pt), dt = L.array_shape, L.patch, L.det_patch[1]
        b = L.t.adjoint
        self.dc.fill_zero(f, ng * nkt * nas * nat)
        self.dc.launch("lenslet_t_adjoint", (nat, nkt), self.Q, f, b.coeffs, b.start, b.count, L.mask_t,
                       *L.src_columns, L.src_s0, L.src_t0, nks, nkt, nas, nat, ps, self.ps_pad, pt, dt,
                       b.taps, g0, ng)


class DevicePlaneTransfer(DeviceStage):
    """The light field on the ``index``-th occluders' plane → the next plane's
    (``plan.planes[index]``): ``plane_t`` (the plane's transmission, each cell's t-band)
    then ``plane_s`` (each cell's s-band, times the next plane's normalization); the adjoint
    through the transposed bands in the other order."""

    def __init__(self, dc: DeviceContext, plan: CameraPlan, index: int):
        super().__init__(dc)
        p = plan.planes[index]
        self.s, self.t = _stacked_bands([p.s], dc), _stacked_bands([p.t], dc)
        self.mask = dc.upload_table(np.asarray(p.mask, np.float32))
        self.norm = float(p.norm)
        self.domain_shape, self.range_shape = plan.transfer_shapes(index)
        nks, nkt, nps, _ = self.domain_shape
        self.work = dc.work_buffer((nks * nkt, nps, self.range_shape[3]))   # t done, s not

    def _forward(self, f, out):
        nks, nkt, nps, npt = self.domain_shape
        nas, nat = self.range_shape[2:]
        b, c = self.t.forward, nks * nkt
        self.dc.launch("plane_t", (nat, nps, c), f, self.work, b.coeffs, b.start, b.count, self.mask,
                       nkt, nps, npt, nat, b.taps, 1, 0)
        y = self._out(out, self.range_shape)
        b = self.s.forward
        self.dc.launch("plane_s", (nat, nas, c), self.work, y, b.coeffs, b.start, b.count, nkt, nat, nps, nas,
                       b.taps, self.norm)
        return y

    def _adjoint(self, g, out):
        nks, nkt, nps, npt = self.domain_shape
        nas, nat = self.range_shape[2:]
        b, c = self.s.adjoint, nks * nkt
        self.dc.launch("plane_s", (nat, nps, c), g, self.work, b.coeffs, b.start, b.count, nkt, nat, nas, nps,
                       b.taps, self.norm)
        f = self._out(out, self.domain_shape)
        b = self.t.adjoint
        self.dc.launch("plane_t", (npt, nps, c), self.work, f, b.coeffs, b.start, b.count, self.mask,
                       nkt, nps, nat, npt, b.taps, 0, 1)
        return f


class DeviceSlicesThroughLenslets(DeviceStage):
    """Camera-frame volume → detector through the microlens array: the slice transport to
    the array plane and the lenslet stage in one, the light field held for ``group`` s-cells
    at a time (``F``: group × n_kt array-plane images), so that a large camera's model never
    holds the whole K·N_a light field (the paper-size plenoptic camera: 1.1 GB of it).  Each
    group repeats the t-axis transport of the slices, a small part of the work.  The same
    operator as ``lenslets ∘ slices_to_light_field``, to float32 summation order."""

    def __init__(self, lf: DeviceSlicesToLightField, lens: DeviceLenslets, group: int, F=None):
        super().__init__(lf.dc)
        self.lf, self.lens, self.group = lf, lens, int(group)
        nks, nkt, nas, nat = lf.range_shape
        self.F = F if F is not None else lf.dc.work_buffer((self.group, nkt, nas, nat))
        self.domain_shape, self.range_shape = lf.domain_shape, lens.range_shape

    def with_weights(self, weights):
        """The same stage with other aperture weights (a subset of cells); shares every buffer."""
        return DeviceSlicesThroughLenslets(self.lf.with_weights(weights), self.lens, self.group, self.F)

    def _groups(self):
        nks = self.lf.range_shape[0]
        for g0 in range(0, nks, self.group):
            yield g0, min(self.group, nks - g0)

    def _forward(self, x, out):
        xz = self.lf._zmajor(x)
        for g0, ng in self._groups():
            self.lf.forward_cells(xz, self.F, g0, ng)
            self.lens.t_forward(self.F, g0, ng)
        return self.lens.s_forward(out)

    def _adjoint(self, y, out):
        self.lens.s_adjoint(y)
        ns_in, nt_in, nz = self.domain_shape
        xz = self.dc.empty((nz, ns_in, nt_in))
        for g0, ng in self._groups():
            self.lens.t_adjoint(self.F, g0, ng)
            self.lf.adjoint_cells(self.F, xz, g0, ng, g0 > 0)
        return self.lf._from_zmajor(xz, out)

    def device_arrays(self):
        return _arrays_in([self.lf.device_arrays(), self.lens.device_arrays(), self.F])


class DeviceImageLayout(DeviceStage):
    """Internal detector array [s, t] → upright image (rows, cols), rows along +t and
    columns along -s (``permute3``)."""

    def __init__(self, dc: DeviceContext, plan: CameraPlan):
        super().__init__(dc)
        ns, nt = plan.detector_shape
        self.domain_shape, self.range_shape = (ns, nt), (nt, ns)
        # image[r][c] = internal[ns-1-c][r];  internal[s][t] = image[t][ns-1-s]
        self.to_image = StridedCopy((1, nt, ns), (ns - 1) * nt, (0, 1, -nt))
        self.from_image = StridedCopy((1, ns, nt), ns - 1, (0, -1, ns))

    def _forward(self, x, out):
        return self.to_image.run(self.dc, x, self._out(out, self.range_shape))

    def _adjoint(self, y, out):
        return self.from_image.run(self.dc, y, self._out(out, self.domain_shape))


class DeviceStages(StageFactory):
    """The OpenCL back-end's stage factory (``Camera.stages``) on one device."""

    def __init__(self, device=None):
        self.dc = device_context(device)

    def resampling(self, rs: Resampling) -> DeviceResampling:
        return DeviceResampling(self.dc, rs)

    def slices_to_image(self, plan: CameraPlan) -> DeviceSlicesToImage:
        return DeviceSlicesToImage(self.dc, plan)

    def slices_to_light_field(self, plan: CameraPlan) -> DeviceSlicesToLightField:
        return DeviceSlicesToLightField(self.dc, plan)

    def lenslets(self, plan: CameraPlan) -> DeviceLenslets:
        return DeviceLenslets(self.dc, plan)

    def through_lenslets(self, plan: CameraPlan) -> list:
        """Camera-frame volume → detector through the microlens array: ``[lenslets,
        slices_to_light_field]``, or where their light field would exceed
        ``LIGHT_FIELD_FLOATS`` one stage holding it a group of s-cells at a time."""
        lf, lens = self.slices_to_light_field(plan), self.lenslets(plan)
        nks, nkt, nas, nat = plan.light_field_shape
        if nks * nkt * nas * nat <= LIGHT_FIELD_FLOATS:
            return [lens, lf]
        return [DeviceSlicesThroughLenslets(lf, lens, max(1, LIGHT_FIELD_FLOATS // (nkt * nas * nat)))]

    def plane_transfer(self, plan: CameraPlan, index: int) -> DevicePlaneTransfer:
        return DevicePlaneTransfer(self.dc, plan, index)

    def image_layout(self, plan: CameraPlan) -> DeviceImageLayout:
        return DeviceImageLayout(self.dc, plan)


def _into_host(out, value):
    if out is None:
        return value
    out[...] = value
    return out


def _arrays_in(value, seen=None) -> list:
    """Every pyopencl array inside ``value`` (dataclasses, dicts, lists), each once."""
    cla = _cl().array
    seen = set() if seen is None else seen
    out = []
    if isinstance(value, cla.Array):
        if id(value) not in seen:
            seen.add(id(value))
            out.append(value)
    elif hasattr(value, "__dataclass_fields__"):
        out += _arrays_in(vars(value), seen)
    elif isinstance(value, dict):
        for v in value.values():
            out += _arrays_in(v, seen)
    elif isinstance(value, (list, tuple)):
        for v in value:
            out += _arrays_in(v, seen)
    return out


def _row_lists(rows, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row 0 .. n-1, the patches (ranges of rows) that hold it, ascending: CSR as
    (start (n + 1,), patch indices), int32."""
    lo = np.array([r.start for r in rows], np.int64)
    hi = np.array([r.stop for r in rows], np.int64)
    length = hi - lo
    patch = np.repeat(np.arange(len(rows)), length)
    row = np.repeat(lo - np.cumsum(length) + length, length) + np.arange(int(length.sum()))
    order = np.argsort(row, kind="stable")            # by row, patches ascending within each
    start = np.zeros(n + 1, np.int64)
    np.add.at(start, row + 1, 1)
    return np.cumsum(start).astype(np.int32), patch[order].astype(np.int32)
