"""Reconstruction (issue 3): majorizer, FISTA, gains, subsets, weights, bad input, outputs, resume.

Small problems (8³–10³ voxels, 16²–64² pixels) on scipy CSR matrices or the
float64 reference, so the whole file runs in well under a minute on 2 cores.
"""
import argparse
import dataclasses
import functools
import json

import numpy as np
import pytest

import scenes
from flame_tomography.backend.io import write_image
from flame_tomography.backend.measurements import (MeasurementError, MeasurementWarning, bayer_mask,
                                                   load_measurements, prepare)
from flame_tomography.backend.progress import Progress
from flame_tomography.backend.metrics import dice, fwhm
from flame_tomography.backend.outputs import write_reconstruction
from flame_tomography.backend.solver import (REGULARIZER_CURVATURE, build_operators, build_problem,
                                             neighbour_counts, reconstruct, regularizer_bound,
                                             regularizer_gradient, regularizer_hessian, regularizer_value)
from flame_tomography.backend.scene import ReconstructionSettings, Scene, SceneError

# These tests state β and ν as absolute weights of the cost (the API default reads them
# relative to the data curvature, see test_relative_strength_is_beta_times_median_d).
reconstruct = functools.partial(reconstruct, relative=False)
build_problem = functools.partial(build_problem, relative=False)
from flame_tomography.backend.volume import phantom

S = ReconstructionSettings


def three_camera_scene(k=3, pixels=20, shape=(8, 8, 8), voxel=5.0, **recon):
    d = scenes.scene(scenes.single_lens("a", pixels=pixels, pitch=0.1, k=k),
                     scenes.single_lens("b", pixels=pixels, pitch=0.1, k=k, yaw=30),
                     scenes.single_lens("c", pixels=pixels, pitch=0.1, k=k, yaw=-30), shape=shape, voxel=voxel)
    if recon:
        d["reconstruction"] = recon
    return d


@pytest.fixture(scope="module")
def three():
    """Three single-lens cameras (0°, ±30°), CSR operators, the torch phantom and its images."""
    sc = Scene.from_dict(three_camera_scene())
    ops = build_operators(sc, backend="csr")
    x = phantom("torch", sc.volume, 2)
    images = {n: op.forward(x) for n, op in ops.items()}
    return sc, ops, x, images


def median_d(sc, ops, images):
    pb = build_problem(sc, images, settings=S(iterations=1, beta=0.0), backend="csr", operators=ops)
    pb.setup_majorizers()
    return float(np.median(pb.D[0][pb.D[0] > 0]))


# -- the regulariser and the majorizer ---------------------------------------------------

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


def test_data_majorizer_bounds_the_reduced_hessian(rng):
    """D = diag(Σ AᵀWA1) majorizes Σ AᵀW^½ G W^½ A (gains eliminated) and Σ AᵀWA."""
    sc = Scene.from_dict(three_camera_scene(shape=(5, 5, 5), pixels=12))
    ops = build_operators(sc, backend="csr")
    Ms = {n: op.matrix.toarray() for n, op in ops.items()}
    W = {n: (rng.uniform(0, 1, M.shape[0]) * (rng.uniform(size=M.shape[0]) > 0.2)).astype(np.float32)
         .astype(np.float64) for n, M in Ms.items()}     # weights are float32 images
    y = {n: rng.uniform(0, 1, M.shape[0]) for n, M in Ms.items()}
    H_full = sum(M.T @ (W[n][:, None] * M) for n, M in Ms.items())
    H_red = 0
    for i, (n, M) in enumerate(Ms.items()):
        B = np.sqrt(W[n])[:, None] * M
        if i == 0:
            H_red = H_red + B.T @ B
        else:
            u = np.sqrt(W[n]) * y[n]
            G = np.eye(len(u)) - np.outer(u, u) / (u @ u)
            H_red = H_red + B.T @ G @ B
    D = np.diag(H_full @ np.ones(H_full.shape[0]))
    assert np.linalg.eigvalsh(D - H_full).min() >= -1e-12 * D.max()
    assert np.linalg.eigvalsh(H_full - H_red).min() >= -1e-12 * D.max()
    # the solver's D (matrix-free: Aᵀ(W ⊙ A1)) is the same diagonal
    images = {n: y[n].reshape(ops[n].range_shape) for n in Ms}
    weights = {n: W[n].reshape(ops[n].range_shape) for n in Ms}
    pb = build_problem(sc, images, weights, settings=S(iterations=1, beta=0.0), backend="csr", operators=ops)
    pb.setup_majorizers()
    np.testing.assert_allclose(pb.D[0].ravel(), np.diag(D), rtol=1e-10)
    # with the regulariser: D + 36β I majorizes the whole reduced Hessian at any x
    x = rng.uniform(0, 1, sc.volume.shape)
    beta = 0.05 * np.median(np.diag(D))
    Ht = H_red + regularizer_hessian(x, beta, "fair", 0.1).toarray()
    assert np.linalg.eigvalsh(D + 36 * beta * np.eye(len(D)) - Ht).min() >= -1e-12 * D.max()


