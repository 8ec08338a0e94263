"""Predicted resolution (backend/design/resolution.py): the impulse-response and noise solves against an
explicit dense inverse, the grouping of points, and the width measurements."""
from __future__ import annotations

import math

import numpy as np
import pytest
from design_scenes import two_cameras

from flame_tomography.backend.design import resolution as design
from flame_tomography.backend.design import widths as profile_widths
from flame_tomography.backend.scene.scene import Scene, SceneError
from flame_tomography.backend.scene.schema import _default
from flame_tomography.backend.solver.regularizer import regularizer_hessian


@pytest.fixture(scope="module")
def tiny():
    """Two cameras at ±30° over a 6³ volume, float64 CSR operators (explicit matrices)."""
    sc = Scene.from_dict(two_cameras(shape=(6, 6, 6), voxel=5.0, pixels=16, k=2))
    return sc, design.design_problem(sc, backend="csr", photons=2000.0, read_noise=2.0)


def _dense(dp):
    """(F, H) as dense matrices on the free voxels, and the free mask."""
    p = dp.problem
    F = 0
    for c in p.cams:
        A = c.op.matrix.toarray()
        F = F + A.T @ (np.asarray(c.w, np.float64).ravel()[:, None] * A)
    L = regularizer_hessian(np.zeros(p.volume_shape), p.settings.beta).toarray()
    free = np.asarray(p.support, bool).ravel()
    return F, F + L, free


def test_weights_and_beta_are_reconstructs(tiny):
    """W is what reconstruct's noise model makes of the background's images at the photon
    level (measurements.prepare with that read noise and photons per unit), β is relative:
    β / level², the prediction's H holds that β (gains known: the solver's units are the
    volume's)."""
    from flame_tomography.backend.measurements.images import prepare
    sc, dp = tiny
    p = dp.problem
    assert sc.reconstruction.beta == _default("reconstruction", "beta")
    assert p.relative_settings["beta"] == sc.reconstruction.beta
    level = p.relative_settings["level"]
    assert level == pytest.approx(p.volume_level()) and level == pytest.approx(dp.level, rel=1e-6)
    assert p.settings.beta == pytest.approx(sc.reconstruction.beta / level ** 2)
    assert dp.hessian().beta == pytest.approx(p.settings.beta)
    d = sc.to_dict()
    for cam in d["camera"]:
        cam["measurement"] = {"read_noise": dp.read_noise[cam["name"]],
                              "photons_per_unit": dp.photons_per_unit[cam["name"]]}
    images = {c.name: np.asarray(c.y) for c in p.cams}
    prepared = prepare(Scene.from_dict(d), images)
    for c in p.cams:
        peak = float(np.max(c.y))
        assert dp.photons_per_unit[c.name] == pytest.approx(2000.0 / peak, rel=1e-6)
        assert dp.read_noise[c.name] == pytest.approx(2.0 / dp.photons_per_unit[c.name])
        np.testing.assert_allclose(np.asarray(c.w), prepared[c.name].weights, rtol=1e-6)


def test_impulse_response_and_noise_match_the_dense_inverse(tiny):
    sc, dp = tiny
    F, H, free = _dense(dp)
    pts = np.array([[2, 3, 3], [4, 1, 2]])
    res = design.predict_resolution(sc, pts, design=dp, tol=1e-11, noise_tol=1e-11, keep_responses=True)
    Hf = H[np.ix_(free, free)]
    for n, p in enumerate(pts):
        j = np.ravel_multi_index(tuple(p), sc.volume.shape)
        expected = np.zeros(F.shape[0])
        expected[free] = np.linalg.solve(Hf, F[free, j])
        got = res.responses[n].ravel()
        # the response kept is the part on the point's footprint: where all of it lies on this grid
        assert np.linalg.norm(got - expected) / np.linalg.norm(expected) < 1e-3
        e = np.zeros(free.sum())
        e[np.flatnonzero(free).tolist().index(j)] = 1.0
        u = np.linalg.solve(Hf, e)
        var = float(u @ F[np.ix_(free, free)] @ u)
        assert res.noise[n] == pytest.approx(math.sqrt(var), rel=1e-3)


def test_conjugate_gradients_against_the_dense_inverse_for_a_sum_of_points(tiny):
    sc, dp = tiny
    F, H, free = _dense(dp)
    rng = np.random.default_rng(3)
    b = np.where(free, rng.standard_normal(free.size), 0.0)
    Hop = design.Hessian(dp.problem)
    x, it, rel = design.conjugate_gradients(Hop, b.reshape(sc.volume.shape), tol=1e-12, max_iter=2000)
    expected = np.zeros(free.size)
    expected[free] = np.linalg.solve(H[np.ix_(free, free)], b[free])
    assert np.linalg.norm(np.ravel(x) - expected) / np.linalg.norm(expected) < 1e-6
    assert rel < 1e-12 and it < 2000


