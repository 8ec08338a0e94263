"""The white-image calibration of a microlens array (backend/calibration/microlens.py) on
analytic white and target images (tests/microlens/analytic.py: soft disks on the true
lattice, pixel-integrated, with Bayer colours, PRNU, noise, a dead cluster and hot pixels;
neither the model nor the tracer): the fitted pitch, rotation and offset against the truth
on three true arrays (one off its nominal pitch), dead and hot pixels, the focal-length types
of an array shifted by a whole pitch, the main lens–array distance from a target, the
files written, the command line, and the one-line errors.  The tracer-made acceptance runs
are in test_acceptance.py (slow)."""
from __future__ import annotations

import json
import math

import analytic
import numpy as np
import pytest

from flame_tomography.backend import Scene
from flame_tomography.backend.calibration.microlens import MicrolensCalibrationError, calibrate_white
from flame_tomography.backend.cli.main import main

K = (112.0 + 2.2) / 112.0


@pytest.fixture(scope="module")
def scene():
    return Scene.load(analytic.SCENE)


def _off_by(got, true, pitch):
    """|got - true| (mm), modulo the lattice (an offset by a whole lattice step is the same array)."""
    d = np.asarray(got) - np.asarray(true)
    basis = np.array([[1.0, 0.5], [0.0, math.sqrt(3) / 2]]) * pitch
    n = np.round(np.linalg.solve(basis, d))
    return float(np.linalg.norm(d - basis @ n))


CASES = {"nominal": (0.0, (0.0, 0.0), 0.2), "0.3 deg, 4 um": (0.3, (0.004, -0.003), 0.2),
         "-0.45 deg, 1/6 pitch, pitch +0.4 %": (-0.45, (0.031, 0.017), 0.2008)}


@pytest.mark.parametrize("case", list(CASES))
def test_lattice_from_an_analytic_white_image(scene, case):
    rotation, offset, pitch = CASES[case]
    raw, truth = analytic.white(rotation=rotation, offset=offset, pitch=pitch, dead=(100, 140, 5), hot=20, seed=3)
    cal = calibrate_white(scene, "plenoptic", raw, dark=analytic.dark(hot=20, seed=3))
    m = cal.report()["microlens_array"]
    assert abs(m["pitch"] / pitch - 1) < 5e-4 * 0.1             # a tenth of the 0.05 % asked
    assert abs(m["rotation"] - rotation) < 0.002
    assert _off_by(m["offset"], offset, pitch) < 0.5e-3 * 0.2
    assert cal.report()["residual_px"]["rms"] < 0.06
    # the dead cluster's lit pixels and every hot pixel have weight 0, nothing much else does
    lit = raw > 0.6 * np.percentile(raw, 99)
    zero = cal.weights == 0
    assert zero[truth["dead"] & truth["lit"]].all()
    assert zero[truth["hot"]].all()
    assert (zero & ~truth["dead"] & ~truth["hot"]).sum() <= 1e-3 * zero.size
    assert cal.report()["pixels_removed"]["hot"] == 20
    assert not lit[zero & ~truth["dead"] & ~truth["hot"]].any()


def test_types_of_an_array_shifted_by_a_pitch(scene):
    """Shifted by one lattice step, the array looks the same but its focal-length types move:
    the microimages' rim brightness (their size) gives them back, and the offset found is the
    true one (up to a step that keeps every type)."""
    radii = (0.084, 0.088, 0.092)                # the 2.8, 3.0, 3.2 mm lenslets' microimages
    for offset in ((0.2, 0.0), (0.11, 0.2 * math.sqrt(3) / 2)):
        raw, _ = analytic.white(offset=offset, type_radii=radii, rotation=0.2, seed=4)
        cal = calibrate_white(scene, "plenoptic", raw, dark=64.0)
        t = cal.report()["focal_length_types"]
        assert t["decided"] and t["ranked_as_predicted"]
        got = np.asarray(cal.report()["microlens_array"]["offset"])
        # the same types: the difference is a (turned) lattice step (a, b) with a - b = 0 mod 3
        th = math.radians(0.2)
        basis = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]]) @ \
            np.array([[1.0, 0.5], [0.0, math.sqrt(3) / 2]]) * 0.2
        n = np.linalg.solve(basis, got - np.asarray(offset))
        assert np.allclose(n, np.round(n), atol=2e-3) and int(round(n[0] - n[1])) % 3 == 0


