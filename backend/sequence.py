"""Image sequences (``[sequence]``, ``reconstruct-sequence``): every frame reconstructed as one
task on a Dask cluster, the results written by the client as one complete set per frame.

Input.  ``[sequence] pattern`` names each camera's frame files relative to the scene, with
``{camera}`` and ``{frame}`` (a ``str.format`` pattern: ``images/{camera}/{frame:04d}.tif``);
a pattern without ``{frame}`` names one multi-page TIFF per camera whose page (from 0) is
the frame.  A camera's file (or page) of frame ``n`` is number ``n + frame_offset``
(``[camera.measurement] frame_offset``: a camera whose numbering is shifted).  Frames are
``first, first + step, … <= last`` (``--frames A:B[:S]``: A to B included).  A frame that a
camera lacks is skipped and reported naming the camera, the frame and the file
(``strict``: an error, before any work).

Per-sequence quantities, held for every frame so that frames do not flicker with their
estimates' noise:

* **gains**: estimated (``estimate_gains``) on the first ``gain_frames`` frames, each
  reconstructed on its own; their geometric mean per camera (the reference camera's 1)
  is then passed to every frame as known gains (``reconstruct(..., gains=)``).  With
  ``estimate_gains = false`` every gain is 1, as for one frame.
* **noise model**: each camera's read noise and photons per unit, given in the scene or
  estimated from the first frame, held as if the scene gave them (``held_scene``).
* **support**: *per frame*.  ``"auto"`` comes from each frame's own dark pixels — the
  flame moves, and a support held from the first frames would cut off where it goes;
  ``"none"`` and a support file are the same for every frame anyway.

Work.  Every frame is one task (``frame_task``); each worker process builds the cameras'
operators once and keeps them (``worker_operators``: a per-process cache keyed by the
fingerprint of the cameras, the grid and the back-end), so a task only reads its images
and iterates.  The results (volume, report) go back to the client, which writes each frame
as one set (``recon_0001.npy``, ``recon_0001.vdb``, ``report_0001.json``) through the
output layer (``output_set``), then ``sequence.json`` (held quantities, frames done with
their times, gains and quality numbers, failed and missing frames), replaced atomically
after every frame.  The folder's lock is held for the whole run.  A run started again on
the same folder (same scene and settings: ``sequence.json``'s fingerprint) reuses the held
quantities and does only the frames not done, leaving the finished frames' files as they
are.  A frame whose task fails (a corrupt image) is reported with the reason; the others
finish.  A worker that dies has its tasks run again elsewhere (Dask's scheduler).

``warm_start``: frame ``k`` starts from frame ``k − 1``'s result, so the frames form one
chain of dependent tasks and run one after another whatever the number of workers
(parallelism 1); in exchange a frame may need fewer iterations.  Default: independent.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import string
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import FileFormatError, write_json, write_npy, write_vdb
from .measurements import (
    MeasurementError,
    _upright_file,
    camera_weights,
    prepare,
    read_counts,
)
from .output_set import OutputSet
from .scene import Measurement, ReconstructionSettings, Scene, SceneError

SEQUENCE_JSON = "sequence.json"
#: one frame's set of files (``{n}``: the frame number, 4 digits or more)
FRAME_FILES = ("recon_{n}.npy", "recon_{n}.vdb", "report_{n}.json")
SEQUENCE_VERSION = 1


class SequenceError(SceneError):
    """An unusable sequence (the message names the key, camera, frame or file)."""


def frame_files(frame: int) -> list[str]:
    n = f"{frame:04d}"
    return [f.format(n=n) for f in FRAME_FILES]


# -- frames and their files --------------------------------------------------------------------

def parse_frames(text: str) -> tuple[int, int, int]:
    """``A:B[:S]`` (``--frames``): frames A to B included, step S (default 1)."""
    parts = text.split(":")
    expected = f"--frames {text!r}: expected A:B or A:B:S with integers 0 <= A <= B and S >= 1"
    if len(parts) not in (2, 3) or not all(p.strip().isdigit() for p in parts):
        raise SequenceError(expected)
    a, b = int(parts[0]), int(parts[1])
    s = int(parts[2]) if len(parts) == 3 else 1
    if b < a or s < 1:
        raise SequenceError(expected)
    return a, b, s


def frame_numbers(scene: Scene, frames: str | tuple | None = None) -> list[int]:
    """The frames to reconstruct: ``[sequence]`` first..last by step, or ``frames``
    (``"A:B[:S]"`` or a tuple)."""
    spec = require_sequence(scene)
    if frames is None:
        a, b, s = spec.first, spec.last, spec.step
    else:
        a, b, s = parse_frames(frames) if isinstance(frames, str) else tuple(frames)
    return list(range(a, b + 1, s))


def require_sequence(scene: Scene):
    if scene.sequence is None:
        raise SequenceError("the scene has no [sequence] section: add one with pattern (e.g. "
                            "\"images/{camera}/{frame:04d}.tif\") and last (the last frame number)")
    return scene.sequence


def _multi_page(pattern: str) -> bool:
    return "frame" not in {name for _, name, _, _ in string.Formatter().parse(pattern) if name is not None}


def frame_source(scene: Scene, camera: str, frame: int) -> tuple[Path, int | None]:
    """(file, page or None) of ``camera``'s image of ``frame``."""
    spec = require_sequence(scene)
    meas = scene.measurements.get(camera)
    number = frame + (meas.frame_offset if meas is not None else 0)
    if number < 0:
        raise SequenceError(f"camera {camera!r}: frame {frame} with [camera.measurement].frame_offset = "
                            f"{meas.frame_offset if meas else 0} is file number {number} < 0")
    if _multi_page(spec.pattern):
        return scene.resolve(spec.pattern.format(camera=camera)), number
    return scene.resolve(spec.pattern.format(camera=camera, frame=number)), None


