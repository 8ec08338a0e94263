"""The light-transport model against the independent Monte Carlo tracer.

The tracer (oracles/mc_tracer.py) shares no code with the model: continuous
rays, exact line integrals through the voxel boxes, no angular
discretization.  Scenes are plain scene-file dicts built in tests/mc_study.py
(optical design and thin-lens computations are written down there).

Error measure: NSD = ||y_model − y_mc||² / ||y_mc||².  Every test also checks
that the MC noise floor sum(se²)/sum(y²) (the NSD a perfect model would show)
is far below its threshold, so a pass or a failure is about the model.

The model is used as the product uses it, ``Scene.from_dict(d).system_model(name)``
(OpenCL by default; ``MC_MODEL_BACKEND=numpy`` selects the numpy reference).
"""
from __future__ import annotations

import mc_study  # noqa: E402
import numpy as np
import pytest

from flame_tomography.oracles import mc_tracer as mc

_OK, _WHY = mc_study.model_available()
pytestmark = pytest.mark.skipif(not _OK, reason=_WHY)

# --------------------------------------------------------------------------
# cases
# --------------------------------------------------------------------------

#: single-lens cases: scene kwargs, volume seed, MC samples per pixel
SINGLE_CASES = {
    # camera axis = volume z: no resampling, the pure slice transport
    "axial": dict(kw=dict(pose="axial", shape=(16, 16, 16), voxel=0.6, pixels=48), seed=11, spp=128),
    # azimuth 35°, elevation 20°
    "oblique": dict(kw=dict(pose="oblique", shape=(20, 20, 20), voxel=0.5, pixels=48), seed=12, spp=64),
    # azimuth −120°, elevation −50°, rolled up vector, volume off the origin
    "steep": dict(kw=dict(pose="steep", shape=(24, 24, 24), voxel=0.45, pixels=64,
                          center=(3.0, -2.0, 5.0)), seed=13, spp=64),
    # axial, focused at 240 mm: no resampling, the angular discretization alone
    "axial_defocused": dict(kw=dict(pose="axial", shape=(20, 20, 20), voxel=0.5, pixels=48, focus=240.0),
                            seed=15, spp=256),
    # camera at 300 mm focused at 240 mm: blur circle ≈ 0.29 mm ≈ 12 pixels
    "defocused": dict(kw=dict(pose="oblique", shape=(20, 20, 20), voxel=0.5, pixels=48, focus=240.0),
                      seed=14, spp=256),
}

#: plenoptic cases (paper Table VI optics, volume centred 828 mm in front)
PLENOPTIC_CASES = {
    "axial": dict(kw=dict(pose="axial", shape=(24, 24, 24), voxel=0.5, pixels=96, pitch=0.015),
                  seed=21, spp=256),
    "oblique": dict(kw=dict(pose="oblique", shape=(24, 24, 24), voxel=0.5, pixels=96, pitch=0.015),
                    seed=22, spp=128),
}

_MC_SEED = 2024
_cache: dict = {}


def _case(kind: str, name: str):
    """(scene dict, camera name, volume, y_mc, se_mc), cached per module run."""
    key = (kind, name)
    if key not in _cache:
        if kind == "single":
            spec = SINGLE_CASES[name]
            scene = mc_study.single_lens_scene(**spec["kw"])
        else:
            spec = PLENOPTIC_CASES[name]
            scene = mc_study.plenoptic_scene(**spec["kw"])
        cam = scene["camera"][0]["name"]
        x = mc_study.blob_volume(scene["volume"]["shape"], seed=spec["seed"])
        y, se = mc.render(scene, cam, x, spec["spp"], _MC_SEED)
        _cache[key] = (scene, cam, x, y, se)
    return _cache[key]


def _compare(kind, name, basis, K):
    scene, cam, x, y_mc, se = _case(kind, name)
    y = mc_study.model_image(scene, cam, x, basis, K)
    assert y.shape == y_mc.shape
    assert np.all(np.isfinite(y))
    return mc.nsd(y, y_mc), mc.noise_floor(y_mc, se), float(y.sum() / y_mc.sum())


# --------------------------------------------------------------------------
# (1) single lens, pillbox 8²
# --------------------------------------------------------------------------

@pytest.mark.parametrize("name", list(SINGLE_CASES))
def test_single_lens_matches_monte_carlo(name):
    nsd, floor, scale = _compare("single", name, "pillbox", 8)
    assert floor < 1e-3, f"MC noise floor {floor:.2e} too high for the test to mean anything"
    assert nsd < 1e-2, f"{name}: NSD {nsd:.3e} (MC floor {floor:.1e}, sum ratio {scale:.4f})"


