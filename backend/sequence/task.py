"""One frame's work and output: the task a worker runs (its images read, the cameras'
operators built once per worker process and kept, the volume reconstructed), why a task
failed in one line, and the frame's files written by the client as one set.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..files.io import FileFormatError, write_json, write_npy, write_vdb
from ..files.output_set import OutputSet
from ..scene.scene import ReconstructionSettings, Scene, SceneError
from .frames import load_frame

#: one frame's set of files (``{n}``: the frame number, 4 digits or more)
FRAME_FILES = ("recon_{n}.npy", "recon_{n}.vdb", "report_{n}.json")


def frame_files(frame: int) -> list[str]:
    n = f"{frame:04d}"
    return [f.format(n=n) for f in FRAME_FILES]



#: per worker process: fingerprint -> operators (built once, kept for every later task)
_OPERATORS: dict[str, dict] = {}


def operator_key(scene: Scene, backend: str, device, subsets: int) -> str:
    """The fingerprint the worker cache is keyed by: cameras, grid, back-end, device, subsets."""
    d = scene.to_dict()
    optics = {"volume": d["volume"],
              "camera": [{k: v for k, v in c.items() if k != "measurement"} for c in d["camera"]]}
    text = json.dumps([optics, backend, str(device), subsets], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def worker_operators(scene: Scene, backend: str, device, subsets: int) -> tuple[dict, bool, float]:
    """(the cameras' operators, whether this call built them, seconds spent building): built
    once per worker process and scene fingerprint (``operator_key``)."""
    from ..solver import build_operators
    key = operator_key(scene, backend, device, subsets)
    if key in _OPERATORS:
        return _OPERATORS[key], False, 0.0
    t0 = time.perf_counter()
    ops = build_operators(scene, scene.camera_names, backend, device, subsets)
    _OPERATORS.clear()                     # one scene at a time: a new scene frees the old models
    _OPERATORS[key] = ops
    return ops, True, time.perf_counter() - t0


@dataclass
class FrameJob:
    """What a worker needs for one frame (pickled to it)."""
    scene: Scene                           # the held scene (noise models written in)
    frame: int
    settings: ReconstructionSettings
    gains: dict | None                     # held gains; None: estimate them (the gain frames)
    backend: str = "auto"
    device: object = None


def frame_task(job: FrameJob, previous: dict | None = None) -> dict:
    """Reconstruct one frame (on a worker); ``previous``: the result of the frame before
    (``warm_start``: its volume is the starting point).  Returns what the client writes."""
    from ..solver import reconstruct
    t0 = time.perf_counter()
    data = load_frame(job.scene, job.frame)
    t_read = time.perf_counter() - t0
    ops, built, t_build = worker_operators(job.scene, job.backend, job.device, job.settings.subsets)
    x0 = previous["volume"] if previous is not None else None
    result = reconstruct(job.scene, data, settings=job.settings, backend=job.backend, device=job.device,
                         operators=ops, gains=job.gains, x0=x0)
    report = result.report()
    return {"frame": job.frame, "volume": result.volume, "report": report, "gains": dict(result.gains),
            "seconds": time.perf_counter() - t0, "read_s": t_read, "operators_built": built,
            "operators_s": t_build, "worker_pid": os.getpid(), "warm_started": x0 is not None,
            "quality": _quality(result)}


def _quality(result) -> dict:
    """Numbers that say how a frame went without a truth to compare with."""
    cost = result.cost[-1] if result.cost else result.initial_cost
    sup = result.info.get("support") or {}
    return {"final_cost": cost, "cost_over_initial": (cost / result.initial_cost) if result.initial_cost else None,
            "iterations": result.iterations_done, "volume_sum": float(np.sum(result.volume, dtype=np.float64)),
            "volume_max": float(np.max(result.volume)), "support_voxels": sup.get("voxels"),
            "mean_iteration_s": float(np.mean(result.iteration_times)) if result.iteration_times else None}


def _reason(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text if isinstance(e, (SceneError, FileFormatError, OSError)) else f"{type(e).__name__}: {text}"


def frame_reason(frame: int, e: BaseException) -> str:
    """Why ``frame``'s task failed, in one line, without the frame number the line gives already."""
    text = _reason(e)
    prefix = f"frame {frame}: "
    return text[len(prefix):] if text.startswith(prefix) else text


def write_frame_set(out: Path, scene: Scene, res: dict, extra: dict) -> list[str]:
    """The frame's files as one set (staged, checked, committed: ``output_set``); the folder's
    lock is held by the run."""
    g = scene.volume
    names = frame_files(res["frame"])
    npy, vdb, rep = names
    frame_set = OutputSet(out, names)
    vol = np.ascontiguousarray(res["volume"], np.float32)
    frame_set.write(npy, lambda p: write_npy(p, vol))
    note = None
    try:
        ok = write_vdb(frame_set.path(vdb), vol, g.voxel_size, g.center, grid_name="emission")
    except OSError:
        raise
    except Exception as e:                   # a broken openvdb must not lose the frame
        ok, note = False, f"no {vdb}: writing it failed ({e}); {npy} holds the volume"
    if ok:
        frame_set.add(vdb)
    report = res["report"] | {"frame": res["frame"], "volume": {"shape": list(g.shape),
                                                                 "voxel_size": list(g.voxel_size),
                                                                 "center": list(g.center), "units": "mm"},
                              "files": sorted(frame_set.staged) + [rep], "vdb_note": note} | extra
    frame_set.write(rep, lambda p: write_json(p, report))
    frame_set.commit()
    return sorted(frame_set.staged)
