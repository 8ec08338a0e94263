"""``flame-tomography bench``: timings, not tests; one sub-command per benchmark (the work is in
``flame_tomography.experiments``, imported only when a benchmark runs).

    flame-tomography bench [products] [--problem small|medium|paper|authors] [--no-csr] [--numpy-reference]
    flame-tomography bench build [--problem ...]
    flame-tomography bench reconstruction [--no-csr]
    flame-tomography bench sequence
    flame-tomography bench scaling N [N ...]
    flame-tomography bench assembled PROBLEM [PROBLEM ...] [--old-csr]
    flame-tomography bench roofline [--problem three40] [--cameras NAME ...]

Every one takes ``--json FILE`` (the report, checked to be writable before the work);
``bench`` without a sub-command is ``bench products``.
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from ..files.io import atomic_write
from .args import DEVICE_HELP, with_default_subcommand

#: the benchmark a command line without a sub-command runs
DEFAULT = "products"
PROBLEMS = ("small", "medium", "paper", "authors")


def _any_problem(text: str) -> str:
    """A set-up ``experiments.bench.assembled_problem`` knows: one of PROBLEMS, three40 or scaledN."""
    if text in PROBLEMS + ("three40",) or re.fullmatch(r"scaled[1-9][0-9]*", text):
        return text
    raise argparse.ArgumentTypeError(f"unknown problem {text!r}: small, medium, paper, authors, three40 "
                                     "or scaledN (N³ voxels)")


def route(argv: list[str], parser) -> list[str]:
    """``bench [--problem ...]`` (or nothing after ``bench``) as ``bench products ...``."""
    return with_default_subcommand(argv, parser, "bench", DEFAULT, bare=True)


def _bench_parser(bsub, name: str, help: str, device: bool = True):
    """A ``bench`` sub-command with ``--json`` and, where it runs on one, ``--device``."""
    p = bsub.add_parser(name, help=help)
    if device:
        p.add_argument("--device", default=None, help=DEVICE_HELP)
    p.add_argument("--json", help="also write the report here")
    return p


def add_parser(sub):
    b = sub.add_parser("bench", help="time forward/adjoint against the CSR matrix (not a test)",
                       description="Timings, not tests; `bench [--problem P]` is `bench products`.")
    bsub = b.add_subparsers(dest="bench", required=True)
    p = _bench_parser(bsub, "products", "forward+adjoint of every camera, matrix-free against the CSR matrix "
                                        "(the default)")
    p.add_argument("--problem", choices=PROBLEMS, default="small",
                   help="three-camera set-ups (small 32³, medium 64³, paper 100³) or the authors' timing set-up")
    p.add_argument("--no-csr", action="store_true", help="skip the CSR baseline")
    p.add_argument("--numpy-reference", action="store_true", help="also time the float64 numpy reference")
    p.set_defaults(func=cmd_bench_products)
    m = _bench_parser(bsub, "build", "build every camera's model of --problem and hold them all; time per "
                                     "camera and step, peak host memory (RSS, traced Python allocations) and "
                                     "device bytes")
    m.add_argument("--problem", choices=PROBLEMS, default="small", help="the set-up (as bench products)")
    m.set_defaults(func=cmd_bench_build)
    r = _bench_parser(bsub, "reconstruction", "the time from images on disk to recon.vdb (reading, set-up, "
                      "support, iterations, writing) for the small three-camera problem, then the time per "
                      "FISTA iteration, matrix-free against CSR (small and the authors' three 256² single-lens "
                      "set-up); the report also goes to out/bench_reconstruction/bench_reconstruction.json")
    r.add_argument("--no-csr", action="store_true", help="skip the CSR baseline")
    r.set_defaults(func=cmd_bench_reconstruction)
    q = _bench_parser(bsub, "sequence", "frames per hour of reconstruct-sequence on a local Dask cluster of 1 "
                      "and 2 workers against a plain loop (overhead per task, scaling, worker memory; "
                      "out/bench_sequence)", device=False)
    q.set_defaults(func=cmd_bench_sequence)
    s = _bench_parser(bsub, "scaling", "CSR/matrix-free ratios for the set-up at N³ voxels (plot in "
                                       "out/bench_scaling)")
    s.add_argument("sizes", type=int, nargs="+", metavar="N")
    s.set_defaults(func=cmd_bench_scaling)
    a = _bench_parser(bsub, "assembled", "matrix-free against the assembled operator per camera (products, "
                      "assembly, cache) and per FISTA run (opencl, assembled, auto with an empty and a full "
                      "cache); the report also goes to out/bench_assembled/bench_assembled.json")
    a.add_argument("problems", nargs="+", metavar="PROBLEM",
                   help="small, three40 (a 512² plenoptic camera and two 128² single-lens cameras at ±30° "
                        "around a 40³ grid), medium or scaledN")
    a.add_argument("--old-csr", action="store_true",
                   help="also time the old float64 to_sparse assembly (small only; minutes)")
    a.set_defaults(func=cmd_bench_assembled)
    f = _bench_parser(bsub, "roofline", "each camera's forward and adjoint on a profiling queue (best of "
                      "three runs): per kernel its time, the bytes and flops it must move and do, and its "
                      "roofline floor (this CPU's measured limits on a CPU device, an H100 SXM's datasheet limits on "
                      "any other; the H100's beside every row); per product wall time against its floor")
    f.add_argument("--problem", type=_any_problem, default="three40",
                   help="small, medium, paper, authors, three40 or scaledN (default three40)")
    f.add_argument("--cameras", nargs="+", metavar="NAME", help="camera names (default: all)")
    f.set_defaults(func=cmd_bench_roofline)


def _report(args, run) -> int:
    """Check ``--json`` before the work (a folder or an unwritable place is said first), run the
    benchmark, print its table and write the report."""
    from ..files.output_set import check_output_file
    if args.json:
        check_output_file(args.json)
    report = run()
    print(report["table"])
    if args.json:
        atomic_write(Path(args.json), lambda tmp: tmp.write_text(json.dumps(report, indent=2)))
        print(f"json: {args.json}")
    return 0


def cmd_bench_products(args) -> int:
    from ...experiments import bench
    return _report(args, lambda: bench.run_bench(args.problem, device=args.device, csr=not args.no_csr,
                                                 numpy_reference=args.numpy_reference))


def cmd_bench_build(args) -> int:
    from ...experiments import bench
    return _report(args, lambda: bench.build_only(args.problem, device=args.device))


def cmd_bench_reconstruction(args) -> int:
    from ...experiments import bench
    return _report(args, lambda: bench.reconstruction_bench(csr=not args.no_csr, device=args.device))


def cmd_bench_sequence(args) -> int:
    from ...experiments.bench_sequence import sequence_bench
    return _report(args, sequence_bench)


def cmd_bench_scaling(args) -> int:
    from ...experiments import bench
    return _report(args, lambda: bench.scaling_series(tuple(args.sizes), device=args.device))


def cmd_bench_assembled(args) -> int:
    from ...experiments import bench
    return _report(args, lambda: bench.bench_assembled(tuple(args.problems), device=args.device,
                                                       old_csr=args.old_csr))


def cmd_bench_roofline(args) -> int:
    from ...experiments import roofline
    return _report(args, lambda: roofline.roofline(args.problem, cameras=args.cameras, device=args.device))
