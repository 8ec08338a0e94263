"""An end-to-end check of raw images and the white-image calibration:
tracer-made raw images (``oracles/raw_camera.py``: Bayer, 12 bits in 16-bit TIFFs, dark level,
PRNU, Poisson and read noise, dead and hot pixels, a lens barrel's vignetting) of a flame
seen by a plenoptic camera whose array is turned, shifted and of another pitch than the
scene says, and by two single-lens cameras; then ``calibrate`` and ``reconstruct`` — against
reconstructing from the tracer's ideal float images with the true array (the same photon
and read noise, no sensor, no barrel), and from the raw images with the nominal
(uncalibrated) array.  Each noise seed draws every camera's sensor noise afresh (the tracing,
the sensor's fixed patterns and the flame stay), the same draws for every arm, so the arms'
differences pair.

Arms, per seed: ``ideal``, ``calibrated``, ``nominal`` (three cameras each, and the plenoptic
camera alone), ``nominal_kept`` (the nominal array with the lit pixels its white correction
drops kept: ``measurements.VIGNETTED_FRACTION``), ``single`` (the two single-lens cameras
alone).  Measures: Dice (40 %), correlation, relative L2 (after the best scale: the arms'
units differ), the plenoptic camera's χ² per pixel (its own model, gain and noise weights)
and the centre of mass against the truth's.

    PYTHONPATH=<pp-dir> python tests/microlens/raw_study.py OUT_DIR [--setup small|fine|three40]
        [--phantom torch] [--seeds 3] [--iterations N] [--array "half pitch"|distance] [--cache DIR]

writes OUT_DIR/raw_study.json (every arm's measures per seed, the paired differences'
mean ± sd, the calibration's report) and the files of each seed under OUT_DIR/seed<k>/.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
from pathlib import Path

import numpy as np

from flame_tomography.backend.files.io import write_image
from flame_tomography.oracles import raw_camera as rc

HERE = Path(__file__).resolve().parent

SCENE = HERE.parents[1] / "sample_scenes" / "paper_three_cameras_small.toml"
#: the plenoptic camera's true arrays (oracles/raw_camera.py RawCamera's truth): "half pitch" turned,
#: shifted by half a pitch (a glued array sits anywhere within one), 0.4 % off its pitch; "distance"
#: the third case of the calibration table (README): the main lens–array distance 0.9 % off, the
#: sensor off the main lens's axis
ARRAYS = {"half pitch": dict(rotation=-0.45, offset=(0.083, -0.061), pitch=0.2008),
          "distance": dict(rotation=0.12, offset=(-0.012, 0.045), distance_from_lens=113.0,
                           detector_offset=(0.03, -0.02))}
TARGET_MM, TARGET_CELL = 743.0, 4.0
#: the tracing and the sensors' fixed patterns (per camera: SEED + its index)
SEED = 7
#: the cameras' Bayer patterns, in the scene's order
BAYERS = ("GRBG", "RGGB", "BGGR")

#: the raw sensor's noise, as its data sheet gives it (oracles/raw_camera.py Sensor: 0.4 DN per
#: photo-electron, 2 DN read noise, in the image and again in the dark frame subtracted)
READ_NOISE_DN, ELECTRONS_PER_DN = math.hypot(2.0, 2.0), 1 / 0.4


def base_scene(setup: str) -> dict:
    """The scene a user writes (nominal array): "small" paper_three_cameras_small.toml (32³ of
    3.1 mm, 320² plenoptic pixels, single-lens cameras at ±30°); "fine" the same cameras on 48³
    voxels of 2.1 mm (1.4 lenslets' footprint at the focal plane, against 2 at 32³); "three40" the three-camera
    40³ set-up (400² plenoptic pixels head-on, 160² single-lens at −30° and +35°) with the small
    scene's [reconstruction]."""
    small = rc._load(SCENE)
    if setup == "small":
        return small
    if setup == "fine":
        small["volume"] = {"shape": [48] * 3, "voxel_size": [100 / 48] * 3, "center": [0.0, 0.0, 0.0]}
        return small
    if setup == "three40":
        from flame_tomography.experiments.recorded import THREE_CAMERA_40
        d = THREE_CAMERA_40.scene_dict()
        d["reconstruction"] = small["reconstruction"]
        return d
    raise ValueError(f"unknown set-up {setup!r}; expected small, fine or three40")


def _measurement(name: str, bayer: str) -> dict:
    return {"image": f"{name}_flame.tif", "dark": f"{name}_dark.tif", "white": f"{name}_white.tif",
            "bayer": "green", "bayer_pattern": bayer, "bit_depth": 12, "read_noise": READ_NOISE_DN,
            "photons_per_unit": ELECTRONS_PER_DN}


def raw_camera(base: dict, i: int, cache=None, noise_seed: int = 0, true: dict = ARRAYS["half pitch"]) -> rc.RawCamera:
    """Camera ``i`` of ``base`` as the study's raw camera makes it: the plenoptic one with the
    ``true`` array and a lens barrel."""
    plen = "microlens_array" in base["camera"][i]
    return rc.RawCamera(base, base["camera"][i]["name"], **(true if plen else {}), bayer=BAYERS[i], seed=SEED + i,
                        stop=(40.0, 3.8) if plen else None, cache_dir=cache, noise_seed=noise_seed)


def make_files(out: Path, base: dict, fine: np.ndarray, cache=None, noise_seed: int = 0,
               true: dict = ARRAYS["half pitch"]) -> dict:
    """The raw files (and the ideal float images) of every camera in ``out`` for one draw of the
    sensors' noise; returns the scene dicts: "nominal" (raw files, the nominal array), "ideal"
    (float images through the true optics, in counts with the raw images' photon and read noise)."""
    out.mkdir(parents=True, exist_ok=True)
    nominal, ideal = copy.deepcopy(base), copy.deepcopy(base)
    for i, cam in enumerate(base["camera"]):
        name = cam["name"]
        plen = "microlens_array" in cam
        raw = raw_camera(base, i, cache, noise_seed, true)
        raw.white(out / f"{name}_white.tif")
        raw.dark(out / f"{name}_dark.tif")
        raw.flame(fine, out / f"{name}_flame.tif")
        if plen:
            raw.target(out / f"{name}_target.tif", TARGET_MM, cell=TARGET_CELL)
        # the ideal image: the tracer's through the true optics without the lens barrel (which the
        # model lacks), in the raw flame image's counts (its green sites' exposure), with its noise
        grid = rc._scene_grid(base, fine.shape)
        bare = rc.RawCamera(base, name, **(true if plen else {}), seed=SEED + i, stop=None, cache_dir=cache)
        y = raw.traced("flame", volume=fine, grid=grid)
        electrons = raw.electrons_per_unit() * raw._exposure(y, "flame", 2500.0) * raw.sensor.flame_colour[1]
        rng = np.random.default_rng([noise_seed, 5, i])
        e = np.clip(bare.traced("flame", volume=fine, grid=grid), 0, None) * electrons
        counts = raw.sensor.gain * rng.poisson(e) + READ_NOISE_DN * rng.standard_normal(e.shape)
        write_image(out / f"{name}_ideal.exr", counts.astype(np.float32))
        nominal["camera"][i]["measurement"] = _measurement(name, BAYERS[i])
        ideal["camera"][i] = copy.deepcopy(raw.true_camera)
        ideal["camera"][i]["measurement"] = {"image": f"{name}_ideal.exr", "read_noise": READ_NOISE_DN,
                                             "photons_per_unit": ELECTRONS_PER_DN}
    return {"nominal": nominal, "ideal": ideal}


def _kept(scene, out: Path):
    """The nominal scene with the plenoptic camera's white correction replaced by a weights file
    that removes only the hot and dead pixels: the lit pixels the nominal model's white drops
    (the misplaced array's) are kept, uncorrected, as a user without the white would have them."""
    from flame_tomography.backend import Scene
    from flame_tomography.backend.measurements.raw import flat_field
    ff = flat_field(scene, "plenoptic")
    keep = np.ones(scene.camera("plenoptic").image_shape, np.float32)
    for bad in (ff.hot, ff.dead):
        keep[bad] = 0
    write_image(out / "plenoptic_kept_weights.exr", keep)
    d = scene.to_dict()
    m = next(c for c in d["camera"] if c["name"] == "plenoptic")["measurement"]
    m.pop("white")
    m["weights"] = "plenoptic_kept_weights.exr"
    return Scene.from_dict(d, base_dir=out)


def measures(x: np.ndarray, truth: np.ndarray, grid) -> dict:
    """Dice, correlation, the relative L2 after the best scale, the centre of mass (mm) off the truth's."""
    from flame_tomography.backend.measurements.metrics import correlation, dice
    x, t = np.asarray(x, np.float64), np.asarray(truth, np.float64)

    def com(v):
        idx = np.indices(v.shape).reshape(3, -1)
        w = np.clip(v, 0, None).ravel()
        return (idx @ w / w.sum() - (np.asarray(v.shape) - 1) / 2) * np.asarray(grid.voxel_size)
    return {"dice_40": dice(x, t, 0.4), "correlation": correlation(x, t),
            "relative_l2": float(np.linalg.norm(_scaled(x, t) - t) / np.linalg.norm(t)),
            "com_offset_mm": (com(x) - com(t)).tolist()}


def _scaled(x, truth) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return x * float(np.vdot(x, truth) / max(np.vdot(x, x), 1e-300))


def chi2_per_pixel(scene, data: dict, result, name: str = "plenoptic") -> float:
    """``Σ w (y − g A x)² / n`` of camera ``name``: its noise-weighted residual per pixel of
    positive weight (1 where the model explains the image to its noise)."""
    from flame_tomography.backend.simulate import image_volume
    images, _ = image_volume(scene, result.volume, grid=scene.volume, cameras=[name], backend="opencl")
    m = data[name]
    r = np.asarray(m.image, np.float64) - result.gains[name] * np.asarray(images[name], np.float64)
    w = np.asarray(m.weights, np.float64)
    return float(np.sum(w * r * r) / np.count_nonzero(w))


def one_seed(out: Path, base: dict, fine: np.ndarray, truth: np.ndarray, cache, noise_seed: int,
             backend: str, iterations: int | None, true: dict) -> dict:
    from flame_tomography.backend import Scene
    from flame_tomography.backend.calibration.microlens import calibrate_white
    from flame_tomography.backend.measurements.images import load_measurements
    from flame_tomography.backend.solver import reconstruct
    scenes = make_files(out, base, fine, cache, noise_seed, true)
    nominal = Scene.from_dict(scenes["nominal"], base_dir=out)
    (out / "scene_nominal.toml").write_text(nominal.to_toml())
    cal = calibrate_white(nominal, "plenoptic", "plenoptic_white.tif", target="plenoptic_target.tif",
                          target_distance=TARGET_MM)
    cal.write(out / "scene_nominal.toml", out / "scene_calibrated.toml")
    calibrated = Scene.load(out / "scene_calibrated.toml")
    arms = {"ideal": Scene.from_dict(scenes["ideal"], base_dir=out), "calibrated": calibrated,
            "nominal": nominal, "nominal_kept": _kept(nominal, out)}
    result: dict = {"calibration": cal.report()}
    settings = None
    if iterations is not None:
        import dataclasses
        settings = dataclasses.replace(nominal.reconstruction, iterations=iterations)
    grid = nominal.volume
    for label, scene in arms.items():
        data = load_measurements(scene)
        r = reconstruct(scene, data, settings=settings, backend=backend)
        # each camera's share of the noise-weighted data (Σ w y²): how much the fit listens to it
        energy = {n: float(np.sum(np.asarray(m.weights, np.float64) * np.asarray(m.image, np.float64) ** 2))
                  for n, m in data.items()}
        entry = {"three": measures(r.volume, truth, grid), "chi2_plenoptic": chi2_per_pixel(scene, data, r),
                 "weight_share": {n: e / sum(energy.values()) for n, e in energy.items()},
                 "gains": r.gains, "removed": {n: m.removed for n, m in data.items()}}
        if label != "nominal_kept":
            # the plenoptic camera alone: where its array's placement is all there is to go on
            alone = reconstruct(scene, {"plenoptic": data["plenoptic"]}, settings=settings, backend=backend)
            entry["plenoptic_alone"] = measures(alone.volume, truth, grid)
        if label == "calibrated":
            single = reconstruct(scene, {n: data[n] for n in ("left", "right")}, settings=settings, backend=backend)
            result["single"] = {"two": measures(single.volume, truth, grid)}
            np.save(out / "single.npy", single.volume)
        np.save(out / f"{label}.npy", r.volume)
        result[label] = entry
        if label.startswith("nominal"):
            # where the nominal reconstruction differs from the calibrated one (both scaled to the truth)
            cal_x = np.load(out / "calibrated.npy").astype(np.float64)
            d = _scaled(r.volume, truth) - _scaled(cal_x, truth)
            entry["difference"] = {"relative": float(np.linalg.norm(d) / np.linalg.norm(truth)),
                                   "inside_truth_share": float(np.sum(d[truth >= 0.4 * truth.max()] ** 2)
                                                               / np.sum(d * d)),
                                   "depth_profile": np.sqrt(np.sum(d * d, axis=(0, 1))).tolist()}
        print(f"seed {noise_seed} {label}: {entry['three']} chi2 {entry['chi2_plenoptic']:.3g}", flush=True)
    return result


def _mean_sd(values) -> dict:
    v = np.asarray(values, np.float64)
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else float("nan"), "values": v.tolist()}


