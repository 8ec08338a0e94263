"""A microlens array turned and shifted on the sensor (``microlens_array.rotation``,
``offset``) and a plenoptic sensor off the main lens's axis (``detector.offset``): the
lenslets the model places are the independent tracer's, the model's images agree with the
tracer's as closely as for a perfect array (and the nominal array's do not), and the
operator stays exactly adjoint."""
from __future__ import annotations

import copy

import mc_study
import numpy as np
import pytest
import scenes

from flame_tomography.backend import Scene
from flame_tomography.backend.model.cameras import _reaching_lenslets
from flame_tomography.oracles import mc_tracer as mc

_OK, _WHY = mc_study.model_available()
pytestmark = pytest.mark.skipif(not _OK, reason=_WHY)


@pytest.mark.parametrize("pattern", ["hex", "rect"])
@pytest.mark.parametrize("rotation, offset, detector_offset", [
    (0.0, (0.0, 0.0), (0.0, 0.0)), (0.3, (0.004, -0.003), (0.0, 0.0)), (-7.0, (0.071, 0.043), (0.05, -0.13))])
def test_model_places_the_lenslets_where_the_tracer_does(pattern, rotation, offset, detector_offset):
    """Every lenslet the model keeps (those whose light reaches the sensor) is one of the
    tracer's, with its centre and focal length, and the model keeps all the tracer's whose
    microimage centre lies on the sensor."""
    cam = scenes.plenoptic(pixels=64, pattern=pattern, rotation=rotation, offset=offset,
                           detector_offset=detector_offset)
    model = _reaching_lenslets(Scene.from_dict(scenes.scene(cam)).camera("plen"))
    got = np.array([(s, t) for s, t, _ in model])
    traced, focal = mc.lenslet_centres(cam, 3.0)
    d = np.linalg.norm(got[:, None, :] - traced[None, :, :], axis=2)
    match = d.argmin(axis=1)
    assert d.min(axis=1).max() < 1e-12
    np.testing.assert_array_equal([f for _, _, f in model], focal[match])
    mag = (112.0 + 2.2) / 112.0
    on_sensor = np.all(np.abs(traced * mag - np.asarray(detector_offset)) < 64 * 0.02 / 2, axis=1)
    assert set(np.nonzero(on_sensor)[0]) <= set(match)


#: (rotation deg, array offset mm, detector offset mm): a fraction of a degree and a few µm as a
#: real array, then 7° and a third of a pitch with the sensor off the axis
CASES = {"0.3 deg, 4 um": (0.3, (0.004, -0.003), None),
         "7 deg, 1/3 pitch": (7.0, (0.071, 0.043), None),
         "7 deg, 1/3 pitch, sensor off axis": (7.0, (0.071, 0.043), (0.0531, -0.0377))}


def _scene(rotation, offset, detector_offset):
    scene = mc_study.plenoptic_scene(pose="axial", shape=(24, 24, 24), voxel=0.5, pixels=96, pitch=0.015)
    cam = scene["camera"][0]
    cam["microlens_array"].update(rotation=rotation, offset=list(offset))
    if detector_offset is not None:
        cam["detector"]["offset"] = list(detector_offset)
    return scene


@pytest.mark.parametrize("name", list(CASES))
def test_turned_shifted_array_matches_monte_carlo(name):
    """Measured NSD (pillbox 8²): 4.9e-3, 4.9e-3, 4.8e-3 (a perfect array: 5.0e-3, MC floor
    7.5e-4); the nominal array against the same tracer images: 1.2e-2, 0.68, 0.66."""
    scene = _scene(*CASES[name])
    cam = scene["camera"][0]["name"]
    x = mc_study.blob_volume(scene["volume"]["shape"], seed=21)
    y_mc, se = mc.render(scene, cam, x, 128, 2024)
    y = mc_study.model_image(scene, cam, x, "pillbox", 8)
    nominal = copy.deepcopy(scene)
    nominal["camera"][0]["microlens_array"].update(rotation=0.0, offset=[0.0, 0.0])
    nominal["camera"][0]["detector"].pop("offset", None)
    y_nominal = mc_study.model_image(nominal, cam, x, "pillbox", 8)
    nsd, floor = mc.nsd(y, y_mc), mc.noise_floor(y_mc, se)
    assert floor < 1e-3
    assert nsd < 6e-3, f"NSD {nsd:.3e} (MC floor {floor:.1e})"
    assert mc.nsd(y_nominal, y_mc) > 2 * nsd            # the placement is seen
    assert abs(y.sum() / y_mc.sum() - 1) < 1e-2


@pytest.mark.parametrize("backend, tol", [("opencl", 1e-5), ("numpy", 1e-12)])
def test_adjoint_with_turned_shifted_array(backend, tol, rng):
    cam = scenes.plenoptic(pixels=48, k=3, yaw=15.0, rotation=-4.0, offset=(0.03, 0.05), detector_offset=(-0.04, 0.02))
    A = Scene.from_dict(scenes.scene(cam, shape=(8, 9, 10))).system_model("plen", backend=backend)
    x = rng.random(A.volume_shape).astype(A.dtype)
    y = rng.random(A.image_shape).astype(A.dtype)
    Ax, Aty = A.forward(x).astype(np.float64), A.adjoint(y).astype(np.float64)
    lhs, rhs = np.vdot(Ax, y), np.vdot(x, Aty)
    assert abs(lhs - rhs) / max(abs(lhs), abs(rhs)) < tol


def test_zero_placement_is_todays_model():
    """rotation = 0, offset = [0, 0], detector.offset = [0, 0] written out: the very same
    lenslets (bit for bit) as leaving them out."""
    plain = Scene.from_dict(scenes.scene(scenes.plenoptic(pixels=64))).camera("plen")
    zeros = Scene.from_dict(scenes.scene(scenes.plenoptic(pixels=64, rotation=0.0, offset=(0.0, 0.0),
                                                          detector_offset=(0.0, 0.0)))).camera("plen")
    a, b = np.array(_reaching_lenslets(plain)), np.array(_reaching_lenslets(zeros))
    assert a.shape == b.shape and a.tobytes() == b.tobytes()
    assert Scene.from_dict(scenes.scene(scenes.plenoptic(pixels=64, rotation=0.0))).to_dict()["camera"][0][
        "microlens_array"].keys() == {"distance_from_lens", "distance_to_detector", "radius", "focal_lengths",
                                       "pattern"}                # defaults are not written: old files unchanged


def test_sensor_off_the_axis_moves_the_field_of_view():
    """The part of the array plane whose light reaches a shifted sensor is centred on the
    chief ray through the sensor's centre: ``detector.offset · D_μm / (D_μm + D_μd)``; a sensor
    shifted by more than its width sees none of a volume on the axis."""
    from flame_tomography.backend.scene.setup_checks import field_of_view
    sc = Scene.from_dict(scenes.scene(scenes.plenoptic(pixels=64, detector_offset=(0.1, -0.2)), shape=(4, 4, 4),
                                      voxel=1.0))
    cam = sc.camera("plen")
    np.testing.assert_allclose(cam.image_plane_center, np.array([0.1, -0.2]) * 112.0 / 114.2)
    assert field_of_view(cam, sc.volume) is None
    far = Scene.from_dict(scenes.scene(scenes.plenoptic(pixels=64, detector_offset=(1.5, 0.0)), shape=(4, 4, 4),
                                       voxel=1.0))
    assert field_of_view(far.camera("plen"), far.volume) == "the volume is outside the field of view"
