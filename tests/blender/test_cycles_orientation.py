"""Orientation and units against Cycles (issue 8): the model's image of a volume is what a
Cycles render of the Blender camera the add-on makes shows — the same picture, upright, no
flip — and, after the conversion of ``oracles/cycles_render.py`` (radiance × pitch² · πR²/D²),
the same values.  And the add-on's ``<camera>.sim`` image in ``bpy.data.images`` holds the
same pixel buffer as that render loaded into ``bpy.data.images`` (both bottom-up).

The camera is off every axis (35° yaw, 20° pitch) and the phantom three blobs of different
sizes and brightness off the centre, so that no flip or turn of the picture resembles it.
"""
from __future__ import annotations

import importlib.util
import time

import numpy as np
import pytest
import scenes
from blender_helpers import have_oiio

from flame_tomography.backend import Scene
from flame_tomography.backend.measurements.image_files import to_upright
from flame_tomography.backend.scene.schema import ORIENTATIONS
from flame_tomography.backend.simulate import image_volume
from flame_tomography.oracles import cycles_render

pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs the bpy module"),
              pytest.mark.skipif(importlib.util.find_spec("bpy") is not None and not have_oiio(),
                                 reason="Cycles' renders are read with OpenImageIO, which Blender 4.2/4.3 lack")]

NSD_LIMIT = 1e-2
SAMPLES, STEP = 32, 0.5          # ~2 s of Cycles on 2 cores


def _scene(**phantom) -> Scene:
    # rotation_oversample 1 keeps the model at ~3 s (2: ~20 s, NSD 6.8e-5 instead of 3.0e-4)
    cam = scenes.single_lens("side", pixels=64, pitch=0.025, yaw=35.0, pitch_deg=20.0, k=4)
    cam["model"]["rotation_oversample"] = 1
    d = scenes.scene(cam, shape=(24, 24, 24), voxel=1.25)
    d["phantom"] = phantom or d["phantom"]
    return Scene.from_dict(d)


def three_blobs(grid) -> np.ndarray:
    """Gaussian blobs of different sizes and peaks, none on an axis or a diagonal (mm)."""
    X = np.meshgrid(*[a.centers for a in grid.axes], indexing="ij")

    def blob(centre, sigma, peak):
        return peak * np.exp(-0.5 * sum(((X[i] - centre[i]) / sigma[i]) ** 2 for i in range(3)))

    return (blob((5, 3, -2), (3, 2, 2.5), 1.0) + blob((-4, -5, 3), (2, 3, 2), 0.7)
            + blob((-2, 6, -4), (2, 2, 3), 0.5)).astype(np.float32)


def fit(render: np.ndarray, model: np.ndarray) -> tuple[float, float]:
    """(least-squares scale a of the render onto the model, NSD ‖model − a·render‖²/‖model‖²)."""
    r, y = np.asarray(render, float), np.asarray(model, float)
    a = float((r * y).sum() / (r * r).sum())
    return a, float(((y - a * r) ** 2).sum() / (y * y).sum())


@pytest.fixture(scope="module")
def case():
    sc = _scene()
    fine = sc.volume.refined(2)
    x = three_blobs(fine)
    model = image_volume(sc, x, fine, backend="opencl")[0]["side"].astype(np.float64)
    return sc, fine, x, model


@pytest.mark.parametrize("unit_scale", [1.0, 0.001])
def test_cycles_render_is_the_models_image(case, unit_scale):
    sc, fine, x, model = case
    render = cycles_render.render_camera(sc, "side", x, fine, samples=SAMPLES, step_rate=STEP,
                                         unit_scale=unit_scale)
    times = dict(cycles_render.LAST_TIMES)
    assert render.shape == model.shape == sc.camera("side").image_shape
    scale, nsd = fit(render, model)
    print(f"unit scale {unit_scale}: LSQ scale {scale:.4f}, NSD {nsd:.2e}, "
          f"Cycles {times['render']:.1f} s ({times['total']:.1f} s with Blender's start)")
    assert nsd < NSD_LIMIT
    # measured 3.0e-4 (the model with rotation_oversample 2: 6.8e-5); the Blender lens at f
    # instead of D (a 4.3 % wider view) gives 3.2e-3 and a scale of 1.042
    assert nsd < 1e-3
    assert scale == pytest.approx(1.0, abs=0.02)          # the conversion to the model's units
    # no turn of the picture fits: a flipped convention fails the same test
    for orientation in ORIENTATIONS[1:]:
        _, wrong = fit(to_upright(render, orientation), model)
        assert wrong > 10 * NSD_LIMIT, (orientation, wrong)


def test_render_camera_refuses_what_it_cannot_render():
    sc = Scene.from_dict(scenes.scene(scenes.plenoptic("plen")))
    with pytest.raises(ValueError, match="single-lens cameras only"):
        cycles_render.render_camera(sc, "plen", np.zeros(sc.volume.shape, np.float32))
    sc = _scene()
    with pytest.raises(ValueError, match="volume of shape"):
        cycles_render.render_camera(sc, "side", np.zeros((3, 3, 3), np.float32))


# -- the add-on's .sim image against a render in bpy.data.images ----------------------------------

@pytest.fixture(scope="module")
def bpy(bpy_module):
    import flame_tomography
    flame_tomography.register()
    yield bpy_module
    flame_tomography.unregister()


def _buffer(img) -> np.ndarray:
    """The red channel of a Blender image's pixel buffer as stored: rows bottom-up."""
    cols, rows = img.size
    raw = np.empty(rows * cols * img.channels, np.float32)
    img.pixels.foreach_get(raw)
    return raw.reshape(rows, cols, img.channels)[..., 0].astype(np.float64)


def test_sim_image_shows_what_cycles_renders(bpy, case, tmp_path):
    sc, fine, x, model = case
    from flame_tomography.backend.files.io import write_vdb
    np.save(tmp_path / "blobs.npy", x)                          # the phantom the add-on simulates
    assert write_vdb(tmp_path / "blobs.vdb", x, fine.voxel_size, fine.center, grid_name=cycles_render.GRID)
    sc = _scene(file=str(tmp_path / "blobs.npy"))
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    cycles_render.setup_scene(bpy, sc, "side", tmp_path / "blobs.vdb", min(fine.voxel_size), SAMPLES, 0, STEP)
    scene = bpy.context.scene
    scene.flametomo.backend = "opencl"      # on the host where no OpenCL device works
    scene.flametomo.output_dir = str(tmp_path / "out")
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    sim = _buffer(bpy.data.images["side.sim"])
    t0 = time.perf_counter()
    cycles_render.render_in_blender(bpy, tmp_path, "side")
    print(f"Cycles in the test's Blender: {time.perf_counter() - t0:.1f} s")
    img = bpy.data.images.load(str(tmp_path / "side.exr"))
    img.colorspace_settings.is_data = True
    rendered = cycles_render.model_units(_buffer(img), sc.camera("side"))
    assert rendered.shape == sim.shape
    scale, nsd = fit(rendered, sim)
    print(f".sim against the render in bpy.data.images: LSQ scale {scale:.4f}, NSD {nsd:.2e}")
    assert nsd < NSD_LIMIT and scale == pytest.approx(1.0, abs=0.02)
    assert fit(rendered[::-1], sim)[1] > 10 * NSD_LIMIT        # a buffer written top-down would fail
