"""Outputs written as whole sets, a lock per
folder, checks before work, and ``--resume`` that checks what it resumes.  Every case
asserts the message and that what the folder held before is intact, byte for byte."""
import errno
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import scenes
from reliability_helpers import RECON_SET, errors_only, scene_dict, tmpfs, tree, visible_tree

from flame_tomography.backend import simulate
from flame_tomography.backend.cli.main import main
from flame_tomography.backend.files import outputs
from flame_tomography.backend.files.io import OutputError, write_image
from flame_tomography.backend.files.output_set import JOURNAL, LOCK, STAGING, OutputSet, recover
from flame_tomography.backend.scene.scene import Scene


def _recon(scene_files, out, *extra):
    return main(["reconstruct", str(scene_files / "scene.toml"), "--images", str(scene_files / "images"),
                 "--out", str(out), "--backend", "csr", "--quiet", *map(str, extra)])


def _simulate(scene_files, out, *extra):
    return main(["simulate", str(scene_files / "scene.toml"), "--out", str(out), "--backend", "numpy", "--quiet",
                 *map(str, extra)])


@pytest.fixture
def finished(scene_files, tmp_path, capsys):
    """A folder holding a finished 8-iteration result and a user's files."""
    out = scenes.folder_with_user_files(tmp_path / "out")
    assert _recon(scene_files, out, "--checkpoint-every", "5") == 0
    capsys.readouterr()
    return out


def _enospc_on_call(n):
    """A writer wrapper that raises ENOSPC on its n-th call (a disk that fills midway)."""
    calls = []

    def wrap(real):
        def writer(*a, **k):
            calls.append(1)
            if len(calls) >= n:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return real(*a, **k)
        return writer
    return wrap


# -- a failed write ----------------------------------------------------------------------

@pytest.mark.parametrize("writer", ["write_npy", "write_figure", "write_json"])
def test_reconstruct_failed_write_keeps_the_old_set(scene_files, finished, monkeypatch, capsys, writer):
    before = tree(finished)
    fail_at = 2 if writer == "write_figure" else 1          # the second plot: the first one was written
    monkeypatch.setattr(outputs, writer, _enospc_on_call(fail_at)(getattr(outputs, writer)))
    assert _recon(scene_files, finished, "--iterations", "3") == 2
    err = errors_only(capsys.readouterr().err)
    assert "cannot write (No space left on device)" in err and str(finished) in err and "Traceback" not in err
    assert err.count("\n") == 1
    assert visible_tree(finished) == before              # byte for byte, nothing added or removed


def test_simulate_failed_write_keeps_the_old_set(scene_files, tmp_path, monkeypatch, capsys):
    out = tmp_path / "sim"
    assert _simulate(scene_files, out) == 0
    before = tree(out)
    monkeypatch.setattr(simulate, "write_image", _enospc_on_call(3)(write_image))
    assert _simulate(scene_files, out, "--noise", "100,0,3") == 2
    err = errors_only(capsys.readouterr().err)
    assert err.startswith("error: ") and "b.exr: cannot write (No space left on device)" in err
    assert tree(out) == before and not (out / STAGING).exists() and not (out / LOCK).exists()


def test_an_empty_image_is_not_taken_for_a_written_one(tmp_path):
    """OpenImageIO may report a full disk only as an empty or short file: the set checks each file."""
    (tmp_path / "left.exr").write_bytes(b"good")
    with OutputSet(tmp_path, {"left.exr"}) as s:
        s.write("left.exr", lambda p: p.write_bytes(b""))
        with pytest.raises(OutputError, match=r"left.exr: written as an empty file"):
            s.commit()
    assert (tmp_path / "left.exr").read_bytes() == b"good"


def _fill(folder, leave):
    """Fill the file system of ``folder`` up to ``leave`` bytes."""
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize
    with open(folder / "filler.bin", "wb") as fh:
        fh.write(b"\0" * max(free - leave, 0))


@pytest.mark.skipif(sys.platform != "linux", reason="tmpfs is Linux")
def test_full_disk_on_a_realtmpfs(scene_files, tmp_path, capsys):
    with tmpfs(tmp_path / "disk", "4m") as disk:
        rec, sim = disk / "rec", disk / "sim"
        assert _recon(scene_files, rec) == 0 and _simulate(scene_files, sim) == 0
        before_rec, before_sim = tree(rec), tree(sim)
        capsys.readouterr()
        _fill(disk, 24 * 1024)        # room for the checkpoints, not for the plots
        assert _recon(scene_files, rec, "--iterations", "3") == 2
        err = errors_only(capsys.readouterr().err)
        assert ("No space left on device" in err or "disk full" in err) and str(rec) in err
        assert "Traceback" not in err and ".flametomo" not in err and err.count("\n") == 1
        assert visible_tree(rec) == before_rec
        (disk / "filler.bin").unlink()
        _fill(disk, 8 * 1024)
        assert _simulate(scene_files, sim, "--noise", "100") == 2
        err = errors_only(capsys.readouterr().err)
        assert ("No space left on device" in err or "disk full" in err) and str(sim) in err
        assert "Traceback" not in err and ".flametomo" not in err and err.count("\n") == 1
        assert visible_tree(sim) == before_sim


