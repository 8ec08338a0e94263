"""Image sequences in Blender: *Reconstruct Sequence* (the backend's ``reconstruct_sequence``
on a local Dask cluster, in the background, Cancel keeps the frames written) and *Load
Sequence* (a folder of ``recon_NNNN.vdb`` as one Volume object whose frame follows the
timeline, with its isosurfaces).

Dask is not in the extension's wheels (it and its dependencies are several binary wheels per
platform and Python); Reconstruct Sequence says how to install it into Blender's Python, and
the command line (``flame-tomography reconstruct-sequence``) does the same work outside
Blender, whose folder Load Sequence then reads.
"""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import bpy
from bpy.props import StringProperty
from bpy_extras.io_utils import ImportHelper

from ...backend.scene.scene import SceneError
from .. import jobs, paths, results, sync
from .job_operator import JobOperator

DASK_FIX = (f"install it into this Blender's Python: {sys.executable} -m pip install \"dask[distributed]\"; or run "
            f"`flame-tomography reconstruct-sequence SCENE --out DIR` outside Blender and Load Sequence from DIR")


def have_dask() -> bool:
    return importlib.util.find_spec("distributed") is not None


class ReconstructSequenceJob(jobs.Job):
    """Every frame of the scene's [sequence] (backend ``sequence.reconstruct_sequence``, a local
    Dask cluster), into the output folder's ``sequence``; then Load Sequence on it."""

    label = "reconstruct sequence"

    def __init__(self, scene, out_dir, backend="opencl", device=None, workers=None):
        self.scene, self.out_dir = scene, Path(out_dir)
        self.backend, self.device, self.workers = backend, device, workers
        from ...backend.sequence.run import frame_numbers
        super().__init__(len(frame_numbers(scene)))

    @classmethod
    def from_blender(cls, bl_scene):
        if not bl_scene.flametomo.sequence_pattern:
            raise SceneError("sequence.pattern: empty; set the Sequence pattern (e.g. images/{camera}/{frame:04d}.tif, "
                             "relative to the .blend) and the last frame")
        if not have_dask():
            raise SceneError(f"Reconstruct Sequence needs Dask, which this Blender's Python lacks: {DASK_FIX}")
        scene = sync.scene_from_blender(bl_scene)
        backend, device = jobs.backend_args(bl_scene)
        return cls(scene, jobs.output_dir(bl_scene) / "sequence", backend, device).bind(bl_scene)

    def work(self):
        from ...backend.sequence.run import reconstruct_sequence
        run = reconstruct_sequence(self.scene, self.out_dir, workers=self.workers, backend=self.backend,
                                   device=self.device, progress=False,
                                   on_frame=lambda done, total, msg: self.progress.callback(done, total, msg),
                                   should_stop=lambda: self.progress.cancelled)
        self.reports += [("WARNING", m.text()) for m in run.missing]
        self.reports += [("ERROR", f"frame {f} failed: {why}") for f, why in sorted(run.failed.items())]
        return run

    def apply(self, context):
        run = self.result
        if run.frames_done or run.frames_skipped:
            load_sequence(context.scene, self.out_dir)
        what = "cancelled" if run.cancelled else "finished"
        self.reports.append(("INFO", f"sequence {what}: {len(run.frames_done)} frame(s) written, "
                                     f"{len(run.frames_skipped)} done before; files in {paths.describe(self.out_dir)}"))


def sequence_frames(folder: Path) -> tuple[list[int], dict]:
    """(the frames done, sequence.json) of a sequence folder; frames from the files when
    there is no sequence.json (a folder of recon_NNNN.vdb made elsewhere)."""
    rec_path = folder / "sequence.json"
    record = json.loads(rec_path.read_text()) if rec_path.is_file() else {}
    frames = sorted(int(e["frame"]) for e in record.get("frames", []))
    if not frames:
        numbers = (p.stem.split("_")[-1] for p in folder.glob("recon_*.vdb"))
        frames = sorted(int(n) for n in numbers if n.isdigit())
    return [f for f in frames if (folder / f"recon_{f:04d}.vdb").is_file()], record


