"""File formats by round trip; simulate's outputs; the no-OpenCL message."""
import json

import numpy as np
import pytest

from flame_tomography.backend import Scene
from flame_tomography.backend.files.io import (
    FileFormatError,
    openvdb_module,
    read_image,
    read_vdb,
    read_volume,
    write_figure,
    write_image,
    write_npy,
    write_vdb,
)


def asymmetric(rows=5, cols=7):
    return (np.arange(rows * cols, dtype=np.float32).reshape(rows, cols) + 0.25) / 3.0


@pytest.mark.parametrize("ext", [".exr", ".tif"])
def test_float_images_round_trip_exactly(tmp_path, ext):
    img = asymmetric()
    write_image(tmp_path / f"a{ext}", img)
    back = read_image(tmp_path / f"a{ext}")
    assert back.shape == img.shape and back.dtype == np.float32
    assert np.array_equal(back, img)


def test_png_preview_round_trip_to_16_bit(tmp_path):
    img = asymmetric()
    write_image(tmp_path / "a.png", img)
    back = read_image(tmp_path / "a.png")
    assert back.shape == img.shape
    assert np.allclose(back / 65535.0 * img.max(), img, atol=img.max() / 65535.0)


def test_unknown_image_extension(tmp_path):
    with pytest.raises(FileFormatError, match="unsupported image extension"):
        write_image(tmp_path / "a.jpg2", asymmetric())


def test_npy_volume_round_trip(tmp_path):
    x = np.random.default_rng(0).random((3, 4, 5))
    np.save(tmp_path / "v.npy", x)
    assert np.array_equal(read_volume(tmp_path / "v.npy"), x)
    write_npy(tmp_path / "sub" / "w.npy", x.astype(np.float32))          # atomic, makes the folder
    assert np.array_equal(np.load(tmp_path / "sub" / "w.npy"), x.astype(np.float32))
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["w.npy"]   # no temporary file left


def test_write_figure_png(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(2, 1))
    ax.plot([0, 1], [1, 0])
    write_figure(tmp_path / "f.png", fig, dpi=50)
    plt.close(fig)
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["f.png"]


@pytest.mark.skipif(openvdb_module() is None, reason="no openvdb module (bpy wheel not installed)")
def test_vdb_round_trip_with_mm_transform(tmp_path):
    x = np.random.default_rng(1).random((4, 5, 6)).astype(np.float32) + 0.1
    assert write_vdb(tmp_path / "v.vdb", x, (1.0, 2.0, 0.5), (10.0, -5.0, 3.0))
    back, vs, center = read_vdb(tmp_path / "v.vdb", "emission")
    assert np.array_equal(back, x)
    assert np.allclose(vs, (1.0, 2.0, 0.5)) and np.allclose(center, (10.0, -5.0, 3.0))


def test_simulate_cli_writes_images_and_manifest(tmp_path, capsys):
    import scenes

    from flame_tomography.backend.cli.main import main
    sc = Scene.from_dict(scenes.scene(scenes.single_lens("a", pixels=24), scenes.plenoptic("b", pixels=32, k=2),
                                      shape=(6, 6, 6)))
    path = tmp_path / "s.toml"
    sc.save(path)
    out = tmp_path / "out"
    assert main(["simulate", str(path), "--out", str(out), "--quiet", "--noise", "1e6,2,7"]) == 0
    man = json.loads((out / "manifest.json").read_text())
    assert [c["name"] for c in man["cameras"]] == ["a", "b"]
    for c in man["cameras"]:
        img = read_image(out / c["image"])
        assert img.shape == tuple(c["shape"]) and np.isclose(img.sum(), c["sum"], rtol=1e-5)
        assert (out / c["preview"]).exists()
    assert str(out / "a.exr") in capsys.readouterr().out


def test_simulate_is_image_volume_of_the_source_volume():
    """One simulation path: ``simulate`` images the source volume through ``image_volume``;
    a volume on a refined grid is imaged on that grid (the factor read from its shape)."""
    import scenes

    from flame_tomography.backend.simulate import Noise, image_volume, simulate, source_volume
    d = scenes.scene(scenes.single_lens("a", pixels=16, pitch=0.1, k=2), shape=(6, 6, 6), voxel=6.0)
    d["phantom"]["supersample"] = 2
    sc = Scene.from_dict(d)
    x, grid = source_volume(sc)
    assert x.shape == (12, 12, 12) and grid == sc.volume.refined(2)
    images, timings = simulate(sc, backend="numpy")
    again, _ = image_volume(sc, x, backend="numpy")                  # grid from the shape
    assert set(timings["a"]) == {"setup_s", "forward_s"} and images["a"].dtype == np.float32
    np.testing.assert_array_equal(images["a"], again["a"])
    noisy, _ = simulate(sc, noise=Noise(1e4, seed=3), backend="numpy")
    noisy_again, _ = image_volume(sc, x, grid, Noise(1e4, seed=3), backend="numpy")
    np.testing.assert_array_equal(noisy["a"], noisy_again["a"])
    assert not np.array_equal(noisy["a"], images["a"])


