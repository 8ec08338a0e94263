"""The design tools with an occluder in a camera's light path: what it hides is not seen
(coverage), the voxels it leaves to one camera are out of the prediction (reconstruct holds them at
zero), and the rest is predicted as without it."""
from __future__ import annotations

import numpy as np
from design_scenes import two_cameras

from flame_tomography.backend.design import resolution as design
from flame_tomography.backend.scene.scene import Scene


def _scene(occluded=True, cameras=("left", "right")) -> Scene:
    d = two_cameras(shape=(6, 6, 6), voxel=5.0, pixels=16, k=2)
    d["camera"] = [c for c in d["camera"] if c["name"] in cameras]
    if occluded:
        # a port 120 mm in front of the volume whose opening is the lower half of the right camera's view
        right = next(c for c in d["camera"] if c["name"] == "right")
        right["occluder"] = [{"distance": 600.0, "shape": "rectangle", "size": [200.0, 100.0],
                              "center": [0.0, -50.0]}]
    return Scene.from_dict(d)


def test_what_an_occluder_hides_is_unseen_and_the_rest_predicted_as_without_it():
    sc = _scene()
    cov = design.coverage(sc)
    y = sc.volume.axes[1].centers
    free = design.coverage(_scene(False))
    lower = (y < 0)[None, :, None]
    assert (cov.seen["right"] == (free.seen["right"] & lower)).all() and cov.seen["right"].any()
    assert (cov.seen["left"] == free.seen["left"]).all()
    assert (cov.blocked["right"] == (free.seen["right"] & ~lower)).all()
    hidden, visible = np.array([[3, 4, 3], [2, 5, 2]]), np.array([[3, 1, 3], [2, 0, 2]])
    kw = dict(backend="csr", tol=1e-8, noise_tol=1e-8)
    occluded = design.predict_resolution(sc, np.vstack([hidden, visible]), **kw)
    both = design.predict_resolution(_scene(False), np.vstack([hidden, visible]), **kw)
    # seen by one camera only, the hidden voxels have no depth: reconstruct holds them at zero
    assert list(occluded.free) == [False, False, True, True] and both.free.all()
    assert np.isnan(occluded.fwhm[:2]).all()
    np.testing.assert_allclose(occluded.fwhm[2:], both.fwhm[2:], rtol=0.05)
