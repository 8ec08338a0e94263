"""Camera poses (and intrinsics) from images of a calibration target, with OpenCV
(README, "Calibrating the cameras").

The paraxial single-lens camera is a pinhole for the chief ray through the lens centre
(in focus or not: a defocused point's blur disk is centred on it), so in OpenCV's frame
(x right, y down, z forward) its matrix is ``K = [[D/p, 0, c_x], [0, D/p, c_y], [0, 0, 1]]``
with ``D`` the detector distance, ``p`` the pixel pitch and the principal point
``c_x = (cols - 1)/2 + offset_s/p``, ``c_y = (rows - 1)/2 - offset_t/p`` (README "Images":
columns run along -s, rows along +t, the lens inverts; ``detector.offset`` shifts the
detector in its own plane).  OpenCV's pixel centres are integers, as the upright image's.

One pose of the board seen by every camera gives each camera's pose in the world frame the
target file fixes (``solvePnP``); with ``intrinsics`` more poses give ``D``, the offset and
the radial distortion (``calibrateCamera``), the distortion only reported (the model has
none; ``undistort`` writes corrected images).  A plenoptic camera has no pinhole ``K``: its
corners are found in a refocused image of the board's nominal plane (the model's adjoint of
the target image on a one-voxel slab, over the slab's sensitivity), and the in-plane shift
and rotation that carry them onto the board give its pose (its distance along the axis, which
refocusing measures poorly, stays nominal).  OpenCV is imported only here.

Every calibrated pose is checked for plausibility (``check_plausible``: in front of the
board, within ``MAX_MOVE_FRACTION`` and ``MAX_TURN_DEG`` of the nominal pose, still seeing
the volume) and carries its standard deviations (``pose_uncertainty``).
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..model.cameras import Camera, PlenopticCamera, SingleLensCamera
from ..model.rotation import look_at_rotation
from ..scene.schema import SceneError
from .target import MIN_CORNERS, Target, TargetError, load_target

if TYPE_CHECKING:
    from ..model.volume import VolumeGrid
    from ..scene.scene import Scene

__all__ = ["CalibrationError", "Detection", "CameraCalibration", "Calibration", "camera_matrix",
           "intrinsics_from_matrix", "world_to_opencv", "pose_from_opencv", "project", "detect_corners",
           "calibrate_cameras", "refocus", "Refocus", "write_calibration", "load_target", "perturbed_pose",
           "TargetError", "check_target_in_view", "check_plausible", "pose_uncertainty", "check_output_scene",
           "open_calibration_output", "calibration_family"]


class CalibrationError(SceneError):
    """A calibration that cannot be made (a board not found, too few corners, a wrong image
    size): one line naming the camera and the file."""


def _cv2():
    try:
        import cv2
    except ImportError:
        raise CalibrationError("camera calibration needs OpenCV: pip install 'opencv-python-headless>=4.8'") \
            from None
    return cv2


# -- the camera model in OpenCV's terms ------------------------------------------------------

def camera_matrix(cam: SingleLensCamera) -> np.ndarray:
    """OpenCV's ``K`` of a single-lens camera (module docstring)."""
    cols, rows = cam.pixels
    f = cam.detector_distance / cam.pitch
    ds, dt = cam.detector_offset
    return np.array([[f, 0.0, (cols - 1) / 2 + ds / cam.pitch],
                     [0.0, f, (rows - 1) / 2 - dt / cam.pitch],
                     [0.0, 0.0, 1.0]])


def intrinsics_from_matrix(K: np.ndarray, cam: SingleLensCamera) -> dict:
    """``detector_distance`` and ``detector_offset`` of ``K`` (square pixels: ``f`` the mean of
    ``f_x`` and ``f_y``)."""
    cols, rows = cam.pixels
    p = cam.pitch
    f = 0.5 * (K[0, 0] + K[1, 1])
    return {"detector_distance": float(f * p),
            "detector_offset": (float((K[0, 2] - (cols - 1) / 2) * p), float(-(K[1, 2] - (rows - 1) / 2) * p))}