def test_grouping_never_puts_overlapping_footprints_together(rng):
    masks = [rng.random((6, 6, 6)) > 0.9 for _ in range(40)]
    groups = design.group_points(masks)
    assert sorted(i for g in groups for i in g) == list(range(40))
    for g in groups:
        for a in g:
            for b in g:
                assert a == b or not (masks[a] & masks[b]).any()
    # disjoint footprints share one solve: two far-apart boxes and one overlapping the first
    m = [np.zeros((10, 4, 4), bool) for _ in range(3)]
    m[0][:3], m[1][7:], m[2][2:5] = True, True, True
    assert design.group_points(m) == [[0, 1], [2]]


def test_responses_of_a_group_stay_on_their_footprints():
    """The points solved together (a group) do not see each other: each point's response
    is the same solved alone and solved with its group."""
    sc = Scene.from_dict(two_cameras(shape=(14, 14, 14), voxel=3.0, pixels=24, k=2))
    dp = design.design_problem(sc, backend="csr")
    pts = np.array([[7, 2, 7], [7, 11, 7], [3, 2, 10], [7, 7, 7]])
    together = design.predict_resolution(sc, pts, design=dp, tol=1e-8, keep_responses=True)
    assert max(len(g) for g in together.groups) > 1          # something was grouped
    for g in together.groups:
        if len(g) < 2:
            continue
        for n in g:
            alone = design.predict_resolution(sc, pts[n:n + 1], design=dp, tol=1e-8, keep_responses=True)
            r, a = together.responses[n], alone.responses[0]
            assert np.linalg.norm(r - a) / np.linalg.norm(a) < 1e-2       # tails beyond the footprints
            np.testing.assert_allclose(together.fwhm[n], alone.fwhm[0], rtol=1e-2)
            assert together.noise[n] == pytest.approx(alone.noise[0], rel=1e-2)


def test_widths_of_an_analytic_gaussian():
    sigma, step = 1.7, 0.25
    t = np.arange(-40, 41) * step
    fwhm, eq, cut = profile_widths.profile_width(np.exp(-t * t / (2 * sigma ** 2)), step, 40)
    assert not cut
    assert fwhm == pytest.approx(2 * math.sqrt(2 * math.log(2)) * sigma, rel=2e-3)
    assert eq == pytest.approx(math.sqrt(2 * math.pi) * sigma, rel=1e-3)
    # cut by the box on one side: no half-maximum there, so the equivalent width of what is left
    half = np.exp(-t[36:] ** 2 / (2 * sigma ** 2))
    fwhm, eq, cut = profile_widths.profile_width(half, step, 4)
    assert cut and fwhm == eq == pytest.approx(np.sum(half) * step, rel=1e-9)
    # 3-D: an anisotropic Gaussian, along the axes and along a tilted direction (trilinear samples)
    s = np.array([1.5, 2.5, 4.0])                         # voxels
    vs = np.array([2.0, 2.0, 3.0])                        # mm
    g = np.stack(np.meshgrid(*(np.arange(41) - 20.0,) * 3, indexing="ij"), axis=-1)
    vol = np.exp(-0.5 * np.sum((g / s) ** 2, axis=-1))
    k = 2 * math.sqrt(2 * math.log(2))
    widths = profile_widths.axis_profiles(vol, (20, 20, 20), vs)
    for axis in range(3):
        assert widths[axis][0] == pytest.approx(k * s[axis] * vs[axis], rel=0.01)
    d = np.array([math.sin(math.radians(30)), 0.0, -math.cos(math.radians(30))])     # mm direction
    sigma_mm = s * vs
    expected = k / math.sqrt(np.sum((d / sigma_mm) ** 2))
    fw, _, cut = profile_widths.direction_profile(vol, (20, 20, 20), d, vs)
    assert not cut and fw == pytest.approx(expected, rel=0.02)


def test_sample_points_and_their_errors():
    sc = Scene.from_dict(two_cameras(shape=(32, 16, 8)))
    pts = design.sample_points(sc.volume, 27)
    assert pts.shape == (27, 3)
    assert sorted(set(pts[:, 0])) == [8, 16, 24] and sorted(set(pts[:, 1])) == [4, 8, 12]
    assert sorted(set(pts[:, 2])) == [2, 4, 6]
    with pytest.raises(SceneError, match="cube number"):
        design.sample_points(sc.volume, 10)
    with pytest.raises(SceneError, match="outside the volume"):
        design.sample_points(sc.volume, np.array([[0, 0, 8]]))


