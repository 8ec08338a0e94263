"""The camera model: adjointness, OpenCL vs float64 reference, absolute scale,
rotation properties, analytic cases."""
import numpy as np
import pytest
import scenes

from flame_tomography.backend import Scene
from flame_tomography.backend.model.backends.reference import resample_adjoint, resample_forward
from flame_tomography.backend.model.rotation import Resampling, look_at_rotation

CASES = [
    ("single", "pillbox", 0.0), ("single", "dirac", 17.0), ("single", "pillbox", -33.0),
    ("single", "dirac", 95.0), ("single", "pillbox", 180.0),
    ("plen", "pillbox", 0.0), ("plen", "dirac", 12.0), ("plen", "pillbox", -40.0),
]


def build(kind, basis, yaw, k=4, **kw):
    if kind == "single":
        cam = scenes.single_lens(basis=basis, yaw=yaw, k=k, pixels=kw.pop("pixels", 40), **kw)
    else:
        cam = scenes.plenoptic(basis=basis, yaw=yaw, k=k, pixels=kw.pop("pixels", 48), **kw)
    return Scene.from_dict(scenes.scene(cam, shape=(10, 11, 9), voxel=5.0))


def rel_adjoint_error(A, x, y):
    Ax, Aty = A.forward(x).astype(np.float64), A.adjoint(y).astype(np.float64)
    lhs, rhs = np.vdot(Ax, y), np.vdot(x, Aty)
    return abs(lhs - rhs) / max(abs(lhs), abs(rhs))


@pytest.mark.parametrize("kind,basis,yaw", CASES)
def test_adjoint_opencl_and_reference(kind, basis, yaw, rng):
    sc = build(kind, basis, yaw)
    name = sc.camera_names[0]
    for backend, tol in (("opencl", 1e-5), ("numpy", 1e-12)):
        A = sc.system_model(name, backend=backend)
        x = rng.random(A.volume_shape).astype(A.dtype)
        y = rng.random(A.image_shape).astype(A.dtype)
        assert rel_adjoint_error(A, x, y) < tol, backend


@pytest.mark.parametrize("kind,basis,yaw", CASES)
def test_opencl_matches_reference(kind, basis, yaw, rng):
    sc = build(kind, basis, yaw)
    name = sc.camera_names[0]
    A, R = sc.system_model(name), sc.system_model(name, backend="numpy")
    x = rng.random(A.volume_shape)
    y = rng.random(A.image_shape)
    fa, fr = A.forward(x.astype(np.float32)), R.forward(x)
    ba, br = A.adjoint(y.astype(np.float32)), R.adjoint(y)
    assert np.linalg.norm(fa - fr) / np.linalg.norm(fr) < 1e-5
    assert np.linalg.norm(ba - br) / np.linalg.norm(br) < 1e-5


def test_random_poses_adjoint(rng):
    """Random look-at poses (yaw, pitch, off-centre targets) and up vectors."""
    for _ in range(4):
        yaw, pitch = rng.uniform(-180, 180), rng.uniform(-60, 60)
        target = rng.uniform(-5, 5, 3)
        cam = scenes.single_lens(yaw=yaw, pitch_deg=pitch, k=3, pixels=32, target=tuple(target))
        cam["up"] = list(rng.normal(size=3))
        sc = Scene.from_dict(scenes.scene(cam, shape=(8, 9, 10), voxel=5.0))
        A = sc.system_model("cam")
        x = rng.random(A.volume_shape).astype(np.float32)
        y = rng.random(A.image_shape).astype(np.float32)
        assert rel_adjoint_error(A, x, y) < 1e-5


@pytest.mark.parametrize("backend", ["opencl", "numpy"])
def test_subsets_count_every_cell_once(backend, rng):
    for kind in ("single", "plen"):
        sc = build(kind, "pillbox", 20.0, k=4)
        A = sc.system_model(sc.camera_names[0], backend=backend)
        x = rng.random(A.volume_shape).astype(A.dtype)
        y = rng.random(A.image_shape).astype(A.dtype)
        full = A.forward(x)
        for n in (2, 3, 5):
            masks = A.subsets(n)
            assert np.array_equal(np.sum(masks, axis=0), np.ones(A.angular_shape))
            parts = sum(A.forward(x, cells=m).astype(np.float64) for m in masks)
            assert np.allclose(parts, full, rtol=1e-5, atol=1e-6 * full.max())
            # each subset operator is still the adjoint of its own back-projection
            m = masks[0]
            lhs = np.vdot(A.forward(x, cells=m).astype(np.float64), y)
            rhs = np.vdot(x, A.adjoint(y, cells=m).astype(np.float64))
            assert abs(lhs - rhs) / abs(lhs) < 1e-5