def paired(seeds: list[dict]) -> dict:
    """Mean ± sd over the seeds of the paired differences the study reports, and of each arm's
    plenoptic χ² per pixel."""
    pairs = {"calibrated - ideal": (("calibrated", "three"), ("ideal", "three")),
             "calibrated - nominal": (("calibrated", "three"), ("nominal", "three")),
             "calibrated - nominal_kept": (("calibrated", "three"), ("nominal_kept", "three")),
             "three - single (calibrated)": (("calibrated", "three"), ("single", "two")),
             "alone: calibrated - ideal": (("calibrated", "plenoptic_alone"), ("ideal", "plenoptic_alone")),
             "alone: calibrated - nominal": (("calibrated", "plenoptic_alone"), ("nominal", "plenoptic_alone"))}
    out: dict = {label: {key: _mean_sd([s[a][pa][key] - s[b][pb][key] for s in seeds])
                         for key in ("dice_40", "correlation", "relative_l2")}
                 for label, ((a, pa), (b, pb)) in pairs.items()}
    for arm in ("ideal", "calibrated", "nominal", "nominal_kept"):
        out[f"chi2_plenoptic {arm}"] = _mean_sd([s[arm]["chi2_plenoptic"] for s in seeds])
    out["chi2_plenoptic nominal - calibrated"] = _mean_sd([s["nominal"]["chi2_plenoptic"]
                                                            - s["calibrated"]["chi2_plenoptic"] for s in seeds])
    return out


