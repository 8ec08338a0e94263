"""Image files of a camera read as the detector recorded them: where a camera's image is
(``--images DIR``, ``[camera.measurement]`` files), its channel, its sensor counts (``bit_depth``),
the file's full scale, and the turn that makes it upright (``orientation``).  The errors of
measured data (``MeasurementError``, ``MeasurementWarning``) are defined here, below every
module that raises them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..scene.scene import Measurement, Scene, SceneError
from ..scene.schema import ORIENTATIONS

IMAGE_EXTENSIONS = (".exr", ".tif", ".tiff", ".png")
BAYER_CHANNEL_LETTERS = {"red": "R", "green": "G", "blue": "B"}
INTEGER_EXTENSIONS = (".png",)


class MeasurementError(SceneError):
    """Unusable measured data; the message names the camera and the file."""


class MeasurementWarning(UserWarning):
    """Data that can be used after a repair (NaN pixels given weight 0)."""


def shape_text(shape) -> str:
    return f"{shape[0]} rows × {shape[1]} columns"


# -- orientation ------------------------------------------------------------------

def to_upright(array: np.ndarray, orientation: str) -> np.ndarray:
    """The upright picture (docs/model.md "Images") from a file's array that is the upright one
    turned by ``orientation`` (``[camera.measurement].orientation``): ``"rotate180"``,
    ``"flip_rows"`` (rows in reverse order: upside down), ``"flip_cols"`` (columns in
    reverse order: left-right mirrored) or ``"transpose"``.  Each is its own inverse, so
    the same call also turns an upright array into the file's layout."""
    a = np.asarray(array)
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation must be one of {ORIENTATIONS}, got {orientation!r}")
    turned = {"upright": a, "rotate180": a[::-1, ::-1], "flip_rows": a[::-1, :],
              "flip_cols": a[:, ::-1], "transpose": a.T}[orientation]
    return turned if orientation == "upright" else np.ascontiguousarray(turned)


def orientation_of(meas: Measurement | None) -> str:
    return meas.orientation if meas is not None else "upright"


def upright_file(scene: Scene, name: str, array: np.ndarray, meas: Measurement | None, what: str,
                  source) -> np.ndarray:
    """A file's 2-D ``array`` turned upright by the camera's orientation; when turned it must
    fit the camera, else the error names the orientation (an upright file's shape is
    checked by ``prepare_camera``)."""
    orientation = orientation_of(meas)
    if orientation == "upright" or np.ndim(array) != 2:
        return array
    up = to_upright(array, orientation)
    expected = tuple(scene.camera(name).image_shape)
    if up.shape != expected:
        raise MeasurementError(
            f"camera {name!r}: {what} {source} is {shape_text(np.shape(array))} in the file; with "
            f"[camera.measurement].orientation = {orientation!r} that is {shape_text(up.shape)} but the "
            f"camera has detector.pixels = {list(scene.camera(name).pixels)}, i.e. {shape_text(expected)}: "
            f"check the orientation or the detector's pixels")
    return up


# -- files ----------------------------------------------------------------------------

def find_image(directory, name: str) -> Path | None:
    """``directory/<name>.exr`` (else ``.tif``, ``.tiff``, ``.png``), None when none exists;
    a candidate that exists but is not a regular file (a folder named ``left.exr``) is an
    error, never a silent fall-back to the next extension."""
    d = Path(directory)
    for ext in IMAGE_EXTENSIONS:
        p = d / f"{name}{ext}"
        if p.is_file():
            return p
        if p.exists() or p.is_symlink():
            what = "a folder" if p.is_dir() else ("a broken link" if not p.exists() else "not a regular file")
            raise MeasurementError(f"camera {name!r}: {str(p)!r} is {what}, not an image file; remove or "
                                   f"rename it (the .exr is preferred over the other extensions)")
    return None


def read_channels(meas: Measurement | None) -> dict:
    """The ``read_image`` channel arguments of a camera's measurement: its ``channel``, and
    for colour files without one the colour of its ``bayer`` sites."""
    if meas is None:
        return {}
    return {"channel": meas.channel,
            "colour_default": BAYER_CHANNEL_LETTERS[meas.bayer] if meas.bayer else None}


def read_counts(path, meas: Measurement | None = None, page: int = 0) -> np.ndarray:
    """(rows, cols) float32 of an image file as the file lays it out, in sensor counts: an
    integer file's values divided by ``2^(file bits - bit_depth)`` when the camera's
    ``[camera.measurement].bit_depth`` says they sit in the top bits (module doc).  A bit
    depth beyond the file's own is an error: the file cannot hold those bits."""
    from ..files.io import FileFormatError, integer_bits, read_image
    data = read_image(path, page=page, **read_channels(meas))
    depth = meas.bit_depth if meas is not None else 0
    if depth:
        bits = integer_bits(path)
        if bits is not None and depth > bits:
            article = "an" if bits == 8 else "a"
            raise FileFormatError(f"[camera.measurement].bit_depth = {depth}, but {path} is {article} {bits}-bit "
                                  f"file: give bit_depth <= {bits} (the sensor's significant bits in the "
                                  f"file's top bits), or 0 for the values as stored")
        if bits is not None and bits > depth:
            data = data / np.float32(2 ** (bits - depth))
    return data


def full_scale(path, meas: Measurement | None = None) -> float | None:
    """The largest value in sensor counts an integer image file can record (``2^bits - 1``
    of its ``bit_depth``, else of the file's bits): a pixel at it is saturated.  None for a
    float file (no ceiling)."""
    from ..files.io import integer_bits
    bits = integer_bits(path)
    if bits is None:
        return None
    depth = (meas.bit_depth if meas is not None else 0) or bits
    return float(2 ** depth - 1)


def read_file(path: Path, what: str, camera: str, meas: Measurement | None = None) -> np.ndarray:
    from ..files.io import FileFormatError
    try:
        return read_counts(path, meas)
    except FileFormatError as e:
        raise MeasurementError(f"camera {camera!r}: {what}: {e}") from None


def measurement_file(scene: Scene, camera: str, key: str, value: str) -> Path:
    """The file ``[camera.measurement].<key> = value`` names, checked to be a regular file."""
    path = scene.resolve(value)
    if not path.is_file():
        what = ("is a folder, not a file" if path.is_dir() else
                "is not a regular file" if path.exists() else "does not exist")
        raise MeasurementError(f"camera {camera!r}: [camera.measurement].{key} = {value!r}: "
                               f"{str(path)!r} {what}")
    return path
