"""FISTA: gains, monotone cost with restarts and KKT, NNLS, ordered subsets, zero-weight
pixels, and the OpenCL device path against float64."""
import numpy as np
import pytest
import scenes
from solver_helpers import S, _opencl_ok, build_problem, median_d, reconstruct

from flame_tomography.backend.measurements.raw import bayer_mask
from flame_tomography.backend.model.lightfield import spread_subsets
from flame_tomography.backend.model.volume import phantom
from flame_tomography.backend.scene.scene import Scene


def test_gains_recovered_within_one_percent(three):
    """Camera b records 0.7×, camera c 1.4× what camera a does (plus 0.5% noise): the
    estimated gains (y_c ≈ g_c A_c x, camera a the reference) are 0.7 and 1.4."""
    sc, ops, x, images = three
    rng = np.random.default_rng(5)
    true = {"a": 1.0, "b": 0.7, "c": 1.4}
    data = {n: true[n] * y * (1 + 0.005 * rng.normal(size=y.shape)) for n, y in images.items()}
    r = reconstruct(sc, data, settings=S(iterations=300, beta=0.0), backend="csr", operators=ops)
    assert r.gains["a"] == 1.0
    for n in ("b", "c"):
        assert r.gains[n] == pytest.approx(true[n], rel=0.01)
    rep = r.report()
    assert rep["gains"]["b"] == pytest.approx(0.7, rel=0.01) and "camera_sensitivity" not in rep


def test_reference_camera_sets_the_units(three):
    """With camera b (0.7× camera a) as the reference the volume is in b's units (0.7× the
    volume in a's) and the gains are relative to b; a reference camera that is not in the
    scene, or has no image, is a clear error before anything is built."""
    from flame_tomography.backend.measurements.images import MeasurementError
    sc, ops, x, images = three
    true = {"a": 1.0, "b": 0.7, "c": 1.4}
    data = {n: true[n] * y for n, y in images.items()}
    st = S(iterations=200, beta=0.0)
    ra = reconstruct(sc, data, settings=st, backend="csr", operators=ops)
    rb = reconstruct(sc, data, settings=S(iterations=200, beta=0.0, reference_camera="b"), backend="csr",
                     operators=ops)
    assert rb.gains["b"] == 1.0 and rb.info["reference_camera"] == "b"
    assert rb.gains["a"] == pytest.approx(1 / 0.7, rel=1e-3) and rb.gains["c"] == pytest.approx(2.0, rel=1e-3)
    assert rb.volume.sum() == pytest.approx(0.7 * ra.volume.sum(), rel=1e-3)
    with pytest.raises(MeasurementError, match=r"reference_camera = 'nope' is not a camera of the scene"):
        reconstruct(sc, data, settings=S(reference_camera="nope"), backend="csr", operators=ops)
    with pytest.raises(MeasurementError, match=r"reference_camera = 'c' has no image in this reconstruction"):
        reconstruct(sc, {"a": data["a"], "b": data["b"]}, settings=S(reference_camera="c"), backend="csr",
                    operators=ops)


def test_cost_monotone_with_restarts_and_kkt(three):
    """Huber + ℓ1 + gains: the cost never rises (a rise is rejected and the momentum reset),
    and the result meets the KKT conditions of the nonnegative problem to 1e-6 of the
    gradient scale (max |∇F(0) + ν|)."""
    sc, ops, x, images = three
    rng = np.random.default_rng(1)
    data = {n: np.maximum(y + rng.normal(0, 0.03 * y.max(), y.shape), 0) for n, y in images.items()}
    data["b"] = data["b"] * 1.3
    dm = median_d(sc, ops, data)
    st = S(iterations=400, beta=1e-3 * dm, l1=1e-3 * dm * x.max(), potential="huber", delta=0.05)
    r = reconstruct(sc, data, settings=st, backend="csr", operators=ops)
    c = np.r_[r.initial_cost, r.cost]
    assert np.all(np.diff(c) <= 1e-12 * c[0]), np.diff(c).max()
    assert len(r.restarts) >= 1
    pb = build_problem(sc, data, settings=st, backend="csr", operators=ops)
    k = pb.kkt_residual(r.volume.astype(np.float64) / r.scale)      # the solver's own units
    assert k["relative"] < 1e-6, k
    assert (r.volume >= 0).all()
    assert np.sum(r.volume == 0) > 0           # the constraint is active somewhere


def test_nnls_agrees_with_scipy(rng):
    """β = ν = 0, one camera: FISTA reaches the dense scipy NNLS solution."""
    from scipy.optimize import nnls
    sc = Scene.from_dict(scenes.scene(scenes.single_lens("a", pixels=16, pitch=0.1, k=3), shape=(4, 4, 3),
                                      voxel=8.0))
    A = sc.system_model("a", backend="numpy")
    M = A.to_sparse().toarray()
    xt = rng.uniform(0, 1, A.volume_shape) * (rng.uniform(size=A.volume_shape) > 0.4)
    y = M @ xt.ravel()
    y = np.maximum(y + rng.normal(0, 0.05 * y.std(), y.shape), 0)
    xn, rn = nnls(M, y, maxiter=10000)
    r = reconstruct(sc, {"a": y.reshape(A.image_shape)}, settings=S(iterations=8000, beta=0.0, support="none"),
                    backend="csr", noise_weights=False)
    xf = r.volume.astype(np.float64).ravel()
    assert 0.5 * np.sum((M @ xf - y) ** 2) == pytest.approx(0.5 * rn ** 2, rel=1e-7)
    assert np.linalg.norm(xf - xn) / np.linalg.norm(xn) < 2e-3
    assert np.array_equal(xf < 1e-6 * xn.max(), xn == 0)     # same active set


