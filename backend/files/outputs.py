"""The one writer of a reconstruction's files (the ``reconstruct`` command, the demo and
the Blender add-on all call ``write_reconstruction``), and its two plots.  The files are
replaced as one set through ``output_set.OutputSet``."""
from __future__ import annotations

import numpy as np

from .io import OutputError, write_figure, write_json, write_npy, write_vdb
from .output_set import CHECKPOINT, OutputSet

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


#: every file a reconstruction's set may hold (``output_set.OutputSet`` family)
RECONSTRUCTION_FILES = ("recon.npy", "recon.vdb", "report.json", "cost.png", "mip.png", CHECKPOINT)


def open_output_set(out_dir, family=RECONSTRUCTION_FILES, resume: bool = False) -> OutputSet:
    """An opened ``OutputSet`` for ``out_dir``: checked writable and locked, before any work."""
    return OutputSet(out_dir, family, resume=resume).open()


def write_reconstruction(scene, result, out_dir, extra: dict | None = None, truth=None) -> dict:
    """recon.npy, recon.vdb (float grid ``emission``, mm transform), report.json, cost.png,
    mip.png in ``out_dir``, replaced as one set (``output_set``): a failed write is an
    ``OutputError`` and the folder keeps its old set; nothing else in the folder is touched.
    ``out_dir`` may be an opened ``OutputSet`` (then the caller adds its own files, e.g. the
    checkpoint, and commits); otherwise the set is opened and committed here.  Without
    openvdb the .vdb comes from io's own writer; without matplotlib (as in Blender) there
    are no plots; the result still counts.  Returns ``{"files": {name: path}, "vdb_note":
    why no .vdb or None, "plots_note": why no plots or None}``."""
    own = not isinstance(out_dir, OutputSet)
    outset = open_output_set(out_dir) if own else out_dir
    try:
        written = stage_reconstruction(scene, result, outset, extra, truth)
        if own:
            outset.commit()
    finally:
        if own:
            outset.close()
    return written


def stage_reconstruction(scene, result, outset: OutputSet, extra: dict | None = None, truth=None) -> dict:
    """Write the reconstruction's files into ``outset``'s staging folder (no commit)."""
    g = scene.volume
    vol = np.ascontiguousarray(result.volume, np.float32)
    written = {}
    written["recon.npy"] = str(outset.write("recon.npy", lambda p: write_npy(p, vol)))
    vdb_note = None
    try:
        ok = write_vdb(outset.path("recon.vdb"), vol, g.voxel_size, g.center, grid_name="emission")
    except OutputError as e:                     # a full disk is an error, not a missing module
        raise OutputError(f"{outset.final_path('recon.vdb')}: cannot write ({e.reason})",
                          outset.final_path("recon.vdb"), e.reason) from None
    except Exception as e:                       # a broken openvdb install must not lose the result
        ok, vdb_note = False, f"no recon.vdb written: writing it failed ({e}); recon.npy holds the volume"
    if ok:
        written["recon.vdb"] = str(outset.add("recon.vdb"))
    else:
        vdb_note = vdb_note or VDB_MISSING
    plots_note = None
    try:
        pyplot()
    except ImportError as e:
        plots_note = f"plots skipped ({e})"
    else:
        written["cost.png"] = str(outset.write("cost.png", lambda p: plot_cost(result, p)))
        written["mip.png"] = str(outset.write("mip.png", lambda p: plot_mip(vol, g, p, truth=truth)))
    if (outset.staging / CHECKPOINT).is_file() and CHECKPOINT in outset.family:
        written[CHECKPOINT] = str(outset.add(CHECKPOINT))
    report = result.report() | {"volume": {"shape": list(g.shape), "voxel_size": list(g.voxel_size),
                                           "center": list(g.center), "units": "mm"},
                                "files": sorted(written),
                                "vdb_note": vdb_note}
    if plots_note:
        report["plots_note"] = plots_note
    written["report.json"] = str(outset.write("report.json", lambda p: write_json(p, report | (extra or {}))))
    return {"files": written, "vdb_note": vdb_note, "plots_note": plots_note}
