"""Quick repeated previews of a set-up's images while it is being edited.

A ``PreviewSession`` keeps, between calls, what does not change when a camera is moved or
an optic changed: the device context and its compiled programs (cached per device by
``model.backends.opencl.device_context``), the source volume (the phantom or the volume file, keyed
by the scene's ``[volume]``/``[phantom]`` entries and the file's size and time), each
camera's built model keyed by ``assembled.cache.fingerprint`` of that camera and the grid (its
name plays no part: a renamed camera keeps its model), and each camera's last image.  A
preview then builds and projects only the cameras whose fingerprint changed.

The preview images the source on the volume's own grid (a phantom averaged over 2³ points
per voxel, a finer volume file averaged down to it), not on the supersampled grid
``simulate`` uses: a preview is for looking, ``simulate`` for data.
"""
from __future__ import annotations

import json
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from .model.backends.assembled.cache import fingerprint
from .model.imaging import Noise, camera_image, camera_model
from .model.resources import check_cameras
from .model.volume import phantom, read_volume_on_grid
from .progress import Progress
from .scene.scene import Scene

#: models kept beyond the current scene's cameras (a camera moved back finds its old model)
SPARE_MODELS = 2


@dataclass
class Preview:
    """One preview: every asked camera's image, which of them were imaged anew (``changed``)
    and seconds per phase (``timings``: volume, build, projection, total)."""

    images: dict[str, np.ndarray]
    changed: list[str]
    timings: dict[str, float] = field(default_factory=dict)


class PreviewSession:
    """Previews of successive states of a scene (see the module's doc).  ``builds`` and
    ``projections`` count the models built and the images projected, for the curious and
    the tests."""

    def __init__(self, backend: str = "opencl", device=None, noise: Noise | None = None):
        self.backend, self.device, self.noise = backend, device, noise
        self._models: OrderedDict[str, object] = OrderedDict()     # fingerprint -> SystemModel, LRU
        self._images: dict[str, tuple[str, str, np.ndarray]] = {}  # camera -> (model key, volume key, image)
        self._volume: tuple[str, np.ndarray] | None = None
        self.builds = 0
        self.projections = 0

    def _model_key(self, camera, grid) -> str:
        return f"{self.backend}|{self.device}|{fingerprint(camera, grid)}"

    @staticmethod
    def _volume_key(scene: Scene) -> str:
        d = scene.to_dict()
        key: dict = {"volume": d["volume"], "phantom": d.get("phantom")}
        if scene.phantom.file:
            path = scene.resolve(scene.phantom.file)
            try:
                st = path.stat()
                key["file"] = [str(path), st.st_size, st.st_mtime_ns]
            except OSError:
                key["file"] = [str(path)]              # read_volume_on_grid names what is wrong
        return json.dumps(key, sort_keys=True, default=str)

    def volume(self, scene: Scene) -> tuple[str, np.ndarray]:
        """(key, the source volume on the scene's grid), read or voxelized once per key."""
        key = self._volume_key(scene)
        if self._volume is None or self._volume[0] != key:
            grid = scene.volume
            if scene.phantom.file:
                x = read_volume_on_grid(scene.resolve(scene.phantom.file), grid, refine=True)
                f = x.shape[0] // grid.shape[0]
                if f > 1:                              # the finer file averaged over each voxel
                    nx, ny, nz = grid.shape
                    x = x.reshape(nx, f, ny, f, nz, f).mean(axis=(1, 3, 5))
            else:
                assert scene.phantom.kind is not None
                x = phantom(scene.phantom.kind, grid, supersample=2)
            self._volume = (key, np.ascontiguousarray(x, np.float32))
        return self._volume

    def preview(self, scene: Scene, cameras=None, progress: Progress | None = None) -> Preview:
        """Images of ``cameras`` (default: all) in ``scene``'s present state; only cameras
        whose model or whose source volume changed since the last preview are imaged."""
        clock = time.perf_counter
        t0 = clock()
        names = list(cameras or scene.camera_names)
        progress = progress or Progress(len(names), "preview", enabled=False)
        vkey, x = self.volume(scene)
        t = {"volume_s": clock() - t0, "build_s": 0.0, "projection_s": 0.0}
        grid = scene.volume
        keys = {n: self._model_key(scene.camera(n), grid) for n in names}
        new = [n for n in names if keys[n] not in self._models]
        if new:                                        # refused before any work when too big
            check_cameras([scene.camera(n) for n in new], grid, self.backend, self.device)
        rng = np.random.default_rng(self.noise.seed) if self.noise else None
        images, changed = {}, []
        for name in names:
            progress.check()
            key = keys[name]
            old = self._images.get(name)
            if old is not None and old[0] == key and old[1] == vkey and self.noise is None:
                images[name] = old[2]
                progress.step(name)
                continue
            t1 = clock()
            A = self._models.get(key)
            if A is None:
                A = camera_model(scene.camera(name), grid, self.backend, self.device)
                self._models[key] = A
                self.builds += 1
            self._models.move_to_end(key)
            t2 = clock()
            image = camera_image(name, A, x, self.noise, rng)
            self.projections += 1
            t["build_s"] += t2 - t1
            t["projection_s"] += clock() - t2
            self._images[name] = (key, vkey, image)
            images[name] = image
            changed.append(name)
            progress.step(name)
        self._forget(set(keys.values()))
        for gone in set(self._images) - set(scene.camera_names):
            del self._images[gone]
        t["total_s"] = clock() - t0
        return Preview(images, changed, t)

    def _forget(self, used: set[str]) -> None:
        """Drop the least recently used models beyond the ones in use and ``SPARE_MODELS``."""
        spare = [k for k in self._models if k not in used]
        for k in spare[:max(0, len(spare) - SPARE_MODELS)]:
            del self._models[k]