# -- sets, the lock, a new run into a finished folder ------------------------------------

def test_second_run_into_a_locked_folder_is_refused(scene_files, finished, capsys):
    before = tree(finished)
    with OutputSet(finished, RECON_SET):           # a run in progress (this process)
        assert _recon(scene_files, finished) == 2
        err = errors_only(capsys.readouterr().err)
        assert f"another run (pid {os.getpid()} on this host" in err and "Traceback" not in err
        assert _simulate(scene_files, finished) == 2
        assert "another run" in capsys.readouterr().err
    assert tree(finished) == before


def test_a_stale_lock_is_taken_over_with_a_note(scene_files, finished, capsys):
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    import socket
    (finished / LOCK).write_text(json.dumps({"pid": gone.pid, "host": socket.gethostname(), "started": "x"}))
    assert _recon(scene_files, finished, "--iterations", "3") == 0
    assert f"taking over the lock of a run that is gone (pid {gone.pid}" in capsys.readouterr().err
    assert not (finished / LOCK).exists()


def test_new_run_into_a_finished_folder_replaces_the_whole_set(scene_files, finished, monkeypatch, capsys):
    """The new run's checkpoints stay in the staging area; a failure leaves the old set,
    checkpoint included; a success replaces all of it."""
    before = tree(finished)
    monkeypatch.setattr(outputs, "write_json", _enospc_on_call(1)(outputs.write_json))
    assert _recon(scene_files, finished, "--iterations", "12", "--checkpoint-every", "5") == 2
    capsys.readouterr()
    assert visible_tree(finished) == before                   # checkpoint.npz of iteration 8 too
    monkeypatch.undo()
    assert _recon(scene_files, finished, "--iterations", "12") == 0
    rep = json.loads((finished / "report.json").read_text())
    with np.load(finished / "checkpoint.npz") as z:
        assert int(z["scalars"][0]) == 12 == rep["iterations_done"]
        x = (z["x"].astype(np.float64) * rep.get("scale_from_solver_units", 1.0)).astype(np.float32)
        np.testing.assert_array_equal(x, np.load(finished / "recon.npy"))     # the iterate in the solver's units
    assert (finished / "notes.txt").read_text() == "mine" and (finished / "sub" / "keep.npy").read_bytes() == b"x"
    assert not [p for p in finished.iterdir() if p.name.startswith(".")]


def test_journal_is_rolled_forward_and_a_stray_staging_folder_discarded(tmp_path):
    (tmp_path / "a.json").write_text('"old"')
    (tmp_path / "b.json").write_text('"old"')
    s = OutputSet(tmp_path, {"a.json", "b.json"}).open()
    s.write("a.json", lambda p: p.write_text('"new"'))
    s.write("b.json", lambda p: p.write_text('"new"'))
    # a crash after the journal and the first rename: the folder mixes the two sets ...
    (tmp_path / JOURNAL).write_text(json.dumps({"move": ["a.json", "b.json"], "remove": []}))
    os.replace(tmp_path / STAGING / "a.json", tmp_path / "a.json")
    (tmp_path / LOCK).unlink()
    # ... until the next run (or recover) completes the replacement
    recover(tmp_path)
    assert (tmp_path / "a.json").read_text() == (tmp_path / "b.json").read_text() == '"new"'
    assert not (tmp_path / JOURNAL).exists() and not (tmp_path / STAGING).exists()
    # a staging folder without a journal is an unfinished run: the old set stays
    s = OutputSet(tmp_path, {"a.json", "b.json"}).open()
    s.write("a.json", lambda p: p.write_text('"newer"'))
    (tmp_path / LOCK).unlink()
    with OutputSet(tmp_path, {"a.json", "b.json"}):
        pass
    assert (tmp_path / "a.json").read_text() == '"new"' and not (tmp_path / STAGING).exists()


