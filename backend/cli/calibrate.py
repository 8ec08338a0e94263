"""``flame-tomography calibrate``: a plenoptic camera's microlens array from a white image
(docs/calibration.md).

    flame-tomography calibrate WHITE [--dark D] --scene SCENE --camera NAME [--out OUT.toml]
        [--target IMG --target-distance MM]

Writes OUT.toml (default: SCENE's stem + ``_calibrated.toml``; never over SCENE) and OUT's
``<stem>_calibration/`` folder: ``report.json`` (the fitted values, their uncertainties and
the fit's residuals), ``<camera>_weights.exr`` and ``<camera>_white.png``, as one set
(``output_set``); the arguments and the output folder are checked before an image is read.
"""
from __future__ import annotations

from pathlib import Path


def _dark(text: str):
    """A dark frame's path, or a constant dark level (a finite number)."""
    import argparse
    import math
    try:
        value = float(text)
    except ValueError:
        return text
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"the dark level must be a finite number (sensor counts) or a dark "
                                         f"frame's file, not {text!r}")
    return value


def _distance(text: str) -> float:
    import argparse
    import math
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"it must be a positive distance in mm (the target plane's distance in "
                                         f"front of the main lens), not {text!r}")
    return value


def add_parser(sub) -> None:
    c = sub.add_parser("calibrate", help="a plenoptic camera's microlens array (pitch, rotation, offset, distance) "
                                         "from a white image, into a new scene file",
                       description="Finds the microimage centres of WHITE (a uniform diffuser filling the main "
                                   "lens) to sub-pixel accuracy, fits the lattice (pitch, rotation, offset and, "
                                   "where the vignetting shows it, the main lens's axis), finds hot and dead "
                                   "pixels, and with --target the main lens-array distance and which lattice "
                                   "sites carry which focal length; writes the calibrated scene to OUT and the "
                                   "report, weights image and picture to OUT's <stem>_calibration/ folder.")
    c.add_argument("white", help="the white image (TIFF, PNG or EXR; as the camera writes it)")
    c.add_argument("--dark", type=_dark, default=None, help="a dark frame (same exposure, lens capped) or a "
                                                             "constant dark level in sensor counts (default: the "
                                                             "scene's [camera.measurement] dark or dark_level)")
    c.add_argument("--scene", required=True, help="the scene file with the camera's nominal array")
    c.add_argument("--camera", required=True, help="the plenoptic camera's name in the scene")
    c.add_argument("--out", type=Path, default=None, help="the calibrated scene file to write (default: "
                                                           "<scene stem>_calibrated.toml beside the scene)")
    c.add_argument("--target", default=None, help="an image of a textured plane perpendicular to the camera's "
                                                  "axis: calibrates the main lens-array distance")
    c.add_argument("--target-distance", type=_distance, default=None, metavar="MM",
                   help="the target plane's distance in front of the main lens (mm)")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_calibrate)


def _file(flag: str, path, what: str) -> None:
    from ..calibration.lattice import MicrolensCalibrationError
    if path is not None and not Path(path).is_file():
        state = "is a folder" if Path(path).is_dir() else "does not exist"
        raise MicrolensCalibrationError(f"{flag} {str(path)!r} {state}; give {what}")


def cmd_calibrate(args) -> int:
    from ..calibration.lattice import MicrolensCalibrationError
    from ..calibration.microlens import calibrate_white, check_white_arguments, white_family
    from ..calibration.output_files import check_output_scene, open_calibration_output
    from ..progress import Progress
    from ..scene.scene import Scene
    # every argument checked, and the output folder locked and probed, before an image is read
    if (args.target is None) != (args.target_distance is None):
        raise MicrolensCalibrationError("--target and --target-distance go together: the target image and its "
                                        "distance in front of the main lens (mm)")
    scene = Scene.load(args.scene)
    scene.camera(args.camera)                         # an unknown name: one line listing the cameras
    check_white_arguments(scene.camera(args.camera), args.target, args.target_distance)
    _file("white image", args.white, "the white image's file")
    _file("--dark", None if isinstance(args.dark, float) else args.dark, "a dark frame's file or a constant dark level")
    _file("--target", args.target, "the target image's file")
    out = args.out if args.out is not None else Path(args.scene).with_name(Path(args.scene).stem + "_calibrated.toml")
    out = check_output_scene(out, args.scene, MicrolensCalibrationError)
    # files given on the command line are relative to the working folder (the API's to the scene's)
    here = [None if v is None or isinstance(v, float) else str(Path(v).resolve())
            for v in (args.white, args.dark, args.target)]
    dark = args.dark if isinstance(args.dark, float) else here[1]
    with open_calibration_output(out, white_family(out, scene), MicrolensCalibrationError) as outset:
        progress = Progress(7, "calibrate", enabled=not args.quiet)
        try:
            cal = calibrate_white(scene, args.camera, here[0], dark, here[2], args.target_distance, progress)
        finally:
            progress.close()
        written = cal.write(args.scene, out, outset)
    r = cal.report()
    m, lat, res = r["microlens_array"], r["lattice"], r["residual_px"]
    print(f"{args.camera}: {r['microimages']['used']} microimages, residual {res['rms']:.3f} px rms (max "
          f"{res['max']:.3f}); pitch {m['pitch']:.6f} ± {m['pitch_sigma']:.1e} mm, rotation {m['rotation']:+.4f} ± "
          f"{m['rotation_sigma']:.4f} deg, offset [{1e3 * m['offset'][0]:+.2f}, {1e3 * m['offset'][1]:+.2f}] µm "
          f"(± {max(m['offset_sigma_um']):.2f}), microimage spacing {lat['spacing_px']:.4f} px")
    if r["target"] is not None:
        print(f"distance_from_lens {m['distance_from_lens']:.3f} mm from the target "
              f"(nominal {m['nominal']['distance_from_lens']})")
    else:
        d = r["distance_from_spacing"]
        print(f"distance_from_lens kept at {m['distance_from_lens']} mm; the nominal pitch would give "
              f"{d['distance_from_lens_mm']:.3f} ± {d['sigma_mm']:.3f} mm (± {d['per_1e-4_pitch_error_mm']:.3f} mm "
              f"per 1e-4 of pitch error): give --target for a calibrated distance")
    print(f"main lens axis: {r['main_lens_axis']['note']}")
    print("pixels removed: " + (", ".join(f"{k} {v}" for k, v in r["pixels_removed"].items()) or "none"))
    print(f"scene: {written['scene']}")
    print(f"report: {written['report']}")
    return 0
