"""The paths that keep a large model's memory bounded are the same operators as the ones they
replace: a plenoptic camera whose array-plane light field is too large to hold (the paper-size
camera) goes through one stage that holds it a few s-cells at a time; a rotated camera whose
shear tables would not fit computes the shear entries on the fly.  Exact adjoints, every
cell subset."""
import numpy as np
import pytest
import scenes

from flame_tomography.backend import Scene
from flame_tomography.backend.model import resources
from flame_tomography.backend.model.backends import opencl_stages
from flame_tomography.backend.model.operators import dot_test
from flame_tomography.backend.model.system import SystemModel

pytestmark = pytest.mark.usefixtures("opencl_device")       # the device's bounded-memory stages


def _models(monkeypatch, yaw, basis, group_cells, **placement):
    cam = scenes.plenoptic(basis=basis, yaw=yaw, k=4, pixels=40, **placement)
    sc = Scene.from_dict(scenes.scene(cam, shape=(8, 9, 7), voxel=5.0))
    whole = SystemModel(sc.camera(sc.camera_names[0]), sc.volume)
    nks, nkt, nas, nat = whole.plan.light_field_shape
    # a budget below the light field: groups of `group_cells` s-cells
    monkeypatch.setattr(opencl_stages, "LIGHT_FIELD_FLOATS", group_cells * nkt * nas * nat)
    grouped = SystemModel(sc.camera(sc.camera_names[0]), sc.volume)
    return whole, grouped


@pytest.mark.parametrize("yaw,basis,group,placement", [
    (0.0, "pillbox", 1, {}), (-25.0, "dirac", 3, {}),
    (10.0, "pillbox", 2, dict(rotation=7.0, offset=(0.05, -0.03), detector_offset=(0.03, 0.02)))])  # turned, shifted
def test_grouped_light_field_is_the_same_operator(monkeypatch, rng, yaw, basis, group, placement):
    whole, grouped = _models(monkeypatch, yaw, basis, group, **placement)
    names = [type(op).__name__ for op in grouped.stages.ops]
    assert names == ["DeviceImageLayout", "DeviceSlicesThroughLenslets", "DeviceResampling"]
    fused = grouped.stages.ops[1]
    nks, nkt, nas, nat = whole.plan.light_field_shape
    assert tuple(fused.F.shape) == (group, nkt, nas, nat)           # never the whole light field
    assert grouped.device_bytes() < whole.device_bytes()
    x = rng.random(whole.volume_shape).astype(np.float32)
    y = rng.random(whole.image_shape).astype(np.float32)
    for cells in (None, whole.subsets(3)[1]):
        for a, b in ((grouped.forward(x, cells=cells), whole.forward(x, cells=cells)),
                     (grouped.adjoint(y, cells=cells), whole.adjoint(y, cells=cells))):
            assert np.linalg.norm(a - b) / np.linalg.norm(b) < 1e-6
        assert dot_test(grouped.restricted(cells), rng) < 1e-5
    assert dot_test(fused, rng) < 1e-5


def test_shear_entries_on_the_fly_equal_the_tables(monkeypatch, rng):
    cam = scenes.single_lens(yaw=30.0, k=4, pixels=32)
    sc = Scene.from_dict(scenes.scene(cam, shape=(8, 9, 7), voxel=5.0))
    tables = SystemModel(sc.camera(sc.camera_names[0]), sc.volume)
    monkeypatch.setattr(opencl_stages, "SHEAR_TABLE_FLOATS", 0)
    monkeypatch.setattr(resources, "SHEAR_TABLE_FLOATS", 0)
    fly = SystemModel(sc.camera(sc.camera_names[0]), sc.volume)
    shears = [sh for op in (tables, fly) for sh in op.stages.ops[-1].tables.shears]
    assert len(shears) >= 4 and all(sh.band is not None for sh in shears[:len(shears) // 2])
    assert all(sh.band is None for sh in shears[len(shears) // 2:])
    assert fly.device_bytes() < tables.device_bytes()
    x = rng.random(fly.volume_shape).astype(np.float32)
    y = rng.random(fly.image_shape).astype(np.float32)
    # the same float32 entries, summed in the same order
    assert np.array_equal(fly.forward(x), tables.forward(x))
    assert np.array_equal(fly.adjoint(y), tables.adjoint(y))
    assert dot_test(fly.stages.ops[-1], rng) < 1e-5
