"""Each calibrated pose's standard deviations (``calibration.pose_uncertainty``: the covariance
σ² (JᵀJ)⁻¹ of its six numbers, σ² from the corners' residuals) against poses known exactly:
the tests' own ray caster (tests/target_render.py) renders the board from the nominal poses
themselves, so every change the calibration reports is its error.  The change must lie
within 3σ, the σ must be the scatter of poses over noise realisations, and every corner must
be found (at 128 px one corner left two pixels off by the corner search once moved a camera
by 5 mm)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import target_render
from calib_setup import COARSE_BOARD, YAWS, ideal_lab, nominal_at, target_table

from flame_tomography.backend.calibration.pose_geometry import viewing_direction
from flame_tomography.backend.calibration.poses import calibrate_cameras
from flame_tomography.backend.calibration.target import parse_target
from flame_tomography.backend.cli.main import main
from flame_tomography.backend.files.io import write_image
from flame_tomography.backend.scene.scene import Scene

pytest.importorskip("cv2")

#: the position's standard deviation the board's 35 corners give at most (a σ this large or
#: larger would make "within 3σ" say nothing): the turn and the sideways shift of a camera 722 mm
#: away move the corners almost alike, so the position is far less certain than the lines of sight
SIGMA_MM = {128: 2.0, 256: 0.8}


@pytest.mark.parametrize("pixels", [128, 256])
def test_ideal_renders_move_the_cameras_within_their_uncertainty(tmp_path, capsys, pixels):
    ideal_lab(tmp_path, pixels)
    assert main(["calibrate-cameras", str(tmp_path / "scene.toml"), "--images", str(tmp_path / "images"),
                 "--target", str(tmp_path / "target.toml"), "--out", str(tmp_path / "out.toml")]) == 0
    printed = capsys.readouterr().out
    report = json.loads((tmp_path / "out_calibration" / "report.json").read_text())
    for name in YAWS:
        c = report["cameras"][name]
        u = c["uncertainty"]
        with capsys.disabled():
            print(f"\n{pixels} px {name}: moved {c['position_change_mm']:.3f} ± {u['position_sigma_norm_mm']:.3f} mm, "
                  f"turned {c['direction_change_deg']:.4f} ± {u['direction_sigma_deg']:.4f} deg, lines of sight "
                  f"± {u['sight_sigma_mm']:.3f} mm, rms {c['reprojection_rms_px']:.3f} px (max "
                  f"{c['reprojection_max_px']:.3f})")
        assert c["reprojection_max_px"] < 0.3                       # every corner found where it is
        assert 0 < u["position_sigma_norm_mm"] < SIGMA_MM[pixels]
        assert c["position_change_mm"] <= 3 * u["position_sigma_norm_mm"]
        assert c["direction_change_deg"] <= 3 * u["direction_sigma_deg"]
        assert u["change_significant"] is False
        assert len(u["position_sigma_mm"]) == 3 and u["sight_sigma_mm"] < u["position_sigma_norm_mm"]
        line = next(ln for ln in printed.splitlines() if ln.startswith(f"{name}: "))
        assert f"moved {c['position_change_mm']:.2f} mm ± {u['position_sigma_norm_mm']:.2f} mm" in line
        assert f"± {u['direction_sigma_deg']:.3f}°" in line and "within 3σ of the nominal pose" in line


def test_the_standard_deviation_is_the_scatter_over_noise(tmp_path):
    """One clean render, thirty independent noise realisations (6 % of the white): the reported
    σ of each position axis and of the direction is the poses' scatter, within a factor 1.8
    either way (thirty samples tell a scatter to ± 13 %; the reported σ also holds the render's
    own corner error, which is the same in every realisation: measured 0.94 to 1.5 times the
    scatter over four seeds on two cameras).  A σ in the wrong units or without the residuals' scale is off
    by far more."""
    nominal = nominal_at(128)
    cam = next(c for c in nominal["camera"] if c["name"] == "left")
    clean = target_render.render_board(cam, COARSE_BOARD, ss=8, noise=0.0)
    scene, target = Scene.from_dict(nominal), parse_target(target_table(COARSE_BOARD))
    rng = np.random.default_rng(0)
    positions, directions, sigma, sigma_dir = [], [], [], []
    for _ in range(30):
        write_image(tmp_path / "left.exr", (clean + 1000 * 0.06 * rng.standard_normal(clean.shape)).astype(np.float32))
        c = calibrate_cameras(scene, tmp_path, target, ["left"]).cameras["left"]
        positions.append(c.calibrated.position)
        directions.append(viewing_direction(c.calibrated))
        sigma.append(c.uncertainty["position_sigma_mm"])
        sigma_dir.append(c.uncertainty["direction_sigma_deg"])
    scatter = np.std(positions, axis=0, ddof=1)
    d = np.asarray(directions)
    scatter_dir = np.degrees(np.sqrt(np.sum((d - d.mean(axis=0)) ** 2) / (len(d) - 1)))
    ratio = np.append(np.mean(sigma, axis=0) / scatter, np.mean(sigma_dir) / scatter_dir)
    print(f"\nreported σ / scatter: position {ratio[:3].round(2)}, direction {ratio[3]:.2f}")
    assert np.all((ratio > 1 / 1.8) & (ratio < 1.8)), ratio
