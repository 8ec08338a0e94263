"""The problem: the regulariser and its majorizer, the data majorizer, the relative
strength, settings checks, the array back-ends and the cameras as operators."""
import dataclasses

import numpy as np
import pytest
from solver_helpers import S, _opencl_ok, build_problem, median_d, reconstruct, three_camera_scene

from flame_tomography.backend.scene.scene import Scene, SceneError
from flame_tomography.backend.solver import (
    REGULARIZER_CURVATURE,
    build_operators,
    neighbour_counts,
    regularizer_bound,
    regularizer_gradient,
    regularizer_hessian,
    regularizer_value,
)


@pytest.mark.parametrize("potential", ["quadratic", "huber", "fair"])
def test_regularizer_gradient_matches_finite_differences(potential, rng):
    x = rng.uniform(0, 1, (4, 5, 3))
    beta, delta = 0.7, 0.2
    g = regularizer_gradient(x, beta, potential, delta)
    v = rng.normal(size=x.shape)
    h = 1e-6
    fd = (regularizer_value(x + h * v, beta, potential, delta)
          - regularizer_value(x - h * v, beta, potential, delta)) / (2 * h)
    assert np.vdot(g, v) == pytest.approx(fd, rel=1e-6)
    # R = (β/2) Σ_j Σ_{l∈N26(j)} ψ(x_j − x_l), written out with the full double sum
    from flame_tomography.backend.solver import psi
    full = 0.0
    for idx in np.ndindex(x.shape):
        for o in np.ndindex(3, 3, 3):
            j = tuple(np.add(idx, o) - 1)
            if j != idx and all(0 <= a < n for a, n in zip(j, x.shape)):
                full += psi(x[idx] - x[j], potential, delta)
    assert regularizer_value(x, beta, potential, delta) == pytest.approx(beta / 2 * full, rel=1e-12)


def test_neighbour_counts():
    n = neighbour_counts((4, 4, 4))
    assert n[1, 1, 1] == 26 and n[0, 0, 0] == 7 and n[0, 1, 1] == 17 and n[0, 0, 1] == 11


@pytest.mark.parametrize("potential", ["quadratic", "huber", "fair"])
def test_regularizer_bound_majorizes_and_table_v_does_not(potential, rng):
    shape, beta = (6, 6, 6), 0.3
    x = rng.uniform(0, 1, shape)
    H = regularizer_hessian(x, beta, potential, delta=0.1).toarray()
    # the explicit Hessian is the Hessian (finite differences of the gradient)
    v = rng.normal(size=shape)
    h = 1e-6
    fd = (regularizer_gradient(x + h * v, beta, potential, 0.1)
          - regularizer_gradient(x - h * v, beta, potential, 0.1)) / (2 * h)
    if potential != "huber":        # huber's ψ'' jumps at ±δ; finite differences can straddle it
        np.testing.assert_allclose(H @ v.ravel(), fd.ravel(), rtol=1e-5, atol=1e-8)
    spectral = regularizer_bound(beta) * np.eye(H.shape[0])
    gersh = np.diag(regularizer_bound(beta, shape, "gershgorin").ravel())
    assert np.linalg.eigvalsh(spectral - H).min() >= -1e-9
    assert np.linalg.eigvalsh(gersh - H).min() >= -1e-9
    # random vectors: vᵀHv <= vᵀ(36β)v
    V = rng.normal(size=(50, H.shape[0]))
    assert np.all(np.einsum("ij,jk,ik->i", V, H, V) <= REGULARIZER_CURVATURE * beta * np.sum(V * V, 1))
    # the paper's 26β is no majorizer of R = (β/2) Σ_j Σ_l ψ: the quadratic Hessian exceeds it
    Hq = regularizer_hessian(x, beta, "quadratic").toarray()
    lam = np.linalg.eigvalsh(Hq).max() / beta
    assert 26 < lam <= 36


