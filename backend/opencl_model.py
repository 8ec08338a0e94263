"""OpenCL evaluation of a camera plan and the volume resampling (float32).

The 1-D footprints of every slice, lenslet, column and angular cell are
tabulated once as bands (a few MB: O(K·N_z·N_s·taps), never the 3-D system
matrix) from the same float64 formula as the reference; the kernels in
``kernels/camera.cl`` gather through them.  Buffers stay on the device
between forward and adjoint; ``forward_device``/``adjoint_device`` take and
return ``pyopencl.array.Array`` so iterative solvers never touch the host.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .cameras import CameraPlan
from .rotation import Resampling

KERNEL_DIR = Path(__file__).resolve().parent.parent / "kernels"
WORK_BUFFER_FLOATS = 1 << 21      # 8 MB per slice work buffer; more slices go in chunks
_CONTEXTS: dict = {}

NO_PLATFORM_HELP = ("no OpenCL platform found. Install one: `pip install pocl-binary-distribution` "
                    "(CPU, any Linux/macOS machine), or Debian's `apt install pocl-opencl-icd`, or "
                    "your GPU vendor's OpenCL driver")


class OpenCLUnavailable(RuntimeError):
    pass


def _cl():
    try:
        import pyopencl as cl
        import pyopencl.array  # noqa: F401
    except ImportError as e:
        raise OpenCLUnavailable(f"pyopencl is not installed ({e}); pip install pyopencl") from None
    return cl


def list_devices():
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.LogicError:
        platforms = []
    return [d for p in platforms for d in p.get_devices()]


def choose_device(spec=None):
    """``spec``: None (``$FLAME_TOMO_DEVICE``, else a GPU if present, else the CPU),
    'gpu', 'cpu', an index into ``list_devices()``, or a fragment of a device name."""
    cl = _cl()
    devices = list_devices()
    if not devices:
        raise OpenCLUnavailable(NO_PLATFORM_HELP)
    spec = spec if spec is not None else os.environ.get("FLAME_TOMO_DEVICE")
    if spec is None or spec == "":
        gpus = [d for d in devices if d.type & cl.device_type.GPU]
        return gpus[0] if gpus else devices[0]
    spec = str(spec)
    if spec.isdigit():
        i = int(spec)
        if i >= len(devices):
            raise OpenCLUnavailable(f"device index {i} out of range; devices: {[d.name for d in devices]}")
        return devices[i]
    kinds = {"gpu": cl.device_type.GPU, "cpu": cl.device_type.CPU}
    if spec.lower() in kinds:
        match = [d for d in devices if d.type & kinds[spec.lower()]]
    else:
        match = [d for d in devices if spec.lower() in d.name.lower()]
    if not match:
        raise OpenCLUnavailable(f"no OpenCL device matches {spec!r}; devices: {[d.name for d in devices]}")
    return match[0]


def context_for(device=None):
    """(context, queue, kernels by name), cached per device."""
    cl = _cl()
    dev = device if isinstance(device, cl.Device) else choose_device(device)
    key = dev.int_ptr
    if key not in _CONTEXTS:
        ctx = cl.Context([dev])
        queue = cl.CommandQueue(ctx)
        src = (KERNEL_DIR / "camera.cl").read_text()
        prg = cl.Program(ctx, src).build()
        kernels = {k.function_name: k for k in prg.all_kernels()}
        _CONTEXTS[key] = (ctx, queue, kernels)
    return _CONTEXTS[key]


# -- bands ---------------------------------------------------------------------

def _stacked_bands(transports, upload, rows=None, rows_T=None):
    """Forward and transposed bands of several ``Transport1D`` (one per slice or
    lenslet) with common tap counts, stacked; ``rows``/``rows_T`` pad each block's
    rows (lenslet patches differ in size; padded rows are zero)."""
    taps = max(t.taps() for t in transports)
    tapsT = max(t.taps(transpose=True) for t in transports)

    def stack(transpose, n_rows, n_taps):
        parts = [t.band(n_taps, transpose) for t in transports]
        n_rows = n_rows or max(p[0].shape[-1] for p in parts)
        width = max(p[1].shape[-1] for p in parts)
        J = np.zeros((len(parts), parts[0][0].shape[0], n_rows), np.int32)
        C = np.zeros((len(parts), parts[0][0].shape[0], n_rows, width), np.float32)
        for i, (j, c) in enumerate(parts):
            J[i, :, :j.shape[1]] = j
            C[i, :, :c.shape[1], :c.shape[2]] = c
        return upload(J), upload(C), width

    J, C, w = stack(False, rows, taps)
    JT, CT, wT = stack(True, rows_T, tapsT)
    return dict(J=J, C=C, taps=w, JT=JT, CT=CT, tapsT=wT)


def _permutation_strides(index_array: np.ndarray):
    """(base, strides) such that out[i] = in[base + i·strides] for an index array."""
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
    return base, st


class OpenCLCameraModel:
    def __init__(self, resampling: Resampling, plan: CameraPlan, device=None):
        cl = _cl()
        self.cl = cl
        self.ctx, self.queue, self.k = context_for(device)
        self.device = self.ctx.devices[0]
        self.rs, self.plan = resampling, plan
        self._upload = lambda a: cl.array.to_device(self.queue, np.ascontiguousarray(a))
        self._empty = lambda shape: cl.array.empty(self.queue, tuple(int(s) for s in shape), np.float32)
        self._setup_resampling()
        if plan.camera.kind == "single_lens":
            self._setup_slices(plan.camera.pixels[1])
        else:
            self._setup_slices(plan.array_grids[1].n)
            self._setup_lenslets()

    # -- set-up ------------------------------------------------------------------
    def _setup_resampling(self):
        rs = self.rs
        self.world_shape = rs.world_shape
        self.oversample = rs.oversample
        idx = np.arange(int(np.prod(rs.world_shape))).reshape(rs.world_shape)
        turned = np.ascontiguousarray(rs.quarter_turn(idx))
        self.coarse_shape = turned.shape
        self.perm_fwd = (turned.shape, _permutation_strides(turned))
        idxp = np.arange(idx.size).reshape(turned.shape)
        self.perm_adj = (rs.world_shape, _permutation_strides(np.ascontiguousarray(rs.quarter_turn_adjoint(idxp))))
        self.shears = []
        u = self._upload
        for sh in rs.shears:
            J, C, taps = sh.band()
            JT, CT, tapsT = sh.band(transpose=True)
            self.shears.append(dict(sh=sh, in_shape=tuple(g.n for g in sh.in_grid),
                                    out_shape=tuple(g.n for g in sh.out_grid),
                                    J=u(J), C=u(C.astype(np.float32)), taps=taps,
                                    JT=u(JT), CT=u(CT.astype(np.float32)), tapsT=tapsT))
        self.cam_shape = tuple(g.n for g in rs.out_grid)     # (s, t, z)
        ns, nt, nz = self.cam_shape
        idx = np.arange(ns * nt * nz).reshape(ns, nt, nz)
        self.to_zmajor = ((nz, ns, nt), _permutation_strides(np.transpose(idx, (2, 0, 1))))
        idxz = np.arange(ns * nt * nz).reshape(nz, ns, nt)
        self.from_zmajor = ((ns, nt, nz), _permutation_strides(np.transpose(idxz, (1, 2, 0))))

    def _setup_slices(self, nt_out):
        plan = self.plan
        self.nks, self.nkt = plan.weights.shape
        self.ns_out = plan.slices[0].s.dst.n
        self.nt_out = nt_out
        self.sband = _stacked_bands([sp.s for sp in plan.slices], self._upload)
        self.tband = _stacked_bands([sp.t for sp in plan.slices], self._upload)
        ns, nt, nz = self.cam_shape
        # slices go through in chunks so the per-slice work buffers stay bounded
        per_slice = max(self.nks, self.nkt) * ns * nt_out
        self.z_chunk = int(max(1, min(nz, WORK_BUFFER_FLOATS // per_slice)))
        self.T = self._empty((self.z_chunk, self.nkt, ns, nt_out))
        self.U = self._empty((self.z_chunk, max(self.nks, self.nkt), ns, nt_out))

    def _setup_lenslets(self):
        plan = self.plan
        lens = plan.lenslets
        nks, nkt = self.nks, self.nkt
        ps = max(l.src_s.stop - l.src_s.start for l in lens)
        pt = max(l.src_t.stop - l.src_t.start for l in lens)
        ds = max(l.dst_s.stop - l.dst_s.start for l in lens)
        dt = max(l.dst_t.stop - l.dst_t.start for l in lens)
        nas, nat = plan.array_grids[0].n, plan.array_grids[1].n
        ns, nt = plan.camera.pixels
        M = np.zeros((len(lens), ps, pt), np.float32)
        for m, l in enumerate(lens):
            M[m, :l.mask.shape[0], :l.mask.shape[1]] = l.mask
        S0 = np.array([l.src_s.start for l in lens], np.int32)
        T0 = np.array([l.src_t.start for l in lens], np.int32)
        if np.any(S0 + ps > nas) or np.any(T0 + pt > nat):
            raise AssertionError("array-plane grid too small for padded lenslet patches")
        D0s = np.array([l.dst_s.start for l in lens], np.int32)
        D0t = np.array([l.dst_t.start for l in lens], np.int32)
        u = self._upload
        sb = _stacked_bands([l.s for l in lens], u, rows=ds, rows_T=ps)
        tb = _stacked_bands([l.t for l in lens], u, rows=dt, rows_T=pt)
        self.lens = dict(n=len(lens), ps=ps, pt=pt, ds=ds, dt=dt, nas=nas, nat=nat,
                         Js=sb["J"], Cs=sb["C"], ts=sb["taps"], JsT=sb["JT"], CsT=sb["CT"], tsT=sb["tapsT"],
                         Jt=tb["J"], Ct=tb["C"], tt=tb["taps"], JtT=tb["JT"], CtT=tb["CT"], ttT=tb["tapsT"],
                         M=u(M), S0=u(S0), T0=u(T0), D0s=u(D0s), D0t=u(D0t))
        det_cover = _cover_lists([(l.dst_s, l.dst_t) for l in lens], (ns, nt))
        src_cover = _cover_lists([(l.src_s, l.src_t) for l in lens], (nas, nat))
        self.lens.update(det_cover=u(det_cover), det_max=det_cover.shape[-1],
                         src_cover=u(src_cover), src_max=src_cover.shape[-1])
        K = nks * nkt
        self.F = self._empty((K, nas, nat))
        self.Q = self._empty((len(lens), nks, ps, dt))

    # -- helpers -------------------------------------------------------------------
    def _permute(self, src, spec, refine=1):
        """Strided copy (quarter turns, transposes, flips); ``refine`` also splits each
        voxel into refine³ (out index // refine addresses the source)."""
        shape, (base, st) = spec
        shape = tuple(n * refine for n in shape)
        out = self._empty(shape)
        self.k["permute3"](self.queue, (shape[2], shape[1], shape[0]), None, src.data, out.data,
                          np.int32(shape[1]), np.int32(shape[2]), np.int32(base),
                          np.int32(st[0]), np.int32(st[1]), np.int32(st[2]), np.int32(refine))
        return out

    def _block_sum(self, fine):
        m = self.oversample
        out = self._empty(self.coarse_shape)
        n0, n1, n2 = self.coarse_shape
        self.k["block_sum3"](self.queue, (n2, n1, n0), None, fine.data, out.data,
                            np.int32(n1), np.int32(n2), np.int32(m))
        return out

    def _shear(self, src, s, adjoint):
        sh = s["sh"]
        in_shape, out_shape = (s["out_shape"], s["in_shape"]) if adjoint else (s["in_shape"], s["out_shape"])
        a = sh.axis
        outer = int(np.prod(in_shape[:a]))
        inner = int(np.prod(in_shape[a + 1:]))
        out = self._empty(out_shape)
        C, J, taps = (s["CT"], s["JT"], s["tapsT"]) if adjoint else (s["C"], s["J"], s["taps"])
        self.k["shear_axis"](self.queue, (inner, out_shape[a], outer), None, src.data, out.data,
                            C.data, J.data, np.int32(in_shape[a]), np.int32(out_shape[a]),
                            np.int32(inner), np.int32(taps))
        return out

    def _weights(self, w):
        return self._upload(np.asarray(w, np.float32))

    # -- device-resident operators --------------------------------------------------
    def resample_forward_device(self, x):
        v = self._permute(x, self.perm_fwd, self.oversample)
        for s in self.shears:
            v = self._shear(v, s, False)
        return v

    def resample_adjoint_device(self, v):
        for s in reversed(self.shears):
            v = self._shear(v, s, True)
        if self.oversample > 1:
            v = self._block_sum(v)
        return self._permute(v, self.perm_adj)

    def forward_device(self, x, weights, out=None):
        xz = self._permute(self.resample_forward_device(x), self.to_zmajor)
        y_int = self._camera_forward(xz, np.asarray(weights, np.float32))
        nt, ns = self.plan.camera.pixels[1], self.plan.camera.pixels[0]
        img = self._permute(y_int, ((1, nt, ns), (nt - 1, [0, -1, nt])))
        if out is not None:
            out[...] = img
            return out
        return img.reshape(nt, ns)

    def adjoint_device(self, y, weights, out=None):
        nt, ns = self.plan.camera.pixels[1], self.plan.camera.pixels[0]
        y_int = self._permute(y.reshape(1, nt, ns), ((1, ns, nt), ((nt - 1) * ns, [0, 1, -ns])))
        xz = self._camera_adjoint(y_int.reshape(ns, nt), np.asarray(weights, np.float32))
        x = self.resample_adjoint_device(self._permute(xz, self.from_zmajor))
        if out is not None:
            out[...] = x
            return out
        return x

    def forward(self, x, weights):
        xd = self._upload(np.asarray(x, np.float32))
        return self.forward_device(xd, weights).get()

    def adjoint(self, y, weights):
        yd = self._upload(np.asarray(y, np.float32))
        return self.adjoint_device(yd, weights).get()

    # -- camera stages ------------------------------------------------------------------
    def _chunks(self):
        nz = self.cam_shape[2]
        for z0 in range(0, nz, self.z_chunk):
            yield z0, min(self.z_chunk, nz - z0)

    def _t_filter(self, xz, z0, nzc):
        ns, nt_in = self.cam_shape[0], self.cam_shape[1]
        tb = self.tband
        self.k["t_filter"](self.queue, (self.nt_out, ns, nzc * self.nkt), None, xz.data, self.T.data,
                          tb["C"].data, tb["J"].data, np.int32(self.nkt), np.int32(ns),
                          np.int32(nt_in), np.int32(self.nt_out), np.int32(tb["taps"]),
                          np.float32(self.plan.slice_thickness), np.int32(z0))

    def _t_filter_adjoint(self, xz, z0, nzc):
        ns, nt_in = self.cam_shape[0], self.cam_shape[1]
        tb = self.tband
        self.k["t_filter_adjoint"](self.queue, (nt_in, ns, nzc), None, self.T.data, xz.data,
                                  tb["CT"].data, tb["JT"].data, np.int32(self.nkt), np.int32(ns),
                                  np.int32(nt_in), np.int32(self.nt_out), np.int32(tb["tapsT"]),
                                  np.float32(self.plan.slice_thickness), np.int32(z0))

    def _camera_forward(self, xz, w):
        """``w``: host aperture weights (n_ks, n_kt); only they are uploaded per call."""
        ns_in = self.cam_shape[0]
        sb = self.sband
        q = self.queue
        m = ns_in * self.nt_out
        if self.plan.camera.kind == "single_lens":
            W = self._weights(w)
            y = self._empty((self.ns_out, self.nt_out))
            for z0, nzc in self._chunks():
                self._t_filter(xz, z0, nzc)
                self.k["mix_cells"](q, (m, self.nks, nzc), None, self.T.data, self.U.data, W.data,
                                   np.int32(self.nks), np.int32(self.nkt), np.int32(m))
                self.k["s_gather_sum"](q, (_quads(self.nt_out), self.ns_out), None, self.U.data, y.data,
                                      sb["C"].data, sb["J"].data, np.int32(nzc), np.int32(self.nks),
                                      np.int32(ns_in), np.int32(self.ns_out), np.int32(self.nt_out),
                                      np.int32(sb["taps"]), np.int32(z0), np.int32(z0 > 0))
            return y
        L = self.lens
        Wn = self._weights(w * self.plan.array_norm)
        K = self.nks * self.nkt
        for z0, nzc in self._chunks():
            self._t_filter(xz, z0, nzc)
            self.k["s_gather_cells"](q, (_quads(L["nat"]), L["nas"], K), None, self.T.data, self.F.data,
                                    sb["C"].data, sb["J"].data, Wn.data, np.int32(nzc), np.int32(self.nks),
                                    np.int32(self.nkt), np.int32(ns_in), np.int32(L["nas"]),
                                    np.int32(L["nat"]), np.int32(sb["taps"]), np.int32(z0), np.int32(z0 > 0))
        self.k["lenslet_t"](q, (L["dt"], L["ps"], L["n"] * self.nks), None, self.F.data, self.Q.data,
                           L["Ct"].data, L["Jt"].data, L["M"].data, L["S0"].data, L["T0"].data,
                           np.int32(self.nks), np.int32(self.nkt), np.int32(L["nas"]), np.int32(L["nat"]),
                           np.int32(L["ps"]), np.int32(L["pt"]), np.int32(L["dt"]), np.int32(L["tt"]))
        ns, nt = self.plan.camera.pixels
        y = self._empty((ns, nt))
        self.k["lenslet_s"](q, (nt, ns), None, self.Q.data, y.data, L["Cs"].data, L["Js"].data,
                           L["det_cover"].data, L["D0s"].data, L["D0t"].data, np.int32(self.nks),
                           np.int32(L["ps"]), np.int32(L["ds"]), np.int32(L["dt"]), np.int32(ns),
                           np.int32(nt), np.int32(L["det_max"]), np.int32(L["ts"]))
        return y

    def _camera_adjoint(self, y, w):
        ns_in, nt_in, nz = self.cam_shape
        sb = self.sband
        q = self.queue
        xz = self._empty((nz, ns_in, nt_in))
        if self.plan.camera.kind == "single_lens":
            m = ns_in * self.nt_out
            WT = self._weights(w.T)
            for z0, nzc in self._chunks():
                self.k["s_scatter"](q, (_quads(self.nt_out), ns_in, nzc * self.nks), None, y.data,
                                   self.U.data, sb["CT"].data, sb["JT"].data, np.int32(ns_in),
                                   np.int32(self.ns_out), np.int32(self.nt_out), np.int32(sb["tapsT"]),
                                   np.int32(self.nks), np.int32(z0))
                self.k["mix_cells"](q, (m, self.nkt, nzc), None, self.U.data, self.T.data, WT.data,
                                   np.int32(self.nkt), np.int32(self.nks), np.int32(m))
                self._t_filter_adjoint(xz, z0, nzc)
            return xz
        L = self.lens
        ns, nt = self.plan.camera.pixels
        self.k["lenslet_s_adjoint"](q, (L["dt"], L["ps"], L["n"] * self.nks), None, y.data, self.Q.data,
                                   L["CsT"].data, L["JsT"].data, L["D0s"].data, L["D0t"].data,
                                   np.int32(self.nks), np.int32(L["ps"]), np.int32(L["dt"]),
                                   np.int32(ns), np.int32(nt), np.int32(L["tsT"]))
        K = self.nks * self.nkt
        self.k["lenslet_t_adjoint"](q, (L["nat"], L["nas"], K), None, self.Q.data, self.F.data,
                                   L["CtT"].data, L["JtT"].data, L["M"].data, L["src_cover"].data,
                                   L["S0"].data, L["T0"].data, np.int32(self.nks), np.int32(self.nkt),
                                   np.int32(L["nas"]), np.int32(L["nat"]), np.int32(L["ps"]),
                                   np.int32(L["pt"]), np.int32(L["dt"]), np.int32(L["src_max"]),
                                   np.int32(L["ttT"]))
        Wn = self._weights(w * self.plan.array_norm)
        for z0, nzc in self._chunks():
            self.k["s_scatter_cells"](q, (_quads(L["nat"]), ns_in, nzc * self.nkt), None, self.F.data,
                                     self.T.data, sb["CT"].data, sb["JT"].data, Wn.data, np.int32(self.nks),
                                     np.int32(self.nkt), np.int32(ns_in), np.int32(L["nas"]),
                                     np.int32(L["nat"]), np.int32(sb["tapsT"]), np.int32(z0))
            self._t_filter_adjoint(xz, z0, nzc)
        return xz


def _quads(n: int) -> int:
    """Work-items for ``n`` outputs handled four at a time."""
    return (n + 3) // 4


def _cover_lists(patches, shape) -> np.ndarray:
    """(n0, n1, max_cover) int32: indices of the patches covering each pixel, -1 padded."""
    count = np.zeros(shape, np.int32)
    for a, b in patches:
        count[a, b] += 1
    mc = max(int(count.max()), 1)
    out = -np.ones(shape + (mc,), np.int32)
    fill = np.zeros(shape, np.int32)
    for m, (a, b) in enumerate(patches):
        sub = fill[a, b]
        ii, jj = np.meshgrid(np.arange(a.start, a.stop), np.arange(b.start, b.stop), indexing="ij")
        out[ii, jj, sub] = m
        fill[a, b] += 1
    return out
