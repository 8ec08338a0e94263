"""The raw-image calibration's acceptance on tracer-made raw images (oracles/raw_camera.py; slow: each camera's
white, dark and target images are traced once and cached in the pytest cache).

Three true arrays of the small Table VI plenoptic camera — a fraction of a degree and a few
µm; a pitch 0.4 % off its nominal value, turned the other way and shifted by a sixth of a
pitch; the main lens–array distance 0.9 % off and the sensor off the main lens's axis —
calibrated from the raw white, dark and target (743 mm) files with the scene's nominal
array: pitch within 0.05 %, rotation within 0.02°, offset within 0.5 µm, the distance within
0.2 %, every lattice site's focal length right, every dead pixel inside a microimage (its
white above ``INSIDE`` = 10 % of the peak, down the rims) found and under 0.1 % of the other
pixels removed; the same on the 400² plenoptic camera of the three-camera 40³ set-up.  The end-to-end reconstruction is
``raw_study.py`` (``test_raw_study``)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flame_tomography.backend import Scene
from flame_tomography.backend.calibration.microlens import calibrate_white
from flame_tomography.oracles import raw_camera as rc

pytestmark = pytest.mark.slow

TARGET_MM, CELL = 743.0, 4.0
#: "inside a microimage": the traced white above this fraction of its peak — down the rims to
#: where ``measurements.dead_pixels`` finds them (below it the neighbours' prediction is too
#: uncertain to tell a dead pixel from a dim live one; the rule's floor, DEAD_LIT_FRACTION, is lower)
INSIDE = 0.1
CASES = {
    "0.3 deg, 4 um": dict(rotation=0.3, offset=(0.004, -0.003), bayer="RGGB"),
    "-0.45 deg, 1/6 pitch, pitch +0.4 %": dict(rotation=-0.45, offset=(0.031, 0.017), pitch=0.2008, bayer="GRBG"),
    "0.12 deg, distance +0.9 %, sensor off axis": dict(rotation=0.12, offset=(-0.012, 0.045), distance_from_lens=113.0,
                                                       detector_offset=(0.03, -0.02), bayer="BGGR"),
}


@pytest.fixture(scope="module")
def cache(request, tmp_path_factory):
    c = getattr(request.config, "cache", None)
    return c.mkdir("flame_tomography_renders") if c is not None else tmp_path_factory.mktemp("renders")


def _calibrated(case, cache, tmp_path):
    cam = rc.RawCamera(**CASES[case], seed=11, cache_dir=cache)
    cam.white(tmp_path / "white.tif")
    cam.dark(tmp_path / "dark.tif")
    cam.target(tmp_path / "target.tif", TARGET_MM, cell=CELL)
    d = cam.nominal_scene
    d["camera"][0]["measurement"] = {"bit_depth": 12, "bayer_pattern": CASES[case]["bayer"]}
    scene = Scene.from_dict(d, base_dir=tmp_path)
    cal = calibrate_white(scene, "plenoptic", "white.tif", "dark.tif", "target.tif", TARGET_MM)
    return cam, cal


def _focal_lengths_at(camera, centres_rc):
    """The focal length of the lenslet whose microimage centre is nearest each (row, col)."""
    from flame_tomography.backend.calibration.lattice import magnification, st_to_pixels
    from flame_tomography.backend.model.cameras import _reaching_lenslets
    lens = np.array(_reaching_lenslets(camera))
    k = magnification(camera)
    det = np.asarray(camera.detector_offset)
    rc_ = st_to_pixels(lens[:, :2] * k - det, camera)
    from scipy.spatial import cKDTree
    d, i = cKDTree(rc_).query(centres_rc)
    return lens[i, 2], d


@pytest.mark.parametrize("case", list(CASES))
def test_calibration_on_raw_images(case, cache, tmp_path):
    cam, cal = _calibrated(case, cache, tmp_path)
    t, r = cam.truth, cal.report()
    m = r["microlens_array"]
    zero = cal.weights == 0
    white = cam.traced("white")
    inside = white > INSIDE * white.max()
    false = zero & ~t["dead"] & ~t["hot"]
    print(case, {"pitch_%": 100 * (m["pitch"] / t["pitch"] - 1), "pitch_sigma_%": 100 * m["pitch_sigma"] / t["pitch"],
                 "rotation_deg": m["rotation"] - t["rotation"], "rotation_sigma": m["rotation_sigma"],
                 "offset_um": (1e3 * (np.array(m["offset"]) - t["offset"])).tolist(),
                 "offset_sigma_um": m["offset_sigma_um"],
                 "distance_%": 100 * (m["distance_from_lens"] / t["distance_from_lens"] - 1),
                 "residual": r["residual_px"], "axis": r["main_lens_axis"]["axis_st_mm"],
                 "dead_inside": [int(zero[t["dead"] & inside].sum()), int((t["dead"] & inside).sum())],
                 "false": int(false.sum()), "used": r["microimages"]["used"],
                 "types": r["focal_length_types"]["source"]})
    assert abs(m["pitch"] / t["pitch"] - 1) < 5e-4
    assert abs(m["rotation"] - t["rotation"]) < 0.02
    assert np.linalg.norm(np.array(m["offset"]) - t["offset"]) < 0.5e-3
    assert abs(m["distance_from_lens"] / t["distance_from_lens"] - 1) < 2e-3
    # every true microimage's lenslet has its true focal length in the calibrated model
    focal, dist = _focal_lengths_at(cal.scene.camera("plenoptic"), t["centres"])
    assert dist.max() < 0.3 and np.array_equal(focal, t["focal_lengths"])
    # dead pixels inside the microimages all found; few others removed (hot pixels are the dark's)
    assert zero[t["dead"] & inside].all()
    assert false.sum() < 1e-3 * zero.size, false.sum()
    assert zero[t["hot"]].all()


def test_dead_pixels_three_camera_40_plenoptic(cache, tmp_path):
    """The 400² plenoptic camera of the three-camera 40³ set-up, as ``raw_study.py --setup three40`` makes
    it (its white and dark frames, the "half pitch" array): the white calibration's weights
    remove all 28 dead pixels, 5 of them on microimage rims at 7–40 % of the peak, and under
    0.1 % of the others."""
    import raw_study
    base = raw_study.base_scene("three40")
    i = [c["name"] for c in base["camera"]].index("plenoptic")
    cam = raw_study.raw_camera(base, i, cache)
    cam.white(tmp_path / "white.tif")
    cam.dark(tmp_path / "dark.tif")
    base["camera"][i]["measurement"] = {"bit_depth": 12, "bayer_pattern": raw_study.BAYERS[i]}
    cal = calibrate_white(Scene.from_dict(base, base_dir=tmp_path), "plenoptic", "white.tif", "dark.tif")
    t, zero = cam.truth, cal.weights == 0
    white = cam.traced("white")
    false = zero & ~t["dead"] & ~t["hot"]
    print("dead found", int(zero[t["dead"]].sum()), "of", int(t["dead"].sum()), "at white/peak",
          np.round(np.sort(white[t["dead"]] / white.max()), 3).tolist(), "false", int(false.sum()))
    assert t["dead"].sum() == 28 and zero[t["dead"]].all()
    assert false.sum() < 1e-3 * zero.size, false.sum()


def test_nominal_array_is_not_the_true_one(cache, tmp_path):
    """The cases above are not won by the nominal array: its microimage centres are off the true
    ones by more than the calibrated array's, everywhere but the centre."""
    cam, cal = _calibrated("-0.45 deg, 1/6 pitch, pitch +0.4 %", cache, tmp_path)
    from flame_tomography.backend.calibration.lattice import magnification, st_to_pixels
    truth = cam.truth["centres"]

    def miss(camera):
        from scipy.spatial import cKDTree

        from flame_tomography.backend.model.cameras import _reaching_lenslets
        lens = np.array(_reaching_lenslets(camera))[:, :2]
        rc_ = st_to_pixels(lens * magnification(camera) - np.asarray(camera.detector_offset), camera)
        return cKDTree(rc_).query(truth)[0]

    nominal = Scene.from_dict(cam.nominal_scene).camera("plenoptic")
    assert np.percentile(miss(nominal), 90) > 0.5 > 10 * np.percentile(miss(cal.scene.camera("plenoptic")), 90)
    assert math.isfinite(cal.report()["residual_px"]["rms"])


def test_raw_study(tmp_path, cache):
    """Calibrate then reconstruct from raw flame images (``raw_study.py``, the "fine" set-up: the
    three cameras of paper_three_cameras_small.toml on 48³ voxels of 2.1 mm, torch, three paired
    noise seeds): within 0.03 Dice of reconstructing from the tracer's ideal float images with the
    true array, in every seed; with the nominal array worse — Dice, correlation and the plenoptic
    camera's χ² per pixel — by more than three standard deviations of the paired difference over
    the seeds (the noise's spread, measured, not assumed), in every seed."""
    import raw_study
    r = raw_study.run(tmp_path, cache, setup="fine", seeds=3)
    seeds = r["seeds"]
    for s in seeds:
        assert abs(s["calibrated"]["three"]["dice_40"] - s["ideal"]["three"]["dice_40"]) <= 0.03
    p = r["paired"]["calibrated - nominal"]
    for key in ("dice_40", "correlation"):
        d = p[key]
        print(key, d)
        assert min(d["values"]) > 0 and d["mean"] > 3 * d["sd"], (key, d)
    gap = r["paired"]["chi2_plenoptic nominal - calibrated"]
    assert min(gap["values"]) > 0 and gap["mean"] > 3 * gap["sd"], gap
