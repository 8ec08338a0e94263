"""The FISTA loop with its callbacks (``solve``) and the one-call ``reconstruct``."""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..progress import Progress
from ..scene.scene import ReconstructionSettings, Scene
from . import fista
from .callbacks import CheckpointCallback, PhaseTimer, ProgressCallback
from .checkpoint import ReconstructionState, check_fingerprint, run_fingerprint, run_meta
from .problem import ReconstructionProblem, build_problem
from .result import ReconstructionResult


class Run:
    """One solve as the callbacks see it: the committed ``iterate`` and the histories
    (``cost``, ``iteration_times``, ``restarts``: resumed iterations included)."""

    def __init__(self, problem: ReconstructionProblem, iterate: fista.Iterate,
                 resumed: ReconstructionState | None = None, fingerprint: dict | None = None):
        self.problem, self.iterate = problem, iterate
        self.cost = list(resumed.cost) if resumed else []
        self.iteration_times = list(resumed.iteration_times) if resumed else []
        self.restarts = list(resumed.restarts) if resumed else []
        self.initial_cost = resumed.initial_cost if resumed else iterate.cost
        self.meta = run_meta(problem.settings, problem.names, problem.volume_shape)
        if fingerprint is not None:          # checked by a resumed run (checkpoint.check_fingerprint)
            self.meta["fingerprint"] = fingerprint
        self._start = (iterate.n, len(self.cost))

    def commit(self, new: fista.Iterate, seconds: float, restarted: bool):
        self.cost.append(new.cost)
        self.iteration_times.append(seconds)
        if restarted:
            self.restarts.append(new.n)
        self.iterate = new

    def trim(self):
        """Drop what an iteration interrupted before its commit left in the histories."""
        n_iter, n_hist = self._start
        keep = n_hist + self.iterate.n - n_iter
        del self.cost[keep:]
        del self.iteration_times[keep:]
        self.restarts[:] = [r for r in self.restarts if r <= self.iterate.n]

    def state(self) -> ReconstructionState:
        a, it = self.problem.arrays, self.iterate
        return ReconstructionState(it.n, a.get(it.x).copy(), a.get(it.x_prev).copy(), it.t, it.m, it.cost,
                                   list(self.cost), list(self.iteration_times), list(self.restarts),
                                   self.initial_cost, self.meta)


def solve(problem: ReconstructionProblem, progress: Progress | None = None, x0=None,
          start_iteration: int = 0, resume: ReconstructionState | None = None, checkpoint=None,
          checkpoint_every: int = 5, rise_tolerance: float | None = None,
          callbacks=(), fingerprint: dict | None = None) -> ReconstructionResult:
    """Run FISTA on a prepared problem up to ``settings.iterations`` (counting
    ``start_iteration`` or the resumed ones).  ``progress`` steps once per iteration and
    its ``cancel()`` stops after the current one; ``checkpoint(state)`` is called every
    ``checkpoint_every`` iterations and at the end; ``callbacks``: more ``SolverCallback``s.
    ``fingerprint`` (``checkpoint.run_fingerprint``) goes into every checkpoint, and a
    ``resume`` state must carry the same one.
    Ctrl-C stops at once; either way the result is the last complete iterate."""
    a = problem.arrays
    timer = PhaseTimer(a)
    t0 = timer.now()
    if not problem.ready:
        problem.setup_majorizers()
    tol = rise_tolerance if rise_tolerance is not None else (1e-12 if a.dtype == np.float64 else 2e-6)
    if resume is not None and fingerprint is not None:
        check_fingerprint(resume, fingerprint)      # names what changed, before the settings check
    first = fista.resume(problem, resume) if resume is not None else fista.start(problem, x0, start_iteration)
    run = Run(problem, first, resume, fingerprint)
    timer.lap("setup_s", t0)
    hooks = ([CheckpointCallback(checkpoint, checkpoint_every)] if checkpoint is not None else []) + \
            ([ProgressCallback(progress)] if progress is not None else []) + list(callbacks)
    step = fista.fista_step if problem.n_subsets == 1 else fista.subset_pass
    cancelled = False
    try:
        while run.iterate.n < problem.settings.iterations and not cancelled:
            t_start = time.perf_counter()
            new, restarted = step(problem, run.iterate, timer, tol)
            a.finish()
            run.commit(new, time.perf_counter() - t_start, restarted)
            cancelled = any([hook.after_iteration(run) for hook in hooks])   # every hook sees it
    except KeyboardInterrupt:
        cancelled = True
    run.trim()
    for hook in hooks:
        hook.at_end(run)
    return _result(run, cancelled, timer)