def world_to_opencv(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with ``X_cv = R X_world + t``: OpenCV's x = camera right, y = -camera up,
    z = forward (README "Camera frame")."""
    Rc = look_at_rotation(cam.position, cam.look_at, cam.up)       # columns: right, up, back
    R = np.vstack([Rc[:, 0], -Rc[:, 1], -Rc[:, 2]])
    return R, -R @ np.asarray(cam.position, float)


def pose_from_opencv(R: np.ndarray, t: np.ndarray, nominal: Camera) -> dict:
    """``position``, ``look_at``, ``up`` of the pose ``X_cv = R X + t``; ``look_at`` is the
    point of the new axis nearest the nominal ``look_at`` (the scene's aim stays meaningful)."""
    R = np.asarray(R, float)
    pos = -R.T @ np.asarray(t, float).ravel()
    fwd, up = R[2], -R[1]
    dist = float((np.asarray(nominal.look_at, float) - pos) @ fwd)
    if not dist > 0:
        dist = float(np.linalg.norm(np.subtract(nominal.look_at, nominal.position)))
    return {"position": _rounded(pos), "look_at": _rounded(pos + dist * fwd), "up": _rounded(up, 9)}


def _rounded(v, digits: int = 6) -> tuple[float, float, float]:
    return tuple(round(float(e), digits) for e in v)   # type: ignore[return-value]


def project(cam: SingleLensCamera, points: np.ndarray, K: np.ndarray | None = None, dist=None) -> np.ndarray:
    """Pixel (column, row) of world points (N, 3) in the upright image of ``cam``."""
    cv2 = _cv2()
    R, t = world_to_opencv(cam)
    rvec, _ = cv2.Rodrigues(R)
    K = camera_matrix(cam) if K is None else K
    px, _ = cv2.projectPoints(np.asarray(points, np.float64).reshape(-1, 1, 3), rvec, t, K,
                              np.zeros(5) if dist is None else np.asarray(dist, float))
    return px.reshape(-1, 2)


def perturbed_pose(cam: Camera, rotation_deg=(0.0, 0.0, 0.0), shift_mm=(0.0, 0.0, 0.0)) -> dict:
    """``position``, ``look_at``, ``up`` of ``cam`` turned about its lens centre by the
    rotation vector ``rotation_deg`` (camera frame: right, up, back; degrees) and moved by
    ``shift_mm`` (camera frame): the six pose numbers of ``refine`` and of the tests."""
    Rc = look_at_rotation(cam.position, cam.look_at, cam.up)
    w = np.radians(np.asarray(rotation_deg, float))
    Rc_new = Rc @ _rodrigues(w)
    pos = np.asarray(cam.position, float) + Rc @ np.asarray(shift_mm, float)
    dist = float(np.linalg.norm(np.subtract(cam.look_at, cam.position)))
    return {"position": tuple(pos), "look_at": tuple(pos - dist * Rc_new[:, 2]), "up": tuple(Rc_new[:, 1])}


def _rodrigues(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-300:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


def angle_between(a, b) -> float:
    """Degrees between two directions."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def viewing_direction(cam: Camera) -> np.ndarray:
    f = np.subtract(cam.look_at, cam.position)
    return f / np.linalg.norm(f)


# -- images and corners ----------------------------------------------------------------------

@dataclass
class Detection:
    """The corners of the board found in one camera's image of one pose."""
    camera: str
    source: str                          # the image file
    image: np.ndarray                    # the 8-bit grey picture searched (upright)
    pixels: np.ndarray                   # (N, 2) column, row (sub-pixel)
    board_xy: np.ndarray                 # (N, 2) board coordinates (mm) of the same corners
    method: str = ""
    spacing: float = 0.0                 # checkerboard: the corners' spacing (px, the shorter way)

    @property
    def count(self) -> int:
        return int(len(self.pixels))


def read_grey(path: Path) -> np.ndarray:
    """(rows, cols) float32 of an image file: the mean of its colour channels (alpha is
    never read)."""
    from ..files.io import FileFormatError, _oiio, _regular_file
    oiio = _oiio()
    path = _regular_file(Path(path), "image file")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise FileFormatError(f"{path}: not a readable image ({oiio.geterror()})")
    try:
        spec = inp.spec()
        data = inp.read_image(0, 0, 0, spec.nchannels, "float")
    finally:
        inp.close()
    if data is None:
        raise FileFormatError(f"{path}: could not read pixels ({oiio.geterror()})")
    data = np.asarray(data, np.float32)
    if data.ndim == 2:
        return data
    colour = [i for i in range(data.shape[2]) if i != spec.alpha_channel] or [0]
    return data[:, :, colour].mean(axis=2)


def to_grey8(image: np.ndarray) -> np.ndarray:
    """An 8-bit picture of any image (float, any units): its 0.5-99.5 % range stretched."""
    a = np.asarray(image, np.float64)
    finite = np.isfinite(a)
    if not finite.any():
        return np.zeros(a.shape, np.uint8)
    lo, hi = np.percentile(a[finite], [0.5, 99.5])
    if not hi > lo:
        hi = lo + 1.0
    return np.clip(np.where(finite, (a - lo) / (hi - lo), 0) * 255 + 0.5, 0, 255).astype(np.uint8)


def _board_symmetries(nx: int, ny: int):
    """Index permutations of the (ny, nx) corner grid that map the grid onto itself: a
    checkerboard's corners carry no label, so OpenCV's first corner may be any end."""
    idx = np.arange(nx * ny).reshape(ny, nx)
    out = [idx, idx[::-1, :], idx[:, ::-1], idx[::-1, ::-1]]
    if nx == ny:
        out += [a.T for a in out]
    return [a.ravel() for a in out]


def _grid_spacing(px: np.ndarray, nx: int, ny: int) -> float:
    """The median distance between neighbouring corners (px) along the board's x or y,
    whichever is shorter (a tilted board is foreshortened one way)."""
    g = px.reshape(ny, nx, 2)
    along = [np.linalg.norm(np.diff(g, axis=a), axis=-1) for a in (1, 0)]
    return float(min(np.median(d) for d in along if d.size))


def _subpixel(cv2, grey: np.ndarray, corners: np.ndarray, spacing: float) -> np.ndarray:
    # the window reaches 0.4 of the way to the next corner: wider catches a corner several
    # pixels off (cornerSubPix returns its start when the saddle lies outside the window)
    half = int(max(2, min(15, round(spacing * 0.4))))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    c = np.ascontiguousarray(corners.reshape(-1, 1, 2), np.float32)
    return cv2.cornerSubPix(grey, c, (half, half), (-1, -1), crit).reshape(-1, 2).astype(np.float64)


def detect_corners(grey: np.ndarray, target: Target, camera: str, source: str,
                   expected: np.ndarray | None = None) -> Detection:
    """The board's corners in an 8-bit picture, sub-pixel.  Checkerboard: OpenCV's
    ``findChessboardCornersSB`` (else ``findChessboardCorners``), refined by ``cornerSubPix``;
    ``expected`` (the nominal pose's pixels of ``target.board_corners()``) picks which end of
    the unlabelled grid is which.  ChArUco: ``CharucoDetector`` (corners by id)."""
    cv2 = _cv2()
    if target.kind == "charuco":
        return _detect_charuco(cv2, grey, target, camera, source)
    nx, ny = target.inner_corners
    ok, corners = cv2.findChessboardCornersSB(grey, (nx, ny), cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE
                                              | cv2.CALIB_CB_ACCURACY)
    method = "findChessboardCornersSB + cornerSubPix"
    if not ok:
        ok, corners = cv2.findChessboardCorners(grey, (nx, ny), cv2.CALIB_CB_ADAPTIVE_THRESH
                                                | cv2.CALIB_CB_NORMALIZE_IMAGE)
        method = "findChessboardCorners + cornerSubPix"
    if not ok or corners is None:
        raise CalibrationError(f"camera {camera!r}: the checkerboard ({nx} x {ny} inner corners, target squares = "
                               f"{list(target.squares)}) was not found in {source}; the whole board must be in view, "
                               f"lit evenly and in focus, and [target] squares must count the board's squares")
    px = corners.reshape(-1, 2).astype(np.float64)
    spacing = _grid_spacing(px, nx, ny)
    px = _subpixel(cv2, grey, px, spacing)
    board = target.board_corners()
    if expected is not None:
        best = min(_board_symmetries(nx, ny), key=lambda perm: float(np.sum((px[perm] - expected) ** 2)))
        px = px[best]
    return Detection(camera, source, grey, px, board, method, spacing)


def charuco_board(target: Target):
    cv2 = _cv2()
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, str(target.dictionary)))
    return cv2.aruco.CharucoBoard(tuple(target.squares), target.square_size, target.marker_size, d)


def _detect_charuco(cv2, grey, target: Target, camera: str, source: str) -> Detection:
    board = charuco_board(target)
    corners, ids, _, marker_ids = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    n = 0 if ids is None else len(ids)
    if n == 0:
        markers = 0 if marker_ids is None else len(marker_ids)
        raise CalibrationError(f"camera {camera!r}: the ChArUco board ({target.dictionary}, squares = "
                               f"{list(target.squares)}) was not found in {source} ({markers} markers seen); the "
                               f"board must be in view, lit evenly and in focus, and the target file must name its "
                               f"dictionary and squares")
    if n < MIN_CORNERS:
        raise CalibrationError(f"camera {camera!r}: only {n} corners of the ChArUco board found in {source}; a pose "
                               f"needs at least {MIN_CORNERS}: bring more of the board into view")
    ids = ids.ravel()
    obj = board.getChessboardCorners()[ids, :2].astype(np.float64)
    # the detector's own sub-pixel corners (cornerSubPix here is pulled off by the markers' edges)
    px = corners.reshape(-1, 2).astype(np.float64)
    # OpenCV's board frame: origin at the board's corner, y down the printed rows; ours: from the centre
    board_xy = obj - np.asarray(target.size) / 2
    return Detection(camera, source, grey, px, board_xy, "CharucoDetector")


# -- calibration ------------------------------------------------------------------------------

@dataclass
class CameraCalibration:
    name: str
    nominal: SingleLensCamera
    calibrated: SingleLensCamera
    detection: Detection
    reprojection_rms: float
    reprojection_max: float
    residuals: np.ndarray                          # (N, 2) pixels: projected - detected
    intrinsics: dict | None = None                 # with --intrinsics: what calibrateCamera gave
    distortion: np.ndarray | None = None           # OpenCV's (k1, k2, p1, p2, k3)
    K: np.ndarray | None = None
    plenoptic: dict | None = None                  # a plenoptic camera: the refocusing and its fit (mm)
    uncertainty: dict | None = None                # ``pose_uncertainty``: the pose's standard deviations
    warnings: list = field(default_factory=list)   # camera-prefixed lines, also printed on stderr

    def report(self) -> dict:
        n, c = self.nominal, self.calibrated
        out = {"corners": self.detection.count, "image": self.detection.source, "method": self.detection.method,
               "reprojection_rms_px": self.reprojection_rms, "reprojection_max_px": self.reprojection_max,
               "nominal": {"position": list(n.position), "look_at": list(n.look_at), "up": list(n.up)},
               "calibrated": {"position": list(c.position), "look_at": list(c.look_at), "up": list(c.up)},
               "position_change_mm": float(np.linalg.norm(np.subtract(c.position, n.position))),
               "direction_change_deg": angle_between(viewing_direction(c), viewing_direction(n)),
               "up_change_deg": angle_between(look_at_rotation(c.position, c.look_at, c.up)[:, 1],
                                              look_at_rotation(n.position, n.look_at, n.up)[:, 1])}
        if self.uncertainty is not None:
            out["uncertainty"] = self.uncertainty
        out["warnings"] = list(self.warnings)
        if self.intrinsics is not None:
            out["intrinsics"] = self.intrinsics
        if self.plenoptic is not None:
            out["plenoptic"] = self.plenoptic
            out["reprojection_unit"] = "refocused pixels"
        return out


@dataclass
class Calibration:
    """The scene with calibrated cameras, and what each camera's calibration found."""
    scene: Scene
    cameras: dict[str, CameraCalibration]
    skipped: dict[str, str] = field(default_factory=dict)      # camera -> why it was left as it was
    target: Target | None = None

    def report(self) -> dict:
        t = self.target
        return {"target": None if t is None else {"kind": t.kind, "squares": list(t.squares),
                                                  "square_size": t.square_size, "source": t.source,
                                                  "poses": 1 + len(t.poses)},
                "cameras": {n: c.report() for n, c in self.cameras.items()}, "skipped": self.skipped,
                "warnings": self.warnings(), "bounds": BOUNDS}

    def warnings(self) -> list[str]:
        return [w for c in self.cameras.values() for w in c.warnings]


def _camera_image(scene, name: str, folder: Path, what: str) -> tuple[np.ndarray, Path]:
    """The upright float image of camera ``name`` in ``folder`` (checked against its detector)."""
    from ..measurements.image_files import find_image, to_upright
    if not Path(folder).is_dir():
        raise CalibrationError(f"{what} {str(folder)!r}: not a folder of <camera>.png|tif|exr images")
    path = find_image(folder, name)
    if path is None:
        raise CalibrationError(f"camera {name!r}: no image of the target in {folder} (expected {name}.png, "
                               f"{name}.tif or {name}.exr)")
    img = read_grey(path)
    meas = scene.measurements.get(name)
    orientation = meas.orientation if meas is not None else "upright"
    cam = scene.camera(name)
    cols, rows = cam.pixels
    expected = (cols, rows) if orientation == "transpose" else (rows, cols)     # the file's (rows, cols)
    if img.shape != expected:
        raise CalibrationError(f"camera {name!r}: {path} is {img.shape[1]} x {img.shape[0]} pixels, but the scene's "
                               f"detector has pixels = [{cols}, {rows}] (columns, rows); give this camera's own "
                               f"image or fix [camera.detector] pixels")
    return np.ascontiguousarray(to_upright(img, orientation)), path


def _detect(scene, name: str, folder: Path, target: Target, cam: SingleLensCamera, what: str,
            use_nominal: bool) -> Detection:
    img, path = _camera_image(scene, name, folder, what)
    expected = project(cam, target.to_world(target.board_corners())) if use_nominal else None
    return detect_corners(to_grey8(img), target, name, str(path), expected)


def _solve_pose(cv2, det: Detection, target: Target, cam: SingleLensCamera, K, dist):
    """(R, t) of the camera from the world pose's corners, starting from the nominal pose."""
    world = target.to_world(det.board_xy)
    R0, t0 = world_to_opencv(cam)
    rvec, _ = cv2.Rodrigues(R0)
    obj = world.reshape(-1, 1, 3).astype(np.float64)
    img = det.pixels.reshape(-1, 1, 2).astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, rvec.copy(), t0.reshape(3, 1).copy(), useExtrinsicGuess=True,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError(f"camera {det.camera!r}: no pose fits the corners found in {det.source}")
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-12)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec, crit)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    res = proj.reshape(-1, 2) - det.pixels
    R, _ = cv2.Rodrigues(rvec)
    return R, tvec.ravel(), res


