"""The command line (``backend/cli/main.py``): every command and flag, ``reconstruct`` end to end
(bad input, resume, outputs), the studies through the CLI, and the layering rule that the
library never imports the experiments."""
import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scenes

from flame_tomography.backend.cli.main import build_parser, main
from flame_tomography.backend.files.io import write_image
from flame_tomography.backend.scene.scene import Scene

REPO = Path(__file__).resolve().parents[2]

#: every command with its options (docs/getting-started.md "First commands"); removing one breaks scripts
COMMANDS = {
    "simulate": {"--volume", "--out", "--noise", "--backend", "--device", "--quiet"},
    "check": {"--backend", "--device", "--images"},
    "reconstruct": {"--images", "--out", "--iterations", "--resume", "--backend", "--device", "--absolute",
                    "--allow-negative", "--checkpoint-every", "--quiet"},
    "demo": {"--out", "--iterations", "--photons", "--backend", "--device", "--quiet"},
    "bench products": {"--problem", "--device", "--json", "--no-csr", "--numpy-reference"},
    "bench build": {"--problem", "--device", "--json"},
    "bench reconstruction": {"--no-csr", "--device", "--json"},
    "bench sequence": {"--json"},
    "bench scaling": {"--device", "--json"},
    "bench assembled": {"--old-csr", "--device", "--json"},
    "bench roofline": {"--problem", "--cameras", "--device", "--json"},
    "reconstruct-sequence": {"--frames", "--out", "--scheduler", "--workers", "--warm-start", "--strict",
                             "--iterations", "--backend", "--device", "--quiet"},
    "study angular": {"--camera", "--sizes", "--reference", "--out", "--device"},
    "study reconstruction": {"--out", "--backend", "--device", "--quick"},
    "study design": {"--out", "--backend", "--device", "--quick"},
    "design compare": {"--out", "--points", "--blur-pixels", "--photons", "--backend", "--device", "--no-tradeoff"},
    "design optimize": {"--move", "--on", "--min-separation", "--budget", "--metric", "--points", "--confirm",
                        "--out", "--backend", "--device"},
    "study quality": {"--phantoms", "--variants", "--data", "--setup", "--every", "--cache", "--out", "--device"},
    "calibrate-cameras": {"--images", "--target", "--out", "--cameras", "--intrinsics", "--undistort",
                          "--refine-from-flame", "--backend", "--device"},
    "calibrate": {"--dark", "--scene", "--camera", "--out", "--target", "--target-distance", "--quiet"},
    "devices": {"--reprobe", "--no-timing", "--json", "--require"},
}


def _subparsers(parser):
    import argparse
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def test_every_command_and_flag():
    commands = _subparsers(build_parser())
    found = {}
    for name, p in commands.items():
        if name in ("study", "design", "bench"):          # groups of sub-commands
            for sub, sp in _subparsers(p).items():
                found[f"{name} {sub}"] = {o for a in sp._actions for o in a.option_strings} - {"-h", "--help"}
        else:
            found[name] = {o for a in p._actions for o in a.option_strings} - {"-h", "--help"}
    assert found == COMMANDS


