"""Files read by their meaning: VDB grids by their transform,
images by channel, scene and volume files that are not what they claim to be."""
import warnings

import numpy as np
import pytest
import scenes

from flame_tomography.backend import Scene, SceneError
from flame_tomography.backend.files.io import (
    FileFormatError,
    FileFormatWarning,
    _oiio,
    openvdb_module,
    read_image,
    read_volume,
    write_image,
    write_vdb,
)
from flame_tomography.backend.measurements.images import MeasurementError, load_measurements, prepare
from flame_tomography.backend.model.volume import VolumeGrid, downsample, read_volume_on_grid
from flame_tomography.backend.simulate import simulate, source_volume

VDB = openvdb_module()
needs_openvdb = pytest.mark.skipif(VDB is None, reason="no openvdb module (bpy wheel not installed)")


def vdb_file(path, block, voxel, first_center, transform=None, grid_type="FloatGrid", background=None):
    """A .vdb made with openvdb directly: ``block``'s voxel (0,0,0) at index (0,0,0), centred
    at ``first_center`` (zero voxels are inactive, as copyFromArray makes them)."""
    grid = getattr(VDB, grid_type)() if background is None else getattr(VDB, grid_type)(background)
    grid.copyFromArray(np.ascontiguousarray(block))
    grid.name = "density"
    if transform is None:
        m = np.diag([*voxel, 1.0])
        m[3, :3] = first_center                     # row-vector convention
        transform = VDB.createLinearTransform(m.tolist())
    grid.transform = transform
    VDB.write(str(path), grids=[grid])
    return path


def small_scene(shape=(16, 16, 16), voxel=6.25, **measurement):
    d = scenes.scene(scenes.single_lens("a", pixels=16, pitch=0.1, k=2), shape=shape, voxel=voxel)
    if measurement:
        d["camera"][0]["measurement"] = measurement
    return d


# -- VDB grids by their transform -------------------------------------------------

@needs_openvdb
def test_vdb_block_of_a_larger_grid_images_like_the_npy(tmp_path):
    """An 8³ active block of a 16³ grid at 6.25 mm is placed where its transform says, so
    it images exactly like the full 16³ .npy (it was 7.8× too bright)."""
    sc = Scene.from_dict(small_scene())
    x = np.zeros((16, 16, 16), np.float32)
    x[4:12, 2:10, 5:13] = np.random.default_rng(0).random((8, 8, 8)) + 0.5
    np.save(tmp_path / "x.npy", x)
    first = -(16 - 1) / 2 * 6.25
    vdb_file(tmp_path / "x.vdb", x, (6.25,) * 3, (first,) * 3)
    placed = read_volume_on_grid(tmp_path / "x.vdb", sc.volume)
    np.testing.assert_array_equal(placed, x.astype(np.float64))
    from_vdb, _ = simulate(sc, tmp_path / "x.vdb", backend="numpy")
    from_npy, _ = simulate(sc, tmp_path / "x.npy", backend="numpy")
    np.testing.assert_array_equal(from_vdb["a"], from_npy["a"])


@needs_openvdb
def test_own_vdb_with_zero_borders_round_trips_to_the_npy(tmp_path):
    """write_vdb (as outputs.py writes recon.vdb) prunes zero borders; reading it on the
    scene's grid gives back the whole array (it was refused: "shape (4, 6, 4) is neither ...")."""
    d = small_scene(shape=(6, 6, 6), voxel=5.0)
    d["volume"]["center"] = [1.0, -2.0, 3.0]
    sc = Scene.from_dict(d)
    x = np.zeros((6, 6, 6), np.float32)
    x[1:5, :, 1:5] = np.random.default_rng(1).random((4, 6, 4)) + 0.1
    assert write_vdb(tmp_path / "own.vdb", x, sc.volume.voxel_size, sc.volume.center)
    np.testing.assert_array_equal(read_volume_on_grid(tmp_path / "own.vdb", sc.volume), x.astype(np.float64))
    vol, grid = source_volume(sc, tmp_path / "own.vdb")
    assert grid == sc.volume
    np.testing.assert_array_equal(vol, x.astype(np.float64))


