"""Measured images and pixel weights for reconstruction (``W_c`` of paper eq. 26).

Each camera needs one image (the raw detector readout, docs/model.md "Images") and
may have a weight image, a Bayer channel and dead pixels.  This module finds
the files, reads them, and turns them into validated float arrays (the file
readers and ``MeasurementError`` are in ``image_files``, the dark, white and
Bayer rules in ``raw``, the weight images in ``weights``):

* ``--images DIR`` takes ``DIR/<camera name>.exr``, ``.tif``/``.tiff`` or
  ``.png`` (in that order of preference: ``simulate`` writes an exact ``.exr``
  beside a scaled ``.png`` preview) over any ``[camera.measurement].image``.
* Pixel weights ``W`` come from the camera's noise model by default
  (``backend/measurements/noise.py``): ``1 / (read² + signal / photons_per_unit)``, the two
  constants from ``[camera.measurement] read_noise`` and ``photons_per_unit`` or,
  where those are left out, estimated from the image itself.  A weight image,
  the Bayer mask and the mask of finite pixels multiply in.
  ``noise_weights=False`` (API) uses the weight image alone as ``W``.
* ``[camera.measurement].weights`` is a weight image of the camera's size.
  Float files (EXR, TIFF) are used as stored (relative reliabilities, or a
  complete ``W`` of inverse variances with ``noise_weights=False``);
  integer files (PNG) are masks or relative weights and are scaled so their
  largest value is 1 (0/255 and 0/65535 masks both become 0/1).  Dead pixels
  are pixels of weight 0.
* ``bayer = "red" | "green" | "blue"`` keeps the pixel sites of that colour
  of a Bayer raw whose file's first 2 × 2 pixels hold ``bayer_pattern``
  (default RGGB: row 0, column 0 is red; paper §VI-D used green only).
* Raw files (``raw_corrections``, docs/calibration.md): an
  integer file's values are divided by ``2^(file bits - bit_depth)`` into sensor
  counts (a ``bit_depth`` above the file's bits is an error); pixels at or above
  ``saturation`` get weight 0; ``dark`` (a frame: its hot pixels get weight 0)
  or ``dark_level`` is subtracted; with ``white`` the image is divided by the
  white over the model's own white image (``model_white_image``), each Bayer colour scaled to 1, so the pixel gains
  go and the vignetting the model predicts stays; the white's dead pixels
  (far below what its neighbouring microimages show) and vignetted ones (far
  below the model's white) get weight 0.  ``CameraMeasurement.removed`` counts
  the pixels each rule removed.
* ``[camera.measurement].orientation`` says how the file is turned against the
  upright picture (docs/model.md "Images"); reading undoes it (``to_upright``) before
  the shape check, for the image, the weight image and the Bayer sites alike.
* Images are read by channel: a file with one colour channel is used as is;
  an RGB/RGBA file needs ``[camera.measurement].channel = "R" | "G" | "B"``
  (or ``bayer``, which picks that colour); alpha is never used.  A candidate
  path that is not a regular file (a folder named ``left.exr``) is an error.
* Images so large that the solver's float32 sums of squares would overflow
  (``Σ w·y² > 1e36``) are refused with the factor to divide them by.
* NaN/inf pixels get a warning and weight 0 (and value 0, so that they cannot
  reach any arithmetic); an image whose weighted pixels are all zero and size
  mismatches are errors naming the camera and the file.
* Negative pixels are data: a dark-subtracted image always has some from read
  noise, and least squares takes them as they are (clipping them would bias
  the dim regions up).  Their count is ``CameraMeasurement.negative_pixels``
  (report.json ``measurements.<camera>.negative_pixels``);
  ``allow_negative=False`` refuses them instead (for data that cannot have
  any).  An image with no positive pixel at all gets a warning: its data only
  pull towards zero.
* A constant image (one value at every weighted pixel) gets a warning: it carries
  no structure.  An integer image whose pixels are all at the file's full scale
  (``full_scale``: saturated) is an error; more than ``SATURATED_FRACTION`` of its
  weighted pixels there is a warning (``[camera.measurement].saturation`` gives
  them weight 0).

Pixels of zero weight are set to 0 in the returned image: they never
influence a reconstruction, whatever the file holds there.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..scene.scene import Measurement, Scene
from .image_files import (
    MeasurementError,
    MeasurementWarning,
    find_image,
    full_scale,
    measurement_file,
    orientation_of,
    read_file,
    shape_text,
    upright_file,
)
from .noise import NoiseModel, estimate_noise, noise_weights
from .raw import bayer_sites, raw_corrections
from .weights import camera_weights, checked_weights

# The largest Σ W y² of one camera: the solver's float32 sums of squares must stay well
# below float32's 3.4e38 (with room for the gains, the residuals and the gradient).
FLOAT32_SAFE_SUM_OF_SQUARES = 1e36
# Above this fraction of an image's weighted pixels at the file's full scale the clipping is
# a warning: a handful at the hottest spot is common, one in a hundred already cuts the
# flame's core off (the model then spreads the missing light elsewhere).
SATURATED_FRACTION = 0.01


@dataclass
class CameraMeasurement:
    """One camera's validated data: ``image`` and ``weights`` float32 ``(rows, cols)``."""

    name: str
    image: np.ndarray
    weights: np.ndarray
    image_source: str = "<array>"
    weights_source: str | None = None
    bayer: str | None = None
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)      # the notes that are warnings
    negative_pixels: int = 0        # weighted pixels below 0 (read noise), kept as they are
    noise: NoiseModel | None = None  # the noise model whose 1/variance is in ``weights`` (None: weights as given)
    removed: dict = field(default_factory=dict)   # raw rule -> pixels it gave weight 0 (saturated, hot, dead)

    @property
    def weighted_pixels(self) -> int:
        return int(np.count_nonzero(self.weights))

    def summary(self) -> dict:
        return {"image": self.image_source, "weights": self.weights_source, "bayer": self.bayer,
                "shape": list(self.image.shape), "weighted_pixels": self.weighted_pixels,
                "negative_pixels": self.negative_pixels, "removed": dict(self.removed),
                "noise": self.noise.summary() if self.noise is not None else None, "notes": list(self.notes)}