def _imports(path: Path, top_level_only=False):
    """The module named by every import in a file (only the module-level ones if asked)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.ImportFrom):
            yield node.module or ""
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name


def test_library_imports_no_experiments():
    library = [p for p in (REPO / "backend").rglob("*.py") if p.parent.name != "cli"]
    library += list((REPO / "addon").rglob("*.py")) + [REPO / "__init__.py"]
    for path in library:
        for module in _imports(path):
            assert "experiments" not in module.split("."), f"{path.relative_to(REPO)} imports {module}"
    # the CLI imports them inside the commands that use them, never at import time
    for path in (REPO / "backend" / "cli").glob("*.py"):
        for module in _imports(path, top_level_only=True):
            assert "experiments" not in module.split("."), f"{path.relative_to(REPO)} imports {module}"
    # and the experiments sit below the CLI: they import nothing from it
    for path in (REPO / "experiments").rglob("*.py"):
        for module in _imports(path):
            assert "cli" not in module.split("."), f"{path.relative_to(REPO)} imports {module}"
    code = ("import sys, flame_tomography.backend.cli.main as c; c.build_parser(); import flame_tomography.backend; "
            "print(sorted(m for m in sys.modules if 'experiments' in m))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO.parent,
                         env=_env())
    assert out.stdout.strip() == "[]", out.stdout


def _env():
    import os

    import flame_tomography
    root = str(Path(flame_tomography.__file__).resolve().parent.parent)
    return os.environ | {"PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}


def test_one_simulation_path():
    """A scene's cameras are imaged in one place, ``model/imaging.py`` (``camera_model``,
    ``camera_image``): simulate and preview call it; nobody builds a scene camera's model for an
    image by hand."""
    files = [p for folder in ("backend", "experiments", "addon") for p in (REPO / folder).rglob("*.py")]
    by_hand = [p.relative_to(REPO).as_posix() for p in files if "SystemModel(scene.camera(" in p.read_text()]
    assert by_hand == [], by_hand
    callers = sorted(p.relative_to(REPO).as_posix() for p in files if "camera_model(scene.camera(" in p.read_text())
    assert callers == ["backend/preview.py", "backend/simulate.py"], callers


# -- reconstruct end to end ----------------------------------------------------------------------

def _three_camera_scene(**recon):
    d = scenes.scene(scenes.single_lens("a", pixels=20, pitch=0.1, k=3),
                     scenes.single_lens("b", pixels=20, pitch=0.1, k=3, yaw=30),
                     scenes.single_lens("c", pixels=20, pitch=0.1, k=3, yaw=-30), shape=(8, 8, 8), voxel=5.0)
    d["reconstruction"] = recon
    return d


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    """A scene file and a folder of images as ``simulate`` writes them (.exr + .png preview)."""
    return scenes.write_scene_files(tmp_path_factory.mktemp("cli"), _three_camera_scene(iterations=8, beta=1e-6))


def test_reconstruct_bad_input_resume_outputs(scene_files, tmp_path, capsys):
    out = scenes.folder_with_user_files(tmp_path / "out")
    scene = str(scene_files / "scene.toml")
    # bad input first: a clear error, exit status 2, nothing in the folder changes
    bad = tmp_path / "bad"
    for n in "abc":
        write_image(bad / f"{n}.exr", np.zeros((20, 20)))
    before = sorted(p.name for p in out.rglob("*"))
    assert main(["reconstruct", scene, "--images", str(bad), "--out", str(out), "--backend", "csr",
                 "--quiet"]) == 2
    assert "all zero" in capsys.readouterr().err
    assert sorted(p.name for p in out.rglob("*")) == before
    assert main(["reconstruct", scene, "--iterations", "0", "--out", str(out)]) == 2
    assert "--iterations 0: expected an integer >= 1" in capsys.readouterr().err
    # an interrupted-and-resumed run ends where an uninterrupted one does
    common = ["--images", str(scene_files / "images"), "--backend", "csr", "--quiet", "--absolute"]
    assert main(["reconstruct", scene, "--out", str(out), "--iterations", "5", "--checkpoint-every", "5",
                 *common]) == 0
    assert main(["reconstruct", scene, "--out", str(out), "--iterations", "8", "--resume", *common]) == 0
    printed = capsys.readouterr().out
    assert "resuming after iteration 5" in printed and "iterations: 8 (done)" in printed
    assert "gains g_c (camera c records g_c × the model's image; reference a): a 1.0000" in printed
    assert f"recon.npy: {out / 'recon.npy'}" in printed
    ref = tmp_path / "ref"
    assert main(["reconstruct", scene, "--out", str(ref), *common]) == 0
    a, b = np.load(out / "recon.npy"), np.load(ref / "recon.npy")
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7 * b.max())
    assert (out / "notes.txt").read_text() == "mine" and (out / "sub" / "keep.npy").read_bytes() == b"x"
    rep = json.loads((out / "report.json").read_text())
    assert rep["iterations_done"] == 8 and rep["scene"] == scene and rep["images"] == str(scene_files / "images")
    assert len(rep["cost"]) == 8 and len(rep["iteration_times_s"]) == 8
    assert rep["gains"]["a"] == 1.0 and rep["settings"]["beta"] == 1e-6 and "restarts" in rep
    for f in ("recon.npy", "report.json", "cost.png", "mip.png", "checkpoint.npz"):
        assert (out / f).is_file(), f
    assert not [p for p in out.iterdir() if p.name.startswith(".")]      # no temporary files left
    if rep["vdb_note"] is None:
        from flame_tomography.backend.files.io import read_vdb
        vol, vs, center = read_vdb(out / "recon.vdb", "emission")
        np.testing.assert_allclose(vs, [5.0] * 3)
        np.testing.assert_allclose(center, [0, 0, 0], atol=1e-9)
        nz = np.argwhere(a > 0)
        assert vol.shape == tuple(nz.max(0) - nz.min(0) + 1)
    else:
        assert "no recon.vdb written" in rep["vdb_note"]
    # --resume with a missing checkpoint is a clear error; --out that is a file too
    assert main(["reconstruct", scene, "--out", str(tmp_path / "empty"), "--resume", *common]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert main(["reconstruct", scene, "--out", str(out / "notes.txt"), *common]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err


def test_reconstruct_accepts_read_noise_and_counts_negative_pixels(scene_files, tmp_path, capsys):
    """Dark-subtracted images with read noise: no flag needed, the negative pixels are counted
    in report.json and the summary; the old --allow-negative is accepted and changes nothing."""
    from flame_tomography.backend.files.io import read_image
    rng = np.random.default_rng(3)
    clean = {n: read_image(scene_files / "images" / f"{n}.exr") for n in "abc"}
    sigma = 0.005 * max(float(y.max()) for y in clean.values())
    noisy = tmp_path / "noisy"
    counts = {}
    for n, y in clean.items():
        y = (y + rng.normal(0.0, sigma, y.shape)).astype(np.float32)
        write_image(noisy / f"{n}.exr", y)
        counts[n] = int((y < 0).sum())
    assert all(c > 0 for c in counts.values())
    scene = str(scene_files / "scene.toml")
    common = ["--images", str(noisy), "--backend", "csr", "--quiet", "--iterations", "4"]
    assert main(["reconstruct", scene, "--out", str(tmp_path / "new"), *common]) == 0
    captured = capsys.readouterr()
    assert "negative" not in captured.err          # read noise is no warning
    assert ("negative pixels (read noise, used as data): "
            + ", ".join(f"{n} {c}" for n, c in counts.items())) in captured.out
    rep = json.loads((tmp_path / "new" / "report.json").read_text())
    assert {n: m["negative_pixels"] for n, m in rep["measurements"].items()} == counts
    assert main(["reconstruct", scene, "--out", str(tmp_path / "old"), "--allow-negative", *common]) == 0
    np.testing.assert_array_equal(np.load(tmp_path / "old" / "recon.npy"), np.load(tmp_path / "new" / "recon.npy"))


def test_study_angular_through_the_cli(tmp_path, capsys):
    """The angular study picks the plenoptic camera (a PlenopticCamera, not the first camera)."""
    d = scenes.scene(scenes.single_lens("side", pixels=16, pitch=0.1, k=2),
                     scenes.plenoptic("plen", pixels=32, pitch=0.04, k=2), shape=(6, 6, 6), voxel=6.0)
    path = tmp_path / "scene.toml"
    path.write_text(Scene.from_dict(d).to_toml())
    out = tmp_path / "study"
    assert main(["study", "angular", str(path), "--sizes", "2", "--reference", "4", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| basis | K | NSD vs Dirac 4² |" in printed and f"plot: {out / 'angular_study.png'}" in printed
    result = json.loads((out / "angular_study.json").read_text())
    assert result["camera"] == "plen" and [r["basis"] for r in result["rows"]] == ["dirac", "pillbox"]
    assert (out / "angular_study.png").is_file()


def test_study_quality_names_an_unknown_variant(tmp_path, capsys):
    """A misspelt variant is one line naming it and the ones there are, before anything is traced."""
    assert main(["study", "quality", "--variants", "defaults", "beta*3", "--cache", str(tmp_path / "cache"),
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "unknown variant 'beta*3'" in err and "beta×3" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "cache").exists()


@pytest.mark.slow
def test_demo_quality(tmp_path):
    """The demo (bundled three-camera scene, the 64³ torch traced by the Monte Carlo tracer,
    gains 0.8 and 1.25, shot and read noise, default settings) meets the quality thresholds (``recon_data.FLOOR``)."""
    import recon_data as rd

    from flame_tomography.experiments.demo import run_demo
    rep = run_demo(tmp_path / "demo", quiet=True, cache_dir=tmp_path / "cache")
    q = rd.assess(rep["result"].volume, rep["result"].gains, rep["recording"].truth, rep["recording"].gains)
    assert not rd.shortfalls(q), rd.describe(q)
    for f in ("recon.npy", "report.json", "mip.png", "cost.png", "quality.json", "images/plenoptic.exr"):
        assert (tmp_path / "demo" / f).is_file()


def test_bench_modes_are_sub_commands_and_plain_bench_is_products(tmp_path, monkeypatch, capsys):
    """``bench [--problem P]`` (the Makefile's command line) runs ``bench products``; each other
    mode is its own sub-command with its own arguments."""
    from flame_tomography.experiments import bench
    calls = []

    def fake(name):
        def run(*args, **kwargs):
            calls.append((name, args, kwargs))
            return {"table": f"| {name} |"}
        return run
    for name in ("run_bench", "build_only", "reconstruction_bench", "scaling_series", "bench_assembled"):
        monkeypatch.setattr(bench, name, fake(name))
    report = tmp_path / "bench_small.json"
    assert main(["bench", "--problem", "small", "--json", str(report)]) == 0
    assert json.loads(report.read_text()) == {"table": "| run_bench |"}
    assert main(["bench"]) == 0
    assert main(["bench", "build", "--problem", "paper"]) == 0
    assert main(["bench", "reconstruction", "--no-csr"]) == 0
    assert main(["bench", "scaling", "8", "12"]) == 0
    assert main(["bench", "assembled", "small", "three40", "--old-csr"]) == 0
    assert calls == [
        ("run_bench", ("small",), {"device": None, "csr": True, "numpy_reference": False}),
        ("run_bench", ("small",), {"device": None, "csr": True, "numpy_reference": False}),
        ("build_only", ("paper",), {"device": None}),
        ("reconstruction_bench", (), {"csr": False, "device": None}),
        ("scaling_series", ((8, 12),), {"device": None}),
        ("bench_assembled", (("small", "three40"),), {"device": None, "old_csr": True})]
    assert f"json: {report}" in capsys.readouterr().out
