"""``reconstruct-sequence`` as a user meets its failures: a bad or silent scheduler, a missing
or unreadable frame, frames past the recording, more workers than frames, Ctrl-C twice.  Each
is said in one line on stderr (no traceback, no Dask log record, no worker's noise), and the
output folder holds whole frame sets only (no lock, no staging folder)."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
import sequence_data as sd
from reliability.reliability_helpers import cli, env

from flame_tomography.backend import sequence
from flame_tomography.backend.cli.main import main
from flame_tomography.backend.files.output_set import LOCK, STAGING
from flame_tomography.backend.scene.scene import Scene

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

NOISE = ("Traceback", "distributed.", "Compute Failed", "KeyboardInterrupt", "terminate called")


def _device_notice(line: str) -> bool:
    """The machine's own notices (a device skipped, the host path): one line each, not the run's."""
    return line.startswith(("warning: OpenCL device", "warning: running on the host"))


def _quiet(stderr: str) -> None:
    for word in NOISE:
        assert word not in stderr, stderr


def _whole_sets(out) -> list[int]:
    """The frames ``sequence.json`` lists, each set complete on disk, and nothing else there."""
    names = {p.name for p in out.iterdir()}
    assert LOCK not in names and STAGING not in names, names
    rec = json.loads((out / "sequence.json").read_text())
    expected = {"sequence.json"}
    for entry in rec["frames"]:
        files = set(entry["files"])
        assert set(sequence.frame_files(entry["frame"])[::2]) <= files      # the .npy and the report at least
        expected |= files
    assert names == expected, (names, expected)
    return [e["frame"] for e in rec["frames"]]


def _one_error_line(capsys) -> str:
    lines = [line for line in capsys.readouterr().err.strip().splitlines() if not _device_notice(line)]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


@pytest.mark.parametrize("address,why", [
    ("notaurl", "missing port number"),
    ("tcp://:::", "invalid address"),
    ("foo://host:8786", "unknown address scheme"),
    ("tcp://127.0.0.1:99999", "port 99999 is not in 1..65535"),
])
def test_a_malformed_scheduler_address_is_one_line_before_any_work(tmp_path, frames, capsys, address, why):
    scene = sd.write_sequence(tmp_path, frames[:2])
    assert main(["reconstruct-sequence", str(scene), "--out", str(tmp_path / "out"), "--scheduler", address]) == 2
    err = _one_error_line(capsys)
    assert f"--scheduler {address!r}" in err and why in err and "expected tcp://HOST:PORT" in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("server,why", [("none", "refused"), ("silent", "sends no dask handshake")])
def test_a_scheduler_that_does_not_answer_is_one_line_within_seconds(tmp_path, frames, capsys, server, why):
    """``none``: nobody listens on the port; ``silent``: a server accepts and says nothing."""
    scene = sd.write_sequence(tmp_path, frames[:2])
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        if server == "silent":
            s.listen()                           # the kernel accepts; nobody answers
        else:
            s.close()
        t0 = time.perf_counter()
        assert main(["reconstruct-sequence", str(scene), "--out", str(tmp_path / "out"),
                     "--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
        assert time.perf_counter() - t0 < sequence.CONNECT_TIMEOUT_S + 10
    err = _one_error_line(capsys)
    assert f"tcp://127.0.0.1:{port}: no scheduler answers within" in err and why in err.lower(), err
    assert not (tmp_path / "out").exists()


def test_a_pattern_that_matches_nothing_and_frames_past_the_recording_are_one_line(tmp_path, frames, capsys):
    root = tmp_path / "seq"
    scene_path = sd.write_sequence(root, frames[:3])
    d = sd.scene_dict("imgs/{camera}/{frame:04d}.tif", last=2)
    (root / "typo.toml").write_text(Scene.from_dict(d).to_toml())
    assert main(["reconstruct-sequence", str(root / "typo.toml"), "--out", str(tmp_path / "out")]) == 2
    err = _one_error_line(capsys)
    assert "pattern = 'imgs/{camera}/{frame:04d}.tif' matches no image of frames 0 to 2" in err, err
    assert str(root / "imgs" / "front" / "0000.tif") in err
    assert main(["reconstruct-sequence", str(scene_path), "--out", str(tmp_path / "out"), "--frames", "0:9"]) == 2
    err = _one_error_line(capsys)
    assert "--frames 0:9: frames 3 to 9 have no image for any camera" in err and "--frames 0:2" in err, err
    assert not (tmp_path / "out").exists()
    # what `check` calls: the same refusal, and the frames to do when there is one
    with pytest.raises(sequence.SequenceError, match="frames 3 to 9 have no image"):
        sequence.check_sequence(Scene.load(scene_path), "0:9")
    (root / "images" / "left" / "0001.tif").unlink()
    ready, missing = sequence.check_sequence(Scene.load(scene_path))
    assert ready == [0, 2] and [(m.frame, m.camera) for m in missing] == [(1, "left")]


def test_a_missing_and_an_unreadable_frame_are_one_line_each_quiet_or_not(tmp_path, frames):
    scene = sd.write_sequence(tmp_path, frames[:3])
    (tmp_path / "images" / "right" / "0001.tif").write_bytes(b"II*\0 not a TIFF any more")
    (tmp_path / "images" / "left" / "0002.tif").unlink()
    out = tmp_path / "out"
    rc, stdout, stderr = cli("reconstruct-sequence", scene, "--out", out, "--workers", "1")
    assert rc == 2, stderr
    _quiet(stderr)
    failed = [line for line in stderr.splitlines() if "0001.tif" in line]
    assert failed == [line for line in failed if line.startswith("error: frame 1 failed: camera 'right': image: ")]
    assert len(failed) == 1, stderr
    assert "frames 2/2 (1 failed)" in stderr                     # the progress, without the reason again
    assert _whole_sets(out) == [0]
    # --quiet: no progress, the warning about the result and the error stay (a restart: frame 0 kept);
    # Dask's default HTTP port taken, as by another cluster, must not add its warning
    with socket.socket() as taken:
        with contextlib.suppress(OSError):      # held by someone already: the same case
            taken.bind(("127.0.0.1", 8787))
            taken.listen()
        rc, stdout, stderr = cli("reconstruct-sequence", scene, "--out", out, "--workers", "1", "--quiet")
    assert rc == 2, stderr
    lines = [line for line in stderr.strip().splitlines() if not _device_notice(line)]
    assert len(lines) == 2, stderr
    assert lines[0].startswith("warning: skipped frame 2: camera 'left' has no image") and "0002.tif" in lines[0]
    assert lines[1] == failed[0]
    assert _whole_sets(out) == [0]


def test_more_workers_than_frames_are_capped_with_a_note(tmp_path, frames):
    scene = sd.write_sequence(tmp_path, frames[:2])
    out = tmp_path / "out"
    rc, _, stderr = cli("reconstruct-sequence", scene, "--out", out, "--workers", "8")
    assert rc == 0, stderr
    _quiet(stderr)
    n = min(2, os.cpu_count() or 1)
    assert f"note: --workers 8: starting {n} worker(s): capped at 2 (one per frame to do)" in stderr, stderr
    assert f"dask: {n} worker(s)" in stderr
    rec = json.loads((out / "sequence.json").read_text())
    assert len({e["worker_pid"] for e in rec["frames"]}) <= n
    assert _whole_sets(out) == [0, 1]


def test_the_worker_plan_caps_at_frames_cores_and_memory(tmp_path):
    scene = Scene.from_dict(sd.scene_dict(), base_dir=tmp_path)
    one = sequence.worker_bytes(scene)
    assert one > sequence.WORKER_BASE_BYTES
    plenty = 1e15
    assert sequence.plan_workers(scene, None, 6, cpus=16, available=plenty) == (1, [])
    assert sequence.plan_workers(scene, 4, 6, cpus=16, available=plenty) == (4, [])
    n, notes = sequence.plan_workers(scene, 8, 2, cpus=16, available=plenty)
    assert n == 2 and "capped at 2 (one per frame to do)" in notes[0]
    n, notes = sequence.plan_workers(scene, 8, 20, cpus=3, available=plenty)
    assert n == 3 and "3 (the machine's cores)" in notes[0]
    n, notes = sequence.plan_workers(scene, 8, 20, cpus=16, available=2.5 * one)
    assert n == 2 and "each needs about" in notes[0] and "available" in notes[0]
    with pytest.raises(sequence.SequenceError, match="one worker process needs about .* available"):
        sequence.plan_workers(scene, 2, 20, cpus=16, available=0.5 * one)


@pytest.mark.parametrize("to", ["client", "terminal"])
def test_ctrl_c_twice_cancels_cleanly(tmp_path, frames, to):
    """``client``: SIGINT to the client process alone; ``terminal``: to its process group, as a
    terminal's Ctrl-C reaches the worker processes too.  The second lands in the clean-up: the
    commits are slowed (FLAME_TOMO_COMMIT_DELAY_S) so that it outlasts the gap between the two."""
    scene = sd.write_sequence(tmp_path, frames[:3])
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "flame_tomography", "reconstruct-sequence", str(scene), "--out",
                             str(out), "--workers", "1", "--iterations", "150"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=to == "terminal",
                            env=env() | {"FLAME_TOMO_COMMIT_DELAY_S": "0.3"})

    def ctrl_c():
        if to == "terminal":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGINT)
    try:
        deadline = time.time() + 90
        while time.time() < deadline and proc.poll() is None and not (out / "report_0000.json").exists():
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.5)                          # frame 0 being written, frame 1 in progress
        ctrl_c()
        time.sleep(0.2)
        ctrl_c()
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr
    _quiet(stderr)
    assert "cancelled" in stderr
    done = _whole_sets(out)
    assert 1 <= len(done) < 3 and done[0] == 0, done
    assert f"frames written: {len(done)} this run" in stdout, stdout       # what the user is told is on disk
    assert json.loads((out / "sequence.json").read_text())["cancelled"]


def test_a_finished_run_in_process_gives_ctrl_c_back(tmp_path, frames, capsys):
    """main() called in a process that goes on (a notebook, these tests): its Ctrl-C handler
    is the caller's again afterwards, and the progress goes to stderr, the summary to stdout."""
    scene = sd.write_sequence(tmp_path, frames[:1])
    before = signal.getsignal(signal.SIGINT)
    assert main(["reconstruct-sequence", str(scene), "--out", str(tmp_path / "out"), "--workers", "1"]) == 0
    assert signal.getsignal(signal.SIGINT) is before
    captured = capsys.readouterr()
    _quiet(captured.err)
    assert "frames written: 1 this run" in captured.out
    assert _whole_sets(tmp_path / "out") == [0]


