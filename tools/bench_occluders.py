"""What occluders cost, side by side in one run: a single-lens camera with and without a port in
front of it (a rectangular opening that hides part of the flame), and a coded-mask camera, on a
40³ volume: model build, matrix-free forward+adjoint (OpenCL, best of rounds), assembly of the
float32 matrix and its non-zeros against the estimate ``auto`` chooses with.  A benchmark, not
a test.

    python tools/bench_occluders.py [--rounds 5] [--json docs/bench_occluders.json]
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

import scenes  # noqa: E402

from flame_tomography.backend import Scene  # noqa: E402
from flame_tomography.backend.model.backends.assembled.estimates import estimate_nnz  # noqa: E402
from flame_tomography.backend.model.backends.assembled.matrices import assemble  # noqa: E402

PORT = {"distance": 600.0, "shape": "rectangle", "size": [60.0, 30.0], "center": [0.0, -10.0]}
CASES = {"single lens": {}, "single lens behind a port": {"occluder": [PORT]},
         "coded mask": {"kind": "coded_mask", "coded_mask": {"distance_to_detector": 1.0, "cells": [64, 64]}}}


def scene(extra: dict) -> Scene:
    cam = scenes.single_lens("cam", pixels=256, pitch=0.02, yaw=20.0, k=8)
    cam.update(extra)
    return Scene.from_dict(scenes.scene(cam, shape=(40, 40, 40), voxel=0.8))


def measure(sc: Scene, rounds: int) -> dict:
    t = time.perf_counter()
    A = sc.system_model("cam")
    build = time.perf_counter() - t
    x = np.random.default_rng(0).random(A.volume_shape).astype(np.float32)
    A.adjoint(A.forward(x))                       # compiled and warm
    best = np.inf
    for _ in range(rounds):
        t = time.perf_counter()
        A.adjoint(A.forward(x))
        best = min(best, time.perf_counter() - t)
    ref = sc.system_model("cam", backend="numpy")
    t = time.perf_counter()
    M = assemble(ref)
    return {"build_s": build, "forward_adjoint_s": best, "assembly_s": time.perf_counter() - t, "nnz": int(M.nnz),
            "estimated_nnz": float(estimate_nnz(sc.camera("cam"), sc.volume)), "device": A.backend}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", default="out/bench_occluders.json")
    args = ap.parse_args(argv)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    rows = {name: measure(scene(extra), args.rounds) for name, extra in CASES.items()}
    base = rows["single lens"]["forward_adjoint_s"]
    print(f"machine {platform.processor() or platform.machine()}, commit {commit}\n")
    print("| camera | build | forward+adjoint | ratio | assembly | non-zeros (estimated) |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['build_s']:.2f} s | {1e3 * r['forward_adjoint_s']:.0f} ms | "
              f"{r['forward_adjoint_s'] / base:.2f} | {r['assembly_s']:.1f} s | {r['nnz'] / 1e6:.2f} M "
              f"({r['estimated_nnz'] / 1e6:.2f} M) |")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "commit": commit,
                               "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