def run(out: Path, cache=None, setup: str = "small", phantom: str = "torch", seeds: int = 3,
        iterations: int | None = None, array: str = "half pitch", backend: str = "auto") -> dict:
    from flame_tomography.backend.model.volume import VolumeGrid, downsample
    from flame_tomography.backend.model.volume import phantom as make_phantom
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base = base_scene(setup)
    v = base["volume"]
    grid = VolumeGrid(tuple(v["shape"]), tuple(v["voxel_size"]), tuple(v.get("center", (0.0, 0.0, 0.0))))
    fine = make_phantom(phantom, grid.refined(2), supersample=2)
    truth = downsample(fine, 2)
    np.save(out / "truth.npy", truth)
    per_seed = [one_seed(out / f"seed{k}", base, fine, truth, cache, k, backend, iterations, ARRAYS[array])
                for k in range(seeds)]
    result = {"setup": setup, "phantom": phantom, "iterations": iterations or base["reconstruction"]["iterations"],
              "true_array": {array: ARRAYS[array]}, "seeds": per_seed, "paired": paired(per_seed)}
    (out / "raw_study.json").write_text(json.dumps(result, indent=1, default=float))
    for label, d in result["paired"].items():
        print(label, {k: (f"{v['mean']:+.4f} ± {v['sd']:.4f}" if isinstance(v, dict) else v) for k, v in d.items()}
              if "chi2" not in label else f"{d['mean']:.3f} ± {d['sd']:.3f}")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--setup", default="small", choices=("small", "fine", "three40"))
    ap.add_argument("--phantom", default="torch")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--array", default="half pitch", choices=tuple(ARRAYS))
    ap.add_argument("--cache", type=Path, default=None)
    a = ap.parse_args()
    run(a.out, a.cache, a.setup, a.phantom, a.seeds, a.iterations, a.array)
