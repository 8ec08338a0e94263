"""Raw sensor data of a camera: Bayer mosaics (masks, phases, a colour's sites), and the dark
and white frames (``[camera.measurement] dark``, ``dark_level``, ``white``, ``saturation``): the
dark subtracted, hot pixels, the relative flat field against the model's white image, dead
and vignetted pixels (``raw_corrections``; the rules in ``images``' module doc).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..scene.scene import BAYER_CHANNELS, Measurement, Scene
from ..scene.schema import BAYER_PATTERNS
from .image_files import (
    BAYER_CHANNEL_LETTERS,
    MeasurementError,
    measurement_file,
    read_counts,
    shape_text,
    to_upright,
    upright_file,
)

# -- Bayer mosaics ------------------------------------------------------------------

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
    docs/model.md "Microlens arrays"): the types' microimages differ in size, so only a same-type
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
    arr = upright_file(scene, name, arr, meas, what, source)
    if tuple(arr.shape) != tuple(cam.image_shape):
        raise MeasurementError(f"camera {name!r}: {what} {source} is {shape_text(arr.shape)} but the camera has "
                               f"detector.pixels = {list(cam.pixels)}, i.e. {shape_text(cam.image_shape)}")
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
        dark = raw_frame(scene, name, measurement_file(scene, name, "dark", meas.dark), "dark frame")
        hot = hot_pixels(dark)
        notes.append(f"dark frame {meas.dark} subtracted (median {float(np.median(dark)):.4g} counts)")
    elif meas.dark_level is not None:
        dark = float(meas.dark_level)
        notes.append(f"dark level {dark:g} counts subtracted")
    if meas.white:
        white = raw_frame(scene, name, measurement_file(scene, name, "white", meas.white), "white image")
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


def raw_frame_files(scene: Scene, names) -> None:
    """The cameras' ``[camera.measurement]`` dark and white frames are regular files (read
    with the images: the white's model image is a forward projection, not for a check)."""
    for name in names:
        meas = scene.measurements.get(name)
        for key in ("dark", "white"):
            if meas is not None and getattr(meas, key):
                measurement_file(scene, name, key, getattr(meas, key))
