"""``reconstruct``, ``demo`` and ``study reconstruction`` commands (wired in by ``cli.py``).

    flame-tomography reconstruct SCENE [--images DIR] [--out DIR] [--iterations N] [--resume]
    flame-tomography demo [--out DIR]
    flame-tomography study reconstruction [--out DIR]
"""
from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from .measurements import MeasurementError, MeasurementWarning
from .reconstruction import BACKENDS
from .scene import Scene, SceneError

PACKAGE_ROOT = Path(__file__).resolve().parent.parent
SAMPLE_SCENES = PACKAGE_ROOT / "sample_scenes"
DEMO_SCENE = SAMPLE_SCENES / "paper_three_cameras_small.toml"
PLENOPTIC_SCENE = SAMPLE_SCENES / "paper_plenoptic_small.toml"
CHECKPOINT = "checkpoint.npz"

_DEV_HELP = ("OpenCL device: 'cpu', 'gpu', or an index/name fragment "
             "(default: $FLAME_TOMO_DEVICE, else a GPU if present, else the CPU)")


# ---------------------------------------------------------------------------------------
# Ctrl-C: the first stops after the current iteration, a second at once (the last complete
# iterate is kept either way).

class _Interrupts:
    def __init__(self, progress, quiet=False):
        self.progress, self.quiet, self.old = progress, quiet, None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.old = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.progress.cancelled:
            raise KeyboardInterrupt
        self.progress.cancel()
        print("\ninterrupt: stopping after this iteration and saving it (Ctrl-C again to stop now)",
              file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)
        return False


def _progress(total, quiet):
    from .progress import Progress
    return Progress(max(int(total), 0), "reconstruct", enabled=not quiet)


def _print_summary(result, written, out, stream=sys.stdout):
    p = lambda *a: print(*a, file=stream)  # noqa: E731
    mean = np.mean(result.iteration_times) if result.iteration_times else float("nan")
    p(f"iterations: {result.iterations_done} ({'stopped early' if result.cancelled else 'done'}), "
      f"{mean:.3g} s per iteration, final cost {result.cost[-1] if result.cost else result.initial_cost:.6g}")
    p("gains γ_c (A_c x ≈ γ_c y_c): " + ", ".join(f"{k} {v:.4f}" for k, v in result.gains.items()))
    if result.restarts:
        p(f"momentum restarts at iterations {result.restarts}")
    for name in ("recon.vdb", "recon.npy", "report.json", "cost.png", "mip.png"):
        if name in written["files"]:
            p(f"{name}: {written['files'][name]}")
    if written.get("vdb_note"):
        p(written["vdb_note"])


def _warn_to_stderr():
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"warning: {message}", file=sys.stderr)
    warnings.showwarning = show


# ---------------------------------------------------------------------------------------

def cmd_reconstruct(args) -> int:
    from .measurements import load_measurements
    from .reconstruction import (check_resume, load_checkpoint, reconstruct, save_checkpoint,
                                 write_reconstruction, _meta)
    _warn_to_stderr()
    scene = Scene.load(args.scene)
    settings = scene.reconstruction
    if args.iterations is not None:
        if args.iterations < 1:
            raise SceneError(f"--iterations {args.iterations}: expected an integer >= 1")
        settings = dataclasses.replace(settings, iterations=args.iterations)
    data = load_measurements(scene, args.images, allow_negative=args.allow_negative)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise MeasurementError(f"--out {str(out)!r} exists and is not a folder")
    state = None
    if args.resume:
        state = load_checkpoint(out / CHECKPOINT)
        check_resume(state, settings, list(data), tuple(scene.volume.shape))
        print(f"resuming after iteration {state.iteration} from {out / CHECKPOINT}")
    done = state.iteration if state is not None else 0
    progress = _progress(settings.iterations - done, args.quiet)
    ckpt = lambda st: save_checkpoint(out / CHECKPOINT, st)  # noqa: E731
    out.mkdir(parents=True, exist_ok=True)
    try:
        with _Interrupts(progress, args.quiet):
            result = reconstruct(scene, data, settings=settings, backend=args.backend, device=args.device,
                                 progress=progress, resume=state, checkpoint=ckpt,
                                 checkpoint_every=args.checkpoint_every)
    finally:
        progress.close()
    written = write_reconstruction(scene, result, out, extra={"scene": str(args.scene),
                                                               "images": str(args.images) if args.images else None,
                                                               "checkpoint": str(out / CHECKPOINT)})
    _print_summary(result, written, out)
    if result.cancelled:
        print(f"interrupted after iteration {result.iterations_done}: the last complete iterate is saved; "
              f"continue with: flame-tomography reconstruct {args.scene} --out {out} --resume"
              + (f" --images {args.images}" if args.images else ""), file=sys.stderr)
        return 130
    return 0


