"""Raw camera files in [camera.measurement]: 8/12/16-bit integer TIFF and PNG and
float EXR read back as written (``bit_depth`` for 12 bits in 16-bit files), each Bayer pattern
keeps its colour's sites (whatever the file's orientation), and the dark, white, saturation,
hot- and dead-pixel rules remove and correct what they say, counted in the report; bad input
is one line."""
from __future__ import annotations

import numpy as np
import pytest

from flame_tomography.backend import Scene, SceneError
from flame_tomography.backend.measurements.images import MeasurementError, load_measurements
from flame_tomography.backend.measurements.raw import model_white_image
from flame_tomography.backend.scene.schema import BAYER_PATTERNS, ORIENTATIONS

COLS, ROWS = 10, 6


def _write(path, data, fmt):
    import OpenImageIO as oiio
    arr = np.ascontiguousarray(np.asarray(data)[:, :, None])
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(arr.shape[1], arr.shape[0], 1, fmt))
    assert out.write_image(arr)
    out.close()


def _scene(tmp_path, pixels=(COLS, ROWS), **measurement) -> Scene:
    cam = {"name": "a", "kind": "single_lens", "position": [0.0, 0.0, -722.3], "look_at": [0.0, 0.0, 0.0],
           "lens": {"focal_length": 30.0, "radius": 5.0},
           "detector": {"pixels": list(pixels), "pitch": 0.04, "distance": 31.3},
           "measurement": measurement}
    return Scene.from_dict({"volume": {"shape": [4, 4, 4], "voxel_size": [1.0, 1.0, 1.0]}, "camera": [cam]},
                           base_dir=tmp_path)


@pytest.mark.parametrize("ext, fmt, bits, depth", [
    (".tif", "uint8", 8, 0), (".tif", "uint16", 16, 0), (".tif", "uint16", 16, 12), (".png", "uint8", 8, 0),
    (".png", "uint16", 16, 0), (".png", "uint16", 16, 12), (".exr", "float", None, 0), (".tif", "float", None, 12)])
def test_formats_round_trip(tmp_path, rng, ext, fmt, bits, depth):
    """The values read are those written; with bit_depth = 12, a 16-bit file's values << 4
    read as the 12-bit counts (a float file is never rescaled)."""
    counts = rng.integers(1, 4096 if depth else (2 ** bits if bits else 4096), size=(ROWS, COLS))
    if fmt == "float":
        counts = counts + rng.random((ROWS, COLS))
    stored = counts << (16 - depth) if (depth and bits) else counts
    _write(tmp_path / f"a{ext}", stored.astype({"uint8": np.uint8, "uint16": np.uint16, "float": np.float32}[fmt]),
           fmt)
    m = load_measurements(_scene(tmp_path, image=f"a{ext}", bit_depth=depth), noise_weights=False)["a"]
    np.testing.assert_allclose(m.image, counts.astype(np.float32), rtol=1e-6)


