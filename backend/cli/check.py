"""``flame-tomography check``: validate a scene file (every key, the geometry, the memory each
camera's model needs, what the verbs refuse about its files) and print its set-up warnings;
builds nothing.

    flame-tomography check SCENE [--images DIR] [--backend opencl|numpy|csr]
"""
from __future__ import annotations

import warnings
from pathlib import Path

from ..scene.scene import Scene
from .args import DEVICE_HELP
from .messages import setup_warnings


def add_parser(sub):
    c = sub.add_parser("check", help="validate a scene file and print its set-up warnings (builds nothing)",
                       description="Every key, the geometry, the memory each camera's model needs and what "
                                   "reconstruct and reconstruct-sequence refuse about the files the scene "
                                   "names (support, weights, images, [sequence] frames) and its subsets are "
                                   "checked; exit status 0 when valid, 2 with one line naming the key or "
                                   "file when not.")
    c.add_argument("scene")
    c.add_argument("--images", type=Path, help="also check the images reconstruct --images would read from "
                                               "this folder (default: those the scene names)")
    c.add_argument("--backend", choices=("opencl", "numpy", "csr"), default="opencl",
                   help="the back-end whose memory needs are checked (default opencl)")
    c.add_argument("--device", default=None, help=DEVICE_HELP)
    c.set_defaults(func=cmd_check)


def cmd_check(args) -> int:
    """Validate a scene (every key, the geometry, the memory each camera's model needs on the
    chosen back-end, and what the verbs refuse about its files: ``preflight``) and print the
    set-up warnings; builds nothing."""
    from ..model.resources import ResourceError, check_cameras, check_phantom, gib
    from .preflight import check_before_work
    scene = Scene.load(args.scene)
    estimates = check_cameras(scene.cameras, scene.volume, args.backend, args.device)
    with warnings.catch_warnings():          # printed below with the set-up warnings, on stdout
        warnings.simplefilter("ignore")
        files = check_before_work(scene, images=True, images_dir=args.images, sequence=scene.sequence is not None)
    found = setup_warnings(scene) + files
    if not scene.phantom.file:          # simulate images the phantom on a finer grid
        fine = scene.volume.refined(scene.phantom.supersample)
        try:
            check_phantom(fine)
            check_cameras(scene.cameras, fine, "numpy" if args.backend == "numpy" else "opencl", args.device)
        except ResourceError as e:
            found.append(f"simulate from the phantom (phantom.supersample = {scene.phantom.supersample}) "
                         f"would be refused: {e}")
    print(f"{args.scene}: valid; {len(scene.cameras)} camera(s), volume {list(scene.volume.shape)} voxels")
    for est in estimates:
        where = f"{gib(est.device_bytes)} on the device, " if est.device_parts else ""
        print(f"  {est.camera}: model about {where}{gib(est.host_bytes)} on the host to build")
    for w in found:
        print(f"warning: {w}")
    return 0
