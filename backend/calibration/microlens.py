"""Calibration of a plenoptic camera's microlens array from a white image (README, "Using a
real plenoptic camera").

A white image (a uniform diffuser filling the main lens) shows one bright microimage
behind every lenslet.  Its centre is where the lenslet's chief ray through the main-lens
centre lands, so the microimage centres form the lenslet lattice magnified by
``k = (D_μm + D_μd) / D_μm`` about the main lens's axis (README "Microlens arrays").  In the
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
from ..scene.scene import Measurement, Scene, SceneError

#: the main lens's axis is taken from the microimages' brightness only when the fitted
#: falloff's curvature is this many standard errors from zero
AXIS_SIGNIFICANCE = 8.0
#: at least this many microimages must be found, and this fraction of them on the lattice
MIN_MICROIMAGES = 20
MIN_ON_LATTICE = 0.6
#: the lattice's angular order (|mean exp(i·order·φ)| of the neighbour directions) below
#: which no lattice is visible
MIN_ORDER = 0.5
SQRT3 = math.sqrt(3.0)


class MicrolensCalibrationError(SceneError):
    """A white (or target) image that cannot calibrate the array; the message says why."""


# -- the lattice ------------------------------------------------------------------------------

def lattice_basis(pattern: str) -> np.ndarray:
    """(2, 2): the unit lattice's vectors of indices a and b as columns (README "Microlens arrays")."""
    return np.array([[1.0, 0.5], [0.0, SQRT3 / 2]]) if pattern == "hex" else np.eye(2)


def site_type(pattern: str, ab: np.ndarray, n: int) -> np.ndarray:
    """The focal-length index of lattice sites ``ab`` (N, 2)."""
    ab = np.asarray(ab)
    return ((ab[:, 0] - ab[:, 1]) if pattern == "hex" else (ab[:, 0] + ab[:, 1])) % n


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def lattice_points(params, ab: np.ndarray, pattern: str) -> np.ndarray:
    """(N, 2) (s, t) of lattice sites ``ab`` for ``params = (T_s, T_t, spacing, rotation rad)``."""
    ts, tt, sp, th = params
    return np.array([ts, tt]) + sp * (_rot(th) @ lattice_basis(pattern) @ np.asarray(ab, float).T).T


def pixels_to_st(rc: np.ndarray, cam) -> np.ndarray:
    """Upright (row, col) pixel positions → detector (s, t) mm from the sensor's centre (README "Images")."""
    rows, cols = cam.image_shape
    rc = np.asarray(rc, float)
    return np.column_stack([((cols - 1) / 2 - rc[:, 1]) * cam.pitch, (rc[:, 0] - (rows - 1) / 2) * cam.pitch])


def st_to_pixels(st: np.ndarray, cam) -> np.ndarray:
    rows, cols = cam.image_shape
    st = np.asarray(st, float)
    return np.column_stack([(rows - 1) / 2 + st[:, 1] / cam.pitch, (cols - 1) / 2 - st[:, 0] / cam.pitch])


def magnification(cam: PlenopticCamera) -> float:
    """``k = (D_μm + D_μd) / D_μm``: lenslet centres to microimage centres."""
    m = cam.microlens_array
    return (m.distance_from_lens + m.distance_to_detector) / m.distance_from_lens


def microimage_radius(cam: PlenopticCamera) -> float:
    """Radius (mm) of the largest microimage: the lenslet disk's image blurred by the main lens's."""
    m = cam.microlens_array
    dm, dd = m.distance_from_lens, m.distance_to_detector
    return max(m.radius * abs(1 + dd / dm - dd / f) for f in m.focal_lengths) + cam.lens_radius * dd / dm


# -- finding microimages ------------------------------------------------------------------------

def find_peaks(image: np.ndarray, spacing_px: float) -> np.ndarray:
    """(N, 2) integer (row, col) of the local maxima of ``image`` smoothed at a quarter of the
    microimage spacing: one per bright microimage."""
    from scipy import ndimage
    smooth = ndimage.gaussian_filter(image, max(0.2 * spacing_px, 0.7))
    size = max(3, int(round(0.7 * spacing_px)) | 1)
    peak = (smooth == ndimage.maximum_filter(smooth, size=size))
    low = ndimage.minimum_filter(smooth, size=int(round(1.5 * spacing_px)) | 1)
    contrast = smooth - low
    strong = contrast > 0.25 * float(np.percentile(contrast[peak], 90)) if peak.any() else peak
    edge = 1
    peak[:edge], peak[-edge:], peak[:, :edge], peak[:, -edge:] = False, False, False, False
    return np.argwhere(peak & strong)


