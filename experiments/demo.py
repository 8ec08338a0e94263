"""``flame-tomography demo``: the bundled three-camera scene from images the project's model
did not make, reconstructed with the default settings, compared with the phantom.

The images are traced by the independent Monte Carlo tracer (``oracles/mc_tracer.py``) from
the scene's phantom on its finer grid (``[phantom] supersample``) and recorded as cameras
record them (``recorded.py``): gains 0.8 and 1.25 on the cameras after the first (the
reference), shot noise, Gaussian read noise (negative pixels), upright files.  Tracing takes
minutes the first time; the traced images are cached (``out/.render_cache`` by default) under
a hash of what they depend on.  The helpers (truth on the grid, quality table, the noise of
the solver tests) are shared with ``studies.py``."""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from ..backend.files.io import write_image, write_json, write_npy
from ..backend.files.outputs import RECONSTRUCTION_FILES, open_output_set, write_reconstruction
from ..backend.measurements.metrics import quality
from ..backend.measurements.weights import inverse_variance_weights
from ..backend.model.volume import VolumeGrid, downsample
from ..backend.scene.scene import ReconstructionSettings, Scene
from ..backend.simulate import Noise, source_volume
from ..backend.solver import reconstruct
from ..backend.solver.console import Interrupts, print_summary, reconstruct_progress
from . import recorded

SAMPLE_SCENES = Path(__file__).resolve().parent.parent / "sample_scenes"
DEMO_SCENE = SAMPLE_SCENES / "paper_three_cameras_small.toml"
PLENOPTIC_SCENE = SAMPLE_SCENES / "paper_plenoptic_small.toml"

#: the cameras' gains in scene order (the first is the reference); 0.8 and 1.25
DEMO_GAINS = (1.0, 0.8, 1.25)
#: tracer samples per (pixel, lenslet) pair of a plenoptic camera and per pixel of a single-lens
#: one: the tracer's own noise stays below the read noise (tests/quality/test_tracer_data.py)
TRACER_SAMPLES = {"plenoptic": 128, "single_lens": 64}
#: rms read noise, of each camera's brightest pixel
READ_NOISE = 0.01


def auto_backend(backend: str) -> tuple[str, str]:
    """(reconstruction backend, simulation backend) for the requested one; for 'auto'
    the solver's own per-camera choice (matrix-free or assembled) and the OpenCL simulation,
    both on the host's assembled matrices where no device works (said in one line)."""
    if backend != "auto":
        return backend, backend if backend in ("opencl", "numpy") else "numpy"
    return "auto", "opencl"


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
    lines = ["| set-up | relative L2 error | Dice (40% isosurface) | correlation | volume sum / truth |",
             "|---|---|---|---|---|"]
    lines += [f"| {name} | {q['relative_l2']:.3f} | {q['dice_40']:.3f} | {q['correlation']:.3f} | "
              f"{q['sum_ratio']:.3f} |" for name, q in rows]
    return "\n".join(lines)


def gains_text(estimated: dict, true: dict) -> str:
    return ", ".join(f"{n} {estimated[n]:.3f} (true {true[n]:.3f})" for n in true)


def default_cache(out_dir) -> Path:
    """Where traced images are kept between runs: beside the output folder, not in it."""
    return Path(out_dir).resolve().parent / ".render_cache"


def tracer_recording(scene: Scene, peak_photons: float = 5000.0, seed: int = 0, cache_dir=None,
                     read_noise: float = READ_NOISE, fine: np.ndarray | None = None,
                     fine_grid: VolumeGrid | None = None) -> recorded.Recording:
    """The scene's cameras' images of its phantom (or of ``fine`` on ``fine_grid``) traced by
    the Monte Carlo tracer and recorded with ``DEMO_GAINS``, shot and read noise."""
    if fine is None:
        fine, fine_grid = source_volume(scene)
    assert fine_grid is not None
    d = scene.to_dict()
    gains = {n: DEMO_GAINS[k % len(DEMO_GAINS)] for k, n in enumerate(scene.camera_names)}
    samples = {c.name: TRACER_SAMPLES[c.kind] for c in scene.cameras}
    return recorded.record_with_tracer(d, np.asarray(fine, np.float64), fine_grid, gains, samples, seed=8 + seed,
                                       read_noise=read_noise, peak_photons=peak_photons, cache_dir=cache_dir)


def run_demo(out_dir="out/demo", backend="auto", device=None, iterations=None, peak_photons=5000.0,
             seed=0, quiet=False, scene_path=DEMO_SCENE, cache_dir=None) -> dict:
    """Trace the bundled three-camera scene's phantom (on its finer grid), record the images
    (gains, noise, upright files: ``out_dir/images``), reconstruct them with the default
    settings (``--iterations`` aside) on the coarse grid, compare with the phantom averaged
    onto that grid."""
    out = Path(out_dir)
    scene_path = Path(scene_path)
    scene = Scene.load(scene_path)
    settings = ReconstructionSettings()
    if iterations is not None:
        settings = dataclasses.replace(settings, iterations=int(iterations))
    rb, _ = auto_backend(backend)
    names = scene.camera_names
    cache = Path(cache_dir) if cache_dir is not None else default_cache(out)
    family = set(RECONSTRUCTION_FILES) | {"truth.npy", "quality.json"} | {f"images/{n}.exr" for n in names}
    # one set: the folder is checked before tracing, and replaced as a whole at the end
    with open_output_set(out, family) as outset:
        t0 = time.perf_counter()
        rec = tracer_recording(scene, peak_photons, seed, cache)
        t_sim = time.perf_counter() - t0
        truth = rec.truth
        for name, img in rec.images.items():
            outset.write(f"images/{name}.exr", lambda p, img=img: write_image(p, img))
        traced = sum(rec.render_s.values())
        print(f"traced {len(names)} cameras from the {rec.fine_grid.shape[0]}³ phantom "
              + (f"in {traced:.0f} s" if traced else f"(from the cache {cache})")
              + f"; recorded with gains {', '.join(f'{n} {g:g}' for n, g in rec.gains.items())}, "
              f"{peak_photons:g} photons at each brightest pixel, read noise {READ_NOISE:.1%} of it "
              f"(written to {out / 'images'} with the result)")
        progress = reconstruct_progress(settings.iterations, quiet)
        try:
            with Interrupts(progress):
                result = reconstruct(scene, rec.images, settings=settings, backend=rb, device=device,
                                     progress=progress)
        finally:
            progress.close()
        q = quality(result.volume, truth)
        q["gains"] = {n: float(result.gains[n]) for n in names}
        q["true_gains"] = dict(rec.gains)
        outset.write("truth.npy", lambda p: write_npy(p, truth.astype(np.float32)))
        written = write_reconstruction(scene, result, outset, truth=truth,
                                       extra={"demo": {"scene": str(scene_path), "images": "tracer",
                                                       "recording": rec.summary(), "simulation_s": t_sim,
                                                       "phantom_grid": list(rec.fine_grid.shape)},
                                              "quality": q})
        label = f"{scene_path.stem}, tracer images, {result.iterations_done} iterations"
        table = quality_table([(label, q)]) + "\n\ngains: " + gains_text(q["gains"], rec.gains)
        outset.write("quality.json", lambda p: write_json(p, {"quality": q, "table": table}))
        outset.commit()
    print_summary(result, written)
    print(table)
    return {"quality": q, "table": table, "result": result, "out": str(out), "recording": rec}
