"""The one writer of a reconstruction's files (the ``reconstruct`` command, the demo and
the Blender add-on all call ``write_reconstruction``), and its two plots."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import write_figure, write_json, write_npy, write_vdb

VDB_MISSING = ("no recon.vdb written: the openvdb Python module is not available (it ships with "
               "Blender 4.4 and later; outside Blender `pip install bpy` provides it); "
               "recon.npy holds the same volume")


def pyplot():
    """matplotlib's pyplot on the file-only Agg back-end (ImportError without matplotlib)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_cost(result, path, title="reconstruction cost"):
    """Cost per iteration (log scale, the initial cost at 0), momentum restarts dotted."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    c = np.asarray(result.cost, np.float64)
    its = np.arange(1, len(c) + 1)
    if result.initial_cost is not None:
        its, c = np.r_[0, its], np.r_[result.initial_cost, c]
    ax.plot(its, c, "-", lw=1.5)
    for r in result.restarts:
        ax.axvline(r, color="0.7", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost F(x)")
    ax.set_title(title + (" (dotted: momentum restarts)" if result.restarts else ""), fontsize=9)
    ax.grid(alpha=0.3)
    write_figure(path, fig)
    plt.close(fig)


def plot_mip(volume, grid, path, title="maximum-intensity projections", truth=None):
    """MIPs along x, y, z (rows: reconstruction, and the truth when given)."""
    plt = pyplot()
    vols = [("reconstruction", volume)] + ([("truth", truth)] if truth is not None else [])
    fig, axes = plt.subplots(len(vols), 3, figsize=(11, 3.4 * len(vols)), squeeze=False, layout="constrained")
    ext = [(c - n * d / 2, c + n * d / 2) for n, d, c in zip(grid.shape, grid.voxel_size, grid.center)]
    names = "xyz"
    for row, (label, v) in enumerate(vols):
        v = np.asarray(v)
        vmax = float(v.max()) or 1.0
        for ax_i, axis in enumerate(range(3)):
            h, w_ = [i for i in range(3) if i != axis]     # image axes: (first, second) remaining
            img = v.max(axis=axis)                          # [h, w]
            ax = axes[row, ax_i]
            im = ax.imshow(img.T, origin="lower", cmap="inferno", vmin=0, vmax=vmax,
                           extent=(*ext[h], *ext[w_]), aspect="equal")
            ax.set_xlabel(f"{names[h]} (mm)")
            ax.set_ylabel(f"{names[w_]} (mm)")
            ax.set_title(f"{label}: max along {names[axis]}", fontsize=9)
        fig.colorbar(im, ax=axes[row, :].tolist(), shrink=0.9, label="emission")
    fig.suptitle(title, fontsize=10)
    write_figure(path, fig)
    plt.close(fig)


def write_reconstruction(scene, result, out_dir, extra: dict | None = None, truth=None) -> dict:
    """recon.npy, recon.vdb (float grid ``emission``, mm transform), report.json, cost.png,
    mip.png in ``out_dir``.  Only these files are replaced (each atomically); nothing else in
    the folder is touched.  Without openvdb there is no .vdb, without matplotlib (as in
    Blender) no plots; the result still counts.  Returns ``{"files": {name: path},
    "vdb_note": why no .vdb or None, "plots_note": why no plots or None}``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    g = scene.volume
    vol = np.ascontiguousarray(result.volume, np.float32)
    written = {}

    write_npy(out / "recon.npy", vol)
    written["recon.npy"] = str(out / "recon.npy")
    vdb_note = None
    try:
        ok = write_vdb(out / "recon.vdb", vol, g.voxel_size, g.center, grid_name="emission")
    except Exception as e:                       # a broken openvdb install must not lose the result
        ok, vdb_note = False, f"no recon.vdb written: writing it failed ({e}); recon.npy holds the volume"
    if ok:
        written["recon.vdb"] = str(out / "recon.vdb")
    else:
        vdb_note = vdb_note or VDB_MISSING
    plots_note = None
    try:
        pyplot()
    except ImportError as e:
        plots_note = f"plots skipped ({e})"
    else:
        plot_cost(result, out / "cost.png")
        written["cost.png"] = str(out / "cost.png")
        plot_mip(vol, g, out / "mip.png", truth=truth)
        written["mip.png"] = str(out / "mip.png")
    report = result.report() | {"volume": {"shape": list(g.shape), "voxel_size": list(g.voxel_size),
                                           "center": list(g.center), "units": "mm"},
                                "files": sorted(written), "vdb_note": vdb_note}
    if plots_note:
        report["plots_note"] = plots_note
    write_json(out / "report.json", report | (extra or {}))
    written["report.json"] = str(out / "report.json")
    return {"files": written, "vdb_note": vdb_note, "plots_note": plots_note}
