"""Known camera gains (``reconstruct(..., gains=)``, ``measurements.with_known_gains``): the
cost the solver minimises is the data term at those gains, and bad gains are one line."""
from __future__ import annotations

import numpy as np
import pytest
import sequence_data as sd

from flame_tomography.backend.measurements.images import MeasurementError, prepare, with_known_gains
from flame_tomography.backend.scene.scene import ReconstructionSettings, Scene
from flame_tomography.backend.solver import build_problem, reconstruct


@pytest.fixture(scope="module")
def frame(request):
    cache = request.config.cache.mkdir("flame_tomography_sequence")
    return sd.recorded_frames(cache, frames=1)[0]


def test_the_cost_is_the_data_term_at_the_known_gains(frame):
    scene = Scene.from_dict(sd.scene_dict())
    data = prepare(scene, frame)
    gains = {"front": 1.0, "left": 0.7, "right": 1.4}
    settings = ReconstructionSettings(beta=0.0, estimate_gains=False, support="none")
    problem = build_problem(scene, with_known_gains(data, gains), settings=settings, backend="numpy",
                            relative=False)
    x = np.random.default_rng(3).uniform(0, 1, scene.volume.shape)
    cost, solver_gains = problem.evaluate(x)
    assert all(g == 1.0 for g in solver_gains.values())          # nothing left to estimate
    direct = 0.0
    for term, name in zip(problem.cams, problem.names):
        p = term.op.forward(x)
        m = data[name]
        r = gains[name] * np.asarray(p, np.float64) - m.image.astype(np.float64)
        direct += 0.5 * float(np.sum(m.weights.astype(np.float64) * r * r))
    assert cost == pytest.approx(direct, rel=1e-5)
    assert problem.measurements["left"]["noise"]["read_noise"] == pytest.approx(
        data["left"].noise.read_noise / 0.7)


def test_reconstruct_with_the_true_gains_reports_them_and_recovers_the_flame(frame):
    from flame_tomography.backend.measurements.metrics import quality
    scene = Scene.from_dict(sd.scene_dict())
    result = reconstruct(scene, frame, gains=sd.GAINS)
    assert result.gains == sd.GAINS and result.settings.estimate_gains is False
    q = quality(result.volume, sd.truth(0))
    assert q["correlation"] > 0.85 and abs(q["sum_ratio"] - 1) < 0.1, q


@pytest.mark.parametrize("gains,message", [
    ({"front": 1.0, "left": 0.8}, r"no gain for camera\(s\) \['right'\]"),
    ({"front": 1.0, "left": 0.0, "right": 1.0}, r"camera 'left' has gain 0\.0; expected a finite number > 0"),
    ({"front": 1.0, "left": float("nan"), "right": 1.0}, r"camera 'left' has gain nan"),
])
def test_bad_known_gains_are_one_line(frame, gains, message):
    scene = Scene.from_dict(sd.scene_dict())
    with pytest.raises(MeasurementError, match=message):
        reconstruct(scene, frame, gains=gains)
