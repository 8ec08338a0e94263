"""OpenCL runtimes and the host path side by side (docs/benchmarks.md, "Devices"): for every
OpenCL device this machine lists (with its probe result) and the host path, one forward+adjoint
of each camera of the small problem (``bench --problem small``, matrix-free on a device; the
assembled matrix on the host, its assembly timed apart), and the 40³ set-up's time to a flame
(``bench.three_camera_40_scene``: simulated images to the volume, 20 iterations) in a fresh process with
``backend = "auto"`` on an empty matrix cache and again on the filled one, and on a device
matrix-free (``backend = "opencl"``).  A benchmark, not a test.

    python tools/bench_devices.py [--iterations 20] [--json docs/bench_devices.json]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = r"""
import dataclasses, json, sys, time
import numpy as np
from flame_tomography.backend import solver
from flame_tomography.backend.scene.scene import Scene
t_start = time.perf_counter()
scene = Scene.from_dict(json.load(open(sys.argv[1])))
with np.load(sys.argv[2]) as z:
    images = {k: z[k] for k in z.files}
st = dataclasses.replace(scene.reconstruction, iterations=int(sys.argv[3]))
t0 = time.perf_counter()
res = solver.reconstruct(scene, images, settings=st, backend=sys.argv[4])
wall = time.perf_counter() - t0
from flame_tomography.backend.model.backends.assembled.cache import wait_for_cache_writes
wait_for_cache_writes()
print(json.dumps({"to_volume_s": wall, "process_s": time.perf_counter() - t_start,
                  "choices": {k: v["backend"] for k, v in res.info["operators"].items()},
                  "compute": res.info["compute"]["device"]}))
"""


def small_products(spec: str) -> dict:
    """Seconds of one forward+adjoint per camera of the small problem on device ``spec``."""
    import numpy as np

    from flame_tomography.backend.model.system import SystemModel
    from flame_tomography.experiments.bench import problem_scene
    scene = problem_scene("small")
    out = {}
    rng = np.random.default_rng(0)
    for cam in scene.cameras:
        t0 = time.perf_counter()
        A = SystemModel(cam, scene.volume, device=spec, check_memory=False)
        x = rng.random(A.volume_shape).astype(np.float32)
        y = rng.random(A.image_shape).astype(np.float32)
        A.adjoint(A.forward(x))
        setup = time.perf_counter() - t0
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            A.forward(x)
            A.adjoint(y)
            best = min(best, time.perf_counter() - t0)
        out[cam.name] = {"product_s": best, "setup_s": setup}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--json", type=Path, default=Path("docs/bench_devices.json"))
    args = ap.parse_args(argv)
    import numpy as np

    from flame_tomography.backend.files.io import write_json
    from flame_tomography.backend.model.backends import opencl as ocl
    from flame_tomography.backend.simulate import simulate
    from flame_tomography.experiments.bench import three_camera_40_scene
    devices = ocl.list_devices()
    runs = [(str(i), ocl.describe(d), ocl.probe(d)) for i, d in enumerate(devices)]
    runs.append((ocl.HOST, "host (assembled matrices on the host's threads)", ocl.Probe(True)))
    work = Path(tempfile.mkdtemp(prefix="ft-devices-"))
    scene = three_camera_40_scene()
    (work / "scene.json").write_text(json.dumps(scene.to_dict()))
    images, _ = simulate(scene)
    np.savez(work / "images.npz", **images)
    rows = []
    for spec, name, probe in runs:
        row = {"device": name, "spec": spec, "probe": probe.line()}
        if probe.ok:
            row["small"] = small_products(spec)
            cache = work / f"cache-{spec}"
            env = dict(os.environ, FLAME_TOMO_DEVICE=spec, FLAME_TOMOGRAPHY_CACHE=str(cache))
            runs_of = [("empty cache", "auto"), ("cached", "auto")] + ([] if spec == ocl.HOST else
                                                                      [("matrix-free", "opencl")])
            for label, backend in runs_of:
                out = subprocess.run([sys.executable, "-c", CHILD, str(work / "scene.json"), str(work / "images.npz"),
                                      str(args.iterations), backend], env=env, capture_output=True, text=True)
                if out.returncode != 0:
                    raise SystemExit(f"{name}, {label}: {out.stderr[-2000:]}")
                row[f"flame_{label}"] = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(table(rows))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    write_json(args.json, {"machine": f"{cpu_name()}, {os.cpu_count()} cores",
                           "commit": commit, "iterations": args.iterations, "rows": rows})
    return 0


def cpu_name() -> str:
    """The processor's model name and family (/proc/cpuinfo), else the machine type."""
    import platform
    info = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    if "model name" in info:
        return f"{info['model name']} (CPU family {info.get('cpu family', '?')})"
    return platform.processor() or platform.machine()


def table(rows) -> str:
    """The benchmarks page's table: one row per device and the host path."""
    def s(v):
        return "-" if v is None else f"{v:.2f}"
    lines = ["| device | probe | small: plenoptic / left / right fwd+adj (s) | 40³ auto, empty cache (s) | "
             "40³ auto, cached (s) | 40³ matrix-free (s) |", "|---|---|---|---|---|---|"]
    for r in rows:
        small = r.get("small")
        cams = " / ".join(f"{v['product_s']:.3f}" for v in small.values()) if small else "-"
        flame = [r.get(f"flame_{k}", {}).get("to_volume_s") for k in ("empty cache", "cached", "matrix-free")]
        lines.append(f"| {r['device']} | {r['probe']} | {cams} | {s(flame[0])} | {s(flame[1])} | {s(flame[2])} |")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
