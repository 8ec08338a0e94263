"""Image sequences on Dask: a flame that rises and flickers over 6 frames, imaged
by the independent tracer (``tests/sequence_data.py``), reconstructed frame by frame on a
LocalCluster of 2 worker processes, against single-frame ``reconstruct`` of each frame."""
from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest
import sequence_data as sd

from flame_tomography.backend import sequence
from flame_tomography.backend.measurements.metrics import quality
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.solver import reconstruct

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def _mtimes(out, frames):
    return {f: os.stat(out / f).st_mtime_ns for k in frames for f in sequence.frame_files(k)}


def _centroid_y(v):
    y = np.arange(v.shape[1])[None, :, None]
    return float((v * y).sum() / v.sum())


@pytest.fixture(scope="module")
def first_run(tmp_path_factory, frames, client):
    """The sequence reconstructed once (what the other tests compare with)."""
    root = tmp_path_factory.mktemp("sequence")
    scene = Scene.load(sd.write_sequence(root, frames))
    t0 = time.perf_counter()
    run = sequence.reconstruct_sequence(scene, root / "out", client=client, progress=False)
    return root, scene, run, time.perf_counter() - t0


def test_every_frame_is_the_single_frame_reconstruction_with_the_held_gains(first_run):
    root, scene, run, _ = first_run
    out = root / "out"
    assert sorted(run.frames_done) == list(range(sd.FRAMES)) and not run.failed and not run.missing
    rec = json.loads((out / "sequence.json").read_text())
    assert [e["frame"] for e in rec["frames"]] == list(range(sd.FRAMES))          # in frame order
    # gains estimated once (frame 0) and held: within 2 % of the truth, the same for every frame
    for name, g in sd.GAINS.items():
        assert abs(run.gains[name] / g - 1) < 0.02, (name, run.gains)
    assert all(e["gains"] == run.gains for e in rec["frames"])
    # one operator build per worker process, not per task
    pids = {e["worker_pid"] for e in rec["frames"]}
    assert sum(e["operators_built"] for e in rec["frames"]) <= len(pids) < sd.FRAMES
    rises = []
    for k in range(sd.FRAMES):
        got = np.load(out / f"recon_{k:04d}.npy")
        single = reconstruct(run.scene, sequence.load_frame(run.scene, k), settings=run.settings, gains=run.gains)
        scale = float(np.abs(single.volume).max())
        assert np.max(np.abs(got - single.volume)) <= 1e-5 * scale, k          # float32 rounding
        q = quality(got, sd.truth(k))
        assert q["correlation"] > 0.85 and abs(q["sum_ratio"] - 1) < 0.1, (k, q)
        rises.append(_centroid_y(got) - _centroid_y(sd.truth(k)))
        report = json.loads((out / f"report_{k:04d}.json").read_text())
        assert report["frame"] == k and report["gains"] == run.gains
    assert max(abs(r) for r in rises) < 0.25          # the flame rises 0.5 voxel a frame: followed to 1/4 voxel


def test_restart_does_only_missing_frames(first_run, client):
    root, scene, run, _ = first_run
    out = root / "out"
    before = _mtimes(out, range(sd.FRAMES))
    again = sequence.reconstruct_sequence(scene, out, client=client, progress=False)
    assert again.frames_done == [] and again.frames_skipped == list(range(sd.FRAMES))
    assert _mtimes(out, range(sd.FRAMES)) == before
    # two frames lost: only they are made again, and to the same bytes
    kept = {f: (out / f).read_bytes() for f in sequence.frame_files(2)}
    for f in sequence.frame_files(2) + sequence.frame_files(4)[:1]:
        (out / f).unlink()
    third = sequence.reconstruct_sequence(scene, out, client=client, progress=False)
    assert sorted(third.frames_done) == [2, 4]
    assert (out / "recon_0002.npy").read_bytes() == kept["recon_0002.npy"]
    after = _mtimes(out, range(sd.FRAMES))
    assert all(after[f] == before[f] for k in (0, 1, 3, 5) for f in sequence.frame_files(k))
    # a client stopped after writing frame 5's set but before sequence.json named it: the frame's
    # report says it belongs to this sequence, so it is taken as done, not made again
    rec = json.loads((out / "sequence.json").read_text())
    rec["frames"] = [e for e in rec["frames"] if e["frame"] != 5]
    (out / "sequence.json").write_text(json.dumps(rec))
    fourth = sequence.reconstruct_sequence(scene, out, client=client, progress=False)
    assert fourth.frames_done == [] and 5 in fourth.frames_skipped
    assert _mtimes(out, [5]) == {f: after[f] for f in sequence.frame_files(5)}
    assert [e["frame"] for e in json.loads((out / "sequence.json").read_text())["frames"]] == list(range(sd.FRAMES))


