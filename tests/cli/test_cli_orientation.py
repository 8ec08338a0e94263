"""``[camera.measurement] orientation`` through the command line: a word that does not exist
is one ``error:`` line naming the key, the value and the words there are (exit status 2)."""
import scenes

from flame_tomography.backend.cli.main import main
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.scene.schema import ORIENTATIONS


def _scene_file(tmp_path, orientation):
    d = scenes.scene(scenes.single_lens("side", pixels=16, pitch=0.1, k=2), shape=(8, 8, 8), voxel=6.0)
    d["camera"][0]["measurement"] = {"image": "side.exr", "orientation": "flip_rows"}
    text = Scene.from_dict(d).to_toml()
    assert text.count('"flip_rows"') == 1
    path = tmp_path / "scene.toml"
    path.write_text(text.replace('"flip_rows"', f'"{orientation}"'))
    return path


def test_unknown_orientation_word_is_one_line(tmp_path, capsys):
    for verb in (["check"], ["reconstruct", "--out", str(tmp_path / "out")]):
        assert main([verb[0], str(_scene_file(tmp_path, "sideways")), *verb[1:]]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("error: ")
        assert "camera[side].measurement.orientation" in err and "'sideways'" in err
        assert all(word in err for word in ORIENTATIONS), err
    assert not (tmp_path / "out").exists()


def test_every_orientation_word_is_accepted(tmp_path, capsys):
    for word in ORIENTATIONS:
        assert main(["check", str(_scene_file(tmp_path, word))]) == 0, capsys.readouterr().err
