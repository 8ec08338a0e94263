"""Bad scene files and inputs get clear errors naming what is wrong."""
import copy

import numpy as np
import pytest
import scenes

from flame_tomography.backend import Scene, SceneError
from flame_tomography.backend.files.io import FileFormatError, read_volume
from flame_tomography.backend.simulate import simulate

BASE = scenes.scene(scenes.single_lens(), scenes.plenoptic())


def mutate(path, value):
    d = copy.deepcopy(BASE)
    node = d
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


@pytest.mark.parametrize("path,value,needle", [
    (("volume", "shape"), [10, 10], "volume.shape"),
    (("volume", "shape"), [10, 0, 10], "volume.shape"),
    (("volume", "voxel_size"), [1, -1, 1], "volume.voxel_size"),
    (("volume", "sahpe"), [1, 1, 1], "did you mean 'shape'"),
    (("volume", "shape"), KeyError, "volume.shape: missing"),
    (("camera", 0, "kind"), "pinhole", "camera[cam].kind"),
    (("camera", 0, "lens", "focal_length"), 0.0, "camera[cam].lens.focal_length"),
    (("camera", 0, "lens", "radius"), "big", "camera[cam].lens.radius"),
    (("camera", 0, "detector", "pixels"), [10.5, 10], "camera[cam].detector.pixels"),
    (("camera", 0, "detector", "distance"), -31.3, "camera[cam].detector.distance"),
    (("camera", 0, "detector", "pitch"), float("nan"), "camera[cam].detector.pitch"),
    (("camera", 0, "look_at"), None, "camera[cam].look_at"),
    (("camera", 0, "up"), [0.0, 0.0, 1.0], "camera[cam].up"),
    (("camera", 0, "model", "angular_basis"), "gauss", "camera[cam].model.angular_basis"),
    (("camera", 0, "model", "angular_samples"), [0, 4], "angular_samples"),
    (("camera", 0, "lense"), {}, "did you mean 'lens'"),
    (("camera", 1, "microlens_array", "focal_lengths"), [3.0, 0.0], "focal_lengths"),
    (("camera", 1, "microlens_array", "pattern"), "square", "microlens_array.pattern"),
    (("camera", 1, "microlens_array", "pitch"), 0.1, "lenslets would overlap"),
    (("camera", 1, "microlens_array", "distance_from_lens"), 0.0, "distance_from_lens"),
    (("camera", 0, "position"), [0.0, 0.0, 10.0], "behind the main lens"),
    (("camera", 0, "position"), [0.0, 0.0, 10.0], "move the camera back"),
    (("camera", 0, "look_at"), [0.0, 0.0, -2000.0], "aim it at the volume (look_at)"),
    (("camera", 0, "lens"), {"focal_lenght": 30.0, "radius": 5.0},
     "camera[cam].lens.focal_lenght: unknown key (did you mean 'focal_length'?)"),
    (("volume",), {"shpe": [4, 4, 4], "voxel_size": [1, 1, 1]}, "volume.shpe: unknown key (did you mean 'shape'?)"),
    (("camera",), [], "[[camera]]"),
])
def test_invalid_field_names_key_value_and_expectation(path, value, needle):
    with pytest.raises(SceneError) as err:
        Scene.from_dict(mutate(path, value))
    assert needle in str(err.value)


def test_duplicate_camera_names():
    d = scenes.scene(scenes.single_lens("a"), scenes.single_lens("a"))
    with pytest.raises(SceneError, match="unique"):
        Scene.from_dict(d)


def test_missing_scene_file(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        Scene.load(tmp_path / "nope.toml")


def test_invalid_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[volume\nshape = 3")
    with pytest.raises(SceneError, match="not valid TOML"):
        Scene.load(p)


def test_round_trip_to_toml(tmp_path):
    sc = Scene.from_dict(BASE)
    p = tmp_path / "s.toml"
    sc.save(p)
    again = Scene.load(p)
    assert again.to_dict() == sc.to_dict()


def test_volume_file_errors(tmp_path):
    sc = Scene.from_dict(BASE)
    bad = np.ones(sc.volume.shape)
    bad[1, 2, 3] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    with pytest.raises(FileFormatError, match=r"NaN.*\(1, 2, 3\)"):
        read_volume(tmp_path / "nan.npy")
    np.save(tmp_path / "empty.npy", np.zeros(sc.volume.shape))
    with pytest.raises(FileFormatError, match="empty"):
        simulate(sc, tmp_path / "empty.npy", backend="numpy")
    np.save(tmp_path / "shape.npy", np.ones((5, 5, 5)))
    with pytest.raises(FileFormatError, match="integer multiple"):
        simulate(sc, tmp_path / "shape.npy", backend="numpy")
    with pytest.raises(FileFormatError, match="does not exist"):
        simulate(sc, tmp_path / "missing.npy", backend="numpy")


def test_conjugate_plane_rejected():
    from flame_tomography.backend.model.lightfield import basis_volume
    with pytest.raises(ValueError, match="conjugate"):
        basis_volume(0.01, 1.0, 0.0)


def test_pointing_away_is_not_told_to_move_away():
    with pytest.raises(SceneError) as err:
        Scene.from_dict(mutate(("camera", 0, "look_at"), [0.0, 0.0, -2000.0]))
    assert "the volume is behind the camera" in str(err.value) and "move the camera" not in str(err.value)


def test_missing_required_key_without_a_typo_is_still_missing():
    with pytest.raises(SceneError, match=r"^camera\[cam\]\.lens\.focal_length: missing \(required\)$"):
        Scene.from_dict(mutate(("camera", 0, "lens"), {"radius": 5.0}))
    # a present, known key close to the missing one is not taken for a typo
    d = mutate(("camera", 1, "microlens_array", "distance_from_lens"), KeyError)
    with pytest.raises(SceneError, match=r"microlens_array\.distance_from_lens: missing \(required\)$"):
        Scene.from_dict(d)


def test_cli_reports_errors_without_traceback(tmp_path, capsys):
    from flame_tomography.backend.cli.main import main
    p = tmp_path / "s.toml"
    p.write_text('[volume]\nshape = [4, 4, 4]\nvoxel_size = [1, 1, 1]\nshaep = 1\n')
    assert main(["simulate", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "volume.shaep" in err and "Traceback" not in err