def test_a_worker_killed_mid_run_and_the_run_completes(tmp_path, frames, first_run, client):
    scene = Scene.load(sd.write_sequence(tmp_path, frames))
    out = tmp_path / "out"
    done = {}

    def run():
        done["run"] = sequence.reconstruct_sequence(scene, out, client=client, progress=False)
    th = threading.Thread(target=run)
    th.start()
    deadline, victim = time.time() + 60, None
    while victim is None and time.time() < deadline and th.is_alive():
        busy = client.processing()                       # worker address -> the task keys it has
        victim = next((w for w, keys in busy.items() if any(str(k).startswith("frame-") for k in keys)), None)
        time.sleep(0.02)
    assert victim is not None, "no frame task was seen running"
    pid = client.run(os.getpid, workers=[victim])[victim]
    os.kill(pid, signal.SIGKILL)
    th.join(120)
    assert not th.is_alive()
    result = done["run"]
    assert sorted(result.frames_done) == list(range(sd.FRAMES)) and not result.failed
    assert pid not in client.run(os.getpid).values()              # the worker was replaced
    first = first_run[0] / "out"
    for k in range(sd.FRAMES):           # the same results as the undisturbed run
        assert np.array_equal(np.load(out / f"recon_{k:04d}.npy"), np.load(first / f"recon_{k:04d}.npy")), k


def test_missing_and_corrupt_frames_are_reported_and_the_others_finish(tmp_path, frames, client):
    scene = Scene.load(sd.write_sequence(tmp_path, frames))
    (tmp_path / "images" / "left" / "0003.tif").unlink()
    (tmp_path / "images" / "right" / "0004.tif").write_bytes(b"II*\0 this is not a TIFF any more")
    with pytest.raises(sequence.SequenceError, match=r"--strict.*frame 3: camera 'left' has no image .*0003\.tif"):
        sequence.reconstruct_sequence(scene, tmp_path / "strict", client=client, strict=True, progress=False)
    assert not (tmp_path / "strict" / "sequence.json").exists()
    run = sequence.reconstruct_sequence(scene, tmp_path / "out", client=client, progress=False)
    assert [(m.frame, m.camera) for m in run.missing] == [(3, "left")]
    assert list(run.failed) == [4] and "right" in run.failed[4] and "0004.tif" in run.failed[4]
    assert sorted(run.frames_done) == [0, 1, 2, 5]
    rec = json.loads((tmp_path / "out" / "sequence.json").read_text())
    assert [e["frame"] for e in rec["frames"]] == [0, 1, 2, 5]
    assert rec["failed"][0]["frame"] == 4 and rec["missing"][0]["camera"] == "left"
    assert not (tmp_path / "out" / "recon_0004.npy").exists()


def test_warm_start_chains_the_frames(tmp_path, frames, client):
    """(through a running scheduler's address, as ``--scheduler`` connects)"""
    scene = Scene.load(sd.write_sequence(tmp_path, frames[:3]))
    run = sequence.reconstruct_sequence(scene, tmp_path / "out", scheduler=client.scheduler.address,
                                        warm_start=True, progress=False)
    assert sorted(run.frames_done) == [0, 1, 2]
    out = tmp_path / "out"
    prev = np.load(out / "recon_0000.npy")
    for k in (1, 2):
        single = reconstruct(run.scene, sequence.load_frame(run.scene, k), settings=run.settings, gains=run.gains,
                             x0=prev)
        got = np.load(out / f"recon_{k:04d}.npy")
        assert np.max(np.abs(got - single.volume)) <= 1e-5 * float(np.abs(single.volume).max()), k
        prev = got
    cold = reconstruct(run.scene, sequence.load_frame(run.scene, 2), settings=run.settings, gains=run.gains)
    assert not np.allclose(cold.volume, prev)          # the warm start did change the result
    # started again without frame 2: it starts from frame 1's file, and comes out the same
    for f in sequence.frame_files(2):
        (out / f).unlink()
    again = sequence.reconstruct_sequence(scene, out, client=client, warm_start=True, progress=False)
    assert again.frames_done == [2] and again.frames_skipped == [0, 1]
    assert np.array_equal(np.load(out / "recon_0002.npy"), prev)


