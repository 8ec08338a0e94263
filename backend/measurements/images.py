"""Measured images and pixel weights for reconstruction (``W_c`` of paper eq. 26).

Each camera needs one image (the raw detector readout, README "Images") and
may have a weight image, a Bayer channel and dead pixels.  This module finds
the files, reads them, and turns them into validated float arrays:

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
* Raw files (``raw_corrections``, README "Using a real plenoptic camera"): an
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
  upright picture (README "Images"); reading undoes it (``to_upright``) before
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

from ..scene.scene import BAYER_CHANNELS, Measurement, Scene, SceneError
from ..scene.schema import BAYER_PATTERNS, ORIENTATIONS
from .noise import NoiseModel, estimate_noise, noise_weights

IMAGE_EXTENSIONS = (".exr", ".tif", ".tiff", ".png")
BAYER_CHANNEL_LETTERS = {"red": "R", "green": "G", "blue": "B"}
# The largest Σ W y² of one camera: the solver's float32 sums of squares must stay well
# below float32's 3.4e38 (with room for the gains, the residuals and the gradient).
FLOAT32_SAFE_SUM_OF_SQUARES = 1e36
INTEGER_EXTENSIONS = (".png",)
# Above this fraction of an image's weighted pixels at the file's full scale the clipping is
# a warning: a handful at the hottest spot is common, one in a hundred already cuts the
# flame's core off (the model then spreads the missing light elsewhere).
SATURATED_FRACTION = 0.01


class MeasurementError(SceneError):
    """Unusable measured data; the message names the camera and the file."""


class MeasurementWarning(UserWarning):
    """Data that can be used after a repair (NaN pixels given weight 0)."""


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


# -- masks ----------------------------------------------------------------------

def bayer_mask(shape, channel: str, pattern: str = "RGGB") -> np.ndarray:
    """Boolean mask of the ``channel`` sites of a Bayer mosaic of ``shape`` (rows, cols) whose
    first two rows and columns hold ``pattern`` (``BAYER_PATTERNS``: "RGGB" is red at (even
    row, even col), green at (even, odd) and (odd, even), blue at (odd, odd))."""
    if channel not in BAYER_CHANNELS:
        raise ValueError(f"bayer channel must be one of {BAYER_CHANNELS}, got {channel!r}")
    if pattern not in BAYER_PATTERNS:
        raise ValueError(f"bayer pattern must be one of {BAYER_PATTERNS}, got {pattern!r}")
    letter = BAYER_CHANNEL_LETTERS[channel]
    r = np.arange(shape[0])[:, None] % 2
    c = np.arange(shape[1])[None, :] % 2
    phase = 2 * r + c                              # index of the site's letter in the pattern
    return np.isin(phase, [i for i, x in enumerate(pattern) if x == letter])


def bayer_phases(shape, orientation: str = "upright") -> np.ndarray:
    """(rows, cols) int: each upright pixel's place 0..3 in the file's 2 × 2 mosaic cell
    (2 · (file row mod 2) + file column mod 2)."""
    file_shape = tuple(shape)[::-1] if orientation == "transpose" else tuple(shape)
    r = np.arange(file_shape[0])[:, None] % 2
    c = np.arange(file_shape[1])[None, :] % 2
    return to_upright(np.broadcast_to(2 * r + c, file_shape), orientation)


def _shape_text(shape) -> str:
    return f"{shape[0]} rows × {shape[1]} columns"


# -- orientation ------------------------------------------------------------------

def to_upright(array: np.ndarray, orientation: str) -> np.ndarray:
    """The upright picture (README "Images") from a file's array that is the upright one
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


def _orientation(meas: Measurement | None) -> str:
    return meas.orientation if meas is not None else "upright"


