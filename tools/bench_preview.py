"""The add-on's plenoptic preview: model building plus one projection of the small plenoptic
scene, in a fresh process, for one or more checkouts side by side, with the compiled-program
cache cold (an empty PoCL cache directory) and warm (the second run on the same one).

    python tools/bench_preview.py ROOT [ROOT ...] [--rounds 2] [--scene sample_scenes/paper_plenoptic_small.toml]

Each ROOT is a checkout of this project; it is imported as ``flame_tomography`` through a
temporary folder holding a link to it.  Rounds alternate the checkouts (ABAB) and the best of
each is reported.  A benchmark, not a test.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import numpy as np
from flame_tomography.backend.model.backends.opencl import device_context
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.model.system import SystemModel
t1 = time.perf_counter()
device_context()
t2 = time.perf_counter()
c0 = time.process_time()
scene = Scene.load(sys.argv[1])
cam = scene.camera(scene.camera_names[0])
A = SystemModel(cam, scene.volume)
t3 = time.perf_counter()
image = A.forward(np.ones(A.volume_shape, np.float32))
t4 = time.perf_counter()
out = {"import_s": t1 - t0, "context_s": t2 - t1, "build_s": t3 - t2, "projection_s": t4 - t3,
       "preview_s": t4 - t1, "cpu_s": time.process_time() - c0, "image_sum": float(image.sum())}
try:                                   # the add-on's PreviewSession, where the checkout has one
    from flame_tomography.backend.preview import PreviewSession
except ImportError:
    PreviewSession = None
if PreviewSession is not None:
    d = scene.to_dict()
    session = PreviewSession()
    t5 = time.perf_counter()
    session.preview(Scene.from_dict(d, base_dir=scene.base_dir))   # models of the first process: cold
    t6 = time.perf_counter()
    moved = []
    for deg in (2.0, 4.0):              # the first camera turned about y: it alone is built again
        c = d["camera"][0]
        x, y, z = c["position"]
        a = np.radians(deg)
        c["position"] = [x * np.cos(a) + z * np.sin(a), y, -x * np.sin(a) + z * np.cos(a)]
        p = session.preview(Scene.from_dict(d, base_dir=scene.base_dir))
        moved.append(p.timings["total_s"])
    t7 = time.perf_counter()
    session.preview(Scene.from_dict(d, base_dir=scene.base_dir))
    out |= {"session_cold_s": t6 - t5, "session_moved_s": min(moved), "session_unchanged_s": time.perf_counter() - t7}
print(json.dumps(out))
"""


def run(root: Path, scene: str, cache: Path) -> dict:
    with tempfile.TemporaryDirectory() as pp:
        os.symlink(root.resolve(), Path(pp) / "flame_tomography")
        env = dict(os.environ, PYTHONPATH=pp, POCL_CACHE_DIR=str(cache))
        out = subprocess.run([sys.executable, "-c", CHILD, scene], env=env, capture_output=True, text=True,
                             check=True, cwd=root)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("roots", nargs="+", type=Path)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--scene", default="sample_scenes/paper_plenoptic_small.toml")
    p.add_argument("--json")
    a = p.parse_args(argv)
    best: dict = {}
    for _ in range(a.rounds):
        for root in a.roots:
            with tempfile.TemporaryDirectory() as cache:
                for state in ("cold", "warm"):
                    r = run(root, str(Path(a.scene).resolve()), Path(cache))
                    key = (str(root), state)
                    if key not in best or r["preview_s"] < best[key]["preview_s"]:
                        best[key] = r
    lines = ["| checkout | program cache | context + compile (s) | model build (s) | projection (s) | "
             "preview = context + build + projection (s) | CPU (s) | PreviewSession: first / a camera moved / "
             "unchanged (s) |", "|---|---|---|---|---|---|---|---|"]
    for (root, state), r in best.items():
        sess = (f"{r['session_cold_s']:.2f} / {r['session_moved_s']:.2f} / {r['session_unchanged_s']:.3f}"
                if "session_cold_s" in r else "-")
        lines.append(f"| {root} | {state} | {r['context_s']:.2f} | {r['build_s']:.2f} | {r['projection_s']:.2f} | "
                     f"{r['preview_s']:.2f} | {r['cpu_s']:.2f} | {sess} |")
    print("\n".join(lines))
    if a.json:
        Path(a.json).write_text(json.dumps({f"{k[0]}|{k[1]}": v for k, v in best.items()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
