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

What the user sees.  What is wrong with the input (the frames, ``--scheduler``) is one line
before any work (``check_sequence``, ``connect_scheduler``); a failed frame is one line with its
reason, Dask's own log records stay off stderr (``dask_logs_quiet``; the local cluster's
workers log nothing below CRITICAL).  ``--workers`` is capped at the frames to do, the cores
and the memory (``plan_workers``).  Ctrl-C cancels; a second one during the clean-up waits
for it (``CtrlC``), and the local workers ignore it and end at once when closed
(``_worker_plugin``), so no lock, staging folder, worker process or traceback is left.

``warm_start``: frame ``k`` starts from frame ``k − 1``'s result, so the frames form one
chain of dependent tasks and run one after another whatever the number of workers
(parallelism 1); in exchange a frame may need fewer iterations.  Default: independent.
"""
from __future__ import annotations

import collections
import contextlib
import dataclasses
import hashlib
import json
import logging
import math
import os
import signal
import string
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..files.io import FileFormatError, write_json, write_npy, write_vdb
from ..files.output_set import OutputSet
from ..measurements.images import MeasurementError, _upright_file, camera_weights, prepare, read_counts
from ..scene.scene import Measurement, ReconstructionSettings, Scene, SceneError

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
    from ..files.io import image_pages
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


def _ranges(frames: list[int]) -> str:
    return f"frame {frames[0]}" if len(frames) == 1 else f"frames {frames[0]} to {frames[-1]}"


def check_sequence(scene: Scene, frames=None, strict: bool = False) -> tuple[list[int], list[Missing]]:
    """Before any work: ``SequenceError`` (one line naming the key, frame and file, and the fix)
    when there is nothing to reconstruct or the frames run past the recording; else (the
    frames every camera has an image of, what is missing: skipped and reported).  What
    ``reconstruct-sequence`` and ``check`` both say."""
    spec = require_sequence(scene)
    wanted = frame_numbers(scene, frames)
    present, missing = scan(scene, wanted)
    if missing and strict:
        raise SequenceError(f"missing frames (--strict): {missing[0].text()}"
                            + (f"; and {len(missing) - 1} more" if len(missing) > 1 else ""))
    lacking = collections.Counter(m.frame for m in missing)
    nothing = [f for f in wanted if lacking[f] == len(scene.camera_names)]
    where = f"--frames {frames}" if isinstance(frames, str) else f"[sequence] first = {wanted[0]}, last = {wanted[-1]}"
    if not present:
        m = missing[0]
        if len(nothing) == len(wanted):
            raise SequenceError(f"[sequence] pattern = {spec.pattern!r} matches no image of {_ranges(wanted)} "
                                f"(camera {m.camera!r}, frame {m.frame}: {m.file}: {m.why}); the pattern is "
                                f"relative to the scene's folder {scene.base_dir}")
        raise SequenceError(f"no frame of {_ranges(wanted)} has an image for every camera ({m.text()})")
    tail = [f for f in wanted if f > present[-1]]
    if tail and all(f in nothing for f in tail):
        verb = "has" if len(tail) == 1 else "have"
        step = f":{wanted[1] - wanted[0]}" if len(wanted) > 1 and wanted[1] - wanted[0] > 1 else ""
        raise SequenceError(f"{where}: {_ranges(tail)} {verb} no image for any camera (the recording ends at "
                            f"frame {present[-1]}); ask for frames up to {present[-1]} (--frames "
                            f"{wanted[0]}:{present[-1]}{step}, or [sequence] last = {present[-1]})")
    return present, missing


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

    def warn(self, text: str):
        """A line about the result (a skipped frame, a capped worker count): printed with the
        progress off too."""
        print(text, file=self.stream, flush=True)

    def step(self, frame: int, ok: bool, note: str = "", detail: str | None = None):
        self.done += ok
        self.failed += not ok
        finished = self.done + self.failed
        elapsed = time.perf_counter() - self.started
        rate = finished / elapsed if elapsed > 0 else 0.0
        left = (self.total - finished) / rate if rate > 0 else float("nan")
        self.line(f"frames {finished}/{self.total} ({self.failed} failed), {rate * 3600:.0f} frames/h, "
                  f"about {left:.0f} s left; frame {frame}: {note}")
        if self.on_frame is not None:
            self.on_frame(finished, self.total, f"frame {frame}: {detail or note}")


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


#: the form ``--scheduler`` expects
SCHEDULER_FORM = "tcp://HOST:PORT (e.g. tcp://127.0.0.1:8786)"
#: seconds a scheduler has to answer: an address that does not answer is said at once, not after Dask's 30 s
CONNECT_TIMEOUT_S = 5
#: a local worker process's memory besides its models and volumes (Python, NumPy, Dask, the
#: OpenCL runtime: about 225 MB measured on PoCL)
WORKER_BASE_BYTES = 300e6
#: set to 1 to keep Dask's own log records (the CLI's FLAME_TOMO_DEBUG)
DEBUG_ENV = "FLAME_TOMO_DEBUG"


def _distributed():
    try:
        import distributed
    except ImportError:
        raise SequenceError("reconstruct-sequence needs Dask: pip install \"dask[distributed]\"") from None
    return distributed


def check_scheduler_address(address: str) -> str:
    """``address`` as Dask spells it (``tcp://`` added where left out), or ``SequenceError``
    naming it and the expected form: said before any work."""
    _distributed()
    from distributed.comm import parse_address, parse_host_port, registry
    try:
        scheme, location = parse_address(address)
        registry.get_backend(scheme)                # an unknown scheme: ValueError naming the known ones
        if scheme in ("tcp", "tls", "ws", "wss"):
            _, port = parse_host_port(location)
            if not 0 < int(port) < 65536:
                raise ValueError(f"port {port} is not in 1..65535")
    except (ValueError, TypeError) as e:
        why = " ".join(str(e).split())
        raise SequenceError(f"--scheduler {address!r}: not a scheduler address ({why}); expected "
                            f"{SCHEDULER_FORM}") from None
    return f"{scheme}://{location}"


def connect_scheduler(address: str, timeout: float = CONNECT_TIMEOUT_S):
    """A ``distributed.Client`` of the scheduler at ``address`` (``check_scheduler_address``);
    one that does not answer within ``timeout`` s is a ``SequenceError`` with the reason."""
    address = check_scheduler_address(address)
    try:
        _handshake(address, timeout)
        return _distributed().Client(address, timeout=f"{timeout}s")
    except (OSError, ValueError) as e:          # TimeoutError, a refused connection, an unknown host
        cause = e.__cause__ if e.__cause__ is not None else e
        why = " ".join(str(cause).split()) or "it accepts the connection but sends no Dask handshake"
        if "] " in why:                        # Dask wraps the socket's error in its connector's repr
            why = why.rsplit("] ", 1)[1]
        raise SequenceError(f"--scheduler {address}: no scheduler answers within {timeout:g} s ({why}); "
                            f"check HOST:PORT, start one there with `dask scheduler`, or leave --scheduler "
                            f"out for a local cluster") from None
    except Exception as e:                     # another server's bytes read as Dask's handshake
        why = " ".join(f"{type(e).__name__}: {e}".split())
        raise SequenceError(f"--scheduler {address}: what answers there is no Dask scheduler "
                            f"({why[:120]}); check HOST:PORT (a scheduler listens on 8786 unless told "
                            f"otherwise)") from None


def _handshake(address: str, timeout: float) -> None:
    """Dask's handshake with ``address`` (``distributed.comm.connect``) within ``timeout`` s all
    told: ``Client``'s timeout covers the connection, not a server that accepts it and then says
    nothing.  In a thread of its own: the caller may be inside an event loop (a notebook)."""
    import asyncio

    from distributed.comm import connect
    failed: list[BaseException] = []

    async def talk():
        comm = await asyncio.wait_for(connect(address, timeout=timeout), timeout + 1)
        await comm.close()

    def run():
        try:
            asyncio.run(talk())
        except BaseException as e:            # handed to the caller
            failed.append(e)

    thread = threading.Thread(target=run, daemon=True, name="flametomo-scheduler-handshake")
    thread.start()
    thread.join(timeout + 3)
    if thread.is_alive():
        raise TimeoutError()
    if failed:
        raise failed[0]


def worker_bytes(scene: Scene, backend: str = "opencl", settings: ReconstructionSettings | None = None) -> float:
    """Host memory one local worker process holds: its own (``WORKER_BASE_BYTES``), the
    cameras' models (``resources.estimate_model``, kept for every later frame) and the solver's
    volumes."""
    from ..model.resources import SOLVER_VOLUMES, estimate_model
    settings = settings or scene.reconstruction
    models = sum(estimate_model(c, scene.volume, backend).host_bytes for c in scene.cameras)
    voxels = float(np.prod([float(n) for n in scene.volume.shape]))
    return WORKER_BASE_BYTES + models + 4.0 * voxels * (SOLVER_VOLUMES + 2 * settings.subsets)


def plan_workers(scene: Scene, requested: int | None, frames: int, backend: str = "opencl",
                 settings: ReconstructionSettings | None = None, cpus: int | None = None,
                 available: float | None = None) -> tuple[int, list[str]]:
    """(local worker processes to start, one note per cap): ``requested`` (default 1) capped at
    the frames to do, the machine's cores (``cpus``) and the workers whose memory
    (``worker_bytes``) fits the memory available now (``available``); ``SequenceError`` when not
    even one does."""
    from ..model.resources import gib, host_available
    n = requested or 1
    notes = []
    cpus = cpus or os.cpu_count() or 1
    if n > max(frames, 1):
        n = max(frames, 1)
        notes.append(f"{n} (one per frame to do)")
    if n > cpus:
        n = cpus
        notes.append(f"{cpus} (the machine's cores)")
    need = worker_bytes(scene, "numpy" if backend == "csr" else backend, settings)
    available = host_available() if available is None else available
    if available is not None and n * need > available:
        fit = int(available // need)
        if fit < 1:
            raise SequenceError(f"one worker process needs about {gib(need)} of memory (its models and volumes) "
                                f"but {gib(available)} are available; use fewer voxels or cameras, or another "
                                f"machine (--scheduler)")
        notes.append(f"{fit} (each needs about {gib(need)} of memory, {gib(available)} available)")
        n = fit
    if requested is not None and notes:
        return n, [f"note: --workers {requested}: starting {n} worker(s): capped at " + "; then at ".join(notes)]
    return n, []


def _worker_plugin():
    """The local cluster's worker processes (a ``distributed.WorkerPlugin``): they ignore
    Ctrl-C, which a terminal sends to them too (the client cancels and shuts them down; a
    worker stopped by it would print its traceback and be restarted), and end with
    ``os._exit`` when closed: they hold nothing to save, and a cancelled frame's OpenCL threads
    would otherwise keep the interpreter's exit waiting and abort it ("terminate called ...")."""
    from distributed import WorkerPlugin

    class QuietExit(WorkerPlugin):
        name = "flametomo-quiet-exit"

        def setup(self, worker):
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, signal.SIG_IGN)

        def teardown(self, worker):
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            os._exit(0)

    return QuietExit()


