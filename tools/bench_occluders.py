"""What occluders cost, side by side in one run: a single-lens camera with and without a port in
front of it (a rectangular opening that hides part of the flame), with a second plane inside it,
and a coded-mask camera; a plenoptic camera with and without the port, and with a field stop
before its microlens array; on a 40³ volume: model build, matrix-free forward+adjoint (OpenCL,
best of rounds), and for the single-plane single-lens cameras the assembly of the float32 matrix
and its non-zeros against the estimate ``auto`` chooses with (``auto`` keeps cameras carried
from plane to plane matrix-free).  Each kind's ratio is against the same camera without
occluders.  A benchmark, not a test.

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
from flame_tomography.backend.model.backends.assembled.choice import carried_between_planes  # noqa: E402
from flame_tomography.backend.model.backends.assembled.estimates import estimate_nnz  # noqa: E402
from flame_tomography.backend.model.backends.assembled.matrices import assemble  # noqa: E402

PORT = {"distance": 600.0, "shape": "rectangle", "size": [60.0, 30.0], "center": [0.0, -10.0]}
DUST = {"distance": -30.0, "shape": "disc", "radius": 0.2, "invert": True}      # 1.3 mm before the sensor
STOP = {"distance": -100.0, "shape": "rectangle", "size": [3.0, 2.0]}            # 12 mm before the array
#: name: (kind of camera, its extra keys); the first of each kind is its open camera
CASES = {"single lens": ("single", {}), "single lens behind a port": ("single", {"occluder": [PORT]}),
         "single lens behind a port, dust inside": ("single", {"occluder": [PORT, DUST]}),
         "coded mask": ("single", {"kind": "coded_mask",
                                   "coded_mask": {"distance_to_detector": 1.0, "cells": [64, 64]}}),
         "plenoptic": ("plenoptic", {}), "plenoptic behind a port": ("plenoptic", {"occluder": [PORT]}),
         "plenoptic, stop before the array": ("plenoptic", {"occluder": [STOP]})}


def scene(kind: str, extra: dict) -> Scene:
    cam = (scenes.single_lens("cam", pixels=256, pitch=0.02, yaw=20.0, k=8) if kind == "single" else
           scenes.plenoptic("cam", pixels=512, pitch=0.0055, k=6))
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
    out = {"build_s": build, "forward_adjoint_s": best, "device": A.backend}
    if carried_between_planes(sc.camera("cam")) or sc.camera("cam").kind == "plenoptic":
        return out
    ref = sc.system_model("cam", backend="numpy")
    t = time.perf_counter()
    M = assemble(ref)
    return {**out, "assembly_s": time.perf_counter() - t, "nnz": int(M.nnz),
            "estimated_nnz": float(estimate_nnz(sc.camera("cam"), sc.volume))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", default="out/bench_occluders.json")
    args = ap.parse_args(argv)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    rows = {name: measure(scene(kind, extra), args.rounds) for name, (kind, extra) in CASES.items()}
    base = {kind: rows[next(n for n, (k, _) in CASES.items() if k == kind)]["forward_adjoint_s"]
            for kind, _ in CASES.values()}
    print(f"machine {platform.processor() or platform.machine()}, commit {commit}\n")
    print("| camera | build | forward+adjoint | ratio | assembly | non-zeros (estimated) |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        asm = (f"{r['assembly_s']:.1f} s | {r['nnz'] / 1e6:.2f} M ({r['estimated_nnz'] / 1e6:.2f} M)"
               if "nnz" in r else "– | –")
        print(f"| {name} | {r['build_s']:.2f} s | {1e3 * r['forward_adjoint_s']:.0f} ms | "
              f"{r['forward_adjoint_s'] / base[CASES[name][0]]:.2f} | {asm} |")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "commit": commit,
                               "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
