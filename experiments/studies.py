"""The paper's experiments at small scale (``flame-tomography study ...``):

* ``angular_study`` (§VI-A): projection time and accuracy against angular discretization;
* ``reconstruction_study`` (§VI-B, §VI-C): one plenoptic camera against three cameras,
  quality against the phantom, resolution from a small blob, subsets.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..backend.files.io import write_figure, write_json, write_npy
from ..backend.files.output_set import outputs_of
from ..backend.files.outputs import plot_mip, pyplot
from ..backend.measurements.metrics import fwhm, quality
from ..backend.model.cameras import ModelSettings, PlenopticCamera
from ..backend.model.system import SystemModel
from ..backend.model.volume import phantom
from ..backend.scene.scene import ReconstructionSettings, Scene, SceneError
from ..backend.solver import build_operators, reconstruct
from . import recorded
from .demo import (
    DEMO_SCENE,
    PLENOPTIC_SCENE,
    auto_backend,
    default_cache,
    gains_text,
    quality_table,
    tracer_recording,
    truth_on_grid,
)

# -- §VI-A: angular discretization ---------------------------------------------------------------

#: each study's output set (``output_set.OutputSet``): replaced as a whole by the next run
ANGULAR_FILES = ("angular_study.json", "angular_study.png")
RECONSTRUCTION_STUDY_FILES = ("reconstruction_study.json", "study_curves.png", "mip_*.png", "recon_*.npy")


def nsd(y: np.ndarray, ref: np.ndarray) -> float:
    """Normalized squared difference ||y - ref||² / ||ref||² (paper §VI-A)."""
    ref = np.asarray(ref, np.float64)
    return float(np.sum((np.asarray(y, np.float64) - ref) ** 2) / np.sum(ref ** 2))


def _timed_forward(A: SystemModel, x, repeats=2):
    y = A.forward(x)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        y = A.forward(x)
        times.append(time.perf_counter() - t0)
    return y, min(times)


def angular_study(scene: Scene, camera: str | None = None, out_dir="out/study_angular",
                  sizes=(2, 4, 8, 16, 32), reference_size=64, device=None):
    """NSD of Dirac and pillbox images at each ``sizes``² against a Dirac
    ``reference_size``² image of the scene's phantom, with projection times."""
    bad = [k for k in (*sizes, reference_size) if isinstance(k, bool) or not isinstance(k, int) or k < 1]
    if bad or not sizes:
        raise SceneError(f"angular study: sizes {list(sizes)} and reference {reference_size!r}: expected "
                         f"integers >= 1 (angular samples per axis)")
    with outputs_of(out_dir, ANGULAR_FILES) as outset:      # the folder checked and locked before the work
        return _angular_study(scene, camera, outset, sizes, reference_size, device)


def _angular_study(scene, camera, outset, sizes, reference_size, device):
    if camera is None:
        plen = [c.name for c in scene.cameras if isinstance(c, PlenopticCamera)]
        camera = plen[0] if plen else scene.camera_names[0]
    cam = scene.camera(camera)
    x = phantom(scene.phantom.kind or "torch", scene.volume, supersample=2).astype(np.float32)

    def model(basis, k):
        c = dataclasses.replace(cam, model=ModelSettings(basis, (k, k), cam.model.array_pitch))
        return SystemModel(c, scene.volume, device=device)

    ref, ref_time = _timed_forward(model("dirac", reference_size), x, repeats=1)
    rows = []
    for basis in ("dirac", "pillbox"):
        for k in sizes:
            y, t = _timed_forward(model(basis, k), x)
            rows.append({"basis": basis, "samples": k, "nsd": nsd(y, ref), "time_s": t,
                         "image_sum": float(y.sum())})
    table = [f"| basis | K | NSD vs Dirac {reference_size}² | projection time (s) | image sum |",
             "|---|---|---|---|---|"]
    table += [f"| {r['basis']} | {r['samples']}² | {r['nsd']:.3e} | {r['time_s']:.3f} | {r['image_sum']:.5g} |"
              for r in rows]
    result = {"camera": camera, "reference": {"basis": "dirac", "samples": reference_size,
                                              "time_s": ref_time, "image_sum": float(ref.sum())},
              "rows": rows, "table": "\n".join(table)}
    outset.write("angular_study.json", lambda p: write_json(p, result))
    outset.write("angular_study.png", lambda p: _plot_angular(rows, p, reference_size))
    return result


