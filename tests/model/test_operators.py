"""Operators that compose: the LinearOperator algebra, every camera stage's adjoint
(``dot_test``) on both back-ends, the OpenCL stages against the float64 reference,
and device-resident chaining."""
import re

import numpy as np
import pytest
import scenes
import scipy.sparse as sp

from flame_tomography.backend import Scene
from flame_tomography.backend.model.backends import reference
from flame_tomography.backend.model.operators import LinearOperator, MatrixOperator, dot_test
from flame_tomography.backend.model.system import SystemModel

CASES = [("single", "pillbox", 0.0), ("single", "dirac", 33.0), ("plen", "pillbox", 0.0),
         ("plen", "dirac", -25.0)]
TOL = {"numpy": 1e-12, "opencl": 1e-5}


def build(kind, basis="pillbox", yaw=0.0, k=4):
    cam = (scenes.single_lens(basis=basis, yaw=yaw, k=k, pixels=32) if kind == "single"
           else scenes.plenoptic(basis=basis, yaw=yaw, k=k, pixels=40))
    sc = Scene.from_dict(scenes.scene(cam, shape=(8, 9, 7), voxel=5.0))
    return sc, sc.camera_names[0]


# -- the algebra ------------------------------------------------------------------------

def _matrix_op(rng, rows, cols):
    return MatrixOperator(rng.random((int(np.prod(rows)), int(np.prod(cols)))), rows, cols)


def test_composition_applies_right_to_left_and_flattens(rng):
    A, B, C = _matrix_op(rng, (3,), (4, 2)), _matrix_op(rng, (4, 2), (5,)), _matrix_op(rng, (5,), (2, 3))
    ABC = A @ (B @ C)
    assert [type(op) for op in ABC.ops] == [MatrixOperator] * 3          # nested compositions flatten
    assert ABC.domain_shape == (2, 3) and ABC.range_shape == (3,) and ABC.shape == (3, 6)
    x, y = rng.random((2, 3)), rng.random(3)
    dense = A.matrix @ B.matrix @ C.matrix
    assert np.allclose(ABC.forward(x), dense @ x.ravel())
    assert np.allclose(ABC.adjoint(y).ravel(), dense.T @ y)
    assert np.allclose(ABC.T.forward(y), ABC.adjoint(y))
    assert dot_test(ABC) < 1e-13
    out = np.empty(3)
    assert ABC.forward(x, out=out) is out and np.allclose(out, dense @ x.ravel())
    S = ABC.as_scipy()
    assert np.allclose(S @ x.ravel(), dense @ x.ravel())


def test_composition_refuses_mismatched_shapes(rng):
    with pytest.raises(ValueError, match="cannot compose"):
        _matrix_op(rng, (3,), (4,)) @ _matrix_op(rng, (5,), (2,))
    with pytest.raises(ValueError, match="expected"):
        _matrix_op(rng, (3,), (4,)).forward(np.ones(5))


def test_map_swaps_a_stage_without_changing_the_original(rng):
    A, B = _matrix_op(rng, (3,), (4,)), _matrix_op(rng, (4,), (2,))
    AB = A @ B
    B2 = MatrixOperator(2 * B.matrix, (4,), (2,))
    AB2 = AB.map(lambda op: B2 if op is B else op)
    x = rng.random(2)
    assert AB.ops[1] is B and AB2.ops[1] is B2
    assert np.allclose(AB2.forward(x), 2 * AB.forward(x))


def test_dot_test_catches_a_wrong_adjoint(rng):
    class Wrong(LinearOperator):
        domain_shape, range_shape = (4,), (3,)

        def __init__(self):
            self.M = rng.random((3, 4))

        def _forward(self, x, out):
            return self.M @ x

        def _adjoint(self, y, out):
            return 1.01 * self.M.T @ y

    assert dot_test(Wrong()) > 1e-3
    assert dot_test(MatrixOperator(sp.random(6, 5, density=0.5, random_state=1, format="csr"), (6,), (5,))) < 1e-13


# -- camera stages ------------------------------------------------------------------------

def test_each_kind_names_its_stages():
    names = {}
    for kind in ("single", "plen"):
        sc, name = build(kind)
        A = SystemModel(sc.camera(name), sc.volume, backend="numpy")
        names[kind] = [type(op).__name__ for op in A.stages.ops]
    assert names["single"] == ["ImageLayout", "SlicesToImage", "VolumeResampling"]
    assert names["plen"] == ["ImageLayout", "Lenslets", "SlicesToLightField", "VolumeResampling"]


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
@pytest.mark.parametrize("kind,basis,yaw", CASES)
def test_every_stage_and_the_whole_camera_pass_the_dot_test(kind, basis, yaw, backend, request):
    if backend == "opencl":
        request.getfixturevalue("opencl_device")
    sc, name = build(kind, basis, yaw)
    A = SystemModel(sc.camera(name), sc.volume, backend=backend)
    rng = np.random.default_rng(7)
    for op in A.stages.ops:
        assert op.dtype == A.dtype
        assert dot_test(op, rng) < TOL[backend], type(op).__name__
    assert dot_test(A.stages, rng) < TOL[backend]
    assert dot_test(A, rng) < TOL[backend]
    m = A.subsets(3)[1]
    assert dot_test(A.restricted(m), rng) < TOL[backend]