# -- FISTA ------------------------------------------------------------------------------------

def test_gains_recovered_within_one_percent(three):
    """Camera b records 0.7×, camera c 1.4× what camera a does (plus 0.5% noise): the
    estimated gains γ (A x ≈ γ y) are their inverses, the sensitivities 1/γ = 0.7 and 1.4."""
    sc, ops, x, images = three
    rng = np.random.default_rng(5)
    true = {"a": 1.0, "b": 0.7, "c": 1.4}
    data = {n: true[n] * y * (1 + 0.005 * rng.normal(size=y.shape)) for n, y in images.items()}
    r = reconstruct(sc, data, settings=S(iterations=300, beta=0.0), backend="csr", operators=ops)
    assert r.gains["a"] == 1.0
    for n in ("b", "c"):
        assert 1 / r.gains[n] == pytest.approx(true[n], rel=0.01)
    rep = r.report()
    assert rep["camera_sensitivity"]["b"] == pytest.approx(0.7, rel=0.01)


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
    k = pb.kkt_residual(r.volume.astype(np.float64))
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
    r = reconstruct(sc, {"a": y.reshape(A.image_shape)}, settings=S(iterations=8000, beta=0.0),
                    backend="csr")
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


def test_relative_strength_is_beta_times_median_d(three):
    sc, ops, x, images = three
    dm = median_d(sc, ops, images)
    st = S(iterations=10, beta=2e-3, l1=1e-4, potential="huber", delta=0.05)
    rel = reconstruct(sc, images, settings=st, backend="csr", operators=ops, relative=True)
    ab = reconstruct(sc, images, settings=dataclasses.replace(st, beta=2e-3 * dm, l1=1e-4 * dm), backend="csr",
                     operators=ops)
    np.testing.assert_allclose(rel.volume, ab.volume, rtol=1e-9, atol=1e-12)
    assert rel.settings.beta == pytest.approx(2e-3 * dm) and rel.info["relative_settings"]["beta"] == 2e-3


def test_subset_partition_counts_every_cell_once():
    sc = Scene.from_dict(scenes.scene(scenes.single_lens("a", k=5), shape=(4, 4, 4)))
    A = sc.system_model("a", backend="numpy")
    for n in (1, 2, 3, 7):
        masks = A.subsets(n)
        assert np.array_equal(np.sum(masks, axis=0), np.ones(A.angular_shape, int))
        k = np.arange(25).reshape(5, 5)
        assert all(np.array_equal(np.flatnonzero(m.ravel()), np.flatnonzero(k.ravel() % n == i))
                   for i, m in enumerate(masks))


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


def test_bayer_masks():
    m = {c: bayer_mask((4, 6), c) for c in ("red", "green", "blue")}
    assert m["red"][0, 0] and m["green"][0, 1] and m["green"][1, 0] and m["blue"][1, 1]
    assert np.array_equal(m["red"].astype(int) + m["green"] + m["blue"], np.ones((4, 6), int))
    assert m["green"].sum() == 12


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


# -- bad input ----------------------------------------------------------------------------------

def test_bad_arrays_are_clear_errors(three):
    sc, ops, x, images = three
    good = dict(images)
    with pytest.raises(MeasurementError, match=r"camera 'b'.*12×20.*20 rows × 20 columns"):
        prepare(sc, good | {"b": np.ones((12, 20))})
    with pytest.raises(MeasurementError, match="camera 'c'.*all zero"):
        prepare(sc, good | {"c": np.zeros((20, 20))})
    neg = images["a"].copy()
    neg[3, 4] = -0.5
    with pytest.raises(MeasurementError, match=r"camera 'a'.*1 negative pixel.*\(3, 4\)"):
        prepare(sc, good | {"a": neg})
    assert prepare(sc, good | {"a": neg}, allow_negative=True)["a"].image[3, 4] == -0.5
    with pytest.raises(MeasurementError, match="camera 'a': weight image.*5×5"):
        prepare(sc, good, {"a": np.ones((5, 5))})
    with pytest.raises(MeasurementError, match="negative"):
        prepare(sc, good, {"a": -np.ones((20, 20))})
    with pytest.raises(MeasurementError, match="unknown camera"):
        prepare(sc, good | {"zzz": images["a"]})
    with pytest.raises(MeasurementError, match="no pixel has a positive weight"):
        prepare(sc, good, {"a": np.zeros((20, 20))})