def rough_lattice(points: np.ndarray, pattern: str, spacing: float, rotation: float):
    """(spacing, rotation rad, order, fraction on the lattice) from the neighbour vectors of
    ``points`` (N, 2) (s, t), near the nominal ``spacing`` and nearest the nominal
    ``rotation`` (the lattice's symmetry leaves it defined modulo 60° or 90°)."""
    from scipy.spatial import cKDTree
    order = 6 if pattern == "hex" else 4
    dist, idx = cKDTree(points).query(points, k=min(len(points), order + 1))
    vec = points[idx[:, 1:]] - points[:, None, :]
    length = dist[:, 1:]
    near = (length > 0.6 * spacing) & (length < 1.4 * spacing)
    if near.sum() < order:
        return None
    phi = np.arctan2(vec[..., 1][near], vec[..., 0][near])
    z = np.mean(np.exp(1j * order * phi))
    base = float(np.angle(z)) / order
    period = 2 * math.pi / order
    rot = base + period * round((rotation - base) / period)
    on = float(np.mean(near.sum(axis=1) >= 2))
    return float(np.median(length[near])), rot, float(abs(z)), on


def index_sites(points: np.ndarray, params, pattern: str) -> tuple[np.ndarray, np.ndarray]:
    """Nearest lattice indices (N, 2) of ``points`` and their distance from the site, in spacings."""
    ts, tt, sp, th = params
    inv = np.linalg.inv(sp * _rot(th) @ lattice_basis(pattern))
    u = (inv @ (np.asarray(points) - np.array([ts, tt])).T).T
    ab = np.round(u).astype(np.int64)
    miss = np.linalg.norm((lattice_basis(pattern) @ (u - ab).T).T, axis=1)
    return ab, miss


def windows(shape, centres_rc: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2h+1, 2h+1) row and column indices of the pixels within ``half`` of each centre's
    nearest pixel, clipped to the image: ``img[r, q]`` are the microimages' patches."""
    rows, cols = shape
    dr, dc = np.mgrid[-half:half + 1, -half:half + 1]
    base = np.round(centres_rc).astype(np.int64)
    return (np.clip(base[:, 0, None, None] + dr[None], 0, rows - 1),
            np.clip(base[:, 1, None, None] + dc[None], 0, cols - 1))


def subpixel_centres(image: np.ndarray, guess_rc: np.ndarray, spacing_px: float, iterations: int = 12):
    """(N, 2) float (row, col): each microimage's centre, by a centroid weighted with a
    Gaussian (σ = a quarter of the spacing) re-centred on the result until it stays (the
    centre of a symmetric spot, whatever the pixel phase)."""
    h = int(math.ceil(0.65 * spacing_px))
    sig2 = (0.25 * spacing_px) ** 2
    c = np.array(guess_rc, float)
    for _ in range(iterations):
        r, q = windows(image.shape, c, h)
        v = image[r, q]
        yr, yc = r - c[:, 0, None, None], q - c[:, 1, None, None]
        g = v * np.exp(-(yr ** 2 + yc ** 2) / (2 * sig2))
        total = g.sum(axis=(1, 2))
        total = np.where(total > 0, total, 1.0)
        step = np.column_stack([(g * yr).sum(axis=(1, 2)), (g * yc).sum(axis=(1, 2))]) / total[:, None]
        c = c + step
        if np.max(np.abs(step)) < 1e-5:
            break
    return c


@dataclass
class LatticeFit:
    """The microimage lattice on the sensor: ``params = (T_s, T_t, spacing, rotation)`` (mm,
    mm, mm, rad), their covariance, the sites used and the residuals (px)."""
    pattern: str
    params: np.ndarray
    cov: np.ndarray
    ab: np.ndarray
    residuals_px: np.ndarray          # (N,) distance of each used centre from its fitted site
    inliers: np.ndarray               # bool (N,)

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov))


