"""The noise model (backend/measurements/noise.py): estimated from the image itself on tracer images with
known noise (Poisson photon noise and Gaussian read noise as ``simulate.Noise`` draws them),
given values kept, and weights that do not bias a weighted fit."""
import numpy as np
import pytest
import tracer_data as T

from flame_tomography.backend.measurements.images import prepare
from flame_tomography.backend.measurements.noise import NoiseModel, estimate_noise, noise_weights
from flame_tomography.backend.scene.scene import Scene


@pytest.fixture(scope="module")
def images():
    """Tracer images of the plume (bright core, dim mantle): a single-lens camera of 96²
    pixels and the plenoptic camera at 128² pixels (microimages of 18 pixels)."""
    return {"left": T.clean("plume", "left", pixels=96), "plen": T.clean("plume", "plen", pixels=128, spp=256)}


@pytest.mark.parametrize("camera,peak,read", [
    ("left", 1000, 2.0), ("left", 300, 4.0),
    # an open problem: since the tracer's upright plenoptic images, photons_per_unit reads 0.79 of
    # the truth here (the microimages' pixel-scale structure taken for shot noise)
    pytest.param("plen", 200, 3.0, marks=pytest.mark.xfail(strict=True, reason="plenoptic photons_per_unit "
                                                                           "0.79 of the truth"))])
def test_noise_is_estimated_within_20_percent(images, camera, peak, read):
    """Measured over 8 noise draws (this test: the first): single lens read noise 0.94–1.03,
    photons per unit 0.96–1.14 of the truth; plenoptic 0.96–0.99 and 0.76–1.11 (mean 0.95:
    its microimages hold picture at the pixel scale, and the tracer's own sampling noise,
    that the residuals take for shot noise; at 1000 photons it reads 0.85)."""
    y, read_units, ppu = T.noisy(images[camera], peak, read, seed=0)
    assert (y < 0).sum() > 100                       # read noise makes negative pixels
    m = estimate_noise(y)
    assert m.read_source == m.photons_source == "estimated" and m.order == 4
    assert m.read_noise == pytest.approx(read_units, rel=0.2)
    assert m.photons_per_unit == pytest.approx(ppu, rel=0.2)


def test_given_values_are_kept_and_the_other_is_fitted(images):
    y, read_units, ppu = T.noisy(images["left"], 1000, 2.0, seed=1)
    m = estimate_noise(y, read_noise=read_units)
    assert m.read_noise == read_units and m.read_source == "given" and m.photons_source == "estimated"
    assert m.photons_per_unit == pytest.approx(ppu, rel=0.15)
    m = estimate_noise(y, photons_per_unit=2 * ppu)
    assert m.photons_per_unit == 2 * ppu and m.read_source == "estimated"
    both = estimate_noise(y, read_noise=0.5, photons_per_unit=3.0)
    assert (both.read_noise, both.photons_per_unit, both.read_source) == (0.5, 3.0, "given")
    # the scene keys reach the weights through prepare(), and the report says which were given
    sc = Scene.from_dict(T.scene_dict())
    sc.measurements["left"].read_noise = read_units
    y48 = T.noisy(T.clean("plume", "left"), 1000, 2.0, seed=1)[0]          # the scene's camera: 48²
    got = prepare(sc, {"left": y48})["left"]
    rep = got.summary()["noise"]
    assert rep["read_noise"] == read_units and rep["read_noise_source"] == "given"
    assert rep["photons_per_unit_source"] == "estimated"


def test_bayer_sites_and_dead_pixels(images):
    """With a Bayer channel the estimate runs on that colour's sub-lattices, dead pixels
    (weight 0) are never used, whatever they hold."""
    y, read_units, ppu = T.noisy(images["left"], 1000, 2.0, seed=2)
    rng = np.random.default_rng(0)
    valid = rng.uniform(size=y.shape) > 0.02
    bad = np.where(valid, y, 1e3)
    m = estimate_noise(bad, valid)
    assert m.read_noise == pytest.approx(read_units, rel=0.2) and m.photons_per_unit == pytest.approx(ppu, rel=0.25)
    from flame_tomography.backend.measurements.raw import bayer_mask
    green = bayer_mask(y.shape, "green")
    m = estimate_noise(np.where(green, y, -5.0), green, "green")
    assert m.read_noise == pytest.approx(read_units, rel=0.2) and m.photons_per_unit == pytest.approx(ppu, rel=0.25)


def test_noise_free_images_get_the_floor(images):
    m = estimate_noise(images["left"])
    assert m.floor > 0 and m.read_noise == pytest.approx(1e-5 * images["left"].max(), rel=0.1)
    w = noise_weights(images["left"], m, np.ones(images["left"].shape, bool))
    assert np.isfinite(w).all() and w.min() > 0


def test_leave_one_out_weights_do_not_bias_a_weighted_fit(images):
    """Fitting ``y ≈ g p`` (p the noise-free image) by weighted least squares: weights from
    each pixel's own value are larger where its noise is negative and bias g low; weights
    from its neighbours (noise_weights) do not.  Over 8 noise draws at 30 photons at the
    peak: own-value weights 0.95 (5 % low), leave-one-out 1.000 ± 0.003."""
    p = images["left"]
    own, loo = [], []
    for seed in range(8):
        y, read_units, ppu = T.noisy(p, 30, 1.0, seed=seed)
        model = NoiseModel(read_units, ppu, "given", "given")
        w_own = 1.0 / model.variance(np.maximum(y, 0.0))
        w_loo = noise_weights(y, model, np.ones(y.shape, bool))
        own.append(np.sum(w_own * y * p) / np.sum(w_own * p * p))
        loo.append(np.sum(w_loo * y * p) / np.sum(w_loo * p * p))
    assert np.mean(own) < 0.97
    assert np.mean(loo) == pytest.approx(1.0, abs=0.005)
