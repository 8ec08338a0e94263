"""Camera poses from images of a checkerboard, made by the tests' own ray caster
(``tests/target_render.py``) from cameras at their true poses, a few mm and a fraction of a
degree off the scene's nominal ones: the calibrated poses must come within 0.5 mm and
0.02° of the truth with a reprojection error under 0.1 px; bad input is one line."""
from __future__ import annotations

import json

import numpy as np
import pytest
from calib_setup import BOARD, nominal_dict, render_all, target_table, true_dict, write_target

from flame_tomography.backend.calibration.pose_geometry import angle_between, viewing_direction
from flame_tomography.backend.calibration.target import TargetError, parse_target
from flame_tomography.backend.cli.main import main
from flame_tomography.backend.files.io import write_image
from flame_tomography.backend.scene.scene import Scene

pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    root = tmp_path_factory.mktemp("calibration")
    nominal = nominal_dict()
    truth = true_dict(nominal)
    (root / "scene.toml").write_text(Scene.from_dict(nominal).to_toml())
    write_target(root / "target.toml", target_table())
    render_all(truth, BOARD, root / "target_images")
    return {"root": root, "nominal": nominal, "truth": Scene.from_dict(truth)}


def _run(lab, *extra, images="target_images", target="target.toml", out="calibrated.toml"):
    r = lab["root"]
    return main(["calibrate-cameras", str(r / "scene.toml"), "--images", str(r / images), "--target",
                 str(r / target), "--out", str(r / out), *extra])


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    for w in words:
        assert w in err, err
    return err


def test_poses_recovered_from_one_target_pose(lab, capsys):
    before = (lab["root"] / "scene.toml").read_text()
    assert _run(lab) == 0
    assert (lab["root"] / "scene.toml").read_text() == before            # the input is never touched
    out = Scene.load(lab["root"] / "calibrated.toml")
    report = json.loads((lab["root"] / "calibrated_calibration" / "report.json").read_text())
    nominal = Scene.from_dict(lab["nominal"])
    for name in ("center", "left", "right"):
        true, got, nom = lab["truth"].camera(name), out.camera(name), nominal.camera(name)
        # the nominal pose is off by more than what the calibration must reach
        assert np.linalg.norm(np.subtract(nom.position, true.position)) > 1.0
        assert angle_between(viewing_direction(nom), viewing_direction(true)) > 0.05
        dpos = float(np.linalg.norm(np.subtract(got.position, true.position)))
        ddir = angle_between(viewing_direction(got), viewing_direction(true))
        # the roll: the camera's up axis as the model builds it
        from flame_tomography.backend.model.rotation import look_at_rotation
        droll = angle_between(look_at_rotation(got.position, got.look_at, got.up)[:, 1],
                              look_at_rotation(true.position, true.look_at, true.up)[:, 1])
        rms = report["cameras"][name]["reprojection_rms_px"]
        with capsys.disabled():
            print(f"\n{name}: position {dpos:.3f} mm, direction {ddir:.4f} deg, up {droll:.4f} deg, rms {rms:.3f} px")
        assert dpos < 0.5 and ddir < 0.02 and droll < 0.05
        # the error against the truth within 3σ of what the report says; the move from nominal significant
        u = report["cameras"][name]["uncertainty"]
        assert dpos <= 3 * u["position_sigma_norm_mm"] and ddir <= 3 * u["direction_sigma_deg"]
        assert u["change_significant"] is True and u["position_sigma_norm_mm"] < 0.3
        assert rms < 0.1 and report["cameras"][name]["corners"] == 11 * 8
        assert (lab["root"] / "calibrated_calibration" / f"corners_{name}.png").stat().st_size > 1000
    assert "reprojection rms" in capsys.readouterr().out


def test_only_the_named_cameras_change(lab):
    assert _run(lab, "--cameras", "left", out="only_left.toml") == 0
    out = Scene.load(lab["root"] / "only_left.toml")
    nominal = Scene.from_dict(lab["nominal"])
    assert out.camera("center").position == nominal.camera("center").position
    assert out.camera("left").position != nominal.camera("left").position


