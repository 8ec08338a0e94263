"""Degenerate input named before any work: a support that frees no voxel (or very few),
constant and saturated images, a bit depth the file cannot hold, truncated image files;
and ``check`` refuses, with the same line, whatever ``reconstruct`` (or
``reconstruct-sequence``) refuses about a scene and its files."""
import json

import numpy as np
import pytest
from reliability_helpers import scene_dict, visible_tree

from flame_tomography.backend import Scene
from flame_tomography.backend.cli.main import main
from flame_tomography.backend.files.io import FileFormatError, read_image, write_image
from flame_tomography.backend.measurements.images import MeasurementError, load_measurements


def _png(path, array: np.ndarray):
    """An integer PNG of ``array`` as stored (uint8 or uint16), through OpenImageIO."""
    import OpenImageIO as oiio
    fmt = {np.dtype(np.uint8): "uint8", np.dtype(np.uint16): "uint16"}[array.dtype]
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(array.shape[1], array.shape[0], 1, fmt))
    assert out.write_image(np.ascontiguousarray(array))
    out.close()


def _scene(root, d=None, **measurement_a):
    """``root/s.toml`` of the three-camera test scene with its images named by the scene,
    camera a's ``[camera.measurement]`` updated by ``measurement_a``."""
    d = json.loads(json.dumps(d or scene_dict()))
    for cam in d["camera"]:
        cam["measurement"] = {"image": f"images/{cam['name']}.exr"}
    d["camera"][0]["measurement"] |= measurement_a
    path = root / "s.toml"
    path.write_text(Scene.from_dict(d).to_toml())
    return path


def _error_line(capsys_or_fd) -> str:
    """The one line of stderr besides the set-up warnings the side cameras get."""
    err = capsys_or_fd.readouterr().err
    lines = [x for x in err.splitlines() if not x.startswith("warning: ")]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def _broken(root, case: str):
    """A scene a verb refuses, and the part of its error line that names the reason."""
    d = scene_dict()
    if case == "missing support":
        d["reconstruction"]["support"] = "mask.npy"
        return _scene(root, d), "mask.npy' does not exist"
    if case == "empty support":
        np.save(root / "mask.npy", np.zeros((8, 8, 8)))
        d["reconstruction"]["support"] = "mask.npy"
        return _scene(root, d), "has no voxel > 0"
    if case == "support of another shape":
        np.save(root / "mask.npy", np.ones((8, 8, 4)))
        d["reconstruction"]["support"] = "mask.npy"
        return _scene(root, d), "has shape [8, 8, 4]"
    if case == "missing weights":
        return _scene(root, weights="w.png"), "weights = 'w.png'"
    if case == "weights of another size":
        _png(root / "w.png", np.full((10, 20), 255, np.uint8))
        return _scene(root, weights="w.png"), "weight image"
    if case == "missing dark frame":
        return _scene(root, dark="dark.png"), "dark = 'dark.png'"
    if case == "too many subsets":
        d["reconstruction"]["subsets"] = 1000
        return _scene(root, d), "reconstruction.subsets = 1000: camera 'a' has 9 open angular cells"
    if case == "bit depth beyond the file's":
        _png(root / "images" / "a.png", (np.arange(400).reshape(20, 20) % 250).astype(np.uint8))
        return _scene(root, image="images/a.png", bit_depth=12), "bit_depth = 12, but"
    if case == "all saturated":
        _png(root / "images" / "a.png", np.full((20, 20), 255, np.uint8))
        return _scene(root, image="images/a.png"), "full-scale value 255 (saturated)"
    raise AssertionError(case)


BROKEN = ["missing support", "empty support", "support of another shape", "missing weights",
          "weights of another size", "missing dark frame", "too many subsets", "bit depth beyond the file's",
          "all saturated"]