# -- absolute scale -------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["single", "plen"])
def test_image_sum_independent_of_discretization(kind):
    sums = {}
    for basis in ("pillbox", "dirac"):
        for k in (4, 8, 16, 32):
            if kind == "plen" and k == 32:
                continue
            sc = build(kind, basis, 10.0, k=k)
            x = np.ones(sc.volume.shape, np.float32)
            sums[basis, k] = float(sc.system_model(sc.camera_names[0]).forward(x).sum())
    vals = np.array(list(sums.values()))
    assert vals.max() / vals.min() - 1 < 0.01, sums


def test_uniform_slab_in_focus_matches_irradiance_formula():
    """A uniform emitting slab imaged in focus: y = ε·T·Δp²·πR²/D² (EXAMPLES.md)."""
    cam = scenes.single_lens(pixels=16, pitch=0.01, k=16)
    d = scenes.scene(cam, shape=(40, 40, 1), voxel=2.0)
    sc = Scene.from_dict(d)
    A = sc.system_model("cam")
    eps = 3.0
    y = A.forward(np.full(A.volume_shape, eps, np.float32))
    expected = eps * 2.0 * 0.01 ** 2 * np.pi * 5.0 ** 2 / 31.3 ** 2
    assert abs(y[8, 8] / expected - 1) < 2e-3


def test_lenslets_of_each_focal_length_pass_the_same_power():
    sums = []
    for f in (2.8, 3.0, 3.2):
        cam = scenes.plenoptic(pixels=96, pitch=0.02, k=4, pattern="rect", focal_lengths=(f,))
        sc = Scene.from_dict(scenes.scene(cam, shape=(6, 6, 6), voxel=2.0))
        A = sc.system_model("plen")
        sums.append(float(A.forward(np.ones(A.volume_shape, np.float32)).sum()))
    assert max(sums) / min(sums) - 1 < 2e-3, sums


def test_array_plane_covers_lenslets_beyond_the_sensor():
    sc = build("plen", "pillbox", 0.0, pixels=48)
    A = sc.system_model("plen", backend="numpy")
    half = 48 * 0.02 / 2
    centres = np.array([l.center for l in A.plan.lenslets])
    assert np.abs(centres).max() > half          # lenslets centred off the sensor still image onto it
    gs, gt = A.plan.array_grids
    assert gs.hi > half and gt.hi > half


# -- rotation -------------------------------------------------------------------------

def _blob(shape, center_vox, sigma):
    idx = np.indices(shape).astype(float)
    r2 = sum((idx[a] - center_vox[a]) ** 2 for a in range(3))
    return np.exp(-r2 / (2 * sigma ** 2))


@pytest.mark.parametrize("yaw,pitch", [(0.0, 0.0), (90.0, 0.0), (1e-7, 0.0), (30.0, 0.0), (-44.0, 20.0),
                                       (137.0, -35.0), (180.0, 0.0)])
def test_rotation_mass_rigid_no_nan(yaw, pitch):
    shape, vs = (16, 14, 12), (1.0, 1.2, 0.9)
    R = look_at_rotation(scenes.pose(500.0, yaw, pitch), (0, 0, 0), (0, 1, 0))
    rs = Resampling.build(R, shape, vs)
    p0 = np.array([3.0, -2.0, 1.5])                                 # mm from the centre
    cv = p0 / np.array(vs) + (np.array(shape) - 1) / 2
    x = _blob(shape, cv, 1.2)
    xr = resample_forward(rs, x)
    assert np.all(np.isfinite(xr))
    mass = x.sum() * np.prod(vs)
    mass_r = xr.sum() * np.prod([g.pitch for g in rs.out_grid])
    assert abs(mass_r / mass - 1) < 1e-10
    grids = np.meshgrid(*[g.centers for g in rs.out_grid], indexing="ij")
    centroid = np.array([(g * xr).sum() / xr.sum() for g in grids])
    assert np.linalg.norm(centroid - R.T @ p0) < 0.05                 # mm


