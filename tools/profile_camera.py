"""Where the matrix-free time goes: one forward and one adjoint of each camera of a problem,
per kernel (OpenCL profiling events), per stage (host wall time around each stage, so the
gap to its kernels is host work and launch overhead), transfers and pool allocations; the
model build split into its steps; and each kernel's roofline floor.

    python tools/profile_camera.py [--problem small] [--json out/profile.json]

The floor of a kernel is max(bytes / bandwidth, flops / peak), with the bytes it must move
(every input it reads once, its tables and its output; counted from the launch sizes, not
the cache traffic it really makes) and the multiply-adds its loops do.  Two machines: this
CPU, measured here (numpy copy bandwidth, numpy float32 matmul peak), and an H100 SXM from
its datasheet (3.35 TB/s HBM3, 67 TFLOP/s fp32 without tensor cores).  A benchmark, not a
test; the profiling queue is created for this run only.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

#: flops of one footprint entry computed on the fly (camera.cl footprint_entry: two edges, two
#: antiderivatives of the trapezoid, their difference and scale; in double where available)
SHEAR_ENTRY_FLOPS = 30
H100_SXM = {"name": "H100 SXM (datasheet)", "bandwidth": 3.35e12, "peak": 67e12}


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


def _quads(n):
    return 4 * ((n + 3) // 4)


def _resampling_cost(name: str, size: tuple, s: list, args: tuple) -> tuple[float, float] | None:
    """The resampling kernels' (bytes, flops): permutes, block sums, shears."""
    f4 = 4.0
    if name == "permute3":
        n = float(np.prod(size))
        m = s[6]
        return f4 * (n + n / m ** 3), 0.0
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


def _slice_cost(name: str, size: tuple, s: list, args: tuple) -> tuple[float, float] | None:
    """The slice kernels' (bytes, flops): t filters, cell mixing, s gathers and scatters."""
    f4 = 4.0
    if name == "t_filter":
        nkt, ns, nt_in, nt_out, taps = s[:5]
        nzc = size[2] // nkt
        n = float(nt_out * ns * nzc * nkt)
        return f4 * (n + nzc * ns * nt_in + nzc * nkt * nt_out * (taps + 1)), (2.0 * taps + 1) * n
    if name == "t_filter_adjoint":
        nkt, ns, nt_in, nt_out, taps = s[:5]
        nzc = size[2]
        n = float(nt_in * ns * nzc)
        return (f4 * (n + nzc * nkt * ns * nt_out + nzc * nkt * nt_in * (taps + 1)),
                (2.0 * taps * nkt + 1) * n)
    if name == "mix_cells":
        na, nb, m = s
        nzc = size[2]
        n = float(m * na * nzc)
        return f4 * (n + m * nb * nzc + na * nb), 2.0 * nb * n
    if name == "s_gather_sum":
        nz, nks, ns_in, ns_out, nt, taps, z0, acc = s
        n = float(ns_out * nt)
        return (f4 * (n * (1 + acc) + nz * nks * ns_in * nt + nz * nks * ns_out * (taps + 1)),
                2.0 * taps * nz * nks * n)
    if name == "s_scatter":
        ns_in, ns_out, nt, taps, nks, z0 = s
        n = float(nt * ns_in * size[2])
        return f4 * (n + ns_out * nt + size[2] * ns_in * (taps + 1)), 2.0 * taps * n
    if name == "s_gather_cells":
        nz, nks, nkt, ns_in, ns_out, nt, taps, z0, acc, k0 = s
        n = float(size[2] * ns_out * nt)
        return (f4 * (n * (1 + acc) + nz * nkt * ns_in * nt + nz * nks * ns_out * (taps + 1)),
                2.0 * taps * nz * n)
    if name == "s_scatter_cells":
        nks, nkt, ns_in, ns_out, nt, taps, z0, g0, ng = s
        nzc = size[2] // nkt
        n = float(nt * ns_in * nzc * nkt)
        return (f4 * (n + ng * nkt * ns_out * nt + nzc * ng * ns_in * (taps + 1)),
                2.0 * taps * ng * n)
    return None


