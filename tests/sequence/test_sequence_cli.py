"""``flame-tomography reconstruct-sequence`` as a user runs it: its own LocalCluster, progress
on stderr, Ctrl-C that cancels cleanly, a second run that does only the frames not done."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import sequence_data as sd

REPO = Path(__file__).resolve().parents[2]


def _command(scene, out, *extra):
    return [sys.executable, "-m", "flame_tomography", "reconstruct-sequence", str(scene), "--out", str(out),
            "--workers", "1", *extra]


def _frames_recorded(out) -> int:
    try:
        return len(json.loads((out / "sequence.json").read_text())["frames"])
    except (OSError, ValueError, KeyError):
        return 0


def test_ctrl_c_cancels_and_a_second_run_does_the_rest(tmp_path, frames):
    scene = sd.write_sequence(tmp_path, frames)
    out = tmp_path / "out"
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    # enough iterations that the frames after the first take longer than Ctrl-C takes to arrive
    proc = subprocess.Popen(_command(scene, out, "--iterations", "150", "--frames", "0:2"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    deadline = time.time() + 90
    while time.time() < deadline and proc.poll() is None and not _frames_recorded(out):
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGINT)             # the client only (its own session): as Ctrl-C reaches it
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "cancelled" in stderr and "Traceback" not in stderr, stderr
    rec = json.loads((out / "sequence.json").read_text())
    done = [e["frame"] for e in rec["frames"]]
    assert rec.get("cancelled") and 1 <= len(done) < 3, rec
    assert not (out / ".flametomo.lock").exists() and not (out / ".flametomo-staging").exists()
    kept = {f: os.stat(out / f).st_mtime_ns for k in done for f in (f"recon_{k:04d}.npy", f"report_{k:04d}.json")}
    again = subprocess.run(_command(scene, out, "--iterations", "150", "--frames", "0:2"), capture_output=True,
                           text=True, env=env, timeout=180)
    assert again.returncode == 0, again.stderr
    assert f"{len(done)} frame(s) already done" in again.stderr
    assert "frames/h" in again.stderr and "about" in again.stderr            # progress: rate, time left
    assert "dashboard:" in again.stderr
    rec = json.loads((out / "sequence.json").read_text())
    assert [e["frame"] for e in rec["frames"]] == [0, 1, 2] and not rec.get("cancelled")
    assert {f: os.stat(out / f).st_mtime_ns for f in kept} == kept
