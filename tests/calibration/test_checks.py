"""``calibrate-cameras`` refuses what cannot be a calibration (backend/calibration/plausibility.py:
``check_target_in_view``, ``check_plausible``) and writes its outputs as one set
(backend/files/output_set.py), checked before any image is read: each refusal is one ``error:``
line, exit status 2, and the output folder as it was.  Images: the tests' ray caster
(tests/target_render.py) at 128² pixels."""
from __future__ import annotations

import copy
import dataclasses
import json
import sys

import numpy as np
import pytest
from calib_setup import COARSE_BOARD, ideal_lab, render_all, target_table, write_target
from reliability.reliability_helpers import tmpfs, tree

from flame_tomography.backend.calibration import corners, plenoptic_poses
from flame_tomography.backend.calibration.camera_calibration import CameraCalibration
from flame_tomography.backend.calibration.plausibility import MAX_MOVE_FRACTION, check_plausible
from flame_tomography.backend.calibration.pose_geometry import CalibrationError, perturbed_pose
from flame_tomography.backend.calibration.target import parse_target
from flame_tomography.backend.cli.main import main
from flame_tomography.backend.scene.scene import Scene

pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    root = tmp_path_factory.mktemp("checks")
    return {"root": root, "nominal": ideal_lab(root, 128, noise=0.01, ss=4)}


def _run(root, *extra, target="target.toml", out="out/calibrated.toml", images="images", scene="scene.toml"):
    return main(["calibrate-cameras", str(root / scene), "--images", str(root / images), "--target",
                 str(root / target), "--out", str(root / out), *map(str, extra)])


def _one_line(capsys, *words) -> str:
    err = "".join(ln for ln in capsys.readouterr().err.splitlines(keepends=True) if not ln.startswith("warning: "))
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, err
    return err


@pytest.fixture
def no_images(monkeypatch):
    """No image may be read (the refusal comes first)."""
    def refuse(*a, **k):
        raise AssertionError("an image was read before the refusal")
    monkeypatch.setattr(corners, "read_grey", refuse)
    monkeypatch.setattr(corners, "detect_corners", refuse)
    monkeypatch.setattr(plenoptic_poses, "detect_corners", refuse)


# -- the target file against the nominal scene (before any image) -------------------------------

def test_a_target_behind_the_cameras_is_refused_before_any_image(lab, capsys, no_images):
    root = lab["root"]
    write_target(root / "behind.toml", target_table(dict(COARSE_BOARD, center=[0.0, 0.0, -1500.0])))
    assert _run(root, target="behind.toml", out="behind/out.toml") == 2
    _one_line(capsys, "behind.toml", "[target] center = [0.0, 0.0, -1500.0]", "behind camera 'center'",
              "world position")
    assert not (root / "behind").exists()


def test_a_board_seen_from_its_back_is_refused(lab, capsys, no_images):
    root = lab["root"]
    table = target_table()
    table["target"].update(target_table(COARSE_BOARD)["target"])
    table["target"]["x_axis"] = [-v for v in COARSE_BOARD["x_axis"]]      # x × y toward the cameras
    write_target(root / "back.toml", table)
    assert _run(root, target="back.toml", out="back/out.toml") == 2
    _one_line(capsys, "would see the back of the board", "x_axis × y_axis")
    assert not (root / "back").exists()


# -- the calibrated poses ---------------------------------------------------------------------

def test_a_board_elsewhere_than_the_target_file_says_is_refused(lab, tmp_path, capsys):
    """The board stood 250 mm further back than the target file says: the whole set-up would
    move by 250 mm (35 % of the 722 mm to the volume): refused, nothing written."""
    root = lab["root"]
    render_all(lab["nominal"], dict(COARSE_BOARD, center=[0.0, 0.0, 250.0]), tmp_path / "images", ss=2,
               cameras=["center"])
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    before = tree(out)
    assert main(["calibrate-cameras", str(root / "scene.toml"), "--images", str(tmp_path / "images"), "--target",
                 str(root / "target.toml"), "--out", str(out / "c.toml"), "--cameras", "center"]) == 2
    _one_line(capsys, "camera 'center'", "from the nominal one", f"{100 * MAX_MOVE_FRACTION:.0f} %", "[target] center")
    assert tree(out) == before and sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def _calibration(scene, name, **pose) -> CameraCalibration:
    nom = scene.camera(name)
    new = dataclasses.replace(nom, **pose)
    det = corners.Detection(name, "x.exr", np.zeros((2, 2), np.uint8), np.zeros((6, 2)), np.zeros((6, 2)))
    return CameraCalibration(name, nom, new, det, 0.05, 0.1, np.zeros((6, 2)))


