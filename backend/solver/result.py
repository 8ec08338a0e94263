"""What a reconstruction returns."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..scene.scene import ReconstructionSettings


@dataclass
class ReconstructionResult:
    volume: np.ndarray                    # float32 (nx, ny, nz)
    gains: dict                           # camera -> g_c (y_c ≈ g_c A_c x; the reference camera 1)
    cost: list                            # F after each iteration (all iterations, resumed ones too)
    iteration_times: list                 # seconds per iteration
    iterations_done: int
    cancelled: bool
    settings: ReconstructionSettings      # the absolute β, ν used
    restarts: list = field(default_factory=list)   # iterations whose momentum was reset
    initial_cost: float | None = None
    cameras: list = field(default_factory=list)
    backend: str = ""
    timings: dict = field(default_factory=dict)    # setup_s, forward_s, adjoint_s, update_s, cost_s
    measurements: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)      # median_D, β/median(D), voxels seen, reference, support
    scale: float = 1.0                    # volume = scale × the solver's iterate (its own units)

    def report(self) -> dict:
        t = self.iteration_times
        return {"cameras": self.cameras, "backend": self.backend,
                "settings": dataclasses.asdict(self.settings),
                "iterations_done": self.iterations_done, "cancelled": self.cancelled,
                "initial_cost": self.initial_cost, "cost": self.cost,
                "gains": self.gains, "scale_from_solver_units": self.scale,
                "iteration_times_s": t, "mean_iteration_s": float(np.mean(t)) if t else None,
                "restarts": self.restarts, "timings": self.timings, "measurements": self.measurements,
                "problem": self.info}
