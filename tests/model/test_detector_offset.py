"""The single-lens detector shifted in its own plane (``detector.offset``, the principal-point
offset a calibration finds): exact adjoint on both back-ends, the image moved by the shift in
pixels the README's convention says, and the model against the independent tracer."""
from __future__ import annotations

import mc_study
import numpy as np
import pytest
import scenes

from flame_tomography.backend import Scene
from flame_tomography.oracles import mc_tracer as mc

_OK, _WHY = mc_study.model_available()
pytestmark = pytest.mark.skipif(not _OK, reason=_WHY)


def _scene(offset, yaw=20.0, pixels=32, pitch=0.04):
    cam = scenes.single_lens(yaw=yaw, pitch_deg=10.0, k=3, pixels=pixels, pitch=pitch)
    cam["detector"]["offset"] = list(offset)
    return Scene.from_dict(scenes.scene(cam, shape=(8, 9, 10), voxel=1.0))


@pytest.mark.parametrize("backend, tol", [("opencl", 1e-5), ("numpy", 1e-12)])
def test_adjoint_with_offset(backend, tol, rng):
    A = _scene((0.07, -0.05)).system_model("cam", backend=backend)
    x = rng.random(A.volume_shape).astype(A.dtype)
    y = rng.random(A.image_shape).astype(A.dtype)
    Ax, Aty = A.forward(x).astype(np.float64), A.adjoint(y).astype(np.float64)
    lhs, rhs = np.vdot(Ax, y), np.vdot(x, Aty)
    assert abs(lhs - rhs) / max(abs(lhs), abs(rhs)) < tol


def test_offset_moves_the_picture_by_whole_pixels(rng):
    """A shift of (+2, -3) pitches along (s, t): the optical axis lands 2 columns right
    and 3 rows up of the centre (columns run along -s, rows along +t), so pixel (r, c) of the
    shifted detector sees what pixel (r - 3, c - 2) of the centred one sees."""
    pitch = 0.04
    x = np.zeros((8, 9, 10))
    x[2:6, 3:7, 3:7] = rng.random((4, 4, 4))
    y0 = _scene((0.0, 0.0), pitch=pitch).system_model("cam", backend="numpy").forward(x)
    y1 = _scene((2 * pitch, -3 * pitch), pitch=pitch).system_model("cam", backend="numpy").forward(x)
    assert np.abs(y0).max() > 0
    np.testing.assert_allclose(y1[3:, 2:], y0[:-3, :-2], rtol=1e-9, atol=1e-12 * np.abs(y0).max())


def test_offset_matches_monte_carlo():
    scene = mc_study.single_lens_scene(pose="oblique", shape=(20, 20, 20), voxel=0.5, pixels=48)
    cam = scene["camera"][0]
    cam["detector"]["offset"] = [0.0731, -0.0517]           # not whole pixels
    x = mc_study.blob_volume(scene["volume"]["shape"], seed=12)
    y_mc, se = mc.render(scene, cam["name"], x, 64, 2024)
    y = mc_study.model_image(scene, cam["name"], x, "pillbox", 8)
    nsd, floor = mc.nsd(y, y_mc), mc.noise_floor(y_mc, se)
    centred = {k: v for k, v in cam["detector"].items() if k != "offset"}
    y_centred = mc_study.model_image(dict(scene, camera=[dict(cam, detector=centred)]), cam["name"], x, "pillbox", 8)
    assert floor < 1e-3
    assert nsd < 1e-2, f"NSD {nsd:.3e} (floor {floor:.1e})"
    assert mc.nsd(y_centred, y_mc) > 10 * nsd          # the shift is seen: the centred model is far off