def test_second_ctrl_c_during_the_commit_is_deferred(tmp_path):
    import signal
    (tmp_path / "a.json").write_text('"old"')
    (tmp_path / "b.json").write_text('"old"')
    with OutputSet(tmp_path, {"a.json", "b.json"}) as s:
        s.write("a.json", lambda p: p.write_text('"new"'))
        s.write("b.json", lambda p: p.write_text('"new"'))
        real = os.replace

        def replace_with_ctrl_c(src, dst):
            os.kill(os.getpid(), signal.SIGINT)         # Ctrl-C between the renames
            return real(src, dst)
        os.replace = replace_with_ctrl_c
        try:
            with pytest.raises(KeyboardInterrupt):
                s.commit()
        finally:
            os.replace = real
    assert (tmp_path / "a.json").read_text() == (tmp_path / "b.json").read_text() == '"new"'


# -- write side: the output folder is checked before any work ----------------------------

@pytest.fixture
def no_model(monkeypatch):
    import flame_tomography.backend.model.system as system

    class NoModel:
        def __init__(self, *a, **k):
            raise AssertionError("a model was built before the output folder was checked")
    monkeypatch.setattr(system, "SystemModel", NoModel)


def test_out_on_a_file_or_under_a_file_before_any_work(scene_files, tmp_path, no_model, capsys):
    f = tmp_path / "file.txt"
    f.write_text("mine")
    for verb in (_recon, _simulate):
        assert verb(scene_files, f) == 2
        err = errors_only(capsys.readouterr().err)
        assert err == f"error: --out {str(f)!r} exists and is not a folder\n"
        assert verb(scene_files, f / "sub") == 2
        err = errors_only(capsys.readouterr().err)
        assert "cannot create the output folder (Not a directory)" in err and err.count("\n") == 1
    assert f.read_text() == "mine"


def test_read_only_out_before_any_work(scene_files, tmp_path, no_model, capsys):
    ro = tmp_path / "ro"
    with tmpfs(ro, "1m", "ro"):
        for verb in (_recon, _simulate):
            assert verb(scene_files, ro / "out") == 2
            err = errors_only(capsys.readouterr().err)
            assert "Read-only file system" in err and err.count("\n") == 1
            assert verb(scene_files, ro) == 2
            err = errors_only(capsys.readouterr().err)
            assert "Read-only file system" in err and err.count("\n") == 1


def test_unwritable_out_without_root(scene_files, tmp_path, no_model, capsys):
    if os.geteuid() == 0:
        pytest.skip("running as root: chmod does not stop writes (the read-only mount test covers it)")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert _recon(scene_files, ro) == 2
        assert "Permission denied" in capsys.readouterr().err
    finally:
        ro.chmod(0o755)


# -- --resume checks what it resumes -----------------------------------------------------

@pytest.fixture
def stopped(scene_files, tmp_path, capsys):
    """A run stopped after 5 of 8 iterations (checkpoint at 5), run with --absolute or not."""
    def make(*flags):
        out = tmp_path / ("abs" if flags else "rel")
        assert _recon(scene_files, out, "--iterations", "5", *flags) == 0
        capsys.readouterr()
        return out
    return make


def _resume(scene_files, out, scene=None, images=None, *flags):
    return main(["reconstruct", str(scene or scene_files / "scene.toml"), "--images",
                 str(images or scene_files / "images"), "--out", str(out), "--backend", "csr", "--quiet",
                 "--iterations", "8", "--resume", *flags])


@pytest.mark.parametrize("flags", [(), ("--absolute",)])
def test_resume_names_what_changed(scene_files, stopped, tmp_path, capsys, flags):
    out = stopped(*flags)
    before = tree(out)
    # other images
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    from flame_tomography.backend.files.io import read_image
    for n in "abc":
        write_image(imgs / f"{n}.exr", read_image(scene_files / "images" / f"{n}.exr") * (1.5 if n == "c" else 1))
    assert _resume(scene_files, out, None, imgs, *flags) == 2
    err = errors_only(capsys.readouterr().err)
    assert "image of camera 'c' changed" in err and "'a'" not in err and err.count("\n") == 1
    # a moved camera
    moved = tmp_path / "moved.toml"
    moved.write_text(Scene.from_dict(scene_dict(yaw_b=31.0)).to_toml())
    assert _resume(scene_files, out, moved, None, *flags) == 2
    err = errors_only(capsys.readouterr().err)
    assert "camera 'b' geometry changed" in err and "beta" not in err
    # another beta
    other = tmp_path / "beta.toml"
    other.write_text(Scene.from_dict(scene_dict(iterations=8, beta=2e-6)).to_toml())
    assert _resume(scene_files, out, other, None, *flags) == 2
    assert "reconstruction.beta changed (checkpoint 1e-06, now 2e-06)" in capsys.readouterr().err
    # relative against absolute
    assert _resume(scene_files, out, None, None, *(() if flags else ("--absolute",))) == 2
    assert "absolute (--absolute)" in capsys.readouterr().err
    assert tree(out) == before
    assert _resume(scene_files, out, None, None, *flags) == 0          # unchanged inputs: it resumes