def load_sequence(scene, folder) -> bpy.types.Object:
    """The sequence in ``folder`` as one Volume object reading ``recon_NNNN.vdb`` at scene
    frame NNNN (Blender's VDB sequence: ``is_sequence``, ``frame_start``, ``frame_duration``,
    ``frame_offset``), the scene's frame range set to the sequence's.  Isosurfaces (Volume to
    Mesh of the object) follow the frame; their levels are fractions of the sequence's
    maximum, so a frame that flickers brighter grows them."""
    import numpy as np
    folder = Path(folder)
    frames, record = sequence_frames(folder)
    if not frames:
        raise RuntimeError(f"{folder}: no recon_NNNN.vdb of a sequence (reconstruct the sequence first)")
    first, last = frames[0], frames[-1]
    maxima = {f: float(np.load(folder / f"recon_{f:04d}.npy", mmap_mode="r").max())
              for f in frames if (folder / f"recon_{f:04d}.npy").is_file()}
    brightest = max(maxima, key=maxima.get) if maxima else first
    vmax = maxima.get(brightest, 1.0)
    volume = np.load(folder / f"recon_{brightest:04d}.npy") if maxima else None
    report_path = folder / f"report_{first:04d}.json"
    grid = json.loads(report_path.read_text())["volume"] if report_path.is_file() else None
    extent = [n * d for n, d in zip(grid["shape"], grid["voxel_size"])] if grid else [1.0, 1.0, 1.0]
    ob = results.load_volume(scene, folder / f"recon_{first:04d}.vdb", vmax, extent, name="Flame sequence",
                             volume=volume, voxel_size_mm=grid["voxel_size"] if grid else None)
    vol = ob.data
    vol.is_sequence = True
    # Blender reads file number (scene frame - frame_start + 1 + frame_offset): scene frame n shows frame n
    vol.frame_start = first
    vol.frame_duration = last - first + 1
    vol.frame_offset = first - 1
    vol.sequence_mode = "CLIP"
    scene.frame_start, scene.frame_end = first, last
    scene.frame_set(first)
    ob["flametomo_sequence"] = paths.stored(folder.resolve())
    ob["flametomo_frames"] = frames
    missing = [f for f in record.get("requested", frames) if f not in frames]     # failed or lacking images
    ob["flametomo_missing_frames"] = missing
    return ob


class FLAMETOMO_OT_reconstruct_sequence(JobOperator, bpy.types.Operator):
    """Reconstruct every frame of the Sequence (one task per frame on a local Dask cluster) in the
    background; Esc or Cancel stops and keeps the frames written; a second run does only the rest"""
    bl_idname = "flametomo.reconstruct_sequence"
    bl_label = "Reconstruct Sequence"
    bl_options = {"REGISTER", "UNDO"}

    def make_job(self, context):
        return ReconstructSequenceJob.from_blender(context.scene)


class FLAMETOMO_OT_load_sequence(bpy.types.Operator, ImportHelper):
    """Load a reconstructed sequence (a folder with recon_NNNN.vdb and sequence.json) as one Volume
    object that follows the timeline"""
    bl_idname = "flametomo.load_sequence"
    bl_label = "Load Sequence"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".json"
    filter_glob: StringProperty(default="sequence.json;recon_*.vdb", options={"HIDDEN"},
                                description="Files the browser shows")

    @classmethod
    def poll(cls, context):
        return not jobs.refuse_while_running(cls, "the result it would replace")

    def execute(self, context):
        path = Path(self.filepath)
        folder = path if path.is_dir() else path.parent
        try:
            with sync.all_or_nothing():
                ob = load_sequence(context.scene, folder)
        except (RuntimeError, OSError, ValueError, KeyError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        frames = list(ob["flametomo_frames"])
        self.report({"INFO"}, f"loaded {len(frames)} frame(s) {frames[0]}–{frames[-1]} from {folder}")
        return {"FINISHED"}