@pytest.mark.parametrize("case", BROKEN)
def test_check_refuses_what_reconstruct_refuses(case, scene_files, tmp_path, capsys):
    import shutil
    shutil.copytree(scene_files / "images", tmp_path / "images")
    path, reason = _broken(tmp_path, case)
    assert main(["check", str(path), "--backend", "numpy"]) == 2
    checked = _error_line(capsys)
    assert reason in checked
    out = tmp_path / "out"
    assert main(["reconstruct", str(path), "--out", str(out), "--backend", "csr", "--quiet"]) == 2
    assert _error_line(capsys) == checked
    # refused before any model: the scene's files before the output folder, the images after
    # it is opened (and nothing in it)
    assert not out.exists() if "saturated" not in case and "bit depth" not in case else visible_tree(out) == {}


def test_check_refuses_a_sequence_that_matches_nothing(scene_files, tmp_path, capsys):
    d = scene_dict() | {"sequence": {"pattern": "frames/{camera}/{frame:04d}.exr", "first": 0, "last": 4}}
    path = tmp_path / "s.toml"
    path.write_text(Scene.from_dict(d).to_toml())
    assert main(["check", str(path), "--backend", "numpy"]) == 2
    checked = _error_line(capsys)
    assert "frame 0" in checked and "camera 'a'" in checked and "frames/a/0000.exr" in checked
    out = tmp_path / "out"
    assert main(["reconstruct-sequence", str(path), "--out", str(out), "--backend", "csr", "--quiet"]) == 2
    assert _error_line(capsys) == checked
    assert not out.exists()


def test_check_passes_the_scene_reconstruct_takes(scene_files, tmp_path, capsys):
    import shutil
    shutil.copytree(scene_files / "images", tmp_path / "images")
    path = _scene(tmp_path)
    assert main(["check", str(path), "--backend", "numpy"]) == 0
    assert "valid" in capsys.readouterr().out


# -- the support ------------------------------------------------------------------------------

def test_a_support_of_a_few_voxels_is_warned_in_stderr_and_the_report(scene_files, tmp_path, capsys):
    few = np.zeros((8, 8, 8))
    few[3:5, 3:5, 3:5] = 1                                # 8 of 512 voxels: fewer than a 3³ block
    np.save(scene_files / "few.npy", few)
    d = scene_dict(support="few.npy", iterations=2, beta=1e-6)
    path = scene_files / "few.toml"
    path.write_text(Scene.from_dict(d).to_toml())
    out = tmp_path / "out"
    assert main(["reconstruct", str(path), "--images", str(scene_files / "images"), "--out", str(out),
                 "--backend", "csr", "--quiet"]) == 0
    err = capsys.readouterr().err
    said = [x for x in err.splitlines() if "keeps" in x]
    assert len(said) == 1 and "reconstruction.support = 'few.npy'" in said[0], err
    warned = json.loads((out / "report.json").read_text())["problem"]["warnings"]
    assert any("'few.npy' keeps" in w and "of 512 voxels" in w for w in warned), warned
    assert main(["check", str(path), "--backend", "numpy"]) == 0
    assert "'few.npy' keeps" in capsys.readouterr().out


def test_a_support_of_enough_voxels_is_not_warned(scene_files, tmp_path):
    from flame_tomography.backend.measurements.support import FEW_FRACTION, FEW_VOXELS, few_voxels
    free = np.zeros((40, 40, 40), bool)
    free.reshape(-1)[:max(FEW_VOXELS, int(np.ceil(FEW_FRACTION * free.size)))] = True
    assert few_voxels(free, "support") is None
    free.reshape(-1)[int(free.sum()) - 1] = False
    assert "keeps 639 of 64000 voxels" in few_voxels(free, "support")


# -- images -----------------------------------------------------------------------------------

def _load(root, **measurement_a):
    return load_measurements(Scene.load(_scene(root, **measurement_a)))


def test_a_constant_image_is_warned_naming_camera_and_file(scene_files, tmp_path):
    import shutil
    shutil.copytree(scene_files / "images", tmp_path / "images")
    write_image(tmp_path / "images" / "flat.exr", np.full((20, 20), 3.5, np.float32))
    with pytest.warns(UserWarning, match=r"camera 'a': image .*flat\.exr is constant .*carries no structure"):
        data = _load(tmp_path, image="images/flat.exr")
    assert any("carries no structure" in w for w in data["a"].warnings)
    assert not any("carries no structure" in w for w in data["b"].warnings)