def test_majorizer_bounds_the_reduced_cost(rng):
    """D_c = diag(A_cᵀW_cA_c 1) ⪰ A_cᵀW_cA_c (kept per camera, recombined as Σ_c g_c² D_c); with
    the gains at z the quadratic Σ_c ½‖g_c A_c x − y_c‖² majorizes the reduced cost (equal at
    z), so with the regulariser F(x) <= F(z) + ∇F(z)ᵀ(x − z) + ½ (x − z)ᵀ(Σ_c g_c(z)² D_c + 36β)(x − z)
    for every x, and the closed-form gains minimize over the gains."""
    sc = Scene.from_dict(three_camera_scene(shape=(5, 5, 5), pixels=12))
    ops = build_operators(sc, backend="csr")
    Ms = {n: op.matrix.toarray() for n, op in ops.items()}
    W = {n: (rng.uniform(0, 1, M.shape[0]) * (rng.uniform(size=M.shape[0]) > 0.2)).astype(np.float32)
         .astype(np.float64) for n, M in Ms.items()}     # weights are float32 images
    xt = rng.uniform(0, 1, sc.volume.shape)
    true_gains = {"a": 1.0, "b": 0.6, "c": 1.7}
    y = {n: true_gains[n] * M @ xt.ravel() + rng.normal(0, 0.05, M.shape[0]) for n, M in Ms.items()}
    images = {n: y[n].reshape(ops[n].range_shape) for n in Ms}
    weights = {n: W[n].reshape(ops[n].range_shape) for n in Ms}
    pb = build_problem(sc, images, weights, settings=S(iterations=1, beta=0.0),
                       backend="csr", operators=ops, noise_weights=False)
    pb.setup_majorizers()
    Dc = {}
    for c in pb.cams:
        M = Ms[c.name]
        H = M.T @ (W[c.name][:, None] * M)
        Dc[c.name] = H @ np.ones(H.shape[0])
        np.testing.assert_allclose(np.asarray(c.D[0]).ravel(), Dc[c.name], rtol=1e-10)     # matrix-free Aᵀ(W ⊙ A1)
        assert np.linalg.eigvalsh(np.diag(Dc[c.name]) - H).min() >= -1e-12 * Dc[c.name].max()
    g = [1.0, 0.5, 2.0]
    np.testing.assert_allclose(np.asarray(pb.majorizer(g)).ravel(), sum(gi * gi * Dc[n] for gi, n in zip(g, Ms)),
                               rtol=1e-12)
    beta = 0.05 * np.median(sum(Dc.values()))
    pb.retune(beta=beta, potential="fair", delta=0.1)
    for _ in range(20):
        z = rng.uniform(0, 1, sc.volume.shape) * (rng.uniform(size=sc.volume.shape) > 0.3)
        x = np.maximum(z + rng.normal(0, 0.5, z.shape), 0)
        Fz, gz = pb.evaluate(z)
        Fx, _ = pb.evaluate(x)
        Dt = np.asarray(pb.majorizer(list(gz.values()))) + 36 * beta
        bound = Fz + np.vdot(pb.gradient(z), x - z) + 0.5 * np.sum(Dt * (x - z) ** 2)
        assert Fx <= bound + 1e-9 * abs(bound)
        # the closed form minimizes over the gains: any other gains give a larger cost
        P = pb.project(z)
        for d in (0.97, 1.03):
            assert pb.cost(z, P, [1.0, gz["b"] * d, gz["c"]]) > Fz and pb.cost(z, P, [1.0, gz["b"], gz["c"] / d]) > Fz


def test_gains_under_the_scale_condition(rng):
    """``scale_gains`` minimizes Σ_c ½(g_c² P_c − 2 g_c Y_c) over g >= 0 on Σ_c a_c g_c = 1: the
    condition holds, any move along it costs more, and a camera whose image does not
    correlate with the model gets 0."""
    from flame_tomography.backend.solver.problem import scale_gains
    for _ in range(20):
        n = int(rng.integers(2, 5))
        pp = rng.uniform(0.1, 10, n)
        yp = pp * rng.uniform(0.2, 5, n)
        a = rng.uniform(0.1, 1, n)
        g = np.asarray(scale_gains(yp, pp, a, [1.0] * n))
        assert abs(np.sum(a * g) - 1) < 1e-12 and (g >= 0).all()

        def cost(gg, pp=pp, yp=yp):
            return float(np.sum(0.5 * gg * gg * pp - gg * yp))
        for _ in range(10):
            d = rng.normal(size=n)
            d -= np.sum(a * d) / np.sum(a * a) * a                    # along the plane
            for eps in (1e-3, -1e-3):
                moved = g + eps * d
                if (moved >= 0).all():
                    assert cost(moved) >= cost(g) - 1e-12 * abs(cost(g))
    g = scale_gains([3.0, -1.0], [2.0, 1.0], [0.5, 0.5], [1.0, 1.0])
    assert g[1] == 0.0 and g[0] == pytest.approx(2.0)
    assert scale_gains([3.0, 1.0], [0.0, 1.0], [0.5, 0.5], [1.2, 1.0]) == [1.2, pytest.approx(0.8)]


