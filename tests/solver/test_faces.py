"""The emission that collected on the first and last slices along the plenoptic camera's
axis (docs/reconstruction.md §5c): its mechanism, shown with the plenoptic camera alone,
and its fix, shown with support = "none" on tracer images of the three-camera set-up."""
import numpy as np
import pytest
import scenes
import tracer_data as T

import flame_tomography.backend.measurements.support as support
from flame_tomography.backend.model.volume import downsample
from flame_tomography.backend.scene.scene import ReconstructionSettings as S
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.solver import build_operators, build_problem, reconstruct

GAINS = {"plen": 1.0, "left": 2.0, "right": 0.5}


@pytest.fixture(scope="module")
def setup():
    sc, ops = T.scene_and_operators("csr")
    images = {cam: T.noisy(T.clean("torch", cam), 1000.0, 2.0, GAINS[cam], seed=i)[0]
              for i, cam in enumerate(("plen", "left", "right"))}
    return sc, ops, images


def faces(volume):
    z = volume.sum(axis=(0, 1))
    return z[0] / z.sum(), z[-1] / z.sum(), z


def test_the_plenoptic_camera_alone_piles_emission_on_the_faces(setup):
    """The mechanism: along its axis the plenoptic camera barely tells the slices apart, and
    with x >= 0 what its image holds along that weak direction (noise, mismatch) is
    represented by the extremes, the first and last slices, which differ most from the
    rest.  Model-made data do the same (so it is not the model's mismatch): after 600
    iterations without regulariser the face slices hold more than any middle slice."""
    sc, ops, images = setup
    plen = {"plen": ops["plen"]}
    made = T.noisy(ops["plen"].forward(downsample(T.truth("torch"), T.FINE)), 1000.0, 2.0, seed=3)[0]
    for y in (images["plen"], made):
        r = reconstruct(sc, {"plen": y}, settings=S(iterations=600, beta=0.0, support="none"), backend="csr",
                        operators=plen)
        first, last, z = faces(r.volume)
        assert min(first, last) > z[4:12].max() / z.sum(), np.round(z / z.sum(), 3)


def test_three_cameras_leave_the_faces_empty(setup):
    """With support = "none": each face slice holds < 0.3 % of the emission (the truth: 0).
    Measured 0.16 % and 0.14 % (huber), and on the demo's set-up (32³ voxels, tracer images
    of the 64³ torch) 0.0 % and 0.0 %, which before the fixes of §5c held 4.8 % and 3.0 %."""
    sc, ops, images = setup
    r = reconstruct(sc, images, settings=S(iterations=200, beta=3e-3, potential="huber", delta=0.05,
                                           support="none"), backend="csr", operators=ops)
    first, last, _ = faces(r.volume)
    assert first < 0.003 and last < 0.003, (first, last)


def test_voxels_one_camera_sees_are_held_at_zero(monkeypatch):
    """Two cameras, the second one's detector half as wide: the voxels only the first sees
    have no depth and, left free, collect light its image holds that the other does not
    corroborate; they are held at zero (report: problem.support.unobserved_voxels)."""
    from flame_tomography.oracles import mc_tracer as mc
    d = scenes.scene(scenes.single_lens("a", pixels=24, pitch=0.08, k=3),
                     scenes.single_lens("b", pixels=12, pitch=0.08, k=3, yaw=40), shape=(8, 8, 8), voxel=5.0)
    fine = scenes.scene(*d["camera"], shape=(16, 16, 16), voxel=2.5)
    x = np.zeros((16, 16, 16))
    x[4:12, 4:12, 4:12] = 1.0
    images = {n: T.noisy(mc.render(fine, n, x, 16, 1)[0], 1000.0, 2.0, seed=i)[0] for i, n in enumerate("ab")}
    sc = Scene.from_dict(d)
    ops = build_operators(sc, backend="csr")
    st = S(iterations=150, beta=0.0, support="none")
    pb = build_problem(sc, images, settings=st, backend="csr", operators=ops)
    held = ~support.observed(pb)
    assert held.sum() == pb.info()["support"]["unobserved_voxels"] > 50
    r = reconstruct(sc, images, settings=st, backend="csr", operators=ops)
    assert np.all(r.volume[held] == 0)
    monkeypatch.setattr(support, "observed", lambda problem: np.ones(problem.volume_shape, bool))
    free = reconstruct(sc, images, settings=st, backend="csr", operators=ops)
    assert free.volume[held].sum() > 0.02 * free.volume.sum()
