"""Long jobs (simulate, reconstruct) off Blender's main thread.

A job is made in the main thread from Blender data (``from_blender``: the
scene, images and settings become plain backend objects and numpy arrays),
runs the backend (``run`` synchronously, or ``start`` in a worker thread that
never touches ``bpy``), and is finished in the main thread again
(``finish``: results into Blender).  The operators poll a started job from a
modal timer; scripts and headless tests, where timers never fire, call
``run`` or ``start``/``wait`` and then ``finish`` themselves.

Only one job runs at a time (``active()``).  ``cancel()`` asks the backend to
stop at the next step; a cancelled reconstruction still returns its last
iterate, which ``finish`` loads like a finished one.
"""
from __future__ import annotations

import os
import tempfile
import threading
import time
import traceback
from pathlib import Path

import bpy

from ..backend.progress import Cancelled, Progress
from . import results, sync

_active = None


def active():
    """The job started last, while it runs or waits to be finished."""
    return _active


def _set_active(job):
    global _active
    _active = job


def stop_all(timeout=10.0):
    """Cancel and forget the active job (unregister)."""
    job = _active
    if job is not None:
        job.cancel()
        job.wait(timeout)
    _set_active(None)


def output_dir(scene) -> Path:
    """Where results go: the scene's output folder, else beside the .blend file, else a
    temporary folder."""
    s = scene.flametomo.output_dir
    if s:
        return Path(bpy.path.abspath(s))
    if bpy.data.filepath:
        return Path(os.path.dirname(bpy.data.filepath)) / "flame_tomography_out"
    return Path(tempfile.gettempdir()) / "flame_tomography_out"


class Job:
    label = "job"

    def __init__(self, total: int):
        self.state = "ready"           # ready, running, finished, cancelled, failed, done
        self.error = None
        self.traceback = None
        self.result = None
        self.reports: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._thread = None
        self._done, self._total, self._message = 0, total, ""
        self._started = None
        self.progress = Progress(total, self.label, enabled=False, callback=self._on_step)

    # -- progress (called from the worker) ----------------------------------------
    def _on_step(self, done, total, message):
        with self._lock:
            self._done, self._total, self._message = done, total, message

    def status(self) -> dict:
        """A snapshot for the UI: done, total, fraction, message, elapsed and eta (s)."""
        with self._lock:
            done, total, message = self._done, self._total, self._message
        elapsed = time.perf_counter() - self._started if self._started else 0.0
        eta = elapsed / done * (total - done) if done else None
        return {"done": done, "total": total, "fraction": done / total if total else 0.0,
                "message": message, "elapsed": elapsed, "eta": eta, "state": self.state}

    def text(self) -> str:
        s = self.status()
        parts = [f"{self.label.capitalize()} {s['done']}/{s['total']}"]
        if s["message"]:
            parts.append(s["message"])
        if s["eta"] is not None and self.state == "running":
            parts.append(f"{s['eta']:.0f} s left")
        if self.progress.cancelled and self.state == "running":
            parts.append("cancelling…")
        return ", ".join(parts)

    # -- running ----------------------------------------------------------------
    def work(self):
        raise NotImplementedError

    def run(self):
        """Run the backend in the calling thread; sets ``state``."""
        self.state = "running"
        self._started = time.perf_counter()
        try:
            self.result = self.work()
            self.state = "cancelled" if getattr(self.result, "cancelled", False) else "finished"
        except Cancelled:
            self.state = "cancelled"
        except Exception as e:                      # reported by finish() in the main thread
            self.error = f"{type(e).__name__}: {e}" if not str(e) else str(e)
            self.traceback = traceback.format_exc()
            self.state = "failed"
        return self

    def start(self):
        """Run in a worker thread; poll ``running``/``status()``, then call ``finish``."""
        if _active is not None and _active.running:
            raise RuntimeError(f"a {_active.label} job is already running")
        _set_active(self)
        self.state = "running"
        self._started = time.perf_counter()
        self._thread = threading.Thread(target=self.run, name=f"flametomo-{self.label}", daemon=True)
        self._thread.start()
        return self

    @property
    def running(self) -> bool:
        return self.state == "running"

    def wait(self, timeout=None) -> bool:
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return True

    def cancel(self):
        self.progress.cancel()

    def finish(self, context) -> list[tuple[str, str]]:
        """Bring the results into Blender (main thread).  Returns [(level, message)] for
        ``Operator.report``; the job is done afterwards."""
        if self.state == "failed":
            self.reports.append(("ERROR", f"{self.label} failed: {self.error}"))
        elif self.result is None:
            self.reports.append(("WARNING", f"{self.label} cancelled before a result"))
        else:
            try:
                self.apply(context)
            except Exception as e:
                self.traceback = traceback.format_exc()
                self.reports.append(("ERROR", f"{self.label}: {e}"))
                self.state = "failed"
        if _active is self:
            _set_active(None)
        if self.state != "failed":
            self.state = "done" if self.state == "finished" else self.state
        return self.reports

    def apply(self, context):
        raise NotImplementedError


def _backend_args(scene):
    s = scene.flametomo
    return s.backend, (s.device or None)


