"""No traceback for ordinary input (--noise, study sizes, the last-resort
handler), warnings for degenerate results, and messages that point at the real fault."""
import json
import warnings

import numpy as np
import pytest
import scenes

from flame_tomography.backend import Scene, SceneError
from flame_tomography.backend.cli import check as check_verb
from flame_tomography.backend.cli import main as cli
from flame_tomography.backend.cli.main import main
from flame_tomography.backend.cli.simulate import parse_noise
from flame_tomography.backend.measurements.images import MeasurementWarning, prepare
from flame_tomography.backend.simulate import Noise, SimulationWarning, image_volume


def _scene_file(tmp_path, d=None, name="s.toml"):
    d = d or scenes.scene(scenes.single_lens(pixels=16, pitch=0.2, k=2), shape=(6, 6, 6), voxel=5.0)
    path = tmp_path / name
    path.write_text(Scene.from_dict(d).to_toml())
    return path


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


# -- --noise and study sizes, refused by argparse with one line ---------------------------

@pytest.mark.parametrize("noise,part", [
    ("nan", "PHOTONS"), ("inf", "PHOTONS"), ("-5", "PHOTONS"), ("0", "PHOTONS"), ("x", "PHOTONS"),
    ("100,inf", "READ"), ("100,nan", "READ"), ("100,-1", "READ"),
    ("100,0,1.7", "SEED"), ("100,0,-1", "SEED"), ("100,0,nan", "SEED"), ("100,0,inf", "SEED"),
    ("100,0,1e3", "SEED"), ("1,2,3,4", "expected"), ("", "PHOTONS"),
])
def test_noise_refused_with_one_line(noise, part, tmp_path, capsys):
    path = _scene_file(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["simulate", str(path), "--noise", noise, "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    err = _one_error_line(capsys)
    assert err.startswith("error: flame-tomography simulate: argument --noise: ")
    assert f"--noise {noise!r}" in err and part in err
    assert not (tmp_path / "o").exists()


def test_noise_accepted_and_the_seed_kept_exactly():
    n = parse_noise("100, 2.5, 7")
    assert (n.photons_per_unit, n.read_noise, n.seed) == (100.0, 2.5, 7)
    assert parse_noise("50") == Noise(50.0, 0.0, 0)


@pytest.mark.parametrize("bad", [dict(photons_per_unit=float("nan")), dict(photons_per_unit=1, read_noise=float("inf")),
                                 dict(photons_per_unit=1, seed=1.7), dict(photons_per_unit=1, seed=-1)])
def test_noise_api_refuses_what_the_cli_refuses(bad):
    with pytest.raises(SceneError, match="noise"):
        Noise(**bad)


def test_huge_photon_counts_do_not_crash_the_sampler():
    y = Noise(1e20).apply(np.array([[1.0, 0.0], [2.0, np.inf]]), np.random.default_rng(0))
    assert np.isfinite(y).all() and abs(y[0, 0] - 1.0) < 1e-6 and y[1, 1] == 0


@pytest.mark.parametrize("args", [["--sizes", "0"], ["--sizes", "4", "-2"], ["--reference", "0"],
                                  ["--sizes", "two"]])
def test_study_angular_sizes_refused(args, tmp_path, capsys):
    path = _scene_file(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["study", "angular", str(path), "--out", str(tmp_path / "o"), *args])
    assert e.value.code == 2
    err = _one_error_line(capsys)
    assert "expected an integer >= 1" in err and err.startswith("error: flame-tomography study angular: ")
    from flame_tomography.experiments.studies import angular_study
    with pytest.raises(SceneError, match="integers >= 1"):
        angular_study(Scene.load(path), sizes=(0,), out_dir=tmp_path / "o")


# -- the last-resort handler -----------------------------------------------------------------------

def test_internal_error_is_one_line_and_status_3(tmp_path, capsys, monkeypatch):
    def broken(args):
        raise ZeroDivisionError("a bug\non two lines")
    monkeypatch.setattr(check_verb, "cmd_check", broken)
    path = _scene_file(tmp_path)
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    assert main(["check", str(path)]) == cli.EXIT_INTERNAL == 3
    line = _one_error_line(capsys)
    assert line.startswith("internal error: ZeroDivisionError: a bug on two lines; please report it at")
    assert "with the command you ran" in line and "FLAME_TOMO_DEBUG=1" in line
    monkeypatch.setenv(cli.DEBUG_ENV, "1")
    assert main(["check", str(path)]) == 3
    err = capsys.readouterr().err
    assert "Traceback" in err and "ZeroDivisionError" in err


def test_os_and_memory_errors_are_input_errors(tmp_path, capsys, monkeypatch):
    path = _scene_file(tmp_path)

    def full(args):
        raise OSError(28, "No space left on device", str(tmp_path / "o" / "left.exr"))
    monkeypatch.setattr(check_verb, "cmd_check", full)
    assert main(["check", str(path)]) == 2
    assert _one_error_line(capsys) == f"error: {tmp_path / 'o' / 'left.exr'}: No space left on device"

    def memory(args):
        raise MemoryError()
    monkeypatch.setattr(check_verb, "cmd_check", memory)
    assert main(["check", str(path)]) == 2
    assert "not enough memory" in _one_error_line(capsys)


def test_keyboard_interrupt_is_cancelled_130(tmp_path, capsys, monkeypatch):
    def interrupted(args):
        raise KeyboardInterrupt
    monkeypatch.setattr(check_verb, "cmd_check", interrupted)
    assert main(["check", str(_scene_file(tmp_path))]) == 130
    assert _one_error_line(capsys) == "cancelled"


@pytest.mark.parametrize("content", [b"\xff\xfe\x00binary\x00",
                                     "[volume]\nshape = [4, 4, 4] # caf\xe9\n".encode("latin-1")])
def test_scene_that_is_not_text(content, tmp_path, capsys):
    p = tmp_path / "bin.toml"
    p.write_bytes(content)
    assert main(["check", str(p)]) == 2
    assert str(p) in _one_error_line(capsys)


def test_scene_that_is_a_folder(tmp_path, capsys):
    assert main(["check", str(tmp_path)]) == 2
    assert str(tmp_path) in _one_error_line(capsys)


# -- the check verb ----------------------------------------------------------------------------------

def test_check_verb(tmp_path, capsys):
    d = scenes.scene(scenes.single_lens(pixels=4), shape=(10, 10, 10), voxel=1.0)   # a narrow camera
    path = _scene_file(tmp_path, d)
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr()
    assert f"{path}: valid; 1 camera(s)" in out.out and "model about" in out.out
    assert "warning: cam: the field of view" in out.out and out.err == ""


# -- warnings for degenerate results -----------------------------------------------------------

def _away_scene():
    cam = scenes.single_lens(pixels=16, pitch=0.2, k=2)
    cam["look_at"] = [400.0, 0.0, 0.0]                 # the volume is far outside the field of view
    return scenes.scene(cam, shape=(6, 6, 6), voxel=5.0)


def test_volume_outside_the_field_of_view_warns(tmp_path, capsys):
    path = _scene_file(tmp_path, _away_scene())
    out = tmp_path / "o"
    assert main(["simulate", str(path), "--out", str(out), "--backend", "numpy", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning: cam: the volume is outside the field of view" in err
    assert "warning: cam: the simulated image is all zero" in err and "look_at" in err
    manifest = json.loads((out / "manifest.json").read_text())
    assert any("all zero" in w for w in manifest["warnings"])
    assert any("outside the field of view" in w for w in manifest["warnings"])


def test_simulate_api_warns_for_all_zero_and_overflow():
    sc = Scene.from_dict(_away_scene())
    x = np.ones(sc.volume.shape)
    with pytest.warns(SimulationWarning, match="all zero"):
        image_volume(sc, x, backend="numpy")
    ok = Scene.from_dict(scenes.scene(scenes.single_lens(pixels=16, pitch=0.2, k=2), shape=(6, 6, 6), voxel=5.0))
    with pytest.warns(SimulationWarning, match="non-finite"):
        image_volume(ok, np.full(ok.volume.shape, 1e300), backend="numpy")
    with warnings.catch_warnings():
        warnings.simplefilter("error", SimulationWarning)
        image_volume(ok, x, backend="numpy")          # a good image: no warning


def test_all_negative_camera_warns():
    sc = Scene.from_dict(scenes.scene(scenes.single_lens(pixels=8, pitch=0.2, k=2), shape=(6, 6, 6), voxel=5.0))
    with pytest.warns(MeasurementWarning, match="no positive pixel.*pull the volume to zero"):
        data = prepare(sc, {"cam": -np.ones((8, 8))})
    assert "allow" not in data["cam"].warnings[0]       # accepting negative pixels is the default
    assert data["cam"].warnings and data["cam"].warnings[0] in data["cam"].notes
    from flame_tomography.backend.solver import build_problem
    problem = build_problem(sc, data, backend="numpy", relative=False)
    assert any("no positive pixel" in w for w in problem.info()["warnings"])


def test_camera_that_sees_nothing_is_in_the_report():
    sc = Scene.from_dict(_away_scene())
    from flame_tomography.backend.solver import build_problem
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        problem = build_problem(sc, {"cam": np.ones((16, 16))}, backend="numpy", relative=False)
    problem.setup_majorizers()
    assert any("sees no voxel" in w for w in problem.info()["warnings"])


# -- messages that point at the real fault ------------------------------------------------------

def test_camera_pointing_away_is_told_to_aim_it():
    d = scenes.scene(scenes.single_lens(), shape=(10, 10, 10), voxel=1.0)
    d["camera"][0]["look_at"] = [0.0, 0.0, -2000.0]            # behind the camera, looking away
    with pytest.raises(SceneError) as e:
        Scene.from_dict(d)
    msg = str(e.value)
    assert "the volume is behind the camera" in msg and "aim it at the volume (look_at)" in msg
    assert "move the camera" not in msg
    d["camera"][0]["look_at"] = [0.0, 0.0, 0.0]
    d["camera"][0]["position"] = [0.0, 0.0, -3.0]               # inside the box
    with pytest.raises(SceneError, match="reaches behind the main lens.*move the camera back"):
        Scene.from_dict(d)


def test_typo_of_a_required_key_names_the_typo(tmp_path, capsys):
    d = scenes.scene(scenes.single_lens(), shape=(10, 10, 10), voxel=1.0)
    d["camera"][0]["lens"]["focal_lenght"] = d["camera"][0]["lens"].pop("focal_length")
    with pytest.raises(SceneError) as e:
        Scene.from_dict(d)
    assert str(e.value).startswith("camera[cam].lens.focal_lenght: unknown key (did you mean 'focal_length'?)")
    assert "focal_length is missing (required)" in str(e.value)