def fit_lattice(points: np.ndarray, ab: np.ndarray, pattern: str, x0, pitch_px: float) -> LatticeFit:
    """Least squares (soft-L1 loss) of ``lattice_points`` to ``points`` (N, 2 (s, t) mm)."""
    from scipy.optimize import least_squares
    points, ab = np.asarray(points, float), np.asarray(ab)
    if len(points) < MIN_MICROIMAGES:
        raise MicrolensCalibrationError(f"only {len(points)} usable microimages; at least {MIN_MICROIMAGES} needed")

    def resid(p):
        return (lattice_points(p, ab, pattern) - points).ravel()

    r0 = resid(np.asarray(x0, float))
    scale = max(1.4826 * float(np.median(np.abs(r0))), 1e-6)
    sol = least_squares(resid, np.asarray(x0, float), loss="soft_l1", f_scale=2 * scale, x_scale="jac")
    res = sol.fun.reshape(-1, 2)
    dist = np.linalg.norm(res, axis=1)
    spread = 1.4826 * float(np.median(np.abs(sol.fun)))
    inliers = dist < max(6 * spread, 1e-9)
    # covariance of the least-squares solution from the inliers (robust scale of the residuals)
    J = sol.jac.reshape(-1, 2, 4)[inliers].reshape(-1, 4)
    dof = max(2 * int(inliers.sum()) - 4, 1)
    s2 = float(np.sum(res[inliers] ** 2)) / dof
    cov = np.linalg.pinv(J.T @ J) * s2
    return LatticeFit(pattern, sol.x, cov, ab, dist / pitch_px, inliers)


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
    step("white image read")

    # -- 1. a rough lattice from the local maxima
    k = magnification(cam)
    mla = cam.microlens_array
    nominal_spacing = k * mla.lattice_pitch
    spacing_px = nominal_spacing / cam.pitch
    img = np.where(bad, np.median(level), level)
    peaks = find_peaks(img, spacing_px)
    where = f"camera {camera_name!r}: white image {_source(white) or '<array>'}"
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
    step("lattice found")

    # -- 2. every whole microimage, to sub-pixel accuracy; 3. the lattice; 4. dead pixels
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
        from scipy import ndimage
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
        dead = dead_pixels(*white_prediction(white_arr - dark_val, trial, phases)) & ~bad
        step("microimages measured")
    assert fit is not None
    removed["dead"] = int(dead.sum())
    counts = {"sites_on_sensor": int(onsensor.sum()), "cut_by_sensor_edge": int(onsensor.sum() - inside.sum()),
              "touching_marked_pixels": int(touched.sum()), "not_found": int(moved.sum()),
              "outliers": int((~fit.inliers).sum()), "used": int(fit.inliers.sum())}

    counts["vignetted"] = int((~whole).sum())
    # -- the main lens's axis from the microimages' brightness
    axis = _axis_from_brightness(flux, use_rc, kinds, cam)
    if axis["observable"]:
        det_off = -np.array(axis["axis_st_mm"])
    step("main lens axis")

    # -- which sites carry which focal length: the microimages' sizes in the white image
    n_types = len(mla.focal_lengths)
    types = _types_from_white(img, use_rc[whole][fit.inliers], fit.ab[fit.inliers], cam, spacing_px, fit.params[3])
    if types["decided"] and types["shift"]:
        fit = _shift_types(fit, types["shift"], mla.pattern, n_types)
    # -- the distance and pitch (and with a target, the types where the sizes cannot tell)
    distance = mla.distance_from_lens
    target_report = None
    if target is not None:
        target_arr = raw_frame(scene, camera_name, target, "target image")
        target_report = _target_calibration(cam, fit, target_arr - dark_val, white_arr - dark_val,
                                            float(target_distance), bad | dead, spacing_px)
        distance = target_report["distance_from_lens"]
        if not types["decided"] and target_report["type_shift"]:
            fit = _shift_types(fit, target_report["type_shift"], mla.pattern, n_types)
            types.update(shift=target_report["type_shift"], source="target sharpness")
    step("target")
    calibrated = _calibrated_camera(cam, fit.params, det_off, distance)
    values = _lattice_values(cam, fit, det_off, counts, calibrated)
    values["main_lens_axis"] = axis
    values["focal_length_types"] = types
    values["target"] = target_report
    # the weights: the white image relative to its level, 0 where a rule removed the pixel
    weights = np.clip(level, 0, 1).astype(np.float32)
    weights[bad | dead] = 0
    new_scene = _with_camera(scene, calibrated)
    step("done")
    return WhiteCalibration(new_scene, camera_name, use_rc[whole][fit.inliers], weights, level, values, removed,
                            _source(white), _source(dark), dark_arr if isinstance(dark_arr, float) else None,
                            g[touched], use_rc[~whole])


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


