"""The paper's experiments at small scale (``flame-tomography study ...``):

* ``angular_study`` (§VI-A): projection time and accuracy against angular discretization;
* ``reconstruction_study`` (§VI-B, §VI-C): one plenoptic camera against three cameras,
  quality against the phantom, resolution from a small blob, subsets.
"""
from __future__ import annotations

import dataclasses
import math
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
DESIGN_STUDY_FILES = ("design_study.json", "design_study.png", "design_study_responses.npz")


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
    camera, 2 subsets) at small scale, and (not with ``quick``) issue 8's set-up at 40³ for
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
        g = scene.volume
        fine, fine_grid, truth = truth_on_grid(scene)
        vs = np.asarray(g.voxel_size)
        # a small blob (σ = 0.6 voxel) centred on a voxel off the axes: the point response
        c_idx = np.asarray(g.shape) // 2 + np.array([1, -2, 2])
        center = np.asarray(g.center) + (c_idx - (np.asarray(g.shape) - 1) / 2) * vs
        blob_fine = _blob(fine_grid, center, 0.6 * vs[0])
        _, _, blob = truth_on_grid(scene, blob_fine)
        settings = dataclasses.replace(ReconstructionSettings(), iterations=iters, subsets=subsets)
        t0 = time.perf_counter()
        ops = build_operators(scene, backend=rb, device=device, subsets=subsets)
        t_ops = time.perf_counter() - t0
        entry = {"scene": str(path), "settings": dataclasses.asdict(settings),
                 "operators_s": t_ops}
        for what, xf, xt in (("phantom", fine, truth), ("blob", blob_fine, blob)):
            t0 = time.perf_counter()
            rec = tracer_recording(scene, peak_photons, seed, cache, fine=xf, fine_grid=fine_grid)
            t_sim = time.perf_counter() - t0
            print(f"[{label}] {what}: traced in {t_sim:.1f} s; reconstructing ({iters} iterations)", flush=True)
            r = reconstruct(scene, rec.images, settings=settings, backend=rb, device=device, operators=ops)
            mean_t = float(np.mean(r.iteration_times))
            if what == "phantom":
                recordings[label] = rec
                q = quality(r.volume, xt)
                rows.append((label, q))
                curves[label] = r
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
                prof[label] = _profiles(r.volume, c_idx) + _profiles(xt, c_idx)
        report["setups"][label] = entry
    # the set-up of issue 8 at its own size (40³; a plenoptic camera head-on, single lens at
    # −30° and +35°), both phantoms, the default settings from scene to volume
    report["issue_setup"] = {}
    for kind in () if quick else ("torch", "plume"):
        t0 = time.perf_counter()
        rec = recorded.make_data(kind, recorded.ISSUE, cache)
        t_sim = time.perf_counter() - t0
        print(f"[issue 8 set-up] {kind}: traced in {t_sim:.1f} s; reconstructing with the defaults", flush=True)
        r = reconstruct(Scene.from_dict(rec.scene), rec.images, backend=rb, device=device)
        q = quality(r.volume, rec.truth)
        rows.append((f"issue 8 set-up, 40³, {kind}", q))
        report["issue_setup"][kind] = {"quality": q, "gains": r.gains, "true_gains": rec.gains,
                                       "iterations": r.iterations_done, "simulation_s": t_sim,
                                       "iteration_s": float(np.mean(r.iteration_times)), "recording": rec.summary()}
    # the subset comparison of §VI-B: 2 subsets against none, same budget, the same images
    scene = Scene.load(PLENOPTIC_SCENE)
    images = recordings["VI-B one plenoptic"].images
    sub_costs: dict[int, list[float]] = {}
    for n in (1, 2):
        st = dataclasses.replace(ReconstructionSettings(), iterations=max(10, iters // 5), subsets=n)
        r = reconstruct(scene, images, settings=st, backend=rb, device=device,
                        operators=build_operators(scene, backend=rb, device=device, subsets=n))
        sub_costs[n] = r.cost
    report["subsets_VI-B"] = {"iterations": len(sub_costs[1]), "cost_no_subsets": sub_costs[1],
                              "cost_2_subsets": sub_costs[2],
                              "final_cost_ratio": sub_costs[2][-1] / sub_costs[1][-1]}
    table = quality_table(rows)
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
    report["table"] = table + "\n\n" + "\n".join(res_lines)
    report["backend"] = rb
    outset.write("study_curves.png", lambda p: _plot_study(curves, prof, report, p, vs))
    outset.write("reconstruction_study.json", lambda p: write_json(p, report))
    return report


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


# -- issue 13: the predicted resolution against reconstructions of a small blob ---------------------

#: where the blob goes, as fractions of each axis (the centre and two points of the 27-point grid)
DESIGN_POSITIONS = ((0.5, 0.5, 0.5), (0.25, 0.5, 0.75), (0.75, 0.25, 0.25))
DESIGN_TOLERANCE = 0.25


def design_background(grid) -> np.ndarray:
    """A positive background flame over the whole box: 0.5 plus a broad Gaussian (σ 30 % of the box)."""
    X = np.meshgrid(*[a.centers for a in grid.axes], indexing="ij")
    box = np.asarray(grid.extent, float)
    return 0.5 + np.exp(-0.5 * sum((x / (0.3 * b)) ** 2 for x, b in zip(X, box)))


def design_blob(grid, center_mm, sigma_mm) -> np.ndarray:
    """A Gaussian blob of unit peak, cut to 0 beyond 3σ (the tracer then crosses only its box)."""
    X = np.meshgrid(*[a.centers for a in grid.axes], indexing="ij")
    r2 = sum((x - c) ** 2 for x, c in zip(X, center_mm)) / sigma_mm ** 2
    return np.where(r2 <= 9.0, np.exp(-0.5 * r2), 0.0)


def _traced(scene_dict: dict, cams, volume, grid, samples, seed, cache) -> dict:
    """Upright tracer images (physical units) of ``volume`` by every camera."""
    out = {}
    for k, cam in enumerate(cams):
        y, _, _, _ = recorded.trace(scene_dict, cam.name, volume, grid, samples[cam.kind], seed + k, cache)
        cd = next(c for c in scene_dict["camera"] if c["name"] == cam.name)
        out[cam.name] = recorded.camera_file(y, cd)
    return out


def _widths(response, peak, vs) -> dict:
    from ..backend.design.resolution import _axis_profiles
    w = _axis_profiles(response, peak, vs)
    return {"fwhm_mm": [float(a[0]) for a in w], "equivalent_mm": [float(a[1]) for a in w],
            "cut": [bool(a[2]) for a in w]}


def design_study(out_dir="out/study_design", backend="auto", device=None, quick=False, cache_dir=None,
                 iterations=None, peak_photons=5000.0, read_noise=0.01, seed=0, blob_sigma=1.0) -> dict:
    """Issue 13's validation, as Fessler & Rogers measure a local impulse response: a positive
    background flame (``design_background``) with and without a small blob (``design_blob``, σ =
    ``blob_sigma`` voxels) at three positions, imaged by the Monte Carlo tracer on the grid
    refined by 2 (the blob traced alone with the same rays and added: the tracer's images are
    linear in the volume), recorded with shot and read noise from one normal field per camera
    for both images of a pair, both reconstructed by ``reconstruct`` (quadratic potential, gains
    known, support "none") with the same W and absolute β (what ``reconstruct`` derives from the
    background's images), the difference taken; its widths through its peak along x, y, z
    against the prediction (``design``: the problem built from the background's noise-free model
    images at the noise ``reconstruct`` found, and the response ``H⁻¹ F b`` to the blob ``b`` on
    the grid).  Set-up: ``paper_three_cameras_small.toml`` (``quick``: a 20³ version with smaller
    single-lens detectors, 6² angular cells and fewer tracer samples).  Also the one-plenoptic
    set-up's predicted depth width against its transaxial one.  Writes ``design_study.json``,
    ``design_study.png`` (the profiles) and ``design_study_responses.npz``."""
    with outputs_of(out_dir, DESIGN_STUDY_FILES) as outset:    # checked and locked before the work
        return _design_study(outset, backend, device, quick, cache_dir, iterations, peak_photons, read_noise,
                             seed, blob_sigma)


def _design_study(outset, backend, device, quick, cache_dir, iterations, peak_photons, read_noise, seed,
                  blob_sigma) -> dict:
    from ..backend.design import resolution as design
    from ..backend.model.volume import downsample
    from ..backend.simulate import image_volume
    out = outset.target
    cache = Path(cache_dir) if cache_dir is not None else default_cache(out)
    rb, sim_backend = auto_backend(backend)
    scene = Scene.load(DEMO_SCENE)
    samples = {"plenoptic": 128, "single_lens": 64}
    if quick:
        d = scene.to_dict()
        d["volume"] = {"shape": [20, 20, 20], "voxel_size": [5.0] * 3, "center": [0.0, 0.0, 0.0]}
        for cam in d["camera"]:
            if cam["kind"] != "plenoptic":          # the plenoptic camera's microimages stay 6.25 pixels wide
                cam["detector"]["pixels"] = [p // 2 for p in cam["detector"]["pixels"]]
                cam["detector"]["pitch"] *= 2
            cam["model"] = {"angular_basis": "pillbox", "angular_samples": [6, 6]}
        scene = Scene.from_dict(d)
        samples = {"plenoptic": 48, "single_lens": 32}
    iters = int(iterations or (150 if quick else 300))
    settings = dataclasses.replace(scene.reconstruction, iterations=iters, potential="quadratic",
                                   estimate_gains=False, l1=0.0, subsets=1, support="none")
    grid = scene.volume
    fine_grid = grid.refined(2)
    vs = np.asarray(grid.voxel_size, float)
    d = scene.to_dict()
    t0 = time.perf_counter()
    bg_fine = design_background(fine_grid)
    clean_bg = _traced(d, scene.cameras, bg_fine, fine_grid, samples, 8 + seed, cache)
    ppu = {n: peak_photons / float(y.max()) for n, y in clean_bg.items()}
    read = {n: read_noise * float(y.max()) for n, y in clean_bg.items()}

    # shot noise in its normal limit (the flame fills the box: thousands of photons where it is seen)
    # and read noise, from one standard-normal field per camera shared by every volume: the
    # difference of a pair then holds the mean response, not two independent draws (numpy's
    # Poisson sampler would lose step between two images whose means differ)
    rng = np.random.default_rng(1000 + seed)
    fields = {n: (rng.standard_normal(y.shape), rng.standard_normal(y.shape)) for n, y in clean_bg.items()}

    def recorded_images(clean):
        out = {}
        for n, y in clean.items():
            photons = np.clip(y, 0, None) * ppu[n]
            shot, dark = fields[n]
            out[n] = ((photons + np.sqrt(photons) * shot + read[n] * ppu[n] * dark) / ppu[n]).astype(np.float32)
        return out
    ops = build_operators(scene, scene.camera_names, rb, device, 1, 2 * iters)
    images_bg = recorded_images(clean_bg)
    t_trace = time.perf_counter() - t0
    t1 = time.perf_counter()
    # reconstruct's own problem for the background's images: its noise models, W and absolute β
    from ..backend.solver.problem import build_problem
    first = build_problem(scene, images_bg, settings=settings, backend=rb, device=device, operators=ops)
    found = {n: first.measurements[n]["noise"] for n in scene.camera_names}
    # both reconstructions of a pair with the same W (what reconstruct's noise model makes of the
    # background's images) and the same absolute β and support: the linearization Fessler & Rogers
    # measure; weights estimated anew from each image would move the whole background's misfit too
    weights = {c.name: np.asarray(first.arrays.get(c.w), np.float32) for c in first.cams}
    fixed = dataclasses.replace(settings, beta=float(first.settings.beta))

    def solved(images):
        return reconstruct(scene, images, weights, settings=fixed, backend=rb, device=device, operators=ops,
                           noise_weights=False, relative=False)
    res_bg = solved(images_bg)
    t_recon = time.perf_counter() - t1
    # the prediction: the same problem built from the background's noise-free model images, at the
    # noise reconstruct found in the recorded ones (shot and read noise, and the tracer's own)
    bg = downsample(bg_fine, 2)
    from ..backend.measurements.noise import NoiseModel
    models = {n: NoiseModel(m["read_noise"], m["photons_per_unit"] or math.inf) for n, m in found.items()}
    dp = design.design_problem(scene, settings, background=bg, backend=rb, device=device, operators=ops,
                               noise=models)
    H = design.Hessian(dp.problem)
    rows: list[dict] = []
    volumes: dict[str, np.ndarray] = {}
    for pos in DESIGN_POSITIONS:
        at = tuple(int(f * n) for f, n in zip(pos, grid.shape))
        centre = np.asarray(design.voxel_centers(grid)[at], float)
        blob_fine = 1.5 * design_blob(fine_grid, centre, blob_sigma * float(vs.min()))
        t2 = time.perf_counter()
        clean_blob = _traced(d, scene.cameras, blob_fine, fine_grid, samples, 8 + seed, cache)
        images = recorded_images({n: clean_bg[n] + clean_blob[n] for n in clean_bg})
        t_trace += time.perf_counter() - t2
        t3 = time.perf_counter()
        res = solved(images)
        t_recon += time.perf_counter() - t3
        measured = np.asarray(res.volume, np.float64) - np.asarray(res_bg.volume, np.float64)
        b = downsample(blob_fine, 2)
        x, it, rel = design.conjugate_gradients(H, H.data(dp.problem.arrays.put(b)), 1e-4, 1000)
        predicted = np.asarray(dp.problem.arrays.get(x), np.float64)
        # the same with the blob imaged by the model on the fine grid (no coarse-voxel blur of the data)
        a = dp.problem.arrays
        fine_images, _ = image_volume(scene, blob_fine, fine_grid, backend=sim_backend, device=device)
        rhs = None
        for c in dp.problem.cams:
            part = a.adjoint(c.op, a.mul(c.w, a.put(fine_images[c.name])))
            rhs = part if rhs is None else a.add(rhs, part)
        xf, _, _ = design.conjugate_gradients(H, rhs, 1e-4, 1000)
        predicted_fine = np.asarray(a.get(xf), np.float64)
        near = np.zeros(measured.shape, bool)             # the response's peak near the blob, not a noise spike
        near[tuple(slice(max(i - 2, 0), i + 3) for i in at)] = True
        peak_m = np.unravel_index(int(np.argmax(np.where(near, measured, -np.inf))), measured.shape)
        peak_p = np.unravel_index(int(np.argmax(predicted)), predicted.shape)
        m, p = _widths(measured, peak_m, vs), _widths(predicted, peak_p, vs)
        pf = _widths(predicted_fine, np.unravel_index(int(np.argmax(predicted_fine)), predicted.shape), vs)
        point = design.predict_resolution(scene, np.array([at]), design=dp)
        volumes[f"measured_{len(rows)}"], volumes[f"predicted_{len(rows)}"] = measured, predicted
        # where the box cuts either profile, both are compared by their equivalent widths
        compared = [("equivalent_mm" if (m["cut"][k] or p["cut"][k]) else "fwhm_mm") for k in range(3)]
        ratio = [m[key][k] / p[key][k] for k, key in enumerate(compared)]
        rows.append({"voxel": list(at), "mm": centre.tolist(), "measured": m, "predicted": p,
                     "predicted_fine_data": pf,
                     "ratio_measured_over_predicted": ratio, "compared": compared,
                     "within_tolerance": bool(all(abs(r - 1) <= DESIGN_TOLERANCE for r in ratio)),
                     "point_response_fwhm_mm": point.fwhm[0].tolist(), "point_cut": point.cut[0].tolist(),
                     "peak_offset_voxels": (np.asarray(peak_m) - np.asarray(at)).tolist(),
                     "cg": {"iterations": it, "residual": rel},
                     "amplitude": {"measured_peak": float(measured.max()), "predicted_peak": float(predicted.max())}})
    plen = Scene.load(PLENOPTIC_SCENE)
    if quick:
        pd = plen.to_dict()
        pd["volume"] = scene.to_dict()["volume"]
        pd["camera"] = [c for c in scene.to_dict()["camera"] if c["kind"] == "plenoptic"]
        plen = Scene.from_dict(pd)
    pres = design.predict_resolution(plen, 1 if quick else 27, backend=rb, device=device)
    trans = float(np.nanmedian(pres.fwhm[:, :2]))
    depth = float(np.nanmedian(pres.depth))
    report = {"setup": "quick 20³" if quick else str(DEMO_SCENE.name), "iterations": iters,
              "beta_relative": settings.beta, "beta_absolute_prediction": float(dp.problem.settings.beta),
              "beta_absolute_reconstruction": float(first.settings.beta), "positions": rows,
              "tolerance": DESIGN_TOLERANCE, "all_within_tolerance": all(r["within_tolerance"] for r in rows),
              "plenoptic_alone": {"scene": PLENOPTIC_SCENE.name if not quick else "quick 20³",
                                  "transaxial_fwhm_median_mm": trans, "depth_fwhm_median_mm": depth,
                                  "depth_over_transaxial": depth / trans},
              "seconds": {"trace": t_trace, "reconstruct": t_recon, "total": time.perf_counter() - t0},
              "tracer_samples": samples, "peak_photons": peak_photons, "read_noise": read_noise,
              "noise_found": found}
    lines = ["position (voxel)   axis  measured (mm)  predicted (mm)  ratio"]
    for r in rows:
        for k, axis in enumerate("xyz"):
            key = r["compared"][k]
            cut = "*" if key == "equivalent_mm" else " "
            lines.append(f"{str(tuple(r['voxel'])):17}  {axis}     {r['measured'][key][k]:8.2f}{cut}     "
                         f"{r['predicted'][key][k]:8.2f}{cut}      {r['ratio_measured_over_predicted'][k]:.3f}")
    lines.append(f"one plenoptic camera: depth FWHM {depth:.1f} mm, transaxial {trans:.2f} mm "
                 f"(× {depth / trans:.1f})   (* equivalent width: cut by the box)")
    report["table"] = "\n".join(lines)
    outset.write("design_study.json", lambda p: write_json(p, report))
    outset.write("design_study_responses.npz", lambda p: np.savez_compressed(p, **volumes))
    fig = _plot_design_study(rows, volumes, vs)
    outset.write("design_study.png", lambda p: write_figure(p, fig))
    pyplot().close(fig)
    return report


def _plot_design_study(rows, volumes, vs):
    """Per position (a row), the measured and predicted responses along x, y, z through the peak."""
    plt = pyplot()
    fig, axes = plt.subplots(len(rows), 3, figsize=(10, 2.4 * len(rows)), squeeze=False, layout="constrained")
    for n, (row, ax_row) in enumerate(zip(rows, axes)):
        at = row["voxel"]
        for k, (ax, axis) in enumerate(zip(ax_row, "xyz")):
            for key, style in (("measured", "o-"), ("predicted", "-")):
                v = volumes[f"{key}_{n}"]
                sl = list(at)
                sl[k] = slice(None)
                prof = v[tuple(sl)]
                ax.plot((np.arange(len(prof)) - at[k]) * vs[k], prof, style, ms=3, label=key)
            ax.set_title(f"blob at voxel {tuple(at)}: along {axis}", fontsize=8)
            ax.set_xlabel(f"{axis} − blob (mm)", fontsize=7)
            ax.tick_params(labelsize=6)
            ax.axhline(0, color="0.7", lw=0.5)
        ax_row[0].legend(fontsize=7)
    return fig
