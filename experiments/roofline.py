"""``bench roofline``: where the matrix-free time goes.  One forward and one adjoint of each
camera of a problem, per kernel (OpenCL profiling events), per stage (host wall time around
each stage, so the gap to its kernels is host work and launch overhead), transfers and pool
allocations; the model build split into its steps; and each kernel's roofline floor.

The floor of a kernel is max(bytes / bandwidth, flops / peak), with the bytes it must move
(every input it reads once, its tables and its output; counted from the launch sizes, not the
cache traffic it really makes) and the multiply-adds its loops do.  The limits are the run
device's: on a CPU device this CPU's, measured here (numpy copy bandwidth, numpy float32
matmul peak); on any other device an H100 SXM's from its datasheet (3.35 TB/s HBM3,
67 TFLOP/s fp32 without tensor cores), which is also given beside every row.  A benchmark,
not a test; the profiling queue is created for this run only.
"""
from __future__ import annotations

import time
from collections import defaultdict
from typing import Any

import numpy as np

from .bench import assembled_problem

#: flops of one footprint entry computed on the fly (camera.cl footprint_entry: two edges, two
#: antiderivatives of the trapezoid, their difference and scale; in double where available)
SHEAR_ENTRY_FLOPS = 30
H100_SXM = {"name": "H100 SXM (datasheet)", "bandwidth": 3.35e12, "peak": 67e12}
#: the kernels of camera.cl that only build a model's tables: no product launches them
BUILD_KERNELS = frozenset({"band_table", "band_compact", "shear_table"})


def machine_limits(size_mb: int = 256, repeats: int = 5) -> dict:
    """This CPU's memory bandwidth (numpy copy: read + write) and float32 peak (numpy matmul)."""
    a = np.ones(size_mb * (1 << 20) // 4, np.float32)
    b = np.empty_like(a)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - t0)
    bandwidth = 2 * a.nbytes / best
    n = 2048
    m = np.random.default_rng(0).random((n, n), dtype=np.float32)
    m @ m
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        m @ m
        best = min(best, time.perf_counter() - t0)
    return {"name": "this CPU (measured)", "bandwidth": bandwidth, "peak": 2 * n ** 3 / best}


def device_limits(dev) -> dict:
    """The limits the floor is taken from: this CPU's, measured, for a CPU device; the H100
    SXM's datasheet numbers for any other device."""
    if device_type(dev) == "CPU":
        return machine_limits()
    return {**H100_SXM, "name": "H100 SXM (datasheet; the device is not a CPU)"}


def device_type(dev) -> str:
    """'CPU', 'GPU', 'ACCELERATOR' or 'other'."""
    import pyopencl as cl
    for kind in ("CPU", "GPU", "ACCELERATOR"):
        if dev.type & getattr(cl.device_type, kind):
            return kind
    return "other"


def _resampling_cost(name: str, size: tuple, s: list, args: tuple) -> tuple[float, float] | None:
    """The resampling kernels' (bytes, flops): permutes, block sums, shears."""
    f4 = 4.0
    if name == "permute3":                         # a work-item per output row
        n = float(size[0] if size[0] <= s[0] else s[0]) * size[1] * s[1]
        m = s[6]
        return f4 * (n + n / m ** 3), 0.0
    if name == "transpose3":
        return 8.0 * s[0] * s[1] * s[2], 0.0
    if name == "fill":                             # DeviceContext.fill_zero: one buffer fill
        return 4.0 * size[0], 0.0
    if name == "block_sum3":
        n = float(np.prod(size))
        m = s[2]
        return f4 * n * (1 + m ** 3), n * m ** 3
    if name == "shear_axis":                       # entries computed on the fly: no tables read
        n_in, n_out, inner, n2, taps, transpose = s
        outer, rows = size[2], size[1]
        n = float(inner * rows * outer)
        cols = n_out if transpose else n_in
        return f4 * (n + outer * cols * inner), (2.0 + SHEAR_ENTRY_FLOPS) * taps * n
    if name == "shear_table_apply":
        n_in, n_out, inner, taps = s
        outer = size[2]
        n = float(inner * n_out * outer)
        return f4 * (n + outer * n_in * inner + n * (taps + 1)), 2.0 * taps * n
    return None


#: host copies of the band counts and masks a cost reads, by buffer (cleared per camera)
_HOST: dict = {}


