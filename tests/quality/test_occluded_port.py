"""A reconstruction through a port that hides part of the flame from one camera, from tracer
images (the tracer stops the rays the port's wall blocks): what the port hides is reported
as unseen (coverage, the voxels each camera sees), and where the camera still sees the flame
it reconstructs as without the port (the hidden part, left to two cameras, loses detail).
Measured (24³, torch, defaults): where the left camera still sees (56 % of the voxels) Dice
0.848 / correlation 0.951 through the port and without it; overall 0.69 / 0.82 against
0.79 / 0.90."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import recon_data as rd

from flame_tomography.backend.design.coverage import coverage
from flame_tomography.backend.measurements.metrics import quality
from flame_tomography.backend.measurements.support import dilate3d
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.solver import reconstruct
from flame_tomography.experiments.recorded import record_with_tracer

_OK, _WHY = rd.opencl_available()
pytestmark = pytest.mark.skipif(not _OK, reason=_WHY)

#: the left camera's port, 600 mm in front of its lens (120 mm in front of the box's centre): an
#: opening in the chamber's wall that passes the lower part of the view (t < 8 mm on its plane:
#: the flame above y ≈ 10 mm is hidden from that camera)
PORT = {"distance": 600.0, "shape": "rectangle", "size": [300.0, 200.0], "center": [0.0, -92.0]}


def _with_port(rec):
    """``rec``'s scene with the left camera behind the port."""
    scene = copy.deepcopy(rec.scene)
    left = next(c for c in scene["camera"] if c["name"] == "left")
    left["occluder"] = [PORT]
    return scene


def test_a_port_hiding_part_of_the_flame(tracer_data, render_cache):
    free = tracer_data("torch")
    scene = _with_port(free)
    fine, fine_grid = rd.fine_phantom("torch", rd.SMALL)
    k = [c["name"] for c in scene["camera"]].index("left")
    seed = rd.noise_seed(rd.SMALL, "torch")
    ported = record_with_tracer({"volume": scene["volume"], "camera": [scene["camera"][k]]}, fine, fine_grid,
                                {"left": rd.GAINS["left"]}, {"left": rd.SMALL.single_spp}, seed + k,
                                rd.SMALL.read_noise, rd.SMALL.peak_photons, render_cache)
    images = dict(free.images)
    images["left"] = ported.images["left"]
    assert images["left"].sum() < 0.8 * free.images["left"].sum()           # the port blocks a good part

    sc = Scene.from_dict(scene)
    cov = coverage(sc)
    hidden = cov.blocked["left"]
    assert hidden.mean() > 0.15
    y = sc.volume.axes[1].centers[None, :, None]
    assert not (hidden & (y < 0)).any() and hidden[np.broadcast_to(y > 20, hidden.shape)].mean() > 0.9

    with_port = reconstruct(sc, images)
    without = reconstruct(Scene.from_dict(free.scene), free.images)
    seen_with, seen_without = with_port.info["voxels_seen"], without.info["voxels_seen"]
    assert seen_with["left"] == pytest.approx(seen_without["left"] - hidden.mean(), abs=0.05)
    assert seen_with["plenoptic"] == seen_without["plenoptic"] and seen_with["right"] == seen_without["right"]
    q_with = rd.assess(with_port.volume, with_port.gains, free.truth, free.gains)
    q_without = rd.assess(without.volume, without.gains, free.truth, free.gains)
    # the voxels the port leaves the left camera (a voxel's margin off the hidden ones: a voxel
    # partly hidden is partly lost), against the truth there
    visible = ~dilate3d(hidden, 1)
    part_with = quality(np.where(visible, with_port.volume, 0), np.where(visible, free.truth, 0))
    part_without = quality(np.where(visible, without.volume, 0), np.where(visible, free.truth, 0))
    print(f"\nthrough the port: {rd.describe(q_with)}\nwithout it:       {rd.describe(q_without)}"
          f"\nwhere the left camera still sees ({visible.mean():.0%} of the voxels): Dice {part_with['dice_40']:.3f} "
          f"against {part_without['dice_40']:.3f}, correlation {part_with['correlation']:.3f} against "
          f"{part_without['correlation']:.3f}")
    assert part_with["dice_40"] >= part_without["dice_40"] - 0.03
    assert part_with["correlation"] >= part_without["correlation"] - 0.02
    assert abs(q_with["gain_errors"]["left"]) < 0.02 and abs(q_with["sum_ratio"] - 1) < 0.05
