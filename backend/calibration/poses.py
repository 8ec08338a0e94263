"""Camera poses (and intrinsics) from images of a calibration target, with OpenCV
(docs/calibration.md): ``calibrate_cameras``, and ``write_calibration`` of what
it found.

One pose of the board seen by every camera gives each camera's pose in the world frame the
target file fixes (``solvePnP``; the camera as OpenCV sees it: ``pose_geometry``); with
``intrinsics`` more poses give ``D``, the offset and the radial distortion
(``calibrateCamera``), the distortion only reported (the model has none; ``undistort`` writes
corrected images).  A plenoptic camera has no pinhole ``K``: its pose comes from a refocused
image of the board (``plenoptic_poses``).

Every calibrated pose is checked for plausibility (``plausibility.check_plausible``: in front
of the board, within ``MAX_MOVE_FRACTION`` and ``MAX_TURN_DEG`` of the nominal pose, still
seeing the volume) and carries its standard deviations (``uncertainty.pose_uncertainty``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..model.cameras import PlenopticCamera, SingleLensCamera
from .camera_calibration import CameraCalibration
from .corners import Detection, camera_image, detect_in_folder, subpixel_corners
from .output_files import check_output_scene, open_calibration_output, rebased, report_folder, scene_family, write_png
from .plausibility import BOUNDS, check_target_in_view, checked
from .plenoptic_poses import calibrate_plenoptic
from .pose_geometry import (
    CalibrationError,
    camera_matrix,
    intrinsics_from_matrix,
    opencv,
    pose_from_opencv,
    world_to_opencv,
)
from .target import MIN_CORNERS, Target, TargetError
from .uncertainty import pose_uncertainty

if TYPE_CHECKING:
    from ..scene.scene import Scene


# -- the calibration ------------------------------------------------------------------------------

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
    cv2 = opencv()
    names = list(cameras) if cameras else [c.name for c in scene.cameras]
    skipped = _check_request(scene, target, names, bool(cameras), intrinsics)
    done: dict[str, CameraCalibration] = {}
    for name in names:
        cam = scene.camera(name)
        if isinstance(cam, PlenopticCamera):
            done[name] = checked(calibrate_plenoptic(scene, name, Path(images), target, cam, backend, device),
                                 target, scene.volume)
        elif isinstance(cam, SingleLensCamera):
            done[name] = checked(_calibrate_single_lens(cv2, scene, name, Path(images), target, cam, intrinsics),
                                 target, scene.volume)
    return Calibration(_calibrated_scene(scene, done), done, skipped, target)


def _check_request(scene, target: Target, names: list[str], named: bool, intrinsics: bool) -> dict[str, str]:
    """Refuse, before any image, a calibration that cannot be made: the board out of the nominal
    cameras' view, ``intrinsics`` without more poses, or a camera ``named`` on the command line
    whose kind has no pose from the target.  Returns the cameras left as they were, and why."""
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
            if named:
                raise CalibrationError(f"camera {name!r}: {why}")
            skipped[name] = why
    return skipped


def _calibrate_single_lens(cv2, scene, name: str, images: Path, target: Target, cam: SingleLensCamera,
                           intrinsics: bool) -> CameraCalibration:
    """One single-lens camera's pose (and with ``intrinsics`` its detector) from the corners in
    its image, with the pose's uncertainty."""
    det = detect_in_folder(scene, name, images, target, cam, "--images", True)
    if det.count < MIN_CORNERS:
        raise CalibrationError(f"camera {name!r}: only {det.count} corners of the board found in {det.source}; a "
                               f"pose needs at least {MIN_CORNERS}: use a board with more squares")
    K, dist = camera_matrix(cam), np.zeros(5)
    found = None
    new_cam = cam
    if intrinsics:
        dets = [det] + [detect_in_folder(scene, name, p.images, target, cam, f"[[target.pose]] {k + 1} images", False)
                        for k, p in enumerate(target.poses)]
        rms, K, dist = _intrinsics(cv2, cam, dets)
        found, new_cam = _intrinsics_found(cam, K, dist, rms, len(dets))
    R, t, res = _solve_pose(cv2, det, target, cam, K, dist)
    if det.spacing > 0:
        # once more from where the fitted pose puts the corners: a corner the first search placed
        # pixels off (small squares) then starts inside cornerSubPix's reach
        det = dataclasses.replace(det, pixels=subpixel_corners(cv2, det.image, det.pixels + res, det.spacing))
        R, t, res = _solve_pose(cv2, det, target, cam, K, dist)
    new_cam = dataclasses.replace(new_cam, **pose_from_opencv(R, t, cam))
    err = np.linalg.norm(res, axis=1)
    unc = pose_uncertainty(cv2, target.to_world(det.board_xy), res, R, t, K, dist, scene.volume, cam)
    if intrinsics:
        unc["method"] += ("; given the intrinsics found (their own uncertainty is not included: a detector "
                          "distance off by 0.1 % moves the camera by 0.1 % of its distance along its axis)")
    return CameraCalibration(name, cam, new_cam, det, float(np.sqrt(np.mean(err ** 2))), float(err.max()), res,
                             found, dist, K, uncertainty=unc)