def test_target_file_typo_is_one_line_listing_the_keys(lab, capsys):
    table = target_table()
    table["target"]["sqaures"] = table["target"].pop("squares")
    write_target(lab["root"] / "typo.toml", table)
    assert _run(lab, target="typo.toml", out="typo_out.toml") == 2
    _one_line_error(capsys, "sqaures", "did you mean 'squares'", "valid keys", "square_size")
    assert not (lab["root"] / "typo_out.toml").exists()


@pytest.mark.parametrize("change, words", [
    ({"kind": "chessboard"}, ["kind", "'checkerboard', 'charuco'"]),
    ({"squares": [2, 7]}, ["squares", "at least 3"]),
    ({"y_axis": [1.0, 1.0, 0.0]}, ["y_axis", "perpendicular"]),
    ({"marker_size": 5.0}, ["marker_size", "charuco"]),
    ({"kind": "charuco", "marker_size": 6.0}, ["dictionary"]),
])
def test_target_values_are_checked(change, words):
    table = target_table()
    table["target"].update(change)
    with pytest.raises(TargetError) as e:
        parse_target(table, "t.toml")
    for w in words:
        assert w in str(e.value)


def test_board_not_found_names_the_camera(lab, capsys, tmp_path):
    folder = lab["root"] / "no_board"
    folder.mkdir(exist_ok=True)
    for name in ("center", "left", "right"):
        src = lab["root"] / "target_images" / f"{name}.exr"
        (folder / src.name).write_bytes(src.read_bytes())
    rng = np.random.default_rng(0)
    write_image(folder / "left.exr", (500 + 50 * rng.standard_normal((384, 384))).astype(np.float32))
    assert _run(lab, images="no_board", out="nb.toml") == 2
    _one_line_error(capsys, "camera 'left'", "not found", "left.exr")


def test_wrong_image_size(lab, capsys):
    folder = lab["root"] / "small"
    folder.mkdir(exist_ok=True)
    for name in ("center", "left", "right"):
        write_image(folder / f"{name}.exr", np.ones((200, 300), np.float32))
    assert _run(lab, images="small", out="ws.toml") == 2
    _one_line_error(capsys, "camera 'center'", "300 x 200 pixels", "pixels = [384, 384]")


def test_out_may_not_be_the_input(lab, capsys):
    assert _run(lab, out="scene.toml") == 2
    _one_line_error(capsys, "the input scene")


def test_missing_image_and_unknown_camera(lab, capsys):
    assert _run(lab, "--cameras", "nosuch", out="x.toml") == 2
    _one_line_error(capsys, "nosuch")
    (lab["root"] / "empty").mkdir(exist_ok=True)
    assert _run(lab, images="empty", out="x.toml") == 2
    _one_line_error(capsys, "camera 'center'", "no image of the target")


#: a ChArUco board with squares large enough for its markers' bits at 384² pixels
CHARUCO = dict(BOARD, squares=[8, 6], square_size=12.0)


def _charuco(lab, board: dict, folder: str):
    import cv2
    table = target_table(board, kind="charuco", dictionary="DICT_4X4_50", marker_size=9.0)
    write_target(lab["root"] / "charuco.toml", table)
    t = parse_target(table)
    from flame_tomography.backend.calibration.corners import charuco_board
    nx, ny = t.squares
    texture = charuco_board(t).generateImage((nx * 60, ny * 60), marginSize=0)
    assert texture.dtype == np.uint8 and cv2 is not None
    render_all(true_dict(lab["nominal"]), board, lab["root"] / folder, texture=texture)


