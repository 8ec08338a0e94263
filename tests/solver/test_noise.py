"""The noise model (backend/measurements/noise.py): estimated from the image itself on tracer images with
known noise (Poisson photon noise and Gaussian read noise as ``simulate.Noise`` draws them),
given values kept, and weights that do not bias a weighted fit."""
import numpy as np
import pytest
import tracer_data as T

from flame_tomography.backend.measurements.images import prepare
from flame_tomography.backend.measurements.noise import (
    FLOOR_PHOTONS,
    NoiseModel,
    estimate_noise,
    local_mean,
    noise_weights,
)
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


def information(image, **given) -> tuple[NoiseModel, np.ndarray, float]:
    """(the noise model, the weights, Σ w y²) of ``image``."""
    m = estimate_noise(image, **given)
    w = noise_weights(image, m, np.ones(image.shape, bool))
    return m, w, float(np.sum(w * np.asarray(image, np.float64) ** 2))


def picture(n: int = 64) -> np.ndarray:
    """A noise-free picture as the model renders one: two lobes, exactly 0 around them."""
    r, c = (np.mgrid[0:n, 0:n] + 0.5) / n
    y = np.exp(-0.5 * (((r - 0.55) / 0.12) ** 2 + ((c - 0.5) / 0.07) ** 2)) \
        + 0.5 * np.exp(-0.5 * (((r - 0.3) / 0.05) ** 2 + ((c - 0.45) / 0.05) ** 2))
    return np.where(y < 1e-3, 0.0, y)


def test_noise_free_images_get_the_floor(images):
    """No read noise (the tracer's image, no camera): weighted as the ideal sensor of
    ``FLOOR_PHOTONS`` over the image, so Σ w y² is about that, and the weights span about
    1 + the photons at the peak (the old floor, a read noise of 1e-5 of the peak: Σ w y² 7.5e7
    from the sampling noise the fit took for shot noise, a span of 5e4)."""
    y = images["left"]
    m, w, info = information(y)
    cap = FLOOR_PHOTONS / float(np.sum(np.clip(y, 0, None)))
    assert m.floor == FLOOR_PHOTONS and m.photons_per_unit <= cap
    assert m.read_noise == pytest.approx(1.0 / m.photons_per_unit)            # one photon
    assert np.isfinite(w).all() and w.min() > 0
    assert info == pytest.approx(FLOOR_PHOTONS, rel=0.1)
    assert w.max() / w.min() < 1 + 2 * m.photons_per_unit * y.max()
    assert "no read noise" in m.summary()["note"]


@pytest.mark.parametrize("which", ["picture", "left", "plen"])
def test_the_floor_does_not_grow_with_the_pixels(images, which):
    """The same image block-replicated 2×2 (4× the pixels, each with what one had) carries the
    same information Σ w y² (within 1.5 % measured; with the old floor 1e-4×, 23× and 2.4×: the fit
    took the picture's pixel-scale structure for noise).  Σ w y² does not depend on the images'
    units, so the same light over 4× the pixels alike."""
    y = picture() if which == "picture" else images[which]
    _, _, one = information(y)
    _, w, four = information(np.kron(y, np.ones((2, 2))))
    assert np.isfinite(w).all() and w.min() > 0
    assert four == pytest.approx(one, rel=0.03)


@pytest.mark.parametrize("read", [50.0, 1.0])
def test_recordings_are_not_floored(images, read):
    """An image with read noise, as the suite records them (5000 photons at the peak, read noise
    1 % of it) or from a sensor of one photon of read noise: its fitted noise is used as it is."""
    y, read_units, ppu = T.noisy(images["left"], 5000, read, seed=3)
    m, w, _ = information(y)
    assert m.floor == 0 and m.read_noise == pytest.approx(read_units, rel=0.3)
    valid = np.ones(y.shape, bool)
    s = local_mean(y, valid, 1, centre=False)[0]
    one_photon = 1.0 / m.photons_per_unit ** 2          # the variance's lower bound, as before the floor
    np.testing.assert_allclose(w, 1.0 / np.maximum(m.variance(np.maximum(s, 0.0)), one_photon), rtol=1e-12)


def test_what_the_scene_gives_is_kept_under_the_floor():
    """A read noise given as 0 stays 0 and the fitted photons get the floor; a given photons per unit
    stays and sets the photon the read noise is raised to; with both given nothing is floored,
    and the weights stay finite (one photon of variance at least)."""
    y = picture()
    cap = FLOOR_PHOTONS / float(y.sum())
    m, w, _ = information(y, read_noise=0.0)
    assert (m.read_noise, m.read_source, m.floor) == (0.0, "given", FLOOR_PHOTONS)
    assert m.photons_per_unit <= cap and np.isfinite(w).all() and w.max() <= m.photons_per_unit ** 2
    m, w, _ = information(y, photons_per_unit=10.0 * cap)
    assert m.photons_per_unit == 10.0 * cap and m.read_noise == pytest.approx(1.0 / (10.0 * cap))
    m, w, _ = information(y, read_noise=0.0, photons_per_unit=cap)
    assert m.floor == 0 and np.isfinite(w).all() and w.max() == pytest.approx(cap ** 2)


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