@pytest.mark.parametrize("kind,basis,yaw", CASES)
def test_opencl_stages_match_the_reference_stages(kind, basis, yaw, opencl_device):
    sc, name = build(kind, basis, yaw)
    D = SystemModel(sc.camera(name), sc.volume)
    R = SystemModel(sc.camera(name), sc.volume, backend="numpy")
    rng = np.random.default_rng(3)
    for d, r in zip(D.stages.ops, R.stages.ops, strict=True):
        assert d.domain_shape == r.domain_shape and d.range_shape == r.range_shape
        x, y = rng.random(r.domain_shape), rng.random(r.range_shape)
        for a, b in ((d.forward(x.astype(np.float32)), r.forward(x)), (d.adjoint(y.astype(np.float32)), r.adjoint(y))):
            assert isinstance(a, np.ndarray)                 # host in, host out
            assert np.linalg.norm(a - b) / np.linalg.norm(b) < 1e-5, type(r).__name__


def test_reference_stage_matrices_match_their_operators(rng):
    for kind in ("single", "plen"):
        sc, name = build(kind, "pillbox", 20.0, k=2)
        A = SystemModel(sc.camera(name), sc.volume, backend="numpy")
        for op in A.stages.ops:
            M = op.matrix()
            x = rng.random(op.domain_shape)
            assert M.shape == op.shape
            assert np.allclose(M @ x.ravel(), op.forward(x).ravel(), rtol=1e-10, atol=1e-14), type(op).__name__
        assert np.allclose(reference.sparse_matrix(A.stages).toarray(), A.to_sparse().toarray())


# -- device-resident use --------------------------------------------------------------------

def test_device_arrays_stay_on_the_device_and_out_is_written(rng, opencl_device):
    import pyopencl.array as cla
    sc, name = build("plen", yaw=15.0)
    A = sc.system_model(name)
    x = rng.random(A.volume_shape).astype(np.float32)
    y = rng.random(A.image_shape).astype(np.float32)
    xd, yd = cla.to_device(A.queue, x), cla.to_device(A.queue, y)
    fd = A.forward_device(xd)
    assert isinstance(fd, cla.Array) and fd.shape == A.image_shape
    assert np.allclose(fd.get(), A.forward(x), rtol=1e-6, atol=1e-7 * float(np.abs(fd.get()).max()))
    out = cla.empty(A.queue, A.image_shape, np.float32)
    assert A.forward_device(xd, out=out) is out
    assert np.array_equal(out.get(), fd.get())
    back = cla.empty(A.queue, A.volume_shape, np.float32)
    assert A.adjoint_device(yd, out=back) is back
    assert np.allclose(back.get(), A.adjoint(y), rtol=1e-6, atol=1e-7 * float(np.abs(back.get()).max()))
    assert isinstance(A.forward(xd), cla.Array)        # forward on a device array stays there
    m = A.subsets(2)[0]
    parts = A.forward_device(xd, cells=m).get() + A.forward_device(xd, cells=~m).get()
    assert np.allclose(parts, fd.get(), rtol=1e-5, atol=1e-6 * float(fd.get().max()))
    assert A.restricted(m) is A.restricted(m.copy())   # one subset operator per mask


def test_device_stages_compose_with_each_other(rng, opencl_device):
    sc, name = build("single", yaw=30.0)
    A = sc.system_model(name)
    layout, transport, resampling = A.stages.ops
    camera = layout @ transport
    whole = camera @ resampling
    assert whole.on_device and whole.dtype == np.float32
    x = rng.random(A.volume_shape).astype(np.float32)
    assert np.allclose(whole.forward(x), A.forward(x), rtol=1e-6, atol=1e-7)


def test_repeated_calls_reuse_pool_memory(rng, opencl_device):
    sc, name = build("plen")
    A = sc.system_model(name)
    pool = A.stages.ops[0].dc.pool
    x = rng.random(A.volume_shape).astype(np.float32)
    y = rng.random(A.image_shape).astype(np.float32)
    A.forward(x), A.adjoint(y)
    held = pool.managed_bytes
    for _ in range(3):
        A.forward(x), A.adjoint(y)
    assert pool.managed_bytes == held
    assert A.device_bytes() > 0


def test_kernel_argument_table_covers_every_kernel(opencl_device):
    from flame_tomography.backend.model.backends import opencl as opencl_model
    src = (opencl_model.KERNEL_DIR / "camera.cl").read_text()
    kernels = set(re.findall(r"__kernel\s+void\s+(\w+)", src))
    assert kernels == set(opencl_model.KERNEL_ARGS)
    dc = opencl_model.device_context()
    for name, types in opencl_model.KERNEL_ARGS.items():
        assert dc.kernels[name].num_args == len(types)
