"""The tracer data of the quality tests is what it must be: recorded as a camera
would (upright, gains, shot and read noise with negative pixels, brightness differing a lot
between cameras), with the tracer's own noise below the read noise."""
import copy

import numpy as np
import pytest
import recon_data as rd

from flame_tomography.backend.files.io import read_image
from flame_tomography.backend.model.volume import VolumeGrid
from flame_tomography.backend.scene.scene import ReconstructionSettings, Scene
from flame_tomography.experiments import recorded
from flame_tomography.oracles import mc_tracer as mc


@pytest.mark.parametrize("kind", ["torch", "plume"])
def test_tracer_data_is_recorded_as_a_camera_would(tracer_data, kind):
    data = tracer_data(kind)
    s = rd.summary(data)
    print(s)
    for name in rd.CAMERAS:
        img = data.images[name]
        assert img.shape == tuple(reversed(next(c for c in data.scene["camera"]
                                                if c["name"] == name)["detector"]["pixels"]))
        assert np.isfinite(img).all()
        assert s["negative_pixels"][name] > 100, s           # read noise around a dark level
        assert s["renderer_noise_over_read_noise"][name] < 1.0, s   # the tracer's noise does not dominate
        # the camera recorded its gain times the tracer's image, noise aside
        assert img.sum() == pytest.approx(rd.GAINS[name] * data.clean[name].sum(), rel=0.01)
    peaks = s["max"]
    assert max(peaks.values()) > 10 * min(peaks.values())     # brightness differs a lot ...
    assert min(peaks, key=peaks.get) == rd.CAMERAS[0]         # ... and the reference is the dimmest
    assert data.truth.shape == (data.setup.n,) * 3 and data.truth_fine.shape == (2 * data.setup.n,) * 3


def _point_scene(kind):
    """A camera of the set-up and a volume holding one bright voxel up and to the camera's right."""
    setup = rd.Setup(n=12, plenoptic_pixels=64, single_pixels=24, plenoptic_spp=2, single_spp=2)
    d = setup.scene_dict()
    cam = copy.deepcopy(d["camera"][0 if kind == "plenoptic" else 1])
    cam["position"], cam["look_at"], cam["up"] = [0.0, 0.0, -cam_distance(cam)], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0]
    grid = VolumeGrid((12, 12, 12), (100 / 12,) * 3)
    x = np.zeros(grid.shape)
    # looking along +z with +y up, the camera's right is world -x
    x[2, 9, 6] = 1.0
    d["camera"] = [cam]
    return d, cam, x


def cam_distance(cam):
    return rd.PLENOPTIC_DISTANCE if cam["kind"] == "plenoptic" else rd.SINGLE_DISTANCE


@pytest.mark.parametrize("kind", ["single_lens", "plenoptic"])
def test_camera_file_is_upright(kind):
    """A point up and to the camera's right is at the top right of the camera file."""
    d, cam, x = _point_scene(kind)
    y, _ = mc.render(d, cam["name"], x, 2, 0)
    img = recorded.camera_file(y, cam)
    rows, cols = img.shape
    r, c = np.unravel_index(np.argmax(img), img.shape)
    assert r < rows / 2 - 1 and c > cols / 2 + 1, (r, c, img.shape)
    top_right = img[:rows // 2, cols // 2:].sum()
    assert top_right > 0.95 * img.sum()


def test_camera_files_hold_the_images(tracer_data, tmp_path):
    """EXR and TIFF keep the float images with their negative pixels; the 16-bit PNG holds
    integer counts at full scale, its gain scaled accordingly."""
    data = tracer_data("plume")
    scene_path, gains = rd.write_camera_files(data, tmp_path)
    assert Scene.load(scene_path).reconstruction == ReconstructionSettings()     # the defaults
    for name, ext in rd.FILE_FORMATS.items():
        back = read_image(tmp_path / "images" / f"{name}.{ext}")
        if ext == "png":
            scale = gains[name] / rd.GAINS[name]
            assert back.max() == rd.PNG_FULL_SCALE and back.min() == 0
            assert np.abs(back - np.clip(data.images[name] * scale, 0, None)).max() <= 0.5 + 1e-3
        else:
            assert gains[name] == rd.GAINS[name]
            np.testing.assert_array_equal(back, data.images[name])
            assert (back < 0).any()