def _plot_angular(rows, path, reference_size):
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    for basis, style in (("dirac", "o--"), ("pillbox", "s-")):
        rs = [r for r in rows if r["basis"] == basis]
        ks = [r["samples"] for r in rs]
        a.plot(ks, [r["time_s"] for r in rs], style, label=basis)
        b.plot(ks, [r["nsd"] for r in rs], style, label=basis)
    for ax, title in ((a, "projection time (s)"), (b, f"NSD vs Dirac {reference_size}²")):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("angular samples per axis")
        ax.set_title(title)
        ax.legend()
    fig.tight_layout()
    write_figure(path, fig)
    plt.close(fig)


# -- §VI-B, §VI-C: reconstruction ------------------------------------------------------------

def _blob(grid, center, sigma):
    X = np.meshgrid(*[a.centers for a in grid.axes], indexing="ij")
    return np.exp(-0.5 * sum((x - c) ** 2 for x, c in zip(X, center)) / sigma ** 2)


def _profiles(x, at):
    """Profiles along x, y, z through voxel ``at``."""
    i, j, k = (int(a) for a in at)
    return x[:, j, k], x[i, :, k], x[i, j, :]


def blob_resolution(x, truth, at, voxel_size) -> dict:
    """Resolution from the reconstruction of a small blob centred on voxel ``at``: FWHM of
    the profiles through ``at`` along x, y, z, the RMS width of the whole reconstruction
    about ``at`` along each axis, and where the maximum landed."""
    vs = np.asarray(voxel_size, float)
    out: dict[str, Any] = {}
    for key, v in (("recon", x), ("truth", truth)):
        v = np.clip(np.asarray(v, np.float64), 0, None)
        prof = _profiles(v, at)
        coords = [(np.arange(n) - a) * d for n, a, d in zip(v.shape, at, vs)]
        m = [v.sum(axis=tuple(i for i in range(3) if i != ax)) for ax in range(3)]
        out[key] = {"fwhm_mm": dict(zip("xyz", (fwhm(p, d) for p, d in zip(prof, vs)))),
                    "rms_mm": dict(zip("xyz", (float(np.sqrt(np.sum(mm * c * c) / np.sum(mm)))
                                               for mm, c in zip(m, coords))))}
    peak = np.unravel_index(int(np.argmax(x)), np.shape(x))
    out["peak_offset_mm"] = dict(zip("xyz", ((np.asarray(peak) - np.asarray(at)) * vs).tolist()))
    r = out["recon"]["rms_mm"]
    out["axial_over_transaxial_rms"] = r["z"] / (0.5 * (r["x"] + r["y"]))
    f = out["recon"]["fwhm_mm"]
    out["axial_over_transaxial_fwhm"] = f["z"] / (0.5 * (f["x"] + f["y"]))
    return out


def reconstruction_study(out_dir="out/study_reconstruction", backend="auto", device=None, quick=False,
                         peak_photons=5000.0, seed=0, cache_dir=None) -> dict:
    """Paper §VI-C (plenoptic + two single-lens cameras at ±30°) and §VI-B (one plenoptic
    camera, 2 subsets) at small scale, and (not with ``quick``) the three-camera set-up at 40³ for
    the torch and the plume, from images the project's model did not make (the Monte Carlo
    tracer's, recorded with gains and noise: ``demo.tracer_recording``, ``recorded``) and the
    default settings: quality against the phantom, resolution along x, y and z from a small
    blob, time per iteration, gains, and figures in ``out_dir``."""
    with outputs_of(out_dir, RECONSTRUCTION_STUDY_FILES) as outset:   # checked and locked before the work
        return _reconstruction_study(outset, backend, device, quick, peak_photons, seed, cache_dir)


