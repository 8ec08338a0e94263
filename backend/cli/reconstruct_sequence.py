"""The ``reconstruct-sequence`` command: a thin layer over ``sequence.reconstruct_sequence``
(``cli.py`` parses the arguments)."""
from __future__ import annotations

import signal
import sys

from ..scene.scene import Scene
from .reconstruct import settings_with_iterations, warnings_to_stderr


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
