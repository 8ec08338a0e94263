"""The output writer and the reconstruct command: files, resume, other files kept, no
openvdb, and the demo (slow)."""
import argparse
import json

import numpy as np
import pytest

from flame_tomography.backend.io import write_image
from flame_tomography.backend.outputs import write_reconstruction
from solver_helpers import S, reconstruct, scene_files, three  # noqa: F401


def _cli(*argv):
    from flame_tomography.backend import recon_cli
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command", required=True)
    recon_cli.add_commands(sub)
    args = p.parse_args([str(a) for a in argv])
    return args.func(args)


def test_cli_reconstruct_outputs_resume_and_keeps_other_files(scene_files, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / "sub").mkdir()
    (out / "sub" / "keep.npy").write_bytes(b"x")
    scene = scene_files / "scene.toml"
    # bad input first: nothing in the folder changes
    bad = tmp_path / "bad"
    for n in "abc":
        write_image(bad / f"{n}.exr", np.zeros((20, 20)))
    before = sorted(p.name for p in out.rglob("*"))
    assert _cli("reconstruct", scene, "--images", bad, "--out", out, "--backend", "csr", "--quiet") == 2
    assert "all zero" in capsys.readouterr().err
    assert sorted(p.name for p in out.rglob("*")) == before
    # an interrupted-and-resumed run ends where an uninterrupted one does
    common = ("--images", scene_files / "images", "--backend", "csr", "--quiet", "--absolute")
    assert _cli("reconstruct", scene, "--out", out, "--iterations", 5, "--checkpoint-every", 5, *common) == 0
    assert _cli("reconstruct", scene, "--out", out, "--iterations", 8, "--resume", *common) == 0
    ref = tmp_path / "ref"
    assert _cli("reconstruct", scene, "--out", ref, *common) == 0
    a, b = np.load(out / "recon.npy"), np.load(ref / "recon.npy")
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7 * b.max())
    assert (out / "notes.txt").read_text() == "mine" and (out / "sub" / "keep.npy").read_bytes() == b"x"
    rep = json.loads((out / "report.json").read_text())
    assert rep["iterations_done"] == 8 and len(rep["cost"]) == 8 and len(rep["iteration_times_s"]) == 8
    assert rep["gains"]["a"] == 1.0 and rep["settings"]["beta"] == 1e-6 and "restarts" in rep
    for f in ("recon.npy", "report.json", "cost.png", "mip.png", "checkpoint.npz"):
        assert (out / f).is_file(), f
    assert not [p for p in out.iterdir() if p.name.startswith(".")]      # no temporary files left
    if rep["vdb_note"] is None:
        from flame_tomography.backend.io import read_vdb
        vol, vs, center = read_vdb(out / "recon.vdb", "emission")
        np.testing.assert_allclose(vs, [5.0] * 3)
        np.testing.assert_allclose(center, [0, 0, 0], atol=1e-9)
        nz = np.argwhere(a > 0)
        assert vol.shape == tuple(nz.max(0) - nz.min(0) + 1)
    else:
        assert "no recon.vdb written" in rep["vdb_note"]
    # --resume with a missing checkpoint is a clear error
    assert _cli("reconstruct", scene, "--out", tmp_path / "empty", "--resume", *common) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_write_reconstruction_without_openvdb(three, tmp_path, monkeypatch):
    sc, ops, x, images = three
    r = reconstruct(sc, images, settings=S(iterations=2), backend="csr", operators=ops)
    import flame_tomography.backend.io as io
    monkeypatch.setattr(io, "openvdb_module", lambda: None)
    w = write_reconstruction(sc, r, tmp_path)
    assert "recon.vdb" not in w["files"] and "openvdb" in w["vdb_note"] and not (tmp_path / "recon.vdb").exists()
    assert np.array_equal(np.load(tmp_path / "recon.npy"), r.volume)


@pytest.mark.slow
def test_demo_quality(tmp_path):
    """The demo (bundled three-camera scene, 64³ phantom, Poisson noise, 100 iterations).
    Measured Dice 0.68: below the paper's goal of 0.8 at this scale (docs/reconstruction.md §9)."""
    from flame_tomography.backend.recon_cli import run_demo
    rep = run_demo(tmp_path, quiet=True)
    q = rep["quality"]
    assert q["dice_40"] >= 0.6 and q["correlation"] >= 0.75 and q["relative_l2"] <= 0.7, q
    for f in ("recon.npy", "report.json", "mip.png", "cost.png", "quality.json", "images/plenoptic.exr"):
        assert (tmp_path / f).is_file()


def test_write_reconstruction_without_matplotlib(three, tmp_path, monkeypatch):
    """Blender ships without matplotlib: the volume and the report are still written (the
    add-on uses this same writer), the plots are skipped with a note."""
    import flame_tomography.backend.outputs as outputs
    sc, ops, x, images = three
    r = reconstruct(sc, images, settings=S(iterations=2), backend="csr", operators=ops)

    def no_matplotlib():
        raise ImportError("No module named 'matplotlib'")
    monkeypatch.setattr(outputs, "pyplot", no_matplotlib)
    w = write_reconstruction(sc, r, tmp_path)
    assert "plots skipped" in w["plots_note"] and "matplotlib" in w["plots_note"]
    assert "cost.png" not in w["files"] and not (tmp_path / "cost.png").exists()
    assert np.array_equal(np.load(tmp_path / "recon.npy"), r.volume)
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["plots_note"] == w["plots_note"] and rep["iterations_done"] == 2
    assert sorted(rep["files"]) == sorted(k for k in w["files"] if k != "report.json")
