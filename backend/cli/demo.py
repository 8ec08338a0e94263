"""``flame-tomography demo``: the bundled three-camera scene's phantom traced by the independent
tracer, recorded with gains and noise, reconstructed with the defaults and compared with the
phantom (the work is in ``experiments/demo.py``, imported only when the demo runs).

    flame-tomography demo [--out DIR] [--iterations N] [--photons P]
"""
from __future__ import annotations

from ..solver import BACKENDS
from .args import DEVICE_HELP
from .messages import warnings_to_stderr


def add_parser(sub):
    d = sub.add_parser("demo", help="trace the bundled three-camera scene's phantom with the independent "
                                    "tracer, record it with gains and noise, reconstruct it with the defaults, "
                                    "and print the quality against the phantom")
    d.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    d.add_argument("--iterations", type=int, default=None)
    d.add_argument("--photons", type=float, default=5000.0,
                   help="photons at each camera's brightest pixel (Poisson noise; default 5000)")
    d.add_argument("--backend", choices=BACKENDS, default="auto")
    d.add_argument("--device", default=None, help=DEVICE_HELP)
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)


def cmd_demo(args) -> int:
    from ...experiments.demo import run_demo
    warnings_to_stderr()
    report = run_demo(args.out, args.backend, args.device, args.iterations, args.photons, quiet=args.quiet)
    return 130 if report["result"].cancelled else 0