@contextlib.contextmanager
def _sigint_blocked():
    """SIGINT blocked in this thread while the local cluster starts: the threads it starts
    (Dask's event loop and the ones that spawn the worker processes, now and when a worker is
    restarted) inherit the mask, and so do the worker processes, so a terminal's Ctrl-C never
    reaches a worker, not even while it imports.  multiprocessing's resource tracker unblocks
    SIGINT in the thread that first starts it: started here, beforehand.  A Ctrl-C meanwhile
    stays pending and arrives when the block ends."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    with contextlib.suppress(Exception):
        from multiprocessing import resource_tracker
        resource_tracker.ensure_running()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def start_cluster(workers: int | None = None, scheduler: str | None = None, threads_per_worker: int = 1,
                  ctrl_c: CtrlC | None = None):
    """(a ``distributed.Client``, the cluster it owns or None): a ``LocalCluster`` of
    ``workers`` processes (default: one; see ``local_worker_env`` for why more on one CPU
    rarely pays) with one thread each, or the running scheduler at ``scheduler``.  A Ctrl-C
    while the cluster starts (``_sigint_blocked``; ``ctrl_c``'s ``deferred``) is raised once it
    has started, and the cluster closed: one cut into Dask's start would leave the half-started
    cluster to Dask's exit handler and its tracebacks."""
    distributed = _distributed()
    if scheduler:
        return connect_scheduler(scheduler), None
    n = workers or 1
    quiet = os.environ.get(DEBUG_ENV) != "1"
    cluster = client = None
    try:
        with (ctrl_c.deferred() if ctrl_c is not None else contextlib.nullcontext()), _sigint_blocked():
            # silence_logs: the workers' log records stay in them (a failed task is reported by
            # the client, one line per frame, not as Dask's "Compute Failed" block with its traceback)
            # the scheduler's HTTP server on a free port: without one Dask takes 8787 and warns
            # when another cluster holds it
            cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=threads_per_worker, processes=True,
                                               dashboard_address=":0" if _has_dashboard() else "127.0.0.1:0",
                                               env=local_worker_env(n),
                                               silence_logs=logging.CRITICAL if quiet else logging.WARN)
            client = distributed.Client(cluster)
            client.register_plugin(_worker_plugin())
    except BaseException:
        if ctrl_c is not None:
            ctrl_c.cleaning_up()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        raise
    return client, cluster


