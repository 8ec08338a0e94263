"""The solver's state between runs: what a checkpoint holds, its file, and the resume checks."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..measurements import MeasurementError


@dataclass
class ReconstructionState:
    """Everything a resumed run needs to continue exactly where this one stopped."""
    iteration: int
    x: np.ndarray
    x_prev: np.ndarray
    t: float
    momentum: float
    cost_x: float
    cost: list
    iteration_times: list
    restarts: list
    initial_cost: float
    meta: dict = field(default_factory=dict)
    final: bool = False          # the last call of a run (done, cancelled or interrupted)


def run_meta(settings, names, shape) -> dict:
    """What a resumed run must share with the checkpoint: the settings (all but the
    iteration count), the cameras and the volume shape."""
    s = dataclasses.asdict(settings)
    s.pop("iterations")
    return {"settings": s, "cameras": list(names), "volume_shape": list(shape)}


def save_checkpoint(path, state: ReconstructionState):
    """``state`` as an .npz file, written atomically."""
    from ..io import atomic_write

    def write(tmp: Path):
        with open(tmp, "wb") as fh:
            np.savez(fh, x=state.x, x_prev=state.x_prev,
                     scalars=np.array([state.iteration, state.t, state.momentum, state.cost_x,
                                       state.initial_cost], np.float64),
                     cost=np.asarray(state.cost, np.float64),
                     iteration_times=np.asarray(state.iteration_times, np.float64),
                     restarts=np.asarray(state.restarts, np.int64),
                     meta=np.array(json.dumps(state.meta)))
    atomic_write(Path(path), write)


def load_checkpoint(path) -> ReconstructionState:
    path = Path(path)
    if not path.is_file():
        raise MeasurementError(f"no checkpoint {str(path)!r} to resume from; run without --resume")
    try:
        with np.load(path, allow_pickle=False) as z:
            sc = z["scalars"]
            return ReconstructionState(int(sc[0]), z["x"], z["x_prev"], float(sc[1]), float(sc[2]),
                                       float(sc[3]), z["cost"].tolist(), z["iteration_times"].tolist(),
                                       [int(r) for r in z["restarts"]], float(sc[4]),
                                       json.loads(str(z["meta"])))
    except (OSError, KeyError, ValueError) as e:
        raise MeasurementError(f"{path}: not a readable reconstruction checkpoint ({e})") from None


def check_resume(state: ReconstructionState, settings, names, shape):
    """A clear error when ``state`` was made with other settings, cameras or volume."""
    want = run_meta(settings, names, shape)
    diff = [k for k in want if state.meta.get(k) != want[k]]
    if diff:
        detail = "; ".join(f"{k}: checkpoint {state.meta.get(k)} vs now {want[k]}" for k in diff)
        raise MeasurementError(f"the checkpoint does not match this reconstruction ({detail}); "
                               f"start afresh without --resume (or in another --out folder)")