def _upright_file(scene: Scene, name: str, array: np.ndarray, meas: Measurement | None, what: str,
                  source) -> np.ndarray:
    """A file's 2-D ``array`` turned upright by the camera's orientation; when turned it must
    fit the camera, else the error names the orientation (an upright file's shape is
    checked by ``prepare_camera``)."""
    orientation = _orientation(meas)
    if orientation == "upright" or np.ndim(array) != 2:
        return array
    up = to_upright(array, orientation)
    expected = tuple(scene.camera(name).image_shape)
    if up.shape != expected:
        raise MeasurementError(
            f"camera {name!r}: {what} {source} is {_shape_text(np.shape(array))} in the file; with "
            f"[camera.measurement].orientation = {orientation!r} that is {_shape_text(up.shape)} but the "
            f"camera has detector.pixels = {list(scene.camera(name).pixels)}, i.e. {_shape_text(expected)}: "
            f"check the orientation or the detector's pixels")
    return up


def bayer_sites(shape, channel: str, orientation: str = "upright", pattern: str = "RGGB") -> np.ndarray:
    """``bayer_mask`` of a file turned by ``orientation``, seen in the upright array of
    ``shape``: the mosaic's row 0, column 0 is the file's (the sensor's readout order)."""
    file_shape = tuple(shape)[::-1] if orientation == "transpose" else tuple(shape)
    return to_upright(bayer_mask(file_shape, channel, pattern), orientation)


# -- raw sensor data: dark, white, saturation, hot and dead pixels -------------------

#: a hot pixel: its dark-frame value above the frame's median by this many robust standard
#: deviations (1.4826 × the median absolute deviation)
HOT_SIGMAS = 8.0
#: the smallest dark-frame spread assumed (counts): a quantized dark frame can have a MAD of 0
MIN_DARK_SPREAD = 0.5
#: a dead pixel: in a lit part of the white image, below this fraction of what its neighbours
#: predict (``white_prediction``) ...
DEAD_FRACTION = 0.5
#: ... and short of it by this many robust standard deviations of white − prediction among the
#: pixels of about the same predicted level (``dead_pixels``)
DEAD_SIGMAS = 4.5
#: vignetted away: a lit pixel (by the model) whose white is below this fraction of the model's
#: white (relative flat field; e.g. a lens barrel cutting the corners' microimages, which the
#: model lacks): dividing by so small a flat would only amplify noise
VIGNETTED_FRACTION = 0.25
#: dead pixels are looked for where the neighbours predict at least this fraction of the
#: white's 99th percentile (down the microimages' rims; how far down they are found is set by
#: the prediction's spread there, ``DEAD_SIGMAS``)
DEAD_LIT_FRACTION = 0.03
#: the predicted levels' bins for that spread: edges this factor apart, each with at least
#: ``DEAD_BIN_PIXELS`` pixels (a sparser bin joins the next one up)
DEAD_BIN_STEP = 1.2
DEAD_BIN_PIXELS = 50
#: lit: where the model's white image is at least this fraction of its 99th percentile (the
#: microimages' cores; their rims and the gaps between them are left uncorrected)
LIT_FRACTION = 0.5


def hot_pixels(dark: np.ndarray) -> np.ndarray:
    """Boolean mask of the pixels of a dark frame far above its level (``HOT_SIGMAS``)."""
    d = np.asarray(dark, np.float64)
    level = float(np.median(d))
    spread = max(1.4826 * float(np.median(np.abs(d - level))), MIN_DARK_SPREAD)
    return d > level + HOT_SIGMAS * spread


