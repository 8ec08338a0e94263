"""Occluders in a camera's light path and the coded-mask camera, against data the model did
not make: the Monte Carlo tracer (oracles/mc_tracer.py) stops or weights each continuous ray
where it crosses an occluder's plane, from the scene file's keys, with no area weights and no
light-field grid.  Also: the rasterization's open areas, every back-end against the float64
reference, the memory estimate, the scene keys' round trip and their one-line errors."""
from __future__ import annotations

import copy
import math

import mc_study
import numpy as np
import pytest

from flame_tomography.backend import Scene
from flame_tomography.backend.files.io import write_image
from flame_tomography.backend.model.lightfield import Grid1D
from flame_tomography.backend.model.occluders import Occluder, read_transmission
from flame_tomography.backend.model.resources import estimate_model
from flame_tomography.backend.scene.scene import SceneError
from flame_tomography.oracles import mc_tracer as mc

_MC_SEED = 2024


def _scene(**camera):
    """The tracer study's axial single-lens set-up (camera 300 mm from a 16³ volume of 0.6 mm
    voxels, focused on it) with ``camera`` keys added to its camera."""
    scene = mc_study.single_lens_scene(pose="axial", shape=(16, 16, 16), voxel=0.6, pixels=48)
    scene["camera"][0].update(copy.deepcopy(camera))
    return scene


# -- the transmission on the plane's grid ---------------------------------------------------

def test_rasterized_transmission_is_the_open_area():
    g = Grid1D(200, 0.05)
    area = g.pitch ** 2
    rect = Occluder(distance=50.0, shape="rectangle", size=(4.0, 2.5), center=(0.7, -0.3), rotation=30.0)
    assert rect.rasterize(g, g).sum() * area == pytest.approx(10.0, rel=5e-3)
    disc = Occluder(distance=50.0, shape="disc", radius=3.0)
    assert disc.rasterize(g, g).sum() * area == pytest.approx(math.pi * 9.0, rel=5e-3)
    holes = Occluder(distance=50.0, shape="holes", radius=0.2, pitch=1.0, size=(4.0, 4.0))
    assert holes.rasterize(g, g).sum() * area == pytest.approx(25 * math.pi * 0.04, rel=1e-2)   # 5 × 5 holes
    body = Occluder(distance=50.0, shape="disc", radius=3.0, invert=True)
    np.testing.assert_allclose(body.rasterize(g, g), 1 - disc.rasterize(g, g), atol=1e-12)
    # a pixel the edge crosses gets its open fraction (8 × 8 samples: within 1/8)
    edge = Occluder(distance=50.0, shape="slit", width=2.0, center=(0.0125, 0.0))
    col = edge.rasterize(Grid1D(4, 0.05, 1.0), Grid1D(1, 0.05))[:, 0]
    np.testing.assert_allclose(col, [1.0, 1.0, 0.25, 0.0], atol=1 / 8)


def test_an_image_of_a_shape_is_that_shape():
    """The image path (row 0 at +t, column 0 at -s) against the analytic rectangle it draws."""
    rows, cols = 300, 400                                      # 8 mm × 6 mm at 0.02 mm
    img = np.zeros((rows, cols))
    img[50:100, 250:350] = 1.0                                 # upper right: s in (1, 3), t in (1, 2)
    image = Occluder(distance=50.0, shape="image", size=(8.0, 6.0), image=img)
    rect = Occluder(distance=50.0, shape="rectangle", size=(2.0, 1.0), center=(2.0, 1.5))
    g = Grid1D(100, 0.1)
    np.testing.assert_allclose(image.rasterize(g, g), rect.rasterize(g, g), atol=1e-9)


# -- against the tracer ---------------------------------------------------------------------

CASES = {
    # a port's slot 40 mm in front of the flame, turned 20°
    "slit": dict(camera=dict(occluder=[{"distance": 260.0, "shape": "slit", "width": 3.0, "rotation": 20.0}]),
                 K=8, spp=256),
    # a bluff body off the axis between flame and lens
    "bluff_body": dict(camera=dict(occluder=[{"distance": 250.0, "shape": "disc", "radius": 2.0,
                                              "center": [1.5, -0.5], "invert": True}]), K=16, spp=256),
    # a random binary mask 1 mm in front of the sensor (cells of 2 pixels)
    "coded_mask": dict(camera=dict(kind="coded_mask", coded_mask={"distance_to_detector": 1.0, "cells": [24, 24],
                                                                   "seed": 3}), K=16, spp=512),
    # the slot, and a bluff body behind it on a second plane
    "two_planes": dict(camera=dict(occluder=[{"distance": 260.0, "shape": "slit", "width": 3.0, "rotation": 20.0},
                                             {"distance": 245.0, "shape": "disc", "radius": 1.5, "center": [0.5, 0.0],
                                              "invert": True}]), K=16, spp=256),
}


