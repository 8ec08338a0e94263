"""The placement search (``design optimize``): poses, the cheap estimate, constraints, errors."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scenes

from flame_tomography.backend.cli.main import main
from flame_tomography.backend.design import placement as P
from flame_tomography.backend.model.backends.assembled.cache import assembled_matrix
from flame_tomography.backend.scene.scene import Scene, dumps_toml


def _tiny(yaw=2.5, third=True) -> Scene:
    """Two single-lens cameras ``2·yaw`` apart (built badly on purpose: almost one view) and,
    if asked, a third one fixed at 90° to them."""
    cams = [scenes.single_lens("left", pixels=20, pitch=0.12, yaw=-yaw, k=2),
            scenes.single_lens("right", pixels=20, pitch=0.12, yaw=yaw, k=2)]
    if third:
        cams.append(scenes.single_lens("top", pixels=20, pitch=0.12, pitch_deg=90.0, k=2))
        cams[-1]["up"] = [0.0, 0.0, 1.0]
    d = scenes.scene(*cams, shape=(10, 10, 10), voxel=4.0)
    d["reconstruction"] = {"potential": "quadratic", "support": "none", "estimate_gains": False}   # β: the default
    return Scene.from_dict(d)


def test_place_keeps_distance_and_aim_and_round_trips_the_angles():
    s = _tiny()
    az, el, dist = P.camera_angles(s, "right")
    assert az == pytest.approx(2.5, abs=1e-6) and el == pytest.approx(0.0, abs=1e-6)
    moved = P.place(s, {"right": (70.0, 20.0)})
    assert P.camera_angles(moved, "right") == pytest.approx((70.0, 20.0, dist), abs=1e-5)
    cam = moved.camera("right")
    assert np.allclose(cam.look_at, s.volume.center) and cam.up == s.camera("right").up
    assert moved.camera("left") == s.camera("left")                  # the others stay
    assert P.separation_deg(s) == pytest.approx(5.0, abs=1e-4)


def test_a_turned_matrix_stands_for_the_moved_camera():
    """The estimate's F e_j of a camera moved by 40° (its starting matrix, the volume turned)
    against the matrix of the camera really placed there."""
    s = _tiny(third=False)
    est = P.FourierEstimate(s, ["right"], points=8, cache=False)
    moved = P.place(s, {"right": (42.5, 0.0)})
    T = est._turns(moved)["right"]
    E = est._unit_columns()
    approx = est._F("right", E, T)
    A = assembled_matrix(moved.camera("right"), moved.volume, cache=False).astype(np.float64)
    W = est.W["right"]
    exact = np.asarray(A.T @ (W[:, None] * (A @ E).toarray()))
    rel = np.linalg.norm(approx - exact) / np.linalg.norm(exact)
    assert rel < 0.5, rel                          # trilinear twice: blurred (turned wrong way: 1.1)
    for i in range(exact.shape[1]):                 # the same voxels light up
        assert np.corrcoef(approx[:, i], exact[:, i])[0, 1] > 0.8      # wrong way: 0.2-0.3


def test_the_estimate_weighs_data_and_prior_as_the_full_prediction():
    """The cheap estimate's W are design_problem's noise weights (their scale, not only their
    shape) and its β the prediction's H's, β / level² in the volume's units: the same for
    every candidate pose."""
    from design_scenes import three_cameras

    from flame_tomography.backend.design import resolution as design
    s = Scene.from_dict(three_cameras(voxel=4.0))
    est = P.FourierEstimate(s, ["left"], points=1, cache=False)
    dp = design.design_problem(s)
    for c in dp.problem.cams:
        np.testing.assert_allclose(est.W[c.name], np.ravel(np.asarray(dp.problem.arrays.get(c.w))), rtol=1e-5)
    H = dp.hessian()
    level = dp.problem.relative_settings["level"] / H.scale           # the volume's units
    assert est.beta == pytest.approx(H.beta, rel=1e-4) and est.level == pytest.approx(level, rel=1e-4)
    moved = P.place(s, {"left": (-60.0, 0.0)})
    assert est.evaluate(moved)["beta"] == est.beta


def test_search_improves_a_bad_set_up_and_honours_the_constraints():
    s = _tiny()
    found = P.optimize(s, "left,right", on="ring", min_separation=20.0, budget=10, points=8, confirm=1,
                       cache=False)
    start, best = found.start, found.best
    assert start["angles"] == {"left": [-2.5, 0.0], "right": [2.5, 0.0]}
    # the start's two cameras are 5° apart: infeasible under 20°, yet scored for comparison
    assert best["approximate"] < 0.8 * start["approximate"], (start, best)
    assert best["confirmed"] is not None and start["confirmed"] is not None
    assert best["confirmed"] < start["confirmed"]
    assert P.separation_deg(found.scene) >= 20.0 - 1e-6
    for n in ("left", "right"):                      # on the ring: elevation and distance kept
        az, el, d = P.camera_angles(found.scene, n)
        assert el == pytest.approx(0.0, abs=1e-6) and d == pytest.approx(P.camera_angles(s, n)[2], rel=1e-6)
    scored = [e for e in found.trace if "approximate" in e]
    assert 2 <= len(scored) <= 10 and found.timings["evaluations"] == len(scored)
    for e in scored[1:]:                             # every evaluated candidate was feasible
        assert P.separation_deg(P.place(s, {k: tuple(v) for k, v in e["angles"].items()})) >= 20.0 - 1e-6
    json.dumps(found.report())


def test_windows_restrict_where_a_camera_may_go():
    """One window in the wall in front of the cameras (toward −z): a camera may move only
    where its lines of sight pass through it."""
    from flame_tomography.backend.design.resolution import line_of_sight_open
    d = _tiny(third=False).to_dict()
    d["window"] = [{"name": "front", "center": [0.0, 0.0, -80.0], "normal": [0.0, 0.0, 1.0], "size": [120.0, 60.0]}]
    s = Scene.from_dict(d)
    found = P.optimize(s, ["right"], on="ring", min_separation=5.0, budget=6, points=8, confirm=0, cache=False)
    pts = P._centres(s.volume, P.FourierEstimate(s, ["right"], points=8, cache=False).points)
    for e in found.trace:
        cand = P.place(s, {k: tuple(v) for k, v in e["angles"].items()})
        ok = bool(np.all(line_of_sight_open(cand, pts, cand.camera("right").position)))
        assert ok == ("refused" not in e or "window" not in e["refused"])
    assert any("window" in e.get("refused", "") for e in found.trace)      # the constraint bit
    az = P.camera_angles(found.scene, "right")[0]
    assert abs(az) < 45.0                          # through a 120 mm window 80 mm away


@pytest.mark.parametrize("kw, match", [
    ({"move": "left,nosuch"}, "no camera named 'nosuch'; the scene's cameras are left, right, top"),
    ({"move": ""}, "no camera named"),
    ({"on": "sphere"}, "--on 'sphere'"),
    ({"budget": 0}, "--budget 0"),
    ({"metric": "best"}, "--metric 'best'"),
])
def test_bad_requests_are_one_line_errors(kw, match):
    args = {"move": "left", "on": "ring", "budget": 5, "metric": "worst_depth", "min_separation": 10.0} | kw
    with pytest.raises(P.PlacementError, match=match):
        P.check_request(_tiny(), args["move"], args["on"], args["budget"], args["metric"], args["min_separation"])


def test_cli_optimize_writes_the_scene_and_the_trace(tmp_path, capsys):
    src = tmp_path / "bad.toml"
    _tiny().save(src)
    before = src.read_text()
    out = tmp_path / "out"
    assert main(["design", "optimize", str(src), "--move", "left,right", "--budget", "4", "--points", "1",
                 "--confirm", "0", "--min-separation", "15", "--out", str(out)]) == 0
    assert src.read_text() == before                                   # the input is never touched
    best = Scene.load(out / "bad_optimized.toml")
    assert P.separation_deg(best) >= 15.0 - 1e-6
    trace = json.loads((out / "optimize_trace.json").read_text())
    assert trace["metric"] == "worst_depth" and len([e for e in trace["trace"] if "approximate" in e]) <= 4
    assert "best: worst_depth" in capsys.readouterr().out
    # errors: one line each, exit status 2
    for argv, text in ((["--move", "nosuch"], "no camera named 'nosuch'"),
                       (["--move", "left", "--on", "dome"], "--on 'dome'")):
        assert main(["design", "optimize", str(src), "--out", str(out), *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert text in err and len(err.splitlines()) == 1, err
    with pytest.raises(SystemExit) as e:                                # argparse: usage and the error
        main(["design", "optimize", str(src), "--out", str(out), "--move", "left", "--budget", "0"])
    assert e.value.code == 2 and "--budget: '0': expected an integer >= 1" in capsys.readouterr().err
    empty = tmp_path / "empty.toml"
    d = _tiny().to_dict()
    del d["camera"]
    empty.write_text(dumps_toml(d))                  # a volume and no camera
    assert main(["design", "optimize", str(empty), "--move", "left", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "camera" in err and len(err.splitlines()) == 1, err
    assert math.isfinite(trace["best"]["approximate"])


def test_on_a_cap_elevation_moves_too_within_its_limit():
    s = _tiny()
    found = P.optimize(s, ["top"], on="cap", min_separation=20.0, budget=6, points=1, confirm=0, cache=False)
    d0 = P.camera_angles(s, "top")[2]
    moved = [e for e in found.trace if "approximate" in e][1:]
    assert moved and any(abs(e["angles"]["top"][1] - 90.0) > 1 for e in moved)
    for e in moved:
        az, el = e["angles"]["top"]
        assert abs(el) <= P.ELEVATION_LIMIT
        cand = P.place(s, {"top": (az, el)})
        assert P.camera_angles(cand, "top")[2] == pytest.approx(d0, rel=1e-6)