def test_nan_pixels_warn_and_get_zero_weight(three):
    sc, ops, x, images = three
    bad = images["b"].copy()
    bad[2, 3] = np.nan
    bad[5, 5] = np.inf
    with pytest.warns(MeasurementWarning, match=r"camera 'b'.*2 NaN/inf pixel.*weight 0"):
        m = prepare(sc, images | {"b": bad})
    assert m["b"].weights[2, 3] == 0 and m["b"].weights[5, 5] == 0 and np.isfinite(m["b"].image).all()
    with pytest.warns(MeasurementWarning):
        r = reconstruct(sc, images | {"b": bad}, settings=S(iterations=3), backend="csr", operators=ops)
    assert np.isfinite(r.volume).all()


def test_negative_beta_in_scene_file_is_a_scene_error(tmp_path):
    d = three_camera_scene(iterations=5, beta=-1.0)
    with pytest.raises(SceneError, match=r"reconstruction.beta = -1.0: expected a number >= 0"):
        Scene.from_dict(d)
    sc = Scene.from_dict(three_camera_scene())
    with pytest.raises(SceneError, match="reconstruction.beta"):
        reconstruct(sc, {"a": np.ones((20, 20))}, settings=S(beta=-1.0), backend="csr")
    with pytest.raises(SceneError, match="reconstruction.delta"):
        reconstruct(sc, {"a": np.ones((20, 20))}, settings=S(delta=0.0), backend="csr")


# -- files and the command line ------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene_files(tmp_path_factory, three):
    """A scene file and a folder of images as ``simulate`` writes them (.exr + .png preview)."""
    sc, ops, x, images = three
    root = tmp_path_factory.mktemp("recon")
    d = three_camera_scene(iterations=8, beta=1e-6)
    (root / "scene.toml").write_text(Scene.from_dict(d).to_toml())
    for n, y in images.items():
        write_image(root / "images" / f"{n}.exr", y)
        write_image(root / "images" / f"{n}.png", y)
    return root


def _cli(*argv):
    from flame_tomography.backend import recon_cli
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command", required=True)
    recon_cli.add_commands(sub)
    args = p.parse_args([str(a) for a in argv])
    return args.func(args)


def test_load_measurements_prefers_exr_and_checks_files(scene_files, three, tmp_path):
    sc = Scene.load(scene_files / "scene.toml")
    m = load_measurements(sc, scene_files / "images")
    assert m["a"].image_source.endswith("a.exr")
    np.testing.assert_allclose(m["b"].image, three[3]["b"].astype(np.float32), rtol=1e-6)
    partial = tmp_path / "partial"
    write_image(partial / "a.exr", three[3]["a"])
    with pytest.raises(MeasurementError, match=r"(?s)camera 'b': no image.*b\.exr.*camera 'c'"):
        load_measurements(sc, partial)
    write_image(partial / "b.tif", np.ones((7, 7)))
    write_image(partial / "c.exr", three[3]["c"])
    with pytest.raises(MeasurementError, match=r"camera 'b'.*b\.tif is 7×7"):
        load_measurements(sc, partial)
    # [camera.measurement] with weights (PNG mask, scaled to 0/1) and a Bayer channel
    d = sc.to_dict()
    mask = np.ones((20, 20))
    mask[:4] = 0
    write_image(tmp_path / "mask.png", mask)
    for c in d["camera"]:
        c["measurement"] = {"image": str(scene_files / "images" / f"{c['name']}.exr")}
    d["camera"][0]["measurement"] |= {"weights": "mask.png", "bayer": "green"}
    sc2 = Scene.from_dict(d, base_dir=tmp_path)
    m2 = load_measurements(sc2)
    assert set(np.unique(m2["a"].weights)) == {0.0, 1.0}
    assert m2["a"].weights[:4].sum() == 0 and m2["a"].weights[10, 10] == 0 and m2["a"].weights[10, 11] == 1
    d["camera"][1]["measurement"] = {"image": "nowhere.exr"}
    with pytest.raises(MeasurementError, match="camera 'b'.*nowhere.exr.*does not exist"):
        load_measurements(Scene.from_dict(d, base_dir=tmp_path))


