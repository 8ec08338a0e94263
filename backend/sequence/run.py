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

import contextlib
import dataclasses
import hashlib
import json
import math
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..files.io import write_json
from ..files.output_set import OutputSet
from ..scene.scene import ReconstructionSettings, Scene
from .cluster import CtrlC, _has_dashboard, connect_scheduler, dask_logs_quiet, plan_workers, start_cluster
from .frames import SequenceError, check_sequence, frame_numbers, held_scene, load_frame, require_sequence
from .task import FrameJob, frame_files, frame_reason, frame_task, write_frame_set

SEQUENCE_JSON = "sequence.json"
SEQUENCE_VERSION = 1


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
            fp, record, finished = _earlier_run(out, scene, settings, backend, warm_start, wanted)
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
            _say_cluster(client, say)
            if skipped:
                say.line(f"{len(skipped)} frame(s) already done in {out} (kept as they are); {len(todo)} to do")
            if record is None:
                record = _start_record(scene, settings, backend, device, warm_start, fp, present, spec, client, say)
            held = held_scene_from_record(scene, record)
            gains = record["held"]["gains"]
            _restart_record(out, record, wanted, missing, finished)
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


def _earlier_run(out: Path, scene: Scene, settings: ReconstructionSettings, backend: str, warm_start: bool,
                 wanted: list[int]) -> tuple[str, dict | None, dict]:
    """(this run's fingerprint, the ``sequence.json`` an earlier run left in ``out`` or None,
    frame -> entry of the frames it finished); a record of another scene or settings is an error."""
    fp = sequence_fingerprint(scene, settings, backend, warm_start)
    record = read_record(out)
    if record is not None and record.get("fingerprint") != fp:
        raise SequenceError(f"{out / SEQUENCE_JSON}: written by a run of another scene or settings "
                            f"(fingerprint {record.get('fingerprint')}, this run {fp}); use another --out, "
                            f"or remove {SEQUENCE_JSON} to start afresh")
    finished = _finished(out, record, wanted, fp) if record is not None else {}
    return fp, record, finished


def _say_cluster(client, say: SequenceProgress) -> None:
    """The cluster's workers, scheduler and dashboard, on the progress stream."""
    link = client.dashboard_link if _has_dashboard() else None
    say.line(f"dask: {len(client.scheduler_info().get('workers', {}))} worker(s), scheduler "
             f"{client.scheduler.address}; dashboard: {link or 'none (pip install bokeh for one)'}")


def _restart_record(out: Path, record: dict, wanted: list[int], missing: list, finished: dict) -> None:
    """``record`` made this run's before any frame (what is on disk, adopted frames included;
    this run's missing frames and none failed yet), and written."""
    record["missing"] = [dataclasses.asdict(m) for m in missing]
    record["failed"] = []
    record.pop("cancelled", None)
    record["requested"] = wanted
    record["frames"] = [finished[k] for k in sorted(finished)]     # what is on disk, adopted ones included
    _write_record(out, record)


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
            entry["files"] = write_frame_set(out, held, res, extra | {"held_gains": gains, "sequence": {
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