def test_charuco_board(lab, capsys):
    _charuco(lab, CHARUCO, "charuco_images")
    assert _run(lab, images="charuco_images", target="charuco.toml", out="charuco_out.toml") == 0
    out = Scene.load(lab["root"] / "charuco_out.toml")
    report = json.loads((lab["root"] / "charuco_out_calibration" / "report.json").read_text())
    for name in ("center", "left", "right"):
        true, got = lab["truth"].camera(name), out.camera(name)
        dpos = float(np.linalg.norm(np.subtract(got.position, true.position)))
        ddir = angle_between(viewing_direction(got), viewing_direction(true))
        with capsys.disabled():
            c = report["cameras"][name]
            print(f"\ncharuco {name}: position {dpos:.3f} mm, direction {ddir:.4f} deg, "
                  f"{c['corners']} corners, rms {c['reprojection_rms_px']:.3f} px")
        # ChArUco's corners (the detector's interpolation between markers) are less precise than the
        # checkerboard's at this resolution; a wrong board frame would be off by many mm and degrees
        assert dpos < 2.0 and ddir < 0.1 and report["cameras"][name]["reprojection_rms_px"] < 0.5


def test_too_few_corners(lab, capsys):
    # the board far off to the side: only a corner of it in view
    off = dict(CHARUCO, center=[75.0, 55.0, 5.0])
    _charuco(lab, off, "charuco_edge")
    assert _run(lab, images="charuco_edge", target="charuco.toml", out="edge.toml") == 2
    _one_line_error(capsys, "camera 'center'", "corners")


@pytest.mark.slow          # about 20 s of CPU (ten 384² pictures), 45 s wall on the shared 2 cores
def test_intrinsics_from_five_poses(tmp_path, capsys):
    """--intrinsics with the world pose and four more: the true cameras' detector distance is
    0.5 % longer than the scene says, their detectors shifted by a few pixels, and their lenses
    have radial distortion (k1 = 1, up to 1.3 px at the sensor's corners)."""
    from calib_setup import EXTRA_POSES
    nominal = nominal_dict()
    truth = true_dict(nominal, seed=5)
    shifts = {"center": (0.04, -0.03), "left": (-0.05, 0.02), "right": (0.0, 0.06)}
    for cam in truth["camera"]:
        cam["detector"]["distance"] = 31.3 * 1.005
        cam["detector"]["offset"] = list(shifts[cam["name"]])
    (tmp_path / "scene.toml").write_text(Scene.from_dict(nominal).to_toml())
    table = target_table()
    table["target"]["pose"] = [{"images": f"pose{k}"} for k in range(1, 5)]
    write_target(tmp_path / "target.toml", table)
    names = ("center", "right")                   # two of the three: the test's time
    render_all(truth, BOARD, tmp_path / "world", k1=1.0, cameras=names)
    for k, board in enumerate(EXTRA_POSES, start=1):
        render_all(truth, board, tmp_path / f"pose{k}", seed=10 * k, k1=1.0, cameras=names)
    assert main(["calibrate-cameras", str(tmp_path / "scene.toml"), "--images", str(tmp_path / "world"),
                 "--target", str(tmp_path / "target.toml"), "--out", str(tmp_path / "out.toml"), "--intrinsics",
                 "--cameras", ",".join(names), "--undistort", str(tmp_path / "world")]) == 0
    out = Scene.load(tmp_path / "out.toml")
    report = json.loads((tmp_path / "out_calibration" / "report.json").read_text())
    true_scene = Scene.from_dict(truth)
    for name in names:
        got, true = out.camera(name), true_scene.camera(name)
        pitch = got.pitch
        d_err = got.detector_distance / true.detector_distance - 1
        pp_err = np.subtract(got.detector_offset, true.detector_offset) / pitch
        k1 = report["cameras"][name]["intrinsics"]["radial_distortion"]["k1"]
        dpos = float(np.linalg.norm(np.subtract(got.position, true.position)))
        ddir = angle_between(viewing_direction(got), viewing_direction(true))
        with capsys.disabled():
            print(f"\n{name}: detector distance {d_err:+.4%}, principal point {pp_err[0]:+.3f}, {pp_err[1]:+.3f} px, "
                  f"k1 {k1:.3f}, position {dpos:.3f} mm, direction {ddir:.4f} deg")
        assert abs(d_err) < 0.002 and np.all(np.abs(pp_err) < 1.0)
        assert 0.7 < k1 < 1.3
        # the distance along the line of sight scales with the detector distance found (0.1 % = 0.7 mm)
        assert dpos < 1.5 and ddir < 0.02
        assert (tmp_path / "out_calibration" / "undistorted" / f"{name}.exr").is_file()