def test_cli_reconstruct_outputs_resume_and_keeps_other_files(scene_files, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / "sub").mkdir()
    (out / "sub" / "keep.npy").write_bytes(b"x")
    scene = scene_files / "scene.toml"
    # bad input first: nothing in the folder changes
    bad = tmp_path / "bad"
    for n in "abc":
        write_image(bad / f"{n}.exr", np.zeros((20, 20)))
    before = sorted(p.name for p in out.rglob("*"))
    assert _cli("reconstruct", scene, "--images", bad, "--out", out, "--backend", "csr", "--quiet") == 2
    assert "all zero" in capsys.readouterr().err
    assert sorted(p.name for p in out.rglob("*")) == before
    # an interrupted-and-resumed run ends where an uninterrupted one does
    common = ("--images", scene_files / "images", "--backend", "csr", "--quiet", "--absolute")
    assert _cli("reconstruct", scene, "--out", out, "--iterations", 5, "--checkpoint-every", 5, *common) == 0
    assert _cli("reconstruct", scene, "--out", out, "--iterations", 8, "--resume", *common) == 0
    ref = tmp_path / "ref"
    assert _cli("reconstruct", scene, "--out", ref, *common) == 0
    a, b = np.load(out / "recon.npy"), np.load(ref / "recon.npy")
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7 * b.max())
    assert (out / "notes.txt").read_text() == "mine" and (out / "sub" / "keep.npy").read_bytes() == b"x"
    rep = json.loads((out / "report.json").read_text())
    assert rep["iterations_done"] == 8 and len(rep["cost"]) == 8 and len(rep["iteration_times_s"]) == 8
    assert rep["gains"]["a"] == 1.0 and rep["settings"]["beta"] == 1e-6 and "restarts" in rep
    for f in ("recon.npy", "report.json", "cost.png", "mip.png", "checkpoint.npz"):
        assert (out / f).is_file(), f
    assert not [p for p in out.iterdir() if p.name.startswith(".")]      # no temporary files left
    if rep["vdb_note"] is None:
        from flame_tomography.backend.io import read_vdb
        vol, vs, center = read_vdb(out / "recon.vdb", "emission")
        np.testing.assert_allclose(vs, [5.0] * 3)
        np.testing.assert_allclose(center, [0, 0, 0], atol=1e-9)
        nz = np.argwhere(a > 0)
        assert vol.shape == tuple(nz.max(0) - nz.min(0) + 1)
    else:
        assert "no recon.vdb written" in rep["vdb_note"]
    # --resume with a missing checkpoint is a clear error
    assert _cli("reconstruct", scene, "--out", tmp_path / "empty", "--resume", *common) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_write_reconstruction_without_openvdb(three, tmp_path, monkeypatch):
    sc, ops, x, images = three
    r = reconstruct(sc, images, settings=S(iterations=2), backend="csr", operators=ops)
    import flame_tomography.backend.io as io
    monkeypatch.setattr(io, "openvdb_module", lambda: None)
    w = write_reconstruction(sc, r, tmp_path)
    assert "recon.vdb" not in w["files"] and "openvdb" in w["vdb_note"] and not (tmp_path / "recon.vdb").exists()
    assert np.array_equal(np.load(tmp_path / "recon.npy"), r.volume)


# -- device arrays ---------------------------------------------------------------------------------

def _opencl_ok():
    try:
        from flame_tomography.backend.opencl_model import choose_device
        choose_device(None)
        return True
    except Exception:
        return False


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


@pytest.mark.skipif(not _opencl_ok(), reason="no OpenCL device")
@pytest.mark.parametrize("potential", ["quadratic", "huber", "fair"])
def test_opencl_regularizer_kernels(potential, rng):
    from flame_tomography.backend.opencl_model import context_for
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


# -- quality measures ---------------------------------------------------------------------------------

def test_quality_measures():
    t = np.zeros((10, 10, 10))
    t[3:7, 3:7, 3:7] = 1
    assert dice(t, t) == 1.0
    s = np.roll(t, 2, axis=0)
    assert dice(s, t) == pytest.approx(0.5)
    p = np.exp(-0.5 * ((np.arange(41) - 20) / 3.0) ** 2)
    assert fwhm(p, 0.5) == pytest.approx(2.3548 * 3.0 * 0.5, rel=0.01)


@pytest.mark.slow
def test_demo_quality(tmp_path):
    """The demo (bundled three-camera scene, 64³ phantom, Poisson noise, 100 iterations).
    Measured Dice 0.68: below the paper's goal of 0.8 at this scale (docs/reconstruction.md §9)."""
    from flame_tomography.backend.recon_cli import run_demo
    rep = run_demo(tmp_path, quiet=True)
    q = rep["quality"]
    assert q["dice_40"] >= 0.6 and q["correlation"] >= 0.75 and q["relative_l2"] <= 0.7, q
    for f in ("recon.npy", "report.json", "mip.png", "cost.png", "quality.json", "images/plenoptic.exr"):
        assert (tmp_path / f).is_file()