def _matches_the_tracer(name, scene, open_scene, camera, spp, K):
    """The model's image of a blob volume through the occluders against the tracer's: NSD
    below 1e-2, the same total light, and the occluders block a good part of it."""
    x = mc_study.blob_volume(scene["volume"]["shape"], seed=11)
    y_mc, se = mc.render(scene, camera, x, spp, _MC_SEED)
    y = mc_study.model_image(scene, camera, x, "pillbox", K)
    floor = mc.noise_floor(y_mc, se)
    assert floor < 2e-3, f"MC noise floor {floor:.1e} too high for the test to mean anything"
    open_, _ = mc.render(open_scene, camera, x, 64, _MC_SEED)
    assert y_mc.sum() < 0.9 * open_.sum(), "the occluder should block a good part of the light"
    nsd = mc.nsd(y, y_mc)
    assert nsd < 1e-2, f"{name}: NSD {nsd:.2e} (MC floor {floor:.1e})"
    assert y.sum() / y_mc.sum() == pytest.approx(1.0, abs=1e-2)


@pytest.mark.parametrize("name", list(CASES))
def test_model_matches_the_tracer_through_occluders(name):
    case = CASES[name]
    _matches_the_tracer(name, _scene(**case["camera"]), _scene(), "cam", case["spp"], case["K"])


PLENOPTIC_CASES = {
    # a port's slot 48 mm in front of the flame, turned 20°
    "slit": dict(occluder=[{"distance": 780.0, "shape": "slit", "width": 4.0, "rotation": 20.0}], K=16),
    # a field stop 12 mm in front of the microlens array, off the axis and turned
    "stop_before_array": dict(occluder=[{"distance": -100.0, "shape": "rectangle", "size": [1.0, 0.7],
                                         "center": [0.2, -0.1], "rotation": 15.0}], K=32),
    # both: the slot outside and the stop inside
    "two_planes": dict(occluder=[{"distance": 780.0, "shape": "slit", "width": 4.0, "rotation": 20.0},
                                 {"distance": -100.0, "shape": "rectangle", "size": [1.0, 0.7],
                                  "center": [0.2, -0.1], "rotation": 15.0}], K=32),
}


def _plenoptic_scene(occluder=None) -> dict:
    """The tracer study's axial plenoptic camera 828 mm from a 16³ volume of 0.6 mm voxels."""
    scene = mc_study.plenoptic_scene(shape=(16, 16, 16), voxel=0.6, pixels=96)
    if occluder:
        scene["camera"][0]["occluder"] = copy.deepcopy(occluder)
    return scene


@pytest.mark.parametrize("name", list(PLENOPTIC_CASES))
def test_plenoptic_model_matches_the_tracer_through_occluders(name):
    case = PLENOPTIC_CASES[name]
    _matches_the_tracer(name, _plenoptic_scene(case["occluder"]), _plenoptic_scene(), "plen", 256, case["K"])


def test_an_open_occluder_changes_nothing():
    """A wide-open plane: the light field through it reaches the detector as without it."""
    scene = _scene(occluder=[{"distance": 260.0, "shape": "rectangle", "size": [50.0, 50.0]}])
    x = mc_study.blob_volume(scene["volume"]["shape"], seed=11)
    through = mc_study.model_image(scene, "cam", x, "pillbox", 16)
    direct = mc_study.model_image(_scene(), "cam", x, "pillbox", 16)
    assert mc.nsd(through, direct) < 5e-3


# -- every back-end -------------------------------------------------------------------------

def _occluded_scene():
    scene = _scene(occluder=[{"distance": 200.0, "shape": "holes", "radius": 0.4, "pitch": 1.1},
                             {"distance": 200.0, "shape": "rectangle", "size": [6.0, 4.0], "rotation": 10.0}])
    scene["camera"][0]["look_at"] = [0.8, -0.5, 0.0]          # rotated: the resampling too
    return Scene.from_dict(scene)


def _occluded_plenoptic_scene(distance, size):
    """A turned plenoptic camera (odd sizes everywhere) with a rectangle occluder that blocks part of its light."""
    scene = mc_study.with_model(mc_study.plenoptic_scene(shape=(9, 11, 7), voxel=1.0, pixels=61), "pillbox", 5)
    scene["camera"][0].update(look_at=[0.5, -0.3, 0.0], occluder=[
        {"distance": distance, "shape": "rectangle", "size": size, "rotation": 15.0}])
    return Scene.from_dict(scene)


