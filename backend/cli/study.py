"""``flame-tomography study``: the paper's experiments and the project's own, one sub-command
each (the work is in ``flame_tomography.experiments``, imported only when a study runs).

    flame-tomography study angular SCENE [--camera NAME] [--sizes K ...] [--reference K]
    flame-tomography study reconstruction [--quick]
    flame-tomography study design [--quick]
    flame-tomography study quality [--phantoms ...] [--variants ...] [--data ...] [--setup three40|small]
"""
from __future__ import annotations

from pathlib import Path

from ..scene.scene import Scene
from ..solver import BACKENDS
from .args import DEVICE_HELP, positive_int


def _study_parser(stsub, name: str, help: str, backend: bool = True):
    """A ``study`` sub-command with the options every study has: ``--out`` (default
    out/study_<name>), ``--device`` and, where it reconstructs, ``--backend``."""
    p = stsub.add_parser(name, help=help)
    p.add_argument("--out", default=f"out/study_{name}")
    if backend:
        p.add_argument("--backend", choices=BACKENDS, default="auto")
    p.add_argument("--device", default=None, help=DEVICE_HELP)
    return p


def add_parser(sub):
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
    sd = _study_parser(stsub, "design", "predicted resolution against reconstructions of a small "
                                        "blob on a background flame (tracer images)")
    sd.add_argument("--quick", action="store_true", help="a 20³ version with small detectors (the slow test's)")
    sd.set_defaults(func=cmd_study_design)
    _add_quality(stsub)


def _add_quality(stsub):
    sq = _study_parser(stsub, "quality", "what caps the quality on tracer data; variants of the "
                                         "defaults (known gains, iterations, β, support, potential, subsets)",
                       backend=False)
    sq.add_argument("--phantoms", nargs="+", choices=("plume", "torch"), default=["plume"])
    sq.add_argument("--variants", nargs="+", default=["defaults"],
                    help="variants of the default settings (experiments/quality_study.py VARIANTS: defaults, "
                         "'known gains', 'iterations 400', beta×0.1, beta×0.3, beta×3, 'support none', "
                         "'unit weights', huber, 'huber beta×3', 'subsets 4'; or key=value words: any "
                         "[reconstruction] key, beta=×K (K times the default β), gains=true, weights=unit, "
                         "and the diagnostics images=model40|model80 [cameras=N], exact=CAMERA[,CAMERA] (those "
                         "cameras' images the model's of the truth on the grid), oversample=N "
                         "(model.rotation_oversample), read=F and photons=N|inf (the images recorded afresh with "
                         "that noise); default: defaults)")
    sq.add_argument("--data", nargs="+", choices=("tracer", "cycles"), default=["tracer"],
                    help="who makes the images: the Monte Carlo tracer (plenoptic + two single-lens cameras, "
                         "default) and/or Cycles (three single-lens cameras; needs bpy)")
    sq.add_argument("--setup", choices=("three40", "small"), default="three40",
                    help="three40: a 400² plenoptic camera head-on and two 160² single-lens cameras around a "
                         "40³ grid (default); small: the test suite's 24³ version of it")
    sq.add_argument("--every", type=positive_int, default=50,
                    help="print the cost and the iterate's Dice and correlation every N iterations (default 50)")
    sq.add_argument("--cache", default=None, help="folder of the traced images (default: beside --out)")
    sq.set_defaults(func=cmd_study_quality)


def cmd_study_angular(args) -> int:
    from ...experiments.studies import angular_study
    result = angular_study(Scene.load(args.scene), args.camera, out_dir=Path(args.out),
                           sizes=args.sizes, reference_size=args.reference, device=args.device)
    print(result["table"])
    print(f"results: {Path(args.out) / 'angular_study.json'}, plot: {Path(args.out) / 'angular_study.png'}")
    return 0


def cmd_study_design(args) -> int:
    from ...experiments.design_study import design_study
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
