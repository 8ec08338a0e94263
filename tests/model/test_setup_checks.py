"""The set-up checks (backend.setup_checks) on backend objects, without Blender."""
import dataclasses
import math

import numpy as np
import pytest
import scenes

from flame_tomography.backend import Scene
from flame_tomography.backend.model.cameras import MicrolensArray, PlenopticCamera, SingleLensCamera
from flame_tomography.backend.model.volume import VolumeGrid
from flame_tomography.backend.scene import setup_checks


def _single(**kw):
    return Scene.from_dict(scenes.scene(scenes.single_lens(**kw), shape=(10, 10, 10), voxel=1.0))


def _plen(**kw):
    return Scene.from_dict(scenes.scene(scenes.plenoptic(**kw), shape=(10, 10, 10), voxel=1.0))


def test_image_plane_and_focus_distance():
    cam = _single().cameras[0]
    assert cam.image_plane_distance == 31.3
    assert cam.focus_distance == pytest.approx(scenes.focus_distance(30.0, 31.3))
    assert dataclasses.replace(cam, detector_distance=30.0).focus_distance == math.inf
    plen = _plen().cameras[0]
    assert plen.image_plane_distance == 112.0
    assert plen.focus_distance == pytest.approx(scenes.focus_distance(105.0, 112.0))
    hs, ht = plen.image_plane_half_size
    assert hs == pytest.approx(64 * 0.02 / 2 * 112.0 / 114.2)


def test_volume_behind_the_lens():
    sc = _single()
    cam, vol = sc.cameras[0], sc.volume
    assert setup_checks.volume_behind_lens(cam, vol) is None
    assert setup_checks.nearest_depth(cam, vol) == pytest.approx(np.linalg.norm(cam.position) - 5.0)
    inside = dataclasses.replace(cam, position=(0.0, 0.0, 3.0))        # inside the box, looking at its centre
    msg = setup_checks.volume_behind_lens(inside, vol)
    assert "behind the main lens" in msg and "behind the lens" in msg
    assert setup_checks.field_of_view(inside, vol) == msg
    assert any("behind the lens" in w for w in setup_checks.camera_warnings(inside, vol))


def test_field_of_view():
    sc = _single(pixels=48, pitch=0.04)           # 1.9 mm sensor at 31.3 mm: 58 mm at 940 mm
    cam, vol = sc.cameras[0], sc.volume
    assert setup_checks.field_of_view(cam, vol) is None
    narrow = dataclasses.replace(cam, pixels=(4, 4))
    msg = setup_checks.field_of_view(narrow, vol)
    assert "misses 8 of 8 volume corners" in msg and "field of view" in msg
    away = dataclasses.replace(cam, look_at=(500.0, 0.0, 0.0))     # looking far to the side
    assert setup_checks.field_of_view(away, VolumeGrid((10, 10, 10), (1.0, 1.0, 1.0))) == \
        "the volume is outside the field of view"
    assert setup_checks.camera_warnings(narrow, vol)[0].startswith("cam: ")


def test_plenoptic_field_of_view_uses_the_array_plane():
    sc = _plen(pixels=64, pitch=0.02)
    cam = sc.cameras[0]
    # a box just inside the view through the sensor but outside the part of the array that reaches it
    half = np.array(cam.image_plane_half_size) / 112.0 * 828.0     # field at the volume's depth
    edge = VolumeGrid((1, 1, 1), (2 * half[0] * 1.01, 1.0, 1.0))
    assert "misses" in setup_checks.field_of_view(cam, edge)
    inside = VolumeGrid((1, 1, 1), (2 * half[0] * 0.9, 1.0, 1.0))
    assert setup_checks.field_of_view(cam, inside) is None


def test_microimages():
    cam = _plen(pixels=2048, pitch=0.01).cameras[0]
    assert setup_checks.microimages(cam) == []
    d, s = setup_checks.microimage_size(cam)
    assert d == pytest.approx(2 * 4.5 * 2.2 / 112.0) and s == pytest.approx(0.2 * 114.2 / 112.0)
    big = dataclasses.replace(cam, lens_radius=6.0)
    assert any("microimages overlap" in w for w in setup_checks.microimages(big))
    coarse = dataclasses.replace(cam, pitch=0.1)
    assert any("pixels across" in w for w in setup_checks.microimages(coarse))
    tiny = dataclasses.replace(cam, pixels=(8, 8))
    assert any("wider than the sensor" in w for w in setup_checks.microimages(tiny))
    assert setup_checks.microimages(_single().cameras[0]) == []


def test_scene_warnings_name_each_camera():
    d = scenes.scene(scenes.single_lens(pixels=4), scenes.plenoptic(pixels=2048, pitch=0.1),
                     shape=(10, 10, 10), voxel=1.0)
    sc = Scene.from_dict(d)
    ws = setup_checks.scene_warnings(sc.volume, sc.cameras)
    assert any(w.startswith("cam: ") and "field of view" in w for w in ws)
    assert any(w.startswith("plen: ") and "pixels across" in w for w in ws)
    assert setup_checks.scene_warnings(None, sc.cameras) == [w for w in ws if w.startswith("plen: ")]


def test_checks_take_cameras_made_in_python():
    cam = PlenopticCamera(name="p", position=(0.0, 0.0, -800.0), look_at=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                          focal_length=105.0, lens_radius=4.5, pixels=(2048, 2048), pitch=0.01,
                          microlens_array=MicrolensArray(112.0, 2.2, 0.1, (3.0,)))
    assert setup_checks.camera_warnings(cam, VolumeGrid((10, 10, 10), (1.0, 1.0, 1.0))) == []
    single = SingleLensCamera(name="s", position=(0.0, 0.0, -800.0), look_at=(0.0, 0.0, 0.0),
                              up=(0.0, 1.0, 0.0), focal_length=30.0, lens_radius=5.0, pixels=(8, 8),
                              pitch=0.01, detector_distance=31.0)
    assert setup_checks.microimages(single) == []
