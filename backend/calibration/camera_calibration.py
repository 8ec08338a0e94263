"""What one camera's pose calibration found (``CameraCalibration``): its nominal and calibrated
pose, its corners and their residuals, the pose's uncertainty and the warnings, and its part
of ``report.json``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model.cameras import SingleLensCamera
from ..model.rotation import look_at_rotation
from .corners import Detection
from .pose_geometry import angle_between, pose_report, viewing_direction


@dataclass
class CameraCalibration:
    """One camera's calibration: its nominal and calibrated poses, the corners and their
    reprojection residuals, and what the fit found besides the pose."""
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
               "nominal": pose_report(n), "calibrated": pose_report(c),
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
