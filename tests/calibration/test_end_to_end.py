"""End to end: the same flame reconstructed with the scene's nominal poses and with
the poses calibrated from the target, the flame imaged (by the independent tracer) from the
true poses; the calibrated Dice and correlation must be measurably better."""
from __future__ import annotations

import numpy as np
import pytest
from calib_setup import BOARD, nominal_dict, render_all, target_table, true_dict
from flame_setup import binned, flame

from flame_tomography.backend.calibration.poses import calibrate_cameras
from flame_tomography.backend.calibration.target import parse_target
from flame_tomography.backend.measurements.metrics import quality
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.solver import reconstruct

pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def render_cache(request, tmp_path_factory):
    cache = getattr(request.config, "cache", None)
    return cache.mkdir("flame_tomography_renders") if cache is not None else tmp_path_factory.mktemp("renders")


@pytest.mark.slow        # 6.5 min on the shared 2 cores with the tracing (its images cached after the first run)
def test_calibrated_poses_reconstruct_better(tmp_path, render_cache, capsys):
    nominal = nominal_dict()
    truth = true_dict(nominal)
    render_all(truth, BOARD, tmp_path / "board")
    cal = calibrate_cameras(Scene.from_dict(nominal), tmp_path / "board", parse_target(target_table()))
    calibrated = cal.scene.to_dict()
    rec = flame(truth, render_cache)
    results = {}
    for label, d in (("nominal", nominal), ("calibrated", calibrated), ("true", truth)):
        sc = Scene.from_dict(binned(d))
        result = reconstruct(sc, rec.images)
        results[label] = quality(result.volume, rec.truth)
    with capsys.disabled():
        for label, q in results.items():
            print(f"\n{label} poses: Dice {q['dice_40']:.3f}, correlation {q['correlation']:.3f}, "
                  f"relative L2 {q['relative_l2']:.3f}")
    n, c, t = results["nominal"], results["calibrated"], results["true"]
    assert c["dice_40"] > n["dice_40"] + 0.02 and c["correlation"] > n["correlation"] + 0.02
    # calibrated poses as good as the true ones, within the noise of the reconstruction
    assert abs(c["correlation"] - t["correlation"]) < 0.01
    assert np.isfinite(c["relative_l2"])
