"""``calibrate``'s arguments and output folder are checked before an image is read (each
refusal one ``error:`` line, exit status 2, nothing written), and its files are written as
one set (backend/files/output_set.py).  Images: tests/microlens/analytic.py."""
from __future__ import annotations

import json
import sys

import analytic
import pytest
from reliability.reliability_helpers import tmpfs

from flame_tomography.backend.calibration import microlens as microlens_calibration
from flame_tomography.backend.cli.main import main
from flame_tomography.oracles.raw_camera import write_tiff16


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("white")
    raw, _ = analytic.white(seed=3)
    write_tiff16(root / "white.tif", raw << 4)
    (root / "scene.toml").write_text(open(analytic.SCENE).read())
    return root


@pytest.fixture
def no_images(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("an image was read before the refusal")
    monkeypatch.setattr(microlens_calibration, "raw_frame", refuse)


def _argv(files, *extra, out=None):
    return ["calibrate", str(files / "white.tif"), "--scene", str(files / "scene.toml"), "--camera", "plenoptic",
            "--quiet", *map(str, extra)] + (["--out", str(out)] if out is not None else [])


def _one_line(capsys, *words) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, err
    return err


def _listing(folder) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_a_dark_level_that_is_no_finite_number(files, capsys, no_images, value):
    before = _listing(files)
    with pytest.raises(SystemExit) as e:
        main(_argv(files, f"--dark={value}"))
    assert e.value.code == 2
    _one_line(capsys, "argument --dark", "the dark level must be a finite number", repr(value))
    assert _listing(files) == before


@pytest.mark.parametrize("value", ["-743", "0", "nan", "inf", "far"])
def test_a_target_distance_that_is_no_positive_distance(files, capsys, no_images, value):
    before = _listing(files)
    with pytest.raises(SystemExit) as e:
        main(_argv(files, "--target", files / "white.tif", "--target-distance", value))
    assert e.value.code == 2
    err = _one_line(capsys, "argument --target-distance", "must be a positive distance in mm", repr(value))
    assert "needs --target-distance" not in err
    assert _listing(files) == before


def test_a_target_nearer_than_the_focal_length(files, capsys, no_images):
    assert main(_argv(files, "--target", files / "white.tif", "--target-distance", "50")) == 2
    _one_line(capsys, "--target-distance 50", "beyond the main lens's focal length (105.0 mm)")


def test_missing_files_are_named(files, capsys, no_images):
    assert main(_argv(files, "--dark", files / "nosuch.tif")) == 2
    _one_line(capsys, "--dark", "nosuch.tif", "does not exist", "constant dark level")
    assert main(["calibrate", str(files / "nosuch.tif"), "--scene", str(files / "scene.toml"), "--camera",
                 "plenoptic", "--quiet"]) == 2
    _one_line(capsys, "white image", "nosuch.tif", "does not exist")


def test_out_checked_before_any_image(files, tmp_path, capsys, no_images):
    before = (files / "scene.toml").read_bytes()
    assert main(_argv(files, out=files / "." / "scene.toml")) == 2
    _one_line(capsys, "is the input scene")
    assert (files / "scene.toml").read_bytes() == before
    assert main(_argv(files, out=tmp_path)) == 2
    _one_line(capsys, "is a folder; it must be a .toml file path")
    assert main(_argv(files, out=files / "white.tif" / "c.toml")) == 2
    _one_line(capsys, "is a file, not a folder")
    assert _listing(tmp_path) == []


@pytest.mark.skipif(sys.platform != "linux", reason="tmpfs is Linux")
def test_a_read_only_out_before_any_image(files, tmp_path, capsys, no_images):
    with tmpfs(tmp_path / "ro", "1m", "ro") as ro:
        assert main(_argv(files, out=ro / "c.toml")) == 2
        _one_line(capsys, "cannot write there (Read-only file system)")


def test_the_files_are_one_set(files, tmp_path, capsys):
    out = tmp_path / "cal"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / "c_calibration").mkdir()
    (out / "c_calibration" / "left_white.png").write_bytes(b"an old set's member")
    assert main(_argv(files, "--dark", "64", out=out / "c.toml")) == 0
    assert "scene: " in capsys.readouterr().out
    # the old set's member goes, the user's file stays, no lock or staging is left
    assert _listing(out) == ["c.toml", "c_calibration", "c_calibration/plenoptic_weights.exr",
                             "c_calibration/plenoptic_white.png", "c_calibration/report.json", "notes.txt"]
    report = json.loads((out / "c_calibration" / "report.json").read_text())
    assert report["scene"]["output"] == str(out / "c.toml")