# -- validation -------------------------------------------------------------------

def prepare_camera(scene: Scene, name: str, image, weights=None, bayer: str | None = None,
                   image_source: str = "<array>", weights_source: str | None = None,
                   allow_negative: bool = True, orientation: str = "upright",
                   noise_weights: bool = True) -> CameraMeasurement:
    """Validate one camera's (upright) image and weights against the scene's camera, and
    (with ``noise_weights``) multiply the noise model's inverse variances into the weights;
    see module doc.  ``orientation``: that of the file the image was read from (the Bayer
    sites are the file's)."""
    cam = scene.camera(name)
    expected = tuple(cam.image_shape)
    where = f"camera {name!r}"
    img = np.asarray(image)
    if img.ndim != 2 or tuple(img.shape) != expected:
        raise MeasurementError(
            f"{where}: image {image_source} is {'×'.join(map(str, img.shape))} "
            f"({shape_text(img.shape) if img.ndim == 2 else f'{img.ndim}-D'}) but the camera has "
            f"detector.pixels = {list(cam.pixels)}, i.e. {shape_text(expected)}")
    if not np.issubdtype(img.dtype, np.number):
        raise MeasurementError(f"{where}: image {image_source} holds {img.dtype}, expected numbers")
    meas = scene.measurements.get(name) or Measurement()
    raw = raw_corrections(scene, name, img, orientation)
    img = raw.image.astype(np.float32, copy=True)
    notes = list(raw.notes)
    w = checked_weights(weights, expected, where, weights_source, cam.pixels) * raw.mask
    sites = None
    if bayer is not None:
        sites = bayer_sites(expected, bayer, orientation, meas.bayer_pattern)
        w *= sites
        notes.append(f"bayer {bayer} ({meas.bayer_pattern}): {int(sites.sum())} pixel sites kept")
    bad = ~np.isfinite(img)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        msg = (f"{where}: image {image_source} has {int(bad.sum())} NaN/inf pixel(s) (first at "
               f"(row, col) {first}); they get weight 0 and are ignored")
        warnings.warn(msg, MeasurementWarning, stacklevel=3)
        notes.append(msg)
        w[bad] = 0.0
    img[w == 0] = 0.0                   # zero-weight pixels never reach the arithmetic
    if not w.any():
        raise MeasurementError(f"{where}: no pixel has a positive weight (weights "
                               f"{weights_source or '<array>'}{', bayer ' + bayer if bayer else ''}); "
                               f"nothing to reconstruct from")
    neg = (img < 0) & (w > 0)
    if neg.any() and not allow_negative:
        first = tuple(int(i) for i in np.argwhere(neg)[0])
        raise MeasurementError(
            f"{where}: image {image_source} has {int(neg.sum())} negative pixel(s) (min "
            f"{float(img[neg].min()):g}, first at (row, col) {first}) and allow_negative=False refuses "
            f"them; give those pixels weight 0, or accept them (read noise, the default)")
    if not (img[w > 0] != 0).any():
        raise MeasurementError(f"{where}: image {image_source} is all zero where the weights are "
                               f"positive (no light recorded): check the file and the exposure")
    _check_float32_range(img, w, where, image_source)       # before weights that could hide it
    constant = None
    values = img[w > 0]
    if float(values.min()) == float(values.max()):      # a level without structure: nothing to locate
        constant = (f"{where}: image {image_source} is constant ({float(values[0]):g} at every weighted pixel): "
                    f"it carries no structure, only a level; check the file, the exposure and the dark level")
        warnings.warn(constant, MeasurementWarning, stacklevel=3)
        notes.append(constant)
    model, why = None, None
    if noise_weights:
        model, w, why = _with_noise_weights(scene, name, img, w, sites, image_source)
        if why:
            warnings.warn(why, MeasurementWarning, stacklevel=3)
            notes.append(why)
    _check_float32_range(img, w, where, image_source)
    found = [n for n in notes if "NaN/inf" in n] + ([constant] if constant else []) + ([why] if why else [])
    if not (img[w > 0] > 0).any():      # negative or zero only: this camera's data only pull towards zero
        msg = (f"{where}: image {image_source} has no positive pixel (max {float(img[w > 0].max()):g}): "
               f"its data pull the volume to zero; check the dark level subtracted")
        warnings.warn(msg, MeasurementWarning, stacklevel=3)
        notes.append(msg)
        found.append(msg)
    return CameraMeasurement(name, img, w, image_source, weights_source, bayer, notes, found,
                             negative_pixels=int(neg.sum()), noise=model, removed=raw.removed)