def _has_dashboard() -> bool:
    """Dask's dashboard needs bokeh."""
    import importlib.util
    return importlib.util.find_spec("bokeh") is not None


@contextlib.contextmanager
def dask_logs_quiet():
    """Dask's log records in this process (the scheduler of a local cluster, the client: a
    failed or cancelled task, a worker shutting down) kept off stderr for the run: every
    failure reaches the user as one line naming the frame.  ``FLAME_TOMO_DEBUG=1`` keeps them."""
    if os.environ.get(DEBUG_ENV) == "1":
        yield
        return
    _distributed()                              # its logging is configured when imported
    # the handlers of "distributed" (its children propagate to them, with levels of their own);
    # asyncio and tornado log through the root logger's last resort
    handlers = list(logging.getLogger("distributed").handlers)
    loggers = [logging.getLogger(name) for name in ("asyncio", "tornado", "bokeh")]
    saved = [h.level for h in handlers], [lg.level for lg in loggers]
    for h in handlers:
        h.setLevel(logging.CRITICAL + 1)
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for h, level in zip(handlers, saved[0]):
            h.setLevel(level)
        for lg, level in zip(loggers, saved[1]):
            lg.setLevel(level)


class CtrlC:
    """The run's Ctrl-C (main thread only): the first raises ``KeyboardInterrupt`` (the run
    cancels); a later one, while the run writes ``sequence.json``, shuts the cluster down and
    releases the folder, only says it is on its way: interrupting that clean-up would leave the
    lock, the staging folder and worker processes behind."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.count = 0                      # Ctrl-Cs seen
        self.interrupted = False            # the run was cancelled by one (maybe through a deferring commit)
        self.waiting = False                # in the clean-up: a Ctrl-C waits for it
        self.said = False
        self.deferring = False              # in ``deferred``: a Ctrl-C is held until its end
        self.pending = False
        self.previous = None

    def _handler(self, signum, frame):
        self.count += 1
        if self.deferring and not self.waiting:
            self.pending = True
            return
        if not self.waiting:
            self.interrupted = self.waiting = True
            raise KeyboardInterrupt
        if not self.said:
            self.said = True
            with contextlib.suppress(Exception):     # a print cut into by this one: say nothing
                print("cancelling: shutting the workers down and releasing the output folder; a moment",
                      file=self.stream, flush=True)

    def cancelling(self):
        """The run is cancelled (the Ctrl-C may have come through a commit's deferral): from now
        on Ctrl-C waits."""
        self.interrupted = self.waiting = True

    def cleaning_up(self):
        """The clean-up has begun: a Ctrl-C waits for its end."""
        self.waiting = True

    @contextlib.contextmanager
    def deferred(self):
        """A Ctrl-C inside the block is raised at its end (not inside Dask's cluster start)."""
        self.deferring = True
        try:
            yield
        finally:
            self.deferring = False
        if self.pending and not self.waiting:
            self.pending = False
            self.interrupted = self.waiting = True
            raise KeyboardInterrupt

    def __enter__(self) -> CtrlC:
        if threading.current_thread() is threading.main_thread():
            self.previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGINT, self.previous)
            self.previous = None


def reconstruct_sequence(scene: Scene, out, frames=None, *, client=None, workers: int | None = None,
                         scheduler: str | None = None, warm_start: bool = False, strict: bool = False,
                         settings: ReconstructionSettings | None = None, backend: str = "auto", device=None,
                         progress: bool = True, stream=None, extra: dict | None = None, on_frame=None,
                         should_stop=None, ctrl_c: CtrlC | None = None) -> SequenceRun:
    """Reconstruct the frames of ``scene``'s ``[sequence]`` (module doc) into ``out``.

    ``frames``: ``"A:B[:S]"`` or a tuple (default: the scene's first..last).  ``client``: a
    ``distributed.Client`` to use (else one is started: ``scheduler``, or a ``LocalCluster``
    of ``workers`` processes, capped by ``plan_workers``, closed at the end).  ``strict``: a
    missing frame is an error.  ``settings``: default ``scene.reconstruction``.  ``progress``:
    the progress lines (warnings about the result are printed either way).  Ctrl-C cancels the
    outstanding tasks; what is written stays (``cancelled=True``), a second Ctrl-C during the
    clean-up waits for it; so does ``should_stop()`` turning true (polled; the Blender add-on's
    Cancel).  ``ctrl_c``: a ``CtrlC`` the caller entered already (the CLI keeps it until the
    process ends).  ``on_frame(done, total, message)``: called after each frame (written or
    failed).  A frame whose task fails is in ``failed`` with its reason; the others are written."""
    settings = settings or scene.reconstruction
    wanted = frame_numbers(scene, frames)
    spec = require_sequence(scene)
    out = Path(out)
    present, missing = check_sequence(scene, frames, strict)
    say = SequenceProgress(0, stream, enabled=progress, on_frame=on_frame)
    owned = client is None
    cluster = None
    with (contextlib.nullcontext(ctrl_c) if ctrl_c is not None else CtrlC(say.stream)) as ctrl_c, \
            dask_logs_quiet():
        if owned and scheduler:                 # a scheduler that does not answer: said before the folder is touched
            client = connect_scheduler(scheduler)
        try:
            outset = OutputSet(out, [SEQUENCE_JSON]).open()          # the lock for the whole run; recovery
        except BaseException:
            if owned and client is not None:
                ctrl_c.cleaning_up()
                client.close()
            raise
        try:
            fp = sequence_fingerprint(scene, settings, backend, warm_start)
            record = read_record(out)
            if record is not None and record.get("fingerprint") != fp:
                raise SequenceError(f"{out / SEQUENCE_JSON}: written by a run of another scene or settings "
                                    f"(fingerprint {record.get('fingerprint')}, this run {fp}); use another --out, "
                                    f"or remove {SEQUENCE_JSON} to start afresh")
            finished = _finished(out, record, wanted, fp) if record is not None else {}
            todo = [f for f in present if f not in finished]
            skipped = [f for f in present if f in finished]
            say.total = len(todo)
            for m in missing:
                say.warn(f"warning: skipped {m.text()}")
            if owned and client is None:
                n, notes = plan_workers(scene, workers, len(todo) or 1, backend, settings)
                for note in notes:
                    say.warn(note)
                client, cluster = start_cluster(n, ctrl_c=ctrl_c)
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
                        extra or {}, should_stop, present, ctrl_c)
        finally:
            ctrl_c.cleaning_up()                # runs to its end
            try:
                if owned and client is not None:
                    client.close()
                    if cluster is not None:
                        cluster.close()
            finally:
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
        why = {}
        for f, fut in zip(gain_frames, futures):
            try:
                per_frame[f] = fut.result()["gains"]
            except Exception as e:                # a bad frame: the others decide (it fails again among
                why[f] = frame_reason(f, e)       # the frames, and is reported once, there)
        if not per_frame:
            first = min(why)
            raise SequenceError(f"no frame of {gain_frames} could be reconstructed to estimate the gains (frame "
                                f"{first}: {why[first]}); fix those frames or start later (--frames)")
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


