"""The placement search's cheap estimate against the full prediction: for pairs of azimuths
of two cameras on their ring, the metric from ``placement.FourierEstimate`` (equivalent
widths) and from ``design.predict_resolution`` (FWHM, no noise solves), and the rank
correlation of the two.  An experiment, not a test (minutes: one full prediction per pair).

    python tools/placement_fidelity.py [--scene sample_scenes/paper_three_cameras_small.toml]
        [--move left,right] [--pairs=-30,30 -10,10 ...] [--metric worst_depth] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

PAIRS = ("-30,30", "-10,10", "-60,60", "-90,90", "-45,20", "-30,80", "-120,120")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="sample_scenes/paper_three_cameras_small.toml")
    p.add_argument("--move", default="left,right")
    p.add_argument("--pairs", nargs="+", default=list(PAIRS))
    p.add_argument("--metric", default="worst_depth")
    p.add_argument("--json")
    a = p.parse_args(argv)
    import numpy as np

    from flame_tomography.backend.design import placement as P
    from flame_tomography.backend.design import resolution as design
    from flame_tomography.backend.scene.scene import Scene
    scene = Scene.load(a.scene)
    names = a.move.split(",")
    est = P.FourierEstimate(scene, names)
    rows = []
    print(f"| azimuths ({', '.join(names)}) | cheap estimate (mm) | full prediction (mm) | full (s) |")
    print("|---|---|---|---|")
    for pair in a.pairs:
        az = [float(v) for v in pair.split(",")]
        cand = P.place(scene, {n: (v, P.camera_angles(scene, n)[1]) for n, v in zip(names, az)})
        w = est.evaluate(cand)
        t = time.perf_counter()
        r = design.predict_resolution(cand, with_noise=False)
        row = {"azimuths": az, "approximate": P.metric_value(a.metric, w["fwhm"], w["depth"]),
               "full": P.metric_value(a.metric, r.fwhm, r.fwhm_camera), "full_s": time.perf_counter() - t}
        rows.append(row)
        print(f"| {pair} | {row['approximate']:.1f} | {row['full']:.1f} | {row['full_s']:.0f} |", flush=True)
    ra = np.argsort(np.argsort([r["approximate"] for r in rows]))
    rf = np.argsort(np.argsort([r["full"] for r in rows]))
    rho = float(np.corrcoef(ra, rf)[0, 1]) if len(rows) > 1 else float("nan")
    print(f"Spearman rank correlation ({a.metric}): {rho:.2f}")
    if a.json:
        Path(a.json).write_text(json.dumps({"metric": a.metric, "rows": rows, "spearman": rho}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
