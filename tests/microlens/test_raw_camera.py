"""The synthetic raw camera (oracles/raw_camera.py): its files are 16-bit TIFFs that read back
as written, and its ``truth`` is what the files show — the microimages sit where the true
array puts them (not where the nominal one would), the dead pixels give no signal on lit
microimages, the hot pixels stand out of the dark frame, each Bayer pattern puts each colour
on its sites."""
from __future__ import annotations

import numpy as np
import pytest

from flame_tomography.oracles import raw_camera as rc

TRUE = dict(rotation=0.3, offset=(0.004, -0.003), detector_offset=(0.02, -0.01), pitch=0.2002)


@pytest.fixture(scope="module")
def cache(request, tmp_path_factory):
    """The pytest cache's folder for traced images (a temporary one with ``-p no:cacheprovider``)."""
    c = getattr(request.config, "cache", None)
    return c.mkdir("flame_tomography_renders") if c is not None else tmp_path_factory.mktemp("renders")


@pytest.fixture(scope="module")
def camera(cache):
    return rc.RawCamera(**TRUE, seed=3, cache_dir=cache)


def test_raw_files_round_trip(camera, tmp_path):
    import OpenImageIO as oiio
    s = camera.sensor
    for name, raw in (("white", camera.white(tmp_path / "white.tif")), ("dark", camera.dark(tmp_path / "dark.tif")),
                      ("target", camera.target(tmp_path / "target.tif", 828.0))):
        path = tmp_path / f"{name}.tif"
        spec = oiio.ImageInput.open(str(path)).spec()
        assert (spec.width, spec.height, spec.nchannels, str(spec.format)) == (320, 320, 1, "uint16")
        back = rc.read_tiff16(path)
        assert back.dtype == np.uint16 and np.array_equal(back, raw), name
        assert np.all(back % (1 << s.shift) == 0) and back.max() <= s.full_scale << s.shift   # 12 bits in 16
    white = rc.read_tiff16(tmp_path / "white.tif") >> s.shift
    assert 0.9 * s.white_peak < np.percentile(white, 99.9) - s.dark_level < 1.1 * s.white_peak
    assert abs(np.median(rc.read_tiff16(tmp_path / "dark.tif") >> s.shift) - s.dark_level) <= 1


def _centroids(white, centres, pitch_px, radius):
    """(centres, intensity centroids) of the microimages around ``centres`` (row, col) within
    ``radius`` px of the sensor's centre (the barrel cuts those farther out into cat's eyes, whose
    centroids lie off the chief ray's landing point, away from the axis: 0.23 px at the corners)."""
    rows, cols = white.shape
    R, C = np.mgrid[0:rows, 0:cols]
    keep, out = [], []
    for r, c in centres:
        if np.hypot(r - (rows - 1) / 2, c - (cols - 1) / 2) > radius:
            continue
        m = (R - r) ** 2 + (C - c) ** 2 <= (0.45 * pitch_px) ** 2
        w = white[m]
        keep.append((r, c))
        out.append(((w * R[m]).sum() / w.sum(), (w * C[m]).sum() / w.sum()))
    return np.array(keep), np.array(out)


def _affine(src, dst):
    """(A - I, b): the least-squares map dst ≈ centre + A (src - centre) + b about the sensor's centre."""
    c = np.array([159.5, 159.5])
    X = np.hstack([src - c, np.ones((len(src), 1))])
    sol = np.linalg.lstsq(X, dst - c, rcond=None)[0]
    return sol[:2].T - np.eye(2), sol[2]


def test_truth_centres_are_the_microimages(camera, cache):
    """The white image's microimages are centred on the true centres (the README's chief-ray
    rule through the true array): the affine map from the true centres to the microimages'
    centroids is the identity to 1e-4 (0.006°, 0.01 %) and 0.01 px, while from the nominal
    array's centres it is off by the true rotation, pitch and offset."""
    truth = camera.truth
    white = camera.traced("white")
    pitch_px = truth["microimage_pitch_px"]
    src, got = _centroids(white, truth["centres"], pitch_px, 70)    # inside the barrel's reach
    assert len(src) > 300
    lin, shift = _affine(src, got)
    assert np.abs(lin).max() < 1e-4 and np.abs(shift).max() < 0.01
    nominal = rc.RawCamera(seed=3, cache_dir=cache).microimage_centres()[0]
    near = nominal[np.linalg.norm(src[:, None, :] - nominal[None, :, :], axis=2).argmin(axis=1)]
    lin0, shift0 = _affine(near, got)
    turn = np.radians(TRUE["rotation"])     # +s toward +t: counter-clockwise on the file (rows down, cols right)
    np.testing.assert_allclose(lin0, [[0.2002 / 0.2 - 1, -turn], [turn, 0.2002 / 0.2 - 1]], atol=2e-4)
    assert np.abs(shift0).max() > 0.05
    # the focal-length types cycle along the lattice rows: three types, each a third of the sites
    counts = np.unique(truth["focal_lengths"], return_counts=True)[1]
    assert len(counts) == 3 and counts.min() > 0.3 * counts.sum()