def _rewrite_checkpoint(path, **changes):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


@pytest.mark.parametrize("damage, message", [
    ("shape", "its volume has shape (4, 4, 4), the scene's (8, 8, 8)"),
    ("nan", "x holds NaN or inf"),
    ("dtype", "x has dtype <U1, expected floating point"),
    ("truncated", "not a usable reconstruction checkpoint"),
    ("bitflip", "not a usable reconstruction checkpoint"),
])
def test_a_damaged_checkpoint_is_one_clear_line(scene_files, stopped, capsys, damage, message):
    out = stopped()
    ck = out / "checkpoint.npz"
    if damage == "shape":
        _rewrite_checkpoint(ck, x=np.full((4, 4, 4), 7e33), x_prev=np.full((4, 4, 4), 7e33))
    elif damage == "nan":
        with np.load(ck) as z:
            x = z["x"].copy()
        x[1, 2, 3] = np.nan
        _rewrite_checkpoint(ck, x=x)
    elif damage == "dtype":
        _rewrite_checkpoint(ck, x=np.array(["a"]))
    elif damage == "truncated":
        ck.write_bytes(ck.read_bytes()[: ck.stat().st_size // 2])
    else:
        data = bytearray(ck.read_bytes())
        data[len(data) // 3] ^= 0x10
        ck.write_bytes(bytes(data))
    before = tree(out)
    assert _resume(scene_files, out) == 2
    err = errors_only(capsys.readouterr().err)
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert tree(out) == before


def _killed_in_phase_one(tmp_path):
    """Old a.json, b.json, c.json; a new a.json, b.json staged and journalled; the old a.json
    moved aside: the state a kill between the first renames of the commit leaves."""
    from flame_tomography.backend.files.output_set import BACKUP
    for n in "abc":
        (tmp_path / f"{n}.json").write_text('"old"')
    s = OutputSet(tmp_path, {"a.json", "b.json", "c.json"}).open()
    s.write("a.json", lambda p: p.write_text('"new"'))
    s.write("b.json", lambda p: p.write_text('"new"'))
    (tmp_path / JOURNAL).write_text(json.dumps({"move": ["a.json", "b.json"], "remove": ["c.json"]}))
    (tmp_path / BACKUP).mkdir()
    os.replace(tmp_path / "a.json", tmp_path / BACKUP / "a.json")
    (tmp_path / LOCK).unlink()


def test_a_kill_between_the_phases_is_rolled_forward(tmp_path):
    from flame_tomography.backend.files.output_set import BACKUP
    _killed_in_phase_one(tmp_path)
    assert "completed the interrupted replacement of 2 file(s)" in recover(tmp_path)
    assert {p.name: p.read_text() for p in tmp_path.iterdir()} == {"a.json": '"new"', "b.json": '"new"'}
    assert not (tmp_path / BACKUP).exists()


def test_recovery_whose_rename_fails_restores_the_old_set(tmp_path, monkeypatch):
    _killed_in_phase_one(tmp_path)
    monkeypatch.setenv("FLAME_TOMO_FAIL_RENAME", "b.json")
    note = recover(tmp_path)
    assert "undid an interrupted replacement, the old set is kept" in note
    assert {p.name: p.read_text() for p in tmp_path.iterdir()} == {n: '"old"' for n in ("a.json", "b.json", "c.json")}


def test_a_failed_rename_in_phase_two_moves_the_new_files_back(tmp_path, monkeypatch):
    """The rename of the last new file fails after the others are in place: all go back."""
    (tmp_path / "a.json").write_text('"old"')
    (tmp_path / "notes.txt").write_text("mine")
    monkeypatch.setenv("FLAME_TOMO_FAIL_RENAME", "z.json")       # z.json is new: only its move-in fails
    with OutputSet(tmp_path, {"a.json", "m.json", "z.json"}) as s:
        for n in ("a", "m", "z"):
            s.write(f"{n}.json", lambda p: p.write_text('"new"'))
        with pytest.raises(OutputError, match=r"z.json: cannot replace \(Operation not permitted\); the output "
                                              r"folder is unchanged"):
            s.commit()
    assert {p.name: p.read_text() for p in tmp_path.iterdir()} == {"a.json": '"old"', "notes.txt": "mine"}
