"""``flame-tomography simulate``: the images a scene's cameras would record of a volume (the
scene's phantom or ``--volume``), with optional shot and read noise.

    flame-tomography simulate SCENE [--volume FILE] [--out DIR] [--noise PHOTONS[,READ[,SEED]]]
"""
from __future__ import annotations

import argparse
import math
import re
import warnings
from pathlib import Path

from ..model.backends.opencl import in_use
from ..scene.scene import Scene
from .args import DEVICE_HELP
from .messages import print_warnings, setup_warnings, warnings_to_stderr

_UNSIGNED = re.compile(r"[0-9]+")


def _finite(text: str) -> float | None:
    try:
        v = float(text)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def parse_noise(text: str):
    """``PHOTONS[,READ[,SEED]]``: PHOTONS finite > 0, READ finite >= 0, SEED an integer >= 0
    written as one (1.7, -1, nan, inf are refused, never truncated or dropped)."""
    from ..simulate import Noise
    parts = [p.strip() for p in text.split(",")]
    expected = "expected PHOTONS[,READ[,SEED]] with PHOTONS a finite number > 0, READ a finite number >= 0 " \
               "and SEED an integer >= 0"
    if not 1 <= len(parts) <= 3:
        raise argparse.ArgumentTypeError(f"--noise {text!r}: {expected}")
    photons = _finite(parts[0])
    read = _finite(parts[1]) if len(parts) > 1 else 0.0
    seed = parts[2] if len(parts) > 2 else "0"
    if photons is None or photons <= 0:
        raise argparse.ArgumentTypeError(f"--noise {text!r}: PHOTONS {parts[0]!r}: {expected}")
    if read is None or read < 0:
        raise argparse.ArgumentTypeError(f"--noise {text!r}: READ {parts[1]!r}: {expected}")
    if not _UNSIGNED.fullmatch(seed):
        raise argparse.ArgumentTypeError(f"--noise {text!r}: SEED {seed!r}: {expected}")
    return Noise(photons, read, int(seed))


def add_parser(sub):
    s = sub.add_parser("simulate", help="images a scene's cameras would record of a volume")
    s.add_argument("scene")
    s.add_argument("--volume", type=Path, help="FILE.npy or FILE.vdb (default: the scene's [phantom])")
    s.add_argument("--out", default="out/simulate", help="output folder (default: out/simulate)")
    s.add_argument("--noise", type=parse_noise, help="PHOTONS[,READ[,SEED]]: Poisson noise at PHOTONS per unit "
                                                     "image value plus Gaussian read noise READ (photons rms)")
    s.add_argument("--backend", choices=("opencl", "numpy"), default="opencl")
    s.add_argument("--device", default=None, help=DEVICE_HELP)
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_simulate)


def cmd_simulate(args) -> int:
    from ..model.resources import check_cameras, check_phantom
    from ..progress import Progress
    from ..simulate import SimulationWarning, open_simulation_output, simulate, write_outputs
    warnings_to_stderr()
    scene = Scene.load(args.scene)
    if args.volume is None and not scene.phantom.file:      # refused before any warning or work
        fine = scene.volume.refined(scene.phantom.supersample)
        check_phantom(fine)
        check_cameras(scene.cameras, fine, args.backend, args.device)
    found = setup_warnings(scene)
    print_warnings(found)
    with open_simulation_output(args.out) as outset:      # writable and not in use: before simulating
        progress = Progress(len(scene.cameras), "simulate", enabled=not args.quiet)
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", SimulationWarning)
                images, timings = simulate(scene, args.volume, args.noise, backend=args.backend,
                                           device=args.device, progress=progress)
        finally:
            progress.close()
        for w in caught:                                   # others (numpy's, files') are shown as they were
            if issubclass(w.category, SimulationWarning):
                found.append(str(w.message))
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
        # the manifest's "warnings": the set-up warnings and the degenerate images, as printed
        manifest = write_outputs(scene, images, timings, outset,
                                 {"noise": vars(args.noise) if args.noise else None, "scene": str(args.scene),
                                  "warnings": found, "compute": in_use(args.device)})
    out = Path(args.out)
    for name in images:
        print(f"{name}: {out / (name + '.exr')}  (preview {out / (name + '.png')})")
    print(f"manifest: {manifest}")
    return 0