def relative_flat(white: np.ndarray, model_white: np.ndarray, phases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(flat, lit)``: the dark-subtracted white image over the model's white image, each
    Bayer colour (``phases``: ``bayer_phases``) scaled to a median of 1 over the lit pixels,
    and 1 outside them; the flat field is then the pixels' gains alone, not the vignetting
    the model already predicts."""
    m = np.asarray(model_white, np.float64)
    positive = m[m > 0]
    lit = m >= LIT_FRACTION * (float(np.percentile(positive, 99)) if positive.size else np.inf)
    flat = np.ones(m.shape)
    ratio = np.where(lit, np.asarray(white, np.float64) / np.where(lit, m, 1.0), 1.0)
    for p in range(4):
        sel = lit & (phases == p)
        if sel.any():
            med = float(np.median(ratio[sel]))
            flat[sel] = ratio[sel] / med if med > 0 else 0.0
    return flat, lit


def microimage_steps(camera) -> np.ndarray:
    """(m, 2) (row, col) px: the steps from a microimage to the nearest microimages of the same
    focal-length type on the sensor (the lenslet lattice's, magnified ``(D_μm + D_μd)/D_μm``,
    README "Microlens arrays"): the types' microimages differ in size, so only a same-type
    neighbour shows a rim as this one has it (hex, three types: the six at √3 pitches)."""
    mla = camera.microlens_array
    k = (mla.distance_from_lens + mla.distance_to_detector) / mla.distance_from_lens
    th = np.radians(mla.rotation)
    n = len(mla.focal_lengths)
    hex_ = mla.pattern == "hex"
    basis = np.array([[1.0, 0.5], [0.0, np.sqrt(3) / 2]]) if hex_ else np.eye(2)   # index a, b columns
    da, db = (g.ravel() for g in np.mgrid[-2 * n:2 * n + 1, -2 * n:2 * n + 1])
    same = (((da - db) if hex_ else (da + db)) % n == 0) & ((da != 0) | (db != 0))
    uv = basis @ np.stack([da[same], db[same]]).astype(np.float64)
    length = np.hypot(*uv)
    uv = uv[:, length <= np.sort(length)[5] * (1 + 1e-9)]          # the nearest ring(s): at least 6
    s = k * mla.lattice_pitch * (np.cos(th) * uv[0] - np.sin(th) * uv[1])
    t = k * mla.lattice_pitch * (np.sin(th) * uv[0] + np.cos(th) * uv[1])
    return np.stack([t / camera.pitch, -s / camera.pitch], axis=1)         # (row, col)


def levelled(image: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """``image`` (float64) with each Bayer colour (``phases``: ``bayer_phases``) divided by its
    90th percentile, so that the mosaic does not show in a white image."""
    out = np.array(image, np.float64)
    for p in range(4):
        sel = phases == p
        if sel.any():
            level = float(np.percentile(out[sel], 90))
            if level > 0:
                out[sel] /= level
    return out


def white_prediction(white: np.ndarray, camera, phases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(levelled, predicted)``: the dark-subtracted white image with each Bayer colour scaled to
    the same level, and each pixel's value as its neighbours predict it: for a plenoptic camera
    the median of the same place in the nearest microimages of the same focal-length type
    (``microimage_steps``), which holds whatever vignetting the optics add, interpolated by
    cubic splines (linear interpolation blurs a rim a pixel wide and predicts light where the
    rim has none); else the median of the 5 × 5 pixels around it."""
    from scipy import ndimage
    w = levelled(white, phases)
    if getattr(camera, "microlens_array", None) is None:
        return w, ndimage.median_filter(w, size=5, mode="nearest")
    r, c = np.mgrid[0:w.shape[0], 0:w.shape[1]].astype(np.float64)
    samples = [ndimage.map_coordinates(w, [r + dr, c + dc], order=3, mode="constant", cval=np.nan)
               for dr, dc in microimage_steps(camera)]
    return w, np.nanmedian(np.stack(samples), axis=0)


def dead_pixels(levelled: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """Boolean mask of the lit pixels (the prediction at least ``DEAD_LIT_FRACTION`` of its 99th
    percentile) whose white value is far below the prediction (``DEAD_FRACTION``) and short of
    it by ``DEAD_SIGMAS`` robust standard deviations (1.4826 × MAD) of white − prediction over
    the pixels of about the same predicted level.  The spread is measured, not modelled from the
    counts' Poisson noise: down a rim the prediction's own error (the microimages' sub-pixel
    places, vignetting) far exceeds the noise, and it sets how far down a dead pixel can be told
    from a dim live one."""
    pred = np.where(np.isfinite(predicted), predicted, 0.0)
    dead = np.zeros(pred.shape, bool)
    top = float(np.percentile(pred, 99))
    if not top > 0:
        return dead
    floor = DEAD_LIT_FRACTION * top
    lit = pred >= floor
    level = np.floor(np.log(np.where(lit, pred, floor) / floor) / np.log(DEAD_BIN_STEP)).astype(int)
    group, g, size = [], 0, 0
    for n in np.bincount(level[lit]):        # sparse bins join the next one up ...
        group.append(g)
        size += n
        if size >= DEAD_BIN_PIXELS:
            g, size = g + 1, 0
    groups = np.array(group)
    if size and g:                           # ... and a sparse top the one below
        groups[groups == g] = g - 1
    bins = np.where(lit, groups[level], -1)
    levelled = np.asarray(levelled, np.float64)
    deficit = pred - levelled
    for b in np.unique(bins[lit]):
        sel = bins == b
        r = deficit[sel]
        spread = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        dead[sel] = (levelled[sel] < DEAD_FRACTION * pred[sel]) & (r > DEAD_SIGMAS * spread)
    return dead


def model_white_image(camera) -> np.ndarray:
    """The model's upright image of a uniform radiance filling the main lens (cached per camera)."""
    if camera not in _MODEL_WHITES:
        from ..model.backends.reference import white_image
        if len(_MODEL_WHITES) > 4:
            _MODEL_WHITES.clear()
        _MODEL_WHITES[camera] = white_image(camera)
    return _MODEL_WHITES[camera]


def raw_frame(scene: Scene, name: str, value, what: str) -> np.ndarray:
    """A frame of camera ``name`` (its image, white or dark frame) as an upright float64 array
    in sensor counts: ``value`` a file (read as ``read_counts``) or an array laid out as the
    file (turned upright by the camera's orientation); a wrong size is one line naming it."""
    from ..files.io import FileFormatError
    meas = scene.measurements.get(name)
    cam = scene.camera(name)
    if isinstance(value, (str, Path)):
        path = Path(value) if Path(value).is_absolute() else scene.resolve(str(value))
        try:
            arr = read_counts(path, meas)
        except FileFormatError as e:
            raise MeasurementError(f"camera {name!r}: {what}: {e}") from None
        source = str(path)
    else:
        arr, source = np.asarray(value), "<array>"
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.number):
            raise MeasurementError(f"camera {name!r}: {what} {source}: expected a 2-D array of numbers, got "
                                   f"{arr.dtype} of shape {arr.shape}")
    arr = _upright_file(scene, name, arr, meas, what, source)
    if tuple(arr.shape) != tuple(cam.image_shape):
        raise MeasurementError(f"camera {name!r}: {what} {source} is {_shape_text(arr.shape)} but the camera has "
                               f"detector.pixels = {list(cam.pixels)}, i.e. {_shape_text(cam.image_shape)}")
    arr = np.asarray(arr, np.float64)
    if not np.isfinite(arr).all():
        raise MeasurementError(f"camera {name!r}: {what} {source} has {int((~np.isfinite(arr)).sum())} NaN/inf "
                               f"pixel(s); a dark or white frame must be finite")
    return arr


@dataclass
class FlatField:
    """What a camera's dark and white frames say about every image of it (``flat_field``)."""
    dark: np.ndarray | float          # subtracted from each image (counts)
    hot: np.ndarray | None            # bool: from the dark frame
    flat: np.ndarray | None           # divides each dark-subtracted image (``relative_flat``)
    dead: np.ndarray | None           # bool: from the white frame
    notes: list[str] = field(default_factory=list)
    vignetted: np.ndarray | None = None   # bool: the white far below the model's (VIGNETTED_FRACTION)


_FLAT_FIELDS: dict = {}
_MODEL_WHITES: dict = {}


def _file_key(scene: Scene, value) -> tuple:
    if not value:
        return (value,)
    p = scene.resolve(value)
    try:
        st = p.stat()
        return (str(p), st.st_mtime_ns, st.st_size)
    except OSError:
        return (str(p),)


def check_dark_below_white(name: str, dark, white: np.ndarray, dark_source: str, white_source: str):
    """A dark frame (or level) at or above the white image's mean is an error: swapped files."""
    d, wm = float(np.mean(dark)), float(np.mean(white))
    if d >= wm:
        raise MeasurementError(f"camera {name!r}: the dark frame {dark_source} (mean {d:.4g} counts) is not darker "
                               f"than the white image {white_source} (mean {wm:.4g}): swapped files, or a white "
                               f"image taken with the lens capped")


def flat_field(scene: Scene, name: str) -> FlatField:
    """The camera's ``dark``/``dark_level`` and ``white`` (``[camera.measurement]``) read once
    (cached by file and camera): the dark to subtract, hot pixels, the relative flat field and
    dead pixels."""
    meas = scene.measurements.get(name) or Measurement()
    cam = scene.camera(name)
    key = (name, cam, meas.orientation, meas.bit_depth, meas.channel, meas.bayer,
           _file_key(scene, meas.dark), meas.dark_level, _file_key(scene, meas.white))
    if key in _FLAT_FIELDS:
        return _FLAT_FIELDS[key]
    notes: list[str] = []
    dark: np.ndarray | float = 0.0
    hot = flat = dead = vignetted = None
    if meas.dark:
        dark = raw_frame(scene, name, _measurement_file(scene, name, "dark", meas.dark), "dark frame")
        hot = hot_pixels(dark)
        notes.append(f"dark frame {meas.dark} subtracted (median {float(np.median(dark)):.4g} counts)")
    elif meas.dark_level is not None:
        dark = float(meas.dark_level)
        notes.append(f"dark level {dark:g} counts subtracted")
    if meas.white:
        white = raw_frame(scene, name, _measurement_file(scene, name, "white", meas.white), "white image")
        check_dark_below_white(name, dark, white, str(meas.dark or meas.dark_level), str(meas.white))
        phases = bayer_phases(white.shape, meas.orientation)
        flat, lit = relative_flat(white - dark, model_white_image(cam), phases)
        dead = dead_pixels(*white_prediction(white - dark, cam, phases))
        vignetted = lit & (flat < VIGNETTED_FRACTION) & ~dead
        notes.append(f"white image {meas.white}: divided by it over the model's white image ({int(lit.sum())} lit "
                     f"pixels corrected)")
    out = FlatField(dark, hot, flat, dead, notes, vignetted)
    if len(_FLAT_FIELDS) > 8:
        _FLAT_FIELDS.clear()
    _FLAT_FIELDS[key] = out
    return out


@dataclass
class RawCorrection:
    image: np.ndarray                 # float64: dark subtracted, flat fielded
    mask: np.ndarray                  # float32 0/1: the pixels the rules keep
    notes: list[str]
    removed: dict[str, int]           # rule -> pixels it removed (a pixel may be removed by several)


def raw_corrections(scene: Scene, name: str, image: np.ndarray, orientation: str = "upright") -> RawCorrection:
    """Apply camera ``name``'s raw rules (``[camera.measurement]`` saturation, dark or
    dark_level, white) to its upright ``image`` in sensor counts: pixels at or above the
    saturation, hot pixels of the dark frame, dead and vignetted pixels of the white image get mask 0;
    the dark is subtracted and the image divided by the relative flat field."""
    meas = scene.measurements.get(name) or Measurement()
    img = np.asarray(image, np.float64)
    mask = np.ones(img.shape, np.float32)
    notes, removed = [], {}
    if meas.saturation is not None:
        sat = img >= meas.saturation
        mask[sat] = 0
        removed["saturated"] = int(sat.sum())
        notes.append(f"saturation {meas.saturation:g}: {removed['saturated']} pixel(s) at or above it removed")
    if not (meas.dark or meas.dark_level is not None or meas.white):
        return RawCorrection(img, mask, notes, removed)
    ff = flat_field(scene, name)
    notes += ff.notes
    img = img - ff.dark
    for rule, bad, why in (("hot", ff.hot, "dark frame far above its level"),
                           ("dead", ff.dead, "white far below its neighbours"),
                           ("vignetted", ff.vignetted, "white far below the model's white")):
        if bad is not None:
            mask[bad] = 0
            removed[rule] = int(bad.sum())
            notes.append(f"{rule} pixels ({why}): {removed[rule]} removed")
    if ff.flat is not None:
        good = ff.flat > 0
        img = np.where(good, img / np.where(good, ff.flat, 1.0), img)
    return RawCorrection(img, mask, notes, removed)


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
            f"({_shape_text(img.shape) if img.ndim == 2 else f'{img.ndim}-D'}) but the camera has "
            f"detector.pixels = {list(cam.pixels)}, i.e. {_shape_text(expected)}")
    if not np.issubdtype(img.dtype, np.number):
        raise MeasurementError(f"{where}: image {image_source} holds {img.dtype}, expected numbers")
    meas = scene.measurements.get(name) or Measurement()
    raw = raw_corrections(scene, name, img, orientation)
    img = raw.image.astype(np.float32, copy=True)
    notes = list(raw.notes)
    w = _checked_weights(weights, expected, where, weights_source, cam.pixels) * raw.mask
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


