"""Where the assembly time goes: each camera of a problem assembled once on one thread under
cProfile (so every step is seen; the step's share is its functions' time), then again on
every core (the wall time a user waits), plus the transpose a device's adjoint needs and
the cache's write and read.

    PYTHONPATH=<dir holding flame_tomography> python tools/profile_assembly.py \
        [--problems small three40] [--json out/profile_assembly.json]

Steps (cumulative time of the functions named):
  footprint tables   ColumnBands.of, the lenslet transports (_stacked), _PatchTable, _patch_columns
  lenslet blocks     _LensletGeometry.triplets: patterns, the t-side products, the gathered s side,
                     the block products and the selection of their non-zeros (plenoptic)
  slice transport    the dense slice blocks and their non-zeros (single lens; SlicesToImageMatrix)
  CSR sort           _sort_triplets: two counting sorts and the sum of duplicates
  CSR blocks         gathering each block's triplets (_csr_from_parts, less its sorts)
  resampling         resampling_matrix (the shear bands and their product)
  sparse product     the camera-frame matrix times the resampling (scipy)
  compaction         _compact (sorting a product's indices, float32 / int32)
A benchmark, not a test.
"""
from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

#: the module that builds the matrices (the profile's functions are found by file and name)
ASM = "assembled/matrices.py"
STEPS = {
    "footprint tables": [(ASM, "of"), (ASM, "_stacked"), (ASM, "__init__"), (ASM, "_patch_columns")],
    "lenslet blocks": [(ASM, "triplets")],
    "slice transport": [(ASM, "slices")],
    "CSR sort": [(ASM, "_sort_triplets")],
    "CSR blocks": [(ASM, "block")],
    "resampling": [(ASM, "resampling_matrix")],
    "sparse product": [("_compressed.py", "_matmul_sparse")],
    "compaction": [(ASM, "_compact")],
}


def _cumulative(stats: pstats.Stats, keys) -> float:
    total = 0.0
    for (file, _, func), (_, _, _, ct, _) in stats.stats.items():       # type: ignore[attr-defined]
        if any(file.endswith(f) and func == name for f, name in keys):
            total += ct
    return total


def profile_camera(scene, name: str) -> dict:
    from flame_tomography.backend.model.backends.assembled.cache import AssemblyCache
    from flame_tomography.backend.model.backends.assembled.matrices import CameraCells, assemble
    from flame_tomography.backend.model.backends.assembled.threads import host_threads
    from flame_tomography.backend.model.cameras import PlenopticCamera
    cam = scene.camera(name)
    t0 = time.perf_counter()
    cells = CameraCells(cam, scene.volume)
    model = cells.model()
    row = {"camera": name, "kind": cam.kind, "plan_s": time.perf_counter() - t0}
    os.environ["FLAME_TOMOGRAPHY_THREADS"] = "1"
    prof = cProfile.Profile(time.process_time)      # CPU seconds: robust to a shared machine
    t0 = time.perf_counter()
    prof.enable()
    M = assemble(model)
    prof.disable()
    row["one_thread_s"] = time.perf_counter() - t0
    stats = pstats.Stats(prof)
    steps = {k: _cumulative(stats, v) for k, v in STEPS.items()}
    # the sort runs inside the lenslet blocks of a plenoptic camera, inside the slices of a single-lens one
    plenoptic = isinstance(cam, PlenopticCamera)
    steps["CSR blocks"] -= steps["CSR sort"] if plenoptic else 0.0
    steps["slice transport"] -= steps["CSR sort"] if not plenoptic else 0.0
    row["steps_s"] = steps
    del os.environ["FLAME_TOMOGRAPHY_THREADS"]
    t0 = time.perf_counter()
    M = assemble(CameraCells(cam, scene.volume).model())
    row["all_threads_s"] = time.perf_counter() - t0
    row["threads"] = host_threads()
    row["nnz"] = int(M.nnz)
    t0 = time.perf_counter()
    M.T.tocsr()
    row["transpose_s"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        store = AssemblyCache.of(d)
        t0 = time.perf_counter()
        store.store("k" * 64, M, wait=True)
        row["cache_write_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        store.load("k" * 64)
        row["cache_read_s"] = time.perf_counter() - t0
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", nargs="+", default=["small", "three40"])
    ap.add_argument("--json", default="out/profile_assembly.json")
    args = ap.parse_args(argv)
    from flame_tomography.experiments.bench import assembled_problem
    rows = []
    for problem in args.problems:
        scene = assembled_problem(problem)
        for name in scene.camera_names:
            r = profile_camera(scene, name)
            r["problem"] = problem
            rows.append(r)
            print(json.dumps(r), flush=True)
    steps = list(STEPS)
    print("| problem | camera | non-zeros | plan | " + " | ".join(steps) +
          " | one thread (s) | all threads (s) | transpose | cache write | cache read |")
    print("|---|---|---|---|" + "---|" * len(steps) + "---|---|---|---|---|")
    for r in rows:
        print(f"| {r['problem']} | {r['camera']} | {r['nnz'] / 1e6:.2f}M | {r['plan_s']:.2f} | "
              + " | ".join(f"{r['steps_s'][s]:.2f}" for s in steps)
              + f" | {r['one_thread_s']:.2f} | {r['all_threads_s']:.2f} | {r['transpose_s']:.2f} | "
                f"{r['cache_write_s']:.2f} | {r['cache_read_s']:.2f} |")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
