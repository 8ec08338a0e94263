"""``flame-tomography bench sequence``: frames per hour of ``reconstruct-sequence`` on a
LocalCluster of 1 and 2 workers against a plain loop in one process (not a timed test).

The problem: three single-lens cameras (head-on, −40°, +45°; 64² pixels, 4² pillbox cells)
around a 24³ grid of 0.5 mm voxels, a flame of two ellipsoids that rises 0.25 mm and
flickers from frame to frame, imaged from a grid twice as fine (``simulate.image_volume``)
with gains, shot and read noise; 6 frames of 30 iterations (the frames are timing data, not
quality data).  Every variant does the same work per frame: read the frame's images,
reconstruct it with the held gains, write its set of files.

* **loop**: one process, operators built once, frame after frame (``sequence.load_frame``,
  ``reconstruct``, the frame's output set): the per-frame cost without Dask.
* **dask, N workers**: ``reconstruct_sequence`` on a LocalCluster of N processes with one
  thread each and ``cpus // N`` PoCL threads (``sequence.local_worker_env``; the
  cluster's start-up timed apart); the gain frames' work excluded by
  giving the held gains from the loop (the same ``sequence.json``).

Reported: wall time and frames per hour of each, the overhead per task (Dask with one
worker minus the loop, per frame, with one operator build in each; and, within one run and so
free of the drift between runs on a shared machine, the time the workers spent outside a task
per frame: ``(wall × workers − Σ task seconds) / frames``), the scaling efficiency
``T₁ / (2 T₂)``, and each worker's resident memory after the run.  A cluster of N workers
then takes about ``frames × per-frame cost / N + overhead × frames / N`` plus its start-up
(docs/sequences.md).
"""
from __future__ import annotations

import copy
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from ..backend.files.io import write_image
from ..backend.model.volume import Ellipsoid, voxelize
from ..backend.scene.scene import Scene
from ..backend.simulate import image_volume
from .recorded import focused_single_lens, record

GAINS = {"front": 1.0, "left": 0.8, "right": 1.25}
YAWS = {"front": 0.0, "left": -40.0, "right": 45.0}


def _camera(name: str, yaw: float, pixels: int) -> dict:
    return focused_single_lens(name, yaw, pixels=pixels, field=14.0)


def bench_scene_dict(n: int = 24, pixels: int = 64, frames: int = 8, iterations: int = 40) -> dict:
    return {"volume": {"shape": [n] * 3, "voxel_size": [0.5] * 3, "center": [0.0, 0.0, 0.0]},
            "camera": [_camera(name, yaw, pixels) for name, yaw in YAWS.items()],
            "reconstruction": {"iterations": iterations},
            "sequence": {"pattern": "images/{camera}/{frame:04d}.tif", "first": 0, "last": frames - 1}}


def write_frames(root: Path, d: dict, frames: int) -> Path:
    """The frames' images (a flame that rises and flickers) and the scene file; returns its path."""
    sc = Scene.from_dict(copy.deepcopy(d))
    fine = sc.volume.refined(2)
    rng = np.random.default_rng(7)
    for k in range(frames):
        amp = 1.0 + 0.3 * math.sin(1.3 * k)
        x = voxelize([Ellipsoid((0.0, -1.5 + 0.25 * k, 0.0), (1.8, 2.6, 1.8), amp),
                      Ellipsoid((1.0, -0.4 + 0.25 * k, 0.4), (1.0, 1.4, 1.0), 0.6 * amp)], fine, 2)
        images, _ = image_volume(sc, x, fine)
        for name, y in images.items():
            write_image(root / "images" / name / f"{k:04d}.tif", record(y, GAINS[name], rng)[0])
    path = root / "scene.toml"
    path.write_text(sc.to_toml())
    return path


def _rss_mb() -> float:
    import psutil
    return psutil.Process().memory_info().rss / 2 ** 20


def sequence_bench(out_dir="out/bench_sequence", frames: int = 6, workers=(1, 2), n: int = 24,
                   pixels: int = 64, iterations: int = 30) -> dict:
    """Run the bench (module doc); the report also goes to ``out_dir/bench_sequence.json``
    (an output set: the folder checked and locked before the work)."""
    from ..backend.files.output_set import outputs_of
    with outputs_of(out_dir, ("bench_sequence.json",)) as outset:
        return _sequence_bench(outset, frames, workers, n, pixels, iterations)


def _sequence_bench(outset, frames, workers, n, pixels, iterations) -> dict:
    import shutil

    from ..backend import sequence
    out = outset.target
    for scratch in ["data", "loop", *(f"dask_{w}" for w in workers)]:   # the last run's, not the user's files
        shutil.rmtree(out / scratch, ignore_errors=True)
    scene_path = write_frames(out / "data", bench_scene_dict(n, pixels, frames, iterations), frames)
    scene = Scene.load(scene_path)
    data0 = sequence.load_frame(scene, 0)
    held = sequence.held_scene(scene, data0)
    report: dict = {"problem": {"voxels": [n] * 3, "cameras": len(held.cameras), "pixels": pixels,
                                "frames": frames, "iterations": iterations, "cpus": os.cpu_count()}}
    report["loop"], gains = _plain_loop(out / "loop", scene, held, data0, frames)
    for w in workers:
        report[f"dask_{w}"] = _on_dask(out / f"dask_{w}", scene, held, gains, w, frames)
    one, loop = report.get("dask_1"), report["loop"]
    if one:
        report["overhead_per_task_s"] = (one["wall_s"] - loop["wall_s"]) / frames
    if one and "dask_2" in report:
        report["scaling_efficiency_2"] = one["wall_s"] / (2 * report["dask_2"]["wall_s"])
    report["table"] = _table(report)
    outset.write("bench_sequence.json", lambda p: p.write_text(
        json.dumps({k: v for k, v in report.items() if k != "table"}, indent=2)))
    return report


