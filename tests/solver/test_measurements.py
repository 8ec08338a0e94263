"""Measured data: Bayer masks, bad arrays, NaN and negative pixels, image and weight files."""
import json
import warnings

import numpy as np
import pytest
from solver_helpers import S, reconstruct

from flame_tomography.backend.files.io import write_image
from flame_tomography.backend.measurements.images import (
    MeasurementError,
    MeasurementWarning,
    load_measurements,
    prepare,
)
from flame_tomography.backend.measurements.raw import bayer_mask
from flame_tomography.backend.scene.scene import Scene


def test_bayer_masks():
    m = {c: bayer_mask((4, 6), c) for c in ("red", "green", "blue")}
    assert m["red"][0, 0] and m["green"][0, 1] and m["green"][1, 0] and m["blue"][1, 1]
    assert np.array_equal(m["red"].astype(int) + m["green"] + m["blue"], np.ones((4, 6), int))
    assert m["green"].sum() == 12


def test_bad_arrays_are_clear_errors(three):
    sc, ops, x, images = three
    good = dict(images)
    with pytest.raises(MeasurementError, match=r"camera 'b'.*12×20.*20 rows × 20 columns"):
        prepare(sc, good | {"b": np.ones((12, 20))})
    with pytest.raises(MeasurementError, match="camera 'c'.*all zero"):
        prepare(sc, good | {"c": np.zeros((20, 20))})
    neg = images["a"].copy()
    neg[3, 4] = -0.5
    with pytest.raises(MeasurementError, match=r"camera 'a'.*1 negative pixel.*\(3, 4\).*allow_negative=False"):
        prepare(sc, good | {"a": neg}, allow_negative=False)      # refused only when asked to
    with pytest.raises(MeasurementError, match="camera 'a': weight image.*5×5"):
        prepare(sc, good, {"a": np.ones((5, 5))})
    with pytest.raises(MeasurementError, match="negative"):
        prepare(sc, good, {"a": -np.ones((20, 20))})
    with pytest.raises(MeasurementError, match="unknown camera"):
        prepare(sc, good | {"zzz": images["a"]})
    with pytest.raises(MeasurementError, match="no pixel has a positive weight"):
        prepare(sc, good, {"a": np.zeros((20, 20))})


def test_negative_pixels_are_data_and_counted(three):
    """Negative pixels are accepted by default, kept as they are and counted per camera
    (weighted pixels only: a pixel of weight 0 is not data)."""
    sc, ops, x, images = three
    neg = images["a"].copy()
    neg[3, 4], neg[5, 6], neg[7, 8] = -0.5, -1e-3, -2.0
    w = np.ones((20, 20))
    w[7, 8] = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", MeasurementWarning)          # no warning for read noise
        m = prepare(sc, images | {"a": neg}, {"a": w})
    assert m["a"].image[3, 4] == -0.5 and m["a"].image[5, 6] == np.float32(-1e-3)
    assert m["a"].negative_pixels == 2 and m["b"].negative_pixels == 0
    assert m["a"].summary()["negative_pixels"] == 2


