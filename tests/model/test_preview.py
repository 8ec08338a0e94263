"""The live preview's session: only changed cameras are built and imaged again."""
from __future__ import annotations

import numpy as np
import scenes

from flame_tomography.backend.preview import PreviewSession
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.simulate import image_volume


def _scene(yaw_b=30.0):
    d = scenes.scene(scenes.single_lens("a", pixels=24, pitch=0.1, k=3),
                     scenes.single_lens("b", pixels=24, pitch=0.1, k=3, yaw=yaw_b), shape=(10, 10, 10), voxel=6.0)
    return Scene.from_dict(d)


def test_moving_one_camera_reimages_only_it():
    s = PreviewSession(backend="numpy")
    first = s.preview(_scene())
    assert sorted(first.changed) == ["a", "b"] and s.builds == 2
    again = s.preview(_scene())
    assert again.changed == [] and s.builds == 2 and s.projections == 2
    moved = s.preview(_scene(yaw_b=10.0))
    assert moved.changed == ["b"] and s.builds == 3 and s.projections == 3
    assert moved.images["a"] is first.images["a"]
    # the moved camera sees the flame from elsewhere: its image changes, and equals a fresh one
    assert np.abs(moved.images["b"] - first.images["b"]).max() > 0.1 * first.images["b"].max()
    sc = _scene(yaw_b=10.0)
    ref, _ = image_volume(sc, s.volume(sc)[1].astype(np.float64), sc.volume, backend="numpy", cameras=["b"])
    np.testing.assert_allclose(moved.images["b"], ref["b"], rtol=1e-5, atol=1e-6 * ref["b"].max())
    # moved back: the old model was kept (no build), the image is projected again
    back = s.preview(_scene())
    assert back.changed == ["b"] and s.builds == 3
    np.testing.assert_array_equal(back.images["b"], first.images["b"])


def test_a_new_phantom_reimages_every_camera_with_the_kept_models():
    s = PreviewSession(backend="numpy")
    s.preview(_scene())
    d = _scene().to_dict()
    d["phantom"] = {"kind": "ellipsoids", "supersample": 1}
    p = s.preview(Scene.from_dict(d))
    assert sorted(p.changed) == ["a", "b"] and s.builds == 2


def test_a_changed_optic_rebuilds_that_camera_and_a_renamed_one_keeps_its_model():
    s = PreviewSession(backend="numpy")
    s.preview(_scene())
    d = _scene().to_dict()
    d["camera"][0]["lens"]["radius"] = 2.5                  # camera a stopped down
    p = s.preview(Scene.from_dict(d))
    assert p.changed == ["a"] and s.builds == 3
    d["camera"][1]["name"] = "b2"                           # the same optics and pose: its model is kept
    p = s.preview(Scene.from_dict(d))
    assert p.changed == ["b2"] and s.builds == 3 and s.projections == 4