def _mosaic_codes(shape, pattern):
    """(rows, cols) of 1/2/3 for the R/G/B site of each file pixel of ``pattern``."""
    code = {"R": 1, "G": 2, "B": 3}
    tile = np.array([code[c] for c in pattern]).reshape(2, 2)
    return np.tile(tile, (shape[0] // 2 + 1, shape[1] // 2 + 1))[:shape[0], :shape[1]]


@pytest.mark.parametrize("pattern", BAYER_PATTERNS)
@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_each_bayer_pattern_keeps_its_colours_sites(tmp_path, pattern, orientation):
    """A file whose every pixel holds its site's colour code: the pixels kept for each colour
    are exactly that colour's, however the file is turned."""
    file_shape = (COLS, ROWS) if orientation == "transpose" else (ROWS, COLS)
    codes = _mosaic_codes(file_shape, pattern)
    _write(tmp_path / "a.exr", codes.astype(np.float32), "float")
    for channel, code in (("red", 1), ("green", 2), ("blue", 3)):
        m = load_measurements(_scene(tmp_path, image="a.exr", bayer=channel, bayer_pattern=pattern,
                                     orientation=orientation), noise_weights=False)["a"]
        kept = m.weights > 0
        assert kept.sum() == (codes == code).sum()
        assert np.all(m.image[kept] == code), (channel, pattern, orientation)


def test_dark_white_saturation_hot_dead_rules(tmp_path, rng):
    """Each rule removes the pixels it should and counts them; the image is dark-subtracted and
    divided by the flat field (the white over the model's white), leaving the signal."""
    shape = (ROWS, COLS)
    gain = 1 + 0.2 * rng.random(shape)                     # per-pixel gains the white image measures
    dark = np.full(shape, 64.0)
    hot = np.zeros(shape, bool)
    hot[1, 2] = hot[4, 7] = True
    dark[hot] = 900
    white = dark + 2000 * gain
    dead = np.zeros(shape, bool)
    dead[2, 5] = dead[3, 5] = dead[3, 6] = True
    white[dead] = dark[dead]
    signal = 500 + 300 * rng.random(shape)
    image = dark + signal * gain
    image[0, 0] = image[5, 9] = image[5, 8] = 4095          # saturated
    for name, data in (("dark", dark), ("white", white), ("image", image)):
        _write(tmp_path / f"{name}.tif", np.round(data).astype(np.uint16), "uint16")
    m = load_measurements(_scene(tmp_path, image="image.tif", dark="dark.tif", white="white.tif",
                                 saturation=4095), noise_weights=False)["a"]
    assert m.removed == {"saturated": 3, "hot": 2, "dead": 3, "vignetted": 0}
    removed = (m.weights == 0)
    assert removed.sum() == 8 and removed[hot].all() and removed[dead].all() and removed[0, 0]
    # the gains divided out (each Bayer colour's to its median: the white's colour is not the
    # flame's); what is left is rounding to counts
    phase = 2 * (np.arange(ROWS)[:, None] % 2) + np.arange(COLS)[None, :] % 2
    for p in range(4):
        kept = ~removed & (phase == p)
        ratio = m.image[kept] / signal[kept]
        assert np.ptp(ratio) / np.mean(ratio) < 2e-3
    assert any("dead pixels" in n for n in m.summary()["notes"])
    # a constant dark level instead of a frame: no hot-pixel rule
    m2 = load_measurements(_scene(tmp_path, image="image.tif", dark_level=64.0, white="white.tif"),
                           noise_weights=False)["a"]
    assert "hot" not in m2.removed and m2.removed["dead"] == 3


def test_plenoptic_white_correction_keeps_the_models_vignetting(tmp_path):
    """Dividing by the white over the model's white image: the white image itself comes out as
    the model's white (its vignetting stays, for the model to predict), not flat."""
    from flame_tomography.backend.measurements.raw import flat_field
    scene = Scene.load("sample_scenes/paper_plenoptic_small.toml")
    cam = scene.camera("plenoptic")
    model = model_white_image(cam)
    gains = 1 + 0.05 * np.random.default_rng(0).standard_normal(model.shape)
    white = 64 + 3000 * model * gains
    _write(tmp_path / "w.exr", white.astype(np.float32), "float")
    d = scene.to_dict()
    d["camera"][0]["measurement"] = {"white": "w.exr", "dark_level": 64.0}
    sc = Scene.from_dict(d, base_dir=tmp_path)
    ff = flat_field(sc, "plenoptic")
    corrected = (white - 64) / ff.flat
    phase = 2 * (np.arange(model.shape[0])[:, None] % 2) + np.arange(model.shape[1])[None, :] % 2
    for p in range(4):                   # one constant per Bayer colour: the white's colour
        lit = (model > 0.5) & (phase == p)
        np.testing.assert_allclose(corrected[lit] / model[lit], np.median(corrected[lit] / model[lit]), rtol=1e-6)
    assert ff.dead is not None and ff.dead.sum() == 0


def test_bad_raw_input_is_one_line(tmp_path):
    with pytest.raises(SceneError, match=r"bayer_pattern = 'RGBG': expected one of 'RGGB'") as e:
        _scene(tmp_path, bayer="green", bayer_pattern="RGBG")
    assert "\n" not in str(e.value)
    with pytest.raises(SceneError, match="no dark_level beside dark"):
        _scene(tmp_path, dark="d.tif", dark_level=3.0)
    shape = (ROWS, COLS)
    _write(tmp_path / "img.tif", np.full(shape, 900, np.uint16), "uint16")
    _write(tmp_path / "dark.tif", np.full(shape, 1000, np.uint16), "uint16")
    _write(tmp_path / "white.tif", np.full(shape, 800, np.uint16), "uint16")
    _write(tmp_path / "small.tif", np.full((ROWS - 1, COLS), 800, np.uint16), "uint16")
    with pytest.raises(MeasurementError, match="is not darker than the white image") as e:
        load_measurements(_scene(tmp_path, image="img.tif", dark="dark.tif", white="white.tif"))
    assert "\n" not in str(e.value)
    with pytest.raises(MeasurementError, match=r"white image .*small.tif is 5 rows × 10 columns but the camera") as e:
        load_measurements(_scene(tmp_path, image="img.tif", white="small.tif"))
    assert "\n" not in str(e.value)
