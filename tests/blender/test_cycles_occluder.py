"""An occluder outside the camera against Cycles: the add-on's plane with the transmission image
in front of the camera, rendered by Cycles with the flame behind it (rays pass the plane where
its image is 1 and stop where it is 0, exact perspective, no light-field grid), against the
model's image of the same scene file (the plane exported as a [[camera.occluder]] table)."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import scenes
from blender_helpers import have_oiio, write_exr
from test_cycles_orientation import SAMPLES, STEP, fit, three_blobs

from flame_tomography.backend import Scene
from flame_tomography.backend.simulate import image_volume
from flame_tomography.oracles import cycles_render

pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs the bpy module"),
              pytest.mark.skipif(importlib.util.find_spec("bpy") is not None and not have_oiio(),
                                 reason="Cycles' renders are read with OpenImageIO, which Blender 4.2/4.3 lack")]


def _scene(folder) -> Scene:
    cam = scenes.single_lens("side", pixels=64, pitch=0.025, yaw=35.0, pitch_deg=20.0, k=8)
    cam["model"]["rotation_oversample"] = 1
    d = scenes.scene(cam, shape=(24, 24, 24), voxel=1.25)
    distance = float(np.linalg.norm(d["camera"][0]["position"]))
    # a grating of 4 mm bars 30 mm in front of the flame's centre, 60 mm square (the whole cone of
    # light to the lens crosses it), turned 20°; its image 0 (black) where the bars are
    rows = cols = 120
    mask = np.ones((rows, cols), np.float32)
    for c0 in range(10, cols, 24):
        mask[:, c0:c0 + 8] = 0.0
    mask[:30, :] = 0.0                               # and the top of the view
    write_exr(folder / "grating.exr", mask)
    d["camera"][0]["occluder"] = [{"distance": round(distance - 30.0, 3), "shape": "image", "size": [60.0, 60.0],
                                   "file": "grating.exr", "rotation": 20.0}]
    return Scene.from_dict(d, base_dir=folder)


def test_cycles_through_an_occluder_plane_is_the_models_image(tmp_path):
    sc = _scene(tmp_path)
    fine = sc.volume.refined(2)
    x = three_blobs(fine)
    model = image_volume(sc, x, fine, backend="opencl")[0]["side"].astype(np.float64)
    render = cycles_render.render_camera(sc, "side", x, fine, samples=SAMPLES, step_rate=STEP)
    without = sc.to_dict()
    del without["camera"][0]["occluder"]
    free = image_volume(Scene.from_dict(without), x, fine, backend="opencl")[0]["side"]
    assert model.sum() < 0.8 * free.sum()                   # the grating blocks a good part of the light
    scale, nsd = fit(render, model)
    # measured: NSD 1.1e-3, scale 0.992 (the camera alone, test_cycles_orientation: 3.0e-4)
    print(f"\nthrough the grating: LSQ scale {scale:.4f}, NSD {nsd:.2e}; without it the model is "
          f"{fit(render, free)[1]:.2e} off the render")
    assert nsd < 1e-2 and scale == pytest.approx(1.0, abs=0.02)
    assert fit(render, free)[1] > 10 * nsd                # the render does show the grating
