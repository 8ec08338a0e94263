"""``flame-tomography`` command line: argument parsing and one call per command.

    flame-tomography check SCENE [--images DIR] [--backend opencl|numpy|csr]   (validate: preflight.py; warnings)
    flame-tomography simulate SCENE [--volume FILE] [--out DIR] [--noise PHOTONS[,READ[,SEED]]]
    flame-tomography reconstruct SCENE [--images DIR] [--out DIR] [--iterations N] [--resume]
    flame-tomography reconstruct-sequence SCENE [--frames A:B[:S]] --out DIR [--scheduler ADDRESS | --workers N]
                                          [--warm-start] [--strict]      (frames on Dask: sequence.py)
    flame-tomography demo [--out DIR]
    flame-tomography calibrate-cameras SCENE --images DIR --target T.toml --out OUT.toml [--cameras a,b]
                                       [--intrinsics] [--undistort DIR] [--refine-from-flame DIR]
    flame-tomography calibrate WHITE [--dark D] --scene SCENE --camera NAME [--out OUT.toml]
                               [--target IMG --target-distance MM]     (microlens array: cli_microlens.py)
    flame-tomography design SCENE [SCENE ...] [--out DIR] [--points N] [--blur-pixels N] [--photons P]
                                                      (coverage and predicted resolution: cli_design.py)
    flame-tomography study angular SCENE | study reconstruction | study design | study quality [--variants ...]
    flame-tomography bench [--problem small|medium|paper|authors] | --reconstruction | --sequence | --scaling N...
                                                      (--reconstruction: images on disk to recon.vdb, by phase)

The work is done by ``simulate.py``, ``cli_reconstruct.py`` and, for ``demo``, ``study``
and ``bench``, by ``flame_tomography.experiments`` (imported only when those run).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import traceback
import warnings
from pathlib import Path

from ..files.io import FileFormatError, atomic_write
from ..measurements.images import MeasurementError
from ..model.backends.opencl import OpenCLUnavailable, in_use, working_device
from ..scene.scene import Scene, SceneError
from ..solver import BACKENDS
from . import calibrate as cli_microlens
from . import calibrate_cameras as cli_calibrate
from . import design as cli_design
from . import devices as cli_devices
from .args import positive_int
from .reconstruct import CHECKPOINT, run_reconstruct, warnings_to_stderr

DEVICE_HELP = ("OpenCL device: 'cpu', 'gpu', or an index/name fragment "
               "(default: $FLAME_TOMO_DEVICE, else a GPU if present, else the CPU)")


_UNSIGNED = re.compile(r"[0-9]+")


def _finite(text: str) -> float | None:
    try:
        v = float(text)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _noise(text: str):
    """``PHOTONS[,READ[,SEED]]``: PHOTONS finite > 0, READ finite >= 0, SEED an integer >= 0
    written as one (1.7, -1, nan, inf are refused, never truncated or dropped)."""
    from ..simulate import Noise
    parts = [p.strip() for p in text.split(",")]
    expected = "expected PHOTONS[,READ[,SEED]] with PHOTONS a finite number > 0, READ a finite number >= 0 " \
               "and SEED an integer >= 0"
    if not 1 <= len(parts) <= 3:
        raise argparse.ArgumentTypeError(f"--noise {text!r}: {expected}")
    photons = _finite(parts[0])
    read = _finite(parts[1]) if len(parts) > 1 else 0.0
    seed = parts[2] if len(parts) > 2 else "0"
    if photons is None or photons <= 0:
        raise argparse.ArgumentTypeError(f"--noise {text!r}: PHOTONS {parts[0]!r}: {expected}")
    if read is None or read < 0:
        raise argparse.ArgumentTypeError(f"--noise {text!r}: READ {parts[1]!r}: {expected}")
    if not _UNSIGNED.fullmatch(seed):
        raise argparse.ArgumentTypeError(f"--noise {text!r}: SEED {seed!r}: {expected}")
    return Noise(photons, read, int(seed))


def _study_parser(stsub, name: str, help: str, backend: bool = True):
    """A ``study`` sub-command with the options every study has: ``--out`` (default
    out/study_<name>), ``--device`` and, where it reconstructs, ``--backend``."""
    p = stsub.add_parser(name, help=help)
    p.add_argument("--out", default=f"out/study_{name}")
    if backend:
        p.add_argument("--backend", choices=BACKENDS, default="auto")
    p.add_argument("--device", default=None, help=DEVICE_HELP)
    return p


def setup_warnings(scene: Scene) -> list[str]:
    """The set-up checks' warnings of a scene (field of view, microimages), camera by camera."""
    from ..scene import setup_checks
    return setup_checks.scene_warnings(scene.volume, scene.cameras)