def _intrinsics(cv2, cam: SingleLensCamera, detections: list[Detection]):
    """``calibrateCamera`` over every pose of one camera: square pixels, no tangential
    distortion, radial k1, k2; starts from the scene's ``K``."""
    cols, rows = cam.pixels
    obj = [np.column_stack([d.board_xy, np.zeros(d.count)]).reshape(-1, 1, 3).astype(np.float32) for d in detections]
    img = [d.pixels.reshape(-1, 1, 2).astype(np.float32) for d in detections]
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST
             | cv2.CALIB_FIX_K3)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-12)
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, (cols, rows), camera_matrix(cam).copy(), np.zeros(5),
                                             flags=flags, criteria=crit)
    return float(rms), K, dist.ravel()


# -- plausibility and uncertainty ----------------------------------------------------------------

#: a calibrated camera further from its nominal position than this fraction of its nominal
#: distance to the volume's centre, or whose viewing direction turned by more than
#: ``MAX_TURN_DEG``, is refused: that is no correction of the set-up but a board placed or
#: oriented otherwise than the target file says (the cameras swap sides, or face away)
MAX_MOVE_FRACTION = 0.2
MAX_TURN_DEG = 10.0
#: warn when the standard deviation of where a calibrated camera's lines of sight cross the
#: volume exceeds this fraction of the smallest voxel side (what a reconstruction feels; the
#: position alone is far less certain, but its error is mostly offset by a turn that keeps
#: the rays through the board where they are)
MAX_SIGHT_SIGMA_VOXELS = 0.5
#: a change from the nominal pose is significant beyond the 3σ (99.73 %) level of χ² with as
#: many degrees of freedom as the pose has fitted numbers (6 single-lens, 3 plenoptic)
CHI2_3SIGMA = {6: 20.0619, 3: 14.1563}
BOUNDS = {"max_move_fraction_of_distance": MAX_MOVE_FRACTION, "max_turn_deg": MAX_TURN_DEG,
          "max_sight_sigma_voxels": MAX_SIGHT_SIGMA_VOXELS, "significance": "3 sigma (chi-square 99.73 %)"}


