"""Poses refined from the flame images: tracer images (oracles/mc_tracer.py) of the
plume from three single-lens cameras; the scene has one camera turned by 0.2°, and the
refinement (reference camera fixed) must bring its viewing direction within 0.05° of the
true one and lower the data misfit."""
from __future__ import annotations

import copy

import numpy as np
import pytest
from calib_setup import nominal_dict
from flame_setup import binned, flame

from flame_tomography.backend.calibration.pose_geometry import angle_between, perturbed_pose, viewing_direction
from flame_tomography.backend.calibration.refine import refine_poses
from flame_tomography.backend.scene.scene import Scene


@pytest.fixture(scope="module")
def render_cache(request, tmp_path_factory):
    cache = getattr(request.config, "cache", None)
    return cache.mkdir("flame_tomography_renders") if cache is not None else tmp_path_factory.mktemp("renders")


@pytest.mark.slow        # minutes on the shared 2 cores (four outer iterations, ~100-150 trial models)
def test_refinement_recovers_a_turned_camera(render_cache, capsys):
    truth = nominal_dict()
    rec = flame(truth, render_cache)
    true_scene = Scene.from_dict(binned(truth))
    bad = binned(copy.deepcopy(truth))
    # turned 0.2° about its own right axis: the picture moves across the cameras' common plane,
    # which the other two cameras' views contradict (README: what the flame can tell)
    pose = perturbed_pose(true_scene.camera("right"), (0.2, 0.0, 0.0))
    next(c for c in bad["camera"] if c["name"] == "right").update({k: list(v) for k, v in pose.items()})
    start = Scene.from_dict(bad)
    before = angle_between(viewing_direction(start.camera("right")), viewing_direction(true_scene.camera("right")))
    r = refine_poses(start, rec.images, cameras=["right"])      # 4 rounds of 15 FISTA iterations
    after = angle_between(viewing_direction(r.scene.camera("right")), viewing_direction(true_scene.camera("right")))
    moved = float(np.linalg.norm(np.subtract(r.scene.camera("right").position, true_scene.camera("right").position)))
    with capsys.disabled():
        print(f"\nrefinement: direction error {before:.3f} -> {after:.4f} deg, position {moved:.3f} mm, misfit "
              f"{r.misfit_before:.5f} -> {r.misfit_after:.5f}, {r.evaluations} trial models, {r.seconds:.0f} s")
    assert before > 0.19 and after < 0.05
    assert r.misfit_after < r.misfit_before
    assert moved < 0.5
    assert start.camera("center") == r.scene.camera("center")          # the reference never moves


def test_perturbed_pose_turns_and_shifts_in_the_camera_frame():
    from flame_tomography.backend.model.rotation import look_at_rotation
    cam = Scene.from_dict(binned(nominal_dict())).camera("left")
    R = look_at_rotation(cam.position, cam.look_at, cam.up)
    turned = perturbed_pose(cam, (0.3, 0.0, 0.0))
    assert abs(angle_between(np.subtract(turned["look_at"], turned["position"]), viewing_direction(cam)) - 0.3) < 1e-9
    # about its own right axis (right-handed): the right axis stays, the camera looks up
    R2 = look_at_rotation(turned["position"], turned["look_at"], turned["up"])
    np.testing.assert_allclose(R2[:, 0], R[:, 0], atol=1e-12)
    assert -R2[:, 2] @ R[:, 1] > 0.9 * np.sin(np.radians(0.3))
    shifted = perturbed_pose(cam, shift_mm=(1.0, 2.0, -3.0))
    np.testing.assert_allclose(np.subtract(shifted["position"], cam.position), R @ [1.0, 2.0, -3.0], atol=1e-9)


def test_refine_from_images_lowers_the_misfit(tmp_path):
    """The path the command line takes (images from a folder), small and quick: 32² cameras,
    12³ voxels, one camera turned by 0.5°; one outer iteration must lower the misfit."""
    from flame_tomography.backend.calibration.refine import refine_from_images
    from flame_tomography.backend.files.io import write_image
    from flame_tomography.backend.model.volume import VolumeGrid, phantom
    from flame_tomography.experiments import recorded
    truth = binned(nominal_dict(), pixels=32, n=12)
    grid = VolumeGrid((12,) * 3, (100.0 / 12,) * 3)
    fine = phantom("plume", grid.refined(2), supersample=2)
    rec = recorded.record_with_tracer(truth, fine, grid.refined(2), {"center": 1.0, "left": 0.8, "right": 1.25},
                                      {"center": 16, "left": 16, "right": 16}, seed=3)
    for name, img in rec.images.items():
        write_image(tmp_path / f"{name}.exr", img)
    bad = copy.deepcopy(truth)
    pose = perturbed_pose(Scene.from_dict(truth).camera("left"), (0.5, 0.0, 0.0))
    next(c for c in bad["camera"] if c["name"] == "left").update({k: list(v) for k, v in pose.items()})
    r = refine_from_images(Scene.from_dict(bad), tmp_path, outer=1, fista_iterations=4, evaluations_per_camera=8)
    assert r.misfit_after < r.misfit_before
    assert set(r.deltas) == {"left", "right"} and r.reference == "center"
    report = r.report()
    assert report["misfit_before"] == r.misfit_before and len(report["history"]) == 2