class SimulateJob(Job):
    """Images of the scene's phantom (or volume file) for every camera: into
    ``bpy.data.images`` as ``<camera>.sim`` and onto disk (EXR, PNG preview)."""

    label = "simulate"

    def __init__(self, scene, backend="opencl", device=None, noise=None, out_dir=None):
        self.scene = scene
        self.backend, self.device, self.noise = backend, device, noise
        self.out_dir = Path(out_dir) if out_dir else None
        super().__init__(len(scene.cameras))

    @classmethod
    def from_blender(cls, bl_scene):
        from ..backend.simulate import Noise
        s = bl_scene.flametomo
        noise = Noise(s.photons_per_unit, s.read_noise, s.seed) if s.use_noise else None
        backend, device = _backend_args(bl_scene)
        return cls(sync.scene_from_blender(bl_scene), backend, device, noise, output_dir(bl_scene) / "simulate")

    def work(self):
        from ..backend.simulate import image_warnings, simulate, write_outputs
        images, timings = simulate(self.scene, noise=self.noise, backend=self.backend, device=self.device,
                                   progress=self.progress)
        self.reports += [("WARNING", w) for name, image in images.items() for w in image_warnings(name, image)]
        self.written = None
        self.write_error = None
        if self.out_dir is not None:
            try:
                self.written = write_outputs(self.scene, images, timings, self.out_dir)
            except Exception as e:             # images still come into Blender
                self.write_error = str(e)
        return images

    def apply(self, context):
        cams = {sync.model_name(ob): ob for ob in sync.camera_objects(context.scene)}
        for name, image in self.result.items():
            path = self.out_dir / f"{name}.exr" if self.written else None
            img = results.array_to_image(f"{name}.sim", image, path)
            ob = cams.get(name)
            if ob is not None:
                c = ob.flametomo.camera
                if c.image is None or c.image.name.endswith(".sim"):
                    c.image = img
        where = f" and written to {self.out_dir}" if self.written else ""
        self.reports.append(("INFO", f"simulated {len(self.result)} image(s) ({', '.join(self.result)}){where}"))
        if self.write_error:
            self.reports.append(("WARNING", f"images not written to disk: {self.write_error}"))


def camera_images(bl_scene, scene):
    """(images, sources) for reconstruction: each camera's chosen image, else ``<camera>.sim``."""
    images, sources, missing = {}, {}, []
    for ob in sync.camera_objects(bl_scene):
        name = sync.model_name(ob)
        img = ob.flametomo.camera.image or bpy.data.images.get(f"{name}.sim")
        if img is None:
            missing.append(name)
            continue
        images[name] = results.image_to_array(img)
        sources[name] = {"image": f"Blender image {img.name!r}"}
    if missing:
        from ..backend.scene import SceneError
        raise SceneError(f"no image for camera(s) {missing}: simulate, or import measured images")
    return images, sources


class ReconstructJob(Job):
    """The scene's volume from the cameras' images; the result comes back as a Volume
    object with isosurfaces (``results.load_volume``)."""

    label = "reconstruct"

    def __init__(self, scene, images, weights=None, backend="opencl", device=None, out_dir=None):
        self.scene = scene
        self.images, self.weights = images, weights
        self.backend, self.device = backend, device
        self.out_dir = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="flametomo_"))
        super().__init__(scene.reconstruction.iterations)

    @classmethod
    def from_blender(cls, bl_scene):
        from ..backend.measurements import camera_weights, prepare
        scene = sync.scene_from_blender(bl_scene)
        images, sources = camera_images(bl_scene, scene)
        weights, weight_sources = camera_weights(scene, images)
        for name, src in weight_sources.items():
            sources[name]["weights"] = src
        bayer = {n: m.bayer for n, m in scene.measurements.items() if m.bayer and n in images}
        meas = prepare(scene, images, weights, bayer, sources=sources)
        backend, device = _backend_args(bl_scene)
        return cls(scene, {n: m.image for n, m in meas.items()}, {n: m.weights for n, m in meas.items()},
                   backend, device, output_dir(bl_scene) / "reconstruction")

    def work(self):
        from ..backend.outputs import open_output_set, write_reconstruction
        from ..backend.solver import reconstruct
        # the folder is checked (writable, not in use) before the work; the files replace its
        # old set as a whole (backend/output_set.py)
        with open_output_set(self.out_dir) as outset:
            result = reconstruct(self.scene, self.images, weights=self.weights,
                                 settings=self.scene.reconstruction, backend=self.backend, device=self.device,
                                 progress=self.progress, noise_weights=False)   # prepare() applied the noise model
            self.written = write_reconstruction(self.scene, result, outset)
            outset.commit()
        self.reports += [("WARNING", w) for w in result.info.get("warnings", [])]
        if self.written["plots_note"]:          # no matplotlib (Blender): the volume files only
            self.reports.append(("INFO", self.written["plots_note"]))
        return result

    @property
    def vdb_path(self) -> Path:
        return self.out_dir / "recon.vdb"

    def apply(self, context):
        import numpy as np

        from ..backend.io import openvdb_module
        vol = np.asarray(self.result.volume)
        if not self.vdb_path.is_file():
            if openvdb_module() is None:
                raise RuntimeError("the reconstruction was written without a .vdb file: loading volumes needs "
                                   "the openvdb module (Blender 4.4+) or pyopenvdb (full Blender 4.2/4.3 "
                                   f"builds); the volume is in {self.out_dir}")
            raise RuntimeError(f"no {self.vdb_path} was written")
        results.load_volume(context.scene, self.vdb_path, float(vol.max()), self.scene.volume.extent)
        n = getattr(self.result, "iterations_done", None)
        what = "cancelled, kept the last iterate" if self.state == "cancelled" else "finished"
        self.reports.append(("INFO", f"reconstruction {what}" + (f" after {n} iteration(s)" if n is not None else "")
                             + f"; files in {self.out_dir}"))