def test_maps_interpolate_the_sample_points_trilinearly():
    pts = design.sample_points(Scene.from_dict(two_cameras(shape=(9, 9, 9))).volume, 27)
    values = 1.0 + pts @ np.array([0.5, -0.25, 2.0])
    vol = design.interpolate_points(pts, values, (9, 9, 9))
    i = np.array([3, 4, 5])
    assert vol[3, 4, 5] == pytest.approx(1.0 + i @ np.array([0.5, -0.25, 2.0]), rel=1e-6)
    values[0] = np.nan                                   # a point outside the support: its neighbour's value
    assert np.isfinite(design.interpolate_points(pts, values, (9, 9, 9))).all()


def test_progress_steps_and_cancels(tiny):
    from flame_tomography.backend.progress import Cancelled, Progress
    sc, dp = tiny
    seen = []
    prog = Progress(100, "design", enabled=False, callback=lambda done, total, msg: seen.append((done, total)))
    res = design.predict_resolution(sc, 8, design=dp, progress=prog)
    assert seen[-1] == (8 + 2 * len(res.groups),) * 2          # every footprint and solve, then done
    prog = Progress(100, "design", enabled=False)
    prog.cancel()
    with pytest.raises(Cancelled):
        design.predict_resolution(sc, 8, design=dp, progress=prog)


def test_a_camera_behind_the_wall_adds_nothing_to_the_resolution():
    """A window only the left camera looks through: the prediction is the left camera's alone."""
    d = two_cameras(shape=(6, 6, 6), voxel=5.0, pixels=16, k=2)
    left = Scene.from_dict(d).camera("left")
    # a window across the left camera's lines of sight, 100 mm in front of the volume's centre
    toward = np.asarray(left.position) / np.linalg.norm(left.position)
    d["window"] = [{"name": "port", "center": (100.0 * toward).tolist(), "normal": toward.tolist(),
                    "size": [60.0, 60.0]}]
    walled = Scene.from_dict(d)
    cov = design.coverage(walled)
    unwalled = design.coverage(Scene.from_dict(two_cameras(shape=(6, 6, 6), voxel=5.0, pixels=16, k=2)))
    assert (cov.seen["left"] == unwalled.seen["left"]).all() and cov.seen["left"].any()
    assert not cov.seen["right"].any() and unwalled.seen["right"].any()
    alone_d = two_cameras(shape=(6, 6, 6), voxel=5.0, pixels=16, k=2)
    alone_d["camera"] = [c for c in alone_d["camera"] if c["name"] == "left"]
    alone = Scene.from_dict(alone_d)
    pts = np.array([[2, 3, 3], [3, 2, 2]])
    assert design.design_problem(walled, backend="csr").blind == ["right"]
    got = design.predict_resolution(walled, pts, backend="csr", tol=1e-8, noise_tol=1e-8)
    expected = design.predict_resolution(alone, pts, backend="csr", tol=1e-8, noise_tol=1e-8)
    np.testing.assert_allclose(got.fwhm, expected.fwhm, rtol=1e-4)
    np.testing.assert_allclose(got.noise, expected.noise, rtol=1e-4)
    open_scene = design.predict_resolution(Scene.from_dict(two_cameras(shape=(6, 6, 6), voxel=5.0, pixels=16, k=2)),
                                           pts, backend="csr", tol=1e-8)
    assert not np.allclose(open_scene.fwhm, got.fwhm, rtol=1e-2)      # without the wall the right camera counts


def test_tradeoff_moves_along_beta_and_reuses_the_prediction(tiny):
    """The trade-off's rows are predictions with β times each factor: the factor-1 row is the
    prediction's own (taken from it when its points include the centre), a larger β gives a
    wider response and less noise."""
    sc, dp = tiny
    centre = design.centre_point(sc.volume)
    res = design.predict_resolution(sc, np.vstack([centre, [[1, 2, 3]]]), design=dp)
    solved = design.tradeoff(sc, dp, factors=(0.3, 1.0, 3.0))
    reused = design.tradeoff(sc, dp, factors=(0.3, 1.0, 3.0), known=res)
    assert solved.solves == 6 and reused.solves == 4               # a response and a noise solve per factor
    np.testing.assert_allclose(reused.fwhm[1], res.fwhm[0], rtol=1e-12)
    assert reused.noise_relative[1] == pytest.approx(res.noise_relative[0], rel=1e-12)
    np.testing.assert_allclose(solved.fwhm, reused.fwhm, rtol=2e-2)
    np.testing.assert_allclose(solved.noise_relative, reused.noise_relative, rtol=2e-2)
    np.testing.assert_allclose(solved.beta, np.array([0.3, 1.0, 3.0]) * res.beta, rtol=1e-12)
    assert np.all(np.diff(solved.noise_relative) < 0) and np.all(np.diff(solved.peak) < 0)
    assert solved.fwhm[-1, 0] > solved.fwhm[0, 0]