def _with_noise_weights(scene: Scene, name: str, img: np.ndarray, w: np.ndarray, sites, source):
    """(the camera's noise model, ``w`` times its inverse variances as float32, a warning or
    None); when the noise cannot be estimated: (None, ``w``, why)."""
    meas = scene.measurements.get(name) or Measurement()
    valid = w > 0
    try:
        model = estimate_noise(img, valid, sites, meas.read_noise, meas.photons_per_unit)
    except ValueError as e:
        return None, w, (f"camera {name!r}: image {source}: {e}; its weights are the weight image alone (give "
                         f"[camera.measurement] read_noise and photons_per_unit for weights from its noise)")
    inv_var = noise_weights(img, model, valid)
    out = (w.astype(np.float64) * inv_var).astype(np.float32)
    if not np.isfinite(out).all() or (valid & (out <= 0)).any():
        raise MeasurementError(f"camera {name!r}: image {source}: its noise variance (read noise "
                               f"{model.read_noise:.3g}) is too small for float32 weights; scale the images up "
                               f"(every camera by the same factor: the reconstruction scales with them)")
    return model, out, None


def _check_float32_range(img: np.ndarray, w: np.ndarray, where: str, source: str):
    """Refuse an image whose weighted sum of squares would overflow the solver's float32
    arithmetic (its cost and gains are sums of squares over the pixels): the result
    would be wrong without a sign of it."""
    lit = w > 0
    peak = float(np.max(np.abs(img[lit])))
    total = float(np.sum(w[lit].astype(np.float64) * np.square(img[lit].astype(np.float64))))
    if total <= FLOAT32_SAFE_SUM_OF_SQUARES:
        return
    factor = 10.0 ** np.ceil(np.log10(np.sqrt(total / 1e24)))     # brings Σ w·y² to about 1e24
    raise MeasurementError(
        f"{where}: image {source} is too large for the solver's float32 arithmetic: values up to {peak:.3g} "
        f"over {int(lit.sum())} weighted pixels give Σ w·y² = {total:.3g} (limit {FLOAT32_SAFE_SUM_OF_SQUARES:g}); "
        f"divide every camera's images by the same constant (e.g. {factor:g}): the reconstruction scales with them")


