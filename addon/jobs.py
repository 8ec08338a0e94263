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

import threading
import time
import traceback
from pathlib import Path

import bpy

from ..backend.progress import Cancelled, Progress
from . import checks, paths, results, sync

_active = None


def active():
    """The job started last, while it runs or waits to be finished."""
    return _active


def _set_active(job):
    global _active
    _active = job


def stop_all(timeout=0.2):
    """Cancel and forget the active job (unregister): waits a moment at most.  A worker still
    in the middle of a step stops at its next check (it touches no Blender data, so it may
    outlive the add-on); a cancelled reconstruction still commits its last iterate as a
    whole set."""
    job = _active
    if job is not None:
        job.cancel()
        job.wait(timeout)
    _set_active(None)


def output_dir(scene) -> Path:
    """Where results go (``paths.output_dir``)."""
    return paths.output_dir(scene)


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
                with sync.all_or_nothing():         # nothing half-made when bringing it in fails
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

    files_note = None           # why no EXR/PNG files are written (no OpenImageIO module)

    @classmethod
    def from_blender(cls, bl_scene):
        from ..backend.scene import SceneError
        from ..backend.simulate import Noise
        s = bl_scene.flametomo
        noise = Noise(s.photons_per_unit, s.read_noise, s.seed) if s.use_noise else None
        backend, device = _backend_args(bl_scene)
        scene = sync.scene_from_blender(bl_scene)
        # what this Blender lacks is found before simulating, not after
        vdb_phantom = bool(scene.phantom.file) and str(scene.phantom.file).lower().endswith(".vdb")
        if vdb_phantom and not checks.have_module("openvdb"):
            raise SceneError(f"phantom file {scene.phantom.file}: this Blender ({bpy.app.version_string.split()[0]}) "
                             f"has no openvdb module to read .vdb files: save the phantom as .npy "
                             f"({checks.module_fix('openvdb')})")
        job = cls(scene, backend, device, noise, output_dir(bl_scene) / "simulate")
        if not checks.have_module("OpenImageIO"):
            job.files_note = (f"no EXR/PNG files written: this Blender ({bpy.app.version_string.split()[0]}) has no "
                              f"OpenImageIO module ({checks.module_fix('OpenImageIO')}); the images are kept in "
                              f"the .blend")
        return job

    def work(self):
        from ..backend.simulate import image_warnings, simulate, write_outputs
        images, timings = simulate(self.scene, noise=self.noise, backend=self.backend, device=self.device,
                                   progress=self.progress)
        self.reports += [("WARNING", w) for name, image in images.items() for w in image_warnings(name, image)]
        self.written = None
        self.write_error = None
        if self.out_dir is not None and self.files_note is None:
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
        where = f" and written to {paths.describe(self.out_dir)}" if self.written else ""
        self.reports.append(("INFO", f"simulated {len(self.result)} image(s) ({', '.join(self.result)}){where}"))
        if self.files_note:
            self.reports.append(("INFO", self.files_note))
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
        self.out_dir = Path(out_dir) if out_dir else paths.session_dir() / "reconstruction"
        super().__init__(scene.reconstruction.iterations)

    @classmethod
    def from_blender(cls, bl_scene):
        from ..backend.io import FileFormatError
        from ..backend.measurements import camera_weights, prepare
        from ..backend.scene import SceneError
        scene = sync.scene_from_blender(bl_scene)
        images, sources = camera_images(bl_scene, scene)
        try:
            weights, weight_sources = camera_weights(scene, images)
        except (SceneError, FileFormatError) as e:
            if "OpenImageIO" not in str(e) or checks.have_module("OpenImageIO"):
                raise
            named = ", ".join(f"{n}: {m.weights}" for n, m in scene.measurements.items() if m.weights)
            raise SceneError(f"weights files ({named}): this Blender ({bpy.app.version_string.split()[0]}) has no "
                             f"OpenImageIO module to read them ({checks.module_fix('OpenImageIO')}), or clear "
                             f"the cameras' Weights setting") from None
        for name, src in weight_sources.items():
            sources[name]["weights"] = src
        bayer = {n: m.bayer for n, m in scene.measurements.items() if m.bayer and n in images}
        # the images are upright already (import turned them); the Bayer sites are the files'
        orientations = {n: m.orientation for n, m in scene.measurements.items() if n in images}
        meas = prepare(scene, images, weights, bayer, sources=sources, orientations=orientations)
        backend, device = _backend_args(bl_scene)
        # the validated measurements go on whole: their weights already hold the noise model's
        return cls(scene, meas, None, backend, device, output_dir(bl_scene) / "reconstruction")

    def work(self):
        from ..backend.outputs import open_output_set, write_reconstruction
        from ..backend.solver import reconstruct
        # the folder is checked (writable, not in use) before the work; the files replace its
        # old set as a whole (backend/output_set.py)
        # OpenCL reconstructs with the backend's automatic choice per camera: matrix-free or the
        # assembled matrix (cached on disk), whichever its estimates favour; the reports say which
        backend = "auto" if self.backend == "opencl" else self.backend
        with open_output_set(self.out_dir) as outset:
            result = reconstruct(self.scene, self.images, weights=self.weights,
                                 settings=self.scene.reconstruction, backend=backend, device=self.device,
                                 progress=self.progress)
            self.written = write_reconstruction(self.scene, result, outset)
            outset.commit()
        self.reports += [("WARNING", w) for w in result.info.get("warnings", [])]
        self.reports += [("INFO", f"camera {name}: {choice['reason']}")
                         for name, choice in (result.info.get("operators") or {}).items() if choice]
        if self.written["plots_note"]:          # no matplotlib (no Blender bundles it): no plots
            self.reports.append(("INFO", "report.json written; cost.png and mip.png skipped: this Blender's Python "
                                         f"has no matplotlib ({checks.module_fix('matplotlib')})"))
        if self.written["vdb_note"]:
            self.reports.append(("WARNING", self.written["vdb_note"]))
        return result

    @property
    def vdb_path(self) -> Path:
        return self.out_dir / "recon.vdb"

    def apply(self, context):
        import numpy as np

        vol = np.asarray(self.result.volume)
        if not self.vdb_path.is_file():
            why = self.written["vdb_note"] if getattr(self, "written", None) else None
            raise RuntimeError(f"no {self.vdb_path} was written ({why or 'see the console'}); the volume is "
                               f"{self.out_dir / 'recon.npy'}")
        grid = self.scene.volume
        vol_ob = results.load_volume(context.scene, self.vdb_path, float(vol.max()), grid.extent, volume=vol,
                                     voxel_size_mm=grid.voxel_size)
        if context.scene.flametomo.render_camera == "FRAME":      # F12 shows the flame
            context.scene.camera = results.frame_flame(context.scene, vol_ob, vol, grid)
        n = getattr(self.result, "iterations_done", None)
        what = "cancelled, kept the last iterate" if self.state == "cancelled" else "finished"
        self.reports.append(("INFO", f"reconstruction {what}" + (f" after {n} iteration(s)" if n is not None else "")
                             + f"; files in {paths.describe(self.out_dir)}"))