def _lenslet_cost(name: str, size: tuple, s: list, args: tuple) -> tuple[float, float] | None:
    """The lenslet kernels' (bytes, flops), forward and adjoint."""
    f4 = 4.0
    if name == "lenslet_t":
        nks, nkt, nas, nat, ps, pt, dt, taps, g0, ng = s
        L = size[2] // ng
        n = float(dt * ps * L * ng)
        return (f4 * (n + ng * nkt * nas * nat + L * ps * pt + L * nkt * dt * (taps + 1)),
                3.0 * taps * nkt * n)
    if name == "lenslet_s":
        nks, ps, ds, dt, ns, nt, max_cover, taps = s
        L = args[0].shape[0]
        n = float(ns * nt)
        return (f4 * (n + L * nks * ps * dt + n * max_cover + L * nks * ds * (taps + 1)),
                2.0 * taps * nks * L * ds * dt)
    if name == "lenslet_s_adjoint":
        nks, ps, dt, ns, nt, taps = s
        n = float(np.prod(size))
        return f4 * (n + ns * nt + size[2] * ps * (taps + 1)), 2.0 * taps * n
    if name == "lenslet_t_adjoint":
        nks, nkt, nas, nat, ps, pt, dt, max_cover, taps, k0 = s
        L = args[0].shape[0]
        n = float(size[2] * nas * nat)
        cover = L * ps * pt / (nas * nat)
        return (f4 * (n + L * nks * ps * dt + nas * nat * max_cover + L * ps * pt + L * nkt * pt * (taps + 1)),
                (2.0 * taps + 1) * n * cover)
    return None


def kernel_cost(name: str, size: tuple, args: tuple) -> tuple[float, float]:
    """(bytes, flops) one launch must move and do, from its scalar arguments (camera.cl)."""
    s = [a for a in args if isinstance(a, (int, float, np.integer, np.floating))]
    for cost in (_resampling_cost, _slice_cost, _lenslet_cost):
        found = cost(name, size, s, args)
        if found is not None:
            return found
    raise KeyError(f"no cost model for kernel {name!r}")


def _stage_name(op) -> str:
    return type(op).__name__.removeprefix("Device")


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


def _evt_seconds(evt) -> float:
    return (evt.profile.end - evt.profile.start) * 1e-9


def _kernel_table(events, machines) -> list[dict]:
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
        for key, m in machines.items():
            floor = max(a["bytes"] / m["bandwidth"], a["flops"] / m["peak"])
            r[f"floor_{key}_s"] = floor
            r[f"bound_{key}"] = "memory" if a["bytes"] / m["bandwidth"] >= a["flops"] / m["peak"] else "compute"
        r["ratio_cpu"] = a["seconds"] / r["floor_cpu_s"] if r["floor_cpu_s"] else float("nan")
        rows.append(r)
    return sorted(rows, key=lambda r: -r["seconds"])


def profile_camera(scene, name: str, machines: dict, device=None) -> dict:
    """Build one camera's model on a profiling queue, then one forward and one adjoint."""
    from flame_tomography.backend.model.backends.opencl import profiling_context
    from flame_tomography.backend.model.system import SystemModel
    dc = profiling_context(device)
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
    for what, arr in (("forward", x), ("adjoint", y)):
        dc.events.clear()
        dc.allocations.clear()
        t0 = time.perf_counter()
        d = dc.upload(arr, np.float32)
        dc.queue.finish()
        up = time.perf_counter() - t0
        t0 = time.perf_counter()
        stages = _run_stages(dc, A.stages.ops, d, adjoint=(what == "adjoint"))
        total = time.perf_counter() - t0
        res = (A.forward_device(d) if what == "forward" else A.adjoint_device(d))
        dc.queue.finish()
        t0 = time.perf_counter()
        res.get()
        down = time.perf_counter() - t0
        events = [e for e in dc.events]
        kern = _kernel_table(events[:sum(s["launches"] for s in stages)], machines)
        out[what] = {"wall_s": total, "upload_s": up, "download_s": down, "stages": stages, "kernels": kern,
                     "kernel_s": sum(k["seconds"] for k in kern),
                     "floor_cpu_s": sum(k["floor_cpu_s"] for k in kern),
                     "floor_h100_s": sum(k["floor_h100_s"] for k in kern)}
    return out