def _warn(lines) -> None:
    for w in lines:
        print(f"warning: {w}", file=sys.stderr)


# -- one call per command ------------------------------------------------------------------------

def cmd_simulate(args) -> int:
    from ..model.resources import check_cameras, check_phantom
    from ..progress import Progress
    from ..simulate import SimulationWarning, open_simulation_output, simulate, write_outputs
    warnings_to_stderr()
    scene = Scene.load(args.scene)
    if args.volume is None and not scene.phantom.file:      # refused before any warning or work
        fine = scene.volume.refined(scene.phantom.supersample)
        check_phantom(fine)
        check_cameras(scene.cameras, fine, args.backend, args.device)
    found = setup_warnings(scene)
    _warn(found)
    with open_simulation_output(args.out) as outset:      # writable and not in use: before simulating
        progress = Progress(len(scene.cameras), "simulate", enabled=not args.quiet)
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", SimulationWarning)
                images, timings = simulate(scene, args.volume, args.noise, backend=args.backend,
                                           device=args.device, progress=progress)
        finally:
            progress.close()
        for w in caught:                                   # others (numpy's, files') are shown as they were
            if issubclass(w.category, SimulationWarning):
                found.append(str(w.message))
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
        # the manifest's "warnings": the set-up warnings and the degenerate images, as printed
        manifest = write_outputs(scene, images, timings, outset,
                                 {"noise": vars(args.noise) if args.noise else None, "scene": str(args.scene),
                                  "warnings": found, "compute": in_use(args.device)})
    out = Path(args.out)
    for name in images:
        print(f"{name}: {out / (name + '.exr')}  (preview {out / (name + '.png')})")
    print(f"manifest: {manifest}")
    return 0


def cmd_check(args) -> int:
    """Validate a scene (every key, the geometry, the memory each camera's model needs on the
    chosen back-end, and what the verbs refuse about its files: ``preflight``) and print the
    set-up warnings; builds nothing."""
    from ..model.resources import ResourceError, check_cameras, check_phantom, gib
    from .preflight import check_before_work
    scene = Scene.load(args.scene)
    estimates = check_cameras(scene.cameras, scene.volume, args.backend, args.device)
    with warnings.catch_warnings():          # printed below with the set-up warnings, on stdout
        warnings.simplefilter("ignore")
        files = check_before_work(scene, images=True, images_dir=args.images, sequence=scene.sequence is not None)
    found = setup_warnings(scene) + files
    if not scene.phantom.file:          # simulate images the phantom on a finer grid
        fine = scene.volume.refined(scene.phantom.supersample)
        try:
            check_phantom(fine)
            check_cameras(scene.cameras, fine, "numpy" if args.backend == "numpy" else "opencl", args.device)
        except ResourceError as e:
            found.append(f"simulate from the phantom (phantom.supersample = {scene.phantom.supersample}) "
                         f"would be refused: {e}")
    print(f"{args.scene}: valid; {len(scene.cameras)} camera(s), volume {list(scene.volume.shape)} voxels")
    for est in estimates:
        where = f"{gib(est.device_bytes)} on the device, " if est.device_parts else ""
        print(f"  {est.camera}: model about {where}{gib(est.host_bytes)} on the host to build")
    for w in found:
        print(f"warning: {w}")
    return 0


def cmd_reconstruct(args) -> int:
    from ..model.resources import check_reconstruction
    from .preflight import check_before_work
    scene = Scene.load(args.scene)
    # every model, and all of them with the solver together, before the first is built
    checked = {"csr": "numpy", "assembled": "numpy", "auto": "opencl"}.get(args.backend, args.backend)
    check_reconstruction(scene.cameras, scene.volume, checked, args.device, scene.reconstruction.subsets)
    check_before_work(scene)            # the files and settings `check` refuses; its warnings come with the run
    warnings_to_stderr()
    _warn(setup_warnings(scene))
    return run_reconstruct(args.scene, images=args.images, out=args.out, iterations=args.iterations,
                           resume=args.resume, backend=args.backend, device=args.device, absolute=args.absolute,
                           checkpoint_every=args.checkpoint_every,
                           quiet=args.quiet)