def check_target_in_view(scene, target: Target, names) -> None:
    """Refuse a target file whose board the nominal cameras ``names`` cannot see: its centre
    behind a camera's lens, or its printed side turned away from it (``x_axis × y_axis`` points
    into the board, away from the cameras).  Needs no image: run it before any work."""
    center, normal = np.asarray(target.center, float), target.normal
    for name in names:
        cam = scene.camera(name)
        if not isinstance(cam, (SingleLensCamera, PlenopticCamera)):
            continue
        depth = float((center - np.asarray(cam.position, float)) @ viewing_direction(cam))
        if not depth > cam.focal_length:
            where = "behind" if depth <= 0 else "too near"
            raise CalibrationError(f"{target.source}: [target] center = {list(target.center)} is {where} camera "
                                   f"{name!r} ({depth:.1f} mm along its nominal viewing direction, which needs more "
                                   f"than its focal length, {cam.focal_length} mm): give the board's world position "
                                   f"in the scene's frame (mm)")
        if float((np.asarray(cam.position, float) - center) @ normal) >= 0:
            raise CalibrationError(f"{target.source}: camera {name!r} would see the back of the board: x_axis × "
                                   f"y_axis = {_rounded(normal, 4)} must point away from the cameras (x right and "
                                   f"y down as the printed side is seen); reverse x_axis or y_axis, or swap them")


def check_plausible(cal: CameraCalibration, target: Target, volume) -> None:
    """Refuse a calibrated pose that cannot be the camera's (a ``CalibrationError`` naming the
    reason): behind the board or the board behind it, moved or turned beyond ``MAX_MOVE_FRACTION``
    / ``MAX_TURN_DEG`` from the nominal pose, or no longer seeing the volume."""
    from ..scene.setup_checks import field_of_view, volume_behind_lens
    name, nom, new = cal.name, cal.nominal, cal.calibrated
    center = np.asarray(target.center, float)
    pos = np.asarray(new.position, float)
    side = float((pos - center) @ target.normal)
    if side >= 0:
        raise CalibrationError(f"camera {name!r}: the calibrated pose puts it {side:.1f} mm behind the board (on its "
                               f"unprinted side): the corners were matched mirrored; check [target] x_axis and y_axis "
                               f"(x right, y down on the printed side)")
    depth = float((center - pos) @ viewing_direction(new))
    if not depth > 0:
        raise CalibrationError(f"camera {name!r}: the calibrated pose has the board behind the camera ({-depth:.1f} mm "
                               f"behind its lens); check [target] center, x_axis and y_axis")
    moved = float(np.linalg.norm(pos - np.asarray(nom.position, float)))
    distance = float(np.linalg.norm(np.subtract(volume.center, nom.position)))
    turned = angle_between(viewing_direction(new), viewing_direction(nom))
    if moved > MAX_MOVE_FRACTION * distance or turned > MAX_TURN_DEG:
        raise CalibrationError(f"camera {name!r}: the calibrated pose is {moved:.1f} mm "
                               f"({100 * moved / distance:.0f} % of its distance to the volume) and {turned:.1f}° "
                               f"from the nominal one, beyond the {100 * MAX_MOVE_FRACTION:.0f} % and "
                               f"{MAX_TURN_DEG:g}° a calibration may change: check [target] center, x_axis and "
                               f"y_axis against the scene's frame, or fix the camera's nominal position and look_at")
    behind = volume_behind_lens(new, volume)
    if behind or not _sees_some(new, volume):
        why = behind or "the volume is outside its field of view"
        raise CalibrationError(f"camera {name!r}: with the calibrated pose {why}; check [target] center, x_axis and "
                               f"y_axis against the scene's frame")
    partly = field_of_view(new, volume)
    if partly and not field_of_view(nom, volume):
        cal.warnings.append(f"{name}: with the calibrated pose {partly}")


def _sees_some(cam, volume) -> bool:
    """Whether the volume's bounding box, projected through the lens centre, overlaps the part
    of the image plane that reaches the sensor (``setup_checks.field_of_view``'s test)."""
    from ..scene.setup_checks import camera_frame_corners, chief_ray_offsets
    st = chief_ray_offsets(cam, camera_frame_corners(cam, volume))
    half = np.asarray(cam.image_plane_half_size, float)
    return not (np.any(st.min(axis=0) > half) or np.any(st.max(axis=0) < -half))


def _pose_jacobian(cv2, points: np.ndarray, R: np.ndarray, C: np.ndarray, K, dist) -> np.ndarray:
    """(2N, 6) derivative of the pixels of ``points`` (N, 3) with respect to the pose numbers
    (ω: a turn in OpenCV's camera frame, radians; C: the lens centre, world mm), at
    ``X_cv = R (X - C)`` (central differences: exact enough, and OpenCV's own Jacobian is in
    Rodrigues numbers, which wrap at 180° where cameras facing +z sit)."""
    obj = np.asarray(points, np.float64).reshape(-1, 1, 3)

    def px(q):
        Rq = _rodrigues(q[:3]) @ R
        rvec, _ = cv2.Rodrigues(Rq)
        out, _ = cv2.projectPoints(obj, rvec, -Rq @ (C + q[3:]), K, dist)
        return out.reshape(-1)
    J = np.empty((obj.shape[0] * 2, 6))
    for k, h in enumerate((1e-6,) * 3 + (1e-4,) * 3):
        e = np.zeros(6)
        e[k] = h
        J[:, k] = (px(e) - px(-e)) / (2 * h)
    return J


