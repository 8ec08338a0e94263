"""A plenoptic camera's pose from the target: it has no pinhole ``K``, so its corners are found
in a refocused image of the board's nominal plane (the model's adjoint of the target image on
a one-voxel slab, over the slab's sensitivity: ``refocus``), and the in-plane shift and
rotation that carry them onto the board give its pose (``calibrate_plenoptic``; its distance
along the axis, which refocusing measures poorly, stays nominal).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..model.rotation import look_at_rotation
from .camera_calibration import CameraCalibration
from .corners import camera_image, detect_corners, to_grey8
from .pose_geometry import CalibrationError, plane_points, pose_dict, rodrigues, rounded, viewing_direction
from .target import MIN_CORNERS, Target
from .uncertainty import plenoptic_uncertainty

if TYPE_CHECKING:
    from ..model.volume import VolumeGrid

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
    R3 = rodrigues(axis * ang)

    def apply(x):
        x = np.atleast_2d(np.asarray(x, float))
        return origin + (x - origin) @ R3.T + E @ shift

    def inverse(x):
        x = np.atleast_2d(np.asarray(x, float))
        return origin + (x - origin - E @ shift) @ R3

    return ang, shift, apply, inverse, R3


def calibrate_plenoptic(scene, name: str, folder: Path, target: Target, cam, backend: str, device):
    """One plenoptic camera's corrected pose (module docstring) and
    what it found."""
    img, path = camera_image(scene, name, folder, "--images")
    corners_world = target.to_world(target.board_corners())
    center = np.asarray(target.center, float)
    w, h = target.size
    # the board and its one-square margin, whatever its turn in the slab
    extent = float(math.hypot(w, h) + 2 * target.square_size)
    ref = refocus(cam, img, center, extent, backend, device)
    expected_world = plane_points(cam, corners_world, center)
    # the slab is perpendicular to a world axis: the board's corners seen there
    expected_slab = _onto_slab(cam, expected_world, ref)
    grey = to_grey8(np.where(np.isfinite(ref.image), ref.image, np.nanmedian(ref.image)))
    det = detect_corners(grey, target, name, f"the refocused image of {path} (depth "
                         f"{float((center - np.asarray(cam.position)) @ viewing_direction(cam)):.1f} mm)",
                         ref.to_pixels(expected_slab))
    if det.count < MIN_CORNERS:
        raise CalibrationError(f"camera {name!r}: only {det.count} corners of the board found in {det.source}; a "
                               f"pose needs at least {MIN_CORNERS}: use a board with more squares")
    seen = plane_points(cam, ref.to_world(det.pixels), center)           # where the nominal camera sees them
    board = plane_points(cam, target.to_world(det.board_xy), center)     # where they are
    Rc = look_at_rotation(cam.position, cam.look_at, cam.up)
    # the camera moved as the board's corners must move to land where it sees them (the camera and
    # the board in one rigid frame): shift across the axis and turn about it, the distance kept
    ang, shift, move, unmove, R3 = _rigid_about_axis(seen, board, Rc[:, 0], Rc[:, 1], center)
    res_mm = move(seen) - board
    pose = pose_dict(rounded(move(cam.position)[0]), rounded(move(cam.look_at)[0]),
                     rounded(R3 @ np.asarray(cam.up, float), 9))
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
    unc = plenoptic_uncertainty(cam, seen, res_mm, ang, shift, R3, Rc, center, scene.volume)
    return CameraCalibration(name, cam, new_cam, det, float(np.sqrt(np.mean(err_px ** 2))), float(err_px.max()),
                             res_px, None, None, None, found, unc)


def _onto_slab(cam, points: np.ndarray, ref: Refocus) -> np.ndarray:
    """``points`` moved along the rays through the lens centre onto the slab's (axis-aligned)
    plane."""
    pos = np.asarray(cam.position, float)
    k = ref.normal_axis
    d = np.asarray(points, float) - pos
    lam = (ref.grid.center[k] - pos[k]) / d[:, k]
    return pos + d * lam[:, None]