def _two_plane_scene():
    """A rotated single-lens camera behind a port's slot, with a speck of dust on a window 2 mm
    in front of its sensor."""
    scene = mc_study.single_lens_scene(pose="axial", shape=(8, 8, 8), voxel=1.2, pixels=24)
    scene["camera"][0].update(look_at=[0.8, -0.5, 0.0], occluder=[
        {"distance": 260.0, "shape": "slit", "width": 3.0, "rotation": 20.0},
        {"distance": -31.0, "shape": "disc", "radius": 0.3, "invert": True}])
    return Scene.from_dict(mc_study.with_model(scene, "pillbox", 4))


OCCLUDED_SCENES = {"single_lens": lambda: (_occluded_scene(), "cam"),
                   "single_lens_two_planes": lambda: (_two_plane_scene(), "cam"),
                   "plenoptic_in_front": lambda: (_occluded_plenoptic_scene(700.0, [6.0, 5.0]), "plen"),
                   "plenoptic_before_array": lambda: (_occluded_plenoptic_scene(-90.0, [1.5, 1.2]), "plen")}


@pytest.mark.parametrize("setup", list(OCCLUDED_SCENES))
def test_backends_agree_and_adjoints_are_exact(setup):
    pytest.importorskip("pyopencl")
    sc, name = OCCLUDED_SCENES[setup]()
    ref = sc.system_model(name, backend="numpy")
    try:
        dev = sc.system_model(name)
    except Exception as e:                                    # noqa: BLE001 - no usable OpenCL device here
        pytest.skip(f"no OpenCL device: {e}")
    rng = np.random.default_rng(5)
    x = rng.random(ref.volume_shape)
    y = rng.random(ref.image_shape)
    yr, xr = ref.forward(x), ref.adjoint(y)
    assert float(np.sum(yr * y)) == pytest.approx(float(np.sum(x * xr)), rel=1e-12)
    yd = dev.forward(x.astype(np.float32))
    xd = dev.adjoint(y.astype(np.float32))
    assert np.abs(yd - yr).max() < 1e-5 * np.abs(yr).max()
    assert np.abs(xd - xr).max() < 1e-5 * np.abs(xr).max()


@pytest.mark.parametrize("setup", list(OCCLUDED_SCENES))
def test_assembled_matrix_is_the_reference(setup):
    from flame_tomography.backend.model.backends.assembled.matrices import assemble
    sc, name = OCCLUDED_SCENES[setup]()
    ref = sc.system_model(name, backend="numpy")
    A = assemble(ref, dtype=np.float64)
    x = np.random.default_rng(6).random(ref.volume_shape)
    y = ref.forward(x)
    np.testing.assert_allclose((A @ x.ravel()).reshape(y.shape), y, rtol=0, atol=1e-10 * np.abs(y).max())


@pytest.mark.parametrize("setup", list(OCCLUDED_SCENES))
def test_memory_estimate_covers_the_occluded_model(setup):
    pytest.importorskip("pyopencl")
    sc, name = OCCLUDED_SCENES[setup]()
    try:
        dev = sc.system_model(name)
    except Exception as e:                                    # noqa: BLE001
        pytest.skip(f"no OpenCL device: {e}")
    if dev.backend != "opencl":
        pytest.skip("no working OpenCL device: the model runs on the host")
    est = estimate_model(sc.camera(name), sc.volume)
    assert dev.device_bytes() <= est.device_bytes <= 3 * dev.device_bytes()


# -- scene keys -------------------------------------------------------------------------------

def test_occluders_round_trip_through_the_scene_file(tmp_path):
    mask = np.zeros((20, 30))
    mask[5:15, 10:20] = 1.0
    write_image(tmp_path / "slot.png", mask)                  # 16-bit: 0 and 65535
    scene = _scene(occluder=[{"distance": 120.0, "shape": "image", "file": "slot.png", "size": [6.0, 4.0]},
                             {"distance": 120.0, "shape": "disc", "radius": 0.5, "invert": True}])
    path = tmp_path / "scene.toml"
    Scene.from_dict(scene, base_dir=tmp_path).save(path)
    back = Scene.load(path)
    cam = back.camera("cam")
    assert [o.shape for o in cam.occluders] == ["image", "disc"]
    mask_read = read_transmission(cam.occluders[0].file, cam.occluders[0].folder)
    assert mask_read.shape == (20, 30) and mask_read.max() == 1.0 and mask_read.min() == 0.0
    back.system_model("cam", backend="numpy")                # the image is read relative to the scene
    assert back.to_dict()["camera"][0]["occluder"] == Scene.from_dict(scene, base_dir=tmp_path).to_dict()[
        "camera"][0]["occluder"]
    coded = Scene.from_dict(_scene(kind="coded_mask", coded_mask={"distance_to_detector": 2.0}))
    assert Scene.from_dict(coded.to_dict()).camera("cam") == coded.camera("cam")