def test_an_edge_preserving_potential_uses_its_curvature_at_the_flame():
    """Huber and fair: H's regularizer is β Σ ψ''(x_a − x_b) of the flame where the response is
    read (the dense Hessian of the potential there), with the problem's absolute δ; on a
    uniform flame every ψ'' is 1 and H is the quadratic one."""
    d = two_cameras(shape=(6, 6, 6), voxel=5.0, pixels=16, k=2)
    sc = Scene.from_dict(d)
    X = np.meshgrid(*[a.centers for a in sc.volume.axes], indexing="ij")
    flame = 0.3 + np.exp(-0.5 * sum(x ** 2 for x in X) / 6.0 ** 2)
    rng = np.random.default_rng(1)
    v = rng.standard_normal(sc.volume.shape)
    for potential in ("huber", "fair"):
        d["reconstruction"]["potential"] = potential
        sc = Scene.from_dict(d)
        dp = design.design_problem(sc, backend="csr", photons=2000.0, background=flame)
        p = dp.problem
        assert p.settings.delta == pytest.approx(sc.reconstruction.delta * p.relative_settings["level"])
        H = dp.hessian()
        F, _, _ = _dense(dp)
        R = regularizer_hessian(flame, p.settings.beta, potential, p.settings.delta).toarray()
        np.testing.assert_allclose(np.ravel(H(v)), (F + R) @ v.ravel(), rtol=1e-9, atol=1e-9 * np.abs(F).max())
        assert 0 < float(np.mean(np.concatenate([np.ravel(c) for _, _, c in H.curvature]))) < 1
        flat = design.Hessian(p, np.full(sc.volume.shape, dp.level))
        assert flat.curvature is None                     # ψ''(0) = 1: the quadratic Hessian


def test_the_prediction_is_reconstructs_response_to_a_small_point():
    """``reconstruct`` with its defaults (relative β, gains estimated, support auto) on the
    noise-free images of the background with and without a small point added: the difference
    is the predicted response (widths within 3 %, the gains' own response aside)."""
    from design_scenes import three_cameras

    from flame_tomography.backend.solver import reconstruct
    sc0 = Scene.from_dict(three_cameras())
    dp = design.design_problem(sc0, backend="csr", photons=5000.0)
    d = sc0.to_dict()
    for cam in d["camera"]:                   # the noise model design_problem assumed, for reconstruct
        cam["measurement"] = {"read_noise": 1e-9, "photons_per_unit": dp.photons_per_unit[cam["name"]]}
    d["reconstruction"] = {"iterations": 1500}
    sc = Scene.from_dict(d)
    ops = {c.name: c.op for c in dp.problem.cams}
    j = design.centre_point(sc.volume)[0]
    eps = 0.02 * dp.level
    point = np.zeros(sc.volume.shape)
    point[tuple(j)] = eps
    y0 = {n: np.asarray(op.forward(dp.background)) for n, op in ops.items()}
    y1 = {n: y0[n] + np.asarray(op.forward(point)) for n, op in ops.items()}
    r0 = reconstruct(sc, y0, backend="csr", operators=ops)
    r1 = reconstruct(sc, y1, backend="csr", operators=ops)
    assert r0.settings.beta == pytest.approx(dp.problem.settings.beta, rel=1e-6)
    measured = (np.asarray(r1.volume, np.float64) - np.asarray(r0.volume, np.float64)) / eps
    res = design.predict_resolution(sc, j[None], design=dp, tol=1e-8, keep_responses=True)
    vs = sc.volume.voxel_size
    got = [w[0] for w in profile_widths.axis_profiles(measured, tuple(j), vs)]
    np.testing.assert_allclose(got, res.fwhm[0], rtol=0.03)
    assert measured[tuple(j)] == pytest.approx(res.peak[0], rel=0.03)


def test_the_solver_scale_is_where_consistent_images_are_fitted():
    """With estimated gains the solver fits images of a volume x by s·x with every gain 1/s
    (s = Σ_c a_c of the scale condition): H holds the problem's β times s², in the volume's
    units."""
    from design_scenes import three_cameras
    sc = Scene.from_dict(three_cameras(voxel=4.0))
    dp = design.design_problem(sc, backend="csr")
    p = dp.problem
    s = design.solver_scale(p)
    assert s == pytest.approx(float(np.sum(p.scale_coefficients))) and abs(s - 1) > 0.01
    P = p.project(p.arrays.put(s * dp.background))
    np.testing.assert_allclose(p.gains(P), 1 / s, rtol=1e-6)
    assert dp.hessian().beta == pytest.approx(p.settings.beta * s ** 2)
    known = design.design_problem(Scene.from_dict(two_cameras()), backend="csr")
    assert design.solver_scale(known.problem) == 1.0                 # gains known: the volume's units