def prepare(scene: Scene, images: dict, weights: dict | None = None, bayer: dict | None = None,
            allow_negative: bool = True, sources: dict | None = None,
            orientations: dict | None = None, noise_weights: bool = True) -> dict[str, CameraMeasurement]:
    """Validate arrays given through the API: ``images`` maps camera names (a subset of the
    scene's, in any order) to upright arrays; the result is in scene order.
    ``orientations``: by camera, that of the file an image was read from (``bayer`` sites).
    ``noise_weights``: weights from each camera's noise model (module doc), times ``weights``
    when given."""
    if not images:
        raise MeasurementError("no images given: reconstruction needs at least one camera image")
    unknown = [n for n in images if n not in scene.camera_names]
    if unknown:
        raise MeasurementError(f"images for unknown camera(s) {unknown}; the scene has {scene.camera_names}")
    weights, bayer, sources = weights or {}, bayer or {}, sources or {}
    extra = [n for n in weights if n not in images]
    if extra:
        raise MeasurementError(f"weights for camera(s) {extra} that have no image")
    out = {}
    for name in scene.camera_names:
        if name not in images:
            continue
        src = sources.get(name, {})
        out[name] = prepare_camera(scene, name, images[name], weights.get(name), bayer.get(name),
                                   src.get("image", "<array>"), src.get("weights"), allow_negative,
                                   (orientations or {}).get(name, "upright"), noise_weights)
    return out


def with_known_gains(data: dict[str, CameraMeasurement], gains: dict) -> dict[str, CameraMeasurement]:
    """The measurements of cameras with known gains (camera ``c`` records ``gains[c]`` times
    the model's image) as those of cameras of gain 1: ``y / g`` with weights ``g² W`` (the
    variance of ``y / g`` is ``Var y / g²``) and the noise model in the new units (read noise
    ``/ g``, photons per unit ``× g``).  With the gains no longer estimated, the cost is then
    exactly ``Σ_c ½‖g_c A_c x − y_c‖²_{W_c}`` at the known gains (``reconstruct(..., gains=)``)."""
    missing = [n for n in data if n not in gains]
    if missing:
        raise MeasurementError(f"known gains: no gain for camera(s) {missing}; give one for every camera with "
                               f"an image ({list(data)})")
    out = {}
    for name, m in data.items():
        g = gains[name]
        if isinstance(g, bool) or not isinstance(g, (int, float, np.floating)) or not np.isfinite(g) or g <= 0:
            raise MeasurementError(f"known gains: camera {name!r} has gain {g!r}; expected a finite number > 0")
        g = float(g)
        noise = m.noise
        if noise is not None:
            noise = replace(noise, read_noise=noise.read_noise / g, photons_per_unit=noise.photons_per_unit * g)
        out[name] = replace(m, image=(m.image / g).astype(np.float32),
                            weights=(m.weights.astype(np.float64) * g * g).astype(np.float32), noise=noise,
                            notes=m.notes + [f"known gain {g:.6g}: image / gain, weights × gain²"])
    return out


