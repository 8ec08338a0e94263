"""Calibration of a plenoptic camera's microlens array from a white image (docs/calibration.md).

A white image (a uniform diffuser filling the main lens) shows one bright microimage
behind every lenslet.  Its centre is where the lenslet's chief ray through the main-lens
centre lands, so the microimage centres form the lenslet lattice magnified by
``k = (D_μm + D_μd) / D_μm`` about the main lens's axis (docs/model.md "Microlens arrays").  In the
detector's ``(s, t)`` frame (origin at the sensor's centre) lenslet ``(a, b)`` of an array
with pitch ``p``, rotation ``θ`` and offset ``O`` behind a main lens whose axis is off the
sensor's centre by ``-detector.offset = -A`` images at::

    M(a, b) = k O + (k - 1) A + k p R(θ) n(a, b)        (n: the unit hex or rect lattice)

The steps:

1. dark subtracted; each Bayer colour scaled to the same level; hot (dark frame) and
   saturated pixels marked;
2. microimages found as local maxima of the smoothed image, the lattice's rotation and
   spacing from their neighbours' directions (6-fold for hex, 4-fold for rect) and each one
   indexed ``(a, b)``;
3. every microimage that lies whole on the sensor and holds no marked pixel measured to
   sub-pixel accuracy (Gaussian-weighted centroid, iterated onto the microimage's centre
   of symmetry);
4. the lattice ``T = kO + (k-1)A``, ``σ = kp`` and ``θ`` fitted by least squares (scipy,
   soft-L1 loss: a few bad microimages do not pull it) to the unvignetted microimages (a
   lens barrel cuts the outer ones into cat's eyes, whose light is not centred on their
   chief ray; ``UNVIGNETTED``); then the neighbouring microimages of the fitted lattice
   predict each pixel's white and find the dead pixels (``measurements.dead_pixels``), the
   microimages they touch are dropped and the lattice refitted.

What the centres cannot say, and what decides it:

* ``O`` and ``A`` enter only as ``kO + (k-1)A``.  Paraxially a shift of the main lens
  against the sensor and array is a turn of the whole camera about its lens centre
  (sensor by ``A``, array by ``A D_μm/(D_μm + D_μd)``), so microimage shapes carry no sign of
  it; the microimages' brightness does where the optics vignette (cos⁴, a lens barrel):
  it is symmetric about the main lens's axis.  The brightness of every microimage is fitted
  with a paraboloid; where its curvature is significant (``AXIS_SIGNIFICANCE`` standard
  errors) its vertex is the axis, else the scene's ``detector.offset`` is kept and the
  report says the axis was not observable (the camera pose calibration,
  ``calibrate-cameras``, absorbs it as a turn).
* ``σ = kp`` gives the main lens–array distance only as well as the pitch is known
  (``dD/D = -(k/(k-1)) dp/p``, 51× for Table VI).  Without a target the scene's distance is
  kept and the pitch fitted (an error ``ε`` in the distance makes the pitch wrong by only
  ``ε (k-1)/k``); the distance the nominal pitch would give is reported with its
  uncertainty.  With an image of a textured plane at a known distance ``z`` in front of the
  lens, the main lens images the plane ``v = 1/(1/f - 1/z)`` behind it, ``a = v - D_μm``
  behind the array, and neighbouring microimages see the same point shifted by
  ``(1 - D_μd/a)`` times the lenslet spacing: the shift that makes neighbouring microimages
  agree best (photo-consistency over every pair of neighbours) gives ``a``, hence
  ``D_μm``, and then ``p = σ/k``.
* Which lattice site carries which focal length: the index origin is ambiguous by whole
  lattice steps, which move the types.  A lenslet of focal length ``f`` images its disk
  ``r |1 + D_μd/D_μm - D_μd/f|`` wide, so the white image's microimages of each type reach
  out differently (``type_sizes``); ranked against that prediction they give the types,
  and where they are too alike the target's sharpness per type does; the origin then moves
  by the smallest lattice step that puts the types right.

Where each part lives: ``lattice`` (the lattice, finding and fitting microimages),
``lenslet_types`` (which site carries which focal length), ``array_distance`` (the distance
from a target image); this module runs the steps and writes what they found.
"""
from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..measurements.raw import (
    bayer_phases,
    check_dark_below_white,
    dead_pixels,
    hot_pixels,
    levelled,
    raw_frame,
    white_prediction,
)
from ..model.cameras import PlenopticCamera
from ..scene.scene import Measurement, Scene
from .array_distance import distance_from_target
from .lattice import (
    MIN_MICROIMAGES,
    MIN_ON_LATTICE,
    MIN_ORDER,
    SQRT3,
    LatticeFit,
    MicrolensCalibrationError,
    find_peaks,
    fit_lattice,
    index_sites,
    lattice_points,
    magnification,
    microimage_flux,
    microimage_radius,
    pixels_to_st,
    rough_lattice,
    site_type,
    st_to_pixels,
    subpixel_centres,
)
from .lenslet_types import shift_types, types_from_white
from .output_files import check_output_scene, open_calibration_output, rebased, report_folder, scene_family, write_png

