"""Coverage of a set-up (backend/design/resolution.py): field of view, windows, viewing angles and depth
of field against cases computed by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scenes

from flame_tomography.backend.design import resolution as design
from flame_tomography.backend.scene.scene import Scene, SceneError

F, D, R = 30.0, 31.3, 5.0                     # scenes.single_lens optics
FOCUS = scenes.focus_distance(F, D)            # 722.3 mm


def _row_scene(pixels=20, pitch=0.04):
    """One head-on camera at FOCUS and a row of 21 voxels of 2 mm along x through the centre."""
    cam = scenes.single_lens("head", pixels=pixels, pitch=pitch)
    return Scene.from_dict({"volume": {"shape": [21, 1, 1], "voxel_size": [2.0, 2.0, 2.0]}, "camera": [cam]})


def test_a_voxel_just_outside_the_field_of_view_is_not_seen():
    # sensor half width 20 * 0.04 / 2 = 0.4 mm at D: at the volume's depth FOCUS the field of view
    # reaches 0.4 * FOCUS / D = 9.23 mm from the axis; voxel centres lie at 0, ±2, ..., ±20 mm
    sc = _row_scene()
    edge = 0.4 * FOCUS / D
    assert 8.0 < edge < 10.0
    cov = design.coverage(sc)
    x = np.arange(-10, 11) * 2.0
    np.testing.assert_array_equal(cov.seen["head"][:, 0, 0], np.abs(x) <= 8.0)
    assert cov.fractions[1] == pytest.approx(9 / 21) and cov.fractions[2] == 0.0
    assert not cov.blocked["head"].any()


def test_windows_block_the_cameras_that_do_not_look_through_them():
    d = scenes.scene(scenes.single_lens("front", pixels=64), scenes.single_lens("side", pixels=64, yaw=30.0),
                     shape=(6, 6, 6), voxel=2.0)
    open_sc = Scene.from_dict(d)
    both = design.coverage(open_sc)
    assert both.seen["front"].all() and both.seen["side"].all() and both.fractions[2] == 1.0
    # a 60 mm window 100 mm in front of the volume, on the front camera's axis: the side camera's
    # lines of sight cross that plane ~58 mm off axis (100 tan 30°), outside it
    d["window"] = [{"name": "port", "center": [0.0, 0.0, -100.0], "normal": [0.0, 0.0, 1.0], "size": [60.0, 60.0]}]
    sc = Scene.from_dict(d)
    cov = design.coverage(sc)
    assert cov.seen["front"].all()
    assert not cov.seen["side"].any() and cov.blocked["side"].all()
    assert cov.count.max() == 1 and cov.fractions == {1: 1.0, 2: 0.0, 3: 0.0}
    assert (cov.max_angle_deg == 0).all()
    side = np.asarray(sc.camera("side").position)
    hit = 100.0 / -side[2] * side[0]
    assert hit == pytest.approx(100 * math.tan(math.radians(30)), rel=1e-3) and hit > 30.0
    # a second window where the side camera's rays cross: both see again
    d["window"].append({"name": "side_port", "center": [hit, 0.0, -100.0], "normal": [0.0, 0.0, -1.0],
                        "size": [20.0, 20.0], "up": [0.0, 1.0, 0.0]})
    assert design.coverage(Scene.from_dict(d)).fractions[2] == 1.0


def test_line_of_sight_through_a_window_by_hand():
    d = scenes.scene(scenes.single_lens("c"), shape=(4, 4, 4), voxel=2.0)
    d["window"] = [{"name": "w", "center": [0.0, 0.0, -50.0], "normal": [0.0, 0.0, 1.0], "size": [10.0, 4.0],
                    "up": [0.0, 1.0, 0.0]}]
    sc = Scene.from_dict(d)
    lens = np.array([0.0, 0.0, -150.0])
    # the segment from each point to the lens crosses z = -50 at one third of the way
    pts = np.array([[0.0, 0.0, 0.0], [7.4, 0.0, 0.0], [7.6, 0.0, 0.0], [0.0, 2.9, 0.0], [0.0, 3.1, 0.0],
                    [0.0, 0.0, -200.0]])        # the last one behind the lens: never crosses the window
    got = design.line_of_sight_open(sc, pts, lens)
    np.testing.assert_array_equal(got, [True, True, False, True, False, False])
    assert design.line_of_sight_open(Scene.from_dict(scenes.scene(scenes.single_lens("c"))), pts, lens).all()


def test_max_angle_between_two_cameras_at_plus_minus_30_degrees():
    d = scenes.scene(scenes.single_lens("a", pixels=64, yaw=-30.0), scenes.single_lens("b", pixels=64, yaw=30.0),
                     shape=(3, 3, 3), voxel=2.0)
    cov = design.coverage(Scene.from_dict(d))
    assert cov.max_angle_deg[1, 1, 1] == pytest.approx(60.0, abs=1e-3)
    assert cov.count.min() == 2


def test_defocus_blur_and_slab_of_a_single_lens_by_hand():
    sc = _row_scene(pixels=64)
    cam = sc.camera("head")
    assert design.defocus_blur_pixels(cam, FOCUS) == pytest.approx(0.0, abs=1e-9)
    # at 700 mm: the image at 1/v = 1/30 - 1/700, the blur 2R |1 - D/v| over the pitch
    expected = 2 * R * abs(1 - D * (1 / F - 1 / 700.0)) / 0.04
    assert design.defocus_blur_pixels(cam, 700.0) == pytest.approx(expected, rel=1e-9)
    # in focus for 2 px where |1 - D (1/f - 1/d)| < 2 * 0.04 / (2R): 1/d in (1/f - 1.008/D, 1/f - 0.992/D)
    k = 2 * 0.04 / (2 * R)
    near, far = 1 / (1 / F - (1 - k) / D), 1 / (1 / F - (1 + k) / D)
    got = design.focus_slab(cam, 2.0, FOCUS)
    assert got == pytest.approx((near, far), rel=2e-4)
    cov = design.coverage(sc, blur_pixels=2.0)
    assert cov.slabs["head"] == pytest.approx((near, far), rel=2e-4) and cov.in_focus["head"].all()


def test_each_lenslet_type_of_the_plenoptic_camera_is_sharp_at_its_own_depth():
    sc = Scene.from_dict(scenes.scene(scenes.plenoptic("p")))
    cam = sc.camera("p")
    m = cam.microlens_array
    for f_mu in m.focal_lengths:
        # the lenslet focuses on a virtual object 1/(1/D_μd - 1/f_μ) behind the array
        behind = 1 / (1 / m.distance_to_detector - 1 / f_mu)
        v = m.distance_from_lens + behind
        depth = 1 / (1 / cam.focal_length - 1 / v)
        assert design.defocus_blur_pixels(cam, depth) == pytest.approx(0.0, abs=1e-6)
    # halfway between two types' sharp planes it is blurred, but less than a microimage (2r wide)
    blur = float(design.defocus_blur_pixels(cam, 860.0))
    assert 0.05 < blur < 2 * m.radius / cam.pitch


def test_bad_blur_setting_is_one_line():
    with pytest.raises(SceneError, match="blur_pixels"):
        design.coverage(_row_scene(), blur_pixels=0.0)
