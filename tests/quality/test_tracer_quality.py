"""End-to-end reconstruction quality from images the project's model did not make:
a plenoptic camera head-on and single-lens cameras at −30° and +35°, imaged by the Monte
Carlo tracer from phantoms at twice the grid's resolution, upright as camera files, gains
0.8 and 1.25 unknown to the solver, shot and read noise with negative pixels, brightness
differing more than 10× between cameras (``recon_data``).  Reconstructed with the DEFAULT
settings, through the public API and through ``flame-tomography reconstruct`` from camera
files (EXR, TIFF, 16-bit PNG).  Asserted: ``recon_data.FLOOR`` (what the defaults reach today, with a margin); printed:
how far each run is from the targets ``recon_data.TARGET`` (Dice of the 40 %
isosurfaces ≥ 0.8, correlation ≥ 0.9, gains within 2 %, sum within 5 %).

The default suite runs the torch through the API and the plume through the command line
(24³); ``-m slow`` adds the other pairings and the 40³ set-up."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
import recon_data as rd

from flame_tomography.backend.cli.main import main
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.solver import reconstruct

_OK, _WHY = rd.opencl_available()
pytestmark = pytest.mark.skipif(not _OK, reason=_WHY)


def reconstruct_api(data) -> tuple[dict, float]:
    """The public API with the scene's defaults: ``reconstruct(scene, images)``."""
    t0 = time.perf_counter()
    result = reconstruct(Scene.from_dict(data.scene), data.images)
    seconds = time.perf_counter() - t0
    q = rd.assess(result.volume, result.gains, data.truth, data.gains)
    q["negative_pixels"] = {n: m.get("negative_pixels") for n, m in result.measurements.items()}
    return q, seconds


def reconstruct_cli(data, tmp_path) -> tuple[dict, float]:
    """``flame-tomography reconstruct scene.toml`` with the camera files in the scene."""
    scene_path, gains = rd.write_camera_files(data, tmp_path / "user")
    out = tmp_path / "out"
    t0 = time.perf_counter()
    status = main(["reconstruct", str(scene_path), "--out", str(out), "--quiet"])
    seconds = time.perf_counter() - t0
    assert status == 0
    assert (out / "recon.vdb").is_file() or (out / "recon.npy").is_file()
    report = json.loads((out / "report.json").read_text())
    q = rd.assess(np.load(out / "recon.npy"), report["gains"], data.truth, gains)
    q["negative_pixels"] = {n: m.get("negative_pixels") for n, m in report["measurements"].items()}
    return q, seconds


def check(q: dict, seconds: float, what: str):
    print(f"\n{what}: {rd.describe(q)} ({seconds:.0f} s)")
    print(f"  against the targets: {'; '.join(rd.shortfalls(q, rd.TARGET)) or 'all met'}")
    missed = rd.shortfalls(q)
    assert not missed, f"{what}: {'; '.join(missed)} ({rd.describe(q)})"


def test_torch_from_tracer_images_by_the_api(tracer_data):
    data = tracer_data("torch")
    q, seconds = reconstruct_api(data)
    assert all(q["negative_pixels"][n] > 0 for n in rd.CAMERAS), q["negative_pixels"]   # used, not refused
    check(q, seconds, "torch, tracer images, API defaults")


def test_plume_from_camera_files_by_the_cli(tracer_data, tmp_path):
    data = tracer_data("plume")
    q, seconds = reconstruct_cli(data, tmp_path)
    # the float files keep their negative pixels (the 16-bit PNG cannot hold any)
    assert all(q["negative_pixels"][n] > 0 for n, ext in rd.FILE_FORMATS.items() if ext != "png")
    check(q, seconds, "plume, camera files, reconstruct with defaults")


@pytest.mark.slow
def test_plume_from_tracer_images_by_the_api(tracer_data):
    q, seconds = reconstruct_api(tracer_data("plume"))
    check(q, seconds, "plume, tracer images, API defaults")


@pytest.mark.slow
def test_torch_from_camera_files_by_the_cli(tracer_data, tmp_path):
    q, seconds = reconstruct_cli(tracer_data("torch"), tmp_path)
    check(q, seconds, "torch, camera files, reconstruct with defaults")


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["torch", "plume"])
def test_three_camera_set_up_40_cubed(tracer_data, kind):
    """The three-camera set-up at 40³ voxels, the plenoptic camera's default model."""
    q, seconds = reconstruct_api(tracer_data(kind, rd.THREE_CAMERA_40))
    check(q, seconds, f"{kind}, three-camera set-up 40³, API defaults")