def cmd_reconstruct_sequence(args) -> int:
    from ..model.resources import check_reconstruction
    from .preflight import check_before_work
    from .reconstruct_sequence import run_sequence
    scene = Scene.load(args.scene)
    check_reconstruction(scene.cameras, scene.volume, "numpy" if args.backend == "csr" else args.backend,
                         args.device, scene.reconstruction.subsets)
    check_before_work(scene)            # its frames are scanned by the run, with --frames
    return run_sequence(args.scene, args.out, args.frames, args.scheduler, args.workers, args.warm_start,
                        args.strict, args.iterations, args.backend, args.device, args.quiet)


def cmd_demo(args) -> int:
    from ...experiments.demo import run_demo
    warnings_to_stderr()
    report = run_demo(args.out, args.backend, args.device, args.iterations, args.photons, quiet=args.quiet)
    return 130 if report["result"].cancelled else 0


def cmd_study_angular(args) -> int:
    from ...experiments.studies import angular_study
    result = angular_study(Scene.load(args.scene), args.camera, out_dir=Path(args.out),
                           sizes=args.sizes, reference_size=args.reference, device=args.device)
    print(result["table"])
    print(f"results: {Path(args.out) / 'angular_study.json'}, plot: {Path(args.out) / 'angular_study.png'}")
    return 0


def cmd_study_design(args) -> int:
    from ...experiments.studies import design_study
    report = design_study(args.out, backend=args.backend, device=args.device, quick=args.quick)
    print(report["table"])
    print(f"results: {Path(args.out) / 'design_study.json'}")
    return 0


def cmd_study_reconstruction(args) -> int:
    from ...experiments.studies import reconstruction_study
    report = reconstruction_study(args.out, backend=args.backend, device=args.device, quick=args.quick)
    print(report["table"])
    print(f"results: {Path(args.out) / 'reconstruction_study.json'}; figures: {Path(args.out)}/*.png")
    return 0


def cmd_study_quality(args) -> int:
    from ...experiments.quality_study import quality_study
    report = quality_study(args.out, args.phantoms, args.variants, args.setup, args.every,
                           args.cache, args.device, sources=args.data)
    print(report["table"])
    print(f"results: {Path(args.out) / 'quality_study.json'}")
    return 0


def cmd_bench(args) -> int:
    from ...experiments.bench import (
        bench_assembled,
        build_only,
        reconstruction_bench,
        run_bench,
        scaling_series,
    )
    from ..files.output_set import check_output_file
    if args.json:
        check_output_file(args.json)             # a folder or an unwritable place: said before the work
    if args.sequence:
        from ...experiments.bench_sequence import sequence_bench
        report = sequence_bench()
    elif args.assembled:
        report = bench_assembled(tuple(args.assembled), device=args.device, old_csr=args.old_csr)
    elif args.build_only:
        report = build_only(args.problem, device=args.device)
    elif args.reconstruction:
        report = reconstruction_bench(csr=not args.no_csr, device=args.device)
    elif args.scaling:
        report = scaling_series(tuple(args.scaling), device=args.device)
    else:
        report = run_bench(args.problem, device=args.device, csr=not args.no_csr,
                           numpy_reference=args.numpy_reference)
    print(report["table"])
    if args.json:
        atomic_write(Path(args.json), lambda tmp: tmp.write_text(json.dumps(report, indent=2)))
        print(f"json: {args.json}")
    return 0


# -- arguments -----------------------------------------------------------------------------------