@needs_openvdb
def test_vdb_on_a_refined_grid_and_resampled_onto_the_scene_grid(tmp_path):
    """Half the voxel size, aligned: a finer volume where the caller allows one (simulate);
    else a conservative resampling onto the scene grid (block averages), with a warning."""
    grid = VolumeGrid((4, 4, 4), (2.0, 2.0, 2.0), (0.0, 0.0, 0.0))
    fine = np.random.default_rng(2).random((8, 8, 8)).astype(np.float32) + 0.1
    vdb_file(tmp_path / "fine.vdb", fine, (1.0,) * 3, (-3.5,) * 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(read_volume_on_grid(tmp_path / "fine.vdb", grid, refine=True), fine)
    with pytest.warns(FileFormatWarning, match=r"fine\.vdb: voxel size \[1\.0, 1\.0, 1\.0\].*resampled conservatively"):
        coarse = read_volume_on_grid(tmp_path / "fine.vdb", grid)
    np.testing.assert_allclose(coarse, downsample(fine.astype(np.float64), 2), rtol=1e-12)


@needs_openvdb
def test_misaligned_vdb_is_resampled_keeping_the_total(tmp_path):
    grid = VolumeGrid((8, 8, 8), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    block = np.random.default_rng(3).random((4, 5, 3)).astype(np.float32) + 0.2
    vdb_file(tmp_path / "shift.vdb", block, (0.75, 0.75, 0.75), (-1.3, -2.0, 0.4))
    with pytest.warns(FileFormatWarning, match="resampled conservatively onto"):
        x = read_volume_on_grid(tmp_path / "shift.vdb", grid)
    assert x.shape == (8, 8, 8) and x.min() >= 0
    np.testing.assert_allclose(x.sum() * 1.0, block.astype(np.float64).sum() * 0.75 ** 3, rtol=1e-10)


@needs_openvdb
def test_vdb_reaching_outside_the_box_rotated_or_not_a_fog_volume_is_refused(tmp_path):
    grid = VolumeGrid((4, 4, 4), (2.0, 2.0, 2.0), (0.0, 0.0, 0.0))
    block = np.ones((4, 4, 4), np.float32)
    vdb_file(tmp_path / "out.vdb", block, (2.0,) * 3, (-1.0, -3.0, -3.0))      # one voxel too far in +x
    with pytest.raises(FileFormatError, match=r"out\.vdb: its non-zero voxels span \[-2, 6\].*beyond the "
                                              r"scene's volume box \[-4, 4\]"):
        read_volume_on_grid(tmp_path / "out.vdb", grid)
    rotated = VDB.createLinearTransform(2.0)
    rotated.preRotate(0.3, VDB.Axis.Z)
    vdb_file(tmp_path / "rot.vdb", block, None, None, transform=rotated)
    with pytest.raises(FileFormatError, match=r"rot\.vdb: grid 'density' is rotated, sheared or mirrored"):
        read_volume_on_grid(tmp_path / "rot.vdb", grid)
    vdb_file(tmp_path / "ls.vdb", block, (2.0,) * 3, (-3.0,) * 3, background=3.0)
    with pytest.raises(FileFormatError, match=r"ls\.vdb: grid 'density' has background value 3.*fog volume"):
        read_volume_on_grid(tmp_path / "ls.vdb", grid)
    vdb_file(tmp_path / "vec.vdb", np.ones((2, 2, 2, 3), np.float32), (2.0,) * 3, (-1.0,) * 3, grid_type="Vec3SGrid")
    with pytest.raises(FileFormatError, match=r"vec\.vdb: grid 'density' holds vec3s values"):
        read_volume_on_grid(tmp_path / "vec.vdb", grid)


def test_empty_text_and_folder_vdb_files_are_one_line_errors(tmp_path):
    grid = VolumeGrid((4, 4, 4), (2.0, 2.0, 2.0))
    (tmp_path / "empty.vdb").write_bytes(b"")
    (tmp_path / "text.vdb").write_text("this is not a volume\n")
    needle = "not a readable OpenVDB file" if VDB is not None else "needs the openvdb module"
    for name in ("empty.vdb", "text.vdb"):
        with pytest.raises(FileFormatError, match=rf"{name}: {needle}"):
            read_volume_on_grid(tmp_path / name, grid)
    (tmp_path / "dir.vdb").mkdir()
    with pytest.raises(FileFormatError, match=r"dir\.vdb' is a folder, not a file"):
        read_volume_on_grid(tmp_path / "dir.vdb", grid)


def test_cli_simulate_with_a_text_vdb_exits_2_with_one_line(tmp_path, capsys):
    from flame_tomography.backend.cli.main import main
    Scene.from_dict(small_scene(shape=(4, 4, 4), voxel=25.0)).save(tmp_path / "s.toml")
    (tmp_path / "v.vdb").write_text("hello")
    assert main(["simulate", str(tmp_path / "s.toml"), "--volume", str(tmp_path / "v.vdb"),
                 "--out", str(tmp_path / "o"), "--quiet"]) == 2
    lines = capsys.readouterr().err.splitlines()       # set-up warnings may come before the error
    errors = [line for line in lines if not line.startswith("warning: ")]
    assert len(errors) == 1 and "v.vdb" in errors[0] and "Traceback" not in "\n".join(lines)


# -- .npy volumes that are not real numbers (cases 7, 8) -------------------------------------

def test_complex_object_structured_and_non_finite_npy_are_refused(tmp_path):
    grid = VolumeGrid((3, 3, 3), (1.0, 1.0, 1.0))
    np.save(tmp_path / "complex.npy", np.ones((3, 3, 3)) * (1 + 2j))
    with warnings.catch_warnings():
        warnings.simplefilter("error")                    # no numpy ComplexWarning on the way
        with pytest.raises(FileFormatError, match=r"complex\.npy: complex values.*give the real emission"):
            read_volume_on_grid(tmp_path / "complex.npy", grid)
    np.save(tmp_path / "object.npy", np.empty((3, 3, 3), dtype=object), allow_pickle=True)
    with pytest.raises(FileFormatError, match=r"object\.npy: holds Python objects \(dtype object\)"):
        read_volume_on_grid(tmp_path / "object.npy", grid)
    np.save(tmp_path / "struct.npy", np.zeros((3, 3, 3), dtype=[("a", "f4"), ("b", "f4")]))
    with pytest.raises(FileFormatError, match=r"struct\.npy: a structured array \(fields \['a', 'b'\]\)"):
        read_volume_on_grid(tmp_path / "struct.npy", grid)
    inf = np.ones((3, 3, 3))
    inf[0, 1, 2] = -np.inf
    np.save(tmp_path / "inf.npy", inf)
    with pytest.raises(FileFormatError, match=r"inf\.npy: 1 NaN/inf voxel\(s\), first at index \(0, 1, 2\)"):
        read_volume_on_grid(tmp_path / "inf.npy", grid)
    np.savez(tmp_path / "archive.npz", x=np.ones((3, 3, 3)))
    (tmp_path / "archive.npz").rename(tmp_path / "archive.npy")
    with pytest.raises(FileFormatError, match=r"archive\.npy: a \.npz archive"):
        read_volume_on_grid(tmp_path / "archive.npy", grid)
    np.save(tmp_path / "wrong.npy", np.ones((3, 3, 4)))
    with pytest.raises(FileFormatError, match=r"shape \(3, 3, 4\) is not \[volume\]\.shape \(3, 3, 3\)"):
        read_volume_on_grid(tmp_path / "wrong.npy", grid)


def test_volume_that_would_overflow_float32_is_refused(tmp_path):
    sc = Scene.from_dict(small_scene(shape=(4, 4, 4), voxel=25.0))
    np.save(tmp_path / "huge.npy", np.full((4, 4, 4), 1e38))
    with pytest.raises(FileFormatError, match=r"huge\.npy: emission values up to 1e\+38.*overflow.*float32"):
        source_volume(sc, tmp_path / "huge.npy")


# -- scene files that are not UTF-8 text --------------------------------------------

def test_latin1_binary_and_folder_scene_files(tmp_path, capsys):
    text = Scene.from_dict(small_scene(shape=(4, 4, 4), voxel=25.0)).to_toml()
    (tmp_path / "latin1.toml").write_bytes(("# Flamme à Zürich\n" + text).encode("latin-1"))
    with pytest.raises(SceneError, match=r"latin1\.toml: not UTF-8 text \(byte 0xe0 at line 1\).*re-save it as UTF-8"):
        Scene.load(tmp_path / "latin1.toml")
    (tmp_path / "binary.toml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR")
    with pytest.raises(SceneError, match=r"binary\.toml: not a text file \(a NUL byte at offset 8\)"):
        Scene.load(tmp_path / "binary.toml")
    (tmp_path / "folder.toml").mkdir()
    with pytest.raises(SceneError, match=r"folder\.toml' is a folder"):
        Scene.load(tmp_path / "folder.toml")
    (tmp_path / "bom.toml").write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert Scene.load(tmp_path / "bom.toml").to_toml() == text             # a UTF-8 byte-order mark is fine
    from flame_tomography.backend.cli.main import main
    for name in ("latin1.toml", "binary.toml", "folder.toml"):
        assert main(["simulate", str(tmp_path / name), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and name in err and "Traceback" not in err


# -- images by channel --------------------------------------------------------------

def write_channels(path, data: np.ndarray, names, fmt):
    """An image of several channels written with OpenImageIO as stored (no scaling)."""
    oiio = _oiio()
    rows, cols, ch = data.shape
    spec = oiio.ImageSpec(cols, rows, ch, fmt)
    spec.channelnames = tuple(names)
    if "A" in names:
        spec.alpha_channel = list(names).index("A")
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec) and out.write_image(np.ascontiguousarray(data))
    out.close()


def rgba(rows=16, cols=16, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(1, 200, (rows, cols, 4)).astype(np.uint8)


def test_rgba_png_needs_a_channel_and_alpha_is_never_used(tmp_path):
    data = rgba()
    data[:, :, 3] = 255                                   # an opaque alpha: the old constant offset
    write_channels(tmp_path / "a.png", data, ("R", "G", "B", "A"), "uint8")
    sc = Scene.from_dict(small_scene(image="a.png"), base_dir=tmp_path)
    with pytest.raises(MeasurementError, match=r"camera 'a': image: .*a\.png: 3 colour channels \(R, G, B, A\) "
                                               r"and no channel chosen: set \[camera.measurement\] channel"):
        load_measurements(sc)
    sc = Scene.from_dict(small_scene(image="a.png", channel="G"), base_dir=tmp_path)
    np.testing.assert_array_equal(load_measurements(sc)["a"].image, data[:, :, 1].astype(np.float32))
    with pytest.raises(FileFormatError, match=r"channel 'A' is the alpha channel; alpha is never a measurement"):
        read_image(tmp_path / "a.png", 3)
    grey_alpha = data[:, :, [0, 3]]
    write_channels(tmp_path / "ya.png", grey_alpha, ("Y", "A"), "uint8")
    np.testing.assert_array_equal(read_image(tmp_path / "ya.png"), grey_alpha[:, :, 0].astype(np.float32))


def test_rgb_exr_with_and_without_channel(tmp_path):
    rgb = np.random.default_rng(4).random((16, 16, 3)).astype(np.float32) + 0.1
    write_channels(tmp_path / "a.exr", rgb, ("R", "G", "B"), "float")
    with pytest.raises(FileFormatError, match=r"a\.exr: 3 colour channels \(R, G, B\) and no channel chosen"):
        read_image(tmp_path / "a.exr")
    sc = Scene.from_dict(small_scene(image="a.exr", channel="R"), base_dir=tmp_path)
    np.testing.assert_array_equal(load_measurements(sc)["a"].image, rgb[:, :, 0])         # not divided by 3
    sc = Scene.from_dict(small_scene(image="a.exr", bayer="blue"), base_dir=tmp_path)   # bayer: that colour
    m = load_measurements(sc)["a"]
    np.testing.assert_array_equal(m.image[1::2, 1::2], rgb[1::2, 1::2, 2])
    write_image(tmp_path / "mono.exr", rgb[:, :, 1])
    with pytest.raises(FileFormatError, match=r"mono\.exr: no channel 'G' \(channels: Y\)"):
        read_image(tmp_path / "mono.exr", "G")


def test_channel_is_a_scene_key(tmp_path):
    sc = Scene.from_dict(small_scene(image="a.exr", channel="B"), base_dir=tmp_path)
    assert sc.measurements["a"].channel == "B"
    assert sc.to_dict()["camera"][0]["measurement"]["channel"] == "B"
    with pytest.raises(SceneError, match=r"camera\[a\]\.measurement\.channel = 'A': expected one of 'R', 'G', 'B'"):
        Scene.from_dict(small_scene(image="a.exr", channel="A"))


def test_folder_named_like_an_image_is_an_error_not_a_fallback(tmp_path):
    sc = Scene.from_dict(small_scene())
    images = tmp_path / "images"
    (images / "a.exr").mkdir(parents=True)
    write_image(images / "a.png", np.ones((16, 16)))
    with pytest.raises(MeasurementError, match=r"camera 'a': '.*a\.exr' is a folder, not an image file"):
        load_measurements(sc, images)
    sc = Scene.from_dict(small_scene(image="images/a.exr"), base_dir=tmp_path)
    with pytest.raises(MeasurementError, match=r"camera 'a': \[camera.measurement\].image = 'images/a.exr': "
                                               r"'.*a\.exr' is a folder, not a file"):
        load_measurements(sc)
    with pytest.raises(FileFormatError, match=r"a\.exr' is a folder, not a file"):
        read_image(images / "a.exr")


def test_images_that_would_overflow_float32_are_refused():
    sc = Scene.from_dict(small_scene())
    y = np.random.default_rng(5).random((16, 16)).astype(np.float32) + 0.5
    assert prepare(sc, {"a": y * 1e12})["a"].image.max() > 1e11              # large but safe
    with pytest.raises(MeasurementError, match=r"camera 'a': image <array> is too large for the solver's float32 "
                                               r"arithmetic: values up to 1\.\d+e\+38 .*divide every camera's images"):
        prepare(sc, {"a": y * 1e38})


def test_empty_and_text_npy_files_are_one_line_errors(tmp_path):
    (tmp_path / "empty.npy").write_bytes(b"")
    (tmp_path / "text.npy").write_text("1 2 3\n")
    with pytest.raises(FileFormatError, match=r"empty\.npy: not a \.npy file \(empty\)"):
        read_volume(tmp_path / "empty.npy")
    with pytest.raises(FileFormatError, match=r"text\.npy: not a \.npy file \(no numpy header\)"):
        read_volume(tmp_path / "text.npy")
    (tmp_path / "cut.npy").write_bytes((lambda b: b[:len(b) // 2])(_npy_bytes(np.ones((4, 4, 4)))))
    with pytest.raises(FileFormatError, match=r"cut\.npy: not a readable \.npy file"):
        read_volume(tmp_path / "cut.npy")


def _npy_bytes(a):
    import io
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()
