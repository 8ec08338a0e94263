"""What a calibrated pose must be to be the camera's: the target in the nominal cameras' view
before any image is read (``check_target_in_view``), and each calibrated pose near its nominal
one, in front of the board and still seeing the volume (``check_plausible``).
"""
from __future__ import annotations

import numpy as np

from ..model.cameras import PlenopticCamera, SingleLensCamera
from .camera_calibration import CameraCalibration
from .pose_geometry import CalibrationError, angle_between, rounded, viewing_direction
from .target import Target
from .uncertainty import MAX_SIGHT_SIGMA_VOXELS, uncertainty_warnings

#: a calibrated camera further from its nominal position than this fraction of its nominal
#: distance to the volume's centre, or whose viewing direction turned by more than
#: ``MAX_TURN_DEG``, is refused: that is no correction of the set-up but a board placed or
#: oriented otherwise than the target file says (the cameras swap sides, or face away)
MAX_MOVE_FRACTION = 0.2
MAX_TURN_DEG = 10.0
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
                                   f"y_axis = {rounded(normal, 4)} must point away from the cameras (x right and "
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


def checked(cal: CameraCalibration, target: Target, volume) -> CameraCalibration:
    """``cal`` once plausible (``check_plausible``), with its warnings."""
    check_plausible(cal, target, volume)
    uncertainty_warnings(cal, volume)
    return cal
