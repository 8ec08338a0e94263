"""FISTA on the reduced cost (Table V with the corrections of docs/reconstruction.md §3, §4).

``fista_step`` is one iteration without subsets: momentum point ``z`` (its projection
by linearity from those of the iterates), gains ``g(z)``, one adjoint per camera, the
update ``x⁺ = [z − D_g⁻¹(∇F(z) + ν)]_+`` with the majorizer at those gains, one forward
per camera for the exact cost; if the cost rises the iterate is rejected and the
momentum reset (the next step is a plain majorize-minimize step, so the cost is
monotone).  ``subset_pass`` is one iteration with
ordered subsets: a sub-step per subset, then the full cost; a rise only resets the
momentum.  Both return a new ``Iterate`` and whether the momentum was restarted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .checkpoint import ReconstructionState, check_resume


@dataclass
class Iterate:
    """One complete iterate (swapped in as a whole, so an interrupt never splits it)."""
    n: int                      # iterations done
    x: object
    x_prev: object
    t: float                    # FISTA's t
    m: float                    # momentum factor (t_prev − 1) / t
    cost: float                 # F(x)
    Px: list | None = None      # [A_c x]
    Pxp: list | None = None     # [A_c x_prev] (no subsets)


def next_t(t: float) -> float:
    return (1.0 + math.sqrt(1.0 + 4.0 * t * t)) / 2.0


def start(problem, x0=None, iteration: int = 0) -> Iterate:
    """The first iterate: 0, or the warm start ``x0`` (in the reference camera's units, as
    results are) clipped to >= 0 and to the support and scaled to the solver's units
    (momentum afresh)."""
    a = problem.arrays
    if x0 is None:
        x, Px = a.zeros(problem.volume_shape), problem.zero_images()
    else:
        x0 = np.asarray(x0)
        if x0.shape != problem.volume_shape:
            raise ValueError(f"x0 has shape {x0.shape}, expected {problem.volume_shape}")
        x = a.put(np.where(problem.support, np.maximum(x0, 0), 0.0))
        Px = problem.project(x)
        if problem.settings.estimate_gains:
            # x0 is in the reference camera's units (as results are): to the solver's, where the
            # gains meet the scale condition Σ a_c g_c = 1
            g = problem.flux_gains(Px)
            total = float(np.dot(problem.scale_coefficients, g))
            if total > 0:
                x, Px = a.scale(total, x), [a.scale(total, p) for p in Px]
    return Iterate(int(iteration), x, x, 1.0, 0.0, problem.cost(x, Px), Px, Px)


def resume(problem, state: ReconstructionState) -> Iterate:
    """The iterate of a checkpoint, with its projections recomputed (same floats as the
    run that wrote it would have had)."""
    check_resume(state, problem.settings, problem.names, problem.volume_shape)
    a = problem.arrays
    x, x_prev = a.put(state.x), a.put(state.x_prev)
    it = Iterate(state.iteration, x, x_prev, state.t, state.momentum, state.cost_x)
    it.Px = problem.project(x)
    if problem.n_subsets == 1:
        it.Pxp = problem.project(x_prev) if it.m != 0 else it.Px
    return it


def fista_step(problem, it: Iterate, timer, tol: float) -> tuple[Iterate, bool]:
    a, s = problem.arrays, problem.settings
    t_new = next_t(it.t)
    z = it.x if it.m == 0 else a.lincomb(1 + it.m, it.x, -it.m, it.x_prev)
    if it.m == 0:
        Pz = it.Px
    else:
        # without subsets start(), resume() and every step set both projections
        assert it.Px is not None and it.Pxp is not None, "iterate without its projections"
        Pz = [a.lincomb(1 + it.m, p, -it.m, q) for p, q in zip(it.Px, it.Pxp)]
    gains = problem.gains(Pz)
    t0 = timer.now()
    g = problem.data_gradient(Pz, gains)
    t0 = timer.lap("adjoint_s", t0)
    x_new = a.prox(z, g, problem.regularizer_gradient(z), problem.inverse_majorizer(gains, 0), s.l1)
    t0 = timer.lap("update_s", t0)
    Px_new = problem.project(x_new)
    t0 = timer.lap("forward_s", t0)
    c_new = problem.cost(x_new, Px_new)
    timer.lap("cost_s", t0)
    if c_new > it.cost + tol * abs(it.cost) and it.m != 0:
        # reject: reset the momentum, keep the last iterate (MM step next)
        return Iterate(it.n + 1, it.x, it.x, 1.0, 0.0, it.cost, it.Px, it.Px), True
    return Iterate(it.n + 1, x_new, it.x, t_new, (it.t - 1.0) / t_new, c_new, Px_new, it.Px), False


def subset_pass(problem, it: Iterate, timer, tol: float) -> tuple[Iterate, bool]:
    a, s = problem.arrays, problem.settings
    x, x_prev, t, m = it.x, it.x_prev, it.t, it.m
    for n in range(problem.n_subsets):
        z = x if m == 0 else a.lincomb(1 + m, x, -m, x_prev)
        t0 = timer.now()
        Pz = problem.project(z, n)
        t0 = timer.lap("forward_s", t0)
        gains = problem.gains(Pz)
        g = problem.data_gradient(Pz, gains, n)
        t0 = timer.lap("adjoint_s", t0)
        x_new = a.prox(z, g, problem.regularizer_gradient(z), problem.inverse_majorizer(gains, n), s.l1)
        timer.lap("update_s", t0)
        t_next = next_t(t)
        x, x_prev, t, m = x_new, x, t_next, (t - 1.0) / t_next
    t0 = timer.now()
    Px = problem.project(x)
    t0 = timer.lap("forward_s", t0)
    c_new = problem.cost(x, Px)
    timer.lap("cost_s", t0)
    restarted = c_new > it.cost + tol * abs(it.cost)
    if restarted:                       # subsets are not monotone: keep x, drop the momentum
        t, m = 1.0, 0.0
    return Iterate(it.n + 1, x, x_prev, t, m, c_new, Px, None), restarted
