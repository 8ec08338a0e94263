"""The paper-size three-camera problem on one OpenCL device (a GPU where there is one): model
building per camera, forward and adjoint per camera, one FISTA iteration, peak memory; then
the kernels' roofline (``bench roofline``) of every camera of the 40³ three-camera set-up and
of the paper problem's plenoptic camera, under "roofline"; one JSON.  Called by
``tools/gpu_bench.sh`` (which sets up Python and checks the driver).

    python tools/gpu_bench.py [--device gpu] [--tiny] [--json out/gpu_bench.json]

``--tiny``: the same set-up at 12³ voxels, and the roofline of its cameras only (a smoke run
of this script on any CPU).  A benchmark, not a test.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np


def _peak_rss() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0


def _best(f, finish, repeats=3) -> float:
    f()
    finish()
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        finish()
        best = min(best, time.perf_counter() - t0)
    return best


def blob(shape) -> np.ndarray:
    """A smooth positive test volume (two Gaussian blobs), cheap at any size: the timing does
    not depend on the values and the paper phantom's voxelization alone needs GBs at 100³."""
    axes = [np.linspace(-1, 1, n) for n in shape]
    x, y, z = np.meshgrid(*axes, indexing="ij", sparse=True)
    v = np.exp(-((x - 0.1) ** 2 + y ** 2 + (z + 0.2) ** 2) / 0.1) + 0.5 * np.exp(-((x + 0.3) ** 2 + (y - 0.2) ** 2
                                                                                    + z ** 2) / 0.05)
    return v.astype(np.float32)


def run(device: str | None, tiny: bool) -> dict:
    import pyopencl as cl

    from flame_tomography.backend.model.backends.opencl import choose_device
    from flame_tomography.backend.model.system import SystemModel
    from flame_tomography.backend.solver import reconstruct
    from flame_tomography.backend.solver.camera_operators import CameraOperator
    from flame_tomography.experiments.bench import problem_scene, scaled_scene
    dev = choose_device(device)
    scene = scaled_scene(12) if tiny else problem_scene("paper")
    report: dict = {"problem": "tiny (12³)" if tiny else "paper (100³, 2048² plenoptic, two 1024² single lens)",
                    "device": dev.name.strip(), "device_type": cl.device_type.to_string(dev.type),
                    "driver": dev.driver_version, "platform": dev.platform.name.strip(),
                    "device_memory_bytes": dev.global_mem_size, "python": platform.python_version(),
                    "numpy": np.__version__, "pyopencl": cl.VERSION_TEXT, "cameras": []}
    x = blob(scene.volume.shape)
    models = {}
    t_all = time.perf_counter()
    for name in scene.camera_names:
        t0 = time.perf_counter()
        A = SystemModel(scene.camera(name), scene.volume, device=dev)
        A.queue.finish()
        models[name] = A
        report["cameras"].append({"camera": name, "kind": A.camera.kind, "build_s": time.perf_counter() - t0,
                                  "build_steps_s": A.build_timings, "device_bytes": A.device_bytes(),
                                  "voxels": int(np.prod(A.volume_shape)), "pixels": int(np.prod(A.image_shape))})
    report["build_all_s"] = time.perf_counter() - t_all
    images = {}
    for row in report["cameras"]:
        A = models[row["camera"]]
        xd = A._device.upload(x)
        yd = A.forward_device(xd)
        A.queue.finish()
        images[row["camera"]] = yd.get()
        row["forward_s"] = _best(lambda A=A, xd=xd: A.forward_device(xd), A.queue.finish)
        row["adjoint_s"] = _best(lambda A=A, yd=yd: A.adjoint_device(yd), A.queue.finish)
        row["product_s"] = row["forward_s"] + row["adjoint_s"]
    report["device_bytes"] = float(sum(r["device_bytes"] for r in report["cameras"]))
    ops = {n: CameraOperator(m) for n, m in models.items()}
    st = dataclasses.replace(scene.reconstruction, iterations=2, subsets=1)
    t0 = time.perf_counter()
    result = reconstruct(scene, images, settings=st, backend="opencl", device=dev, operators=ops)
    report["fista"] = {"iterations": int(result.iterations_done),
                       "iteration_s": [float(t) for t in result.iteration_times],
                       "reconstruct_call_s": time.perf_counter() - t0,
                       "timings": {k: float(v) for k, v in result.timings.items() if isinstance(v, (int, float))}}
    report["peak_rss_bytes"] = _peak_rss()
    cpu = bool(dev.type & cl.device_type.CPU)
    report["peak_bytes"] = report["peak_rss_bytes"] + (0.0 if cpu else report["device_bytes"])
    report["peak_note"] = ("RSS, device buffers included (CPU device)" if cpu else "RSS + device buffers")
    return report


#: (problem, cameras: None for all) of the roofline runs, full and tiny
ROOFLINE = (("three40", None), ("paper", ["plenoptic"]))
ROOFLINE_TINY = (("scaled12", None),)


def roofline(device: str | None, tiny: bool) -> dict:
    """``bench roofline``'s report per problem (after ``run``, its models released)."""
    from flame_tomography.experiments.roofline import roofline as profile
    return {problem: profile(problem, cameras=cameras, device=device)
            for problem, cameras in (ROOFLINE_TINY if tiny else ROOFLINE)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="gpu", help="choose_device spec (default: gpu)")
    p.add_argument("--tiny", action="store_true", help="the set-up at 12³ voxels (smoke run)")
    p.add_argument("--json", default="out/gpu_bench.json")
    a = p.parse_args(argv)
    report = run(a.device, a.tiny)
    report["roofline"] = roofline(a.device, a.tiny)
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(report, indent=2, default=str))
    for r in report["cameras"]:
        print(f"{r['camera']}: build {r['build_s']:.2f} s, forward {r['forward_s']:.4f} s, "
              f"adjoint {r['adjoint_s']:.4f} s, {r['device_bytes'] / 1e9:.2f} GB on the device")
    for r in report["roofline"].values():
        print(r["table"], end="\n\n")
    f = report["fista"]
    print(f"all built in {report['build_all_s']:.1f} s; FISTA iteration {min(f['iteration_s']):.3f} s; "
          f"peak {report['peak_bytes'] / 1e9:.2f} GB ({report['peak_note']}); json: {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