def test_relative_strength_is_beta_over_the_level_squared_and_delta_times_the_level(three):
    sc, ops, x, images = three
    dm = median_d(sc, ops, images)
    st = S(iterations=10, beta=0.3, l1=1e-4, potential="huber", delta=0.05)
    rel = reconstruct(sc, images, settings=st, backend="csr", operators=ops, relative=True)
    level = rel.info["relative_settings"]["level"]
    assert 0.05 * x.max() < level < x.max()          # a weighted mean of the emission along the rays
    ab = reconstruct(sc, images, settings=dataclasses.replace(st, beta=0.3 / level ** 2, l1=1e-4 * dm * level,
                                                              delta=0.05 * level),
                     backend="csr", operators=ops)
    np.testing.assert_allclose(rel.volume, ab.volume, rtol=1e-9, atol=1e-12)
    assert rel.settings.beta == pytest.approx(0.3 / level ** 2) and rel.info["relative_settings"]["beta"] == 0.3
    assert rel.settings.delta == pytest.approx(0.05 * level) and rel.info["relative_settings"]["delta"] == 0.05


def test_relative_beta_does_not_grow_with_the_cameras(three):
    """β is a prior on the flame: a camera added adds data, not a penalty in proportion to it
    (the data curvature's median, which the cameras add up to, triples from one camera to three;
    the absolute β follows the level the cameras read, here 0.14 from one camera, 0.11 from three)."""
    sc, ops, x, images = three
    st = S(iterations=1, beta=0.3)
    first = sc.camera_names[:1]
    one = reconstruct(sc, {n: images[n] for n in first}, settings=st, backend="csr", operators=ops, relative=True)
    every = reconstruct(sc, images, settings=st, backend="csr", operators=ops, relative=True)
    more_data = every.info["median_D"] / one.info["median_D"]
    heavier = every.settings.beta / one.settings.beta
    assert more_data > 2.5 and 0.5 < heavier < 2.0 and heavier < 0.7 * more_data, (more_data, heavier)


def test_relative_settings_follow_the_images_units(three):
    """The same images in units 1000× smaller: with β, ν and δ relative the cost is the same up
    to the unit, so the volume comes out 1000× larger, the same shape.  δ held in the volume's
    units instead (its meaning before) is another prior there: the shape changes.  (The noise
    model's weights, which follow the units; these noiseless images get its floor.)"""
    sc, ops, x, images = three
    st = S(iterations=40, beta=0.3, l1=1e-4, potential="huber", delta=0.05, support="none")
    kw = {"backend": "csr", "operators": ops}
    a = reconstruct(sc, images, settings=st, relative=True, **kw)
    scaled = {n: 1e3 * y for n, y in images.items()}
    b = reconstruct(sc, scaled, settings=st, relative=True, **kw)
    # (the lit hull the level is taken over comes from thresholds that move a little with the units)
    assert b.settings.delta == pytest.approx(1e3 * a.settings.delta, rel=5e-3)
    same = np.abs(b.volume - 1e3 * a.volume).max() / b.volume.max()
    fixed = reconstruct(sc, scaled, settings=dataclasses.replace(b.settings, delta=a.settings.delta), **kw)
    other = np.abs(fixed.volume - b.volume).max() / b.volume.max()
    assert same < 0.01 and other > 5 * same, (same, other)


def test_negative_beta_in_scene_file_is_a_scene_error(tmp_path):
    d = three_camera_scene(iterations=5, beta=-1.0)
    with pytest.raises(SceneError, match=r"reconstruction.beta = -1.0: expected a number >= 0"):
        Scene.from_dict(d)
    sc = Scene.from_dict(three_camera_scene())
    with pytest.raises(SceneError, match="reconstruction.beta"):
        reconstruct(sc, {"a": np.ones((20, 20))}, settings=S(beta=-1.0), backend="csr")
    with pytest.raises(SceneError, match="reconstruction.delta"):
        reconstruct(sc, {"a": np.ones((20, 20))}, settings=S(delta=0.0), backend="csr")


