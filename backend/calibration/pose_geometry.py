"""The camera model in OpenCV's terms, and the pose arithmetic every pose calibration shares
(docs/calibration.md).

The paraxial single-lens camera is a pinhole for the chief ray through the lens centre
(in focus or not: a defocused point's blur disk is centred on it), so in OpenCV's frame
(x right, y down, z forward) its matrix is ``K = [[D/p, 0, c_x], [0, D/p, c_y], [0, 0, 1]]``
with ``D`` the detector distance, ``p`` the pixel pitch and the principal point
``c_x = (cols - 1)/2 + offset_s/p``, ``c_y = (rows - 1)/2 - offset_t/p`` (docs/model.md "Images":
columns run along -s, rows along +t, the lens inverts; ``detector.offset`` shifts the
detector in its own plane).  OpenCV's pixel centres are integers, as the upright image's.

OpenCV is imported only through ``opencv()``: a missing OpenCV is one ``CalibrationError`` line.
"""
from __future__ import annotations

import math

import numpy as np

from ..model.cameras import Camera, SingleLensCamera
from ..model.rotation import look_at_rotation
from ..scene.schema import SceneError


class CalibrationError(SceneError):
    """A calibration that cannot be made (a board not found, too few corners, a wrong image
    size): one line naming the camera and the file."""


def opencv():
    """OpenCV's ``cv2``, or a ``CalibrationError`` saying how to install it."""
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
    z = forward (docs/model.md "Camera frame")."""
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
    return pose_dict(rounded(pos), rounded(pos + dist * fwd), rounded(up, 9))


def rounded(v, digits: int = 6) -> tuple[float, float, float]:
    """A point or direction as the scene file keeps it (``digits`` decimals)."""
    return tuple(round(float(e), digits) for e in v)   # type: ignore[return-value]


def project(cam: SingleLensCamera, points: np.ndarray, K: np.ndarray | None = None, dist=None) -> np.ndarray:
    """Pixel (column, row) of world points (N, 3) in the upright image of ``cam``."""
    cv2 = opencv()
    R, t = world_to_opencv(cam)
    rvec, _ = cv2.Rodrigues(R)
    K = camera_matrix(cam) if K is None else K
    px, _ = cv2.projectPoints(np.asarray(points, np.float64).reshape(-1, 1, 3), rvec, t, K,
                              np.zeros(5) if dist is None else np.asarray(dist, float))
    return px.reshape(-1, 2)


# -- poses: small changes and the angles between them -----------------------------------------

def pose_dict(position, look_at, up) -> dict:
    """A camera's pose by the scene file's names (``dataclasses.replace(camera, **pose)`` moves it)."""
    return {"position": position, "look_at": look_at, "up": up}


def pose_report(cam: Camera) -> dict:
    """``cam``'s pose as a report gives it (lists)."""
    return {k: list(v) for k, v in pose_dict(cam.position, cam.look_at, cam.up).items()}


def perturbed_pose(cam: Camera, rotation_deg=(0.0, 0.0, 0.0), shift_mm=(0.0, 0.0, 0.0)) -> dict:
    """``position``, ``look_at``, ``up`` of ``cam`` turned about its lens centre by the
    rotation vector ``rotation_deg`` (camera frame: right, up, back; degrees) and moved by
    ``shift_mm`` (camera frame): the six pose numbers of ``refine`` and of the tests."""
    Rc = look_at_rotation(cam.position, cam.look_at, cam.up)
    w = np.radians(np.asarray(rotation_deg, float))
    Rc_new = Rc @ rodrigues(w)
    pos = np.asarray(cam.position, float) + Rc @ np.asarray(shift_mm, float)
    dist = float(np.linalg.norm(np.subtract(cam.look_at, cam.position)))
    return pose_dict(tuple(pos), tuple(pos - dist * Rc_new[:, 2]), tuple(Rc_new[:, 1]))


def rodrigues(w: np.ndarray) -> np.ndarray:
    """The rotation matrix of the rotation vector ``w`` (radians)."""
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
    """The unit vector from the lens centre to ``look_at``."""
    f = np.subtract(cam.look_at, cam.position)
    return f / np.linalg.norm(f)


def plane_points(cam, points: np.ndarray, center) -> np.ndarray:
    """``points`` (N, 3) moved along the rays through ``cam``'s lens centre onto the plane
    perpendicular to its axis through ``center``: where a refocusing at that depth shows them."""
    pos = np.asarray(cam.position, float)
    fwd = viewing_direction(cam)
    depth = float((np.asarray(center, float) - pos) @ fwd)
    d = np.asarray(points, float) - pos
    return pos + d * (depth / (d @ fwd))[:, None]
