"""The analytic phantoms of the end-to-end tests: the plume is non-convex (hollow on its
axis), has a dim outer mantle and no symmetry a flipped or rotated image could hide behind."""
import numpy as np
import pytest

from flame_tomography.backend.model.volume import PHANTOMS, Plume, VolumeGrid, downsample, phantom

GRID = VolumeGrid((24, 24, 24), (100 / 24,) * 3)

#: the array flips that a wrongly oriented camera (or a wrong convention) would produce
FLIPS = {"180° about the plume's axis": lambda v: v[::-1, :, ::-1], "mirror x": lambda v: v[::-1],
         "mirror z": lambda v: v[:, :, ::-1], "upside down": lambda v: v[:, ::-1],
         "180° about the view axis z": lambda v: v[::-1, ::-1], "x and z swapped": lambda v: v.transpose(2, 1, 0)}


@pytest.fixture(scope="module")
def plume():
    return phantom("plume", GRID.refined(2), 2)


def test_plume_is_a_phantom_choice():
    assert "plume" in PHANTOMS


def test_plume_is_hollow_on_its_axis(plume):
    x = downsample(plume, 2)                                  # on the reconstruction grid
    n = x.shape[0]
    axis = x[n // 2 - 1:n // 2 + 1, :, n // 2 - 1:n // 2 + 1].max(axis=(0, 2))   # the 2×2 voxels about the axis
    y = (np.arange(n) - (n - 1) / 2) / (n / 2)
    middle = (y > -0.35) & (y < 0.5)
    assert axis[middle].max() < 0.02 * x.max(), axis[middle]
    # while the shell around it, at the same heights, is at full strength
    assert x[:, middle, :].max(axis=(0, 2)).min() > 0.9 * x.max()


def test_plume_has_a_dim_mantle(plume):
    p = Plume()
    dim = (plume > 0) & (plume <= 1.5 * p.mantle_value * plume.max())
    share = plume[dim].sum() / plume.sum()
    assert 0.02 < share < 0.15, share
    assert np.isclose(np.median(plume[dim]), p.mantle_value * plume.max())
    # it wraps the flame: the emitting region is much wider with it than without
    assert dim.sum() > 0.5 * (plume > 0.4 * plume.max()).sum()


@pytest.mark.parametrize("flip", list(FLIPS))
def test_plume_has_no_symmetry(plume, flip):
    moved = FLIPS[flip](plume)
    assert np.linalg.norm(moved - plume) / np.linalg.norm(plume) > 0.3


def test_torch_is_symmetric_where_the_plume_is_not():
    """Why the orientation tests need the plume: the torch looks the same turned 180° about its axis."""
    torch = phantom("torch", GRID, 2)
    assert np.linalg.norm(FLIPS["180° about the plume's axis"](torch) - torch) < 1e-9 * np.linalg.norm(torch)


def test_plume_voxelizes_at_any_resolution(plume):
    """Box integrals: the total emission (value × voxel volume) converges with the
    supersampling, and a finer grid averaged down is the coarse grid at the same midpoints."""
    rough = phantom("plume", GRID, 2)
    fine = phantom("plume", GRID, 4)
    assert rough.sum() == pytest.approx(fine.sum(), rel=0.02)
    assert plume.sum() * GRID.refined(2).voxel_volume == pytest.approx(fine.sum() * GRID.voxel_volume, rel=1e-12)
    assert np.allclose(downsample(plume, 2), fine, rtol=0, atol=1e-12)