def test_quarter_turn_is_the_exact_permutation():
    shape, vs = (5, 6, 7), (1.0, 2.0, 3.0)
    R = look_at_rotation((400.0, 0, 0), (0, 0, 0), (0, 1, 0))       # looking along -x
    rs = Resampling.build(R, shape, vs)
    assert rs.is_permutation
    x = np.random.default_rng(0).random(shape)
    xr = resample_forward(rs, x)
    # independent check: camera-frame voxel q sits at world R q; look up that world voxel
    qs = np.meshgrid(*[g.centers for g in rs.out_grid], indexing="ij")
    q = np.stack(qs, -1)
    p = q @ R.T
    idx = np.rint(p / np.array(vs) + (np.array(shape) - 1) / 2).astype(int)
    assert np.array_equal(xr, x[idx[..., 0], idx[..., 1], idx[..., 2]])


def test_rotation_adjoint_and_round_trip(rng):
    shape, vs = (20, 20, 20), (1.0, 1.0, 1.0)
    R = look_at_rotation(scenes.pose(500.0, 30.0, 10.0), (0, 0, 0), (0, 1, 0))
    rs = Resampling.build(R, shape, vs)
    x = rng.random(shape)
    v = rng.random(tuple(g.n for g in rs.out_grid))
    lhs, rhs = np.vdot(resample_forward(rs, x), v), np.vdot(x, resample_adjoint(rs, v))
    assert abs(lhs - rhs) / abs(lhs) < 1e-12
    smooth = _blob(shape, (9.5, 9.0, 10.0), 3.0)
    ratio = np.prod([g.pitch for g in rs.out_grid]) / np.prod(vs)
    back = ratio * resample_adjoint(rs, resample_forward(rs, smooth))   # L2 projection back
    # two box-overlap projections per shear blur by about a voxel: 4.2% measured at σ = 3 voxels
    assert np.linalg.norm(back - smooth) / np.linalg.norm(smooth) < 0.05


def test_to_sparse_matches_operator(rng):
    for kind in ("single", "plen"):
        sc = build(kind, "pillbox", 25.0, k=2, pixels=24)
        A = sc.system_model(sc.camera_names[0], backend="numpy")
        M = A.to_sparse()
        x = rng.random(A.volume_shape)
        assert np.allclose(M @ x.ravel(), A.forward(x).ravel(), rtol=1e-10, atol=1e-14)


def test_bands_hold_every_nonzero_entry(rng):
    """The OpenCL tables (bands) reproduce the dense footprint exactly, both directions,
    for random magnifications (inverted too), offsets, widths and grids."""
    from flame_tomography.backend.model.lightfield import Grid1D
    from flame_tomography.backend.model.transport import Transport1D
    for _ in range(30):
        src = Grid1D(int(rng.integers(5, 40)), float(rng.uniform(0.01, 2.0)), float(rng.uniform(-1, 1)))
        dst = Grid1D(int(rng.integers(5, 60)), float(rng.uniform(0.01, 0.5)), float(rng.uniform(-1, 1)))
        tr = Transport1D(src, dst, float(rng.choice([-1, 1]) * rng.uniform(0.01, 3.0)),
                         rng.uniform(-0.5, 0.5, 3), float(rng.choice([0.0, rng.uniform(0, 1.0)])), 1.3, 0.7)
        dense = tr.matrices()
        for transpose in (False, True):
            start, C = tr.band(tr.taps(transpose), transpose)
            rebuilt = np.zeros_like(dense if not transpose else np.swapaxes(dense, 1, 2))
            k, r, t = np.indices(C.shape)
            np.add.at(rebuilt, (k, r, start[k, r] + t), C)
            ref = dense if not transpose else np.swapaxes(dense, 1, 2)
            assert np.allclose(rebuilt, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_linear_operator_view(rng):
    sc = build("single", "pillbox", 15.0, k=2, pixels=24)
    A = sc.system_model("cam")
    L = A.as_linear_operator()
    x = rng.random(A.volume_shape).astype(np.float32)
    y = rng.random(A.image_shape).astype(np.float32)
    assert L.shape == A.shape == (24 * 24, int(np.prod(A.volume_shape)))
    assert np.allclose(L @ x.ravel(), A.forward(x).ravel())
    assert np.allclose(L.T @ y.ravel(), A.adjoint(y).ravel())
