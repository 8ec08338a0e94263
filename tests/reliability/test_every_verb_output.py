"""Every verb that writes files under --out writes them as one set (backend/files/output_set.py):
the folder is checked and locked before the work, and a commit whose rename fails rolls
back.  Each case asserts the one ``error:`` line, the exit status, and that the folder
holds exactly the old set or a whole new one, byte for byte."""
import contextlib
import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import scenes
from reliability_helpers import env, errors_only, scene_dict, system_change, tmpfs, visible_tree

from flame_tomography.backend.cli.main import main
from flame_tomography.backend.design import placement
from flame_tomography.backend.design import resolution as design
from flame_tomography.backend.files.output_set import BACKUP, JOURNAL, LOCK, STAGING, check_written
from flame_tomography.backend.scene.scene import Scene

HOOK = "FLAME_TOMO_FAIL_RENAME"


@pytest.fixture(scope="module")
def files(scene_files):
    return scene_files


def _recon(files, out):
    return ["reconstruct", files / "scene.toml", "--images", files / "images", "--out", out, "--backend", "csr",
            "--quiet", "--iterations", "3"]


def _simulate(files, out):
    return ["simulate", files / "scene.toml", "--out", out, "--backend", "numpy", "--quiet"]


def _design(files, out, scene=None):
    return ["design", scene or files / "scene.toml", "--out", out, "--backend", "csr", "--points", "8"]


def _optimize(files, out):
    return ["design", "optimize", files / "scene.toml", "--move", "b", "--out", out, "--backend", "csr",
            "--points", "8", "--budget", "4", "--confirm", "1"]


def _angular(files, out):
    return ["study", "angular", files / "scene.toml", "--out", out, "--sizes", "2", "--reference", "3"]


def run(argv) -> int:
    return main([str(a) for a in argv])


def no_bookkeeping(out) -> bool:
    """Neither the lock, the journal, the backup nor staged files are left behind (but the
    checkpoint of a reconstruction that failed, kept in staging for --resume)."""
    staged = {p.name for p in (out / STAGING).iterdir()} if (out / STAGING).is_dir() else set()
    return not any((out / n).exists() for n in (LOCK, JOURNAL, BACKUP)) and staged <= {"checkpoint.npz"}


def without_progress(stderr: str) -> str:
    """stderr without the warnings and the progress bars (lines redrawn after a carriage return)."""
    return "".join(line + "\n" for line in stderr.split("\n")[:-1]
                   if "\r" not in line and not line.startswith("warning: "))


def one_error(capsys) -> str:
    err = without_progress(capsys.readouterr().err)
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.fixture
def earlier(files, tmp_path, capsys):
    """A folder holding a complete earlier set of a verb and a user's notes.txt."""
    def make(verb):
        out = tmp_path / verb.__name__.strip("_")
        out.mkdir()
        (out / "notes.txt").write_text("mine")
        assert run(verb(files, out)) == 0
        capsys.readouterr()
        return out
    return make


@contextlib.contextmanager
def immutable(path):
    with system_change(["chattr", "+i", str(path)], ["chattr", "-i", str(path)], "chattr +i does not work here"):
        yield path


# -- (a), (b): a rename that fails in the commit rolls back ------------------------------------

@pytest.mark.parametrize("verb, member", [(_recon, "mip.png"), (_design, "design.png")])
def test_a_member_that_cannot_be_replaced_leaves_the_old_set(files, earlier, monkeypatch, capsys, verb, member):
    out = earlier(verb)
    before = visible_tree(out)
    monkeypatch.setenv(HOOK, member)
    assert run(verb(files, out)) == 2
    err = one_error(capsys)
    assert err == f"error: {out / member}: cannot replace (Operation not permitted); the output folder is unchanged\n"
    assert visible_tree(out) == before and no_bookkeeping(out)


@pytest.mark.skipif(sys.platform != "linux" or os.geteuid() != 0, reason="chattr +i needs Linux and root")
@pytest.mark.parametrize("verb, member", [(_recon, "mip.png"), (_design, "design.png")])
def test_an_immutable_file_in_the_old_set(files, earlier, capsys, verb, member):
    out = earlier(verb)
    before = visible_tree(out)
    with immutable(out / member):
        assert run(verb(files, out)) == 2
        err = one_error(capsys)
        assert f"error: {out / member}: cannot replace (Operation not permitted)" in err
        assert "the output folder is unchanged" in err and ".flametomo" not in err
        assert visible_tree(out) == before and no_bookkeeping(out)


def test_a_design_run_with_other_scenes_replaces_the_whole_old_set(files, tmp_path, earlier, capsys):
    """An older run's design_<scene>.npz is a member of the old set: it goes with it."""
    out = earlier(_design)
    other = tmp_path / "other.toml"
    other.write_text((files / "scene.toml").read_text())
    assert run(_design(files, out, other)) == 0
    capsys.readouterr()
    assert {n for n in visible_tree(out) if n.startswith("design")} == \
        {"design.json", "design.png", "design_tradeoff.png", "design_other.npz"} | \
        ({"design_other.vdb"} if (out / "design_other.vdb").exists() else set())
    assert (out / "notes.txt").read_text() == "mine"


