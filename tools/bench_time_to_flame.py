"""Time to a flame, side by side: each checkout's ``reconstruct`` of the same images of the
three-camera 40³ set-up (``bench.three_camera_40_scene``), in a fresh process per run, alternating checkouts
(ABAB...), with an empty matrix cache per run (the device's rates for ``auto`` measured
beforehand in it, as ``rates.json`` is kept across runs).  Wall time from the images in memory
to the volume, set-up included; then what the process still waits for at exit (the cache
file written in the background).  A benchmark, not a test.

    python tools/bench_time_to_flame.py --runs 2 --iterations 20 \\
        OLD_DIR:opencl NEW_DIR:opencl NEW_DIR:auto      # DIR holds flame_tomography/

Writes a JSON list of the runs to --json (default out/bench_time_to_flame.json).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r"""
import json, os, sys, time, dataclasses
import numpy as np
from flame_tomography.backend import solver
try:
    from flame_tomography.backend.scene.scene import Scene
    from flame_tomography.backend.model.backends.opencl import choose_device
    from flame_tomography.backend.model.backends.assembled import cache as assembled_cache, choice
except ImportError:                     # a checkout from before the packages (flat backend/)
    from flame_tomography.backend.scene import Scene
    from flame_tomography.backend.opencl_model import choose_device
    from flame_tomography.backend import assembled as assembled_cache
    choice = assembled_cache
doc = json.load(open(sys.argv[1])); backend = sys.argv[2]; iterations = int(sys.argv[3])
scene = Scene.from_dict(doc)
with np.load(sys.argv[4]) as z:
    images = {k: z[k] for k in z.files}
dev = choose_device(None)
st = dataclasses.replace(scene.reconstruction, iterations=iterations)
if backend == "auto":
    choice.Rates.for_device(dev)
t0 = time.perf_counter()
res = solver.reconstruct(scene, images, settings=st, backend=backend, device=dev)
wall = time.perf_counter() - t0
t1 = time.perf_counter()
if hasattr(assembled_cache, "wait_for_cache_writes"):
    assembled_cache.wait_for_cache_writes()
its = [float(t) for t in res.iteration_times]
print(json.dumps({"wall_s": wall, "exit_wait_s": time.perf_counter() - t1, "iterations": len(its),
                  "s_per_iteration": float(np.median(its)), "setup_s": wall - sum(its),
                  "backend": res.backend}))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs_of", nargs="+", metavar="DIR:BACKEND")
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--json", type=Path, default=Path("out/bench_time_to_flame.json"))
    args = ap.parse_args(argv)
    import numpy as np

    from flame_tomography.backend.files.io import write_json
    from flame_tomography.backend.simulate import simulate
    from flame_tomography.experiments.bench import three_camera_40_scene
    scene = three_camera_40_scene()
    work = Path(tempfile.mkdtemp(prefix="ft-ttf-"))
    rows = []
    try:
        (work / "scene.json").write_text(json.dumps(scene.to_dict()))
        images, _ = simulate(scene, backend="opencl")
        np.savez(work / "images.npz", **images)
        for r in range(args.runs):
            for spec in args.runs_of:
                folder, backend = spec.rsplit(":", 1)
                cache = work / f"cache-{r}-{len(rows)}"        # empty for each run, removed after it
                env = dict(os.environ, PYTHONPATH=str(Path(folder).resolve()), FLAME_TOMOGRAPHY_CACHE=str(cache))
                out = subprocess.run([sys.executable, "-c", CHILD, str(work / "scene.json"), backend,
                                      str(args.iterations), str(work / "images.npz")],
                                     env=env, capture_output=True, text=True)
                shutil.rmtree(cache, ignore_errors=True)
                if out.returncode:
                    raise SystemExit(f"{spec}: {out.stderr.strip().splitlines()[-1]}")
                row = dict(json.loads(out.stdout.strip().splitlines()[-1]), checkout=folder, requested=backend,
                           round=r)
                print(json.dumps(row), flush=True)
                rows.append(row)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
