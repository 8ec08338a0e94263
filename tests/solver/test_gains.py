"""Gains on the model side (y_c ≈ g_c A_c x): recovered without shrinkage on noisy tracer
data (a smooth flame on a grid twice as fine, Poisson and read noise, gains 1, 2 and 0.5
unknown to the solver), with the cameras' brightness differing 1:100 and the reference
camera the dimmest; the volume in the reference camera's units."""
import numpy as np
import pytest
import tracer_data as T

from flame_tomography.backend.model.volume import downsample
from flame_tomography.backend.scene.scene import ReconstructionSettings as S
from flame_tomography.backend.solver import build_problem, reconstruct

GAINS = {"plen": 1.0, "left": 2.0, "right": 0.5}


@pytest.fixture(scope="module")
def data():
    """The scene, its CSR operators and noisy images of the smooth flame and the torch (1000
    photons at each camera's peak, 2 photons of read noise)."""
    sc, ops = T.scene_and_operators("csr")
    images = {kind: {cam: T.noisy(T.clean(kind, cam), 1000.0, 2.0, GAINS[cam], seed=i)[0]
                     for i, cam in enumerate(("plen", "left", "right"))} for kind in ("smooth", "torch")}
    return sc, ops, images


@pytest.mark.parametrize("kind", ["smooth", "torch"])
def test_gains_and_scale_are_recovered(data, kind):
    """Default settings (100 iterations).  Measured: smooth flame gains 1.9962 and 0.5017,
    sum 0.996 of the truth; torch 1.9919 and 0.4977, sum 1.005."""
    sc, ops, all_images = data
    images = all_images[kind]
    peaks = {n: float(y.max()) for n, y in images.items()}
    assert max(peaks.values()) / peaks["plen"] >= 100 and min(peaks, key=peaks.get) == "plen"
    r = reconstruct(sc, images, settings=S(iterations=100), backend="csr", operators=ops)
    assert r.info["reference_camera"] == "plen" and r.gains["plen"] == 1.0
    for cam in ("left", "right"):
        assert r.gains[cam] == pytest.approx(GAINS[cam], rel=0.01), r.gains
    truth = downsample(T.truth(kind), T.FINE)               # in the plenoptic camera's units (its gain is 1)
    assert r.volume.sum() == pytest.approx(truth.sum(), rel=0.02)
    assert np.corrcoef(r.volume.ravel(), truth.ravel())[0, 1] > (0.9 if kind == "smooth" else 0.8)


def test_another_reference_camera_sets_other_units(data):
    """With the left camera (gain 2) as the reference the gains are relative to it and the
    volume comes out twice as large (its units)."""
    sc, ops, all_images = data
    r = reconstruct(sc, all_images["smooth"], settings=S(iterations=100, reference_camera="left"), backend="csr",
                    operators=ops)
    assert r.gains["left"] == 1.0
    assert r.gains["plen"] == pytest.approx(0.5, rel=0.01) and r.gains["right"] == pytest.approx(0.25, rel=0.01)
    truth = downsample(T.truth("smooth"), T.FINE)
    assert r.volume.sum() == pytest.approx(2.0 * truth.sum(), rel=0.02)


def test_data_side_gains_are_biased_by_the_noise(data):
    """Why the gain is on the model: at the true volume the model-side estimate
    y_cᵀW p_c / p_cᵀW p_c does not move with the noise, the paper's data-side γ_c = p_cᵀW y_c /
    y_cᵀW y_c (A x ≈ γ y; the truth is 1) has the noise variance in its denominator and
    falls as the camera gets dimmer.  Measured (plenoptic camera, 2 photons of read noise):
    model side 1.015 at 1000 photons at the peak and 1.045 at 30; data side 0.962 and 0.582."""
    sc, ops, _ = data
    truth = downsample(T.truth("smooth"), T.FINE)
    p = ops["plen"].forward(truth)
    model_side, gamma = {}, {}
    for peak in (1000.0, 30.0):
        y = T.noisy(T.clean("smooth", "plen"), peak, 2.0, 1.0, seed=7)[0]
        pb = build_problem(sc, {"plen": y}, settings=S(iterations=1, support="none"), backend="csr", operators=ops)
        w, yy = np.asarray(pb.cams[0].w), np.asarray(pb.cams[0].y)
        model_side[peak] = np.sum(w * yy * p) / np.sum(w * p * p)
        gamma[peak] = np.sum(w * p * yy) / np.sum(w * yy * yy)
    assert all(abs(v - 1.0) < 0.05 for v in model_side.values()), model_side
    assert gamma[30.0] < 0.7 and gamma[30.0] < 0.7 * gamma[1000.0], gamma
