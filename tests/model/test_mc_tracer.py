"""Checks of the independent Monte Carlo tracer itself (analytic cases and
self-consistency), so that it can serve as the reference for the model."""
from __future__ import annotations

import math

import mc_study  # noqa: E402
import numpy as np
import pytest

from flame_tomography.oracles import mc_tracer as mc


def _single_lens(f=30.0, R=5.0, D=None, d_o=300.0, pixels=(16, 12), pitch=0.02, position=None,
                 look_at=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), name="c"):
    D = 1.0 / (1.0 / f - 1.0 / d_o) if D is None else D
    return {"name": name, "kind": "single_lens",
            "position": list(position if position is not None else (0.0, 0.0, d_o)),
            "look_at": list(look_at), "up": list(up), "lens": {"focal_length": f, "radius": R},
            "detector": {"pixels": list(pixels), "pitch": pitch, "distance": D}}


# --------------------------------------------------------------------------
# camera frame
# --------------------------------------------------------------------------

def test_camera_frame_follows_the_readme():
    # Blender convention: a camera on +z looking at the origin with up +y has the world frame.
    pos, R = mc.camera_frame({"position": [0, 0, 5], "look_at": [0, 0, 0], "up": [0, 1, 0]})
    np.testing.assert_allclose(R, np.eye(3), atol=1e-15)
    # A camera on +x looking at the origin, up +z: forward -x, right = forward × up = +y.
    pos, R = mc.camera_frame({"position": [7, 0, 0], "look_at": [0, 0, 0], "up": [0, 0, 3]})
    np.testing.assert_allclose(R[:, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(R[:, 1], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-15)
    # Non-orthogonal up is orthogonalized; the frame is a proper rotation.
    pos, R = mc.camera_frame({"position": [1, 2, 3], "look_at": [-1, 0.5, 0], "up": [0.3, 0.2, 1]})
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0)


# --------------------------------------------------------------------------
# line integrals
# --------------------------------------------------------------------------

def _dense_line_integral(o, d, x, vs, lo, lam0, lam1, n=400_000):
    lam = lam0 + (np.arange(n) + 0.5) * (lam1 - lam0) / n
    p = o[None, :] + lam[:, None] * d[None, :]
    i = np.floor((p - lo) / vs).astype(int)
    ok = np.all((i >= 0) & (i < np.array(x.shape)), axis=1)
    return x[i[ok, 0], i[ok, 1], i[ok, 2]].sum() * (lam1 - lam0) / n * np.linalg.norm(d)


def test_line_integrals_match_dense_sampling():
    rng = np.random.default_rng(3)
    x = rng.random((5, 6, 7))
    vs = np.array([0.7, 0.5, 0.4])
    lo = np.array([-1.0, 0.2, -1.5])
    n = 12
    o = lo + rng.random((n, 3)) * np.array(x.shape) * vs
    d = rng.normal(size=(n, 3))
    d[0] = [0.0, 0.0, 1.3]      # parallel to two families of planes
    d[1] = [0.0, 0.7, -0.2]     # parallel to one family
    got = mc.line_integrals(o, d, x, vs, lo)
    for k in range(n):
        ref = _dense_line_integral(o[k], d[k], x, vs, lo, -40.0, 40.0)
        assert got[k] == pytest.approx(ref, rel=2e-4, abs=1e-9), k
    # a finite upper limit cuts the ray at λ = 0 (the origin)
    got_half = mc.line_integrals(o, d, x, vs, lo, lam_max=0.0)
    for k in range(n):
        ref = _dense_line_integral(o[k], d[k], x, vs, lo, -40.0, 0.0)
        assert got_half[k] == pytest.approx(ref, rel=2e-4, abs=1e-9), k
    # a ray missing the box gives zero
    miss = mc.line_integrals(lo[None] - 1.0, np.array([[1.0, 0.0, 0.0]]), x, vs, lo)
    assert miss[0] == 0.0


def test_line_integral_of_uniform_box_is_chord_length():
    x = np.full((3, 4, 5), 2.5)
    vs = np.array([1.0, 1.0, 1.0])
    lo = np.array([0.0, 0.0, 0.0])
    # straight through along z at an interior point: chord = 5
    got = mc.line_integrals([[1.3, 2.7, -10.0]], [[0.0, 0.0, 2.0]], x, vs, lo)
    assert got[0] == pytest.approx(2.5 * 5.0, rel=1e-13)
    # diagonal in the x-z plane through the corner (0, y, 0) to (3, y, 3): chord 3√2
    got = mc.line_integrals([[0.0, 1.5, 0.0]], [[1.0, 0.0, 1.0]], x, vs, lo)
    assert got[0] == pytest.approx(2.5 * 3.0 * math.sqrt(2.0), rel=1e-12)


# --------------------------------------------------------------------------
# analytic: uniform slab through a single lens
# --------------------------------------------------------------------------

def _slab_expected(eps, T, cam):
    """ε T A πR²/D² times the mean path-length factor E[sqrt(1 + u² + v²)] to second order."""
    f = cam["lens"]["focal_length"]
    R = cam["lens"]["radius"]
    D = cam["detector"]["distance"]
    cols, rows = cam["detector"]["pixels"]
    p = cam["detector"]["pitch"]
    s = ((cols - 1) / 2.0 - np.arange(cols)) * p      # upright image: columns along -s,
    t = (np.arange(rows) - (rows - 1) / 2.0) * p      # rows along +t
    S, Tt = np.meshgrid(s, t)
    # scene-side slope u = s_d/D + s_L (1/f - 1/D): E|u|² over pixel and lens disk
    m2 = (S ** 2 + Tt ** 2 + 2 * p * p / 12.0) / D ** 2 + (R ** 2 / 2.0) * (1.0 / f - 1.0 / D) ** 2
    return eps * T * p * p * math.pi * R * R / D ** 2 * (1.0 + m2 / 2.0)


@pytest.mark.parametrize("defocus", [False, True])
def test_uniform_slab_single_lens_matches_analytic_irradiance(defocus):
    eps, T = 0.7, 4.0
    cam = _single_lens(D=31.0 if defocus else None)
    scene = {"volume": {"shape": [6, 6, 4], "voxel_size": [10.0, 10.0, T / 4], "center": [0.0, 0.0, 1.0]},
             "camera": [cam]}
    vol = np.full((6, 6, 4), eps)
    y, se = mc.render(scene, "c", vol, 64, seed=1)
    exp = _slab_expected(eps, T, cam)
    # small-angle formula is accurate to ~1e-4 here; the second-order term makes it exact to 1e-8
    small_angle = eps * T * cam["detector"]["pitch"] ** 2 * math.pi * 25.0 / cam["detector"]["distance"] ** 2
    np.testing.assert_allclose(y, small_angle, rtol=1e-3)
    z = (y - exp) / se
    assert np.mean(z ** 2) < 2.0, np.mean(z ** 2)
    assert np.max(np.abs(z)) < 8.0
    np.testing.assert_allclose(y, exp, rtol=3e-5)


def test_tilted_slab_path_length():
    """A slab seen at 25° gains |d|/|d·n| ≈ 1/cos(25°) more radiance along each pixel's chief ray."""
    eps, T, th = 1.0, 3.0, math.radians(25.0)
    d_o = 300.0
    cam = _single_lens(position=(0.0, -d_o * math.sin(th), d_o * math.cos(th)), up=(0.0, 1.0, 0.0))
    scene = {"volume": {"shape": [4, 4, 3], "voxel_size": [30.0, 30.0, T / 3], "center": [0.0, 0.0, 0.0]},
             "camera": [cam]}
    y, se = mc.render(scene, "c", np.full((4, 4, 3), eps), 128, seed=2)
    D = cam["detector"]["distance"]
    cols, rows = cam["detector"]["pixels"]
    p = cam["detector"]["pitch"]
    _, Rot = mc.camera_frame(cam)
    n_cam = Rot.T @ np.array([0.0, 0.0, 1.0])  # slab normal in the camera frame
    s = ((cols - 1) / 2.0 - np.arange(cols)) * p      # upright image: columns along -s,
    t = (np.arange(rows) - (rows - 1) / 2.0) * p      # rows along +t
    S, Tt = np.meshgrid(s, t)
    # scene-side slope u = s_d/D + s_L (1/f - 1/D): average the path factor |d|/|d·n| over the
    # lens disk by quadrature (Gauss-Legendre in r², uniform in angle); the pixel width only
    # enters at second order in p/D (~4e-7).
    g, w = np.polynomial.legendre.leggauss(8)
    rho = R_lens = cam["lens"]["radius"]
    rr = rho * np.sqrt((g + 1) / 2)
    phi = 2 * np.pi * (np.arange(16) + 0.5) / 16
    sL = (rr[:, None] * np.cos(phi)[None, :]).ravel()
    tL = (rr[:, None] * np.sin(phi)[None, :]).ravel()
    wq = np.repeat(w / 2, 16) / 16
    c = 1.0 / cam["lens"]["focal_length"] - 1.0 / D
    d = np.stack([S[..., None] / D + sL * c, Tt[..., None] / D + tL * c,
                  np.ones(S.shape + sL.shape)], axis=-1)
    factor = (np.linalg.norm(d, axis=-1) / np.abs(d @ n_cam)) @ wq
    assert np.ptp(factor) / factor.mean() > 1e-3  # the tilt is visible across the detector
    expected = eps * T * factor * p * p * math.pi * R_lens ** 2 / D ** 2
    # per-sample path lengths vary to first order (tanθ · R/d_o ≈ 1 %), hence the MC noise
    z = (y - expected) / se
    assert np.mean(z ** 2) < 2.0, np.mean(z ** 2)
    np.testing.assert_allclose(y, expected, rtol=6 * np.max(se / y))
    assert np.max(se / y) < 3e-4


# --------------------------------------------------------------------------
# orientation: the image is upright (docs/model.md "Images")
# --------------------------------------------------------------------------

def _centroid(y):
    r, c = np.indices(y.shape)
    return float((r * y).sum() / y.sum()), float((c * y).sum() / y.sum())


def test_image_is_upright():
    """The lens inverts the scene onto the detector and the image array turns it back:
    what lies to the camera's right is right of the centre column, what lies up is above
    the centre row (row 0 the top), as a camera file or a Blender render shows it."""
    cam = _single_lens(pixels=(32, 32), pitch=0.02)
    scene = {"volume": {"shape": [21, 21, 3], "voxel_size": [0.3, 0.3, 0.3], "center": [0.0, 0.0, 0.0]},
             "camera": [cam]}
    m = cam["detector"]["distance"] / 300.0
    p = cam["detector"]["pitch"]
    mid = (32 - 1) / 2.0
    right = np.zeros((21, 21, 3))
    right[16, 10, 1] = 1.0   # 6 voxels = 1.8 mm to camera right (+x_c = +x) of the axis
    up = np.zeros((21, 21, 3))
    up[10, 17, 1] = 1.0      # 7 voxels = 2.1 mm camera up (+y_c = +y)
    r1, c1 = _centroid(mc.render(scene, "c", right, 256, seed=0)[0])
    r2, c2 = _centroid(mc.render(scene, "c", up, 256, seed=0)[0])
    # right in the scene -> right of the centre column
    assert r1 == pytest.approx(mid, abs=0.05)
    assert c1 - mid == pytest.approx(1.8 * m / p, rel=0.02)
    # up in the scene -> above the centre row (smaller row index)
    assert c2 == pytest.approx(mid, abs=0.05)
    assert mid - r2 == pytest.approx(2.1 * m / p, rel=0.02)


# --------------------------------------------------------------------------
# stderr honesty and forward/backward agreement
# --------------------------------------------------------------------------

def test_stderr_is_honest():
    scene = mc_study.single_lens_scene(pose="oblique", shape=(12, 12, 12), voxel=0.8, pixels=40)
    x = mc_study.blob_volume((12, 12, 12), seed=4)
    y1, se1 = mc.render(scene, "cam", x, 16, seed=10)
    y2, se2 = mc.render(scene, "cam", x, 16, seed=11)
    lit = (se1 > 0) & (se2 > 0)
    assert lit.sum() > 500
    ratio = np.sum((y1 - y2)[lit] ** 2) / np.sum((se1 ** 2 + se2 ** 2)[lit])
    assert 0.75 < ratio < 1.33, ratio
    # and the error is far below the signal: a useful reference
    assert mc.noise_floor(y1, se1) < 1e-3


def test_forward_and_backward_single_lens_agree():
    scene = mc_study.single_lens_scene(pose="steep", shape=(12, 12, 12), voxel=0.8, pixels=24,
                                       focus=260.0)
    x = mc_study.blob_volume((12, 12, 12), seed=5)
    yb, seb = mc.render(scene, "cam", x, 64, seed=1)
    yf, sef = mc.render_forward(scene, "cam", x, 400_000, seed=2)
    chi = np.sum((yb - yf) ** 2) / np.sum(seb ** 2 + sef ** 2)
    assert 0.6 < chi < 1.6, chi
    assert yf.sum() == pytest.approx(yb.sum(), rel=5 * math.sqrt(np.sum(sef ** 2)) / yb.sum())
    assert mc.nsd(yf, yb) < 0.02


@pytest.mark.parametrize("placement", [{}, {"rotation": 7.0, "offset": [0.071, 0.043], "detector": [0.0531, -0.0377]}])
def test_forward_and_backward_plenoptic_agree(placement):
    """Backward (lenslet by lenslet) and forward (nearest lenslet of each ray) tracing, also
    through a turned, shifted array on a sensor off the axis."""
    scene = mc_study.plenoptic_scene(shape=(12, 12, 12), voxel=1.0, pixels=40, pitch=0.02)
    cam = scene["camera"][0]
    if placement:
        cam["microlens_array"].update(rotation=placement["rotation"], offset=placement["offset"])
        cam["detector"]["offset"] = placement["detector"]
    x = mc_study.blob_volume((12, 12, 12), seed=6)
    yb, seb = mc.render(scene, "plen", x, 32, seed=1)
    yf, sef = mc.render_forward(scene, "plen", x, 600_000, seed=2)
    chi = np.sum((yb - yf) ** 2) / np.sum(seb ** 2 + sef ** 2)
    assert 0.6 < chi < 1.6, chi
    assert mc.nsd(yf, yb) < 0.05


@pytest.mark.parametrize("focal_lengths", [[3.0], [2.8, 3.0, 3.2]])
def test_plenoptic_uniform_slab_matches_etendue(focal_lengths):
    """Each lenslet passes ε T · πr² · πR²/D_μm² (its disk times the main lens' solid angle).
    On a uniform slab the detector pattern is periodic: lenslet images sit on a hex lattice of
    pitch p' = p(1 + D_μd/D_μm); with n focal types assigned by (a - b) mod n the period
    rectangle is n p' × √3 p' (one type: p' × √3 p') and holds 2n lenslets.  The detector is
    one period wide and ≈3 periods high (104 rows ≈ 3·√3·20 = 103.92)."""
    Dmm, Dmd, R, r = 112.0, 2.2, 4.5, 0.1
    pp = 2 * r * (1 + Dmd / Dmm)
    pitch = pp / 20
    n_types = len(focal_lengths)
    cols, rows = 20 * n_types, 104
    cam = mc_study.plenoptic_camera(pixels=1, pitch=pitch)
    cam["detector"]["pixels"] = [cols, rows]
    cam["microlens_array"]["focal_lengths"] = focal_lengths
    del cam["model"]
    eps, T = 1.3, 4.0
    scene = {"volume": {"shape": [4, 4, 2], "voxel_size": [10.0, 10.0, T / 2], "center": [0.0, 0.0, 0.0]},
             "camera": [cam]}
    y, se = mc.render(scene, "plen", np.full((4, 4, 2), eps), 64, seed=3)
    area = cols * rows * pitch ** 2
    expected = eps * T * area * 2 * math.pi * r * r * math.pi * R * R / Dmm ** 2 / (math.sqrt(3) * pp ** 2)
    err = math.sqrt(np.sum(se ** 2))
    assert err < 1e-3 * expected
    # (the window is 0.08 % taller than 3 periods)
    assert y.sum() == pytest.approx(expected, abs=4 * err + 1e-3 * expected)


def test_render_is_deterministic_per_seed():
    scene = mc_study.single_lens_scene(pose="axial", shape=(8, 8, 8), voxel=1.0, pixels=12)
    x = mc_study.blob_volume((8, 8, 8), seed=1)
    a = mc.render(scene, "cam", x, 8, seed=5)
    b = mc.render(scene, "cam", x, 8, seed=5)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