def _intrinsics_found(cam: SingleLensCamera, K, dist, rms: float, poses: int) -> tuple[dict, SingleLensCamera]:
    """The report's ``intrinsics`` of ``calibrateCamera``'s ``K`` and distortion, and ``cam``
    with the detector distance and offset they give."""
    found = intrinsics_from_matrix(K, cam)
    new_cam = dataclasses.replace(cam, detector_distance=round(found["detector_distance"], 6),
                                  detector_offset=(round(found["detector_offset"][0], 6),
                                                   round(found["detector_offset"][1], 6)))
    report = {"detector_distance": found["detector_distance"],
              "detector_offset_mm": list(found["detector_offset"]),
              "principal_point_px": [float(K[0, 2]), float(K[1, 2])],
              "principal_point_offset_px": [float(K[0, 2] - (cam.pixels[0] - 1) / 2),
                                            float(K[1, 2] - (cam.pixels[1] - 1) / 2)],
              "focal_px": [float(K[0, 0]), float(K[1, 1])],
              "radial_distortion": {"k1": float(dist[0]), "k2": float(dist[1])},
              "calibrate_rms_px": rms, "poses": poses,
              "nominal_detector_distance": cam.detector_distance}
    return report, new_cam


def _calibrated_scene(scene, done: dict[str, CameraCalibration]):
    """``scene`` with the calibrated cameras of ``done`` (each checked as a scene's camera)."""
    from ..scene.scene import Scene
    new_cameras = [done[c.name].calibrated if c.name in done else c for c in scene.cameras]
    calibrated = Scene(scene.volume, new_cameras, scene.phantom, scene.reconstruction, dict(scene.measurements),
                       scene.source, scene.base_dir)
    for c in new_cameras:
        calibrated._check_geometry(c)
    return calibrated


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


# -- writing ---------------------------------------------------------------------------------

def corner_picture(cal: CameraCalibration) -> np.ndarray:
    """A colour picture (BGR) of the searched image with the detected corners (green
    crosses, the first one red) and the calibrated pose's reprojections (blue circles)."""
    cv2 = opencv()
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


def undistorted(calibration: Calibration, images) -> dict:
    """{camera: float32 image}: each calibrated camera's image in ``images`` with the radial
    distortion found by ``--intrinsics`` removed (same ``K``)."""
    cv2 = opencv()
    out = {}
    for name, cal in calibration.cameras.items():
        if cal.distortion is None or cal.intrinsics is None:
            continue
        img, _ = camera_image(calibration.scene, name, Path(images), "--undistort")
        K = camera_matrix(cal.calibrated)
        out[name] = cv2.undistort(img.astype(np.float32), cal.K, cal.distortion, None, K)
    return out


def calibration_family(out: Path, scene) -> set[str]:
    """Every file a ``calibrate-cameras`` set written to ``out`` may hold (a camera's old
    corner picture goes with the old set)."""
    names = [c.name for c in scene.cameras]
    return scene_family(out, ["report.json"] + [f"corners_{n}.png" for n in names]
                        + [f"undistorted/{n}.exr" for n in names])


def _scene_text(scene, out: Path) -> str:
    """The scene file's text of ``scene`` written to ``out`` (its relative paths rebased), once it reads back."""
    from ..scene.scene import Scene, dumps_toml
    d = rebased(scene.to_dict(), scene.base_dir, out.parent)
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
        written[f"corners_{name}"] = outset.write(f"{folder}/corners_{name}.png", lambda p, pic=pic: write_png(p, pic))
    if undistort is not None:
        for name, img in undistorted(calibration, undistort).items():
            written[f"undistorted_{name}"] = outset.write(f"{folder}/undistorted/{name}.exr",
                                                          lambda p, img=img: write_image(p, img))
        report["undistorted"] = {k: str(v) for k, v in written.items() if k.startswith("undistorted_")}
    written["report"] = outset.write(f"{folder}/report.json", lambda p: write_json(p, report))
    outset.commit()
    return written
