"""``reconstruct``, ``demo`` and ``study reconstruction`` commands (wired in by ``cli.py``).

    flame-tomography reconstruct SCENE [--images DIR] [--out DIR] [--iterations N] [--resume]
    flame-tomography demo [--out DIR]
    flame-tomography study reconstruction [--out DIR]
"""
from __future__ import annotations

import dataclasses
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from .measurements import MeasurementError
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


def _print_summary(result, written, out, stream=None):
    p = lambda *a: print(*a, file=stream or sys.stdout)  # noqa: E731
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
    from .reconstruction import load_checkpoint, reconstruct, save_checkpoint, write_reconstruction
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
        state = load_checkpoint(out / CHECKPOINT)          # reconstruct() checks that it matches
        print(f"resuming after iteration {state.iteration} from {out / CHECKPOINT}")
    done = state.iteration if state is not None else 0
    progress = _progress(settings.iterations - done, args.quiet)
    last = {"t": 0.0}

    def ckpt(st):                      # every N iterations, at most every 5 s, and at the end
        now = time.perf_counter()
        if st.final or now - last["t"] >= 5.0:
            save_checkpoint(out / CHECKPOINT, st)
            last["t"] = now
    out.mkdir(parents=True, exist_ok=True)
    try:
        with _Interrupts(progress, args.quiet):
            result = reconstruct(scene, data, settings=settings, backend=args.backend, device=args.device,
                                 progress=progress, resume=state, checkpoint=ckpt,
                                 checkpoint_every=args.checkpoint_every, relative=not args.absolute)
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


#: tuned at small scale (docs/reconstruction.md §9): β relative to the data curvature
DEMO_SETTINGS = {"beta_over_median_D": 3e-3, "potential": "huber", "delta": 0.01, "iterations": 100}


def noisy_images(images: dict, peak_photons: float, seed: int = 0) -> tuple[dict, dict]:
    """Poisson noise with ``peak_photons`` at each camera's brightest pixel (per-camera
    exposure), in the images' physical units; and per-camera weights, the mean inverse
    noise variance of each camera relative to the first (W_c of eq. 26, one value per camera)."""
    from .simulate import Noise
    rng = np.random.default_rng(seed)
    noisy, w = {}, {}
    for n, y in images.items():
        ppu = peak_photons / float(np.max(y))
        noisy[n] = Noise(ppu).apply(y, rng)
        lit = noisy[n][noisy[n] > 0]
        w[n] = ppu / float(lit.mean())            # Var(y_i) = y_i / ppu  ->  1 / Var ≈ ppu / mean(y)
    first = next(iter(w.values()))
    return noisy, {n: np.full(images[n].shape, w[n] / first, np.float32) for n in images}