# -- (c): two runs into one folder ---------------------------------------------------------------

def test_two_design_runs_into_one_folder(files, tmp_path, capsys):
    out = tmp_path / "out"
    argv = [str(a) for a in _design(files, out)]
    first = subprocess.Popen([sys.executable, "-m", "flame_tomography", *argv],
                             env=env() | {"FLAME_TOMO_COMMIT_DELAY_S": "0.5"},
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / LOCK).exists():
            assert first.poll() is None and time.monotonic() < deadline, "the first run never took the lock"
            time.sleep(0.02)
        assert run(argv) == 2
        err = one_error(capsys)
        assert f"another run (pid {first.pid} on this host" in err and str(out) in err
    finally:
        _, first_err = first.communicate(timeout=120)
    assert first.returncode == 0, first_err
    names = set(visible_tree(out))
    assert {"design.json", "design.png", "design_scene.npz"} <= names and no_bookkeeping(out)
    assert json.loads((out / "design.json").read_text())["setups"]["scene"]["points"]


# -- (d), (e): refused before any computing ------------------------------------------------------

@pytest.fixture
def no_work(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("the work started before the refusal")
    monkeypatch.setattr(design, "evaluate", refuse)
    monkeypatch.setattr(placement, "optimize", refuse)


@pytest.mark.parametrize("verb", [_design, _optimize])
def test_out_on_a_file_before_any_work(files, tmp_path, no_work, capsys, verb):
    f = tmp_path / "file.txt"
    f.write_text("mine")
    assert run(verb(files, f)) == 2
    assert one_error(capsys) == f"error: --out {str(f)!r} exists and is not a folder\n"
    assert run(verb(files, f / "sub")) == 2
    assert "cannot create the output folder (Not a directory)" in one_error(capsys)
    assert f.read_text() == "mine"


@pytest.mark.skipif(sys.platform != "linux", reason="tmpfs is Linux")
@pytest.mark.parametrize("verb", [_design, _optimize, _angular])
def test_read_only_out_before_any_work(files, tmp_path, no_work, capsys, verb):
    with tmpfs(tmp_path / "ro", "1m", "ro") as ro:
        assert run(verb(files, ro / "out")) == 2
        assert "Read-only file system" in one_error(capsys)


def test_bench_json_on_a_folder_before_any_work(tmp_path, monkeypatch, capsys):
    from flame_tomography.experiments import bench
    monkeypatch.setattr(bench, "run_bench", lambda *a, **k: pytest.fail("the bench ran before the refusal"))
    assert main(["bench", "--json", str(tmp_path)]) == 2
    assert one_error(capsys) == f"error: {tmp_path}: is a folder; give a file name\n"


def test_more_points_than_voxels_is_refused_before_any_work(files, tmp_path, no_work, capsys):
    out = tmp_path / "out"
    argv = _design(files, out)
    argv[argv.index("--points") + 1] = "729"
    assert run(argv) == 2
    err = one_error(capsys)
    assert "--points 729 is a 9×9×9 grid, but the volume is 8×8×8 voxels (512)" in err
    assert "give --points 512 or fewer" in err and not out.exists()
    argv = _optimize(files, out)
    argv[argv.index("--points") + 1] = "729"
    assert run(argv) == 2
    assert "give --points 512 or fewer" in one_error(capsys) and not out.exists()


def test_a_budget_beyond_the_limit_is_refused_before_any_work(files, tmp_path, no_work, capsys):
    argv = _optimize(files, tmp_path / "out")
    argv[argv.index("--budget") + 1] = str(placement.MAX_BUDGET + 1)
    assert run(argv) == 2
    err = one_error(capsys)
    assert f"at most {placement.MAX_BUDGET} cheap evaluations" in err and f"--budget {placement.MAX_BUDGET}" in err
    assert not (tmp_path / "out").exists()


# -- (f): a camera that sees nothing ----------------------------------------------------------------

def _scene_file(tmp_path, d):
    path = tmp_path / "scene.toml"
    path.write_text(Scene.from_dict(d).to_toml())
    return path


def test_a_camera_aimed_off_the_volume_is_warned_about(tmp_path, capsys):
    d = scene_dict()
    d["camera"].append(scenes.single_lens("away", pixels=20, pitch=0.1, k=3, target=(900.0, 0.0, 0.0)))
    scene_file = _scene_file(tmp_path, d)
    out = tmp_path / "out"
    assert run(["design", scene_file, "--out", out, "--backend", "csr", "--points", "8"]) == 0
    err = capsys.readouterr().err
    assert "warning: scene: camera away sees 0 % of the volume" in err
    assert not [line for line in err.splitlines() if "sees 0 %" in line and "away" not in line]
    notes = json.loads((out / "design.json").read_text())["setups"]["scene"]["warnings"]
    assert notes == [w for w in notes if "camera away sees 0 %" in w] and len(notes) == 1


def test_a_set_up_that_sees_nothing_is_refused_before_any_work(tmp_path, no_work, capsys):
    d = scene_dict()
    for cam in d["camera"]:
        cam["look_at"] = [900.0, 0.0, 0.0]
    scene_file = _scene_file(tmp_path, d)
    assert run(["design", scene_file, "--out", tmp_path / "out", "--backend", "csr", "--points", "8"]) == 2
    err = capsys.readouterr().err
    assert "warning: scene: no camera of the set-up sees the volume" in err
    assert errors_only(err).startswith("error: no camera of any set-up sees the volume")
    assert not (tmp_path / "out").exists()


def test_a_set_up_that_sees_nothing_beside_one_that_does(files, tmp_path, capsys):
    """Compared with a working set-up, a blind one gets its coverage, its warnings and no
    resolution (the table shows '-'), and the run goes on."""
    d = scene_dict()
    for cam in d["camera"]:
        cam["look_at"] = [900.0, 0.0, 0.0]
    blind = tmp_path / "blind.toml"
    blind.write_text(Scene.from_dict(d).to_toml())
    out = tmp_path / "out"
    assert run(["design", files / "scene.toml", blind, "--out", out, "--backend", "csr", "--points", "8"]) == 0
    captured = capsys.readouterr()
    assert "warning: blind: no camera of the set-up sees the volume" in captured.err
    setups = json.loads((out / "design.json").read_text())["setups"]
    assert setups["blind"]["points"] == [] and "no camera of the set-up sees the volume" in setups["blind"]["warnings"]
    assert setups["scene"]["points"] and setups["scene"]["warnings"] == []
    depth = next(line for line in captured.out.splitlines() if line.startswith("depth FWHM worst"))
    assert depth.split()[-1] == "-" and depth.split()[-2] != "-"
    assert {"design_scene.npz", "design_blind.npz"} <= set(visible_tree(out))


# -- (g): every verb, with random rename failures -----------------------------------------------------

TESTS = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """Inputs of the calibrations: a target's images at 128² pixels (calibrate-cameras) and a
    white image of a plenoptic camera (calibrate), made as their own tests make them."""
    sys.path[:0] = [str(TESTS / "calibration"), str(TESTS / "microlens")]
    try:
        import analytic
        from calib_setup import ideal_lab

        from flame_tomography.oracles.raw_camera import write_tiff16
    finally:
        del sys.path[:2]
    root = tmp_path_factory.mktemp("lab")
    have_cv2 = importlib.util.find_spec("cv2") is not None
    if have_cv2:
        ideal_lab(root, 128, noise=0.01, ss=4)
    raw, _ = analytic.white(seed=3)
    write_tiff16(root / "white.tif", raw << 4)
    (root / "white_scene.toml").write_text(Path(analytic.SCENE).read_text())
    return root, have_cv2


def _calibrate_cameras(root, out):
    return ["calibrate-cameras", root / "scene.toml", "--images", root / "images", "--target", root / "target.toml",
            "--out", out / "c.toml"]


def _calibrate(root, out):
    return ["calibrate", root / "white.tif", "--scene", root / "white_scene.toml", "--camera", "plenoptic",
            "--quiet", "--dark", "64", "--out", out / "c.toml"]


VERBS = [_simulate, _recon, _design, _optimize, _angular, _calibrate_cameras, _calibrate]


@pytest.mark.parametrize("verb", VERBS, ids=lambda v: v.__name__.strip("_"))
def test_every_verb_leaves_a_whole_set_when_renames_fail(files, lab, tmp_path, monkeypatch, capsys, verb):
    """With each rename failing at random, every run leaves the folder holding the old set
    byte for byte (an ``error:`` line naming a file of the set) or a complete new one: the
    same names as a clean run's, every file reading back, the user's file untouched."""
    if verb is _calibrate_cameras and not lab[1]:
        pytest.skip("calibrate-cameras needs OpenCV (cv2)")
    inputs = lab[0] if verb in (_calibrate_cameras, _calibrate) else files
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert run(verb(inputs, out)) == 0                  # the complete earlier set
    capsys.readouterr()
    names = set(visible_tree(out))
    outcomes = []
    for seed in range(5):
        before = visible_tree(out)
        monkeypatch.setenv(HOOK, f"random:0.15:{seed}")
        rc = run(verb(inputs, out))
        err = without_progress(capsys.readouterr().err)
        outcomes.append(rc)
        if rc == 0:
            assert set(visible_tree(out)) == names
            for n in names - {"notes.txt"}:
                check_written(out / n)
        else:
            assert rc == 2 and err.startswith(f"error: {out}/") and err.count("\n") == 1, err
            assert "cannot replace (Operation not permitted); the output folder is unchanged" in err
            assert visible_tree(out) == before
        assert (out / "notes.txt").read_text() == "mine" and no_bookkeeping(out)
    assert set(outcomes) == {0, 2}, outcomes          # the seeds take both paths: commit and roll-back
