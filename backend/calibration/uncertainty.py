"""How certain a calibrated pose is: the standard deviations of the fitted pose numbers from
the corners' residuals (covariance ``σ² (JᵀJ)⁻¹``), for a single-lens camera's six numbers
(``pose_uncertainty``) and a plenoptic camera's three (``plenoptic_uncertainty``), as the
report gives them, and whether the change from the nominal pose is significant.
"""
from __future__ import annotations

import math

import numpy as np

from ..model.cameras import SingleLensCamera
from .camera_calibration import CameraCalibration
from .pose_geometry import plane_points, rodrigues, world_to_opencv

#: warn when the standard deviation of where a calibrated camera's lines of sight cross the
#: volume exceeds this fraction of the smallest voxel side (what a reconstruction feels; the
#: position alone is far less certain, but its error is mostly offset by a turn that keeps
#: the rays through the board where they are)
MAX_SIGHT_SIGMA_VOXELS = 0.5
#: a change from the nominal pose is significant beyond the 3σ (99.73 %) level of χ² with as
#: many degrees of freedom as the pose has fitted numbers (6 single-lens, 3 plenoptic)
CHI2_3SIGMA = {6: 20.0619, 3: 14.1563}


def _pose_jacobian(cv2, points: np.ndarray, R: np.ndarray, C: np.ndarray, K, dist) -> np.ndarray:
    """(2N, 6) derivative of the pixels of ``points`` (N, 3) with respect to the pose numbers
    (ω: a turn in OpenCV's camera frame, radians; C: the lens centre, world mm), at
    ``X_cv = R (X - C)`` (central differences: exact enough, and OpenCV's own Jacobian is in
    Rodrigues numbers, which wrap at 180° where cameras facing +z sit)."""
    obj = np.asarray(points, np.float64).reshape(-1, 1, 3)

    def px(q):
        Rq = rodrigues(q[:3]) @ R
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
    """The report's ``uncertainty`` of a fit with covariance ``cov`` and change ``dq`` from the
    nominal pose (both in the fitted numbers)."""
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


def plenoptic_uncertainty(cam, seen, res_mm, ang, shift, R3, Rc, center, volume) -> dict:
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
    pts = plane_points(cam, np.vstack([volume.corners(), np.asarray(volume.center, float)]), center)
    Jv = jac((pts - center) @ E)
    sight = np.sqrt(np.einsum("pik,kl,pil->p", Jv, cov, Jv))
    out = _summary(G @ cov @ G.T, None, math.sqrt(cov[0, 0]), sight, cov, np.array([ang, *shift]), s2, volume,
                   "mm on the board's plane")
    out["method"] += "; the viewing direction and the distance along the axis are kept nominal (not fitted)"
    return out


def uncertainty_warnings(cal: CameraCalibration, volume) -> None:
    """Warn (in ``cal.warnings``) when its lines of sight are uncertain beyond
    ``MAX_SIGHT_SIGMA_VOXELS``."""
    u = cal.uncertainty
    if u is None:
        return
    voxel = float(min(volume.voxel_size))
    if u["sight_sigma_mm"] > MAX_SIGHT_SIGMA_VOXELS * voxel:
        cal.warnings.append(f"{cal.name}: the calibrated pose is uncertain: its lines of sight in the volume are "
                            f"uncertain by {u['sight_sigma_mm']:.2f} mm (1σ), over {MAX_SIGHT_SIGMA_VOXELS:g} of a "
                            f"voxel ({voxel:.3g} mm); use a board with more squares, nearer or filling more of the "
                            f"image, and sharp, evenly lit images")
