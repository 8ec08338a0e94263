"""Matrix-free products of two checkouts, side by side in one run.

    python tools/bench_compare.py BEFORE_ROOT AFTER_ROOT [--problems small authors] [--rounds 2]

Each checkout's own ``bench --problem P --no-csr --json`` runs in a subprocess
(the package imported from that checkout), in the order A B B A ... so drifts in
machine load fall on both; the best time per camera and quantity is kept and
the table gives after/before ratios.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

QUANTITIES = ("mf_first_image_s", "mf_forward_s", "mf_adjoint_s")


def run_one(root: Path, problem: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "flame_tomography").symlink_to(root.resolve())
        out = Path(tmp) / "bench.json"
        env = dict(os.environ, PYTHONPATH=tmp)
        subprocess.run([sys.executable, "-m", "flame_tomography", "bench", "--problem", problem,
                        "--no-csr", "--json", str(out)], env=env, cwd=tmp, check=True,
                       stdout=subprocess.DEVNULL)
        return {r["camera"]: r for r in json.loads(out.read_text())["rows"]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument("--problems", nargs="+", default=["small", "authors"])
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    best: dict = {}
    for problem in a.problems:
        order = []
        for r in range(a.rounds):
            order += [("before", a.before), ("after", a.after)][:: 1 if r % 2 == 0 else -1]
        for label, root in order:
            for cam, row in run_one(root, problem).items():
                slot = best.setdefault((problem, cam), {}).setdefault(label, {})
                for q in QUANTITIES:
                    slot[q] = min(slot.get(q, float("inf")), row[q])
    lines = ["| problem | camera | quantity | before (s) | after (s) | after/before |", "|---|---|---|---|---|---|"]
    for (problem, cam), d in best.items():
        for q in QUANTITIES:
            b, f = d["before"][q], d["after"][q]
            lines.append(f"| {problem} | {cam} | {q[3:-2]} | {b:.3f} | {f:.3f} | {f / b:.3f} |")
    print("\n".join(lines))
    if a.json:
        a.json.write_text(json.dumps({f"{k[0]}/{k[1]}": v for k, v in best.items()}, indent=2))


if __name__ == "__main__":
    main()
