"""Kill tests: ``reconstruct`` and ``simulate`` as subprocesses, stopped by SIGINT
or SIGKILL at seeded random moments (the commit slowed by FLAME_TOMO_COMMIT_DELAY_S so
that some land in it).  Once the folder is recovered (what the next run does first) it
holds either the old complete set or the new complete set, and a resumed reconstruction
ends where an uninterrupted one does."""
import json
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from reliability_helpers import RECON_SET, digest, env, report

from flame_tomography.backend.cli.main import main
from flame_tomography.backend.files.io import read_image
from flame_tomography.backend.files.output_set import recover

ITERATIONS = 12
SLOW_COMMIT = 0.15          # seconds per rename in the commit (FLAME_TOMO_COMMIT_DELAY_S)


def _args(verb, scene_files, out, *extra):
    common = ["--out", str(out), "--quiet"]
    if verb == "reconstruct":
        return ["reconstruct", str(scene_files / "scene.toml"), "--images", str(scene_files / "images"),
                "--backend", "csr", *common, *map(str, extra)]
    return ["simulate", str(scene_files / "scene.toml"), "--backend", "numpy", *common, *map(str, extra)]


def _popen(args, delay):
    return subprocess.Popen([sys.executable, "-m", "flame_tomography", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True,
                            env=env() | {"FLAME_TOMO_COMMIT_DELAY_S": str(delay)})


def _timed_run(args, delay) -> float:
    t0 = time.perf_counter()
    p = _popen(args, delay)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    return time.perf_counter() - t0


def _kill_at(args, delay, at, sig):
    p = _popen(args, delay)
    time.sleep(at)
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    return p.returncode, err


def _consistent_reconstruction(out) -> dict:
    """The folder holds one complete reconstruction: the files its report names, and the
    checkpoint's iterate (the solver's units) times the report's scale is recon.npy at the
    report's iteration count."""
    rep = report(out)
    present = {n for n in RECON_SET if (out / n).is_file()}
    assert present == set(rep["files"]) | {"report.json"}, (present, rep["files"])
    with np.load(out / "checkpoint.npz") as z:
        iteration, x = int(z["scalars"][0]), z["x"]
    assert iteration == rep["iterations_done"] == len(rep["cost"])
    scale = rep.get("scale_from_solver_units", 1.0)
    np.testing.assert_array_equal((x.astype(np.float64) * scale).astype(np.float32), np.load(out / "recon.npy"))
    assert rep["cancelled"] == (iteration < ITERATIONS)
    return rep


@pytest.fixture(scope="module")
def durations(scene_files, tmp_path_factory):
    """Seconds of an uninterrupted subprocess run of each verb, with the commit slowed or not."""
    root = tmp_path_factory.mktemp("timing")
    runs = {"reconstruct": ("--iterations", ITERATIONS, "--checkpoint-every", 1), "simulate": ("--noise", "100,0,2")}
    return {(verb, delay): _timed_run(_args(verb, scene_files, root / f"{verb}{delay}", *extra), delay)
            for verb, extra in runs.items() for delay in (0.0, SLOW_COMMIT)}


def _kill_reconstruct(scene_files, tmp_path, durations, sig, trials, seed):
    rng = random.Random(seed)
    ref = tmp_path / "ref"
    assert main(_args("reconstruct", scene_files, ref, "--iterations", ITERATIONS)) == 0
    reference = np.load(ref / "recon.npy")
    seen = set()
    for trial in range(trials):
        delay = SLOW_COMMIT if trial % 2 == seed % 2 else 0.0
        out = tmp_path / f"k{trial}"
        assert main(_args("reconstruct", scene_files, out, "--iterations", 4)) == 0       # the old set
        old = digest(out, RECON_SET)
        at = rng.uniform(0.3, 1.05) * durations["reconstruct", delay]
        rc, err = _kill_at(_args("reconstruct", scene_files, out, "--iterations", ITERATIONS,
                                 "--checkpoint-every", 1), delay, at, sig)
        recover(out, keep_checkpoint=True)
        if digest(out, RECON_SET) == old:
            seen.add("old")
        else:
            _consistent_reconstruction(out)
            seen.add("new")
        assert main(_args("reconstruct", scene_files, out, "--iterations", ITERATIONS, "--resume")) == 0, err
        rep = _consistent_reconstruction(out)
        assert rep["iterations_done"] == ITERATIONS and not rep["cancelled"]
        np.testing.assert_allclose(np.load(out / "recon.npy"), reference, rtol=1e-6, atol=1e-7 * reference.max())
    return seen


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_kill_reconstruct(scene_files, tmp_path, durations, sig):
    _kill_reconstruct(scene_files, tmp_path, durations, sig, trials=1, seed=int(sig))


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_kill_reconstruct_many_moments(scene_files, tmp_path, durations, sig):
    seen = _kill_reconstruct(scene_files, tmp_path, durations, sig, trials=12, seed=100 + int(sig))
    assert seen == {"old", "new"}, seen


def _simulation_signature(out) -> dict:
    """The images' pixels (an EXR's bytes hold its time of writing) and the manifest
    without its timings."""
    manifest = json.loads((out / "manifest.json").read_text())
    for cam in manifest["cameras"]:
        cam.pop("timings")
    sig = {"manifest.json": manifest}
    for cam in manifest["cameras"]:
        for k in ("image", "preview"):
            sig[cam[k]] = read_image(out / cam[k]).tobytes()
    present = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    assert present == set(sig), (present, set(sig))
    return sig


def _kill_simulate(scene_files, tmp_path, durations, sig, trials, seed):
    rng = random.Random(seed)
    new_args = ("--noise", "100,0,2")
    assert main(_args("simulate", scene_files, tmp_path / "ref", *new_args)) == 0
    new = _simulation_signature(tmp_path / "ref")
    seen = set()
    for trial in range(trials):
        delay = SLOW_COMMIT if trial % 2 == seed % 2 else 0.0
        out = tmp_path / f"k{trial}"
        assert main(_args("simulate", scene_files, out, "--noise", "100,0,1")) == 0          # the old set
        old = _simulation_signature(out)
        rc, err = _kill_at(_args("simulate", scene_files, out, *new_args), delay,
                           rng.uniform(0.3, 1.05) * durations["simulate", delay], sig)
        recover(out)
        now = _simulation_signature(out)
        assert now in (old, new), f"a mixed set after {sig!r} (exit {rc}): {err}"
        seen.add("old" if now == old else "new")
        assert main(_args("simulate", scene_files, out, *new_args)) == 0                   # a re-run
        assert _simulation_signature(out) == new
    return seen


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_kill_simulate(scene_files, tmp_path, durations, sig):
    _kill_simulate(scene_files, tmp_path, durations, sig, trials=1, seed=int(sig))


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_kill_simulate_many_moments(scene_files, tmp_path, durations, sig):
    seen = _kill_simulate(scene_files, tmp_path, durations, sig, trials=12, seed=100 + int(sig))
    assert seen == {"old", "new"}, seen


@pytest.mark.parametrize("verb", ["reconstruct", "simulate"])
def test_kill_during_the_commit_is_rolled_forward(scene_files, tmp_path, verb):
    """SIGKILL once the commit journal exists (renames slowed to 1 s each): the folder mixes
    the sets only until recovery, which completes the new set."""
    from flame_tomography.backend.files.output_set import JOURNAL
    out = tmp_path / "out"
    old_args = ("--iterations", 4) if verb == "reconstruct" else ("--noise", "100,0,1")
    new_args = ("--iterations", ITERATIONS) if verb == "reconstruct" else ("--noise", "100,0,2")
    assert main(_args(verb, scene_files, out, *old_args)) == 0
    assert main(_args(verb, scene_files, tmp_path / "ref", *new_args)) == 0
    p = _popen(_args(verb, scene_files, out, *new_args), 1.0)
    deadline = time.monotonic() + 60
    while not (out / JOURNAL).exists() and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.01)
    time.sleep(0.5)                     # inside the renames
    p.kill()
    p.communicate(timeout=60)
    assert (out / JOURNAL).exists()
    note = recover(out)
    assert note and "completed the interrupted replacement" in note
    if verb == "reconstruct":
        rep = _consistent_reconstruction(out)
        assert rep["iterations_done"] == ITERATIONS
        np.testing.assert_array_equal(np.load(out / "recon.npy"), np.load(tmp_path / "ref" / "recon.npy"))
    else:
        assert _simulation_signature(out) == _simulation_signature(tmp_path / "ref")