def _result(run: Run, cancelled: bool, timer: PhaseTimer) -> ReconstructionResult:
    problem, it, a = run.problem, run.iterate, run.problem.arrays
    Px = it.Px if it.Px is not None else problem.project(it.x)
    scale, gains = problem.to_reference(Px)          # the reference camera's units
    volume = np.asarray(a.get(it.x), np.float64) * scale
    return ReconstructionResult(volume.astype(np.float32), dict(zip(problem.names, gains)), run.cost,
                                run.iteration_times, it.n,
                                cancelled, problem.settings, run.restarts, run.initial_cost, list(problem.names),
                                a.name, timer.totals, measurements=problem.measurements, info=problem.info(),
                                scale=scale)


def reconstruct(scene: Scene, images: dict, weights: dict | None = None,
                settings: ReconstructionSettings | None = None, backend: str = "auto", device=None,
                progress: Progress | None = None, x0=None, start_iteration: int = 0, checkpoint=None,
                *, resume: ReconstructionState | None = None, checkpoint_every: int = 5,
                operators: dict | None = None, bayer: dict | None = None, allow_negative: bool = True,
                arrays=None, relative: bool = True, noise_weights: bool = True,
                gains: dict | None = None, assembly_cache=None) -> ReconstructionResult:
    """Reconstruct the emission volume from camera images (docs/reconstruction.md).

    ``images``: camera name -> image array (or ``CameraMeasurement``); ``weights``: name ->
    weight image (default 1), multiplied into the noise model's inverse variances
    (``noise_weights=False``: the weights alone).  ``settings``: default ``scene.reconstruction``.
    ``progress``: steps once per iteration; ``cancel()`` stops after the current one,
    keeping the last complete iterate (``cancelled=True``; Ctrl-C does the same).
    ``x0``: warm start (momentum starts afresh); ``start_iteration``: iterations already
    done (the run stops at ``settings.iterations``).  ``checkpoint(state)`` is called every
    ``checkpoint_every`` iterations and at the end; ``resume=state`` continues such a state
    exactly.  ``operators`` reuses ``build_operators`` output (e.g. assembled CSR).
    ``backend``: "auto" (per camera matrix-free or assembled, ``result.info["operators"]``
    says which and why), "opencl", "assembled", "numpy" or "csr"; ``assembly_cache``: the
    folder of assembled matrices (None: ``$FLAME_TOMOGRAPHY_CACHE`` or the user cache, False: none).
    Negative pixels (read noise) are data, counted in ``result.measurements[name]
    ["negative_pixels"]``; ``allow_negative=False`` refuses them instead.
    ``relative=True`` reads β and ν in units of ``median(D)`` (``result.settings`` then holds
    the absolute values used).  ``gains``: known camera gains (camera -> g_c, every camera
    with an image), held fixed instead of estimated (``measurements.with_known_gains``; an
    image sequence holds one set for all its frames); the volume is in the units they imply
    (the reference camera's when its gain is 1), and ``result.gains`` are these."""
    t0 = time.perf_counter()
    if gains is not None:
        from ..measurements.images import CameraMeasurement, prepare, with_known_gains
        if not (images and all(isinstance(v, CameraMeasurement) for v in images.values())):
            images = prepare(scene, images, weights, bayer, allow_negative, noise_weights=noise_weights)
        elif weights:
            raise ValueError("weights come with CameraMeasurement objects; do not pass them twice")
        images, weights = with_known_gains(images, gains), None
        settings = dataclasses.replace(settings or scene.reconstruction, estimate_gains=False)
    from ..model.backends.assembled.cache import cache_writes_after
    with cache_writes_after():          # matrices assembled here go to the disk cache after the solve
        problem = build_problem(scene, images, weights, settings, backend, device, operators, bayer,
                                allow_negative, arrays, relative, noise_weights, assembly_cache)
        a = problem.arrays
        fingerprint = run_fingerprint(scene, settings or scene.reconstruction, relative, backend,
                                      {c.name: a.get(c.y) for c in problem.cams},
                                      {c.name: a.get(c.w) for c in problem.cams}, problem.support)
        t_build = time.perf_counter() - t0
        result = solve(problem, progress, x0, start_iteration, resume, checkpoint, checkpoint_every,
                       fingerprint=fingerprint)
    result.timings["build_s"] = t_build
    if gains is not None:
        result.gains = {n: float(gains[n]) for n in result.cameras}
        result.info["gains"] = "known (held fixed)"
    result.backend = f"{backend} / {result.backend}"
    return result