def pose_uncertainty(cv2, board_world: np.ndarray, residuals: np.ndarray, R, t, K, dist, volume,
                     nominal: SingleLensCamera) -> dict:
    """The standard deviations of a pose fitted to corners: covariance ``σ² (JᵀJ)⁻¹`` of the six
    pose numbers (``J`` the corners' pixels' derivative, ``σ²`` the residuals' sum of squares
    over ``2N - 6``), as the lens centre's per world axis and their norm (mm), the viewing
    direction's and the roll's (degrees), and where the lines of sight cross the volume (the
    largest over its corners and centre, mm at each point); and whether the change from the
    nominal pose is significant (``CHI2_3SIGMA``)."""
    R = np.asarray(R, float)
    C = -R.T @ np.asarray(t, float).ravel()
    J = _pose_jacobian(cv2, board_world, R, C, K, dist)
    dof = J.shape[0] - 6
    s2 = float(np.sum(np.asarray(residuals) ** 2)) / dof
    cov = s2 * np.linalg.pinv(J.T @ J)
    pts = np.vstack([volume.corners(), np.asarray(volume.center, float)])
    Jv = _pose_jacobian(cv2, pts, R, C, K, dist).reshape(len(pts), 2, 6)
    depth = (pts - C) @ R[2]
    sight_px = np.sqrt(np.einsum("pik,kl,pil->p", Jv, cov, Jv))
    sight_mm = sight_px * depth / float(K[0, 0])
    # the change from the nominal pose in the same numbers: R_nom = exp(Δω) R, Δ C
    R0, t0 = world_to_opencv(nominal)
    dw, _ = cv2.Rodrigues(R0 @ R.T)
    dq = np.concatenate([dw.ravel(), (-R0.T @ t0) - C])
    return _summary(cov[3:, 3:], math.sqrt(cov[0, 0] + cov[1, 1]), math.sqrt(cov[2, 2]), sight_mm, cov, dq, s2,
                    volume)


def _summary(pos_cov, direction_rad, roll_rad, sight_mm, cov, dq, s2, volume, unit: str = "px") -> dict:
    d2 = float(dq @ np.linalg.pinv(cov) @ dq)
    n = len(dq)
    voxel = float(min(volume.voxel_size))
    sight = float(np.max(sight_mm))
    return {"position_sigma_mm": [float(math.sqrt(max(v, 0.0))) for v in np.diag(pos_cov)],
            "position_sigma_norm_mm": float(math.sqrt(max(float(np.trace(pos_cov)), 0.0))),
            "direction_sigma_deg": None if direction_rad is None else math.degrees(direction_rad),
            "roll_sigma_deg": math.degrees(roll_rad),
            "sight_sigma_mm": sight, "sight_sigma_voxels": sight / voxel,
            "residual_sigma": math.sqrt(s2), "residual_unit": unit, "fitted_numbers": n,
            "change_mahalanobis": math.sqrt(d2), "change_significant": bool(d2 > CHI2_3SIGMA[n]),
            "method": "covariance sigma^2 (J^T J)^-1 of the fitted pose numbers, sigma^2 from the residuals "
                      f"over their degrees of freedom; significant beyond chi-square({n}) at 99.73 %"}


def _checked(cal: CameraCalibration, target: Target, volume) -> CameraCalibration:
    """``cal`` once plausible (``check_plausible``), with its warnings."""
    check_plausible(cal, target, volume)
    _uncertainty_warnings(cal, volume)
    return cal


def _uncertainty_warnings(cal: CameraCalibration, volume) -> None:
    u = cal.uncertainty
    if u is None:
        return
    voxel = float(min(volume.voxel_size))
    if u["sight_sigma_mm"] > MAX_SIGHT_SIGMA_VOXELS * voxel:
        cal.warnings.append(f"{cal.name}: the calibrated pose is uncertain: its lines of sight in the volume are "
                            f"uncertain by {u['sight_sigma_mm']:.2f} mm (1σ), over {MAX_SIGHT_SIGMA_VOXELS:g} of a "
                            f"voxel ({voxel:.3g} mm); use a board with more squares, nearer or filling more of the "
                            f"image, and sharp, evenly lit images")


# -- plenoptic cameras: corners in a refocused image ----------------------------------------------

#: refocused-slab voxels per lenslet pitch projected to the board's plane (finer than the
#: camera's lateral resolution, so cornerSubPix has several samples per blurred edge)
REFOCUS_OVERSAMPLE = 2
#: a refocused pixel is kept when its sensitivity Aᵀ1 is at least this fraction of the slab's most
#: sensitive one (outside the camera's view Aᵀy / Aᵀ1 is noise over nothing)
MIN_SENSITIVITY = 0.05


@dataclass
class Refocus:
    """A plenoptic camera's refocused image of a thin slab perpendicular to (the world axis
    nearest) its viewing axis, shown as the camera sees it: columns along the world axis
    nearest the camera's right (``cols``), rows along the one nearest its down (``rows``),
    each ``(world axis, +1 or -1)`` for the direction pixel indices grow in."""
    image: np.ndarray                  # (rows, cols) Aᵀy / Aᵀ1, NaN where unseen
    grid: VolumeGrid                   # the slab
    rows: tuple[int, int]
    cols: tuple[int, int]
    normal_axis: int                   # the slab's thin axis

    def _lower(self) -> np.ndarray:
        g = self.grid
        return np.asarray(g.center, dtype=np.float64) - np.asarray(g.shape) * np.asarray(g.voxel_size) / 2

    def to_world(self, pixels: np.ndarray) -> np.ndarray:
        """World points (N, 3) of image points (N, 2: column, row; pixel centres at integers)."""
        g, lower = self.grid, self._lower()
        out = np.tile(np.asarray(g.center, float), (len(pixels), 1))
        for (k, sign), idx in ((self.rows, pixels[:, 1]), (self.cols, pixels[:, 0])):
            idx = np.asarray(idx, float) if sign > 0 else g.shape[k] - 1 - np.asarray(idx, float)
            out[:, k] = lower[k] + (idx + 0.5) * g.voxel_size[k]
        return out

    def to_pixels(self, world: np.ndarray) -> np.ndarray:
        g, lower = self.grid, self._lower()
        w = np.asarray(world, float)
        out = []
        for k, sign in (self.cols, self.rows):
            idx = (w[:, k] - lower[k]) / g.voxel_size[k] - 0.5
            out.append(idx if sign > 0 else g.shape[k] - 1 - idx)
        return np.column_stack(out)


def refocus_voxel(cam, depth: float) -> float:
    """The slab's voxel (mm): the lenslet pitch seen through the main-lens centre at ``depth``
    (mm in front of the lens), over ``REFOCUS_OVERSAMPLE``."""
    mla = cam.microlens_array
    return mla.lattice_pitch * depth / mla.distance_from_lens / REFOCUS_OVERSAMPLE