def test_multi_page_tiffs_and_frame_offsets_give_the_same_frames(tmp_path, frames):
    numbered = Scene.load(sd.write_sequence(tmp_path / "numbered", frames[:3]))
    paged = Scene.load(sd.write_sequence(tmp_path / "paged", frames[:3], multi_page=True))
    # the left camera's numbering starts at 7: its files 0007.tif.., and frame_offset = 7 says so
    root = tmp_path / "shifted"
    sd.write_sequence(root, frames[:3])
    for k in (2, 1, 0):
        os.replace(root / "images" / "left" / f"{k:04d}.tif", root / "images" / "left" / f"{k + 7:04d}.tif")
    d = sd.scene_dict(last=2)
    next(c for c in d["camera"] if c["name"] == "left")["measurement"] = {"frame_offset": 7}
    (root / "scene.toml").write_text(_toml(d))
    shifted = Scene.load(root / "scene.toml")
    assert sequence.scan(numbered, [0, 1, 2])[0] == [0, 1, 2]
    for k in range(3):
        a = sequence.load_frame(numbered, k)
        for other in (paged, shifted):
            b = sequence.load_frame(other, k)
            for name in a:
                assert np.array_equal(a[name].image, b[name].image), (k, name)
    ok, missing = sequence.scan(paged, [0, 1, 2, 3])
    assert ok == [0, 1, 2] and {m.camera for m in missing} == set(sd.YAWS) and "no page 3" in missing[0].why


@pytest.mark.parametrize("change,message", [
    ({"pattern": "images/{frame}.tif"}, r"sequence\.pattern = 'images/\{frame\}\.tif': expected a file pattern with "
                                        r"\{camera\}"),
    ({"pattern": "images/{camera}/{frme}.tif"}, r"sequence\.pattern = .*expected a file pattern"),
    ({"last": -1}, r"sequence\.last = -1: expected an integer >= 0"),
    ({"first": 4, "last": 2}, r"sequence\.last = 2: expected a frame number >= sequence\.first = 4"),
    ({"step": 0}, r"sequence\.step = 0: expected an integer >= 1"),
    ({"stpe": 2}, r"sequence\.stpe: unknown key \(did you mean 'step'\?\)"),
    ({"gain_frames": 1.5}, r"sequence\.gain_frames = 1\.5: expected an integer"),
])
def test_bad_sequence_keys_are_one_line_errors(tmp_path, capsys, change, message):
    from flame_tomography.backend.cli.main import main
    d = sd.scene_dict()
    d["sequence"] |= change
    (tmp_path / "scene.toml").write_text(_toml(d))
    assert main(["reconstruct-sequence", str(tmp_path / "scene.toml"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ")
    import re
    assert re.search(message, err), err
    assert not (tmp_path / "out").exists()            # refused before anything is written


def test_bad_frames_and_no_sequence_are_one_line_errors(tmp_path, capsys):
    from flame_tomography.backend.cli.main import main
    d = sd.scene_dict()
    (tmp_path / "scene.toml").write_text(_toml(d))
    for frames in ("3", "4:2", "a:b", "1:5:0"):
        assert main(["reconstruct-sequence", str(tmp_path / "scene.toml"), "--frames", frames,
                     "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"--frames {frames!r}: expected A:B" in err, err
    del d["sequence"]
    (tmp_path / "plain.toml").write_text(_toml(d))
    assert main(["reconstruct-sequence", str(tmp_path / "plain.toml"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no [sequence] section" in err
    assert not (tmp_path / "out").exists()


def _toml(d: dict) -> str:
    from flame_tomography.backend.scene.scene import dumps_toml
    return dumps_toml(d)
