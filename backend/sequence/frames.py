"""Finding and checking a sequence's frames: the ``[sequence]`` pattern turned into each
camera's file (or page) of a frame, the frames every camera has an image of, one frame's
images read as measurements, and the scene with the noise models held.
"""
from __future__ import annotations

import collections
import dataclasses
import string
from dataclasses import dataclass
from pathlib import Path

from ..files.io import FileFormatError
from ..measurements.image_files import MeasurementError, read_counts, upright_file
from ..measurements.images import prepare
from ..measurements.weights import camera_weights
from ..scene.scene import Measurement, Scene, SceneError


class SequenceError(SceneError):
    """An unusable sequence (the message names the key, camera, frame or file)."""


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
        images[name] = upright_file(scene, name, raw, meas, "image", where)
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

