"""What the FISTA loop calls besides the maths: progress and cancel, checkpoints, timing.

``solve`` calls every callback's ``after_iteration(run)`` once per committed iteration
(in order; the run stops after the iteration when any returns True) and
``at_end(run)`` once when the loop is over (done, cancelled or interrupted).  ``run``
(``run.Run``) holds the committed iterate, the histories and ``state()``.
"""
from __future__ import annotations

import time

from ..progress import Cancelled


class SolverCallback:
    """Base class: does nothing, never stops the run."""

    def after_iteration(self, run) -> bool:
        return False

    def at_end(self, run) -> None:
        pass


class ProgressCallback(SolverCallback):
    """Steps a ``Progress`` once per iteration (message: the cost) and stops the run when it
    was cancelled (``Progress.cancel()``, from the panel or the first Ctrl-C), keeping the
    iteration just committed."""

    def __init__(self, progress):
        self.progress = progress

    def after_iteration(self, run) -> bool:
        try:
            self.progress.step(f"cost {run.iterate.cost:.5g}")
        except Cancelled:               # cancelled during the iteration
            return True
        return self.progress.cancelled  # cancelled by a step callback


class CheckpointCallback(SolverCallback):
    """``checkpoint(state)`` every ``every`` iterations and once at the end (``state.final``)."""

    def __init__(self, checkpoint, every: int = 5):
        self.checkpoint, self.every = checkpoint, max(1, int(every))

    def after_iteration(self, run) -> bool:
        if run.iterate.n % self.every == 0:
            self.checkpoint(run.state())
        return False

    def at_end(self, run) -> None:
        state = run.state()
        state.final = True
        self.checkpoint(state)


class PhaseTimer:
    """Seconds spent per phase of the iteration (the update steps call ``lap``).  Each lap
    waits for the device first, so the time lands in the phase that queued the work."""

    PHASES = ("setup_s", "forward_s", "adjoint_s", "update_s", "cost_s")

    def __init__(self, arrays):
        self.arrays = arrays
        self.totals = dict.fromkeys(self.PHASES, 0.0)

    @staticmethod
    def now() -> float:
        return time.perf_counter()

    def lap(self, phase: str, since: float) -> float:
        """Add the time from ``since`` to now to ``phase``; returns now."""
        self.arrays.finish()
        t = time.perf_counter()
        self.totals[phase] += t - since
        return t
