"""Cancel, checkpoints and resume."""
import dataclasses

import numpy as np
import pytest
from solver_helpers import S, reconstruct

from flame_tomography.backend.measurements.images import MeasurementError
from flame_tomography.backend.progress import Progress
from flame_tomography.backend.solver import build_operators


def test_cancel_keeps_the_last_complete_iterate(three):
    sc, ops, x, images = three
    st = S(iterations=10, beta=0.0)
    progress = Progress(10, enabled=False)
    progress.callback = lambda done, total, msg: progress.cancel() if done == 3 else None
    r = reconstruct(sc, images, settings=st, backend="csr", operators=ops, progress=progress)
    assert r.cancelled and r.iterations_done == 3
    ref = reconstruct(sc, images, settings=dataclasses.replace(st, iterations=3), backend="csr", operators=ops)
    np.testing.assert_array_equal(r.volume, ref.volume)
    assert len(r.cost) == 3 and len(r.iteration_times) == 3


@pytest.mark.parametrize("subsets", [1, 2])
def test_resume_continues_to_the_same_result(three, subsets):
    sc, ops, x, images = three
    st = S(iterations=12, beta=1e-6, subsets=subsets, potential="huber", delta=0.05)
    ops_ = ops if subsets == 1 else build_operators(sc, backend="csr", subsets=subsets)
    states = []
    full = reconstruct(sc, images, settings=st, backend="csr", operators=ops_, checkpoint=states.append,
                       checkpoint_every=5)
    mid = [s for s in states if s.iteration == 5][0]
    rest = reconstruct(sc, images, settings=st, backend="csr", operators=ops_, resume=mid)
    np.testing.assert_allclose(rest.volume, full.volume, rtol=1e-6, atol=1e-7 * full.volume.max())
    np.testing.assert_allclose(rest.cost, full.cost, rtol=1e-12)
    assert rest.iterations_done == 12 and len(rest.cost) == 12 and rest.restarts == full.restarts
    with pytest.raises(MeasurementError, match="checkpoint does not match"):
        reconstruct(sc, images, settings=dataclasses.replace(st, beta=2e-6), backend="csr", operators=ops_,
                    resume=mid)


def test_resume_refuses_other_inputs_naming_them(three, tmp_path):
    """The checkpoint carries a fingerprint of its inputs (through its file too); a resumed
    run with other images or weights is refused with the camera's name."""
    from flame_tomography.backend.solver import load_checkpoint, save_checkpoint
    sc, ops, x, images = three
    st = S(iterations=6, beta=1e-6)
    states = []
    reconstruct(sc, images, settings=st, backend="csr", operators=ops, checkpoint=states.append, checkpoint_every=3)
    save_checkpoint(tmp_path / "c.npz", [s for s in states if s.iteration == 3][0])
    mid = load_checkpoint(tmp_path / "c.npz")
    assert mid.meta["fingerprint"]["reconstruction"]["beta"] == 1e-6
    # (the noise-model weights follow the image)
    with pytest.raises(MeasurementError, match=r"match this reconstruction: image of camera 'b' changed; "
                                               r"weights of camera 'b' changed; start"):
        reconstruct(sc, dict(images, b=images["b"] * 1.01), settings=st, backend="csr", operators=ops, resume=mid)
    weights = {n: np.ones_like(y) for n, y in images.items()} | {"c": np.full_like(images["c"], 2.0)}
    with pytest.raises(MeasurementError, match=r"weights of camera 'c' changed"):
        reconstruct(sc, images, weights, settings=st, backend="csr", operators=ops, resume=mid)
    rest = reconstruct(sc, images, settings=st, backend="csr", operators=ops, resume=mid)
    assert rest.iterations_done == 6
