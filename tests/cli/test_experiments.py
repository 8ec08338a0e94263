"""The experiments' helpers (``flame_tomography.experiments``) on small synthetic inputs;
the demo and the studies themselves run through the CLI (``make demo``, ``make study``)
and, at full size, in the slow tests."""
from types import SimpleNamespace

import numpy as np
import pytest
import scenes

from flame_tomography.backend.scene.scene import Scene
from flame_tomography.experiments import bench, demo, studies


def test_noisy_images_exposure_and_weights():
    images = {"bright": np.full((30, 30), 4.0), "dim": np.full((30, 30), 0.5)}
    noisy, weights = demo.noisy_images(images, peak_photons=1e4, seed=1)
    again, _ = demo.noisy_images(images, peak_photons=1e4, seed=1)
    assert all(np.array_equal(noisy[n], again[n]) for n in images)           # repeatable
    for n, y in images.items():
        assert noisy[n].dtype == np.float32 and noisy[n].mean() == pytest.approx(y.mean(), rel=0.01)
        assert weights[n].shape == y.shape and np.ptp(weights[n]) == 0
    # the same photons at each brightest pixel: the weight (1/variance) scales as 1/peak²
    assert weights["bright"].flat[0] == 1.0
    assert weights["dim"].flat[0] == pytest.approx((4.0 / 0.5) ** 2, rel=0.02)


def test_truth_on_grid_averages_a_finer_volume():
    sc = Scene.from_dict(scenes.scene(scenes.single_lens("a", pixels=8), shape=(4, 4, 4)))
    fine = np.random.default_rng(0).random((8, 8, 8))
    x, grid, truth = demo.truth_on_grid(sc, fine)
    assert x is fine and grid == sc.volume.refined(2) and truth.shape == (4, 4, 4)
    np.testing.assert_allclose(truth[0, 0, 0], fine[:2, :2, :2].mean())
    assert demo.truth_on_grid(sc, truth)[2] is truth                          # same grid: unchanged


def test_tables_and_backend_choice():
    q = {"relative_l2": 0.5, "dice_40": 0.75, "correlation": 0.9, "sum_ratio": 1.02}
    assert demo.quality_table([("set-up", q)]).splitlines()[2] == "| set-up | 0.500 | 0.750 | 0.900 | 1.020 |"
    assert demo.auto_backend("csr") == ("csr", "numpy") and demo.auto_backend("numpy") == ("numpy", "numpy")
    assert demo.gains_text({"a": 1.0, "b": 0.79}, {"a": 1.0, "b": 0.8}) == "a 1.000 (true 1.000), b 0.790 (true 0.800)"


def test_tracer_recording_is_what_cameras_record(tmp_path):
    """The demo's images come from the tracer, not the model: each camera's gain times the
    traced image, with shot and read noise (negative pixels), the traced images cached."""
    d = scenes.scene(scenes.single_lens("a", pixels=12, pitch=0.2, k=2),
                     scenes.single_lens("b", pixels=12, pitch=0.2, k=2, yaw=30), shape=(4, 4, 4), voxel=8.0)
    d["phantom"]["supersample"] = 2
    sc = Scene.from_dict(d)
    rec = demo.tracer_recording(sc, peak_photons=1e6, cache_dir=tmp_path)
    assert rec.source == "tracer" and rec.gains == {"a": 1.0, "b": 0.8}
    assert rec.truth.shape == (4, 4, 4) and rec.truth_fine.shape == (8, 8, 8)
    for n in ("a", "b"):
        img = rec.images[n]
        assert img.shape == (12, 12) and (img < 0).any()
        assert img.sum() == pytest.approx(rec.gains[n] * rec.clean[n].sum(), rel=0.05)
    again = demo.tracer_recording(sc, peak_photons=1e6, cache_dir=tmp_path)
    assert all(again.cached.values()) and all(np.array_equal(again.clean[n], rec.clean[n]) for n in ("a", "b"))


def test_blob_resolution_of_a_gaussian():
    n, sigma, vs = 21, 2.0, (1.0, 1.0, 2.0)
    ax = np.arange(n) - 10
    X, Y, Z = np.meshgrid(ax * vs[0], ax * vs[1], ax * vs[2], indexing="ij")
    blob = np.exp(-0.5 * (X ** 2 + Y ** 2 + Z ** 2) / sigma ** 2)
    res = studies.blob_resolution(blob, blob, (10, 10, 10), vs)
    for a in "xyz":
        assert res["recon"]["fwhm_mm"][a] == pytest.approx(2.3548 * sigma, rel=0.05)
        assert res["recon"]["rms_mm"][a] == pytest.approx(sigma, rel=0.05)
    assert res["peak_offset_mm"] == {"x": 0.0, "y": 0.0, "z": 0.0}
    assert res["axial_over_transaxial_rms"] == pytest.approx(1.0, rel=0.05)


def test_study_figure_is_written(tmp_path):
    prof = tuple(np.exp(-0.5 * (np.arange(9) - 4.0) ** 2) for _ in range(6))
    curve = SimpleNamespace(cost=[3.0, 2.0, 1.5])
    report = {"subsets_VI-B": {"cost_no_subsets": [3.0, 2.0], "cost_2_subsets": [2.5, 1.0]}}
    studies._plot_study({"VI-C three cameras": curve}, {"VI-C three cameras": prof}, report,
                        tmp_path / "study_curves.png", np.array([1.0, 1.0, 1.0]))
    assert (tmp_path / "study_curves.png").read_bytes()[:4] == b"\x89PNG"


def test_bench_scenes_and_one_camera():
    sc = bench.scaled_scene(4)
    assert sc.volume.shape == (4, 4, 4) and sc.camera_names == ["plenoptic", "left", "right"]
    assert bench.problem_scene("authors").camera_names == ["plenoptic", "left"]
    assert bench.authors_reconstruction_scene().camera_names == ["center", "left", "right"]
    three40 = bench.assembled_problem("three40")          # ``bench assembled three40``
    assert three40.volume.shape == (40, 40, 40) and three40.camera_names == ["plenoptic", "left", "right"]
    row = bench.bench_camera(sc, "left", csr=False)
    assert row["voxels"] == 64 and row["pixels"] == 16 * 16 and row["mf_product_s"] > 0
    assert row["mf_bytes"] > 0 if row["mf_on"] == "opencl" else row["mf_on"] == "host"
    assert "csr_product_s" not in row