def markdown(report: dict) -> str:
    m = report["machines"]
    lines = [f"Machine: {m['cpu']['name']}, {m['cpu']['bandwidth'] / 1e9:.1f} GB/s copy, "
             f"{m['cpu']['peak'] / 1e9:.1f} GFLOP/s float32 matmul; {m['h100']['name']}: "
             f"{m['h100']['bandwidth'] / 1e12:.2f} TB/s, {m['h100']['peak'] / 1e12:.0f} TFLOP/s fp32.", "",
             "| camera | product | kernel | launches | time (ms) | MB moved | MFLOP | CPU floor (ms) | "
             "time / CPU floor | H100 floor (µs) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for c in report["cameras"]:
        for what in ("forward", "adjoint"):
            for k in c[what]["kernels"]:
                lines.append(f"| {c['camera']} | {what} | `{k['kernel']}` | {k['launches']} | "
                             f"{1e3 * k['seconds']:.1f} | {k['bytes'] / 1e6:.1f} | {k['flops'] / 1e6:.0f} | "
                             f"{1e3 * k['floor_cpu_s']:.2f} ({k['bound_cpu']}) | {k['ratio_cpu']:.1f} | "
                             f"{1e6 * k['floor_h100_s']:.1f} |")
    lines += ["", "| camera | product | wall (ms) | kernels (ms) | host + launch (ms) | upload (ms) | "
              "download (ms) | pool arrays | CPU floor (ms) | wall / floor |", "|" + "---|" * 10]
    for c in report["cameras"]:
        for what in ("forward", "adjoint"):
            p = c[what]
            lines.append(f"| {c['camera']} | {what} | {1e3 * p['wall_s']:.1f} | {1e3 * p['kernel_s']:.1f} | "
                         f"{1e3 * (p['wall_s'] - p['kernel_s']):.1f} | {1e3 * p['upload_s']:.2f} | "
                         f"{1e3 * p['download_s']:.2f} | {sum(s['pool_arrays'] for s in p['stages'])} | "
                         f"{1e3 * p['floor_cpu_s']:.2f} | {p['wall_s'] / p['floor_cpu_s']:.1f} |")
    lines += ["", "| camera | build (s) | " + " | ".join(report["cameras"][0]["build_steps_s"]) + " |",
              "|---|---|" + "---|" * len(report["cameras"][0]["build_steps_s"])]
    for c in report["cameras"]:
        lines.append(f"| {c['camera']} | {c['build_s']:.2f} | "
                     + " | ".join(f"{v:.3f}" for v in c["build_steps_s"].values()) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--problem", default="small", choices=("small", "medium", "paper", "authors"))
    p.add_argument("--cameras", nargs="*", help="camera names (default: all)")
    p.add_argument("--device", default=None)
    p.add_argument("--json", help="also write the report here")
    a = p.parse_args(argv)
    from flame_tomography.backend.model.backends.opencl import choose_device
    from flame_tomography.experiments.bench import problem_scene
    scene = problem_scene(a.problem)
    machines = {"cpu": machine_limits(), "h100": H100_SXM}
    dev = choose_device(a.device)
    report = {"problem": a.problem, "device": dev.name.strip(), "machines": machines,
              "cameras": [profile_camera(scene, n, machines, dev) for n in (a.cameras or scene.camera_names)]}
    report["table"] = markdown(report)
    print(report["table"])
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(report, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