def refocus(cam, image: np.ndarray, center, extent: float, backend: str = "opencl", device=None) -> Refocus:
    """``Aᵀy / Aᵀ1`` of camera ``cam``'s upright image ``y`` on a one-voxel-thick square slab
    (side ``extent`` mm) centred at ``center``, perpendicular to the world axis nearest the
    camera's viewing axis: the picture of that plane a refocusing gives, without vignetting."""
    from ..model.system import SystemModel
    from ..model.volume import VolumeGrid
    fwd = viewing_direction(cam)
    normal = int(np.argmax(np.abs(fwd)))
    depth = float((np.asarray(center, float) - np.asarray(cam.position, float)) @ fwd)
    if not depth > cam.focal_length:
        raise CalibrationError(f"camera {cam.name!r}: the target's center is {depth:.1f} mm in front of its lens, not "
                               f"beyond its focal length ({cam.focal_length} mm); fix [target] center or the "
                               f"camera's position and look_at")
    voxel = refocus_voxel(cam, depth)
    n = int(math.ceil(extent / voxel))
    nx, ny, nz = (1 if k == normal else n for k in range(3))
    cx, cy, cz = (float(c) for c in center)
    grid = VolumeGrid((nx, ny, nz), (voxel, voxel, voxel), (cx, cy, cz))
    model = SystemModel(cam, grid, backend, device)
    back = np.asarray(model.adjoint(np.asarray(image, np.float64)), np.float64)
    sens = np.asarray(model.adjoint(np.ones(model.image_shape)), np.float64)
    back, sens = np.squeeze(back, axis=normal), np.squeeze(sens, axis=normal)
    seen = sens >= MIN_SENSITIVITY * float(sens.max()) if sens.max() > 0 else np.zeros(sens.shape, bool)
    img = np.where(seen, back / np.where(seen, sens, 1.0), np.nan)
    # as the camera sees it (the picture in the report; the corner search does not care)
    Rc = look_at_rotation(cam.position, cam.look_at, cam.up)
    right, down = Rc[:, 0], -Rc[:, 1]
    axes = [k for k in range(3) if k != normal]                     # img's two axes, in order
    col = max(axes, key=lambda k: abs(right[k]))
    row = next(k for k in axes if k != col)
    if axes.index(row) == 1:
        img = img.T                                                 # (row axis, column axis)
    rows, cols = (row, 1 if down[row] > 0 else -1), (col, 1 if right[col] > 0 else -1)
    img = img[::rows[1], ::cols[1]]
    return Refocus(np.ascontiguousarray(img), grid, rows, cols, normal)


def _plane_points(cam, points: np.ndarray, center) -> np.ndarray:
    """``points`` (N, 3) moved along the rays through ``cam``'s lens centre onto the plane
    perpendicular to its axis through ``center``: where a refocusing at that depth shows them."""
    pos = np.asarray(cam.position, float)
    fwd = viewing_direction(cam)
    depth = float((np.asarray(center, float) - pos) @ fwd)
    d = np.asarray(points, float) - pos
    return pos + d * (depth / (d @ fwd))[:, None]


def _rigid_about_axis(src: np.ndarray, dst: np.ndarray, right: np.ndarray, up: np.ndarray, origin: np.ndarray):
    """The rotation about the axis ``right x up`` through ``origin`` and the shift along
    ``right``, ``up`` that best map ``src`` onto ``dst`` (N, 3; least squares, Kabsch in the
    plane): (angle in radians, shift (2,), the 3-D transform and its inverse as functions, the
    rotation matrix)."""
    E = np.column_stack([right, up])
    a, b = (src - origin) @ E, (dst - origin) @ E
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ca).T @ (b - cb)
    ang = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    R2 = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    shift = cb - R2 @ ca
    axis = np.cross(right, up)
    R3 = _rodrigues(axis * ang)

    def apply(x):
        x = np.atleast_2d(np.asarray(x, float))
        return origin + (x - origin) @ R3.T + E @ shift

    def inverse(x):
        x = np.atleast_2d(np.asarray(x, float))
        return origin + (x - origin - E @ shift) @ R3

    return ang, shift, apply, inverse, R3


def _calibrate_plenoptic(scene, name: str, folder: Path, target: Target, cam, backend: str, device):
    """One plenoptic camera's corrected pose (module docstring: ``calibrate_cameras``) and
    what it found."""
    img, path = _camera_image(scene, name, folder, "--images")
    corners_world = target.to_world(target.board_corners())
    center = np.asarray(target.center, float)
    w, h = target.size
    # the board and its one-square margin, whatever its turn in the slab
    extent = float(math.hypot(w, h) + 2 * target.square_size)
    ref = refocus(cam, img, center, extent, backend, device)
    expected_world = _plane_points(cam, corners_world, center)
    # the slab is perpendicular to a world axis: the board's corners seen there
    expected_slab = _onto_slab(cam, expected_world, ref)
    grey = to_grey8(np.where(np.isfinite(ref.image), ref.image, np.nanmedian(ref.image)))
    det = detect_corners(grey, target, name, f"the refocused image of {path} (depth "
                         f"{float((center - np.asarray(cam.position)) @ viewing_direction(cam)):.1f} mm)",
                         ref.to_pixels(expected_slab))
    if det.count < MIN_CORNERS:
        raise CalibrationError(f"camera {name!r}: only {det.count} corners of the board found in {det.source}; a "
                               f"pose needs at least {MIN_CORNERS}: use a board with more squares")
    seen = _plane_points(cam, ref.to_world(det.pixels), center)           # where the nominal camera sees them
    board = _plane_points(cam, target.to_world(det.board_xy), center)     # where they are
    Rc = look_at_rotation(cam.position, cam.look_at, cam.up)
    # the camera moved as the board's corners must move to land where it sees them (the camera and
    # the board in one rigid frame): shift across the axis and turn about it, the distance kept
    ang, shift, move, unmove, R3 = _rigid_about_axis(seen, board, Rc[:, 0], Rc[:, 1], center)
    res_mm = move(seen) - board
    pose = {"position": _rounded(move(cam.position)[0]), "look_at": _rounded(move(cam.look_at)[0]),
            "up": _rounded(R3 @ np.asarray(cam.up, float), 9)}
    new_cam = dataclasses.replace(cam, **pose)
    # where the fitted pose puts the board's corners in the refocused image, minus where they were found
    res_px = ref.to_pixels(_onto_slab(cam, unmove(board), ref)) - det.pixels
    err_mm = np.linalg.norm(res_mm, axis=1)
    err_px = np.linalg.norm(res_px, axis=1)
    found = {"method": "refocused image (adjoint / sensitivity) at the board's nominal plane; in-plane shift and "
                       "rotation about the axis (Kabsch), distance along the axis kept nominal",
             "refocus_voxel_mm": float(ref.grid.voxel_size[0]), "refocus_pixels": list(ref.image.shape),
             "roll_deg": math.degrees(ang), "lateral_shift_mm": [float(s) for s in shift],
             "corner_rms_mm": float(np.sqrt(np.mean(err_mm ** 2))), "corner_max_mm": float(err_mm.max())}
    unc = _plenoptic_uncertainty(cam, seen, res_mm, ang, shift, R3, Rc, center, scene.volume)
    return CameraCalibration(name, cam, new_cam, det, float(np.sqrt(np.mean(err_px ** 2))), float(err_px.max()),
                             res_px, None, None, None, found, unc)


