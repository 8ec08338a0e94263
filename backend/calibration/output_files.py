"""A calibration's output set: the calibrated scene file and beside it
``<out stem>_calibration/`` with the report and pictures, checked before any work and
written as one set (``files.output_set``), shared by ``calibrate-cameras`` and ``calibrate``.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from .pose_geometry import CalibrationError, opencv


def rebased(d: dict, old: Path, new: Path) -> dict:
    """The scene dict ``d`` with its relative file paths (measurements, phantom file, support
    file) made relative to ``new`` instead of ``old``."""
    def move(p):
        if not p or Path(p).is_absolute() or p in ("auto", "none"):
            return p
        return os.path.relpath((old / p).resolve(), new.resolve())
    for cam in d.get("camera", []):
        m = cam.get("measurement") or {}
        for key in ("image", "weights"):
            if key in m:
                m[key] = move(m[key])
    if "file" in d.get("phantom", {}):
        d["phantom"]["file"] = move(d["phantom"]["file"])
    rec = d.get("reconstruction", {})
    if "support" in rec:
        rec["support"] = move(rec["support"])
    return d


def report_folder(out: Path) -> Path:
    """Where the report of a calibration written to ``out`` goes: ``<out stem>_calibration/``."""
    out = Path(out)
    return out.with_name(out.stem + "_calibration")


def write_png(path: Path, bgr: np.ndarray):
    """A BGR picture to ``path`` as a PNG file (written whole or not at all)."""
    from ..files.io import atomic_write
    cv2 = opencv()
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise CalibrationError(f"{path}: cannot encode the picture")
    atomic_write(path, lambda tmp: tmp.write_bytes(buf.tobytes()))


def check_output_scene(out, scene_path, error=None) -> Path:
    """``out`` once it can be a calibration's new scene file, else ``error`` (a SceneError
    subclass) naming why: a calibration never overwrites what the user has, and a wrong path
    is refused before any work.  Returns ``out`` as a Path."""
    error = error or CalibrationError
    out, scene_path = Path(out), Path(scene_path)
    if out.resolve() == scene_path.resolve():
        raise error(f"--out {str(out)!r} is the input scene; give a new file name (the input is never overwritten)")
    if out.is_dir():
        raise error(f"--out {str(out)!r} is a folder; it must be a .toml file path (e.g. "
                    f"{str(out / 'calibrated.toml')!r})")
    if out.suffix.lower() != ".toml":
        raise error(f"--out {str(out)!r}: it must be a .toml file path (the calibrated scene file)")
    if out.exists() and not out.is_file():
        raise error(f"--out {str(out)!r} exists and is not a file; it must be a .toml file path")
    for up in out.parents:
        if up.exists():
            if not up.is_dir():
                raise error(f"--out {str(out)!r}: {str(up)!r} is a file, not a folder; give a path inside a folder")
            break
    return out


def scene_family(out: Path, files) -> set[str]:
    """The names (relative to ``out``'s folder) of a calibration's output set: the scene file
    and ``files`` in ``<stem>_calibration/``."""
    folder = report_folder(out).name
    return {out.name} | {f"{folder}/{f}" for f in files}


@contextlib.contextmanager
def open_calibration_output(out, family, error=None):
    """The opened ``OutputSet`` of a calibration's files (``out``'s folder, locked and probed
    writable before any work), closed after the block; a folder it had to create is removed
    again when nothing was committed (a refused calibration leaves nothing behind)."""
    from ..files.io import OutputError
    from ..files.output_set import OutputSet
    error = error or CalibrationError
    out = Path(out)
    folder = out.parent
    made = [p for p in [folder, *folder.parents] if not p.exists()]
    try:
        outset = OutputSet(folder, family).open()
    except OutputError as e:
        _remove_empty(made)
        if e.reason == "locked":              # another run's: its message names it
            raise error(str(e)) from None
        raise error(f"--out {str(out)!r}: cannot write there ({e.reason}); give a writable folder") from None
    try:
        yield outset
    finally:
        outset.close()
        if not outset.committed:
            _remove_empty(made)


def _remove_empty(folders) -> None:
    for p in folders:                 # innermost first
        try:
            p.rmdir()
        except OSError:
            return