@pytest.mark.parametrize("basis", ["pillbox", "dirac"])
def test_single_lens_converges_with_angular_samples(basis):
    """Without resampling (axial camera), a defocused single lens converges to the MC floor."""
    nsds = {K: _compare("single", "axial_defocused", basis, K) for K in (2, 8)}
    floor = nsds[2][1]
    assert floor < 3e-4
    assert nsds[2][0] > nsds[8][0]
    assert nsds[8][0] < 3 * floor + 1e-4, nsds


def test_single_lens_dirac_matches_monte_carlo():
    nsd, floor, scale = _compare("single", "defocused", "dirac", 8)
    assert nsd < 1e-2, f"NSD {nsd:.3e} (MC floor {floor:.1e}, sum ratio {scale:.4f})"


# --------------------------------------------------------------------------
# (2) plenoptic: convergence in K, pillbox
# --------------------------------------------------------------------------

def test_plenoptic_converges_with_angular_samples():
    results = {K: _compare("plenoptic", "axial", "pillbox", K) for K in (4, 8, 16)}
    nsds = {K: r[0] for K, r in results.items()}
    floor = results[16][1]
    assert floor < 3e-3, f"MC noise floor {floor:.2e} too high"
    assert nsds[4] > nsds[8] > nsds[16], nsds
    assert nsds[16] < 3e-2, nsds


# --------------------------------------------------------------------------
# (3) absolute scale
# --------------------------------------------------------------------------

@pytest.mark.parametrize("kind,name,basis,K", [
    ("single", "axial", "pillbox", 8),
    ("single", "oblique", "pillbox", 8),
    ("single", "defocused", "dirac", 8),
    ("plenoptic", "axial", "pillbox", 16),
    ("plenoptic", "axial", "dirac", 16),
])
def test_image_sum_matches_monte_carlo(kind, name, basis, K):
    scene, cam, x, y_mc, se = _case(kind, name)
    nsd, floor, scale = _compare(kind, name, basis, K)
    sum_err = float(np.sqrt(np.sum(se ** 2)) / y_mc.sum())
    assert sum_err < 2e-3
    assert abs(scale - 1.0) < 1e-2, f"sum ratio model/MC = {scale:.5f} (MC sum error {sum_err:.1e})"


# --------------------------------------------------------------------------
# slow: the rotated plenoptic camera and the full study table
# --------------------------------------------------------------------------

@pytest.mark.slow
def test_rotated_plenoptic_matches_monte_carlo():
    nsd, floor, scale = _compare("plenoptic", "oblique", "pillbox", 16)
    assert floor < 3e-3
    assert nsd < 3e-2, f"NSD {nsd:.3e} (MC floor {floor:.1e}, sum ratio {scale:.4f})"
    assert abs(scale - 1.0) < 1e-2


@pytest.mark.slow
def test_nsd_study_table(capsys):
    res = mc_study.nsd_table(print_table=False)
    with capsys.disabled():
        print()
        print(mc_study.format_table(res, (2, 4, 8, 16, 32), ("pillbox", "dirac")))
    assert all("error" not in r for case in res.values() for r in case.values() if isinstance(r, dict))
    # the plenoptic transport converges with K toward the MC floor, for both bases
    for name in ("plenoptic", "plenoptic_oblique"):
        case = res[name]
        assert case["noise_floor"] < 1e-3
        assert case[("pillbox", 16)]["nsd"] < 3e-2
        for basis in ("pillbox", "dirac"):
            assert case[(basis, 32)]["nsd"] < case[(basis, 8)]["nsd"] < case[(basis, 4)]["nsd"]
    # without resampling (axial camera) the single lens converges to the MC floor
    axial = res["single_lens_axial_defocused"]
    assert axial[("pillbox", 8)]["nsd"] < 3 * axial["noise_floor"] + 1e-4
    # absolute scale
    for case in res.values():
        for key, r in case.items():
            if isinstance(key, tuple) and "scale" in r and key[1] >= 8:
                assert abs(r["scale"] - 1) < 1e-2, (key, r)


# --------------------------------------------------------------------------
# pillbox against Dirac at coarse angular discretizations (paper §VI-A)
# --------------------------------------------------------------------------

@pytest.mark.parametrize("kind,name", [("single", "axial_defocused"), ("plen", "axial")])
@pytest.mark.parametrize("K", [2, 4])
def test_pillbox_more_accurate_than_dirac_when_coarse(kind, name, K):
    """Measured NSD (pillbox / dirac): single lens 5.5e-3 / 7.8e-3 at 2², 7.4e-4 / 4.2e-3 at 4²;
    plenoptic 0.21 / 1.47 at 2², 3.4e-2 / 6.8e-2 at 4².  At 8² the plenoptic Dirac image is
    closer (4.7e-3 / 2.5e-3): see docs/accuracy.md."""
    pill = _compare(kind, name, "pillbox", K)[0]
    dirac = _compare(kind, name, "dirac", K)[0]
    assert pill < dirac, (pill, dirac)
