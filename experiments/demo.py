"""``flame-tomography demo``: simulate the bundled three-camera scene from its finer
phantom with Poisson noise, reconstruct it and compare with the phantom.  The helpers
(noise, truth on the grid, tuned β, quality table) are shared with ``studies.py``."""
from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..backend.cli_reconstruct import Interrupts, print_summary, reconstruct_progress
from ..backend.io import write_image, write_json, write_npy
from ..backend.measurements import inverse_variance_weights
from ..backend.metrics import quality
from ..backend.outputs import RECONSTRUCTION_FILES, open_output_set, write_reconstruction
from ..backend.scene import Scene
from ..backend.simulate import Noise, image_volume, source_volume
from ..backend.solver import reconstruct
from ..backend.volume import VolumeGrid, downsample

SAMPLE_SCENES = Path(__file__).resolve().parent.parent / "sample_scenes"
DEMO_SCENE = SAMPLE_SCENES / "paper_three_cameras_small.toml"
PLENOPTIC_SCENE = SAMPLE_SCENES / "paper_plenoptic_small.toml"

#: tuned at small scale (docs/reconstruction.md §9): β relative to the data curvature
DEMO_SETTINGS: dict[str, Any] = {"beta_over_median_D": 3e-3, "potential": "huber", "delta": 0.01, "iterations": 100}


def auto_backend(backend: str) -> tuple[str, str]:
    """(reconstruction backend, simulation backend) for the requested one; for 'auto'
    OpenCL when a device works, else CSR matrices and the numpy reference."""
    if backend != "auto":
        return backend, backend if backend != "csr" else "numpy"
    try:
        from ..backend.opencl_model import choose_device
        choose_device(None)
        return "opencl", "opencl"
    except Exception as e:  # noqa: BLE001 - no OpenCL: fall back, but say so
        print(f"note: no OpenCL device ({e}); using scipy CSR matrices (small problems only)", file=sys.stderr)
        return "csr", "numpy"


def noisy_images(images: dict, peak_photons: float, seed: int = 0) -> tuple[dict, dict]:
    """Poisson noise with ``peak_photons`` at each camera's brightest pixel (per-camera
    exposure), in the images' physical units; and per-camera weights, the mean inverse
    noise variance of each camera relative to the first (W_c of eq. 26, one value per camera)."""
    rng = np.random.default_rng(seed)
    noisy, ppu = {}, {}
    for n, y in images.items():
        ppu[n] = peak_photons / float(np.max(y))
        noisy[n] = Noise(ppu[n]).apply(y, rng)
    return noisy, inverse_variance_weights(noisy, ppu)


def truth_on_grid(scene: Scene, fine: np.ndarray | None = None) -> tuple[np.ndarray, VolumeGrid, np.ndarray]:
    """(fine phantom, its grid, the phantom averaged onto the reconstruction grid);
    ``fine``: a volume on an integer refinement of the scene's grid instead of the phantom."""
    if fine is None:
        fine, grid = source_volume(scene)
    else:
        grid = scene.volume.refined(fine.shape[0] // scene.volume.shape[0])
    factor = grid.shape[0] // scene.volume.shape[0]
    return fine, grid, downsample(fine, factor) if factor > 1 else fine


def quality_table(rows: list[tuple[str, dict]]) -> str:
    lines = ["| set-up | relative L2 error | Dice (40% isosurface) | correlation |", "|---|---|---|---|"]
    lines += [f"| {name} | {q['relative_l2']:.3f} | {q['dice_40']:.3f} | {q['correlation']:.3f} |"
              for name, q in rows]
    return "\n".join(lines)


def tuned_reconstruct(scene, images, weights, settings, backend, device=None, progress=None, operators=None,
                      beta_over_median_D=None):
    """``reconstruct`` with β = ``beta_over_median_D · median(D)`` (a unit-free strength)."""
    # hand-made weights are the whole W; without them the noise model gives W (the default)
    noise = weights is None
    if beta_over_median_D is None:
        return reconstruct(scene, images, weights, settings, backend, device, progress, operators=operators,
                           noise_weights=noise)
    settings = dataclasses.replace(settings, beta=beta_over_median_D, l1=0.0)
    return reconstruct(scene, images, weights, settings, backend, device, progress, operators=operators,
                       relative=True, noise_weights=noise)


def demo_settings(scene: Scene, **changes):
    """The scene's reconstruction settings with the demo's potential and δ."""
    return dataclasses.replace(scene.reconstruction, potential=DEMO_SETTINGS["potential"],
                               delta=DEMO_SETTINGS["delta"], **changes)


def run_demo(out_dir="out/demo", backend="auto", device=None, iterations=None, peak_photons=5000.0,
             seed=0, quiet=False, scene_path=DEMO_SCENE) -> dict:
    """Simulate the bundled three-camera scene from the finer phantom with Poisson noise,
    reconstruct on the coarse grid, compare with the phantom averaged onto that grid."""
    out = Path(out_dir)
    scene_path = Path(scene_path)
    scene = Scene.load(scene_path)
    settings = demo_settings(scene, iterations=iterations or DEMO_SETTINGS["iterations"])
    rb, sb = auto_backend(backend)
    names = scene.camera_names
    family = set(RECONSTRUCTION_FILES) | {"truth.npy", "quality.json"} | \
        {f"images/{n}{suffix}.exr" for n in names for suffix in ("", "_weights")}   # (old sets had weights)
    # one set: the folder is checked before simulating, and replaced as a whole at the end
    with open_output_set(out, family) as outset:
        t0 = time.perf_counter()
        fine, fine_grid, truth = truth_on_grid(scene)
        clean, _ = image_volume(scene, fine, backend=sb, device=device)
        images, _ = noisy_images(clean, peak_photons, seed)      # weights: the noise model's (the default)
        t_sim = time.perf_counter() - t0
        for name, img in images.items():
            outset.write(f"images/{name}.exr", lambda p, img=img: write_image(p, img))
        print(f"simulated {len(images)} cameras from the {fine_grid.shape[0]}³ phantom "
              f"({peak_photons:g} photons at each camera's brightest pixel) in {t_sim:.1f} s "
              f"(written to {out / 'images'} with the result)")
        progress = reconstruct_progress(settings.iterations, quiet)
        try:
            with Interrupts(progress):
                result = tuned_reconstruct(scene, images, None, settings, rb, device, progress,
                                           beta_over_median_D=DEMO_SETTINGS["beta_over_median_D"])
        finally:
            progress.close()
        q = quality(result.volume, truth)
        outset.write("truth.npy", lambda p: write_npy(p, truth.astype(np.float32)))
        written = write_reconstruction(scene, result, outset, truth=truth,
                                       extra={"demo": {"scene": str(scene_path),
                                                       "peak_photons": peak_photons, "seed": seed,
                                                       "simulation_s": t_sim,
                                                       "phantom_grid": list(fine_grid.shape)},
                                              "quality": q})
        table = quality_table([(f"{scene_path.stem}, {result.iterations_done} iterations", q)])
        outset.write("quality.json", lambda p: write_json(p, {"quality": q, "table": table}))
        outset.commit()
    print_summary(result, written)
    print(table)
    return {"quality": q, "table": table, "result": result, "out": str(out)}
