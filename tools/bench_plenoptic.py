"""The plenoptic camera's matrix-free products of two checkouts, side by side in one run.

    python tools/bench_plenoptic.py BEFORE_ROOT AFTER_ROOT [--rounds 6] [--paper] [--json FILE]

Each round runs one process per checkout (the package imported from that checkout), in the
order A B B A ..., so that drifts in machine load fall on both: the 40³ three-camera set-up's
512² plenoptic camera at 6² cells (build, then the best of five forward+adjoint pairs) and,
with ``--paper``, the paper-size camera (100³, 2048², 8²; one forward and one adjoint, once).
The table gives each checkout's median and the median of the rounds' before/after ratios.
A benchmark, not a test.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

# Runs inside the checkout under test; older checkouts name the module and the set-up otherwise.
WORKER = r"""
import json, sys, time
import numpy as np
try:
    from flame_tomography.backend.model.system import SystemModel
except ImportError:
    from flame_tomography.backend.system import SystemModel
from flame_tomography.experiments import bench
scene = (bench.problem_scene("paper") if sys.argv[1] == "paper" else
         getattr(bench, "three_camera_40_scene", None) or getattr(bench, "issue_scene"))
scene = scene if sys.argv[1] == "paper" else scene()
t0 = time.perf_counter()
A = SystemModel(scene.camera("plenoptic"), scene.volume, check_memory=False)
build = time.perf_counter() - t0
rng = np.random.default_rng(0)
x = rng.random(A.volume_shape).astype(np.float32)
y = rng.random(A.image_shape).astype(np.float32)
def timed(f):
    t0 = time.perf_counter(); f(); return time.perf_counter() - t0
if sys.argv[1] == "paper":
    out = {"forward_s": timed(lambda: A.forward(x)), "adjoint_s": timed(lambda: A.adjoint(y))}
    out["forward_adjoint_s"] = out["forward_s"] + out["adjoint_s"]
else:
    A.forward(x); A.adjoint(y)
    out = {"forward_adjoint_s": min(timed(lambda: (A.forward(x), A.adjoint(y))) for _ in range(5))}
out["build_s"] = build
print(json.dumps(out))
"""


def run_one(root: Path, setup: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "flame_tomography").symlink_to(root.resolve())
        env = dict(os.environ, PYTHONPATH=tmp)
        done = subprocess.run([sys.executable, "-c", WORKER, setup], env=env, cwd=tmp, check=True,
                              capture_output=True, text=True)
        return json.loads(done.stdout.strip().splitlines()[-1])


def _commit(root: Path) -> str:
    done = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return done.stdout.strip() or str(root)


def compare(before: Path, after: Path, setups, rounds: int) -> dict:
    runs: dict = {s: {"before": [], "after": []} for s in setups}
    for r in range(rounds):
        for s in setups:
            order = ("before", "after") if r % 2 == 0 else ("after", "before")
            for which in order:
                runs[s][which].append(run_one(before if which == "before" else after, s))
                print(f"round {r + 1}/{rounds} {s} {which}: {runs[s][which][-1]}", file=sys.stderr)
    table = {}
    for s, rr in runs.items():
        b = [x["forward_adjoint_s"] for x in rr["before"]]
        a = [x["forward_adjoint_s"] for x in rr["after"]]
        table[s] = {"before_s": statistics.median(b), "after_s": statistics.median(a),
                    "speedup": statistics.median([x / y for x, y in zip(b, a)]), "runs": rr}
    return {"machine": platform.processor() or platform.machine(), "before": _commit(before),
            "after": _commit(after), "rounds": rounds, "setups": table}


def markdown(report: dict) -> str:
    lines = [f"before {report['before']}, after {report['after']}, {report['rounds']} rounds", "",
             "| set-up | before: forward+adjoint (s) | after (s) | before / after |", "|---|---|---|---|"]
    for s, row in report["setups"].items():
        lines.append(f"| {s} | {row['before_s']:.3f} | {row['after_s']:.3f} | {row['speedup']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--paper", action="store_true", help="also the paper-size camera (one round: minutes)")
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    report = compare(a.before, a.after, ["three40"], a.rounds)
    if a.paper:
        report["setups"].update(compare(a.before, a.after, ["paper"], 1)["setups"])
    print(markdown(report))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