class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one line (exit status 2), like every other input error."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="flame-tomography", description="``flame-tomography`` command line: "
                                                                     "a thin layer over the backend API.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="images a scene's cameras would record of a volume")
    s.add_argument("scene")
    s.add_argument("--volume", type=Path, help="FILE.npy or FILE.vdb (default: the scene's [phantom])")
    s.add_argument("--out", default="out/simulate", help="output folder (default: out/simulate)")
    s.add_argument("--noise", type=_noise, help="PHOTONS[,READ[,SEED]]: Poisson noise at PHOTONS per unit "
                                                "image value plus Gaussian read noise READ (photons rms)")
    s.add_argument("--backend", choices=("opencl", "numpy"), default="opencl")
    s.add_argument("--device", default=None, help=DEVICE_HELP)
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_simulate)

    c = sub.add_parser("check", help="validate a scene file and print its set-up warnings (builds nothing)",
                       description="Every key, the geometry, the memory each camera's model needs and what "
                                   "reconstruct and reconstruct-sequence refuse about the files the scene "
                                   "names (support, weights, images, [sequence] frames) and its subsets are "
                                   "checked; exit status 0 when valid, 2 with one line naming the key or "
                                   "file when not.")
    c.add_argument("scene")
    c.add_argument("--images", type=Path, help="also check the images reconstruct --images would read from "
                                               "this folder (default: those the scene names)")
    c.add_argument("--backend", choices=("opencl", "numpy", "csr"), default="opencl",
                   help="the back-end whose memory needs are checked (default opencl)")
    c.add_argument("--device", default=None, help=DEVICE_HELP)
    c.set_defaults(func=cmd_check)

    st = sub.add_parser("study", help="experiments from the paper")
    stsub = st.add_subparsers(dest="study", required=True)
    a = _study_parser(stsub, "angular", "paper §VI-A: time and NSD against angular discretization", backend=False)
    a.add_argument("scene")
    a.add_argument("--camera", default=None, help="camera name (default: the first plenoptic camera)")
    a.add_argument("--sizes", type=positive_int, nargs="+", default=[2, 4, 8, 16, 32],
                   help="angular samples K per axis to time (each >= 1)")
    a.add_argument("--reference", type=positive_int, default=64,
                   help="Dirac reference discretization (default 64)")
    a.set_defaults(func=cmd_study_angular)
    sr = _study_parser(stsub, "reconstruction", "paper §VI-B/VI-C: one plenoptic camera vs three cameras; "
                                                "quality and resolution")
    sr.add_argument("--quick", action="store_true", help="fewer iterations (a smoke run)")
    sr.set_defaults(func=cmd_study_reconstruction)
    sd = _study_parser(stsub, "design", "issue 13: predicted resolution against reconstructions of a small "
                                        "blob on a background flame (tracer images)")
    sd.add_argument("--quick", action="store_true", help="a 20³ version with small detectors (the slow test's)")
    sd.set_defaults(func=cmd_study_design)
    sq = _study_parser(stsub, "quality", "issue 8: what caps the quality on tracer data; variants of the "
                                         "defaults (known gains, iterations, β, support, potential, subsets)",
                       backend=False)
    sq.add_argument("--phantoms", nargs="+", choices=("plume", "torch"), default=["plume"])
    sq.add_argument("--variants", nargs="+", default=["defaults"],
                    help="variants of the default settings (experiments/quality_study.py VARIANTS: defaults, "
                         "'known gains', 'iterations 400', beta×0.1, beta×0.3, beta×3, 'support none', "
                         "'unit weights', huber, 'huber beta×3', 'subsets 4'; or key=value words: any "
                         "[reconstruction] key, beta=×K, beta=grid×K or beta=snr×K (the candidate rules of "
                         "docs/reconstruction.md §2b), gains=true, weights=unit, and the diagnostics "
                         "images=model40|model80 [cameras=N], exact=CAMERA[,CAMERA] (those cameras' images the "
                         "model's of the truth on the grid), oversample=N (model.rotation_oversample), read=F "
                         "and photons=N|inf (the images recorded afresh with that noise); default: defaults)")
    sq.add_argument("--data", nargs="+", choices=("tracer", "cycles"), default=["tracer"],
                    help="who makes the images: the Monte Carlo tracer (plenoptic + two single-lens cameras, "
                         "default) and/or Cycles (three single-lens cameras; needs bpy)")
    sq.add_argument("--setup", choices=("issue", "small"), default="issue",
                    help="issue: the issue's 40³ set-up (default); small: the test suite's 24³")
    sq.add_argument("--every", type=positive_int, default=50,
                    help="print the cost and the iterate's Dice and correlation every N iterations (default 50)")
    sq.add_argument("--cache", default=None, help="folder of the traced images (default: beside --out)")
    sq.set_defaults(func=cmd_study_quality)

    b = sub.add_parser("bench", help="time forward/adjoint against the CSR matrix (not a test)")
    b.add_argument("--problem", choices=("small", "medium", "paper", "authors"), default="small",
                   help="three-camera set-ups (small 32³, medium 64³, paper 100³) or the authors' timing set-up")
    b.add_argument("--device", default=None, help=DEVICE_HELP)
    b.add_argument("--json", help="also write the report here")
    b.add_argument("--no-csr", action="store_true", help="skip the CSR baseline")
    b.add_argument("--numpy-reference", action="store_true", help="also time the float64 numpy reference")
    b.add_argument("--reconstruction", action="store_true",
                   help="instead: the time from images on disk to recon.vdb (reading, set-up, support, "
                        "iterations, writing) for the small three-camera problem, then the time per FISTA "
                        "iteration, matrix-free against CSR (small and the authors' three 256² single-lens "
                        "set-up); the report also goes to out/bench_reconstruction/bench_reconstruction.json")
    b.add_argument("--sequence", action="store_true",
                   help="instead: frames per hour of reconstruct-sequence on a local Dask cluster of 1 and 2 "
                        "workers against a plain loop (overhead per task, scaling, worker memory; "
                        "out/bench_sequence)")
    b.add_argument("--build-only", action="store_true",
                   help="instead: build every camera's model of --problem and hold them all; time per "
                        "camera and step, peak host memory (RSS, traced Python allocations) and device bytes")
    b.add_argument("--scaling", type=int, nargs="+", metavar="N",
                   help="instead: CSR/matrix-free ratios for the set-up at N³ voxels (plot in out/bench_scaling)")
    b.add_argument("--assembled", nargs="+", metavar="PROBLEM",
                   help="instead: matrix-free against the assembled operator per camera (products, assembly, "
                        "cache) and per FISTA run (opencl, assembled, auto with an empty and a full cache) for "
                        "problems small, issue40 (the issue's 40³ set-up), medium or scaledN; the report also "
                        "goes to out/bench_assembled/bench_assembled.json")
    b.add_argument("--old-csr", action="store_true",
                   help="with --assembled: also time the old float64 to_sparse assembly (small only; minutes)")
    b.set_defaults(func=cmd_bench)

    r = sub.add_parser("reconstruct", help="reconstruct the emission volume from camera images",
                       description="FISTA reconstruction with camera gains (paper §V).")
    r.add_argument("scene")
    r.add_argument("--images", type=Path, help="folder with <camera>.exr|.tif|.png for each camera "
                                               "(over [camera.measurement].image)")
    r.add_argument("--out", default="out/reconstruct", help="output folder (default: out/reconstruct)")
    r.add_argument("--iterations", type=int, help="total iterations (default: [reconstruction].iterations)")
    r.add_argument("--resume", action="store_true", help=f"continue from OUT/{CHECKPOINT}")
    r.add_argument("--backend", choices=BACKENDS, default="auto",
                   help="auto (default: per camera matrix-free or assembled, whichever the memory and time "
                        "estimates favour; report.json says which and why), opencl (matrix-free), assembled "
                        "(float32 matrices built in seconds, cached on disk), numpy (float64 reference) or "
                        "csr (float64 scipy matrices from the reference)")
    r.add_argument("--device", default=None, help=DEVICE_HELP)
    r.add_argument("--absolute", action="store_true",
                   help="read [reconstruction] beta, l1 and delta as absolute values of the cost; by default "
                        "beta and l1 are in units of the data curvature median(D), unit-free "
                        "(beta = 1e-3 is a regulariser bound of 3.6%% of it), and delta in units of the "
                        "volume's level")
    r.add_argument("--allow-negative", action="store_true",
                   help="no effect, kept for old command lines: negative pixel values (read noise) "
                        "are always accepted and counted in report.json")
    r.add_argument("--checkpoint-every", type=int, default=5, metavar="N",
                   help="write the checkpoint every N iterations, at most every 5 s, and at the end "
                        "(default 5)")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=cmd_reconstruct)

    q = sub.add_parser("reconstruct-sequence", help="reconstruct every frame of the scene's [sequence] on Dask",
                       description="Each frame one task on a Dask cluster (a local one by default); gains and "
                                   "noise models held for the sequence; one set of files per frame and "
                                   "sequence.json in OUT; a second run does only the frames not done.")
    q.add_argument("scene")
    q.add_argument("--frames", metavar="A:B[:S]", help="frames A to B included, step S (default: [sequence] "
                                                       "first, last, step)")
    q.add_argument("--out", required=True, help="output folder")
    where = q.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler (tcp://host:8786); "
                                                              "default: a local cluster on this machine")
    where.add_argument("--workers", type=positive_int, metavar="N",
                       help="worker processes of the local cluster (default 1: on a CPU, PoCL already runs "
                            "each frame on every core; the cores are shared between N workers); capped, with a "
                            "note, at the frames to do, the cores and the workers whose memory fits")
    q.add_argument("--warm-start", action="store_true",
                   help="start each frame from the previous frame's result (the frames then run one after "
                        "another: no parallelism)")
    q.add_argument("--strict", action="store_true", help="a frame missing for a camera is an error (default: "
                                                         "skipped and reported)")
    q.add_argument("--iterations", type=int, help="iterations per frame (default: [reconstruction].iterations)")
    q.add_argument("--backend", choices=BACKENDS, default="opencl")
    q.add_argument("--device", default=None, help=DEVICE_HELP)
    q.add_argument("--quiet", action="store_true", help="no progress lines (warnings and errors are printed)")
    q.set_defaults(func=cmd_reconstruct_sequence)

    d = sub.add_parser("demo", help="trace the bundled three-camera scene's phantom with the independent "
                                    "tracer, record it with gains and noise, reconstruct it with the defaults, "
                                    "and print the quality against the phantom")
    d.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    d.add_argument("--iterations", type=int, default=None)
    d.add_argument("--photons", type=float, default=5000.0,
                   help="photons at each camera's brightest pixel (Poisson noise; default 5000)")
    d.add_argument("--backend", choices=BACKENDS, default="auto")
    d.add_argument("--device", default=None, help=DEVICE_HELP)
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)
    cli_calibrate.add_parser(sub)
    cli_microlens.add_parser(sub)
    cli_design.add_parser(sub)
    cli_devices.add_parser(sub)
    return p