# ---------------------------------------------------------------------------------------
# demo and experiments

def _auto_backend(backend):
    """The requested backend, or for 'auto' OpenCL when a device works, else CSR/numpy."""
    if backend != "auto":
        return backend, backend if backend != "csr" else "numpy"
    try:
        from .opencl_model import choose_device
        choose_device(None)
        return "opencl", "opencl"
    except Exception as e:  # noqa: BLE001 - no OpenCL: fall back, but say so
        print(f"note: no OpenCL device ({e}); using scipy CSR matrices (small problems only)", file=sys.stderr)
        return "csr", "numpy"


def noisy_images(images: dict, peak_photons: float, seed: int = 0) -> dict:
    """Poisson noise with ``peak_photons`` at each camera's brightest pixel (per-camera
    exposure), returned in the images' physical units."""
    from .simulate import Noise
    rng = np.random.default_rng(seed)
    return {n: Noise(peak_photons / float(np.max(y))).apply(y, rng) for n, y in images.items()}


def truth_on_grid(scene: Scene):
    """(fine phantom, its grid, the phantom averaged onto the reconstruction grid)."""
    from .simulate import source_volume
    from .volume import downsample
    fine, grid = source_volume(scene)
    factor = grid.shape[0] // scene.volume.shape[0]
    return fine, grid, downsample(fine, factor) if factor > 1 else fine


def quality_table(rows: list[tuple[str, dict]]) -> str:
    lines = ["| set-up | relative L2 error | Dice (40% isosurface) | correlation |", "|---|---|---|---|"]
    lines += [f"| {name} | {q['relative_l2']:.3f} | {q['dice_40']:.3f} | {q['correlation']:.3f} |"
              for name, q in rows]
    return "\n".join(lines)


def run_demo(out_dir="out/demo", backend="auto", device=None, iterations=None, peak_photons=5000.0,
             seed=0, quiet=False, scene_path=DEMO_SCENE) -> dict:
    """Simulate the bundled three-camera scene from the finer phantom with Poisson noise,
    reconstruct on the coarse grid, compare with the phantom averaged onto that grid."""
    from .io import write_image, write_json
    from .reconstruction import quality, reconstruct, write_reconstruction
    from .simulate import simulate
    out = Path(out_dir)
    scene = Scene.load(scene_path)
    settings = scene.reconstruction
    if iterations is not None:
        settings = dataclasses.replace(settings, iterations=iterations)
    rb, sb = _auto_backend(backend)
    t0 = time.perf_counter()
    fine, fine_grid, truth = truth_on_grid(scene)
    clean, _ = simulate(scene, backend=sb, device=device)
    images = noisy_images(clean, peak_photons, seed)
    t_sim = time.perf_counter() - t0
    for name, img in images.items():
        write_image(out / "images" / f"{name}.exr", img)
    print(f"simulated {len(images)} cameras from the {fine_grid.shape[0]}³ phantom "
          f"({peak_photons:g} photons at each camera's brightest pixel) in {t_sim:.1f} s: {out / 'images'}")
    progress = _progress(settings.iterations, quiet)
    try:
        with _Interrupts(progress, quiet):
            result = reconstruct(scene, images, settings=settings, backend=rb, device=device, progress=progress)
    finally:
        progress.close()
    q = quality(result.volume, truth)
    np.save(out / "truth.npy", truth.astype(np.float32))
    written = write_reconstruction(scene, result, out, truth=truth,
                                   extra={"demo": {"scene": str(scene_path), "peak_photons": peak_photons,
                                                   "seed": seed, "simulation_s": t_sim,
                                                   "phantom_grid": list(fine_grid.shape)},
                                          "quality": q})
    table = quality_table([(f"{scene_path.stem}, {result.iterations_done} iterations", q)])
    _print_summary(result, written, out)
    print(table)
    write_json(out / "quality.json", {"quality": q, "table": table})
    return {"quality": q, "table": table, "result": result, "out": str(out)}