def test_distance_from_an_analytic_target(scene):
    """The main lens–array distance from a textured plane 743 mm away, true distance 1.3 %
    off the scene's: within 0.2 % (the pitch then follows from the spacing)."""
    D = 113.5
    k = (D + 2.2) / D
    raw, _ = analytic.white(k=k, rotation=0.2, seed=5)
    tgt, _ = analytic.target(distance_from_lens=D, rotation=0.2, seed=6)
    cal = calibrate_white(scene, "plenoptic", raw, dark=64.0, target=tgt, target_distance=743.0)
    m = cal.report()["microlens_array"]
    assert abs(m["distance_from_lens"] / D - 1) < 2e-3
    assert abs(m["pitch"] / 0.2 - 1) < 5e-4
    # without the target, the nominal pitch would have given a distance far off, as reported
    d = cal.report()["distance_from_spacing"]
    assert abs(d["distance_from_lens_mm"] - D) < 5 * d["sigma_mm"] + 0.3


def test_writes_scene_weights_report_picture(scene, tmp_path):
    import OpenImageIO as oiio
    raw, _ = analytic.white(rotation=0.3, offset=(0.004, -0.003), seed=3, hot=5)
    from flame_tomography.oracles.raw_camera import write_tiff16
    write_tiff16(tmp_path / "white.tif", raw << 4)
    write_tiff16(tmp_path / "dark.tif", analytic.dark(seed=3, hot=5) << 4)
    d = scene.to_dict()
    d["camera"][0]["measurement"] = {"bit_depth": 12}
    src = tmp_path / "scene.toml"
    src.write_text(Scene.from_dict(d, base_dir=tmp_path).to_toml())
    before = src.read_text()
    code = main(["calibrate", str(tmp_path / "white.tif"), "--dark", str(tmp_path / "dark.tif"), "--scene", str(src),
                 "--camera", "plenoptic", "--quiet"])
    assert code == 0 and src.read_text() == before
    out = tmp_path / "scene_calibrated.toml"
    cal = Scene.load(out)
    mla = cal.camera("plenoptic").microlens_array
    assert abs(mla.rotation - 0.3) < 0.002 and abs(mla.offset[0] - 0.004) < 1e-4
    meas = cal.measurements["plenoptic"]
    assert meas.white and meas.dark and meas.weights and meas.bit_depth == 12
    folder = tmp_path / "scene_calibrated_calibration"
    report = json.loads((folder / "report.json").read_text())
    assert report["pixels_removed"]["hot"] == 5 and report["residual_px"]["rms"] < 0.06
    w = oiio.ImageInput.open(str(folder / "plenoptic_weights.exr"))
    assert (w.spec().width, w.spec().height) == (320, 320)
    pic = oiio.ImageInput.open(str(folder / "plenoptic_white.png"))
    assert pic.spec().nchannels == 3 and pic.spec().width >= 320
    # the calibrated scene's measurement reads the raw files with the calibrated model
    assert main(["calibrate", str(tmp_path / "white.tif"), "--scene", str(src), "--camera", "plenoptic",
                 "--out", str(src), "--quiet"]) == 2 and src.read_text() == before


def test_bad_white_images_are_one_line(scene, tmp_path, capsys):
    rng = np.random.default_rng(0)
    with pytest.raises(MicrolensCalibrationError, match="no microimage lattice visible"):
        calibrate_white(scene, "plenoptic", rng.poisson(1000, (320, 320)).astype(float) + 64, dark=64.0)
    with pytest.raises(MicrolensCalibrationError, match="no microimage lattice visible"):
        calibrate_white(scene, "plenoptic", np.full((320, 320), 2000.0), dark=64.0)
    raw, _ = analytic.white(seed=1)
    with pytest.raises(Exception, match=r"white image <array> is 300 rows × 320 columns but the camera has"):
        calibrate_white(scene, "plenoptic", raw[:300], dark=64.0)
    with pytest.raises(Exception, match="is not darker than the white image"):
        calibrate_white(scene, "plenoptic", raw, dark=np.full(raw.shape, 5000.0))
    with pytest.raises(MicrolensCalibrationError, match="needs a plenoptic camera"):
        calibrate_white(Scene.load("sample_scenes/paper_three_cameras_small.toml"), "left", raw)
    from flame_tomography.oracles.raw_camera import write_tiff16
    write_tiff16(tmp_path / "small.tif", raw[:300])
    code = main(["calibrate", str(tmp_path / "small.tif"), "--scene", analytic.SCENE, "--camera", "plenoptic",
                 "--out", str(tmp_path / "o.toml"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: ") and "\n" not in err and "300 rows" in err
