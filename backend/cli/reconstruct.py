"""The ``reconstruct`` command's run: measurements in, FISTA with a progress bar,
checkpoints and Ctrl-C handling, outputs and a summary out.  ``cli.py`` parses the
arguments; the demo (``experiments/demo.py``) reuses the console helpers."""
from __future__ import annotations

import dataclasses
import signal
import sys
import threading
import time
import warnings

import numpy as np

from ..files.io import OutputError
from ..files.output_set import CHECKPOINT, OutputSet
from ..files.outputs import RECONSTRUCTION_FILES, stage_reconstruction
from ..measurements.images import load_measurements
from ..progress import Progress
from ..scene.scene import Scene, SceneError
from ..solver import load_checkpoint, reconstruct, save_checkpoint

#: seconds between checkpoints at least (the last iteration is always saved)
CHECKPOINT_MIN_INTERVAL_S = 5.0


class Interrupts:
    """Ctrl-C while reconstructing: the first stops after the current iteration (through
    ``progress.cancel()``), a second stops at once; the last complete iterate is kept
    either way.  Before the first iteration (building, set-up) it stops at once.  Only the
    main thread can own the SIGINT handler, elsewhere this is a no-op."""

    def __init__(self, progress: Progress):
        self.progress = progress
        self.previous_handler = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.previous_handler = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        # before the first iteration of this run there is nothing to keep: stop at once
        # (model building and the set-up can take minutes on a large model)
        if self.progress.cancelled or self.progress.done == 0:
            raise KeyboardInterrupt
        self.progress.cancel()
        print("\ninterrupt: stopping after this iteration and saving it (Ctrl-C again to stop now)",
              file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        if self.previous_handler is not None:
            signal.signal(signal.SIGINT, self.previous_handler)
        return False


def reconstruct_progress(iterations: int, quiet: bool) -> Progress:
    return Progress(max(int(iterations), 0), "reconstruct", enabled=not quiet)


def print_summary(result, written: dict, stream=None) -> None:
    """Iterations, time per iteration, final cost, gains, restarts and the files written."""
    stream = stream or sys.stdout

    def line(text):
        print(text, file=stream)
    mean = np.mean(result.iteration_times) if result.iteration_times else float("nan")
    final_cost = result.cost[-1] if result.cost else result.initial_cost
    line(f"iterations: {result.iterations_done} ({'stopped early' if result.cancelled else 'done'}), "
         f"{mean:.3g} s per iteration, final cost {final_cost:.6g}")
    ref = result.info.get("reference_camera")
    line(f"gains g_c (camera c records g_c × the model's image; reference {ref}): "
         + ", ".join(f"{k} {v:.4f}" for k, v in result.gains.items()))
    noise = {k: m["noise"] for k, m in result.measurements.items() if m.get("noise")}
    if noise:
        def ppu(n):
            return "∞" if n["photons_per_unit"] is None else f"{n['photons_per_unit']:.4g}"
        line("noise: " + "; ".join(f"{k} read {n['read_noise']:.3g} ({n['read_noise_source']}), {ppu(n)} photons "
                                   f"per unit ({n['photons_per_unit_source']})" for k, n in noise.items()))
    sup = result.info.get("support") or {}
    if sup:
        line(f"support ({sup.get('mode')}): {sup.get('voxels')} voxels free ({100 * sup.get('fraction', 1):.1f} %)"
             + (f", {sup['unobserved_voxels']} seen by fewer than two cameras held at zero"
                if sup.get("unobserved_voxels") else ""))
    negative = {k: m.get("negative_pixels", 0) for k, m in result.measurements.items()}
    if any(negative.values()):
        line("negative pixels (read noise, used as data): " + ", ".join(f"{k} {n}" for k, n in negative.items()))
    if result.restarts:
        line(f"momentum restarts at iterations {result.restarts}")
    for name in ("recon.vdb", "recon.npy", "report.json", "cost.png", "mip.png"):
        if name in written["files"]:
            line(f"{name}: {written['files'][name]}")
    if written.get("vdb_note"):
        line(written["vdb_note"])


def warnings_to_stderr() -> None:
    """Print warnings as one ``warning: ...`` line each (no file and line number)."""
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"warning: {message}", file=sys.stderr)
    warnings.showwarning = show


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
