"""The output writer: without openvdb, without matplotlib (the reconstruct command's files: tests/test_cli.py)."""

import json

import numpy as np
from solver_helpers import S, reconstruct

from flame_tomography.backend.outputs import write_reconstruction


def test_write_reconstruction_without_openvdb(three, tmp_path, monkeypatch):
    sc, ops, x, images = three
    r = reconstruct(sc, images, settings=S(iterations=2), backend="csr", operators=ops)
    import flame_tomography.backend.io as io
    monkeypatch.setattr(io, "openvdb_module", lambda: None)
    w = write_reconstruction(sc, r, tmp_path)
    assert "recon.vdb" not in w["files"] and "openvdb" in w["vdb_note"] and not (tmp_path / "recon.vdb").exists()
    assert np.array_equal(np.load(tmp_path / "recon.npy"), r.volume)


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