def _plenoptic_uncertainty(cam, seen, res_mm, ang, shift, R3, Rc, center, volume) -> dict:
    """``pose_uncertainty`` of the plenoptic fit's three numbers (the turn about the axis, the
    shift across it) from its corners on the board's plane: the position across the axis, the
    roll and the lines of sight at the board's plane; the direction and the distance along the
    axis are kept nominal (not fitted: no standard deviation)."""
    E = np.column_stack([Rc[:, 0], Rc[:, 1]])
    R2 = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])

    def jac(a):                                      # d(R2 a + s)/d(θ, s) per point: (n, 2, 3)
        ra = a @ R2.T
        out = np.zeros((len(a), 2, 3))
        out[:, 0, 0], out[:, 1, 0] = -ra[:, 1], ra[:, 0]
        out[:, 0, 1] = out[:, 1, 2] = 1.0
        return out
    a = (np.asarray(seen, float) - center) @ E
    J = jac(a).reshape(-1, 3)
    s2 = float(np.sum((np.asarray(res_mm) @ E) ** 2)) / (J.shape[0] - 3)
    cov = s2 * np.linalg.pinv(J.T @ J)
    axis = np.cross(Rc[:, 0], Rc[:, 1])
    G = np.column_stack([np.cross(axis, R3 @ (np.asarray(cam.position, float) - center)), E])
    pts = _plane_points(cam, np.vstack([volume.corners(), np.asarray(volume.center, float)]), center)
    Jv = jac((pts - center) @ E)
    sight = np.sqrt(np.einsum("pik,kl,pil->p", Jv, cov, Jv))
    out = _summary(G @ cov @ G.T, None, math.sqrt(cov[0, 0]), sight, cov, np.array([ang, *shift]), s2, volume,
                   "mm on the board's plane")
    out["method"] += "; the viewing direction and the distance along the axis are kept nominal (not fitted)"
    return out


def _onto_slab(cam, points: np.ndarray, ref: Refocus) -> np.ndarray:
    """``points`` moved along the rays through the lens centre onto the slab's (axis-aligned)
    plane."""
    pos = np.asarray(cam.position, float)
    k = ref.normal_axis
    d = np.asarray(points, float) - pos
    lam = (ref.grid.center[k] - pos[k]) / d[:, k]
    return pos + d * lam[:, None]


def calibrate_cameras(scene, images, target: Target, cameras=None, intrinsics: bool = False,
                      backend: str = "opencl", device=None) -> Calibration:
    """Each single-lens camera's pose from its image of the target in ``images``
    (``<camera>.png|tif|exr``, the upright picture as ``[camera.measurement] orientation``
    says); with ``intrinsics`` also its detector distance and offset (and the radial
    distortion, reported) from every pose of the target (``[[target.pose]]`` folders).
    ``cameras``: names to calibrate (default: every camera).  A plenoptic camera's pose comes
    from the corners in its refocused image at the board's nominal plane (``refocus``: the
    model's adjoint on ``backend``/``device``, over its sensitivity), fitted as an in-plane
    shift and a rotation about its axis; its distance along the axis stays nominal.  Returns
    the scene with the new poses and what each camera's calibration found."""
    from ..scene.scene import Scene
    cv2 = _cv2()
    names = list(cameras) if cameras else [c.name for c in scene.cameras]
    check_target_in_view(scene, target, names)
    skipped: dict[str, str] = {}
    if intrinsics and not target.poses:
        raise TargetError(f"{target.source}: --intrinsics needs more poses of the board: add [[target.pose]] tables "
                          f"with images = \"FOLDER\" (four or more poses in all, tilted differently)")
    for k, pose in enumerate(target.poses if intrinsics else ()):
        if not Path(pose.images).is_dir():
            raise TargetError(f"{target.source}: [[target.pose]] {k + 1} images = {str(pose.images)!r} is not a "
                              f"folder; give the folder of that pose's <camera>.png|tif|exr (relative to the target "
                              f"file)")
    for name in names:                      # before any image: a camera this cannot calibrate
        cam = scene.camera(name)
        if not isinstance(cam, (SingleLensCamera, PlenopticCamera)):
            why = f"a {cam.kind} camera: its pose is not calibrated from the target (refine it from flame images)"
            if cameras:
                raise CalibrationError(f"camera {name!r}: {why}")
            skipped[name] = why
    done: dict[str, CameraCalibration] = {}
    for name in names:
        cam = scene.camera(name)
        if isinstance(cam, PlenopticCamera):
            done[name] = _checked(_calibrate_plenoptic(scene, name, Path(images), target, cam, backend, device),
                                  target, scene.volume)
            continue
        if not isinstance(cam, SingleLensCamera):
            continue
        det = _detect(scene, name, Path(images), target, cam, "--images", True)
        if det.count < MIN_CORNERS:
            raise CalibrationError(f"camera {name!r}: only {det.count} corners of the board found in {det.source}; a "
                                   f"pose needs at least {MIN_CORNERS}: use a board with more squares")
        K, dist = camera_matrix(cam), np.zeros(5)
        found = None
        new_cam = cam
        if intrinsics:
            dets = [det] + [_detect(scene, name, p.images, target, cam, f"[[target.pose]] {k + 1} images", False)
                            for k, p in enumerate(target.poses)]
            rms, K, dist = _intrinsics(cv2, cam, dets)
            found = intrinsics_from_matrix(K, cam)
            new_cam = dataclasses.replace(cam, detector_distance=round(found["detector_distance"], 6),
                                          detector_offset=(round(found["detector_offset"][0], 6),
                                                           round(found["detector_offset"][1], 6)))
            found = {"detector_distance": found["detector_distance"],
                     "detector_offset_mm": list(found["detector_offset"]),
                     "principal_point_px": [float(K[0, 2]), float(K[1, 2])],
                     "principal_point_offset_px": [float(K[0, 2] - (cam.pixels[0] - 1) / 2),
                                                   float(K[1, 2] - (cam.pixels[1] - 1) / 2)],
                     "focal_px": [float(K[0, 0]), float(K[1, 1])],
                     "radial_distortion": {"k1": float(dist[0]), "k2": float(dist[1])},
                     "calibrate_rms_px": rms, "poses": len(dets),
                     "nominal_detector_distance": cam.detector_distance}
        R, t, res = _solve_pose(cv2, det, target, cam, K, dist)
        if det.spacing > 0:
            # once more from where the fitted pose puts the corners: a corner the first search placed
            # pixels off (small squares) then starts inside cornerSubPix's reach
            det = dataclasses.replace(det, pixels=_subpixel(cv2, det.image, det.pixels + res, det.spacing))
            R, t, res = _solve_pose(cv2, det, target, cam, K, dist)
        new_cam = dataclasses.replace(new_cam, **pose_from_opencv(R, t, cam))
        err = np.linalg.norm(res, axis=1)
        unc = pose_uncertainty(cv2, target.to_world(det.board_xy), res, R, t, K, dist, scene.volume, cam)
        if intrinsics:
            unc["method"] += ("; given the intrinsics found (their own uncertainty is not included: a detector "
                              "distance off by 0.1 % moves the camera by 0.1 % of its distance along its axis)")
        done[name] = _checked(CameraCalibration(name, cam, new_cam, det, float(np.sqrt(np.mean(err ** 2))),
                                                float(err.max()), res, found, dist, K, uncertainty=unc),
                              target, scene.volume)
    new_cameras = [done[c.name].calibrated if c.name in done else c for c in scene.cameras]
    calibrated = Scene(scene.volume, new_cameras, scene.phantom, scene.reconstruction, dict(scene.measurements),
                       scene.source, scene.base_dir)
    for c in new_cameras:
        calibrated._check_geometry(c)
    return Calibration(calibrated, done, skipped, target)


