"""The output writer: without openvdb, without matplotlib (the reconstruct command's files: tests/test_cli.py)."""

import json

import numpy as np
from solver_helpers import S, reconstruct

from flame_tomography.backend.files.outputs import write_reconstruction


def test_write_reconstruction_without_openvdb(three, tmp_path, monkeypatch):
    sc, ops, x, images = three
    r = reconstruct(sc, images, settings=S(iterations=2), backend="csr", operators=ops)
    import flame_tomography.backend.files.io as io
    real = io.openvdb_module()
    monkeypatch.setattr(io, "openvdb_module", lambda: None)
    w = write_reconstruction(sc, r, tmp_path)
    # recon.vdb by the backend's own writer (io.vdb_file_bytes: Blender 4.2/4.3 have no module)
    assert "recon.vdb" in w["files"] and w["vdb_note"] is None and (tmp_path / "recon.vdb").is_file()
    assert np.array_equal(np.load(tmp_path / "recon.npy"), r.volume)
    monkeypatch.undo()
    if real is not None:                      # the file read back by the openvdb module
        arr, voxel, center = io.read_vdb(tmp_path / "recon.vdb", "emission")
        nz = np.argwhere(np.asarray(r.volume, np.float32) != 0)
        lo, hi = nz.min(0), nz.max(0) + 1
        assert np.array_equal(arr, np.asarray(r.volume, np.float32)[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
        assert np.allclose(voxel, sc.volume.voxel_size)


def test_write_reconstruction_without_matplotlib(three, tmp_path, monkeypatch):
    """Blender ships without matplotlib: the volume and the report are still written (the
    add-on uses this same writer), the plots are skipped with a note."""
    import flame_tomography.backend.files.outputs as outputs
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
