"""``[camera.measurement] orientation``: a camera file turned against the upright picture
(docs/model.md "Images") is read back upright — image, weight image and Bayer sites — before the
shape check, and a turned file that does not fit the camera is one error naming the
orientation."""
import numpy as np
import pytest
import scenes

from flame_tomography.backend import Scene
from flame_tomography.backend.files.io import write_image
from flame_tomography.backend.measurements.image_files import to_upright
from flame_tomography.backend.measurements.images import MeasurementError, load_measurements
from flame_tomography.backend.measurements.raw import bayer_mask
from flame_tomography.backend.scene.schema import ORIENTATIONS

COLS, ROWS = 16, 12          # a non-square detector, so that a transposed file has another shape


def _scene(tmp_path, **measurement):
    cam = scenes.single_lens("a", pixels=COLS, pitch=0.1, k=2)
    cam["detector"]["pixels"] = [COLS, ROWS]
    d = scenes.scene(cam, shape=(8, 8, 8), voxel=6.0)
    d["camera"][0]["measurement"] = measurement
    return Scene.from_dict(d, base_dir=tmp_path)


def _upright_picture(seed=0):
    """An upright (ROWS, COLS) picture with no symmetry (every pixel different)."""
    return (np.random.default_rng(seed).permutation(ROWS * COLS).reshape(ROWS, COLS) + 1).astype(np.float32)


def _file_layout(picture, orientation):
    """The array a camera of ``orientation`` writes: the upright picture turned, by hand."""
    return {"upright": picture, "rotate180": np.rot90(picture, 2), "flip_rows": np.flipud(picture),
            "flip_cols": np.fliplr(picture), "transpose": picture.T}[orientation]


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_turned_files_are_read_upright(tmp_path, orientation):
    picture = _upright_picture()
    weights = _upright_picture(seed=1) / (ROWS * COLS)
    write_image(tmp_path / "a.exr", _file_layout(picture, orientation))
    write_image(tmp_path / "a_w.exr", _file_layout(weights, orientation))
    sc = _scene(tmp_path, image="a.exr", weights="a_w.exr", orientation=orientation)
    m = load_measurements(sc, noise_weights=False)["a"]
    np.testing.assert_array_equal(m.image, picture)
    np.testing.assert_array_equal(m.weights, weights)
    # and the inverse: each turn undoes itself
    np.testing.assert_array_equal(to_upright(to_upright(picture, orientation), orientation), picture)


@pytest.mark.parametrize("orientation", ["rotate180", "flip_rows", "transpose"])
def test_bayer_sites_are_the_files(tmp_path, orientation):
    """RGGB sites count from the file's row 0, column 0 (the sensor's readout): a turned file
    keeps its own red pixels, wherever they land in the upright array."""
    picture = _upright_picture()
    raw = _file_layout(picture, orientation)
    write_image(tmp_path / "a.exr", raw)
    m = load_measurements(_scene(tmp_path, image="a.exr", bayer="red", orientation=orientation),
                          noise_weights=False)["a"]
    kept_in_file = to_upright(m.weights, orientation) > 0          # back into the file's layout
    np.testing.assert_array_equal(kept_in_file, bayer_mask(raw.shape, "red"))
    np.testing.assert_array_equal(to_upright(m.image, orientation)[kept_in_file], raw[kept_in_file])


def test_a_turned_file_of_the_wrong_shape_names_the_orientation(tmp_path):
    write_image(tmp_path / "a.exr", _upright_picture())            # upright, but the scene says transposed
    with pytest.raises(MeasurementError) as e:
        load_measurements(_scene(tmp_path, image="a.exr", orientation="transpose"))
    msg = str(e.value)
    assert "\n" not in msg
    assert (f"camera 'a': image {tmp_path / 'a.exr'} is {ROWS} rows × {COLS} columns in the file; with "
            f"[camera.measurement].orientation = 'transpose' that is {COLS} rows × {ROWS} columns but the camera "
            f"has detector.pixels = [{COLS}, {ROWS}], i.e. {ROWS} rows × {COLS} columns") in msg
    write_image(tmp_path / "w.exr", np.ones((ROWS, COLS)))
    write_image(tmp_path / "b.exr", _upright_picture().T)
    with pytest.raises(MeasurementError, match=r"weight image .*w\.exr is 12 rows × 16 columns in the file; with "
                                               r"\[camera\.measurement\]\.orientation = 'transpose'"):
        load_measurements(_scene(tmp_path, image="b.exr", weights="w.exr", orientation="transpose"))