def load_measurements(scene: Scene, images_dir=None, cameras=None, allow_negative: bool = True,
                      noise_weights: bool = True) -> dict[str, CameraMeasurement]:
    """Read and validate every camera's image (and weights, Bayer channel) named by the scene
    or found in ``images_dir``.  ``cameras``: restrict to these names (default: all).
    ``noise_weights``: as ``prepare``."""
    names = list(cameras) if cameras is not None else scene.camera_names
    for n in names:
        scene.camera(n)                                  # unknown name -> SceneError
    if images_dir is not None and not Path(images_dir).is_dir():
        raise MeasurementError(f"--images {str(images_dir)!r}: not a folder")
    missing = []
    images, weights, bayer, sources, saturated = {}, {}, {}, {}, {}
    for name in names:
        meas = scene.measurements.get(name)
        path = find_image(images_dir, name) if images_dir is not None else None
        if path is None and meas is not None and meas.image:
            path = measurement_file(scene, name, "image", meas.image)
        if path is None:
            tried = ([str(Path(images_dir) / f"{name}{e}") for e in (".exr", ".tif", ".png")]
                     if images_dir is not None else [])
            missing.append(f"camera {name!r}: no image ("
                           + (f"none of {', '.join(tried)}; " if tried else "no --images folder; ")
                           + "no [camera.measurement].image in the scene)")
            continue
        images[name] = upright_file(scene, name, read_file(path, "image", name, meas), meas, "image", path)
        sources[name] = {"image": str(path)}
        sat = saturated_pixels(name, path, images[name], meas)
        if sat is not None:
            saturated[name] = sat
        w, w_source = camera_weights(scene, [name])
        if w:
            weights[name], sources[name]["weights"] = w[name], w_source[name]
        if meas is not None and meas.bayer:
            bayer[name] = meas.bayer
    if missing:
        raise MeasurementError("missing image(s): " + "; ".join(missing))
    orientations = {n: orientation_of(scene.measurements.get(n)) for n in images}
    out = prepare(scene, images, weights, bayer, allow_negative, sources, orientations, noise_weights)
    for name, sat in saturated.items():
        note_saturated(out[name], sat)
    return out


def saturated_pixels(name: str, path, counts: np.ndarray, meas: Measurement | None) -> np.ndarray | None:
    """The pixels of camera ``name``'s image ``counts`` (read from ``path``) at the file's
    full scale (``full_scale``; None for a float file); all of them is an error: no result
    from it can mean anything.  ``note_saturated`` reports them once the weights are known."""
    top = full_scale(path, meas)
    if top is None:
        return None
    sat = np.asarray(counts) >= top
    if sat.all():
        raise MeasurementError(f"camera {name!r}: image {path}: every pixel is at the file's full-scale value "
                               f"{top:g} (saturated): no result from it can mean anything; record it again with a "
                               f"shorter exposure, a smaller aperture or less gain")
    return sat


def note_saturated(m: CameraMeasurement, saturated: np.ndarray):
    """Count the weighted pixels at the file's full scale in ``m``'s notes, and warn when
    they are more than ``SATURATED_FRACTION`` of them: clipped pixels record less than the
    light that reached them, which the model cannot know."""
    lit = m.weights > 0
    n = int((saturated & lit).sum())
    if not n:
        return
    fraction = n / max(int(lit.sum()), 1)
    m.notes.append(f"{n} weighted pixel(s) at the file's full-scale value (saturated)")
    if fraction > SATURATED_FRACTION:
        msg = (f"camera {m.name!r}: image {m.image_source}: {100 * fraction:.3g} % of its weighted pixels ({n}) "
               f"are saturated (at the file's full-scale value): they record less light than they received; "
               f"set [camera.measurement].saturation to give them weight 0, or record with a shorter exposure")
        warnings.warn(msg, MeasurementWarning, stacklevel=3)
        m.notes.append(msg)
        m.warnings.append(msg)