#: a microimage whose light is at least this fraction of the brightest ones' is unvignetted
UNVIGNETTED = 0.97
#: ... and at least this fraction of the microimages must be, else all are fitted
MIN_WHOLE = 0.05


def microimage_flux(img: np.ndarray, centres_rc: np.ndarray, spacing_px: float) -> np.ndarray:
    """Each microimage's light: the mean of ``img`` about its centre weighted by a Gaussian of
    0.35 spacings (a smooth window: a hard-edged one would count more or fewer pixels as the
    centre moves between them)."""
    r, q = windows(img.shape, centres_rc, int(math.ceil(0.9 * spacing_px)))
    dist2 = (r - centres_rc[:, 0, None, None]) ** 2 + (q - centres_rc[:, 1, None, None]) ** 2
    g = np.exp(-dist2 / (2 * (0.35 * spacing_px) ** 2))
    return (img[r, q] * g).sum(axis=(1, 2)) / g.sum(axis=(1, 2))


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


# -- the target image: distance and focal-length types -------------------------------------------

#: the ratio of a point's shift between neighbouring microimages to their lenslets' spacing is
#: searched this far either side of its nominal value, in this many steps
TARGET_SEARCH, TARGET_STEPS = 0.3, 41
#: a microimage's core, where its white image is bright enough to divide by (a fraction of the spacing)
CORE = 0.3