def cmd_demo(args) -> int:
    _warn_to_stderr()
    run_demo(args.out, args.backend, args.device, args.iterations, args.photons, quiet=args.quiet)
    return 0


def cmd_study_reconstruction(args) -> int:
    from .recon_study import run_experiments
    report = run_experiments(args.out, backend=args.backend, device=args.device, quick=args.quick)
    print(report["table"])
    print(f"results: {Path(args.out) / 'reconstruction_study.json'}; figures: {Path(args.out)}/*.png")
    return 0


# ---------------------------------------------------------------------------------------

def _guard(func):
    """Measurement errors are printed like scene errors (exit status 2)."""
    def run(args):
        try:
            return func(args)
        except MeasurementError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    return run


def add_commands(subparsers):
    """Add ``reconstruct`` and ``demo`` to the main parser's sub-commands."""
    r = subparsers.add_parser("reconstruct", help="reconstruct the emission volume from camera images",
                              description="FISTA reconstruction with camera gains (paper §V).")
    r.add_argument("scene")
    r.add_argument("--images", type=Path, help="folder with <camera>.exr|.tif|.png for each camera "
                                               "(over [camera.measurement].image)")
    r.add_argument("--out", default="out/reconstruct", help="output folder (default: out/reconstruct)")
    r.add_argument("--iterations", type=int, help="total iterations (default: [reconstruction].iterations)")
    r.add_argument("--resume", action="store_true", help=f"continue from OUT/{CHECKPOINT}")
    r.add_argument("--backend", choices=BACKENDS, default="opencl",
                   help="opencl (default), numpy (float64 reference) or csr (assembled scipy matrices)")
    r.add_argument("--device", default=None, help=_DEV_HELP)
    r.add_argument("--allow-negative", action="store_true",
                   help="accept negative pixel values (read noise) instead of stopping")
    r.add_argument("--checkpoint-every", type=int, default=5, metavar="N",
                   help="write the checkpoint every N iterations (default 5)")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=_guard(cmd_reconstruct))

    d = subparsers.add_parser("demo", help="simulate the bundled three-camera scene, reconstruct it, "
                                           "and print the quality against the phantom")
    d.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    d.add_argument("--iterations", type=int, default=None)
    d.add_argument("--photons", type=float, default=5000.0,
                   help="photons at each camera's brightest pixel (Poisson noise; default 5000)")
    d.add_argument("--backend", choices=("auto",) + BACKENDS, default="auto")
    d.add_argument("--device", default=None, help=_DEV_HELP)
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=_guard(cmd_demo))
    return r, d


def add_study_commands(study_subparsers):
    """Add ``study reconstruction`` (paper §VI-B and §VI-C at small scale)."""
    s = study_subparsers.add_parser("reconstruction", help="paper §VI-B/VI-C: one plenoptic camera vs "
                                                           "three cameras; quality and resolution")
    s.add_argument("--out", default="out/study_reconstruction")
    s.add_argument("--backend", choices=("auto",) + BACKENDS, default="auto")
    s.add_argument("--device", default=None, help=_DEV_HELP)
    s.add_argument("--quick", action="store_true", help="fewer iterations (a smoke run)")
    s.set_defaults(func=_guard(cmd_study_reconstruction))
    return s


def main(argv=None) -> int:
    """Stand-alone entry (``python -m flame_tomography.backend.recon_cli``) until cli.py wires it."""
    p = argparse.ArgumentParser(prog="flame-tomography")
    sub = p.add_subparsers(dest="command", required=True)
    add_commands(sub)
    st = sub.add_parser("study")
    add_study_commands(st.add_subparsers(dest="study", required=True))
    args = p.parse_args(argv)
    try:
        return args.func(args)
    except SceneError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