def test_implausible_poses_are_refused_with_the_reason(lab):
    scene = Scene.from_dict(lab["nominal"])
    target = parse_target(target_table(COARSE_BOARD))
    cam = scene.camera("left")
    # the camera mirrored through the board's plane, looking back at it (a board matched mirrored)
    n, c = target.normal, np.asarray(target.center)
    p = np.asarray(cam.position)
    mirrored = p - 2 * ((p - c) @ n) * n
    with pytest.raises(CalibrationError, match=r"camera 'left': the calibrated pose puts it .* behind the board"):
        check_plausible(_calibration(scene, "left", position=tuple(mirrored), look_at=tuple(c)), target, scene.volume)
    # the board behind the camera: the camera turned round
    with pytest.raises(CalibrationError, match="the board behind the camera"):
        check_plausible(_calibration(scene, "left", look_at=tuple(2 * p - c)), target, scene.volume)
    # the head-on camera turned by 9.5° (under the 10° bound): the 100 mm volume leaves its 4.7° half field of view
    turned = perturbed_pose(scene.camera("center"), (0.0, 9.5, 0.0))
    with pytest.raises(CalibrationError, match="camera 'center': with the calibrated pose the volume is outside "
                                               "its field of view"):
        check_plausible(_calibration(scene, "center", **turned), target, scene.volume)
    # the bounds: moved 25 % of its distance refused, 15 % (aimed at the same point) allowed
    d = np.asarray(cam.look_at) - p
    for fraction, refused in ((0.25, True), (0.15, False)):
        moved = {"position": tuple(p + fraction * d), "look_at": cam.look_at}
        if refused:
            with pytest.raises(CalibrationError, match=r"25 % of its distance to the volume\) and 0\.0°"):
                check_plausible(_calibration(scene, "left", **moved), target, scene.volume)
        else:
            check_plausible(_calibration(scene, "left", **moved), target, scene.volume)
    check_plausible(_calibration(scene, "left"), target, scene.volume)          # the nominal pose itself


# -- outputs as one set, checked before any image -------------------------------------------------

def test_out_that_is_the_input_scene_is_refused_at_once(lab, capsys, no_images):
    root = lab["root"]
    before = (root / "scene.toml").read_bytes()
    assert _run(root, out="images/../scene.toml") == 2
    _one_line(capsys, "is the input scene")
    assert (root / "scene.toml").read_bytes() == before


def test_out_that_is_a_folder_or_under_a_file(lab, tmp_path, capsys, no_images):
    root = lab["root"]
    assert _run(root, out=tmp_path) == 2
    _one_line(capsys, f"--out {str(tmp_path)!r} is a folder; it must be a .toml file path")
    f = tmp_path / "file.txt"
    f.write_text("mine")
    assert _run(root, out=f / "c.toml") == 2
    _one_line(capsys, f"{str(f)!r} is a file, not a folder")
    assert _run(root, out=tmp_path / "c.txt") == 2
    _one_line(capsys, "must be a .toml file path")
    assert f.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["file.txt"]


@pytest.mark.skipif(sys.platform != "linux", reason="tmpfs is Linux")
def test_a_read_only_out_is_refused_before_any_image(lab, tmp_path, capsys, no_images):
    with tmpfs(tmp_path / "ro", "1m", "ro") as ro:
        assert _run(lab["root"], out=ro / "c.toml") == 2
        _one_line(capsys, f"--out {str(ro / 'c.toml')!r}: cannot write there (Read-only file system)")
        assert _run(lab["root"], out=ro / "sub" / "c.toml") == 2
        _one_line(capsys, "cannot write there (Read-only file system)")


def test_a_new_set_replaces_the_old_one_whole(lab, tmp_path, capsys):
    """A second calibration into the same file replaces the first one's files as a set: the
    corner pictures of cameras it did not calibrate go with the old set; a user's file stays."""
    root = lab["root"]
    out = tmp_path / "cal"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert _run(root, out=out / "c.toml") == 0
    assert sorted(p.name for p in (out / "c_calibration").iterdir()) == \
        ["corners_center.png", "corners_left.png", "corners_right.png", "report.json"]
    assert _run(root, "--cameras", "left", out=out / "c.toml") == 0
    capsys.readouterr()
    assert sorted(tree(out)) == ["c.toml", "c_calibration/corners_left.png", "c_calibration/report.json",
                                  "notes.txt"]
    assert not any(p.name.startswith(".flametomo") for p in out.iterdir())       # no lock, no staging left
    left = Scene.load(out / "c.toml")
    assert left.camera("center") == Scene.from_dict(copy.deepcopy(lab["nominal"])).camera("center")


def test_an_uncertain_pose_is_a_warning(lab, tmp_path, capsys):
    """At 128² pixels the lines of sight are known to 0.01-0.12 mm: no warning on 4.2 mm voxels,
    one per camera (stderr and report) on 0.02 mm voxels (a box of 0.5 mm at the board's centre,
    where they are best known: still over half a voxel)."""
    root = lab["root"]
    fine = copy.deepcopy(lab["nominal"])
    fine["volume"]["voxel_size"] = [0.02] * 3
    (tmp_path / "fine.toml").write_text(Scene.from_dict(fine).to_toml())
    for scene, out, warned in ((root / "scene.toml", tmp_path / "coarse.toml", False),
                               (tmp_path / "fine.toml", tmp_path / "fine_out.toml", True)):
        assert main(["calibrate-cameras", str(scene), "--images", str(root / "images"), "--target",
                     str(root / "target.toml"), "--out", str(out)]) == 0
        err = capsys.readouterr().err
        report = json.loads((out.with_name(out.stem + "_calibration") / "report.json").read_text())
        for name, c in report["cameras"].items():
            line = f"warning: {name}: the calibrated pose is uncertain: its lines of sight in the volume are uncertain"
            assert (line in err) is warned
            assert any("uncertain" in w for w in c["warnings"]) is warned
            assert (c["uncertainty"]["sight_sigma_voxels"] > 0.5) is warned
        assert len([w for w in report["warnings"] if "uncertain" in w]) == (3 if warned else 0)


def test_a_folder_another_run_writes_into_is_refused_before_any_image(lab, tmp_path, capsys, no_images):
    import os
    import socket

    from flame_tomography.backend.files.output_set import LOCK
    (tmp_path / LOCK).write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": "now"}))
    assert _run(lab["root"], out=tmp_path / "c.toml") == 2
    _one_line(capsys, f"another run (pid {os.getpid()} on this host", "is writing into this folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == [LOCK]