@pytest.mark.parametrize("saturated,warned", [(3, False), (40, True)])
def test_a_saturated_fraction_above_one_percent_is_warned(saturated, warned, scene_files, tmp_path, recwarn):
    import shutil
    shutil.copytree(scene_files / "images", tmp_path / "images")
    img = (np.arange(400).reshape(20, 20) % 200 + 10).astype(np.uint8)
    img.reshape(-1)[:saturated] = 255
    _png(tmp_path / "images" / "sat.png", img)
    data = _load(tmp_path, image="images/sat.png")
    said = [w for w in data["a"].warnings if "saturated" in w]
    assert bool(said) is warned, data["a"].warnings
    if warned:
        assert "10 % of its weighted pixels (40)" in said[0] and "sat.png" in said[0]
    assert any(f"{saturated} weighted pixel(s) at the file's full-scale value" in n for n in data["a"].notes)


def test_saturation_follows_the_bit_depth(scene_files, tmp_path):
    """A 12-bit sensor in a 16-bit file (<< 4): 4095 << 4 is full scale, 65535 is not needed."""
    import shutil
    shutil.copytree(scene_files / "images", tmp_path / "images")
    _png(tmp_path / "images" / "a12.png", np.full((20, 20), 4095 << 4, np.uint16))
    with pytest.raises(MeasurementError, match="full-scale value 4095 .saturated."):
        _load(tmp_path, image="images/a12.png", bit_depth=12)


@pytest.mark.parametrize("dtype,depth,bits", [(np.uint16, 20, 16), (np.uint8, 12, 8), (np.uint8, 9, 8)])
def test_a_bit_depth_beyond_the_files_is_refused(dtype, depth, bits, scene_files, tmp_path):
    import shutil
    shutil.copytree(scene_files / "images", tmp_path / "images")
    _png(tmp_path / "images" / "a.png", (np.arange(400).reshape(20, 20) % 200 + 1).astype(dtype))
    with pytest.raises(MeasurementError, match=rf"bit_depth = {depth}, but .*a\.png is an? {bits}-bit file"):
        _load(tmp_path, image="images/a.png", bit_depth=depth)


def test_a_bit_depth_above_32_is_a_scene_error():
    d = scene_dict()
    d["camera"][0]["measurement"] = {"bit_depth": 40}
    with pytest.raises(Exception, match=r"bit_depth = 40: expected at most 32"):
        Scene.from_dict(d)


# -- truncated files --------------------------------------------------------------------------

def _calibration_read(path):
    from flame_tomography.backend.calibration.corners import read_grey
    return read_grey(path)


@pytest.mark.parametrize("reader", [read_image, _calibration_read], ids=["measurement", "calibration"])
@pytest.mark.parametrize("ext", [".exr", ".tif", ".png"])
@pytest.mark.parametrize("keep", [0.5, 0.02])
def test_a_truncated_image_is_one_line_and_nothing_from_the_library(ext, keep, reader, tmp_path, capfd):
    whole = tmp_path / f"whole{ext}"
    write_image(whole, np.random.default_rng(0).random((64, 80)).astype(np.float32) + 1)
    data = whole.read_bytes()
    cut = tmp_path / f"cut{ext}"
    cut.write_bytes(data[:max(int(len(data) * keep), 8)])
    capfd.readouterr()
    with pytest.raises(FileFormatError) as e:
        reader(cut)
    text = str(e.value)
    assert str(cut) in text and "\n" not in text
    assert "truncated or damaged" in text or "truncated" in text
    assert capfd.readouterr().err == ""             # OpenEXR's and libpng's own lines folded in, not printed


def test_a_truncated_image_through_the_cli(scene_files, tmp_path, capfd):
    import shutil
    shutil.copytree(scene_files / "images", tmp_path / "images")
    data = (tmp_path / "images" / "a.exr").read_bytes()
    (tmp_path / "images" / "a.exr").write_bytes(data[:len(data) // 2])
    path = _scene(tmp_path)
    capfd.readouterr()
    assert main(["check", str(path), "--backend", "numpy"]) == 2
    line = _error_line(capfd)
    assert "a.exr: truncated or damaged" in line and line.startswith("error: camera 'a': image: ")