@dataclass
class Missing:
    frame: int
    camera: str
    file: str
    why: str

    def text(self) -> str:
        return f"frame {self.frame}: camera {self.camera!r} has no image ({self.file}: {self.why})"


def scan(scene: Scene, frames: list[int]) -> tuple[list[int], list[Missing]]:
    """(the frames every camera has a file (page) for, what is missing), from file names and
    page counts only (nothing is read: a corrupt file fails its frame's task)."""
    from .io import image_pages
    pages: dict[Path, int] = {}
    ok, missing = [], []
    for frame in frames:
        lacking = []
        for cam in scene.camera_names:
            path, page = frame_source(scene, cam, frame)
            if not path.is_file():
                lacking.append(Missing(frame, cam, str(path), "a folder" if path.is_dir() else "no such file"))
                continue
            if page is not None:
                if path not in pages:
                    try:
                        pages[path] = image_pages(path)
                    except FileFormatError:
                        pages[path] = 1 << 30         # unreadable: its frames' tasks report why
                if page >= pages[path]:
                    lacking.append(Missing(frame, cam, str(path), f"no page {page}, it has {pages[path]}"))
        (missing.extend(lacking) if lacking else ok.append(frame))
    return ok, missing


def load_frame(scene: Scene, frame: int, noise_weights: bool = True) -> dict:
    """Every camera's validated ``CameraMeasurement`` of ``frame`` (weights, Bayer channel,
    orientation and noise model as ``load_measurements`` reads them for one image)."""
    images, sources, bayer = {}, {}, {}
    for name in scene.camera_names:
        meas = scene.measurements.get(name)
        path, page = frame_source(scene, name, frame)
        where = f"{path}" + (f" page {page}" if page is not None else "")
        try:
            raw = read_counts(path, meas, page=page or 0)
        except FileFormatError as e:
            raise MeasurementError(f"frame {frame}: camera {name!r}: image: {e}") from None
        images[name] = _upright_file(scene, name, raw, meas, "image", where)
        sources[name] = {"image": where}
        if meas is not None and meas.bayer:
            bayer[name] = meas.bayer
    weights, w_sources = camera_weights(scene, scene.camera_names)
    for name, src in w_sources.items():
        sources[name]["weights"] = src
    orientations = {n: (scene.measurements[n].orientation if n in scene.measurements else "upright") for n in images}
    try:
        return prepare(scene, images, weights, bayer, True, sources, orientations, noise_weights)
    except MeasurementError as e:
        raise MeasurementError(f"frame {frame}: {e}") from None