def _plain_loop(loop_out: Path, scene: Scene, held: Scene, data0: dict, frames: int) -> tuple[dict, dict]:
    """The same work per frame in one process, operators built once; (its row, the held gains)."""
    from ..backend import sequence
    from ..backend.files.output_set import OutputSet
    from ..backend.solver import build_operators, reconstruct
    settings = scene.reconstruction
    t0 = time.perf_counter()
    ops = build_operators(held, held.camera_names, "opencl", None, settings.subsets)
    t_build = time.perf_counter() - t0
    gains = reconstruct(held, data0, settings=settings, operators=ops).gains      # the held gains
    t_gains = time.perf_counter() - t0 - t_build
    lock = OutputSet(loop_out, [sequence.SEQUENCE_JSON]).open()
    per_frame = []
    try:
        t1 = time.perf_counter()
        for k in range(frames):
            ts = time.perf_counter()
            r = reconstruct(held, sequence.load_frame(held, k), settings=settings, operators=ops, gains=gains)
            sequence.write_frame_set(loop_out, held, {"frame": k, "volume": r.volume, "report": r.report()}, {})
            per_frame.append(time.perf_counter() - ts)
        t_loop = time.perf_counter() - t1 + t_build
    finally:
        lock.close()
    row = {"wall_s": t_loop, "operators_s": t_build, "per_frame_s": per_frame,
           "mean_frame_s": float(np.mean(per_frame)), "frames_per_hour": frames / t_loop * 3600,
           "gain_frame_s": t_gains, "memory_mb": _rss_mb()}
    return row, gains


def _on_dask(target: Path, scene: Scene, held: Scene, gains: dict, w: int, frames: int) -> dict:
    """``reconstruct_sequence`` on a LocalCluster of ``w`` workers, given the loop's held gains in
    its sequence.json so that only the frames are timed; its row."""
    from distributed import Client, LocalCluster

    from ..backend import sequence
    record = {"version": sequence.SEQUENCE_VERSION,
              "fingerprint": sequence.sequence_fingerprint(scene, scene.reconstruction, "opencl", False),
              "backend": "opencl", "warm_start": False, "settings": {},
              "held": {"gains": gains, "noise_values": {nm: [m.read_noise, m.photons_per_unit]
                                                        for nm, m in held.measurements.items()}},
              "frames": [], "failed": [], "missing": []}
    target.mkdir(parents=True)
    (target / sequence.SEQUENCE_JSON).write_text(json.dumps(record))
    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=w, threads_per_worker=1, processes=True, dashboard_address=None,
                           env=sequence.local_worker_env(w))      # the cores shared: cpus // w PoCL threads each
    client = Client(cluster)
    client.wait_for_workers(w)
    t_start = time.perf_counter() - t0
    try:
        t1 = time.perf_counter()
        # the back-end of the record's fingerprint and of the loop (the verb's default is auto)
        run = sequence.reconstruct_sequence(scene, target, client=client, backend="opencl", progress=False)
        wall = time.perf_counter() - t1
        memory = sorted(v / 2 ** 20 for v in client.run(
            lambda: __import__("psutil").Process().memory_info().rss).values())
    finally:
        client.close()
        cluster.close()
    assert len(run.frames_done) == frames, run.failed
    tasks = [e["seconds"] for e in run.record["frames"]]
    return {"workers": w, "wall_s": wall, "cluster_start_s": t_start,
            "frames_per_hour": frames / wall * 3600, "worker_memory_mb": memory,
            "task_s": tasks, "mean_task_s": float(np.mean(tasks)),
            "operators_s": [e["operators_s"] for e in run.record["frames"] if e["operators_built"]],
            # the time the workers were not inside a task (scheduling, transfers, the
            # client writing), per frame: Dask's overhead measured within one run
            "idle_per_task_s": (wall * w - float(np.sum(tasks))) / frames}


def _table(r: dict) -> str:
    lines = ["| run | wall (s) | frames / hour | mean frame (s) | worker idle per frame (s) | memory (MB each) |",
             "|---|---|---|---|---|---|"]
    lp = r["loop"]
    lines.append(f"| plain loop, one process | {lp['wall_s']:.1f} | {lp['frames_per_hour']:.0f} | "
                 f"{lp['mean_frame_s']:.2f} | – | {lp['memory_mb']:.0f} |")
    for k in sorted(k for k in r if k.startswith("dask_")):
        d = r[k]
        lines.append(f"| Dask LocalCluster, {d['workers']} worker(s) (+{d['cluster_start_s']:.1f} s start) | "
                     f"{d['wall_s']:.1f} | {d['frames_per_hour']:.0f} | {d['mean_task_s']:.2f} | "
                     f"{d['idle_per_task_s']:.3f} | {', '.join(f'{m:.0f}' for m in d['worker_memory_mb'])} |")
    p = r["problem"]
    lines.append(f"\n{p['frames']} frames of {p['voxels'][0]}³ voxels, {p['cameras']} cameras of {p['pixels']}², "
                 f"{p['iterations']} iterations; mean frame {lp['mean_frame_s']:.2f} s in the loop "
                 f"(operators {lp['operators_s']:.1f} s once)")
    if "overhead_per_task_s" in r:
        lines.append(f"overhead per task: Dask with 1 worker against the loop (two runs) "
                     f"{r['overhead_per_task_s']:.3f} s; the worker's idle time per task within its run "
                     f"{r['dask_1']['idle_per_task_s']:.3f} s")
    if "scaling_efficiency_2" in r:
        lines.append(f"scaling efficiency with 2 workers: {r['scaling_efficiency_2']:.2f}")
    return "\n".join(lines)