#: the main lens's axis is taken from the microimages' brightness only when the fitted
#: falloff's curvature is this many standard errors from zero
AXIS_SIGNIFICANCE = 8.0
#: a microimage whose light is at least this fraction of the brightest ones' is unvignetted
UNVIGNETTED = 0.97
#: ... and at least this fraction of the microimages must be, else all are fitted
MIN_WHOLE = 0.05


# -- the calibration -------------------------------------------------------------------------------

@dataclass
class WhiteCalibration:
    """The result of ``calibrate_white``: the calibrated scene, the fitted microimage centres,
    the weights image and the report."""
    scene: Scene
    camera: str
    centres: np.ndarray               # (n, 2) fitted microimage centres, (row, col) px
    weights: np.ndarray               # (rows, cols) float32: relative white, hot/dead/saturated 0
    white: np.ndarray                 # (rows, cols) the levelled white image (the picture's background)
    values: dict                      # the report's content
    removed: dict = field(default_factory=dict)
    white_source: str | None = None
    dark_source: str | None = None
    dark_level: float | None = None   # a constant dark level given instead of a frame
    left_out: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))    # sites touching a marked pixel
    vignetted: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))   # measured, not fitted

    def report(self) -> dict:
        """Fitted values, uncertainties, residuals (px rms, max), pixels removed per rule."""
        out = copy.deepcopy(self.values)
        out["pixels_removed"] = dict(self.removed)
        return out

    def picture(self) -> np.ndarray:
        """(rows·z, cols·z, 3) uint8 RGB: the white image with the fitted centres (red), the
        vignetted microimages' centres, measured but not fitted (yellow), the sites left out
        for a marked pixel (blue), and the pixels of weight 0 (magenta)."""
        zoom = max(4, int(math.ceil(900 / max(self.white.shape))))
        grey = np.clip(self.white / max(float(np.percentile(self.white, 99.5)), 1e-12), 0, 1)
        pic = np.repeat(np.repeat((grey * 200).astype(np.uint8), zoom, 0), zoom, 1)
        pic = np.stack([pic] * 3, axis=-1)
        zero = np.repeat(np.repeat(self.weights == 0, zoom, 0), zoom, 1)
        pic[zero] = (200, 0, 200)
        for colour, pts in (((60, 120, 255), self.left_out), ((240, 200, 0), self.vignetted),
                            ((255, 30, 30), self.centres)):
            pts = np.asarray(pts, float).reshape(-1, 2)
            rr = np.round((pts[:, 0] + 0.5) * zoom - 0.5).astype(int)
            cc = np.round((pts[:, 1] + 0.5) * zoom - 0.5).astype(int)
            arm = max(2, zoom // 2)
            for d in range(-arm, arm + 1):
                for a, b in ((rr + d, cc), (rr, cc + d), (rr + d, cc + 1), (rr + 1, cc + d)):
                    ok = (a >= 0) & (a < pic.shape[0]) & (b >= 0) & (b < pic.shape[1])
                    pic[a[ok], b[ok]] = colour
        return pic

    def write(self, scene_path, out_scene_path, outset=None) -> dict:
        """The calibrated scene (never over ``scene_path``), and beside it
        ``<out stem>_calibration/``: ``<camera>_weights.exr``, ``report.json`` and
        ``<camera>_white.png`` (the white image with the fitted centres), as one set
        (``write_white_calibration``).  Returns the paths."""
        return write_white_calibration(self, scene_path, out_scene_path, outset)


def _frame_or_level(scene, name, value, what):
    if value is None:
        return None
    if isinstance(value, (int, float, np.floating)) and not isinstance(value, bool):
        return float(value)
    return raw_frame(scene, name, value, what)


def _source(value) -> str | None:
    if value is None:
        return None
    if isinstance(value, (str, Path)):
        return str(value)
    if isinstance(value, (int, float, np.floating)):
        return f"level {float(value):g}"
    return "<array>"


def check_white_arguments(cam, target, target_distance) -> PlenopticCamera:
    """Refuse (one line) a camera without a microlens array, or a target image without a
    distance that is a finite number of mm beyond the main lens's focal length."""
    if not isinstance(cam, PlenopticCamera):
        raise MicrolensCalibrationError(f"camera {cam.name!r} is a {cam.kind} camera; a white-image calibration "
                                        f"needs a plenoptic camera (one with a microlens array)")
    if target is None:
        return cam
    if target_distance is None:
        raise MicrolensCalibrationError(f"--target needs --target-distance: the target plane's distance in front of "
                                        f"the main lens, in mm, beyond its focal length ({cam.focal_length} mm)")
    d = float(target_distance)
    if not (math.isfinite(d) and d > 0):
        raise MicrolensCalibrationError(f"--target-distance {target_distance!r}: it must be a positive distance in mm "
                                        f"(the target plane's distance in front of the main lens)")
    if not d > cam.focal_length:
        raise MicrolensCalibrationError(f"--target-distance {d:g}: the target plane must lie beyond the main lens's "
                                        f"focal length ({cam.focal_length} mm) to be imaged; give its distance in "
                                        f"front of the main lens in mm")
    return cam


def calibrate_white(scene: Scene, camera_name: str, white, dark=None, target=None, target_distance=None,
                    progress=None) -> WhiteCalibration:
    """Calibrate camera ``camera_name``'s microlens array (pitch, rotation, offset, the main
    lens's axis, and with a ``target`` image of a textured plane ``target_distance`` mm in
    front of the main lens, the main lens–array distance and the focal-length types) from a
    ``white`` image; ``dark``: a dark frame, a constant, or None for the scene's
    ``[camera.measurement] dark`` / ``dark_level``.  Frames are arrays laid out as the files
    (sensor counts) or paths, relative to the scene's folder (read as ``reconstruct`` reads
    them: ``bit_depth``, orientation).
    ``progress``: a ``Progress`` (7 steps), for cancelling."""
    cam = check_white_arguments(scene.camera(camera_name), target, target_distance)
    meas = scene.measurements.get(camera_name) or Measurement()

    def step(msg):
        if progress is not None:
            progress.step(msg)

    frames = _white_frames(scene, camera_name, white, dark, meas)
    step("white image read")
    # -- 1. a rough lattice from the local maxima
    img = np.where(frames.bad, np.median(frames.level), frames.level)
    where = f"camera {camera_name!r}: white image {_source(white) or '<array>'}"
    params, spacing_px = _rough_lattice_params(img, cam, where)
    step("lattice found")
    # -- 2. every whole microimage, to sub-pixel accuracy; 3. the lattice; 4. dead pixels
    found = _measure_microimages(img, cam, params, frames, spacing_px, step)
    frames.removed["dead"] = int(found.dead.sum())
    # -- the main lens's axis from the microimages' brightness
    axis = _axis_from_brightness(found.flux, found.centres, found.kinds, cam)
    det_off = -np.array(axis["axis_st_mm"]) if axis["observable"] else np.array(cam.detector_offset, float)
    step("main lens axis")
    fit, types, target_report, distance = _types_and_distance(scene, camera_name, cam, img, frames, found, target,
                                                              target_distance, spacing_px)
    step("target")
    calibrated = _calibrated_camera(cam, fit.params, det_off, distance)
    values = _lattice_values(cam, fit, det_off, found.counts, calibrated)
    values["main_lens_axis"] = axis
    values["focal_length_types"] = types
    values["target"] = target_report
    # the weights: the white image relative to its level, 0 where a rule removed the pixel
    weights = np.clip(frames.level, 0, 1).astype(np.float32)
    weights[frames.bad | found.dead] = 0
    new_scene = _with_camera(scene, calibrated)
    step("done")
    return WhiteCalibration(new_scene, camera_name, found.centres[found.whole][fit.inliers], weights, frames.level,
                            values, frames.removed, _source(white), _source(frames.dark),
                            frames.dark_arr if isinstance(frames.dark_arr, float) else None, found.left_out,
                            found.centres[~found.whole])


@dataclass
class _WhiteFrames:
    """The white image as read, its dark frame or level, and what the steps share of them."""
    white: np.ndarray                 # the raw white frame (sensor counts, upright)
    dark: object                      # the dark as given (or the scene's): a path, an array, a level or None
    dark_arr: np.ndarray | float | None
    dark_val: np.ndarray | float      # what is subtracted (0 without a dark)
    phases: np.ndarray                # ``bayer_phases`` of the frame
    bad: np.ndarray                   # bool: hot (dark frame) and saturated pixels
    removed: dict                     # pixels removed per rule
    level: np.ndarray                 # the dark-subtracted white, each Bayer colour levelled


def _white_frames(scene: Scene, camera_name: str, white, dark, meas: Measurement) -> _WhiteFrames:
    """Step 1 of the module doc: the white and dark frames read, the dark subtracted, each Bayer
    colour levelled, the hot and saturated pixels marked."""
    white_arr = raw_frame(scene, camera_name, white, "white image")
    if dark is None:
        dark = meas.dark if meas.dark else meas.dark_level
    dark_arr = _frame_or_level(scene, camera_name, dark, "dark frame")
    dark_val = 0.0 if dark_arr is None else dark_arr
    check_dark_below_white(camera_name, dark_val, white_arr, _source(dark) or "0", _source(white) or "<array>")
    phases = bayer_phases(white_arr.shape, meas.orientation)
    removed = {}
    bad = np.zeros(white_arr.shape, bool)
    if isinstance(dark_arr, np.ndarray):
        hot = hot_pixels(dark_arr)
        removed["hot"] = int(hot.sum())
        bad |= hot
    if meas.saturation is not None:
        sat = white_arr >= meas.saturation
        removed["saturated"] = int(sat.sum())
        bad |= sat
    level = levelled(white_arr - dark_val, phases)
    return _WhiteFrames(white_arr, dark, dark_arr, dark_val, phases, bad, removed, level)


def _rough_lattice_params(img: np.ndarray, cam: PlenopticCamera, where: str) -> tuple[np.ndarray, float]:
    """The lattice's ``params`` from the local maxima of ``img`` (indexed outward from the
    centre, refitted as the indexed region grows), and the nominal microimage spacing (px)."""
    k = magnification(cam)
    mla = cam.microlens_array
    nominal_spacing = k * mla.lattice_pitch
    spacing_px = nominal_spacing / cam.pitch
    peaks = find_peaks(img, spacing_px)
    rough = rough_lattice(pixels_to_st(peaks, cam), mla.pattern, nominal_spacing, math.radians(mla.rotation)) \
        if len(peaks) >= MIN_MICROIMAGES else None
    if rough is None or rough[2] < MIN_ORDER or rough[3] < MIN_ON_LATTICE:
        found = f"{len(peaks)} bright spots" + (f", lattice order {rough[2]:.2f}, {100 * rough[3]:.0f} % with "
                                                f"neighbours" if rough else "")
        raise MicrolensCalibrationError(
            f"{where}: no microimage lattice visible ({found}; expected {mla.pattern} microimages "
            f"{spacing_px:.2f} px apart): check that it is a white image of this camera (a uniform diffuser "
            f"filling the main lens), its exposure and the dark frame")
    spacing0, rot0 = rough[0], rough[1]
    det_off = np.array(cam.detector_offset, float)
    origin = k * np.array(mla.offset, float) + (k - 1) * det_off
    peaks_st = pixels_to_st(peaks, cam)
    params = np.array([*peaks_st[np.argmin(np.linalg.norm(peaks_st - origin, axis=1))], spacing0, rot0])
    # index outward from the centre, refitting as the indexed region grows
    for radius in (6, 14, 1e9):
        near = np.linalg.norm(peaks_st - params[:2], axis=1) <= radius * params[2]
        ab, miss = index_sites(peaks_st[near], params, mla.pattern)
        ok = miss < 0.3
        if ok.sum() < 4:
            raise MicrolensCalibrationError(f"{where}: no microimage lattice visible (the bright spots do not lie on a "
                                            f"{mla.pattern} lattice)")
        params = fit_lattice(peaks_st[near][ok], ab[ok], mla.pattern, params, cam.pitch).params
    return params, spacing_px


@dataclass
class _Microimages:
    """The microimages measured on the fitted lattice, and the lattice fitted to them."""
    fit: LatticeFit                   # fitted to the unvignetted ones (``whole``)
    dead: np.ndarray                  # bool: dead pixels found from the lattice's white prediction
    centres: np.ndarray               # (N, 2) sub-pixel (row, col) of every measured microimage
    kinds: np.ndarray                 # their sites' index types (``site_type``)
    flux: np.ndarray                  # their light (``microimage_flux``)
    whole: np.ndarray                 # bool: unvignetted (the fit's microimages)
    left_out: np.ndarray              # (n, 2) sites left out for touching a marked pixel
    counts: dict                      # the report's ``microimages``


def _measure_microimages(img: np.ndarray, cam: PlenopticCamera, params, frames: _WhiteFrames, spacing_px: float,
                         step) -> _Microimages:
    """Steps 3 and 4 of the module doc, twice: every whole microimage's centre to sub-pixel
    accuracy, the lattice fitted to the unvignetted ones, and the dead pixels its white
    prediction finds (their microimages are left out the second time)."""
    from scipy import ndimage
    mla = cam.microlens_array
    bad = frames.bad
    det_off = np.array(cam.detector_offset, float)
    rows, cols = cam.image_shape
    r_mi = microimage_radius(cam) / cam.pitch
    half = np.array([rows, cols]) * cam.pitch / 2
    span = int(np.ceil(np.hypot(*half) / (params[2] * (SQRT3 / 2 if mla.pattern == "hex" else 1)))) + 2
    a, b = np.meshgrid(np.arange(-span, span + 1), np.arange(-span, span + 1), indexing="ij")
    all_ab = np.column_stack([a.ravel(), b.ravel()])
    dead = np.zeros(bad.shape, bool)
    fit = None
    for _ in range(2):
        guess = st_to_pixels(lattice_points(params, all_ab, mla.pattern), cam)
        inside = ((guess[:, 0] >= r_mi + 0.5) & (guess[:, 0] <= rows - 1.5 - r_mi)
                  & (guess[:, 1] >= r_mi + 0.5) & (guess[:, 1] <= cols - 1.5 - r_mi))
        onsensor = ((guess[:, 0] > -0.5) & (guess[:, 0] < rows - 0.5) & (guess[:, 1] > -0.5)
                    & (guess[:, 1] < cols - 0.5))
        sites, g = all_ab[inside], guess[inside]
        marked = bad | dead
        near_bad = ndimage.binary_dilation(marked, iterations=max(1, int(math.ceil(0.5 * spacing_px)))) \
            if marked.any() else marked
        touched = near_bad[np.round(g[:, 0]).astype(int), np.round(g[:, 1]).astype(int)]
        centres = subpixel_centres(img, g[~touched], spacing_px)
        moved = np.linalg.norm(centres - g[~touched], axis=1) > 0.35 * spacing_px
        use_ab, use_rc = sites[~touched][~moved], centres[~moved]
        # vignetted microimages (a lens barrel cuts them: a cat's eye) are not symmetric about
        # their chief ray; the lattice is fitted to the unvignetted ones
        flux = microimage_flux(img, use_rc, spacing_px)
        # per focal-length type: the types' microimages differ in size, so in their light in the window
        kinds = site_type(mla.pattern, use_ab, len(mla.focal_lengths))
        whole = np.zeros(len(flux), bool)
        for t in np.unique(kinds):
            whole[kinds == t] = flux[kinds == t] >= UNVIGNETTED * float(np.percentile(flux[kinds == t], 95))
        if whole.sum() < max(MIN_MICROIMAGES, MIN_WHOLE * len(flux)):
            whole = np.ones(len(flux), bool)
        fit = fit_lattice(pixels_to_st(use_rc[whole], cam), use_ab[whole], mla.pattern, params, cam.pitch)
        params = fit.params
        # the neighbouring microimages of the lattice fitted so far predict each pixel's white
        trial = _calibrated_camera(cam, params, det_off, mla.distance_from_lens)
        dead = dead_pixels(*white_prediction(frames.white - frames.dark_val, trial, frames.phases)) & ~bad
        step("microimages measured")
    assert fit is not None
    counts = {"sites_on_sensor": int(onsensor.sum()), "cut_by_sensor_edge": int(onsensor.sum() - inside.sum()),
              "touching_marked_pixels": int(touched.sum()), "not_found": int(moved.sum()),
              "outliers": int((~fit.inliers).sum()), "used": int(fit.inliers.sum())}
    counts["vignetted"] = int((~whole).sum())
    return _Microimages(fit, dead, use_rc, kinds, flux, whole, g[touched], counts)


def _types_and_distance(scene: Scene, camera_name: str, cam: PlenopticCamera, img: np.ndarray, frames: _WhiteFrames,
                        found: _Microimages, target, target_distance, spacing_px: float):
    """(the fit with its types right, the types' report, the target's report, the main
    lens–array distance): the types from the white image's microimage sizes; with a target
    image, the distance, and the types where the sizes cannot tell."""
    mla = cam.microlens_array
    fit = found.fit
    n_types = len(mla.focal_lengths)
    types = types_from_white(img, found.centres[found.whole][fit.inliers], fit.ab[fit.inliers], cam, spacing_px,
                             fit.params[3])
    if types["decided"] and types["shift"]:
        fit = shift_types(fit, types["shift"], mla.pattern, n_types)
    distance = mla.distance_from_lens
    target_report = None
    if target is not None:
        target_arr = raw_frame(scene, camera_name, target, "target image")
        target_report = distance_from_target(cam, fit, target_arr - frames.dark_val, frames.white - frames.dark_val,
                                             float(target_distance), frames.bad | found.dead, spacing_px)
        distance = target_report["distance_from_lens"]
        if not types["decided"] and target_report["type_shift"]:
            fit = shift_types(fit, target_report["type_shift"], mla.pattern, n_types)
            types.update(shift=target_report["type_shift"], source="target sharpness")
    return fit, types, target_report, distance


def _calibrated_camera(cam: PlenopticCamera, params, det_off, distance: float) -> PlenopticCamera:
    """``cam`` with the array the lattice ``params`` and main-lens axis ``det_off`` give, at ``distance``."""
    from dataclasses import replace
    mla = cam.microlens_array
    k = (distance + mla.distance_to_detector) / distance
    ts, tt, sp, th = params
    offset = (np.array([ts, tt]) - (k - 1) * np.asarray(det_off, float)) / k
    deg = math.degrees(th)
    pitch = float(sp / k)
    # touching lenslets (pitch = 2 radius) stay touching when the pitch comes out a little smaller
    new = replace(mla, distance_from_lens=float(distance), pitch=pitch, rotation=float(deg),
                  offset=(float(offset[0]), float(offset[1])), radius=min(mla.radius, pitch / 2))
    return replace(cam, microlens_array=new, detector_offset=(float(det_off[0]), float(det_off[1])))


def _with_camera(scene: Scene, cam: PlenopticCamera) -> Scene:
    """A new Scene with camera ``cam.name`` replaced by ``cam`` (validated as a scene file)."""
    from ..scene import schema
    d = scene.to_dict()
    for i, c in enumerate(d["camera"]):
        if c["name"] == cam.name:
            d["camera"][i] = schema.camera_dict(cam, scene.measurements.get(cam.name))
    return Scene.from_dict(d, base_dir=scene.base_dir)


def _axis_from_brightness(flux: np.ndarray, centres_rc: np.ndarray, kinds: np.ndarray, cam) -> dict:
    """The main lens's axis on the sensor from the microimages' brightness ``flux`` (module
    doc): the vertex of ``F = c0 + c1 s + c2 t + c3 (s² + t²)`` fitted to it, relative to each
    focal-length type's (``kinds``) own level."""
    st = pixels_to_st(centres_rc, cam)
    flux = flux.copy()
    for t in np.unique(kinds):
        flux[kinds == t] /= float(np.median(flux[kinds == t]))
    X = np.column_stack([np.ones(len(st)), st[:, 0], st[:, 1], (st ** 2).sum(axis=1)])
    coef, *_ = np.linalg.lstsq(X, flux, rcond=None)
    res = flux - X @ coef
    keep = np.abs(res) < 5 * 1.4826 * np.median(np.abs(res)) + 1e-12
    coef, *_ = np.linalg.lstsq(X[keep], flux[keep], rcond=None)
    res = flux[keep] - X[keep] @ coef
    cov = np.linalg.pinv(X[keep].T @ X[keep]) * float(np.sum(res ** 2)) / max(int(keep.sum()) - 4, 1)
    c0, c1, c2, c3 = coef
    sig3 = float(np.sqrt(cov[3, 3]))
    significance = abs(c3) / sig3 if sig3 > 0 else 0.0
    out = {"observable": bool(significance >= AXIS_SIGNIFICANCE and c3 < 0), "falloff_significance": significance,
           "brightness_spread": float(np.std(flux[keep]) / np.mean(flux[keep]))}
    if out["observable"]:
        axis = -np.array([c1, c2]) / (2 * c3)
        # the vertex's uncertainty, propagated from c1, c2, c3
        J = np.array([[-1 / (2 * c3), 0, c1 / (2 * c3 ** 2)], [0, -1 / (2 * c3), c2 / (2 * c3 ** 2)]])
        sig = np.sqrt(np.diag(J @ cov[1:, 1:] @ J.T))
        out.update(axis_st_mm=[float(axis[0]), float(axis[1])], axis_sigma_mm=[float(sig[0]), float(sig[1])],
                   note="the microimages' brightness falls off about the main lens's axis: detector.offset fitted")
    else:
        out.update(axis_st_mm=[float(-v) for v in cam.detector_offset],
                   note="not observable (the microimages' brightness has no significant falloff): detector.offset "
                        "kept as in the scene; paraxially a main-lens shift is a turn of the camera about its lens "
                        "centre, which calibrate-cameras finds")
    return out


def _lattice_values(cam, fit: LatticeFit, det_off, counts, calibrated=None) -> dict:
    """The report's numbers: lattice, array and distance with their standard errors."""
    mla = cam.microlens_array
    ts, tt, sp, th = fit.params
    sts, stt, ssp, sth = fit.sigma
    dd = mla.distance_to_detector
    new = calibrated.microlens_array if calibrated is not None else mla
    D = new.distance_from_lens
    k = (D + dd) / D
    # the distance the scene's (nominal) pitch would give, and its sensitivities
    ratio = sp / mla.lattice_pitch
    d_nominal = dd / (ratio - 1) if ratio > 1 else float("inf")
    dD_dsp = -dd / mla.lattice_pitch / (ratio - 1) ** 2 if ratio > 1 else float("nan")
    res = fit.residuals_px[fit.inliers]
    out = {
        "camera": cam.name, "pattern": mla.pattern, "microimages": counts,
        "lattice": {"spacing_mm": float(sp), "spacing_sigma_mm": float(ssp), "spacing_px": float(sp / cam.pitch),
                    "rotation_deg": math.degrees(th), "rotation_sigma_deg": math.degrees(sth),
                    "centre_st_mm": [float(ts), float(tt)], "centre_sigma_mm": [float(sts), float(stt)]},
        "residual_px": {"rms": float(np.sqrt(np.mean(res ** 2))) if res.size else None,
                        "max": float(res.max()) if res.size else None,
                        "max_with_outliers": float(fit.residuals_px.max()) if fit.residuals_px.size else None},
        "microlens_array": {"pitch": float(sp / k), "pitch_sigma": float(ssp / k),
                            "rotation": math.degrees(th), "rotation_sigma": math.degrees(sth),
                            "offset": [float(v) for v in new.offset],
                            "offset_sigma_um": [1e3 * float(sts) / k, 1e3 * float(stt) / k],
                            "distance_from_lens": float(D),
                            "nominal": {"pitch": mla.lattice_pitch, "rotation": mla.rotation,
                                        "offset": list(mla.offset), "distance_from_lens": mla.distance_from_lens}},
        "distance_from_spacing": {
            "distance_from_lens_mm": float(d_nominal), "sigma_mm": float(abs(dD_dsp) * ssp),
            "per_1e-4_pitch_error_mm": float(abs(dD_dsp) * sp * 1e-4),
            "note": "the main lens-array distance the scene's lenslet pitch would give; it is only as good as that "
                    "pitch (dD/D = -k/(k-1) dp/p)"},
        "detector_offset": [float(v) for v in det_off],
    }
    return out


# -- writing --------------------------------------------------------------------------------------

def white_family(out: Path, scene: Scene) -> set[str]:
    """Every file a ``calibrate`` set written to ``out`` may hold (``output_files.scene_family``)."""
    names = [c.name for c in scene.cameras]
    return scene_family(Path(out), ["report.json"] + [f"{n}_weights.exr" for n in names]
                        + [f"{n}_white.png" for n in names])


def write_white_calibration(cal: WhiteCalibration, scene_path, out, outset=None) -> dict:
    """``WhiteCalibration.write``: the files staged in ``outset`` (an opened
    ``output_files.open_calibration_output``; default: opened here) and committed as one set."""
    from ..files.io import write_image, write_json
    from ..scene.scene import dumps_toml
    out, scene_path = check_output_scene(out, scene_path, MicrolensCalibrationError), Path(scene_path)
    if outset is None:
        with open_calibration_output(out, white_family(out, cal.scene), MicrolensCalibrationError) as own:
            return write_white_calibration(cal, scene_path, out, own)
    folder = report_folder(out)
    names = {"weights": f"{cal.camera}_weights.exr", "report": "report.json", "picture": f"{cal.camera}_white.png"}
    written = {"scene": out} | {k: folder / v for k, v in names.items()}
    d = rebased(cal.scene.to_dict(), cal.scene.base_dir, out.parent)
    for c in d["camera"]:
        if c["name"] == cal.camera:
            m = c.setdefault("measurement", {})
            m["weights"] = str(Path(folder.name) / names["weights"])
            if cal.dark_level is not None:
                m["dark_level"] = cal.dark_level
                m.pop("dark", None)
            for key, src in (("white", cal.white_source), ("dark", cal.dark_source)):
                if src and src != "<array>" and not src.startswith("level "):
                    p = Path(src)
                    p = p if p.is_absolute() else (cal.scene.base_dir / p)
                    m[key] = os.path.relpath(p.resolve(), out.parent.resolve())
                    if key == "dark":
                        m.pop("dark_level", None)
    Scene.from_dict(d, base_dir=out.parent)          # what is written reads back
    report = cal.report()
    report["scene"] = {"input": str(scene_path), "output": str(out)}
    report["files"] = {k: str(v) for k, v in written.items()}
    text = dumps_toml(d)
    rel = f"{folder.name}/"
    outset.write(rel + names["weights"], lambda p: write_image(p, cal.weights))
    outset.write(rel + names["report"], lambda p: write_json(p, json.loads(json.dumps(report, default=float))))
    picture = cal.picture()[:, :, ::-1]
    outset.write(rel + names["picture"], lambda p: write_png(p, picture))
    outset.write(out.name, lambda p: p.write_text(text))
    outset.commit()
    return written