def _reconstruction_study(outset, backend, device, quick, peak_photons, seed, cache_dir) -> dict:
    out = outset.target
    cache = Path(cache_dir) if cache_dir is not None else default_cache(out)
    rb, _ = auto_backend(backend)
    iters: int = 20 if quick else ReconstructionSettings().iterations
    setups = [("VI-C three cameras", DEMO_SCENE, 1), ("VI-B one plenoptic", PLENOPTIC_SCENE, 2)]
    rows: list[tuple[str, dict]] = []
    report: dict[str, Any] = {"setups": {}, "images": "tracer"}
    curves: dict[str, Any] = {}
    prof: dict[str, tuple] = {}
    recordings: dict[str, Any] = {}
    for label, path, subsets in setups:
        scene = Scene.load(path)
        vs = np.asarray(scene.volume.voxel_size)
        entry, result, rec, q, prof[label] = _paper_setup(outset, label, path, subsets, iters, rb, device,
                                                          peak_photons, seed, cache)
        recordings[label], curves[label] = rec, result
        rows.append((label, q))
        report["setups"][label] = entry
    # the three-camera set-up at 40³ (a plenoptic camera head-on, single lens at −30° and +35°),
    # both phantoms, the default settings from scene to volume
    report["three_camera_40"] = {}
    for kind in () if quick else ("torch", "plume"):
        q, report["three_camera_40"][kind] = _three_camera_40(kind, cache, rb, device)
        rows.append((f"three-camera set-up, 40³, {kind}", q))
    report["subsets_VI-B"] = _subsets_comparison(recordings["VI-B one plenoptic"].images, iters, rb, device)
    report["table"] = quality_table(rows) + "\n\n" + _resolution_table(report)
    report["backend"] = rb
    outset.write("study_curves.png", lambda p: _plot_study(curves, prof, report, p, vs))
    outset.write("reconstruction_study.json", lambda p: write_json(p, report))
    return report


def _paper_setup(outset, label, path, subsets, iters, rb, device, peak_photons, seed, cache):
    """One of the paper's set-ups: the phantom and a small blob (σ = 0.6 voxel, centred on a voxel
    off the axes: the point response) traced, recorded and reconstructed with the same operators;
    the phantom's MIP and volume written.  (its report entry, the phantom's result and recording,
    its quality, the blob's profiles through its centre: reconstruction and truth)."""
    scene = Scene.load(path)
    g = scene.volume
    fine, fine_grid, truth = truth_on_grid(scene)
    vs = np.asarray(g.voxel_size)
    c_idx = np.asarray(g.shape) // 2 + np.array([1, -2, 2])
    center = np.asarray(g.center) + (c_idx - (np.asarray(g.shape) - 1) / 2) * vs
    blob_fine = _blob(fine_grid, center, 0.6 * vs[0])
    _, _, blob = truth_on_grid(scene, blob_fine)
    settings = dataclasses.replace(ReconstructionSettings(), iterations=iters, subsets=subsets)
    t0 = time.perf_counter()
    ops = build_operators(scene, backend=rb, device=device, subsets=subsets)
    entry: dict[str, Any] = {"scene": str(path), "settings": dataclasses.asdict(settings),
                             "operators_s": time.perf_counter() - t0}
    found: dict[str, Any] = {}
    for what, xf, xt in (("phantom", fine, truth), ("blob", blob_fine, blob)):
        t0 = time.perf_counter()
        rec = tracer_recording(scene, peak_photons, seed, cache, fine=xf, fine_grid=fine_grid)
        t_sim = time.perf_counter() - t0
        print(f"[{label}] {what}: traced in {t_sim:.1f} s; reconstructing ({iters} iterations)", flush=True)
        r = reconstruct(scene, rec.images, settings=settings, backend=rb, device=device, operators=ops)
        mean_t = float(np.mean(r.iteration_times))
        if what == "phantom":
            q = quality(r.volume, xt)
            found["phantom"] = (r, rec, q)
            key = label.split()[0]
            outset.write(f"mip_{key}.png", lambda p, r=r, g=g, xt=xt, label=label: plot_mip(
                r.volume, g, p, truth=xt, title=f"§{label}: reconstruction vs phantom (max-intensity projections)"))
            outset.write(f"recon_{key}.npy", lambda p, r=r: write_npy(p, r.volume))
            entry["phantom"] = {"quality": q, "gains": r.gains, "true_gains": rec.gains, "iteration_s": mean_t,
                                "iterations": r.iterations_done, "restarts": r.restarts,
                                "cost": r.cost, "problem": r.info, "simulation_s": t_sim,
                                "recording": rec.summary()}
        else:
            res = blob_resolution(r.volume, xt, c_idx, vs)
            entry["blob"] = res | {"gains": r.gains, "iteration_s": mean_t}
            found["profiles"] = _profiles(r.volume, c_idx) + _profiles(xt, c_idx)
    result, rec, q = found["phantom"]
    return entry, result, rec, q, found["profiles"]