#: where an internal error should be reported (printed with it)
REPORT_TO = "the Flame Tomography issue tracker"
#: set to 1 to see the traceback of an internal error
DEBUG_ENV = "FLAME_TOMO_DEBUG"
#: exit status of an internal error (a bug), beside 0 (done), 2 (bad input) and 130 (Ctrl-C)
EXIT_INTERNAL = 3


def _error(text) -> int:
    print(f"error: {text}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    """Exit status: 0 done; 2 bad input (one line ``error: ...`` naming the key or file),
    also from argparse; 130 Ctrl-C (``cancelled``); 3 an internal error (a bug: one line
    asking to report it; the traceback with ``FLAME_TOMO_DEBUG=1``)."""
    parser = build_parser()
    args = parser.parse_args(cli_design.route(list(sys.argv[1:] if argv is None else argv), parser))
    try:
        if getattr(args, "device", None) is not None:    # a named device that does not work: said first
            working_device(args.device)
        return args.func(args)
    except (SceneError, FileFormatError, OpenCLUnavailable, MeasurementError) as e:
        return _error(e)
    except KeyboardInterrupt:
        print("cancelled", file=sys.stderr)
        return 130
    except MemoryError:
        return _error("not enough memory for this problem; use fewer voxels, fewer angular cells "
                      "(model.angular_samples) or a smaller detector")
    except OSError as e:                        # a path the user gave: unwritable, full, missing
        where = f"{e.filename}: " if e.filename else ""
        return _error(f"{where}{e.strerror or e}")
    except Exception as e:
        if _opencl_out_of_memory(e):
            return _error(f"the OpenCL device ran out of memory ({e}); use fewer angular cells, a "
                          f"coarser model.array_pitch, a smaller detector or volume")
        if os.environ.get(DEBUG_ENV) == "1":
            traceback.print_exc()
        message = " ".join(str(e).split())
        print(f"internal error: {type(e).__name__}: {message}; please report it at {REPORT_TO} with the "
              f"command you ran{'' if os.environ.get(DEBUG_ENV) == '1' else f' ({DEBUG_ENV}=1 shows the traceback)'}",
              file=sys.stderr)
        return EXIT_INTERNAL


def _opencl_out_of_memory(e: Exception) -> bool:
    """An OpenCL allocation failure (resource limits, not a bug)."""
    if type(e).__module__.split(".")[0] != "pyopencl":
        return False
    text = str(e).upper()
    return any(k in text for k in ("MEM_OBJECT_ALLOCATION_FAILURE", "OUT_OF_RESOURCES", "OUT_OF_HOST_MEMORY",
                                   "INVALID_BUFFER_SIZE"))


if __name__ == "__main__":
    raise SystemExit(main())
