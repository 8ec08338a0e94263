"""``flame-tomography study design``: the design prediction (``backend/design/resolution.py``)
against reconstructions of a small blob on a background flame, from Monte Carlo tracer images.

As Fessler & Rogers measure a local impulse response: a positive background flame with and
without a small blob, both recorded with the same noise draws and reconstructed by
``reconstruct`` with its defaults; the difference's widths through its peak against the
predicted response ``H⁻¹ F b``.  Also the one-plenoptic set-up's predicted depth width against
its transaxial one.
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from ..backend.files.io import write_figure, write_json
from ..backend.files.output_set import outputs_of
from ..backend.files.outputs import pyplot
from ..backend.scene.scene import ReconstructionSettings, Scene
from ..backend.solver import build_operators, reconstruct
from . import recorded
from .demo import DEMO_SCENE, PLENOPTIC_SCENE, auto_backend, default_cache

#: the study's output set (``output_set.OutputSet``): replaced as a whole by the next run
DESIGN_STUDY_FILES = ("design_study.json", "design_study.png", "design_study_responses.npz")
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
    from ..backend.design.widths import axis_profiles
    w = axis_profiles(response, peak, vs)
    return {"fwhm_mm": [float(a[0]) for a in w], "equivalent_mm": [float(a[1]) for a in w],
            "cut": [bool(a[2]) for a in w]}


def design_study(out_dir="out/study_design", backend="auto", device=None, quick=False, cache_dir=None,
                 iterations=None, peak_photons=5000.0, read_noise=0.01, seed=0, blob_sigma=1.0) -> dict:
    """The design prediction's validation, as Fessler & Rogers measure a local impulse response: a positive
    background flame (``design_background``) with and without a small blob (``design_blob``, σ =
    ``blob_sigma`` voxels) at three positions, imaged by the Monte Carlo tracer on the grid
    refined by 2 (the blob traced alone with the same rays and added: the tracer's images are
    linear in the volume), recorded with shot and read noise from one normal field per camera
    for both images of a pair, both reconstructed by ``reconstruct`` with the reconstruction
    defaults (the schema's: relative β, potential, gains estimated, support "auto", weights from
    each image's noise model; only the iterations set), the difference taken; its widths
    through its peak along x, y, z against the prediction (``design``: the problem built from
    the background's noise-free model images at the noise ``reconstruct`` found, and the
    response ``H⁻¹ F b`` to the blob ``b`` on the grid).  Set-up: ``paper_three_cameras_small.toml``
    (``quick``: a 20³ version with smaller single-lens detectors, 6² angular cells and fewer
    tracer samples).  Also the one-plenoptic
    set-up's predicted depth width against its transaxial one.  Writes ``design_study.json``,
    ``design_study.png`` (the profiles) and ``design_study_responses.npz``."""
    with outputs_of(out_dir, DESIGN_STUDY_FILES) as outset:    # checked and locked before the work
        return _design_study(outset, backend, device, quick, cache_dir, iterations, peak_photons, read_noise,
                             seed, blob_sigma)


def _study_scene(quick: bool) -> tuple[Scene, dict]:
    """(the bundled three-camera scene, or its 20³ version with smaller detectors; tracer samples)."""
    scene = Scene.load(DEMO_SCENE)
    if not quick:
        return scene, {"plenoptic": 128, "single_lens": 64}
    d = scene.to_dict()
    d["volume"] = {"shape": [20, 20, 20], "voxel_size": [5.0] * 3, "center": [0.0, 0.0, 0.0]}
    for cam in d["camera"]:
        if cam["kind"] != "plenoptic":          # the plenoptic camera's microimages stay 6.25 pixels wide
            cam["detector"]["pixels"] = [p // 2 for p in cam["detector"]["pixels"]]
            cam["detector"]["pitch"] *= 2
        cam["model"] = {"angular_basis": "pillbox", "angular_samples": [6, 6]}
    return Scene.from_dict(d), {"plenoptic": 48, "single_lens": 32}


class _PairedNoise:
    """Shot noise in its normal limit (the flame fills the box: thousands of photons where it is
    seen) and read noise, from one standard-normal field per camera shared by every volume: the
    difference of a pair then holds the mean response, not two independent draws (numpy's
    Poisson sampler would lose step between two images whose means differ)."""

    def __init__(self, clean_bg: dict, peak_photons: float, read_noise: float, seed: int):
        self.ppu = {n: peak_photons / float(y.max()) for n, y in clean_bg.items()}
        self.read = {n: read_noise * float(y.max()) for n, y in clean_bg.items()}
        rng = np.random.default_rng(1000 + seed)
        self.fields = {n: (rng.standard_normal(y.shape), rng.standard_normal(y.shape)) for n, y in clean_bg.items()}

    def __call__(self, clean: dict) -> dict:
        out = {}
        for n, y in clean.items():
            ppu = self.ppu[n]
            photons = np.clip(y, 0, None) * ppu
            shot, dark = self.fields[n]
            out[n] = ((photons + np.sqrt(photons) * shot + self.read[n] * ppu * dark) / ppu).astype(np.float32)
        return out


def _design_study(outset, backend, device, quick, cache_dir, iterations, peak_photons, read_noise, seed,
                  blob_sigma) -> dict:
    from ..backend.design import resolution as design
    from ..backend.measurements.noise import NoiseModel
    from ..backend.model.volume import downsample
    cache = Path(cache_dir) if cache_dir is not None else default_cache(outset.target)
    rb, sim_backend = auto_backend(backend)
    scene, samples = _study_scene(quick)
    iters = int(iterations or (150 if quick else 300))
    settings = ReconstructionSettings(iterations=iters)          # reconstruct's defaults
    fine_grid = scene.volume.refined(2)
    t0 = time.perf_counter()
    bg_fine = design_background(fine_grid)
    scene_dict = scene.to_dict()

    def trace(volume):
        return _traced(scene_dict, scene.cameras, volume, fine_grid, samples, 8 + seed, cache)
    clean_bg = trace(bg_fine)
    noisy = _PairedNoise(clean_bg, peak_photons, read_noise, seed)
    ops = build_operators(scene, scene.camera_names, rb, device, 1, 2 * iters)
    images_bg = noisy(clean_bg)
    seconds = {"trace": time.perf_counter() - t0, "reconstruct": 0.0}
    t1 = time.perf_counter()

    def solved(images):
        return reconstruct(scene, images, settings=settings, backend=rb, device=device, operators=ops)
    res_bg = solved(images_bg)
    seconds["reconstruct"] += time.perf_counter() - t1
    found = {n: res_bg.measurements[n]["noise"] for n in scene.camera_names}
    # the prediction: the same problem built from the background's noise-free model images, at the
    # noise reconstruct found in the recorded ones (shot and read noise, and the tracer's own)
    models = {n: NoiseModel(m["read_noise"], m["photons_per_unit"] or math.inf) for n, m in found.items()}
    dp = design.design_problem(scene, settings, background=downsample(bg_fine, 2), backend=rb, device=device,
                               operators=ops, noise=models)
    H = dp.hessian()
    rows: list[dict] = []
    volumes: dict[str, np.ndarray] = {}
    for pos in DESIGN_POSITIONS:
        blob = _BlobRun(scene, fine_grid, pos, blob_sigma)
        t2 = time.perf_counter()
        clean_blob = trace(blob.fine)
        images = noisy({n: clean_bg[n] + clean_blob[n] for n in clean_bg})
        seconds["trace"] += time.perf_counter() - t2
        t3 = time.perf_counter()
        res = solved(images)
        seconds["reconstruct"] += time.perf_counter() - t3
        measured = np.asarray(res.volume, np.float64) - np.asarray(res_bg.volume, np.float64)
        row, predicted = blob.compare(measured, dp, H, sim_backend, device)
        volumes[f"measured_{len(rows)}"], volumes[f"predicted_{len(rows)}"] = measured, predicted
        rows.append(row)
    trans, depth = _plenoptic_alone(scene, quick, rb, device)
    seconds["total"] = time.perf_counter() - t0
    report = {"setup": "quick 20³" if quick else str(DEMO_SCENE.name), "iterations": iters,
              "settings": dataclasses.asdict(settings),
              "beta_relative": settings.beta, "beta_absolute_prediction": float(dp.problem.settings.beta),
              "beta_absolute_reconstruction": float(res_bg.settings.beta),
              "beta_volume_units_prediction": H.beta,
              "level_prediction": float((dp.problem.relative_settings or {}).get("level", math.nan)),
              "level_reconstruction": float((res_bg.info.get("relative_settings") or {}).get("level", math.nan)),
              "support_reconstruction": res_bg.info.get("support", {}).get("fraction"),
              "support_prediction": float(np.mean(dp.problem.support)),
              "gains_reconstruction": res_bg.gains, "positions": rows,
              "tolerance": DESIGN_TOLERANCE, "all_within_tolerance": all(r["within_tolerance"] for r in rows),
              "plenoptic_alone": {"scene": PLENOPTIC_SCENE.name if not quick else "quick 20³",
                                  "transaxial_fwhm_median_mm": trans, "depth_fwhm_median_mm": depth,
                                  "depth_over_transaxial": depth / trans},
              "seconds": seconds, "tracer_samples": samples, "peak_photons": peak_photons,
              "read_noise": read_noise, "noise_found": found}
    report["table"] = _design_table(rows, trans, depth)
    vs = np.asarray(scene.volume.voxel_size, float)
    outset.write("design_study.json", lambda p: write_json(p, report))
    outset.write("design_study_responses.npz", lambda p: np.savez_compressed(p, **volumes))
    fig = _plot_design_study(rows, volumes, vs)
    outset.write("design_study.png", lambda p: write_figure(p, fig))
    pyplot().close(fig)
    return report


class _BlobRun:
    """The blob at one of ``DESIGN_POSITIONS``: on the fine grid, and its measured response
    compared with the predicted ones."""

    def __init__(self, scene: Scene, fine_grid, pos, blob_sigma: float):
        from ..backend.design import resolution as design
        self.scene, self.fine_grid = scene, fine_grid
        grid = scene.volume
        self.vs = np.asarray(grid.voxel_size, float)
        self.at = tuple(int(f * n) for f, n in zip(pos, grid.shape))
        self.centre = np.asarray(design.voxel_centers(grid)[self.at], float)
        self.fine = 1.5 * design_blob(fine_grid, self.centre, blob_sigma * float(self.vs.min()))

    def compare(self, measured: np.ndarray, dp, H, sim_backend: str, device) -> tuple[dict, np.ndarray]:
        """(the position's row: widths measured and predicted, their ratios; the predicted response)."""
        from ..backend.design import resolution as design
        from ..backend.model.volume import downsample
        from ..backend.simulate import image_volume
        at, vs = self.at, self.vs
        b = downsample(self.fine, 2)
        x, it, rel = design.conjugate_gradients(H, H.data(dp.problem.arrays.put(b)), 1e-4, 1000)
        predicted = np.asarray(dp.problem.arrays.get(x), np.float64)
        # the same with the blob imaged by the model on the fine grid (no coarse-voxel blur of the data)
        a = dp.problem.arrays
        fine_images, _ = image_volume(self.scene, self.fine, self.fine_grid, backend=sim_backend, device=device)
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
        point = design.predict_resolution(self.scene, np.array([at]), design=dp)
        # where the box cuts either profile, both are compared by their equivalent widths
        compared = [("equivalent_mm" if (m["cut"][k] or p["cut"][k]) else "fwhm_mm") for k in range(3)]
        ratio = [m[key][k] / p[key][k] for k, key in enumerate(compared)]
        row = {"voxel": list(at), "mm": self.centre.tolist(), "measured": m, "predicted": p,
               "predicted_fine_data": pf,
               "ratio_measured_over_predicted": ratio, "compared": compared,
               "within_tolerance": bool(all(abs(r - 1) <= DESIGN_TOLERANCE for r in ratio)),
               "point_response_fwhm_mm": point.fwhm[0].tolist(), "point_cut": point.cut[0].tolist(),
               "peak_offset_voxels": (np.asarray(peak_m) - np.asarray(at)).tolist(),
               "cg": {"iterations": it, "residual": rel},
               "amplitude": {"measured_peak": float(measured.max()), "predicted_peak": float(predicted.max())}}
        return row, predicted


def _plenoptic_alone(scene: Scene, quick: bool, rb, device) -> tuple[float, float]:
    """The one-plenoptic set-up's predicted (transaxial, depth) FWHM medians (``quick``: its camera
    on the quick grid)."""
    from ..backend.design import resolution as design
    plen = Scene.load(PLENOPTIC_SCENE)
    if quick:
        pd = plen.to_dict()
        pd["volume"] = scene.to_dict()["volume"]
        pd["camera"] = [c for c in scene.to_dict()["camera"] if c["kind"] == "plenoptic"]
        plen = Scene.from_dict(pd)
    pres = design.predict_resolution(plen, 1 if quick else 27, backend=rb, device=device)
    return float(np.nanmedian(pres.fwhm[:, :2])), float(np.nanmedian(pres.depth))


def _design_table(rows: list[dict], trans: float, depth: float) -> str:
    lines = ["position (voxel)   axis  measured (mm)  predicted (mm)  ratio"]
    for r in rows:
        for k, axis in enumerate("xyz"):
            key = r["compared"][k]
            cut = "*" if key == "equivalent_mm" else " "
            lines.append(f"{str(tuple(r['voxel'])):17}  {axis}     {r['measured'][key][k]:8.2f}{cut}     "
                         f"{r['predicted'][key][k]:8.2f}{cut}      {r['ratio_measured_over_predicted'][k]:.3f}")
    lines.append(f"one plenoptic camera: depth FWHM {depth:.1f} mm, transaxial {trans:.2f} mm "
                 f"(× {depth / trans:.1f})   (* equivalent width: cut by the box)")
    return "\n".join(lines)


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