def _checked_weights(weights, expected, where, source, pixels) -> np.ndarray:
    """float32 weights of the camera's image shape (ones when None), finite and >= 0."""
    if weights is None:
        return np.ones(expected, np.float32)
    source = source or "<array>"
    w = np.asarray(weights)
    if w.ndim != 2 or tuple(w.shape) != expected:
        raise MeasurementError(
            f"{where}: weight image {source} is {'×'.join(map(str, w.shape))} but the camera image is "
            f"{_shape_text(expected)} (detector.pixels = {list(pixels)})")
    w = w.astype(np.float32, copy=True)
    bad_w = ~np.isfinite(w)
    if bad_w.any():
        raise MeasurementError(f"{where}: weight image {source} has {int(bad_w.sum())} NaN/inf pixel(s), "
                               f"first at (row, col) {tuple(int(i) for i in np.argwhere(bad_w)[0])}")
    if (w < 0).any():
        raise MeasurementError(f"{where}: weight image {source} has {int((w < 0).sum())} negative pixel(s) "
                               f"(min {float(w.min()):g}); weights must be >= 0")
    return w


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


def _read(path: Path, what: str, camera: str, meas: Measurement | None = None) -> np.ndarray:
    from ..files.io import FileFormatError
    try:
        return read_counts(path, meas)
    except FileFormatError as e:
        raise MeasurementError(f"camera {camera!r}: {what}: {e}") from None