def test_truth_masks_are_what_was_written(camera):
    s, truth = camera.sensor, camera.truth
    white, dark = camera.white() >> s.shift, camera.dark() >> s.shift
    dead, hot = truth["dead"], truth["hot"]
    h, w = s.dead_cluster
    assert h * w - 2 + s.dead_pixels <= dead.sum() <= h * w + s.dead_pixels and hot.sum() == s.hot_pixels
    assert not (dead & hot).any()
    clean = camera.traced("white")
    lit = clean > 0.5 * clean.max()
    cluster = np.zeros_like(dead)
    cluster[tuple(slice(a, b + 1) for a, b in zip(*(np.argwhere(dead & ~_singles(dead))[[0, -1]])))] = True
    assert np.all(lit[dead & ~cluster]) and (lit & cluster).sum() >= 4    # on lit microimages
    quiet = s.dark_level + 6 * np.hypot(s.dark_pattern, s.read_noise)
    assert np.all(white[dead] < quiet) and np.all(np.abs(dark[~hot] - s.dark_level) < 6 * np.hypot(
        s.dark_pattern, s.read_noise) + 1)
    assert np.all(dark[hot] > s.dark_level + 250)
    assert (dead & cluster).sum() >= h * w - 2 and cluster.sum() == h * w


def _singles(mask):
    """Pixels of ``mask`` with no 8-neighbour in it."""
    p = np.pad(mask, 1).astype(int)
    n = sum(np.roll(np.roll(p, i, 0), j, 1) for i in (-1, 0, 1) for j in (-1, 0, 1))[1:-1, 1:-1] - mask
    return mask & (n == 0)


@pytest.mark.parametrize("pattern", rc.BAYER_PATTERNS)
def test_bayer_pattern_puts_each_colour_on_its_sites(camera, pattern):
    """The white light's channel responses (R 0.62, G 1, B 0.48) on the sites the pattern names
    (pixel (0, 0) first, row by row), and the two green sites alike."""
    cam = rc.RawCamera(**TRUE, seed=3, bayer=pattern, cache_dir=camera.cache_dir)
    s = cam.sensor
    white = (cam.white() >> s.shift).astype(float) - s.dark_level
    lit = cam.traced("white") > 0.6 * cam.traced("white").max()
    lit &= ~cam.truth["dead"] & ~cam.truth["hot"]
    mean = {}
    for k, letter in enumerate(pattern):
        site = np.zeros(white.shape, bool)
        site[k // 2::2, k % 2::2] = True
        mean.setdefault(letter, []).append(white[site & lit].mean())
    g = np.mean(mean["G"])
    assert abs(mean["G"][0] / mean["G"][1] - 1) < 0.02
    assert abs(mean["R"][0] / g - s.white_colour[0]) < 0.02 and abs(mean["B"][0] / g - s.white_colour[2]) < 0.02


def test_flame_is_mostly_green(cache):
    """A small flame through the raw sensor: chemiluminescence in the green channel, a few
    per cent in red and blue, the brightest site near the asked peak."""
    import mc_study
    cam = rc.RawCamera(**TRUE, seed=4, cache_dir=cache, samples={"white": 256, "target": 64, "flame": 16})
    x = mc_study.blob_volume((64, 64, 64), n_blobs=3, seed=5)
    s = cam.sensor
    raw = (cam.flame(x, peak=2000.0) >> s.shift).astype(float) - s.dark_level
    raw[cam.truth["hot"]] = 0.0
    sites = rc.bayer_sites(raw.shape, "RGGB")
    bright = cam.traced("flame", volume=x, grid=rc._scene_grid(cam.true_scene, x.shape))
    bright = bright > 0.3 * bright.max()
    g, r, b = (raw[(sites == c) & bright].mean() for c in "GRB")
    assert r < 0.15 * g and b < 0.3 * g
    assert 1800 < raw.max() < 2300


def test_noise_seed_draws_new_noise_on_the_same_sensor():
    """Paired noise realizations (raw_study): another ``noise_seed`` draws other read noise, the
    same one the same frames, and the sensor's fixed patterns (dark pattern, hot pixels) stay."""
    a, b, c = (rc.RawCamera(**TRUE, seed=3, noise_seed=k) for k in (0, 1, 0))
    da, db, dc = ((cam.dark() >> cam.sensor.shift).astype(float) for cam in (a, b, c))
    assert np.array_equal(da, dc) and not np.array_equal(da, db)
    s = a.sensor
    assert 0.8 * s.read_noise * np.sqrt(2) < np.std(da - db) < 1.2 * s.read_noise * np.sqrt(2)
    hot = da > s.dark_level + 200
    assert hot.sum() == s.hot_pixels and np.array_equal(hot, db > s.dark_level + 200)


def test_bad_bayer_pattern_is_named():
    with pytest.raises(ValueError, match="unknown Bayer pattern 'RGBG'"):
        rc.RawCamera(bayer="RGBG")


def test_tracer_white_source_is_the_models_white_image():
    """The tracer's white source (constant radiance on every ray through the main lens, no
    barrel) through a turned, shifted array on an off-axis sensor against the model's white
    image (``reference.white_image``, shape only: it is scaled to 1): NSD 2.0e-3 at 8² cells,
    7.9e-4 at 16² (MC floor 6.6e-4)."""
    import mc_study

    from flame_tomography.backend import Scene
    from flame_tomography.backend.model.backends.reference import white_image
    from flame_tomography.oracles import mc_tracer as mc
    scene = mc_study.plenoptic_scene(pose="axial", shape=(24, 24, 24), voxel=0.5, pixels=96, pitch=0.015, K=8)
    cam = scene["camera"][0]
    cam["microlens_array"].update(rotation=7.0, offset=[0.071, 0.043])
    cam["detector"]["offset"] = [0.0531, -0.0377]
    y, se = mc.render(scene, cam["name"], None, 128, 1, radiance=mc.uniform_radiance())
    w = white_image(Scene.from_dict(scene).camera(cam["name"]))
    scale = float((w * y).sum() / (w * w).sum())
    assert mc.noise_floor(y, se) < 1e-3
    assert mc.nsd(scale * w, y) < 3e-3