def truth_on_grid(scene: Scene, fine=None):
    """(fine phantom, its grid, the phantom averaged onto the reconstruction grid)."""
    from .simulate import source_volume
    from .volume import downsample
    if fine is None:
        fine, grid = source_volume(scene)
    else:
        grid = scene.volume.refined(fine.shape[0] // scene.volume.shape[0])
    factor = grid.shape[0] // scene.volume.shape[0]
    return fine, grid, downsample(fine, factor) if factor > 1 else fine


def simulate_volume(scene: Scene, x_fine, backend="opencl", device=None) -> dict:
    """Noise-free images of a fine volume (an integer refinement of the scene's grid)."""
    from .system import SystemModel
    grid = scene.volume.refined(x_fine.shape[0] // scene.volume.shape[0])
    out = {}
    for name in scene.camera_names:
        A = SystemModel(scene.camera(name), grid, backend=backend, device=device)
        out[name] = np.asarray(A.forward(x_fine.astype(A.dtype)), np.float32)
    return out


def quality_table(rows: list[tuple[str, dict]]) -> str:
    lines = ["| set-up | relative L2 error | Dice (40% isosurface) | correlation |", "|---|---|---|---|"]
    lines += [f"| {name} | {q['relative_l2']:.3f} | {q['dice_40']:.3f} | {q['correlation']:.3f} |"
              for name, q in rows]
    return "\n".join(lines)


def tuned_reconstruct(scene, images, weights, settings, backend, device=None, progress=None, operators=None,
                      beta_over_median_D=None):
    """``reconstruct`` with β = ``beta_over_median_D · median(D)`` (a unit-free strength)."""
    from .reconstruction import reconstruct
    if beta_over_median_D is None:
        return reconstruct(scene, images, weights, settings, backend, device, progress, operators=operators)
    settings = dataclasses.replace(settings, beta=beta_over_median_D, l1=0.0)
    return reconstruct(scene, images, weights, settings, backend, device, progress, operators=operators,
                       relative=True)


def run_demo(out_dir="out/demo", backend="auto", device=None, iterations=None, peak_photons=5000.0,
             seed=0, quiet=False, scene_path=DEMO_SCENE) -> dict:
    """Simulate the bundled three-camera scene from the finer phantom with Poisson noise,
    reconstruct on the coarse grid, compare with the phantom averaged onto that grid."""
    from .io import write_image, write_json
    from .reconstruction import quality, write_reconstruction
    out = Path(out_dir)
    scene = Scene.load(scene_path)
    settings = dataclasses.replace(scene.reconstruction, potential=DEMO_SETTINGS["potential"],
                                   delta=DEMO_SETTINGS["delta"],
                                   iterations=iterations or DEMO_SETTINGS["iterations"])
    rb, sb = _auto_backend(backend)
    t0 = time.perf_counter()
    fine, fine_grid, truth = truth_on_grid(scene)
    clean = simulate_volume(scene, fine, sb, device)
    images, weights = noisy_images(clean, peak_photons, seed)
    t_sim = time.perf_counter() - t0
    for name, img in images.items():
        write_image(out / "images" / f"{name}.exr", img)
        write_image(out / "images" / f"{name}_weights.exr", weights[name])
    print(f"simulated {len(images)} cameras from the {fine_grid.shape[0]}³ phantom "
          f"({peak_photons:g} photons at each camera's brightest pixel) in {t_sim:.1f} s: {out / 'images'}")
    progress = _progress(settings.iterations, quiet)
    try:
        with _Interrupts(progress, quiet):
            result = tuned_reconstruct(scene, images, weights, settings, rb, device, progress,
                                       beta_over_median_D=DEMO_SETTINGS["beta_over_median_D"])
    finally:
        progress.close()
    q = quality(result.volume, truth)
    from .io import atomic_write

    def save_truth(tmp):
        with open(tmp, "wb") as fh:
            np.save(fh, truth.astype(np.float32))
    atomic_write(out / "truth.npy", save_truth)
    written = write_reconstruction(scene, result, out, truth=truth,
                                   extra={"demo": {"scene": str(scene_path),
                                                   "peak_photons": peak_photons, "seed": seed,
                                                   "simulation_s": t_sim, "phantom_grid": list(fine_grid.shape),
                                                   "camera_weights": {n: float(w.flat[0])
                                                                      for n, w in weights.items()}},
                                          "quality": q})
    table = quality_table([(f"{scene_path.stem}, {result.iterations_done} iterations", q)])
    _print_summary(result, written, out)
    print(table)
    write_json(out / "quality.json", {"quality": q, "table": table})
    return {"quality": q, "table": table, "result": result, "out": str(out)}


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
    from .reconstruction import fwhm
    vs = np.asarray(voxel_size, float)
    out = {}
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


def run_experiments(out_dir="out/study_reconstruction", backend="auto", device=None, quick=False,
                    peak_photons=5000.0, seed=0) -> dict:
    """Paper §VI-C (plenoptic + two single-lens cameras at ±30°) and §VI-B (one plenoptic
    camera, 2 subsets) at small scale: quality against the phantom, resolution along x, y
    and z from a small blob, time per iteration, gains, and figures in ``out_dir``."""
    from .io import write_json
    from .reconstruction import build_operators, plot_mip, quality
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rb, sb = _auto_backend(backend)
    iters = 20 if quick else DEMO_SETTINGS["iterations"]
    setups = [("VI-C three cameras", DEMO_SCENE, 1), ("VI-B one plenoptic", PLENOPTIC_SCENE, 2)]
    rows, report, curves, prof = [], {"setups": {}}, {}, {}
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
        settings = dataclasses.replace(scene.reconstruction, potential=DEMO_SETTINGS["potential"],
                                       delta=DEMO_SETTINGS["delta"], iterations=iters, subsets=subsets)
        t0 = time.perf_counter()
        ops = build_operators(scene, backend=rb, device=device, subsets=subsets)
        t_ops = time.perf_counter() - t0
        entry = {"scene": str(path), "settings": dataclasses.asdict(settings),
                 "operators_s": t_ops}
        for what, xf, xt in (("phantom", fine, truth), ("blob", blob_fine, blob)):
            t0 = time.perf_counter()
            clean = simulate_volume(scene, xf, sb, device)
            images, weights = noisy_images(clean, peak_photons, seed)
            t_sim = time.perf_counter() - t0
            print(f"[{label}] {what}: simulated in {t_sim:.1f} s; reconstructing ({iters} iterations)", flush=True)
            r = tuned_reconstruct(scene, images, weights, settings, rb, device, None, ops,
                                  DEMO_SETTINGS["beta_over_median_D"])
            mean_t = float(np.mean(r.iteration_times))
            if what == "phantom":
                q = quality(r.volume, xt)
                rows.append((label, q))
                curves[label] = r
                plot_mip(r.volume, g, out / f"mip_{label.split()[0]}.png", truth=xt,
                         title=f"§{label}: reconstruction vs phantom (max-intensity projections)")
                np.save(out / f"recon_{label.split()[0]}.npy", r.volume)
                entry["phantom"] = {"quality": q, "gains": r.gains, "iteration_s": mean_t,
                                    "iterations": r.iterations_done, "restarts": r.restarts,
                                    "cost": r.cost, "problem": r.info, "simulation_s": t_sim}
            else:
                res = blob_resolution(r.volume, xt, c_idx, vs)
                entry["blob"] = res | {"gains": r.gains, "iteration_s": mean_t}
                prof[label] = _profiles(r.volume, c_idx) + _profiles(xt, c_idx)
        report["setups"][label] = entry
    # the subset comparison of §VI-B: 2 subsets against none, same budget
    scene = Scene.load(PLENOPTIC_SCENE)
    fine, _, truth = truth_on_grid(scene)
    images, weights = noisy_images(simulate_volume(scene, fine, sb, device), peak_photons, seed)
    sub_costs = {}
    for n in (1, 2):
        st = dataclasses.replace(scene.reconstruction, potential=DEMO_SETTINGS["potential"],
                                 delta=DEMO_SETTINGS["delta"], iterations=max(10, iters // 5), subsets=n)
        r = tuned_reconstruct(scene, images, weights, st, rb, device, None,
                              build_operators(scene, backend=rb, device=device, subsets=n),
                              DEMO_SETTINGS["beta_over_median_D"])
        sub_costs[n] = r.cost
    report["subsets_VI-B"] = {"iterations": len(sub_costs[1]), "cost_no_subsets": sub_costs[1],
                              "cost_2_subsets": sub_costs[2],
                              "final_cost_ratio": sub_costs[2][-1] / sub_costs[1][-1]}
    table = quality_table(rows)
    res_lines = ["| set-up | FWHM x / y / z (mm) | RMS width x / y / z (mm) | z / transaxial (RMS) | "
                 "peak offset z (mm) | s per iteration | gains γ |", "|---|---|---|---|---|---|---|"]
    for label, e in report["setups"].items():
        b = e["blob"]
        f, w = b["recon"]["fwhm_mm"], b["recon"]["rms_mm"]
        gains = ", ".join(f"{k} {v:.3f}" for k, v in e["phantom"]["gains"].items())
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
    _plot_study(curves, prof, report, out, vs)
    write_json(out / "reconstruction_study.json", report)
    return report


def _plot_study(curves, prof, report, out, vs):
    from .reconstruction import _plt, _save_fig
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for label, r in curves.items():
        axes[0].semilogy(np.arange(1, len(r.cost) + 1), r.cost, label=label)
    axes[0].set_xlabel("iteration"); axes[0].set_ylabel("cost"); axes[0].legend(fontsize=8)
    sb = report["subsets_VI-B"]
    axes[1].semilogy(np.arange(1, len(sb["cost_no_subsets"]) + 1), sb["cost_no_subsets"], label="no subsets")
    axes[1].semilogy(np.arange(1, len(sb["cost_2_subsets"]) + 1), sb["cost_2_subsets"], label="2 subsets")
    axes[1].set_xlabel("iteration (one pass over all cells)"); axes[1].set_title("§VI-B subsets", fontsize=9)
    axes[1].legend(fontsize=8)
    for label, (px, py, pz, tx, ty, tz) in prof.items():
        xs = (np.arange(len(px)) - np.argmax(tx)) * vs[0]
        zs = (np.arange(len(pz)) - np.argmax(tz)) * vs[2]
        l, = axes[2].plot(xs, px / max(px.max(), 1e-30), "-", label=f"{label.split()[0]} x")
        axes[2].plot(zs, pz / max(pz.max(), 1e-30), "--", color=l.get_color(), label=f"{label.split()[0]} z")
    axes[2].plot(xs, tx / tx.max(), "k:", label="truth")
    axes[2].set_xlabel("offset from the blob centre (mm)")
    axes[2].set_title("blob profiles through its centre: x solid, z dashed", fontsize=9); axes[2].legend(fontsize=7)
    fig.tight_layout()
    _save_fig(fig, out / "study_curves.png")
    plt.close(fig)


def cmd_demo(args) -> int:
    _warn_to_stderr()
    rep = run_demo(args.out, args.backend, args.device, args.iterations, args.photons, quiet=args.quiet)
    return 130 if rep["result"].cancelled else 0


def cmd_study_reconstruction(args) -> int:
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
    r.add_argument("--absolute", action="store_true",
                   help="read [reconstruction] beta and l1 as absolute weights of the cost; by default "
                        "they are in units of the data curvature median(D), unit-free "
                        "(beta = 1e-3 is a regulariser bound of 3.6%% of it)")
    r.add_argument("--allow-negative", action="store_true",
                   help="accept negative pixel values (read noise) instead of stopping")
    r.add_argument("--checkpoint-every", type=int, default=5, metavar="N",
                   help="write the checkpoint every N iterations, at most every 5 s, and at the end "
                        "(default 5)")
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
