"""Paper experiment VI-A: projection time and accuracy against angular discretization."""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from .cameras import ModelSettings
from .io import write_json
from .scene import Scene
from .system import SystemModel
from .volume import phantom


def nsd(y: np.ndarray, ref: np.ndarray) -> float:
    """Normalized squared difference ||y - ref||² / ||ref||² (paper §VI-A)."""
    ref = np.asarray(ref, np.float64)
    return float(np.sum((np.asarray(y, np.float64) - ref) ** 2) / np.sum(ref ** 2))


def _timed_forward(A: SystemModel, x, repeats=2):
    y = A.forward(x)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        y = A.forward(x)
        times.append(time.perf_counter() - t0)
    return y, min(times)


def angular_study(scene: Scene, camera: str | None = None, out_dir="out/study_angular",
                  sizes=(2, 4, 8, 16, 32), reference_size=64, device=None):
    """NSD of Dirac and pillbox images at each ``sizes``² against a Dirac
    ``reference_size``² image of the scene's phantom, with projection times."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if camera is None:
        plen = [c.name for c in scene.cameras if c.kind == "plenoptic"]
        camera = plen[0] if plen else scene.camera_names[0]
    cam = scene.camera(camera)
    x = phantom(scene.phantom.kind or "torch", scene.volume, supersample=2).astype(np.float32)

    def model(basis, k):
        c = dataclasses.replace(cam, model=ModelSettings(basis, (k, k), cam.model.array_pitch))
        return SystemModel(c, scene.volume, device=device)

    ref, ref_time = _timed_forward(model("dirac", reference_size), x, repeats=1)
    rows = []
    for basis in ("dirac", "pillbox"):
        for k in sizes:
            y, t = _timed_forward(model(basis, k), x)
            rows.append({"basis": basis, "samples": k, "nsd": nsd(y, ref), "time_s": t,
                         "image_sum": float(y.sum())})
    table = ["| basis | K | NSD vs Dirac %d² | projection time (s) | image sum |" % reference_size,
             "|---|---|---|---|---|"]
    table += [f"| {r['basis']} | {r['samples']}² | {r['nsd']:.3e} | {r['time_s']:.3f} | {r['image_sum']:.5g} |"
              for r in rows]
    result = {"camera": camera, "reference": {"basis": "dirac", "samples": reference_size,
                                              "time_s": ref_time, "image_sum": float(ref.sum())},
              "rows": rows, "table": "\n".join(table)}
    write_json(out / "angular_study.json", result)
    _plot(rows, out / "angular_study.png", reference_size)
    return result


def _plot(rows, path, reference_size):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    for basis, style in (("dirac", "o--"), ("pillbox", "s-")):
        rs = [r for r in rows if r["basis"] == basis]
        ks = [r["samples"] for r in rs]
        a.plot(ks, [r["time_s"] for r in rs], style, label=basis)
        b.plot(ks, [r["nsd"] for r in rs], style, label=basis)
    for ax, title in ((a, "projection time (s)"), (b, f"NSD vs Dirac {reference_size}²")):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("angular samples per axis")
        ax.set_title(title)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