# -- writing ---------------------------------------------------------------------------------

def _rebased(d: dict, old: Path, new: Path) -> dict:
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


def corner_picture(cal: CameraCalibration) -> np.ndarray:
    """A colour picture (BGR) of the searched image with the detected corners (green
    crosses, the first one red) and the calibrated pose's reprojections (blue circles)."""
    cv2 = _cv2()
    grey = cal.detection.image
    scale = max(1, int(math.ceil(600 / max(grey.shape))))
    pic = cv2.cvtColor(cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST),
                       cv2.COLOR_GRAY2BGR)
    pts = (cal.detection.pixels + 0.5) * scale - 0.5
    proj = (cal.detection.pixels + cal.residuals + 0.5) * scale - 0.5
    size = max(8, int(round(0.025 * max(pic.shape))))
    for k, (p, q) in enumerate(zip(pts, proj)):
        colour = (0, 0, 255) if k == 0 else (0, 200, 0)
        cv2.drawMarker(pic, (int(round(p[0])), int(round(p[1]))), colour, cv2.MARKER_CROSS, size, 2)
        cv2.circle(pic, (int(round(q[0])), int(round(q[1]))), max(3, size // 2), (255, 80, 0), 1, cv2.LINE_AA)
    text = f"{cal.name}: {cal.detection.count} corners, reprojection rms {cal.reprojection_rms:.3f} px"
    cv2.putText(pic, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 255), 1, cv2.LINE_AA)
    return pic


def _write_png(path: Path, bgr: np.ndarray):
    from ..files.io import atomic_write
    cv2 = _cv2()
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise CalibrationError(f"{path}: cannot encode the picture")
    atomic_write(path, lambda tmp: tmp.write_bytes(buf.tobytes()))


def undistorted(calibration: Calibration, images) -> dict:
    """{camera: float32 image}: each calibrated camera's image in ``images`` with the radial
    distortion found by ``--intrinsics`` removed (same ``K``)."""
    cv2 = _cv2()
    out = {}
    for name, cal in calibration.cameras.items():
        if cal.distortion is None or cal.intrinsics is None:
            continue
        img, _ = _camera_image(calibration.scene, name, Path(images), "--undistort")
        K = camera_matrix(cal.calibrated)
        out[name] = cv2.undistort(img.astype(np.float32), cal.K, cal.distortion, None, K)
    return out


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


def calibration_family(out: Path, scene) -> set[str]:
    """Every file a ``calibrate-cameras`` set written to ``out`` may hold (a camera's old
    corner picture goes with the old set)."""
    names = [c.name for c in scene.cameras]
    return scene_family(out, ["report.json"] + [f"corners_{n}.png" for n in names]
                        + [f"undistorted/{n}.exr" for n in names])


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


def _scene_text(scene, out: Path) -> str:
    from ..scene.scene import Scene, dumps_toml
    d = _rebased(scene.to_dict(), scene.base_dir, out.parent)
    Scene.from_dict(d, base_dir=out.parent)          # what is written reads back
    return dumps_toml(d)


def write_calibration(calibration: Calibration, scene_path, out, undistort=None, extra: dict | None = None,
                      outset=None) -> dict:
    """The calibrated scene to ``out`` (never over ``scene_path``), and beside it
    ``<out stem>_calibration/``: ``report.json`` and ``corners_<camera>.png``; with
    ``undistort`` (a folder of images) ``undistorted/<camera>.exr``: one set, replaced whole
    (``output_set``) through ``outset`` (an ``open_calibration_output``; default: opened here).
    Returns the paths."""
    from ..files.io import write_image, write_json
    out, scene_path = check_output_scene(out, scene_path, CalibrationError), Path(scene_path)
    if outset is None:
        with open_calibration_output(out, calibration_family(out, calibration.scene)) as own:
            return write_calibration(calibration, scene_path, out, undistort, extra, own)
    text = _scene_text(calibration.scene, out)
    folder = report_folder(out).name
    report = calibration.report()
    report["scene"] = {"input": str(scene_path), "output": str(out)}
    report.update(extra or {})
    written = {"scene": outset.write(out.name, lambda p: p.write_text(text))}
    for name, cal in calibration.cameras.items():
        pic = corner_picture(cal)
        written[f"corners_{name}"] = outset.write(f"{folder}/corners_{name}.png", lambda p, pic=pic: _write_png(p, pic))
    if undistort is not None:
        for name, img in undistorted(calibration, undistort).items():
            written[f"undistorted_{name}"] = outset.write(f"{folder}/undistorted/{name}.exr",
                                                          lambda p, img=img: write_image(p, img))
        report["undistorted"] = {k: str(v) for k, v in written.items() if k.startswith("undistorted_")}
    written["report"] = outset.write(f"{folder}/report.json", lambda p: write_json(p, report))
    outset.commit()
    return written