def test_ctrl_c_twice_while_the_cluster_starts(tmp_path, frames):
    """Ctrl-C from a terminal (the process group) as soon as the first worker process exists,
    while the local cluster starts and its workers import: cancelled, nothing left behind, and
    no worker's traceback."""
    psutil = pytest.importorskip("psutil")       # Dask's own dependency
    scene = sd.write_sequence(tmp_path, frames[:2])
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "flame_tomography", "reconstruct-sequence", str(scene), "--out",
                             str(out), "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env=env())
    try:
        deadline = time.time() + 60
        while time.time() < deadline and proc.poll() is None and not _worker_started(psutil, proc.pid):
            time.sleep(0.01)
        assert proc.poll() is None, proc.communicate()
        os.killpg(proc.pid, signal.SIGINT)
        time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr
    _quiet(stderr)
    assert "cancelled" in stderr
    left = {p.name for p in out.iterdir()}
    assert LOCK not in left and STAGING not in left, left


def _worker_started(psutil, pid) -> bool:
    """A Dask worker process (multiprocessing's spawn) is among ``pid``'s children."""
    try:
        return any("spawn_main" in " ".join(c.cmdline()) for c in psutil.Process(pid).children(recursive=True))
    except psutil.Error:                         # one that ended meanwhile
        return False
