"""A reconstruction run in a terminal: Ctrl-C stops it after the current iteration (a second
at once), a progress bar, and the summary printed at the end.  Shared by ``reconstruct``
(backend/cli/reconstruct.py) and the demo (experiments/demo.py), which sit above the solver."""
from __future__ import annotations

import signal
import sys
import threading

import numpy as np

from ..progress import Progress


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