def held_scene(scene: Scene, data: dict) -> Scene:
    """``scene`` with each camera's noise model held: the read noise and photons per unit of
    ``data`` (a frame's measurements: given or estimated) written into its measurement."""
    meas = {}
    for name in scene.camera_names:
        m = scene.measurements.get(name) or Measurement()
        noise = data[name].noise if name in data else None
        if noise is not None:
            m = dataclasses.replace(m, read_noise=float(noise.read_noise),
                                    photons_per_unit=float(noise.photons_per_unit))
        meas[name] = m
    return dataclasses.replace(scene, measurements=meas)


# -- the work of one frame (runs on a worker) ---------------------------------------------------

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
    from .solver import build_operators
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
    from .solver import reconstruct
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


# -- the client --------------------------------------------------------------------------------

def sequence_fingerprint(scene: Scene, settings: ReconstructionSettings, backend: str, warm_start: bool) -> str:
    """What a restarted run must share with the one that wrote ``sequence.json``: the scene
    (cameras, grid, measurements, the [sequence] pattern and gain frames), the settings, the
    back-end and the warm start (not the frame range: a restart may ask for more frames)."""
    d = scene.to_dict()
    seq = d.get("sequence", {})
    d["sequence"] = {k: v for k, v in seq.items() if k in ("pattern", "gain_frames")}
    text = json.dumps([d, dataclasses.asdict(settings), backend, warm_start], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _noise_summary(scene: Scene, data: dict, frame: int) -> dict:
    out = {}
    for name, m in data.items():
        n = m.noise.summary() if m.noise is not None else None
        if n is not None:
            n["held_from"] = f"frame {frame}" if "estimated" in (n["read_noise_source"], n["photons_per_unit_source"]) \
                else "the scene"
        out[name] = n
    return out


class SequenceProgress:
    """Frames done / total, the rate, the time left and the dashboard, on a stream (stderr)."""

    def __init__(self, total: int, stream=None, dashboard: str | None = None, enabled: bool = True,
                 on_frame=None):
        self.total, self.done, self.failed = total, 0, 0
        self.on_frame = on_frame
        self.stream = stream or sys.stderr
        self.dashboard, self.enabled = dashboard, enabled
        self.started = time.perf_counter()

    def line(self, text: str):
        if self.enabled:
            print(text, file=self.stream, flush=True)

    def step(self, frame: int, ok: bool, note: str = ""):
        self.done += ok
        self.failed += not ok
        finished = self.done + self.failed
        elapsed = time.perf_counter() - self.started
        rate = finished / elapsed if elapsed > 0 else 0.0
        left = (self.total - finished) / rate if rate > 0 else float("nan")
        self.line(f"frames {finished}/{self.total} ({self.failed} failed), {rate * 3600:.0f} frames/h, "
                  f"about {left:.0f} s left; frame {frame}: {note}")
        if self.on_frame is not None:
            self.on_frame(finished, self.total, f"frame {frame}: {note}")


@dataclass
class SequenceRun:
    """What ``reconstruct_sequence`` did: the frames written, failed and missing, the held
    quantities and the held scene (to reconstruct a single frame exactly as the sequence did:
    ``reconstruct(run.scene, load_frame(run.scene, n), settings=run.settings, gains=run.gains)``)."""
    out: Path
    frames_done: list
    frames_skipped: list              # done by an earlier run
    failed: dict                      # frame -> reason
    missing: list                     # Missing
    gains: dict
    scene: Scene
    settings: ReconstructionSettings
    cancelled: bool = False
    record: dict = dataclasses.field(default_factory=dict)      # sequence.json's content


def _write_frame_set(out: Path, scene: Scene, res: dict, extra: dict) -> list[str]:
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


def _write_record(out: Path, record: dict):
    s = OutputSet(out, [SEQUENCE_JSON])
    s.write(SEQUENCE_JSON, lambda p: write_json(p, record))
    s.commit()


def read_record(out) -> dict | None:
    """``sequence.json`` of ``out`` (None when there is none); a damaged one is an error."""
    p = Path(out) / SEQUENCE_JSON
    if not p.is_file():
        return None
    try:
        rec = json.loads(p.read_text())
        if not isinstance(rec, dict) or rec.get("version") != SEQUENCE_VERSION:
            raise ValueError("not a sequence record of this version")
        return rec
    except (OSError, ValueError) as e:
        raise SequenceError(f"{p}: unreadable ({e}); remove it to start the sequence afresh") from None


def _finished(out: Path, record: dict | None, frames, fingerprint: str) -> dict:
    """frame -> its entry, for the frames whose files are all in ``out``: those ``record``
    lists, and those of ``frames`` whose report says they belong to this sequence
    (``fingerprint``) though ``record`` lacks them (the run stopped after writing the frame's
    set, before ``sequence.json``)."""
    listed = {int(e["frame"]): e for e in (record or {}).get("frames", [])}
    out_entries = {}
    for f in sorted(set(listed) | set(frames)):
        entry = listed.get(f)
        if entry is None:
            rep = out / frame_files(f)[2]
            try:
                seq = json.loads(rep.read_text()).get("sequence") or {} if rep.is_file() else {}
            except (OSError, ValueError):
                seq = {}
            if seq.get("fingerprint") != fingerprint or not isinstance(seq.get("entry"), dict):
                continue
            entry = seq["entry"] | {"files": json.loads(rep.read_text()).get("files", [])}
        if entry.get("files") and all((out / name).is_file() for name in entry["files"]):
            out_entries[f] = entry
    return out_entries


def local_worker_env(workers: int) -> dict:
    """Environment of a local cluster's workers: PoCL (the OpenCL CPU device) runs every kernel
    on all the machine's cores, so N workers on one CPU share them, ``cpus // N`` threads each
    (``POCL_MAX_PTHREAD_COUNT``), instead of N × cpus threads fighting; a GPU ignores it.  A
    value the user set is kept."""
    if "POCL_MAX_PTHREAD_COUNT" in os.environ:
        return {}
    return {"POCL_MAX_PTHREAD_COUNT": str(max(1, (os.cpu_count() or 1) // max(workers, 1)))}


def start_cluster(workers: int | None = None, scheduler: str | None = None, threads_per_worker: int = 1):
    """(a ``distributed.Client``, the cluster it owns or None): a ``LocalCluster`` of
    ``workers`` processes (default: one; see ``local_worker_env`` for why more on one CPU
    rarely pays) with one thread each, or the running scheduler at ``scheduler``."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise SequenceError("reconstruct-sequence needs Dask: pip install \"dask[distributed]\"") from None
    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except OSError as e:
            raise SequenceError(f"--scheduler {scheduler}: cannot connect ({e}); start one with "
                                f"`dask scheduler` (or leave --scheduler out for a local cluster)") from None
    n = workers or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=threads_per_worker, processes=True,
                           dashboard_address=":0" if _has_dashboard() else None, env=local_worker_env(n))
    return Client(cluster), cluster


def _has_dashboard() -> bool:
    """Dask's dashboard needs bokeh."""
    import importlib.util
    return importlib.util.find_spec("bokeh") is not None


def reconstruct_sequence(scene: Scene, out, frames=None, *, client=None, workers: int | None = None,
                         scheduler: str | None = None, warm_start: bool = False, strict: bool = False,
                         settings: ReconstructionSettings | None = None, backend: str = "auto", device=None,
                         progress: bool = True, stream=None, extra: dict | None = None, on_frame=None,
                         should_stop=None) -> SequenceRun:
    """Reconstruct the frames of ``scene``'s ``[sequence]`` (module doc) into ``out``.

    ``frames``: ``"A:B[:S]"`` or a tuple (default: the scene's first..last).  ``client``: a
    ``distributed.Client`` to use (else one is started: ``scheduler``, or a ``LocalCluster``
    of ``workers`` processes, closed at the end).  ``strict``: a missing frame is an error.
    ``settings``: default ``scene.reconstruction``.  Ctrl-C cancels the outstanding tasks;
    what is written stays (``cancelled=True``), and so does ``should_stop()`` turning true
    (polled; the Blender add-on's Cancel).  ``on_frame(done, total, message)``: called after
    each frame (written or failed).  A frame whose task fails is in ``failed`` with its
    reason; the others are written."""
    settings = settings or scene.reconstruction
    wanted = frame_numbers(scene, frames)
    spec = require_sequence(scene)
    out = Path(out)
    present, missing = scan(scene, wanted)
    if missing and strict:
        raise SequenceError(f"missing frames (--strict): {missing[0].text()}"
                            + (f"; and {len(missing) - 1} more" if len(missing) > 1 else ""))
    if not present:
        first = missing[0].text() if missing else "no frames"
        raise SequenceError(f"no frame has an image for every camera ({first})")
    outset = OutputSet(out, [SEQUENCE_JSON]).open()          # the lock for the whole run; recovery
    owned = client is None
    cluster = None
    try:
        fp = sequence_fingerprint(scene, settings, backend, warm_start)
        record = read_record(out)
        if record is not None and record.get("fingerprint") != fp:
            raise SequenceError(f"{out / SEQUENCE_JSON}: written by a run of another scene or settings (fingerprint "
                                f"{record.get('fingerprint')}, this run {fp}); use another --out, or remove "
                                f"{SEQUENCE_JSON} to start afresh")
        finished = _finished(out, record, wanted, fp) if record is not None else {}
        todo = [f for f in present if f not in finished]
        skipped = [f for f in present if f in finished]
        say = SequenceProgress(len(todo), stream, enabled=progress, on_frame=on_frame)
        for m in missing:
            say.line(f"warning: skipped {m.text()}")
        if owned:
            client, cluster = start_cluster(workers, scheduler)
        link = client.dashboard_link if _has_dashboard() else None
        say.line(f"dask: {len(client.scheduler_info().get('workers', {}))} worker(s), scheduler "
                 f"{client.scheduler.address}; dashboard: {link or 'none (pip install bokeh for one)'}")
        if skipped:
            say.line(f"{len(skipped)} frame(s) already done in {out} (kept as they are); {len(todo)} to do")
        if record is None:
            record = _start_record(scene, settings, backend, device, warm_start, fp, present, spec, client, say)
        held = held_scene_from_record(scene, record)
        gains = record["held"]["gains"]
        record["missing"] = [dataclasses.asdict(m) for m in missing]
        record["failed"] = []
        record.pop("cancelled", None)
        record["requested"] = wanted
        record["frames"] = [finished[k] for k in sorted(finished)]     # what is on disk, adopted ones included
        _write_record(out, record)
        run = SequenceRun(out, [], skipped, {}, missing, gains, held, settings, record=record)
        _run_frames(client, held, settings, backend, device, todo, gains, warm_start, out, record, run, say,
                    extra or {}, should_stop, present)
    finally:
        if owned and client is not None:
            client.close()
            if cluster is not None:
                cluster.close()
        outset.close()
    return run


def _start_record(scene, settings, backend, device, warm_start, fp, present, spec, client, say) -> dict:
    """The held quantities of a new sequence: the noise models of its first frame, the gains
    of its first ``gain_frames`` frames (reconstructed on the cluster, gains estimated)."""
    first = present[0]
    data = load_frame(scene, first)              # the client reads one frame: the noise models
    held = held_scene(scene, data)
    gain_frames = present[:spec.gain_frames]
    gains = {n: 1.0 for n in scene.camera_names}
    per_frame: dict = {}
    if settings.estimate_gains and len(scene.cameras) > 1:
        say.line(f"estimating the gains on frame(s) {gain_frames} (held for the whole sequence)")
        futures = [client.submit(frame_task, FrameJob(held, f, settings, None, backend, device), pure=False,
                                 key=f"gains-{f}-{uuid.uuid4().hex[:8]}") for f in gain_frames]
        for f, fut in zip(gain_frames, futures):
            try:
                per_frame[f] = fut.result()["gains"]
            except Exception as e:                # a bad frame: the others decide
                say.line(f"warning: frame {f} cannot give gains: {_reason(e)}")
        if not per_frame:
            raise SequenceError(f"no frame of {gain_frames} could be reconstructed to estimate the gains "
                                f"(see the warnings); fix those frames or start later (--frames)")
        gains = {n: float(math.exp(np.mean([math.log(max(g[n], 1e-300)) for g in per_frame.values()])))
                 for n in scene.camera_names}
    return {"version": SEQUENCE_VERSION, "fingerprint": fp, "backend": backend, "warm_start": warm_start,
            "settings": dataclasses.asdict(settings),
            "held": {"gains": gains, "gains_from_frames": {str(k): v for k, v in per_frame.items()},
                     "gains_rule": ("geometric mean of the gains estimated on the first gain_frames frames"
                                    if per_frame else "estimate_gains = false or one camera: every gain 1"),
                     "noise": _noise_summary(scene, data, first),
                     "noise_values": {n: [m.read_noise, m.photons_per_unit]
                                      for n, m in held.measurements.items() if m.read_noise is not None},
                     "support": f"per frame ({settings.support})"},
            "frames": [], "failed": [], "missing": []}


def held_scene_from_record(scene: Scene, record: dict) -> Scene:
    """The scene with the noise models that ``sequence.json`` holds."""
    meas = dict(scene.measurements)
    for name, (read, ppu) in record["held"].get("noise_values", {}).items():
        if name in meas:
            meas[name] = dataclasses.replace(meas[name], read_noise=float(read),
                                             photons_per_unit=float(ppu) if ppu is not None else math.inf)
    return dataclasses.replace(scene, measurements=meas)


def _reason(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text if isinstance(e, (SceneError, FileFormatError, OSError)) else f"{type(e).__name__}: {text}"


def _run_frames(client, held, settings, backend, device, todo, gains, warm_start, out, record, run, say, extra,
                should_stop=None, present=()):
    import threading

    from distributed import as_completed
    futures = {}
    by_frame: dict = {}
    order = list(present) or list(todo)
    for i, f in enumerate(todo):
        job = FrameJob(held, f, settings, gains, backend, device)
        previous = None
        if warm_start and order.index(f) > 0:       # the chain: the frame before, running or on disk
            before = order[order.index(f) - 1]
            previous = by_frame.get(before)
            if previous is None and (out / frame_files(before)[0]).is_file():
                previous = {"volume": np.load(out / frame_files(before)[0])}
        # earlier frames first (priority), each task once (pure=False: no result reused by key)
        fut = client.submit(frame_task, job, previous, pure=False,
                            priority=len(todo) - i, key=f"frame-{f}-{uuid.uuid4().hex[:8]}")
        futures[fut], by_frame[f] = f, fut
    entries = {int(e["frame"]): e for e in record["frames"]}
    say.started = time.perf_counter()            # the rate of the frames, not of the set-up
    pending = as_completed(list(futures))
    stop = threading.Event()
    if should_stop is not None:                 # cancels the tasks: as_completed then yields them at once
        def watch():
            while not stop.wait(0.2):
                if should_stop():
                    stop.set()
                    client.cancel(list(futures))
        threading.Thread(target=watch, daemon=True, name="flametomo-sequence-cancel").start()
    try:
        for fut in pending:
            f = futures[fut]
            if stop.is_set() and should_stop is not None and should_stop():
                raise KeyboardInterrupt
            try:
                res = fut.result()
            except Exception as e:
                reason = _reason(e)
                run.failed[f] = reason
                record["failed"].append({"frame": f, "reason": reason})
                _write_record(out, record)
                say.step(f, False, f"failed: {reason}")
                continue
            entry = {"frame": f, "files": [], "seconds": res["seconds"], "read_s": res["read_s"],
                     "operators_built": res["operators_built"], "operators_s": res["operators_s"],
                     "worker_pid": res["worker_pid"], "gains": res["gains"], "quality": res["quality"],
                     "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
            # the frame's report holds its sequence.json entry: a run stopped between the two
            # (Ctrl-C, a killed client) finds the frame complete next time (``_finished``)
            entry["files"] = _write_frame_set(out, held, res, extra | {"held_gains": gains, "sequence": {
                "fingerprint": record["fingerprint"], "entry": entry}})
            entries[f] = entry
            record["frames"] = [entries[k] for k in sorted(entries)]     # in frame order
            _write_record(out, record)
            run.frames_done.append(f)
            say.step(f, True, f"{res['seconds']:.1f} s on worker pid {res['worker_pid']}")
    except KeyboardInterrupt:
        run.cancelled = True
        client.cancel(list(futures))
        record["cancelled"] = True
        _write_record(out, record)
        say.line(f"cancelled: {len(run.frames_done)} frame(s) written this run; the others are cancelled "
                 f"(run again to do them)")
    finally:
        stop.set()