def _three_camera_40(kind: str, cache, rb, device) -> tuple[dict, dict]:
    """Phantom ``kind`` in the three-camera 40³ set-up, the defaults: (its quality, its entry)."""
    t0 = time.perf_counter()
    rec = recorded.make_data(kind, recorded.THREE_CAMERA_40, cache)
    t_sim = time.perf_counter() - t0
    print(f"[three-camera 40³ set-up] {kind}: traced in {t_sim:.1f} s; reconstructing with the defaults", flush=True)
    r = reconstruct(Scene.from_dict(rec.scene), rec.images, backend=rb, device=device)
    q = quality(r.volume, rec.truth)
    return q, {"quality": q, "gains": r.gains, "true_gains": rec.gains,
               "iterations": r.iterations_done, "simulation_s": t_sim,
               "iteration_s": float(np.mean(r.iteration_times)), "recording": rec.summary()}


def _subsets_comparison(images: dict, iters: int, rb, device) -> dict:
    """§VI-B: 2 subsets against none, the same budget, the same images."""
    scene = Scene.load(PLENOPTIC_SCENE)
    sub_costs: dict[int, list[float]] = {}
    for n in (1, 2):
        st = dataclasses.replace(ReconstructionSettings(), iterations=max(10, iters // 5), subsets=n)
        r = reconstruct(scene, images, settings=st, backend=rb, device=device,
                        operators=build_operators(scene, backend=rb, device=device, subsets=n))
        sub_costs[n] = r.cost
    return {"iterations": len(sub_costs[1]), "cost_no_subsets": sub_costs[1], "cost_2_subsets": sub_costs[2],
            "final_cost_ratio": sub_costs[2][-1] / sub_costs[1][-1]}


def _resolution_table(report: dict) -> str:
    """The blob's widths per set-up, and the truth's."""
    res_lines = ["| set-up | FWHM x / y / z (mm) | RMS width x / y / z (mm) | z / transaxial (RMS) | "
                 "peak offset z (mm) | s per iteration | gains (true) |", "|---|---|---|---|---|---|---|"]
    for label, e in report["setups"].items():
        b = e["blob"]
        f, w = b["recon"]["fwhm_mm"], b["recon"]["rms_mm"]
        gains = gains_text(e["phantom"]["gains"], e["phantom"]["true_gains"])
        res_lines.append(f"| {label} | {f['x']:.1f} / {f['y']:.1f} / {f['z']:.1f} | "
                         f"{w['x']:.1f} / {w['y']:.1f} / {w['z']:.1f} | {b['axial_over_transaxial_rms']:.2f} | "
                         f"{b['peak_offset_mm']['z']:+.1f} | {e['phantom']['iteration_s']:.3g} | {gains} |")
    t = next(iter(report["setups"].values()))["blob"]["truth"]
    f, w = t["fwhm_mm"], t["rms_mm"]
    res_lines.append(f"| truth (blob averaged onto the grid) | {f['x']:.1f} / {f['y']:.1f} / {f['z']:.1f} | "
                     f"{w['x']:.1f} / {w['y']:.1f} / {w['z']:.1f} | {w['z'] / (0.5 * (w['x'] + w['y'])):.2f} "
                     f"| 0 | | |")
    return "\n".join(res_lines)


def _plot_study(curves, prof, report, path, vs):
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for label, r in curves.items():
        axes[0].semilogy(np.arange(1, len(r.cost) + 1), r.cost, label=label)
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("cost")
    axes[0].legend(fontsize=8)
    sb = report["subsets_VI-B"]
    axes[1].semilogy(np.arange(1, len(sb["cost_no_subsets"]) + 1), sb["cost_no_subsets"], label="no subsets")
    axes[1].semilogy(np.arange(1, len(sb["cost_2_subsets"]) + 1), sb["cost_2_subsets"], label="2 subsets")
    axes[1].set_xlabel("iteration (one pass over all cells)")
    axes[1].set_title("§VI-B subsets", fontsize=9)
    axes[1].legend(fontsize=8)
    for label, (px, _py, pz, tx, _ty, tz) in prof.items():
        xs = (np.arange(len(px)) - np.argmax(tx)) * vs[0]
        zs = (np.arange(len(pz)) - np.argmax(tz)) * vs[2]
        (line_x,) = axes[2].plot(xs, px / max(px.max(), 1e-30), "-", label=f"{label.split()[0]} x")
        axes[2].plot(zs, pz / max(pz.max(), 1e-30), "--", color=line_x.get_color(), label=f"{label.split()[0]} z")
    axes[2].plot(xs, tx / tx.max(), "k:", label="truth")
    axes[2].set_xlabel("offset from the blob centre (mm)")
    axes[2].set_title("blob profiles through its centre: x solid, z dashed", fontsize=9)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    write_figure(path, fig)
    plt.close(fig)