def test_read_noise_reconstruction_counts_negative_pixels(three, tmp_path):
    """Images with zero-mean Gaussian read noise (many negative pixels) reconstruct with the
    default settings, and report.json counts each camera's negative pixels exactly."""
    from flame_tomography.backend.files.outputs import write_reconstruction
    sc, ops, x, images = three
    rng = np.random.default_rng(5)
    sigma = 0.005 * max(float(y.max()) for y in images.values())
    noisy = {n: (y + rng.normal(0.0, sigma, y.shape)).astype(np.float32) for n, y in images.items()}
    counts = {n: int((y < 0).sum()) for n, y in noisy.items()}
    assert all(c > 0 for c in counts.values())
    settings = S(iterations=30, beta=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("error", MeasurementWarning)
        r = reconstruct(sc, noisy, settings=settings, backend="csr", operators=ops)
    assert {n: m["negative_pixels"] for n, m in r.report()["measurements"].items()} == counts
    assert np.isfinite(r.volume).all() and r.volume.min() >= 0
    # as good as from the noise-free images with the same (noise-model) weights
    w = {n: m.weights for n, m in prepare(sc, noisy).items()}
    assert all(m["noise"]["read_noise_source"] == "estimated" for m in r.report()["measurements"].values())
    clean = reconstruct(sc, images, w, settings=settings, backend="csr", operators=ops, noise_weights=False)
    corr = {k: np.corrcoef(v.ravel(), x.ravel())[0, 1] for k, v in (("noisy", r.volume), ("clean", clean.volume))}
    assert corr["noisy"] > corr["clean"] - 0.01 and corr["clean"] > 0.85, corr
    write_reconstruction(sc, r, tmp_path / "out")
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert {n: m["negative_pixels"] for n, m in rep["measurements"].items()} == counts
    for m in rep["measurements"].values():           # the noise model each camera's weights came from
        assert m["noise"]["read_noise_source"] == "estimated"
        # from 20² pixels only (measured 0.70 of σ on the smallest camera); 20 % on real sizes: test_noise
        assert m["noise"]["read_noise"] == pytest.approx(sigma, rel=0.35)


def test_nan_pixels_warn_and_get_zero_weight(three):
    sc, ops, x, images = three
    bad = images["b"].copy()
    bad[2, 3] = np.nan
    bad[5, 5] = np.inf
    with pytest.warns(MeasurementWarning, match=r"camera 'b'.*2 NaN/inf pixel.*weight 0"):
        m = prepare(sc, images | {"b": bad})
    assert m["b"].weights[2, 3] == 0 and m["b"].weights[5, 5] == 0 and np.isfinite(m["b"].image).all()
    with pytest.warns(MeasurementWarning):
        r = reconstruct(sc, images | {"b": bad}, settings=S(iterations=3), backend="csr", operators=ops)
    assert np.isfinite(r.volume).all()


def test_load_measurements_prefers_exr_and_checks_files(scene_files, three, tmp_path):
    sc = Scene.load(scene_files / "scene.toml")
    m = load_measurements(sc, scene_files / "images")
    assert m["a"].image_source.endswith("a.exr")
    np.testing.assert_allclose(m["b"].image, three[3]["b"].astype(np.float32), rtol=1e-6)
    partial = tmp_path / "partial"
    write_image(partial / "a.exr", three[3]["a"])
    with pytest.raises(MeasurementError, match=r"(?s)camera 'b': no image.*b\.exr.*camera 'c'"):
        load_measurements(sc, partial)
    write_image(partial / "b.tif", np.ones((7, 7)))
    write_image(partial / "c.exr", three[3]["c"])
    with pytest.raises(MeasurementError, match=r"camera 'b'.*b\.tif is 7×7"):
        load_measurements(sc, partial)
    # [camera.measurement] with weights (PNG mask, scaled to 0/1) and a Bayer channel
    d = sc.to_dict()
    mask = np.ones((20, 20))
    mask[:4] = 0
    write_image(tmp_path / "mask.png", mask)
    for c in d["camera"]:
        c["measurement"] = {"image": str(scene_files / "images" / f"{c['name']}.exr")}
    d["camera"][0]["measurement"] |= {"weights": "mask.png", "bayer": "green"}
    sc2 = Scene.from_dict(d, base_dir=tmp_path)
    m2 = load_measurements(sc2, noise_weights=False)
    assert set(np.unique(m2["a"].weights)) == {0.0, 1.0}
    assert m2["a"].weights[:4].sum() == 0 and m2["a"].weights[10, 10] == 0 and m2["a"].weights[10, 11] == 1
    # by default the noise model's inverse variances multiply in: the same pixels, other values
    m3 = load_measurements(sc2)
    np.testing.assert_array_equal(m3["a"].weights > 0, m2["a"].weights > 0)
    assert m3["a"].noise is not None and m3["a"].summary()["noise"]["read_noise_source"] == "estimated"
    d["camera"][1]["measurement"] = {"image": "nowhere.exr"}
    with pytest.raises(MeasurementError, match="camera 'b'.*nowhere.exr.*does not exist"):
        load_measurements(Scene.from_dict(d, base_dir=tmp_path))


def test_camera_weights_reads_the_scene_weight_files(three, tmp_path):
    """The one reader of weight files (CLI and add-on): PNG masks scaled to 0/1, float
    files as stored, cameras without weights left out, a missing file a clear error."""
    from flame_tomography.backend.measurements.images import camera_weights
    sc = three[0]
    d = sc.to_dict()
    mask = np.ones((20, 20))
    mask[:3] = 0
    write_image(tmp_path / "mask.png", mask)
    inv_var = np.full((20, 20), 2.5, np.float32)
    write_image(tmp_path / "inv_var.exr", inv_var)
    d["camera"][0]["measurement"] = {"weights": "mask.png"}
    d["camera"][1]["measurement"] = {"weights": "inv_var.exr"}
    w, src = camera_weights(Scene.from_dict(d, base_dir=tmp_path), ["a", "b", "c"])
    assert set(w) == {"a", "b"} and src["a"].endswith("mask.png")
    assert set(np.unique(w["a"])) == {0.0, 1.0} and w["a"][:3].sum() == 0
    np.testing.assert_array_equal(w["b"], inv_var)
    d["camera"][2]["measurement"] = {"weights": "nowhere.png"}
    with pytest.raises(MeasurementError, match="camera 'c'.*weights.*nowhere.png.*does not exist"):
        camera_weights(Scene.from_dict(d, base_dir=tmp_path), ["c"])


def test_inverse_variance_weights(rng):
    """Poisson images with ppu photons per unit: W_c = ppu / mean(lit y), relative to the
    first camera; bad images are errors."""
    from flame_tomography.backend.measurements.weights import inverse_variance_weights
    y = {"a": rng.poisson(50, (6, 7)) / 10.0, "b": rng.poisson(200, (6, 7)) / 4.0}
    ppu = {"a": 10.0, "b": 4.0}
    w = inverse_variance_weights(y, ppu)
    expected_b = (4.0 / y["b"][y["b"] > 0].mean()) / (10.0 / y["a"][y["a"] > 0].mean())
    assert w["a"].dtype == np.float32 and np.all(w["a"] == 1) and w["b"].shape == (6, 7)
    np.testing.assert_allclose(w["b"], expected_b, rtol=1e-6)
    bad = y["b"].copy()
    bad[0, 0] = np.nan
    with pytest.raises(MeasurementError, match="camera 'b'.*NaN"):
        inverse_variance_weights(y | {"b": bad}, ppu)
    with pytest.raises(MeasurementError, match="camera 'a'.*no lit pixel"):
        inverse_variance_weights({"a": np.zeros((3, 3))}, ppu)