def _neighbour_pairs(ab: np.ndarray, pattern: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, n): index pairs of neighbouring sites in ``ab`` (each pair once) and their index step."""
    steps = [(1, 0), (0, 1), (-1, 1)] if pattern == "hex" else [(1, 0), (0, 1)]
    where = {tuple(v): i for i, v in enumerate(ab.tolist())}
    I, J, N = [], [], []
    for i, (a, b) in enumerate(ab.tolist()):
        for da, db in steps:
            j = where.get((a + da, b + db))
            if j is not None:
                I.append(i)
                J.append(j)
                N.append((da, db))
    return np.array(I, int), np.array(J, int), np.array(N, float).reshape(-1, 2)


def _target_calibration(cam, fit: LatticeFit, target: np.ndarray, white: np.ndarray, z: float,
                        bad: np.ndarray, spacing_px: float) -> dict:
    """Main lens–array distance and the focal-length types from the image of a textured plane
    ``z`` mm in front of the main lens (module doc); ``white``: the dark-subtracted white image."""
    mla = cam.microlens_array
    f, dd = cam.focal_length, mla.distance_to_detector
    v = f * z / (z - f)                               # the plane's image behind the main lens
    sp, th = fit.params[2], fit.params[3]
    use = fit.inliers
    ab = fit.ab[use]
    centres = st_to_pixels(lattice_points(fit.params, ab, fit.pattern), cam)
    lit = white > 0.3 * float(np.percentile(white, 95))
    q = np.where(lit & ~bad, target / np.where(lit, white, 1.0), np.nan)
    # the core pixels of every microimage, as offsets from its centre's pixel
    h = int(math.ceil(CORE * spacing_px))
    dr, dc = (x.ravel() for x in np.mgrid[-h:h + 1, -h:h + 1])
    base = np.round(centres).astype(int)
    pr, pc = base[:, 0, None] + dr[None], base[:, 1, None] + dc[None]
    rows, cols = q.shape
    on = (pr >= 0) & (pr < rows) & (pc >= 0) & (pc < cols)
    pr, pc = np.clip(pr, 0, rows - 1), np.clip(pc, 0, cols - 1)
    core = on & (((pr - centres[:, 0, None]) ** 2 + (pc - centres[:, 1, None]) ** 2) <= (CORE * spacing_px) ** 2)
    I, J, N = _neighbour_pairs(ab, fit.pattern)
    if len(I) < MIN_MICROIMAGES:
        raise MicrolensCalibrationError(f"camera {cam.name!r}: target image: too few neighbouring microimages "
                                        f"({len(I)} pairs) to compare")
    step_st = sp * (_rot(th) @ lattice_basis(fit.pattern) @ N.T).T          # microimage spacing, (s, t) mm
    step_px = np.column_stack([step_st[:, 1], -step_st[:, 0]]) / cam.pitch    # as (row, col)
    # each pair is compared on a pixel grid about the midpoint of its two centres, both sides
    # interpolated alike (half the shift each way), so interpolation blurs both the same
    mid = (centres[I] + centres[J]) / 2
    u = np.column_stack([dr, dc]).astype(float)
    radius2 = (CORE * spacing_px) ** 2
    from scipy import ndimage
    valid = np.isfinite(q)
    # cubic-spline interpolation (bilinear blurs by how far between pixels a point falls, which
    # differs between the two sides of a pair and pulls the shift); unlit pixels are invalid
    coeffs = ndimage.spline_filter(np.where(valid, q, float(np.nanmedian(q))), order=3)
    invalid = ndimage.binary_dilation(~valid)

    def sample(p):
        vals = ndimage.map_coordinates(coeffs, [p[..., 0].ravel(), p[..., 1].ravel()], order=3,
                                       prefilter=False, mode="nearest").reshape(p.shape[:-1])
        r = np.clip(np.round(p[..., 0]).astype(int), 0, q.shape[0] - 1)
        c = np.clip(np.round(p[..., 1]).astype(int), 0, q.shape[1] - 1)
        return np.where(invalid[r, c], np.nan, vals)

    def cost(ratio: float, sel=slice(None)) -> float:
        # a point seen at P in microimage i is seen at P + ratio · (lenslet spacing) in microimage j
        shift = ratio * step_px[sel] / magnification(cam)
        pi = mid[sel, None, :] + u[None] - shift[:, None, :] / 2
        pj = mid[sel, None, :] + u[None] + shift[:, None, :] / 2
        ok = ((((pi - centres[I[sel], None, :]) ** 2).sum(-1) <= radius2)
              & (((pj - centres[J[sel], None, :]) ** 2).sum(-1) <= radius2))
        vi, vj = sample(pi), sample(pj)
        ok &= np.isfinite(vi) & np.isfinite(vj)
        if ok.sum() < 50:
            return np.inf
        return float(np.mean((vi - vj)[ok] ** 2) / np.var(np.concatenate([vi[ok], vj[ok]])))

    a_nom = v - mla.distance_from_lens
    r_nom = 1 - dd / a_nom
    ratios = r_nom + np.linspace(-TARGET_SEARCH, TARGET_SEARCH, TARGET_STEPS)
    costs = np.array([cost(r, slice(None, None, 4)) for r in ratios])       # coarse: a quarter of the pairs
    best = int(np.nanargmin(costs))
    if not np.isfinite(costs[best]) or best in (0, len(ratios) - 1) or costs[best] > 0.8 * float(np.median(costs)):
        raise MicrolensCalibrationError(
            f"camera {cam.name!r}: target image: neighbouring microimages do not agree at any shift (best "
            f"{costs[best]:.3g} of the median {float(np.median(costs)):.3g}): check that it shows a textured plane "
            f"{z:g} mm in front of the lens, in the microimages' depth of field")
    fine = ratios[best] + np.linspace(-1.5, 1.5, 13) * (ratios[1] - ratios[0])

    def refined(sel) -> tuple[float, float]:
        """(ratio, its cost): a parabola through a finer scan about the minimum, over pairs ``sel``."""
        fcost = np.array([cost(r, sel) for r in fine])
        m = int(np.argmin(fcost))
        near = slice(max(m - 4, 0), min(m + 5, len(fine)))
        c2, c1, _ = np.polyfit(fine[near], fcost[near], 2)
        return (float(-c1 / (2 * c2)) if c2 > 0 else float(fine[m])), float(fcost[m])

    ratio, best_cost = refined(slice(None))
    # the two halves of the pairs apart give the ratio's standard error (half their difference)
    halves = [refined(slice(h, None, 2))[0] for h in (0, 1)]
    ratio_se = abs(halves[0] - halves[1]) / 2
    # the shift was in lenslet spacings σ/k at the nominal k; at the distance found k is a little other
    a = dd / (1 - ratio)
    k_new = (v - a + dd) / (v - a)
    ratio *= k_new / magnification(cam)
    a = dd / (1 - ratio)
    distance = v - a
    distance_se = dd / (1 - ratio) ** 2 * ratio_se                        # |dD/dratio| × its error
    sharp = _type_sharpness(q, core, pr, pc, ab, fit.pattern, len(mla.focal_lengths))
    blur = [abs(1 - dd * (1 / fl + 1 / a)) for fl in mla.focal_lengths]
    shift, agree = _best_type_shift(-sharp, blur)
    return {"target_distance_mm": z, "image_distance_mm": float(v), "disparity_ratio": ratio,
            "distance_from_lens": float(distance), "distance_sigma_mm": float(distance_se),
            "intermediate_image_behind_array_mm": float(a),
            "nominal_distance_from_lens": mla.distance_from_lens,
            "sharpness_by_index_type": [float(x) for x in sharp], "predicted_blur_by_focal_length": blur,
            "type_shift": shift, "types_ranked_as_predicted": agree,
            "cost_min": best_cost, "cost_median": float(np.median(costs))}


def _type_sharpness(q, core, pr, pc, ab, pattern: str, n: int) -> np.ndarray:
    """Mean sharpness (squared Laplacian over variance, in each microimage's core) by the
    sites' index type ``site_type``."""
    from scipy import ndimage
    filled = np.where(np.isfinite(q), q, np.nanmedian(q))
    lap = ndimage.laplace(ndimage.gaussian_filter(filled, 0.5))
    L = np.where(core, lap[pr, pc], np.nan)
    V = np.where(core, filled[pr, pc], np.nan)
    per = np.nanmean(L ** 2, axis=1) / np.maximum(np.nanvar(V, axis=1), 1e-30)
    types = site_type(pattern, ab, n)
    return np.array([float(np.nanmedian(per[types == t])) if (types == t).any() else np.nan for t in range(n)])


def _best_type_shift(measured, predicted) -> tuple[int | None, bool]:
    """The cyclic shift ``c`` (index type ``t`` is focal length ``(t + c) mod n``) for which the
    ``predicted`` values by focal length rank the index types as their ``measured`` values do
    (and whether the ranks agree exactly); None for one focal length."""
    n = len(predicted)
    if n < 2:
        return None, True
    order = np.argsort(np.argsort(np.asarray(measured)))
    best, score = 0, None
    for c in range(n):
        pred = np.argsort(np.argsort([predicted[(t + c) % n] for t in range(n)]))
        d = float(np.sum((order - pred) ** 2))
        if score is None or d < score:
            best, score = c, d
    return best, score == 0


def type_sizes(img: np.ndarray, centres_rc: np.ndarray, ab: np.ndarray, pattern: str, n: int,
               spacing_px: float, rotation: float) -> tuple[np.ndarray, np.ndarray]:
    """The white image's microimages' rim brightness by index type (median, and its standard
    error): a lenslet of focal length ``f`` images its disk ``r |1 + D_μd/D_μm - D_μd/f|`` wide,
    so the types' microimages reach out differently.  Measured as the mean at 0.38–0.56
    spacings from the centre, in the directions between neighbours (where no neighbour's light
    reaches), over the mean within 0.25 spacings."""
    r, q = windows(img.shape, centres_rc, int(math.ceil(0.6 * spacing_px)))
    yr, yc = r - centres_rc[:, 0, None, None], q - centres_rc[:, 1, None, None]
    dist = np.hypot(yr, yc) / spacing_px
    period = math.pi / 3 if pattern == "hex" else math.pi / 2
    phi = np.mod(np.arctan2(yr, -yc) - rotation, period)            # (s, t) = (-col, row) directions
    gap = np.abs(phi - period / 2) < 0.2 * period
    rim = gap & (dist >= 0.38) & (dist <= 0.56)
    core = dist <= 0.25
    v = img[r, q]
    ratio = (v * rim).sum(axis=(1, 2)) / np.maximum(rim.sum(axis=(1, 2)), 1)
    ratio = ratio / np.maximum((v * core).sum(axis=(1, 2)) / np.maximum(core.sum(axis=(1, 2)), 1), 1e-30)
    types = site_type(pattern, ab, n)
    med = np.array([float(np.median(ratio[types == t])) if (types == t).any() else np.nan for t in range(n)])
    # standard error of each median (1.2533 σ/√N for a normal spread, σ from the MAD)
    se = np.array([1.2533 * 1.4826 * float(np.median(np.abs(ratio[types == t] - med[t])))
                   / math.sqrt(max(int((types == t).sum()), 1)) for t in range(n)])
    return med, se


#: the focal-length types are told apart by their microimages' sizes when their predicted
#: radii differ by at least this fraction
MIN_SIZE_CONTRAST = 0.02
SIZE_SIGMAS = 5.0


def _types_from_white(img, centres_rc, ab, cam, spacing_px, rotation) -> dict:
    """The cyclic type shift from the white image's microimage sizes (``type_sizes``) against
    each focal length's predicted microimage radius."""
    mla = cam.microlens_array
    dm, dd = mla.distance_from_lens, mla.distance_to_detector
    n = len(mla.focal_lengths)
    radius = [mla.radius * abs(1 + dd / dm - dd / f) + cam.lens_radius * dd / dm for f in mla.focal_lengths]
    out: dict = {"predicted_radius_mm_by_focal_length": radius, "shift": 0, "decided": False,
                 "source": "white image sizes"}
    if n < 2:
        out.update(decided=True, note="one focal length")
        return out
    sizes, se = type_sizes(img, centres_rc, ab, mla.pattern, n, spacing_px, rotation)
    gaps = np.diff(np.sort(radius)) / np.mean(radius)
    order = np.argsort(sizes)
    # the measured sizes must be told apart: consecutive ones SIZE_SIGMAS standard errors apart
    apart = bool(np.all(np.diff(sizes[order]) > SIZE_SIGMAS * np.hypot(se[order][1:], se[order][:-1])))
    shift, agree = _best_type_shift(sizes, radius)
    out.update(rim_brightness_by_index_type=[float(v) for v in sizes], rim_brightness_se=[float(v) for v in se],
               sizes_distinct=apart, ranked_as_predicted=bool(agree))
    if shift is not None and gaps.min() >= MIN_SIZE_CONTRAST and apart and agree:
        out.update(shift=int(shift), decided=True)
    else:
        out["note"] = "the types' microimages are too alike in size; a target image decides"
    return out


def _shift_types(fit: LatticeFit, shift: int, pattern: str, n: int) -> LatticeFit:
    """``fit`` with its index origin moved by the smallest lattice step ``m`` that makes index
    type ``t`` the focal length ``(t + shift) mod n`` (``site_type`` of the new indices)."""
    from dataclasses import replace
    if shift % n == 0:
        return fit
    ts, tt, sp, th = fit.params
    cands = [(ma, mb) for ma in range(-n, n + 1) for mb in range(-n, n + 1)
             if ((ma - mb) if pattern == "hex" else (ma + mb)) % n == (-shift) % n]
    step = lambda m: sp * (_rot(th) @ lattice_basis(pattern) @ np.asarray(m, float))      # noqa: E731
    m = min(cands, key=lambda m: float(np.linalg.norm(step(m))))        # the smallest move
    params = fit.params.copy()
    params[:2] += step(m)
    return replace(fit, params=params, ab=fit.ab - np.asarray(m))


# -- writing --------------------------------------------------------------------------------------

def white_family(out: Path, scene: Scene) -> set[str]:
    """Every file a ``calibrate`` set written to ``out`` may hold (``calibration.scene_family``)."""
    from .poses import scene_family
    names = [c.name for c in scene.cameras]
    return scene_family(Path(out), ["report.json"] + [f"{n}_weights.exr" for n in names]
                        + [f"{n}_white.png" for n in names])


def write_white_calibration(cal: WhiteCalibration, scene_path, out, outset=None) -> dict:
    """``WhiteCalibration.write``: the files staged in ``outset`` (an opened
    ``calibration.open_calibration_output``; default: opened here) and committed as one set."""
    from ..files.io import write_image, write_json
    from ..scene.scene import dumps_toml
    from .poses import _rebased, _write_png, check_output_scene, open_calibration_output, report_folder
    out, scene_path = check_output_scene(out, scene_path, MicrolensCalibrationError), Path(scene_path)
    if outset is None:
        with open_calibration_output(out, white_family(out, cal.scene), MicrolensCalibrationError) as own:
            return write_white_calibration(cal, scene_path, out, own)
    folder = report_folder(out)
    names = {"weights": f"{cal.camera}_weights.exr", "report": "report.json", "picture": f"{cal.camera}_white.png"}
    written = {"scene": out} | {k: folder / v for k, v in names.items()}
    d = _rebased(cal.scene.to_dict(), cal.scene.base_dir, out.parent)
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
    outset.write(rel + names["picture"], lambda p: _write_png(p, picture))
    outset.write(out.name, lambda p: p.write_text(text))
    outset.commit()
    return written