def frame_reason(frame: int, e: BaseException) -> str:
    """Why ``frame``'s task failed, in one line, without the frame number the line gives already."""
    text = _reason(e)
    prefix = f"frame {frame}: "
    return text[len(prefix):] if text.startswith(prefix) else text


def _run_frames(client, held, settings, backend, device, todo, gains, warm_start, out, record, run, say, extra,
                should_stop=None, present=(), ctrl_c=None):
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
                reason = frame_reason(f, e)
                run.failed[f] = reason
                record["failed"].append({"frame": f, "reason": reason})
                _write_record(out, record)
                say.step(f, False, "failed (the reason at the end)", f"failed: {reason}")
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
            run.frames_done.append(f)                # written: before the record, which a Ctrl-C may cut short
            _write_record(out, record)
            say.step(f, True, f"{res['seconds']:.1f} s on worker pid {res['worker_pid']}")
    except KeyboardInterrupt:
        if ctrl_c is not None:
            ctrl_c.cancelling()
        run.cancelled = True
        client.cancel(list(futures))
        # a Ctrl-C during a frame's commit comes once its set is in place, before the record
        # lists it: adopted here as a restart would (its report names this sequence)
        for f, entry in _finished(out, record, todo, record["fingerprint"]).items():
            if f not in entries:
                entries[f] = entry
                run.frames_done.append(f)
        record["frames"] = [entries[k] for k in sorted(entries)]
        record["cancelled"] = True
        with contextlib.suppress(KeyboardInterrupt):     # one deferred by the commit: the record is written
            _write_record(out, record)
        say.line(f"cancelled: {len(run.frames_done)} frame(s) written this run; the others are cancelled")
    finally:
        stop.set()