@pytest.mark.parametrize("camera,shape,voxel,subsets", [
    ("plenoptic", (8, 8, 6), 1.0, 2),      # paper §VI-B: one plenoptic camera, 2 subsets
    ("single_lens", (8, 8, 8), 5.0, 4),
])
def test_subsets_reach_lower_cost_on_a_fixed_budget(camera, shape, voxel, subsets):
    """8×8 angular cells; 3 iterations (= 3 passes over all cells, equal projector work)."""
    cam = (scenes.plenoptic("p", pixels=48, pitch=0.02, k=8) if camera == "plenoptic"
           else scenes.single_lens("p", pixels=24, pitch=0.1, k=8))
    sc = Scene.from_dict(scenes.scene(cam, shape=shape, voxel=voxel))
    A = sc.system_model("p", backend="numpy")
    y = A.forward(phantom("torch", sc.volume, 2))
    costs = {}
    for n in (1, subsets):
        r = reconstruct(sc, {"p": y}, settings=S(iterations=3, beta=0.0, subsets=n), backend="numpy")
        costs[n] = r.cost[-1]
    assert costs[subsets] < 0.5 * costs[1], costs


def test_subset_partition_counts_every_cell_once():
    sc = Scene.from_dict(scenes.scene(scenes.single_lens("a", k=5), shape=(4, 4, 4)))
    A = sc.system_model("a", backend="numpy")
    for n in (1, 2, 3, 7):
        masks = A.subsets(n)
        assert np.array_equal(np.sum(masks, axis=0), np.ones(A.angular_shape, int))
        # the order: lightfield.spread_subsets (tests/solver/test_solver_subsets.py)
        assert all(np.array_equal(m, s) for m, s in zip(masks, spread_subsets(A.plan.weights, n), strict=True))


@pytest.mark.filterwarnings("ignore:camera 'a'.*too few to estimate the noise")   # 20² pixels, 70 % of them
def test_zero_weight_pixels_do_not_influence_the_result(three):
    sc, ops, x, images = three
    rng = np.random.default_rng(2)
    weights = {n: (rng.uniform(size=y.shape) > 0.3).astype(np.float32) for n, y in images.items()}
    weights["a"] *= bayer_mask(images["a"].shape, "green")
    st = S(iterations=25, beta=1e-6, potential="fair", delta=0.05)
    r1 = reconstruct(sc, images, weights, settings=st, backend="csr", operators=ops)
    changed = {n: np.where(weights[n] > 0, y, rng.uniform(0, 1e3, y.shape)) for n, y in images.items()}
    r2 = reconstruct(sc, changed, weights, settings=st, backend="csr", operators=ops)
    assert np.array_equal(r1.volume, r2.volume)
    assert r1.gains == r2.gains and r1.cost == r2.cost


@pytest.mark.skipif(not _opencl_ok(), reason="no OpenCL device")
@pytest.mark.parametrize("subsets", [1, 2])
def test_opencl_device_path_matches_float64(three, subsets):
    """Everything on the device (SystemModel.forward_device, the solver's kernels) agrees with
    the float64 host path to float32 accuracy."""
    sc, ops, x, images = three
    st = S(iterations=15, beta=1e-6, l1=1e-8, potential="fair", delta=0.05, subsets=subsets)
    ref = reconstruct(sc, images, settings=st, backend="numpy")
    cl = reconstruct(sc, images, settings=st, backend="opencl")
    assert "opencl" in cl.backend
    np.testing.assert_allclose(cl.volume, ref.volume, atol=2e-3 * ref.volume.max())
    np.testing.assert_allclose(cl.cost, ref.cost, rtol=2e-3)
    for n in ref.gains:
        assert cl.gains[n] == pytest.approx(ref.gains[n], rel=1e-3)


def test_callbacks_see_every_iteration_and_can_stop_the_run(three):
    """Each callback sees every committed iteration (in order) and the end once; the first
    that asks to stop ends the run after that iteration, keeping it."""
    from flame_tomography.backend.solver import SolverCallback, solve
    sc, ops, x, images = three

    class Recorder(SolverCallback):
        def __init__(self, stop_at=None):
            self.seen, self.ends, self.stop_at = [], 0, stop_at

        def after_iteration(self, run):
            self.seen.append((run.iterate.n, run.cost[-1]))
            return run.iterate.n == self.stop_at

        def at_end(self, run):
            self.ends += 1

    st = S(iterations=10, beta=1e-6)
    stopper, watcher = Recorder(stop_at=4), Recorder()
    r = solve(build_problem(sc, images, settings=st, backend="csr", operators=ops), callbacks=[stopper, watcher])
    assert r.cancelled and r.iterations_done == 4 and len(r.cost) == 4
    assert stopper.seen == watcher.seen == list(zip(range(1, 5), r.cost))
    assert stopper.ends == watcher.ends == 1
