"""Ordered subsets of angular cells spread over the whole aperture (SystemModel.subsets,
lightfield.spread_subsets): the partition's properties, and on noisy plenoptic +
single-lens data a lower cost than no subsets on the same projection budget, where the
old order (cell k in subset k mod n: whole columns of the aperture) stalls.

Budget, counted in full-camera projections (every cell of every camera, forward or
adjoint; a subset of 1/n of the cells costs 1/n, as its CSR matrix has ~1/n of the
nonzeros): an iteration without subsets is 1 adjoint + 1 forward = 2 (its forward also
gives the cost); a pass over n subsets is n × (1/n + 1/n) + 1 full forward for the cost
= 3.  So 4 passes are compared with 6 iterations (12 projections each); the set-up of
the majorizers (one forward and adjoint of ones, in both cases) is left out."""
import functools

import numpy as np
import pytest
import scenes
from solver_helpers import S, reconstruct

from flame_tomography.backend.model.lightfield import AngularGrid, spread_subsets
from flame_tomography.backend.model.system import SystemModel
from flame_tomography.backend.model.volume import phantom
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.simulate import image_volume
from flame_tomography.backend.solver import build_operators
from flame_tomography.experiments.demo import noisy_images


def column_subsets(self, n):
    """The order before: cell k (lexicographic) in subset k mod n."""
    k = np.arange(int(np.prod(self.angular_shape))).reshape(self.angular_shape)
    return [(k % n) == i for i in range(n)]


@pytest.mark.parametrize("shape", [(8, 8), (5, 5), (6, 4), (3, 7)])
def test_subsets_are_a_partition_of_the_cells(shape):
    w = AngularGrid(4.5, shape).weights
    for n in range(1, 10):
        masks = spread_subsets(w, n)
        assert len(masks) == n and all(m.shape == shape and m.dtype == bool for m in masks)
        assert np.array_equal(np.sum(masks, axis=0), np.ones(shape, int))     # disjoint, covering


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6, 7, 8])
def test_each_subset_spans_all_four_quadrants_of_the_aperture(n):
    w = AngularGrid(4.5, (8, 8)).weights
    quadrants = [(slice(0, 4), slice(0, 4)), (slice(0, 4), slice(4, 8)),
                 (slice(4, 8), slice(0, 4)), (slice(4, 8), slice(4, 8))]
    for m in spread_subsets(w, n):
        open_cells = m & (w > 0)
        assert all(open_cells[q].any() for q in quadrants)
    parts = [float(np.sum(w * m)) for m in spread_subsets(w, n)]
    assert max(parts) < (1.25 if n in (2, 4, 8) else 1.4) * min(parts)      # open areas about equal
    if n in (2, 4):
        assert max(parts) == pytest.approx(min(parts), rel=1e-12)    # exactly, by symmetry
    if n == 8:                                          # the old order: one column each
        sc = Scene.from_dict(scenes.scene(scenes.single_lens("a", k=8), shape=(4, 4, 4)))
        old = column_subsets(sc.system_model("a", backend="numpy"), n)
        assert not all((m & (w > 0))[q].any() for m in old for q in quadrants)


@functools.lru_cache(maxsize=1)
def noisy_problem():
    """A plenoptic camera head-on (4.4-pixel microimages, 8×8 cells) and a single-lens one
    at 60°, 8×8×6 voxels; images of the torch on a 2× finer grid with Poisson noise (1000
    photons at each camera's peak) and inverse-variance camera weights (one per camera, as
    given: ``noise_weights=False``, the set-up the table in docs/reconstruction.md §4 measured)."""
    sc = Scene.from_dict(scenes.scene(scenes.plenoptic("p", pixels=24, pitch=0.04, k=8),
                                      scenes.single_lens("s", pixels=24, pitch=0.03, k=8, yaw=60.0),
                                      shape=(8, 8, 6), voxel=1.0))
    grid = sc.volume.refined(2)
    images, _ = image_volume(sc, phantom("torch", grid, 2), grid, backend="numpy")
    noisy, weights = noisy_images(images, 1000.0, seed=1)
    return sc, noisy, weights


def cost_on_budget(n, projections=12, order=None, monkeypatch=None):
    sc, noisy, weights = noisy_problem()
    if order is not None:
        monkeypatch.setattr(SystemModel, "subsets", order)
    iterations = projections // 2 if n == 1 else projections // 3
    ops = build_operators(sc, backend="csr", subsets=n)
    r = reconstruct(sc, noisy, weights, settings=S(iterations=iterations, beta=0.0, subsets=n, support="none"),
                    backend="csr", operators=ops, noise_weights=False)
    assert len(r.cost) == iterations
    return r.cost[-1]


def test_spread_subsets_beat_no_subsets_and_the_column_order_on_noisy_data(monkeypatch):
    """Measured (12 projections; costs ×1e-11): none 5.67; 4 subsets 3.57 (old order 7.14),
    8 subsets 3.81 (old order 28.7)."""
    none = cost_on_budget(1)
    new = {n: cost_on_budget(n) for n in (4, 8)}
    old = {n: cost_on_budget(n, order=column_subsets, monkeypatch=monkeypatch) for n in (4, 8)}
    for n in (4, 8):
        assert new[n] < none, (n, new, none)
        assert new[n] < 0.6 * old[n], (n, new, old)
