"""``flame-tomography reconstruct-sequence``: every frame of the scene's [sequence], each one
task on Dask; a thin layer over ``sequence.reconstruct_sequence``.

    flame-tomography reconstruct-sequence SCENE [--frames A:B[:S]] --out DIR [--scheduler ADDRESS | --workers N]
                                         [--warm-start] [--strict]
"""
from __future__ import annotations

import signal
import sys

from ..scene.scene import Scene
from ..solver import BACKENDS
from .args import DEVICE_HELP, positive_int
from .messages import warnings_to_stderr
from .reconstruct import settings_with_iterations


def add_parser(sub):
    q = sub.add_parser("reconstruct-sequence", help="reconstruct every frame of the scene's [sequence] on Dask",
                       description="Each frame one task on a Dask cluster (a local one by default); gains and "
                                   "noise models held for the sequence; one set of files per frame and "
                                   "sequence.json in OUT; a second run does only the frames not done.")
    q.add_argument("scene")
    q.add_argument("--frames", metavar="A:B[:S]", help="frames A to B included, step S (default: [sequence] "
                                                       "first, last, step)")
    q.add_argument("--out", required=True, help="output folder")
    where = q.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler (tcp://host:8786); "
                                                              "default: a local cluster on this machine")
    where.add_argument("--workers", type=positive_int, metavar="N",
                       help="worker processes of the local cluster (default 1: on a CPU, PoCL already runs "
                            "each frame on every core; the cores are shared between N workers); capped, with a "
                            "note, at the frames to do, the cores and the workers whose memory fits")
    q.add_argument("--warm-start", action="store_true",
                   help="start each frame from the previous frame's result (the frames then run one after "
                        "another: no parallelism)")
    q.add_argument("--strict", action="store_true", help="a frame missing for a camera is an error (default: "
                                                         "skipped and reported)")
    q.add_argument("--iterations", type=int, help="iterations per frame (default: [reconstruction].iterations)")
    q.add_argument("--backend", choices=BACKENDS, default="opencl")
    q.add_argument("--device", default=None, help=DEVICE_HELP)
    q.add_argument("--quiet", action="store_true", help="no progress lines (warnings and errors are printed)")
    q.set_defaults(func=cmd_reconstruct_sequence)


def cmd_reconstruct_sequence(args) -> int:
    from ..model.resources import check_reconstruction
    from .preflight import check_before_work
    warnings_to_stderr()                # the checks' warnings (a device skipped) as one line each too
    scene = Scene.load(args.scene)
    check_reconstruction(scene.cameras, scene.volume, "numpy" if args.backend == "csr" else args.backend,
                         args.device, scene.reconstruction.subsets)
    check_before_work(scene)            # its frames are scanned by the run, with --frames
    return run_sequence(args.scene, args.out, args.frames, args.scheduler, args.workers, args.warm_start,
                        args.strict, args.iterations, args.backend, args.device, args.quiet)


def run_sequence(scene_path, out, frames=None, scheduler=None, workers=None, warm_start=False, strict=False,
                 iterations=None, backend="auto", device=None, quiet=False) -> int:
    """Exit status: 0 every frame written (missing ones skipped with a warning), 2 a frame
    failed (each named with its reason on stderr; the others are written), 130 Ctrl-C."""
    from ..sequence.run import CtrlC
    with CtrlC() as ctrl_c:
        try:
            return _run(ctrl_c, scene_path, out, frames, scheduler, workers, warm_start, strict, iterations,
                        backend, device, quiet)
        except KeyboardInterrupt:               # before the frames' tasks (the gains' frames): nothing written
            print("cancelled", file=sys.stderr)
            return 130
        finally:
            if ctrl_c.interrupted:              # the process ends now: a further Ctrl-C must not cut that short
                ctrl_c.previous = signal.SIG_IGN


def _run(ctrl_c, scene_path, out, frames, scheduler, workers, warm_start, strict, iterations, backend, device,
         quiet) -> int:
    from ..sequence.run import reconstruct_sequence
    warnings_to_stderr()
    scene = Scene.load(scene_path)
    settings = settings_with_iterations(scene, iterations)
    run = reconstruct_sequence(scene, out, frames, workers=workers, scheduler=scheduler, warm_start=warm_start,
                               strict=strict, settings=settings, backend=backend, device=device,
                               progress=not quiet, extra={"scene": str(scene_path)}, ctrl_c=ctrl_c)
    print(f"frames written: {len(run.frames_done)} this run, {len(run.frames_skipped)} done before; "
          f"failed: {len(run.failed)}; missing: {len({m.frame for m in run.missing})}")
    print("held gains: " + ", ".join(f"{k} {v:.4f}" for k, v in run.gains.items()))
    print(f"sequence: {run.out / 'sequence.json'}")
    for frame, reason in sorted(run.failed.items()):
        print(f"error: frame {frame} failed: {reason}", file=sys.stderr)
    if run.cancelled:
        print("cancelled: run the same command again to do the remaining frames", file=sys.stderr)
        return 130
    return 2 if run.failed else 0