@pytest.mark.skipif(not _opencl_ok(), reason="no OpenCL device")
@pytest.mark.parametrize("potential", ["quadratic", "huber", "fair"])
def test_opencl_regularizer_kernels(potential, rng):
    from flame_tomography.backend.model.backends.opencl import context_for
    from flame_tomography.backend.solver import OpenCLArrays
    a = OpenCLArrays(context_for(None)[1])
    x = rng.uniform(0, 1, (5, 7, 6)).astype(np.float32)
    xd = a.put(x)
    np.testing.assert_allclose(a.get(a.reg_grad(xd, 0.3, potential, 0.1)),
                               regularizer_gradient(x.astype(float), 0.3, potential, 0.1), rtol=1e-4, atol=1e-5)
    assert a.reg_value(xd, 0.3, potential, 0.1) == pytest.approx(regularizer_value(x, 0.3, potential, 0.1),
                                                                 rel=1e-6)
    y = rng.uniform(0, 1, (9, 11)).astype(np.float32)
    assert a.dot(a.put(y), a.put(y)) == pytest.approx(float(np.sum(y.astype(float) ** 2)), rel=1e-6)


# -- the cameras as operators -------------------------------------------------------------------

def test_camera_operators_are_adjoint_pairs_with_subsets(rng):
    """Every camera operator the solver uses (matrix-free float64, CSR, each ordered subset,
    and their sum) passes the dot test; a subset's matrix-free forward is its CSR forward
    (the numpy reference honours the cell mask), and the subsets add up to the camera."""
    from flame_tomography.backend.model.operators import Sum, dot_test
    sc = Scene.from_dict(three_camera_scene(shape=(5, 5, 5), pixels=12))
    free = build_operators(sc, ["b"], backend="numpy")["b"]
    csr = build_operators(sc, ["b"], backend="csr", subsets=2)["b"]
    assert dot_test(free, rng) < 1e-12 and dot_test(csr, rng) < 1e-12
    x = rng.random(free.domain_shape)
    parts = []
    for (op_free, s_free), (op_csr, s_csr) in zip(free.ordered_subsets(2), csr.ordered_subsets(2)):
        assert s_free == s_csr > 1
        assert dot_test(op_free, rng) < 1e-12 and dot_test(op_csr, rng) < 1e-12
        np.testing.assert_allclose(op_free.forward(x), op_csr.forward(x), rtol=1e-12, atol=1e-14)
        parts.append(op_free)
    whole = Sum(parts)
    assert dot_test(whole, rng) < 1e-12
    np.testing.assert_allclose(whole.forward(x), free.forward(x), rtol=1e-12)
    full = build_operators(sc, ["b"], backend="csr")["b"]
    np.testing.assert_allclose(csr.matrix.toarray(), full.matrix.toarray(), rtol=1e-12, atol=1e-15)


def test_too_many_subsets_is_a_clear_error():
    sc = Scene.from_dict(three_camera_scene(shape=(4, 4, 4), pixels=8, k=2))
    with pytest.raises(SceneError, match="ordered subset contains no open angular cell"):
        build_operators(sc, ["a"], backend="numpy")["a"].ordered_subsets(9)


@pytest.mark.skipif(not _opencl_ok(), reason="no OpenCL device")
def test_opencl_camera_operator_keeps_device_arrays(rng):
    """With OpenCL the operator takes device arrays and returns device arrays; the array
    back-end passes them through without a copy to the host."""
    from flame_tomography.backend.model.operators import dot_test
    from flame_tomography.backend.solver import OpenCLArrays
    sc = Scene.from_dict(three_camera_scene(shape=(5, 5, 5), pixels=12))
    op = build_operators(sc, ["b"], backend="opencl")["b"]
    assert op.on_device and dot_test(op, rng) < 1e-5
    a = OpenCLArrays(op.queue)
    x = rng.random(op.domain_shape)
    y = a.forward(op, a.put(x))
    assert not isinstance(y, np.ndarray) and y.shape == op.range_shape
    np.testing.assert_allclose(a.get(y), op.forward(x.astype(np.float32)), rtol=1e-6)
    ref = build_operators(sc, ["b"], backend="numpy")["b"]
    np.testing.assert_allclose(a.get(y), ref.forward(x), rtol=2e-4, atol=2e-5 * float(a.get(y).max()))


def test_a_beta_from_an_older_scene_file_is_warned_about(three):
    """β once was relative to the data curvature (10⁻³); read as a prior that is almost none."""
    sc, ops, x, images = three
    with pytest.warns(UserWarning, match=r"reconstruction.beta = 0.001 is a very weak prior .* about 10³ times"):
        result = reconstruct(sc, images, settings=S(iterations=1, beta=1e-3), backend="csr", operators=ops,
                             relative=True)
    assert any("very weak prior" in w for w in result.info["warnings"])
