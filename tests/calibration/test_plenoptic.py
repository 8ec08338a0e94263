"""A plenoptic camera's pose from images of a checkerboard: the corners are found
in its refocused image at the board's nominal plane (the model's adjoint over its
sensitivity) and the in-plane shift and rotation about the axis fitted.  The images are the
Monte Carlo tracer's (``plenoptic_setup``: a thin emissive checkerboard slab at twice the
24³ grid's resolution, recorded with an unknown gain and noise), from a true pose a few mm
and a fraction of a degree off the nominal one; the distance along the axis is not
recovered (kept nominal).  About 3 s of CPU each (numpy back-end; the tracer's images cached)."""
from __future__ import annotations

import json

import numpy as np
import plenoptic_setup as ps
import pytest

from flame_tomography.backend.calibration.pose_geometry import angle_between, viewing_direction
from flame_tomography.backend.cli.main import main
from flame_tomography.backend.files.io import write_image
from flame_tomography.backend.model.rotation import look_at_rotation
from flame_tomography.backend.scene.scene import Scene

pytest.importorskip("cv2")


def _lab(root, cache, **pose):
    nominal = ps.plenoptic_dict()
    truth = ps.true_dict(nominal, **pose)
    (root / "scene.toml").write_text(Scene.from_dict(nominal).to_toml())
    from calib_setup import target_table, write_target
    write_target(root / "target.toml", target_table(ps.BOARD))
    (root / "images").mkdir()
    write_image(root / "images" / "plenoptic.exr", ps.render(truth, cache_dir=cache))
    return Scene.from_dict(nominal).cameras[0], Scene.from_dict(truth).cameras[0]


def _calibrate(root, images="images", out="out.toml"):
    return main(["calibrate-cameras", str(root / "scene.toml"), "--images", str(root / images), "--target",
                 str(root / "target.toml"), "--out", str(root / out), "--backend", "numpy"])


def _sight_error_mm(got, true, depth: float) -> float:
    """The largest distance, on the plane at ``depth`` in front of the true camera, between
    where the two cameras' lines of sight through the same detector points meet it: what the
    refocused image of that plane can tell apart (a tilt and a shift across the axis look alike)."""
    u = np.linspace(-30.0, 30.0, 7) / depth
    su, sv = np.meshgrid(u, u)
    worst = 0.0
    Rt, Rg = (look_at_rotation(c.position, c.look_at, c.up) for c in (true, got))
    n, p0 = Rt[:, 2], np.asarray(true.position) - depth * Rt[:, 2]
    for a, b in zip(su.ravel(), sv.ravel()):
        hits = []
        for cam, R in ((true, Rt), (got, Rg)):
            d = R @ np.array([a, b, -1.0])
            lam = ((p0 - np.asarray(cam.position)) @ n) / (d @ n)
            hits.append(np.asarray(cam.position) + lam * d)
        worst = max(worst, float(np.linalg.norm(hits[0] - hits[1])))
    return worst


def test_plenoptic_pose_from_refocused_image(tmp_path, request, capsys):
    cache = request.config.cache.mkdir("plenoptic_calibration")
    nom, true = _lab(tmp_path, cache)
    assert _calibrate(tmp_path) == 0
    got = Scene.load(tmp_path / "out.toml").cameras[0]
    report = json.loads((tmp_path / "out_calibration" / "report.json").read_text())["cameras"]["plenoptic"]
    Rt = look_at_rotation(true.position, true.look_at, true.up)

    def lateral(cam):
        return float(np.linalg.norm((Rt.T @ np.subtract(cam.position, true.position))[:2]))

    def roll(cam):
        return angle_between(look_at_rotation(cam.position, cam.look_at, cam.up)[:, 1], Rt[:, 1])
    # the nominal pose is off by more than what the calibration must reach
    assert lateral(nom) > 2.5 and roll(nom) > 0.35
    with capsys.disabled():
        print(f"\nplenoptic: lateral position {lateral(got):.3f} mm (nominal {lateral(nom):.2f}), roll "
              f"{roll(got):.4f} deg (nominal {roll(nom):.3f}), {report['corners']} corners, rms "
              f"{report['plenoptic']['corner_rms_mm']:.3f} mm = {report['reprojection_rms_px']:.3f} refocused px")
    assert lateral(got) < 0.25 and roll(got) < 0.05
    # the fit's standard deviations (its three numbers, from the refocused corners) cover the errors
    u = report["uncertainty"]
    assert u["fitted_numbers"] == 3 and u["direction_sigma_deg"] is None and u["change_significant"] is True
    assert lateral(got) <= 3 * u["position_sigma_norm_mm"] and roll(got) <= 3 * u["roll_sigma_deg"]
    assert 0 < u["position_sigma_norm_mm"] < 0.1
    assert angle_between(viewing_direction(got), viewing_direction(true)) < 0.01     # no tilt in, none out
    assert report["corners"] == 6 * 4 and report["plenoptic"]["corner_rms_mm"] < 0.2
    # the distance along the axis is the nominal one (the true camera is 1.5 mm further back)
    assert abs(float((Rt.T @ np.subtract(got.position, nom.position))[2])) < 1e-6
    assert (tmp_path / "out_calibration" / "corners_plenoptic.png").stat().st_size > 500
    printed = capsys.readouterr().out
    assert "plenoptic: 24 corners" in printed and f"± {u['position_sigma_norm_mm']:.2f} mm" in printed
    assert "(direction kept)" in printed


def test_plenoptic_tilt_is_taken_as_a_shift(tmp_path, request, capsys):
    """A tilt of the camera and a shift across its axis move a board at 828 mm alike: the
    calibrated camera's lines of sight meet the board's plane where the true one's do."""
    cache = request.config.cache.mkdir("plenoptic_calibration")
    nom, true = _lab(tmp_path, cache, rotation_deg=(0.08, -0.1, 0.3), shift_mm=(-1.0, 2.0, 0.0))
    assert _calibrate(tmp_path) == 0
    got = Scene.load(tmp_path / "out.toml").cameras[0]
    before, after = _sight_error_mm(nom, true, ps.recorded.PLENOPTIC_DISTANCE), \
        _sight_error_mm(got, true, ps.recorded.PLENOPTIC_DISTANCE)
    with capsys.disabled():
        print(f"\nplenoptic with a tilt: lines of sight at the board's plane off by {after:.3f} mm (nominal "
              f"{before:.2f} mm)")
    assert before > 2.0 and after < 0.5


def test_board_not_found_in_the_refocused_image(tmp_path, request, capsys):
    cache = request.config.cache.mkdir("plenoptic_calibration")
    _lab(tmp_path, cache)
    (tmp_path / "blank").mkdir()
    rng = np.random.default_rng(0)
    write_image(tmp_path / "blank" / "plenoptic.exr", (1.0 + 0.1 * rng.standard_normal((240, 240))).astype(np.float32))
    assert _calibrate(tmp_path, images="blank") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    assert "camera 'plenoptic'" in err and "not found in the refocused image" in err and "plenoptic.exr" in err
    assert not (tmp_path / "out.toml").exists()