def _host(buf) -> np.ndarray:
    """A device table as a host array, fetched once per buffer."""
    key = id(buf)
    if key not in _HOST:
        _HOST[key] = (buf.get() if hasattr(buf, "get") else np.asarray(buf), buf)   # holds buf: id stays its
    return _HOST[key][0]


def _taps(counts, start: int, rows: int) -> float:
    """The non-zero taps of ``rows`` consecutive band rows from ``start`` (camera.cl's counts):
    the multiply-adds a gather does per output vector."""
    return float(_host(counts).ravel()[start:start + rows].sum())


def _slice_cost(name: str, size: tuple, s: list, args: tuple) -> tuple[float, float] | None:
    """The slice kernels' (bytes, flops): t filters, cell mixing, s gathers and scatters.  A
    band's bytes are its rows' entries, start and count; its flops its non-zero taps."""
    f4 = 4.0
    if name == "t_filter":
        nkt, ns, nt_in, nt_out, taps, _, z0 = s
        nzc = size[2]                                             # (column blocks, row blocks, slices)
        rows = nzc * nkt * nt_out
        n = float(rows * ns)
        return (f4 * (n + nzc * ns * nt_in + rows * (taps + 2)),
                2.0 * ns * _taps(args[4], z0 * nkt * nt_out, rows) + n)
    if name == "t_filter_adjoint":
        nkt, ns, nt_in, nt_out, taps, _, z0, acc = s
        nzc = size[2]                                             # (column blocks, row blocks, slices)
        rows = nzc * nkt * nt_in
        n = float(nzc * ns * nt_in)
        return (f4 * (n * (1 + acc) + nzc * nkt * ns * nt_out + rows * (taps + 2)),
                2.0 * ns * _taps(args[4], z0 * nkt * nt_in, rows) + n)
    if name == "mix_cells":
        na, nb, m = s
        nzc = size[2]
        n = float(m * na * nzc)
        return f4 * (n + m * nb * nzc + na * nb), 2.0 * nb * n
    if name == "s_gather_sum":
        nz, nks, ns_in, ns_out, nt, taps, z0, acc = s
        rows = nz * nks * ns_out
        return (f4 * (ns_out * nt * (1 + acc) + nz * nks * ns_in * nt + rows * (taps + 2)),
                2.0 * nt * _taps(args[4], z0 * nks * ns_out, rows))
    if name == "s_scatter":
        ns_in, ns_out, nt, taps, nks, z0 = s
        rows = size[2] * ns_in
        return (f4 * (rows * nt + ns_out * nt + rows * (taps + 2)),
                2.0 * nt * _taps(args[4], z0 * nks * ns_in, rows))
    if name == "s_gather_cells":
        nz, nks, nkt, ns_in, ns_out, nt, taps, z0, acc, k0 = s
        counts = _host(args[4]).reshape(-1, nks, ns_out)[z0:z0 + nz].sum(axis=(0, 2))      # per s-cell
        n_cells = size[2] // ((nkt + 1) // 2) * nkt                                       # t-cells in pairs
        weights = _host(args[5]).ravel()
        cells = [k for k in range(k0, min(k0 + n_cells, weights.size)) if weights[k] != 0]
        n = float(n_cells * ns_out * nt)
        return (f4 * (n * (1 + acc) + nz * nkt * ns_in * nt + nz * nks * ns_out * (taps + 2)),
                2.0 * nt * float(sum(counts[k // nkt] for k in cells)) + (1.0 + acc) * n)
    if name == "s_scatter_cells":
        nks, nkt, ns_in, ns_out, nt, taps, z0, g0, ng = s
        nzc = size[1]
        counts = _host(args[4]).reshape(-1, nks, ns_in)[z0:z0 + nzc, g0:g0 + ng].sum(axis=(0, 2))
        open_ = _host(args[5]).ravel()[:nks * nkt].reshape(nks, nkt)[g0:g0 + ng] != 0
        return (f4 * (nzc * nkt * ns_in * nt + ng * nkt * ns_out * nt + nzc * ng * ns_in * (taps + 2)),
                2.0 * nt * float((counts[:, None] * open_).sum()) + 2.0 * nzc * nkt * ns_in * nt)
    return None


def _lenslet_cost(name: str, size: tuple, s: list, args: tuple) -> tuple[float, float] | None:
    """The lenslet kernels' (bytes, flops), forward and adjoint; the t-axis bands' taps are
    counted where the lenslet's mask is open (the kernels skip the rest)."""
    f4 = 4.0
    if name == "lenslet_t":
        nks, nkt, nas, nat, ps, ps_pad, pt, dt, taps, g0, ng, n_items = s
        L = _host(args[5]).size // (pt * ps_pad)
        open_ = _host(args[5]).reshape(L, pt, ps_pad) != 0                       # the mask transposed
        work = np.einsum("mts,mt->", open_, _host(args[4]).reshape(L, nkt, pt).sum(axis=1))
        return (f4 * (L * ng * ps * dt + ng * nkt * nas * nat + L * ps * pt + L * nkt * pt * (taps + 2)),
                3.0 * ng * float(work))
    if name == "lenslet_s":
        nks, ps, ds, dt_pad, ns, nt, taps = s
        R0 = _host(args[5]).ravel().astype(np.int64)
        mus = _host(args[6]).ravel().astype(np.int64)[:R0[-1]]
        L = _host(args[4]).size // (nks * ds)
        rows = np.repeat(np.arange(len(R0) - 1), np.diff(R0))                  # detector row of each entry
        ls = np.clip(rows - _host(args[7]).ravel().astype(np.int64)[mus], 0, ds - 1)
        work = _host(args[4]).reshape(L, nks, ds)[mus, :, ls].sum()
        return (f4 * (ns * nt + L * nks * ps * dt_pad + mus.size + ns + L * nks * ds * (taps + 2)),
                2.0 * dt_pad * float(work))
    if name == "lenslet_s_adjoint":
        nks, ps, ps_pad, dt, ns, nt, taps = s
        rows = size[1] * ps                                                     # (ps_pad, L·n_ks)
        return (f4 * (size[1] * dt * ps_pad + ns * nt + rows * (taps + 2)),
                2.0 * dt * _taps(args[4], 0, rows))
    if name == "lenslet_t_adjoint":
        nks, nkt, nas, nat, ps, ps_pad, pt, dt, taps, g0, ng = s
        C0 = _host(args[6]).ravel().astype(np.int64)
        mus = _host(args[7]).ravel().astype(np.int64)[:C0[-1]]
        L = _host(args[5]).size // (pt * ps_pad)
        cols = np.repeat(np.arange(len(C0) - 1), np.diff(C0))                  # array column of each entry
        lt = np.clip(cols - _host(args[9]).ravel().astype(np.int64)[mus], 0, pt - 1)
        counts = _host(args[4]).reshape(L, nkt, pt)[mus, :, lt]                # (entries, kt)
        per_kt = (2.0 * ps * counts + 2.0 * ps * (counts > 0)).sum(axis=0)
        return (f4 * (ng * nkt * nas * nat + L * ng * dt * ps_pad + L * nkt * pt * (taps + 2) + L * pt * ps_pad
                      + mus.size + nat),
                float(ng * per_kt.sum()))
    return None


def _plane_cost(name: str, size: tuple, s: list, args: tuple) -> tuple[float, float] | None:
    """The occluders' plane transfers' (bytes, flops): each cell's band along one axis, every
    input and output once, the plane's transmission once per launch."""
    f4 = 4.0
    if name == "plane_t":                          # (n_out, rows, cells)
        nkt, rows, n_in, n_out, taps, mask_in, mask_out = s
        cells = size[2]
        taps_per_cell = _taps(args[4], 0, nkt * n_out) / max(nkt, 1)          # the band rows of one t-cell
        return (f4 * (cells * rows * (n_in + n_out) + rows * max(n_in, n_out) + nkt * n_out * (taps + 2)),
                cells * rows * (2.0 * taps_per_cell + (mask_in + mask_out) * n_out))
    if name == "plane_s":                          # (cols, n_out, cells)
        nkt, cols, n_in, n_out, taps = s[:5]
        cells = size[2]
        nks = max(cells // max(nkt, 1), 1)
        taps_per_cell = _taps(args[4], 0, nks * n_out) / nks
        return (f4 * (cells * cols * (n_in + n_out) + nks * n_out * (taps + 2)),
                cells * cols * (2.0 * taps_per_cell + n_out))
    return None


def kernel_cost(name: str, size: tuple, args: tuple) -> tuple[float, float]:
    """(bytes, flops) one launch must move and do, from its scalar arguments (camera.cl)."""
    s = [a for a in args if isinstance(a, (int, float, np.integer, np.floating))]
    for cost in (_resampling_cost, _slice_cost, _lenslet_cost, _plane_cost):
        found = cost(name, size, s, args)
        if found is not None:
            return found
    raise KeyError(f"no cost model for kernel {name!r}")


def _stage_name(op) -> str:
    return type(op).__name__.removeprefix("Device")


def _evt_seconds(evt) -> float:
    return (evt.profile.end - evt.profile.start) * 1e-9


def _run_stages(dc, ops, x, adjoint: bool) -> list[dict]:
    """Apply the stages one by one (forward: right to left), timing each on the host."""
    rows = []
    seq = ops if adjoint else list(reversed(ops))
    for op in seq:
        n_events, n_alloc = len(dc.events), len(dc.allocations)
        t0 = time.perf_counter()
        x = op.adjoint(x) if adjoint else op.forward(x)
        dc.queue.finish()
        wall = time.perf_counter() - t0
        launches = dc.events[n_events:]
        rows.append({"stage": _stage_name(op), "wall_s": wall,
                     "kernel_s": sum(_evt_seconds(e[3]) for e in launches), "launches": len(launches),
                     "pool_arrays": len(dc.allocations) - n_alloc,
                     "pool_bytes": 4 * sum(int(np.prod(a)) for a in dc.allocations[n_alloc:])})
    return rows


def _floor(bytes_: float, flops: float, limits: dict) -> tuple[float, str]:
    """(seconds, what bounds it) of the roofline floor on a machine with these limits."""
    memory, compute = bytes_ / limits["bandwidth"], flops / limits["peak"]
    return max(memory, compute), ("memory" if memory >= compute else "compute")


def _kernel_table(events, limits: dict) -> list[dict]:
    """One row per kernel: launches, seconds, bytes, flops, the floor on ``limits`` (its bound
    and time / floor) and the H100's floor."""
    agg: dict = defaultdict(lambda: {"launches": 0, "seconds": 0.0, "bytes": 0.0, "flops": 0.0})
    for name, size, args, evt in events:
        b, f = kernel_cost(name, size, args)
        a = agg[name]
        a["launches"] += 1
        a["seconds"] += _evt_seconds(evt)
        a["bytes"] += b
        a["flops"] += f
    rows = []
    for name, a in agg.items():
        r = {"kernel": name, **a}
        r["floor_s"], r["bound"] = _floor(a["bytes"], a["flops"], limits)
        r["floor_h100_s"], r["bound_h100"] = _floor(a["bytes"], a["flops"], H100_SXM)
        r["ratio"] = a["seconds"] / r["floor_s"] if r["floor_s"] else float("nan")
        rows.append(r)
    return sorted(rows, key=lambda r: -r["seconds"])


def _profile_product(dc, A, arr: np.ndarray, adjoint: bool, limits: dict) -> dict:
    """One product stage by stage (profiled), its upload and its download."""
    dc.events.clear()
    dc.allocations.clear()
    t0 = time.perf_counter()
    d = dc.upload(arr, np.float32)
    dc.queue.finish()
    up = time.perf_counter() - t0
    t0 = time.perf_counter()
    stages = _run_stages(dc, A.stages.ops, d, adjoint=adjoint)
    total = time.perf_counter() - t0
    res = A.adjoint_device(d) if adjoint else A.forward_device(d)
    dc.queue.finish()
    t0 = time.perf_counter()
    res.get()
    down = time.perf_counter() - t0
    kern = _kernel_table(list(dc.events)[:sum(s["launches"] for s in stages)], limits)
    return {"wall_s": total, "upload_s": up, "download_s": down, "stages": stages, "kernels": kern,
            "kernel_s": sum(k["seconds"] for k in kern), "floor_s": sum(k["floor_s"] for k in kern),
            "floor_h100_s": sum(k["floor_h100_s"] for k in kern)}


#: profiled runs of each product; the table keeps the one whose kernels took least time
REPEATS = 3


def profile_camera(scene, name: str, limits: dict, device=None) -> dict:
    """Build one camera's model on a profiling queue, then its forward and its adjoint, each
    the best of ``REPEATS`` profiled runs."""
    from ..backend.model.backends.opencl import profiling_context
    from ..backend.model.system import SystemModel
    dc: Any = profiling_context(device)            # its queue and event lists are pyopencl's
    _HOST.clear()
    cam = scene.camera(name)
    t0 = time.perf_counter()
    A = SystemModel(cam, scene.volume, device=dc, check_memory=False)
    dc.queue.finish()
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    x = rng.random(A.volume_shape).astype(np.float32)
    y = rng.random(A.image_shape).astype(np.float32)
    A.forward(x), A.adjoint(y)                     # warm: pool blocks, first launches
    dc.queue.finish()
    out = {"camera": name, "kind": cam.kind, "voxels": int(np.prod(A.volume_shape)),
           "pixels": int(np.prod(A.image_shape)), "build_s": build_s, "build_steps_s": A.build_timings,
           "device_bytes": A.device_bytes()}
    for what, arr in (("forward", x), ("adjoint", y)):          # the best of REPEATS: a shared
        runs = [_profile_product(dc, A, arr, what == "adjoint", limits) for _ in range(REPEATS)]
        out[what] = min(runs, key=lambda r: r["kernel_s"])      # machine's noise is one-sided
    return out


def roofline(problem: str = "three40", cameras=None, device=None) -> dict:
    """The report of ``bench roofline``: ``profile_camera`` for each of ``cameras`` (default:
    all) of ``problem`` (a name ``experiments.bench.assembled_problem`` knows) on ``device``
    (a ``choose_device`` spec), and its tables."""
    from ..backend.model.backends.opencl import choose_device
    scene = assembled_problem(problem)
    names = list(cameras or scene.camera_names)
    for n in names:
        scene.camera(n)                            # an unknown name is said before the work
    dev = choose_device(device)
    limits = device_limits(dev)
    report = {"problem": problem, "device": dev.name.strip(), "device_type": device_type(dev),
              "machines": {"floor": limits, "h100": H100_SXM},
              "cameras": [profile_camera(scene, n, limits, dev) for n in names]}
    report["table"] = markdown(report)
    return report


def _limits_text(m: dict) -> str:
    return f"{m['name']}: {m['bandwidth'] / 1e9:.1f} GB/s, {m['peak'] / 1e9:.0f} GFLOP/s float32"


def _ms(x: float, digits: int = 1) -> str:
    return f"{1e3 * x:.{digits}f}"


def _kernel_lines(report: dict) -> list[str]:
    lines = ["| camera | product | kernel | launches | time (ms) | MB moved | MFLOP | floor (ms) | "
             "time / floor | H100 floor (µs) |", "|" + "---|" * 10]
    for c in report["cameras"]:
        for what in ("forward", "adjoint"):
            for k in c[what]["kernels"]:
                lines.append(f"| {c['camera']} | {what} | `{k['kernel']}` | {k['launches']} | "
                             f"{_ms(k['seconds'])} | {k['bytes'] / 1e6:.1f} | {k['flops'] / 1e6:.0f} | "
                             f"{_ms(k['floor_s'], 2)} ({k['bound']}) | {k['ratio']:.1f} | "
                             f"{1e6 * k['floor_h100_s']:.1f} |")
    return lines


def _product_lines(report: dict) -> list[str]:
    lines = ["| camera | product | wall (ms) | kernels (ms) | host + launch (ms) | upload (ms) | "
             "download (ms) | pool arrays | floor (ms) | wall / floor |", "|" + "---|" * 10]
    for c in report["cameras"]:
        for what in ("forward", "adjoint"):
            p = c[what]
            ratio = p["wall_s"] / p["floor_s"] if p["floor_s"] else float("nan")
            lines.append(f"| {c['camera']} | {what} | {_ms(p['wall_s'])} | {_ms(p['kernel_s'])} | "
                         f"{_ms(p['wall_s'] - p['kernel_s'])} | {_ms(p['upload_s'], 2)} | "
                         f"{_ms(p['download_s'], 2)} | {sum(s['pool_arrays'] for s in p['stages'])} | "
                         f"{_ms(p['floor_s'], 2)} | {ratio:.1f} |")
    return lines


def _build_lines(report: dict) -> list[str]:
    steps = list(report["cameras"][0]["build_steps_s"])
    lines = ["| camera | build (s) | " + " | ".join(steps) + " |", "|---|---|" + "---|" * len(steps)]
    for c in report["cameras"]:
        lines.append(f"| {c['camera']} | {c['build_s']:.2f} | "
                     + " | ".join(f"{c['build_steps_s'].get(s, 0.0):.3f}" for s in steps) + " |")
    return lines


def markdown(report: dict) -> str:
    """The machine line, then per kernel, per product and per build step one table each."""
    m = report["machines"]
    head = (f"Problem {report['problem']} on {report['device']} ({report['device_type']}); floor from "
            f"{_limits_text(m['floor'])}; H100 column from {_limits_text(m['h100'])}.")
    return "\n".join([head, ""] + _kernel_lines(report) + [""] + _product_lines(report)
                     + [""] + _build_lines(report))