def _measurement_file(scene: Scene, camera: str, key: str, value: str) -> Path:
    """The file ``[camera.measurement].<key> = value`` names, checked to be a regular file."""
    path = scene.resolve(value)
    if not path.is_file():
        what = ("is a folder, not a file" if path.is_dir() else
                "is not a regular file" if path.exists() else "does not exist")
        raise MeasurementError(f"camera {camera!r}: [camera.measurement].{key} = {value!r}: "
                               f"{str(path)!r} {what}")
    return path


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
            path = _measurement_file(scene, name, "image", meas.image)
        if path is None:
            tried = ([str(Path(images_dir) / f"{name}{e}") for e in (".exr", ".tif", ".png")]
                     if images_dir is not None else [])
            missing.append(f"camera {name!r}: no image ("
                           + (f"none of {', '.join(tried)}; " if tried else "no --images folder; ")
                           + "no [camera.measurement].image in the scene)")
            continue
        images[name] = _upright_file(scene, name, _read(path, "image", name, meas), meas, "image", path)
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
    orientations = {n: _orientation(scene.measurements.get(n)) for n in images}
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


def raw_frame_files(scene: Scene, names) -> None:
    """The cameras' ``[camera.measurement]`` dark and white frames are regular files (read
    with the images: the white's model image is a forward projection, not for a check)."""
    for name in names:
        meas = scene.measurements.get(name)
        for key in ("dark", "white"):
            if meas is not None and getattr(meas, key):
                _measurement_file(scene, name, key, getattr(meas, key))


def weight_files(scene: Scene, names) -> dict[str, np.ndarray]:
    """``camera_weights`` checked as ``prepare`` checks them (the camera's size, finite,
    >= 0), without the images: what a verb refuses about the weight files before work."""
    weights, sources = camera_weights(scene, names)
    out = {}
    for name, w in weights.items():
        cam = scene.camera(name)
        out[name] = _checked_weights(w, tuple(cam.image_shape), f"camera {name!r}", sources[name], cam.pixels)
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
        wp = _measurement_file(scene, name, "weights", meas.weights)
        w = _upright_file(scene, name, _read(wp, "weights", name, meas), meas, "weight image", wp)
        if wp.suffix.lower() in INTEGER_EXTENSIONS and np.isfinite(w).all() and w.max() > 0:
            w = w / w.max()
        weights[name], sources[name] = w, str(wp)
    return weights, sources
