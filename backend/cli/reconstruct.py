"""``flame-tomography reconstruct``: its arguments, the checks before any work, and the run:
measurements in, FISTA with a progress bar, checkpoints and Ctrl-C handling (solver/console.py),
outputs and a summary out."""
from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from ..files.io import OutputError
from ..files.output_set import CHECKPOINT, OutputSet
from ..files.outputs import RECONSTRUCTION_FILES, stage_reconstruction
from ..measurements.images import load_measurements
from ..scene.scene import Scene, SceneError
from ..solver import BACKENDS, load_checkpoint, reconstruct, save_checkpoint
from ..solver.console import Interrupts, print_summary, reconstruct_progress
from .args import DEVICE_HELP
from .messages import print_warnings, setup_warnings, warnings_to_stderr

#: seconds between checkpoints at least (the last iteration is always saved)
CHECKPOINT_MIN_INTERVAL_S = 5.0


def add_parser(sub):
    r = sub.add_parser("reconstruct", help="reconstruct the emission volume from camera images",
                       description="FISTA reconstruction with camera gains (paper §V).")
    r.add_argument("scene")
    r.add_argument("--images", type=Path, help="folder with <camera>.exr|.tif|.png for each camera "
                                               "(over [camera.measurement].image)")
    r.add_argument("--out", default="out/reconstruct", help="output folder (default: out/reconstruct)")
    r.add_argument("--iterations", type=int, help="total iterations (default: [reconstruction].iterations)")
    r.add_argument("--resume", action="store_true", help=f"continue from OUT/{CHECKPOINT}")
    r.add_argument("--backend", choices=BACKENDS, default="auto",
                   help="auto (default: per camera matrix-free or assembled, whichever the memory and time "
                        "estimates favour; report.json says which and why), opencl (matrix-free), assembled "
                        "(float32 matrices built in seconds, cached on disk), numpy (float64 reference) or "
                        "csr (float64 scipy matrices from the reference)")
    r.add_argument("--device", default=None, help=DEVICE_HELP)
    r.add_argument("--absolute", action="store_true",
                   help="read [reconstruction] beta, l1 and delta as absolute values of the cost; by default "
                        "they are unit-free: beta a prior on the flame (neighbour voxels differ by about "
                        "level/sqrt(beta), level the flame's bright level read from the images), l1 in units of "
                        "the data curvature median(D) times the level, delta in units of the level")
    r.add_argument("--allow-negative", action="store_true",
                   help="no effect, kept for old command lines: negative pixel values (read noise) "
                        "are always accepted and counted in report.json")
    r.add_argument("--checkpoint-every", type=int, default=5, metavar="N",
                   help="write the checkpoint every N iterations, at most every 5 s, and at the end "
                        "(default 5)")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=cmd_reconstruct)


def cmd_reconstruct(args) -> int:
    from ..model.resources import check_reconstruction
    from .preflight import check_before_work
    scene = Scene.load(args.scene)
    # every model, and all of them with the solver together, before the first is built
    checked = {"csr": "numpy", "assembled": "numpy", "auto": "opencl"}.get(args.backend, args.backend)
    check_reconstruction(scene.cameras, scene.volume, checked, args.device, scene.reconstruction.subsets)
    check_before_work(scene)            # the files and settings `check` refuses; its warnings come with the run
    warnings_to_stderr()
    print_warnings(setup_warnings(scene))
    return run_reconstruct(args.scene, images=args.images, out=args.out, iterations=args.iterations,
                           resume=args.resume, backend=args.backend, device=args.device, absolute=args.absolute,
                           checkpoint_every=args.checkpoint_every,
                           quiet=args.quiet)


def settings_with_iterations(scene: Scene, iterations: int | None):
    """The scene's reconstruction settings, with ``--iterations`` when given."""
    if iterations is None:
        return scene.reconstruction
    if iterations < 1:
        raise SceneError(f"--iterations {iterations}: expected an integer >= 1")
    return dataclasses.replace(scene.reconstruction, iterations=iterations)


def run_reconstruct(scene_path, images=None, out="out/reconstruct", iterations: int | None = None,
                    resume: bool = False, backend: str = "auto", device=None, absolute: bool = False,
                    checkpoint_every: int = 5, quiet: bool = False) -> int:
    """``flame-tomography reconstruct``; returns the exit status (130 when interrupted)."""
    warnings_to_stderr()
    scene = Scene.load(scene_path)
    settings = settings_with_iterations(scene, iterations)
    # the output folder before any computing: writable, not in use by another run, and
    # what a killed run left there recovered (output_set); its checkpoints live in the staging area
    outset = OutputSet(out, RECONSTRUCTION_FILES, resume=resume).open()
    out = outset.target
    try:
        data = load_measurements(scene, images)
        state = None
        if resume:
            staged = outset.staging / CHECKPOINT         # the latest one of a run that did not finish
            source = staged if staged.is_file() else out / CHECKPOINT
            state = load_checkpoint(source)              # reconstruct() checks that it matches
            print(f"resuming after iteration {state.iteration} from {source}")
        done = state.iteration if state is not None else 0
        progress = reconstruct_progress(settings.iterations - done, quiet)
        last_saved = 0.0

        def checkpoint(st):                # every N iterations, at most every 5 s, and at the end
            nonlocal last_saved
            now = time.perf_counter()
            if st.final or now - last_saved >= CHECKPOINT_MIN_INTERVAL_S:
                try:
                    save_checkpoint(outset.path(CHECKPOINT), st)
                except OutputError as e:           # name the file the user knows, not the staging area
                    raise OutputError(f"{out / CHECKPOINT}: cannot write ({e.reason})", out / CHECKPOINT,
                                      e.reason) from None
                last_saved = now
        try:
            with Interrupts(progress):
                result = reconstruct(scene, data, settings=settings, backend=backend, device=device,
                                     progress=progress, resume=state, checkpoint=checkpoint,
                                     checkpoint_every=checkpoint_every, relative=not absolute)
        finally:
            progress.close()
        written = stage_reconstruction(scene, result, outset,
                                       extra={"scene": str(scene_path), "images": str(images) if images else None,
                                              "checkpoint": str(out / CHECKPOINT)})
        outset.commit()                    # the new set replaces the old one as a whole
    finally:
        outset.close()
    print_summary(result, written)
    if result.cancelled:
        print(f"interrupted after iteration {result.iterations_done}: the last complete iterate is saved; "
              f"continue with: flame-tomography reconstruct {scene_path} --out {out} --resume"
              + (f" --images {images}" if images else ""), file=sys.stderr)
        return 130
    return 0