def _error(tmp_path, **camera) -> str:
    with pytest.raises(SceneError) as e:
        sc = Scene.from_dict(_scene(**camera), base_dir=tmp_path)
        sc.system_model("cam", backend="numpy")
    message = str(e.value)
    assert "\n" not in message and "Traceback" not in message
    return message


def test_bad_occluders_are_one_line_errors(tmp_path):
    (tmp_path / "notes.png").write_text("not an image")
    write_image(tmp_path / "bright.tif", np.full((4, 4), 1.5))
    image = {"distance": 100.0, "shape": "image", "size": [4.0, 4.0]}
    assert "not a readable image" in _error(tmp_path, occluder=[dict(image, file="notes.png")])
    assert "expected 0..1" in _error(tmp_path, occluder=[dict(image, file="bright.tif")])
    assert "at or behind the detector" in _error(tmp_path, occluder=[{"distance": -40.0, "shape": "disc",
                                                                      "radius": 1.0}])
    assert "inside the volume" in _error(tmp_path, occluder=[{"distance": 297.0, "shape": "disc", "radius": 1.0}])
    assert "needs size" in _error(tmp_path, occluder=[{"distance": 100.0, "shape": "rectangle"}])
    assert "block every ray" in _error(tmp_path, occluder=[{"distance": 100.0, "shape": "disc", "radius": 0.01,
                                                            "center": [30.0, 0.0]}])
    assert "less than detector.distance" in _error(tmp_path, kind="coded_mask",
                                                   coded_mask={"distance_to_detector": 40.0})
    plen = mc_study.plenoptic_scene()
    plen["camera"][0]["occluder"] = [{"distance": -113.0, "shape": "disc", "radius": 1.0}]
    with pytest.raises(SceneError, match="at or behind the microlens array"):
        Scene.from_dict(plen).system_model("plen", backend="numpy")


# -- what the design tools see --------------------------------------------------------------

def test_coverage_sees_what_the_model_lets_through():
    """The share of each voxel's light that passes a slot, from rays to points over the lens
    (``coverage``), against the model's own sensitivity with and without the slot."""
    from flame_tomography.backend.design.coverage import coverage
    scene = Scene.from_dict(_scene(occluder=[{"distance": 260.0, "shape": "slit", "width": 3.0}]))
    cov = coverage(scene)
    through, seen = cov.through_occluders["cam"], cov.seen["cam"]
    x = scene.volume.axes[0].centers
    assert np.all(through[np.abs(x) < 0.9] > 0.99) and np.all(through[np.abs(x) > 2.6] < 0.01)
    assert not seen[np.abs(x) > 2.6].any() and seen[np.abs(x) < 0.9].all()
    assert cov.blocked["cam"][np.abs(x) > 2.6].all()
    ones = np.ones((48, 48))
    occluded = scene.system_model("cam", backend="numpy").adjoint(ones)
    free = Scene.from_dict(_scene()).system_model("cam", backend="numpy").adjoint(ones)
    share = occluded / free
    middle = np.abs(x) < 4.0                   # the voxels the whole camera sees, without the slot
    diff = np.abs(share - through)[middle]       # a voxel centre against the whole voxel (0.6 mm)
    assert diff.max() < 0.1 and diff.mean() < 0.02, (diff.max(), diff.mean())


@pytest.mark.parametrize("camera, bound", [
    (dict(occluder=[{"distance": 600.0, "shape": "rectangle", "size": [600.0, 300.0]}]), False),   # all open
    (dict(kind="coded_mask", coded_mask={"distance_to_detector": 1.0, "cells": [32, 32]}), False),
    (dict(occluder=[{"distance": 600.0, "shape": "rectangle", "size": [60.0, 30.0], "center": [0.0, -10.0]}]),
     True)])                                                      # a port: what it blocks is counted too
def test_assembled_size_is_estimated_before_work(camera, bound):
    """``auto``'s non-zero estimate of an occluded camera's matrix (its memory check and its
    choice): within 5 % where the light passes, an upper bound where the occluder blocks."""
    import scenes

    from flame_tomography.backend.model.backends.assembled.estimates import estimate_nnz
    from flame_tomography.backend.model.backends.assembled.matrices import assemble
    cam = scenes.single_lens("cam", pixels=96, pitch=0.05, yaw=20.0, k=4)
    cam.update(copy.deepcopy(camera))
    sc = Scene.from_dict(scenes.scene(cam, shape=(24, 24, 24), voxel=1.25))
    nnz = assemble(sc.system_model("cam", backend="numpy")).nnz
    estimate = estimate_nnz(sc.camera("cam"), sc.volume)
    if bound:
        assert nnz <= estimate <= 1.5 * nnz
    else:
        assert estimate == pytest.approx(nnz, rel=0.05)
