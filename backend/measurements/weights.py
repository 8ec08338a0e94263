"""Pixel weights a camera's image comes with: the weight image ``[camera.measurement].weights``
read (integer files scaled to a maximum of 1) and checked (the camera's size, finite, >= 0),
and per-camera inverse-variance weights for Poisson-noisy images.
"""
from __future__ import annotations

import numpy as np

from ..scene.scene import Scene
from .image_files import INTEGER_EXTENSIONS, MeasurementError, measurement_file, read_file, shape_text, upright_file


def checked_weights(weights, expected, where, source, pixels) -> np.ndarray:
    """float32 weights of the camera's image shape (ones when None), finite and >= 0."""
    if weights is None:
        return np.ones(expected, np.float32)
    source = source or "<array>"
    w = np.asarray(weights)
    if w.ndim != 2 or tuple(w.shape) != expected:
        raise MeasurementError(
            f"{where}: weight image {source} is {'×'.join(map(str, w.shape))} but the camera image is "
            f"{shape_text(expected)} (detector.pixels = {list(pixels)})")
    w = w.astype(np.float32, copy=True)
    bad_w = ~np.isfinite(w)
    if bad_w.any():
        raise MeasurementError(f"{where}: weight image {source} has {int(bad_w.sum())} NaN/inf pixel(s), "
                               f"first at (row, col) {tuple(int(i) for i in np.argwhere(bad_w)[0])}")
    if (w < 0).any():
        raise MeasurementError(f"{where}: weight image {source} has {int((w < 0).sum())} negative pixel(s) "
                               f"(min {float(w.min()):g}); weights must be >= 0")
    return w


def weight_files(scene: Scene, names) -> dict[str, np.ndarray]:
    """``camera_weights`` checked as ``prepare`` checks them (the camera's size, finite,
    >= 0), without the images: what a verb refuses about the weight files before work."""
    weights, sources = camera_weights(scene, names)
    out = {}
    for name, w in weights.items():
        cam = scene.camera(name)
        out[name] = checked_weights(w, tuple(cam.image_shape), f"camera {name!r}", sources[name], cam.pixels)
    return out


def camera_weights(scene: Scene, names) -> tuple[dict, dict]:
    """The weight images named by the cameras' ``[camera.measurement].weights`` (cameras
    without one are left out): float files as stored, integer files (PNG) scaled to a
    maximum of 1 when finite (a NaN is left for ``prepare`` to report), turned upright by
    the camera's orientation.  Returns
    ``(weights, sources)``, both by camera name; the one reader of weight files (the
    command line and the Blender add-on)."""
    weights, sources = {}, {}
    for name in names:
        meas = scene.measurements.get(name)
        if meas is None or not meas.weights:
            continue
        wp = measurement_file(scene, name, "weights", meas.weights)
        w = upright_file(scene, name, read_file(wp, "weights", name, meas), meas, "weight image", wp)
        if wp.suffix.lower() in INTEGER_EXTENSIONS and np.isfinite(w).all() and w.max() > 0:
            w = w / w.max()
        weights[name], sources[name] = w, str(wp)
    return weights, sources


def inverse_variance_weights(images: dict, photons_per_unit: dict) -> dict[str, np.ndarray]:
    """One weight per camera for Poisson-noisy images (``Var y_i = y_i / ppu``, ``ppu``
    photons per image unit): its mean inverse noise variance ``ppu / mean(y over the lit
    pixels)`` relative to the first camera's, as a float32 image (the per-camera weights
    of paper eq. 26, for ``noise_weights=False``; the default per-pixel noise model
    supersedes them).  Images with NaN/inf pixels or no lit pixel are errors."""
    w = {}
    for name, y in images.items():
        y = np.asarray(y)
        if not np.isfinite(y).all():
            raise MeasurementError(f"camera {name!r}: the image has NaN/inf pixels; its noise variance "
                                   f"cannot be estimated")
        lit = y[y > 0]
        if lit.size == 0:
            raise MeasurementError(f"camera {name!r}: no lit pixel; its noise variance cannot be estimated")
        w[name] = photons_per_unit[name] / float(lit.mean())
    first = next(iter(w.values()))
    return {name: np.full(np.shape(images[name]), w[name] / first, np.float32) for name in images}
