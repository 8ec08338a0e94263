"""A single-lens camera added to the three-camera sample, as docs/blender.md's walk-through adds one:
``paper_three_cameras_small`` at 32³ voxels with the phantom on the grid itself, 4² angular
samples per camera, 30 iterations, and a fourth camera where Add Camera puts one, at its
presets: 128² pixels of 0.02 mm (the others' are 0.04 mm, so it sees the middle of the box
at twice the magnification), in focus on the volume's centre, 60° round.  Reconstructed with
the scene's defaults, the four cameras must do at least as well as the three alone:

* from the images ``simulate`` makes (noise-free, times unknown gains): before the noise floor
  (noise.py) these weighed the fourth camera's image as 400× the information of a side
  camera's (its picture is smoother at the pixel scale), it held 0.97 of the gains' scale and
  the torch came back as a blob (Dice 0.00, correlation 0.12, the fourth's gain 4.2× its own);
* from Monte Carlo tracer images of a phantom twice as fine, recorded with the suite's shot
  and read noise (the floor leaves such images alone: a guard that the added camera helps)."""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import recon_data as rd

from flame_tomography.backend.model.cameras import SingleLensCamera
from flame_tomography.backend.model.volume import phantom
from flame_tomography.backend.scene import schema
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.simulate import simulate
from flame_tomography.backend.solver import reconstruct
from flame_tomography.experiments.recorded import record_with_tracer

_OK, _WHY = rd.opencl_available()
pytestmark = pytest.mark.skipif(not _OK, reason=_WHY)

SAMPLE = Path(__file__).resolve().parents[2] / "sample_scenes" / "paper_three_cameras_small.toml"
THREE = ("plenoptic", "left", "right")
#: what each camera records against the model's image (unknown to the solver; the first is the reference)
GAINS = {"plenoptic": 1.0, "left": 0.8, "right": 1.25, "fourth": 1.1}
#: tracer samples per pixel (per pixel and lenslet, plenoptic): the tracer's own noise 0.5 of the
#: plenoptic camera's read noise, 0.05 of the single-lens cameras'
SAMPLES = {"plenoptic": 128, "left": 64, "right": 64, "fourth": 64}


def added_camera_scene() -> dict:
    """The walk-through's scene as a scene-file dict: the sample at 32³ voxels, supersample 1,
    4² angular samples, and the fourth camera as Add Camera makes it (``addon/sync.py``
    ``default_pose``: the preset single-lens camera, in focus on the volume's centre by the thin
    lens equation, 30° further round for every second camera already there: 60° for a fourth)."""
    d = Scene.load(SAMPLE).to_dict()
    n = 32
    d["volume"] |= {"shape": [n] * 3, "voxel_size": [100.0 / n] * 3}
    d["phantom"]["supersample"] = 1
    fourth = schema.example_camera(SingleLensCamera) | {"name": "fourth"}
    f, v = fourth["lens"]["focal_length"], fourth["detector"]["distance"]
    distance = f * v / (v - f)
    k = len(d["camera"])
    yaw = math.radians(30.0) * ((k + 1) // 2) * (1 if k % 2 else -1)
    fourth |= {"position": [distance * math.sin(yaw), 0.0, -distance * math.cos(yaw)], "look_at": [0.0, 0.0, 0.0],
               "up": [0.0, 1.0, 0.0]}
    d["camera"].append(fourth)
    for cam in d["camera"]:
        cam["model"] = cam.get("model", {}) | {"angular_samples": [4, 4]}
    return d


def test_the_added_camera_is_add_cameras_default():
    d = added_camera_scene()
    fourth = Scene.from_dict(d).camera("fourth")
    assert fourth.pitch == 0.02 and tuple(fourth.pixels) == (128, 128)
    assert {c["detector"]["pitch"] for c in d["camera"][1:3]} == {0.04}
    yaw = math.degrees(math.atan2(fourth.position[0], -fourth.position[2]))
    assert yaw == pytest.approx(60.0) and Scene.from_dict(d).reconstruction.iterations == 30


def run(scene: Scene, images: dict, truth: np.ndarray, names) -> tuple[dict, dict, float]:
    """(quality with the gains' errors, the problem's info, seconds) of ``names``' images, defaults."""
    t0 = time.perf_counter()
    result = reconstruct(scene, {n: images[n] for n in names})
    seconds = time.perf_counter() - t0
    return rd.assess(result.volume, result.gains, truth, {n: GAINS[n] for n in names}), result.info, seconds


def compare(scene, images, truth, gain: float, what: str) -> dict:
    """Reconstruct from the three and from the four; assert the four at least as good and their
    gains within ``gain``, the sum within 5 %."""
    three, _, s3 = run(scene, images, truth, THREE)
    four, info, s4 = run(scene, images, truth, list(GAINS))
    print(f"\n{what}, three cameras: {rd.describe(three)} ({s3:.0f} s)\n{what}, four cameras: {rd.describe(four)} "
          f"({s4:.0f} s); scale weights {info['scale_weights']}")
    assert four["dice_40"] >= three["dice_40"] and four["correlation"] >= three["correlation"], rd.describe(four)
    missed = rd.shortfalls(four, rd.FLOOR | {"gain": gain, "sum": 0.05})
    assert not missed, f"{what}: {'; '.join(missed)}"
    return info


def test_four_cameras_from_simulated_images():
    """Noise-free images get the floor: each carries the information of the same ideal sensor,
    whatever its pixels, so the gains' scale is shared evenly.  Measured: three cameras Dice
    0.865, correlation 0.915; four 0.92, 0.96, gains within 0.4 %, scale weights 0.246–0.251."""
    d = added_camera_scene()
    scene = Scene.from_dict(d)
    images, _ = simulate(scene)
    images = {n: (GAINS[n] * y).astype(np.float32) for n, y in images.items()}
    truth = phantom(scene.phantom.kind, scene.volume, supersample=2)       # what simulate imaged
    info = compare(scene, images, truth, rd.TARGET["gain"], "simulated images")
    weights = list(info["scale_weights"].values())
    assert max(weights) < 1.05 * min(weights), info["scale_weights"]      # with N subtracted: 1.09


@pytest.fixture(scope="module")
def recorded(render_cache):
    """Tracer images of the torch on the grid refined by 2, recorded with the gains, 5000 photons
    at each camera's peak and read noise of 1 % of it (``recorded.record``); traced once, cached."""
    d = added_camera_scene()
    grid = Scene.from_dict(d).volume.refined(2)
    fine = phantom("torch", grid, supersample=2)
    return record_with_tracer(d, fine, grid, GAINS, SAMPLES, seed=8, cache_dir=render_cache)


def test_four_cameras_from_tracer_recordings(recorded):
    """Measured: three cameras Dice 0.77, correlation 0.83; four 0.80, 0.93, the sum 1.03 of the
    truth, the right camera's gain 2.4 % low (0.2 % with three; 1.6 % with the fourth camera's
    pixels at 0.04 mm, 2.3 % with 256² of 0.02 mm over the others' field: not the pixels' doing),
    so the gains are held to 3 % here."""
    scene = Scene.from_dict(recorded.scene)
    assert all((recorded.images[n] < 0).any() for n in GAINS)           # recorded, with read noise
    compare(scene, recorded.images, recorded.truth, 0.03, "tracer recordings")
