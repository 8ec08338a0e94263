"""``flame-tomography calibrate-cameras``: camera poses (and intrinsics) from images of a
calibration target, optionally refined from flame images (docs/calibration.md).

    flame-tomography calibrate-cameras SCENE --images DIR --target TARGET.toml --out OUT.toml
        [--cameras a,b] [--intrinsics] [--undistort IMAGES_DIR] [--refine-from-flame IMAGES_DIR]

Writes OUT.toml (the scene with the new poses; never over SCENE) and OUT's
``<stem>_calibration/`` folder: ``report.json`` (reprojection error per camera, the pose
changes with their standard deviations, warnings, intrinsics) and ``corners_<camera>.png``,
as one set (``output_set``).  Implausible poses (behind the board, swapped sides, the
volume out of view) are refused with the reason and nothing is written.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"--cameras {text!r}: expected camera names separated by commas")
    return names


def add_parser(sub) -> None:
    c = sub.add_parser("calibrate-cameras", help="camera poses (and intrinsics) from images of a checkerboard or "
                                                 "ChArUco target, into a new scene file",
                       description="Finds the target's corners (OpenCV, sub-pixel) in DIR/<camera>.png|tif|exr, "
                                   "estimates each camera's pose (plenoptic: from a refocused image) in the world "
                                   "frame the target file fixes, and writes the scene with the new position, "
                                   "look_at and up to OUT; the report (reprojection error per camera, each pose's "
                                   "standard deviations, pictures of the corners) goes to OUT's <stem>_calibration/ "
                                   "folder. A pose behind the board, moved by more than 20 % of its distance to the "
                                   "volume, turned by more than 10° or no longer seeing the volume is refused, and "
                                   "nothing is written.")
    c.add_argument("scene")
    c.add_argument("--images", type=Path, required=True, help="folder of <camera>.png|tif|exr: the target in the "
                                                               "pose of [target] (upright images)")
    c.add_argument("--target", type=Path, required=True, help="the target file (TOML: [target], [[target.pose]])")
    c.add_argument("--out", type=Path, required=True, help="the calibrated scene file to write (not SCENE)")
    c.add_argument("--cameras", type=_names, default=None, help="only these cameras, comma-separated (default: every "
                                                                  "camera)")
    c.add_argument("--intrinsics", action="store_true", help="also the detector distance, the principal-point offset "
                                                              "(detector.offset) and the radial distortion (reported), "
                                                              "from every pose of the target ([[target.pose]])")
    c.add_argument("--undistort", type=Path, default=None, metavar="IMAGES_DIR",
                   help="with --intrinsics: write these images with the radial distortion removed to "
                        "<stem>_calibration/undistorted/")
    c.add_argument("--refine-from-flame", type=Path, default=None, metavar="IMAGES_DIR",
                   help="then refine the poses (six numbers per camera, the reference camera fixed) so that a "
                        "reconstruction from these flame images fits them best; misfit before and after reported")
    c.add_argument("--backend", choices=("opencl", "numpy"), default="opencl",
                   help="the model's back-end for the plenoptic cameras' refocusing and --refine-from-flame")
    c.add_argument("--device", default=None, help="OpenCL device for the refocusing and --refine-from-flame")
    c.set_defaults(func=cmd_calibrate)


def _folder(flag: str, path: Path | None, what: str) -> None:
    from ..calibration.pose_geometry import CalibrationError
    if path is not None and not path.is_dir():
        state = "is a file" if path.exists() else "does not exist"
        raise CalibrationError(f"{flag} {str(path)!r} {state}; give the folder of {what}")


def cmd_calibrate(args) -> int:
    import sys

    from ..calibration.output_files import check_output_scene, open_calibration_output
    from ..calibration.plausibility import check_target_in_view
    from ..calibration.pose_geometry import CalibrationError
    from ..calibration.poses import calibrate_cameras, calibration_family, write_calibration
    from ..calibration.target import load_target
    from ..scene.scene import Scene
    # every argument checked, and the output folder locked and probed, before an image is read
    scene = Scene.load(args.scene)
    target = load_target(args.target)
    if args.undistort is not None and not args.intrinsics:
        raise CalibrationError("--undistort needs --intrinsics (the distortion is found from the target's poses)")
    if args.cameras:
        for n in args.cameras:
            scene.camera(n)                               # an unknown name: one line listing the cameras
    _folder("--images", args.images, "<camera>.png|tif|exr images of the target")
    _folder("--undistort", args.undistort, "images to undistort")
    _folder("--refine-from-flame", args.refine_from_flame, "flame images")
    out = check_output_scene(args.out, args.scene)
    check_target_in_view(scene, target, args.cameras or scene.camera_names)
    with open_calibration_output(out, calibration_family(out, scene)) as outset:
        cal = calibrate_cameras(scene, args.images, target, args.cameras, args.intrinsics, args.backend, args.device)
        refined = None
        if args.refine_from_flame is not None:
            from ..calibration.refine import refine_from_images
            refined = refine_from_images(cal.scene, args.refine_from_flame, backend=args.backend, device=args.device)
            cal.scene = refined.scene
        written = write_calibration(cal, args.scene, out, args.undistort,
                                    extra={"refinement": refined.report()} if refined else None, outset=outset)
    for name, c in cal.cameras.items():
        print(camera_line(name, c))
    for name, why in cal.skipped.items():
        print(f"{name}: left as it was ({why})")
    for w in cal.warnings():
        print(f"warning: {w}", file=sys.stderr)
    if refined is not None:
        print(f"refined from flame images: misfit {refined.misfit_before:.6g} -> {refined.misfit_after:.6g}")
    print(f"scene: {written['scene']}")
    print(f"report: {written['report']}")
    return 0


def camera_line(name: str, c) -> str:
    """One camera's printed summary: corners, reprojection error, the pose change with its
    standard deviation (1σ) and whether it is significant."""
    r = c.report()
    u = r.get("uncertainty") or {}
    sd_dir = u.get("direction_sigma_deg")
    moved = f"moved {r['position_change_mm']:.2f} mm"
    turned = f"turned {r['direction_change_deg']:.3f}°"
    if u:
        moved += f" ± {u['position_sigma_norm_mm']:.2f} mm"
        turned += f" ± {sd_dir:.3f}°" if sd_dir is not None else " (direction kept)"
    line = (f"{name}: {c.detection.count} corners, reprojection rms {c.reprojection_rms:.3f} px "
            f"(max {c.reprojection_max:.3f}); {moved}, {turned}")
    if u:
        line += (f" (1σ; lines of sight in the volume ± {u['sight_sigma_mm']:.3f} mm; "
                 + ("a significant change)" if u["change_significant"] else "within 3σ of the nominal pose)"))
    if c.plenoptic:
        line = line.replace(" px", " refocused px", 1) + (f"; corners {c.plenoptic['corner_rms_mm']:.3f} mm rms "
                                                            f"(nominal distance kept)")
    if c.intrinsics:
        i = c.intrinsics
        line += (f"; detector distance {i['detector_distance']:.4f} mm, principal point offset "
                 f"{i['principal_point_offset_px'][0]:+.2f}, {i['principal_point_offset_px'][1]:+.2f} px, "
                 f"k1 {i['radial_distortion']['k1']:+.3g}")
    return line
