"""``flame-tomography design``: evaluate and compare camera set-ups before the experiment
(docs/design.md).

    flame-tomography design SCENE [SCENE ...] [--out DIR] [--points N] [--blur-pixels N]
                            [--photons P] [--no-tradeoff] [--backend ...] [--device ...]

(the same as ``design compare ...``).  Prints one table with a column per set-up and writes
``DIR/design.json``, ``DIR/design.png`` (resolution maps through the volume's centre, one
colour scale), ``DIR/design_tradeoff.png`` (FWHM against the noise figure as β varies, at the
volume's centre; ``--no-tradeoff``: not) and ``DIR/design_<scene>.npz`` (+ ``.vdb`` where the
openvdb module is) of the coverage and resolution volumes, as one set (backend/files/output_set.py: DIR checked, locked
and probed before any work; an older run's design_<scene> files are replaced with it).  A
camera that sees none of the volume is warned about (stderr and design.json); ``--points``
beyond the grid is refused before the work.  ``design`` is a group of sub-commands: a first
word that is not one of them (``compare``, ...) is a scene of ``compare``.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from .args import positive_int, positive_number, with_default_subcommand

#: the design sub-command a command line without one runs
DEFAULT = "compare"


def _cube(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a cube number (1, 8, 27, 64, ...)") from None
    k = round(n ** (1 / 3)) if n > 0 else 0
    if n < 1 or k ** 3 != n:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a cube number (1, 8, 27, 64, ...): a k×k×k grid")
    return n


def add_parser(sub):
    """The ``design`` group and its ``compare`` sub-command; returns the group's sub-parsers
    (``design optimize`` is added to them)."""
    d = sub.add_parser("design", help="coverage and predicted 3-D resolution of camera set-ups, side by side",
                       description="Evaluate camera set-ups before the experiment: `design SCENE [SCENE ...]` "
                                   "(= `design compare ...`).")
    dsub = d.add_subparsers(dest="design", required=True)
    c = dsub.add_parser("compare", help="one table with a column per set-up, JSON, PNG of resolution maps",
                        description="Coverage (cameras that see each voxel, viewing angles, depth of field) and "
                                    "the predicted resolution (local impulse response of the regularized "
                                    "reconstruction at sample points, with reconstruct's weights and β) of each "
                                    "scene, and its resolution-noise trade-off as β varies; writes design.json, "
                                    "design.png, design_tradeoff.png and design_<scene>.npz to --out.")
    c.add_argument("scenes", nargs="+", metavar="SCENE")
    c.add_argument("--out", type=Path, default=Path("out/design"), help="folder of the results (default out/design)")
    c.add_argument("--points", type=_cube, default=27, help="sample points, a k×k×k grid at (i+1)/(k+1) of each "
                                                            "axis (default 27: 1/4, 1/2, 3/4)")
    c.add_argument("--blur-pixels", type=positive_number, default=2.0, help="in focus: defocus blur under this many "
                                                                        "pixels (default 2)")
    c.add_argument("--photons", type=positive_number, default=None,
                   help="photons at each camera's brightest pixel of the background flame (default: the scene's "
                        "photons_per_unit, else 5000)")
    c.add_argument("--no-tradeoff", dest="tradeoff", action="store_false",
                   help="skip the resolution-noise trade-off (FWHM against noise for β/10 to 10β at the volume's "
                        "centre, design_tradeoff.png: 8 to 10 more solves per set-up)")
    c.add_argument("--backend", choices=("auto", "opencl", "assembled", "numpy", "csr"), default="auto",
                   help="the operators' back-end (default auto, as reconstruct)")
    c.add_argument("--device", default=None, help="OpenCL device")
    c.set_defaults(func=cmd_compare)
    _add_optimize(dsub)
    return dsub


def _add_optimize(dsub):
    from ..design.placement import METRICS, SURFACES
    o = dsub.add_parser("optimize", help="move some cameras to where the predicted depth resolution is best",
                        description="Move the --move cameras on a ring (azimuth about the vertical through the "
                                    "volume's centre) or a sphere cap (azimuth and elevation), distance kept and "
                                    "aimed at the centre, to minimize a predicted width (a cheap Fourier estimate "
                                    "of the local impulse response; the best few confirmed by the full prediction). "
                                    "Writes DIR/<scene>_optimized.toml and DIR/optimize_trace.json.")
    o.add_argument("scene", metavar="SCENE")
    o.add_argument("--move", required=True, help="the cameras to move, comma-separated (e.g. left,right)")
    o.add_argument("--on", default="ring", help=f"where they move: {' or '.join(SURFACES)} (default ring)")
    o.add_argument("--min-separation", type=float, default=10.0,
                   help="smallest angle between a moved camera's viewing direction and any other's, degrees "
                        "(default 10)")
    o.add_argument("--budget", type=positive_int, default=40, help="cheap evaluations of the search (default 40)")
    o.add_argument("--metric", default="worst_depth", help="what to minimize: " + "; ".join(
        f"{k}: {v}" for k, v in METRICS.items()) + " (default worst_depth)")
    o.add_argument("--points", type=_cube, default=27, help="sample points, a k×k×k grid (default 27)")
    o.add_argument("--confirm", type=int, default=2,
                   help="best distinct candidates the full prediction confirms, besides the start (default 2)")
    o.add_argument("--out", type=Path, default=Path("out/optimize"), help="folder of the results "
                                                                          "(default out/optimize)")
    o.add_argument("--backend", choices=("auto", "opencl", "assembled", "numpy", "csr"), default="auto",
                   help="the full prediction's back-end (default auto)")
    o.add_argument("--device", default=None, help="OpenCL device")
    o.set_defaults(func=cmd_optimize)


def route(argv: list[str], parser) -> list[str]:
    """``design A.toml ...`` as ``design compare A.toml ...`` (the first word after ``design``
    not one of its sub-commands nor a help flag)."""
    return with_default_subcommand(argv, parser, "design", DEFAULT)


def _names(paths) -> list[str]:
    """A column name per scene: its file's stem (numbered where two share one)."""
    stems = [Path(p).stem for p in paths]
    out = []
    for i, s in enumerate(stems):
        out.append(s if stems.count(s) == 1 else f"{s}#{stems[:i + 1].count(s)}")
    return out


ROWS = (("cameras", "cameras", "{:d}"),
        ("seen_by_1", "seen by >= 1 (%)", "pct"), ("seen_by_2", "seen by >= 2 (%)", "pct"),
        ("seen_by_3", "seen by >= 3 (%)", "pct"),
        ("fwhm_x_median_mm", "FWHM x median (mm)", "{:.2f}"), ("fwhm_x_worst_mm", "FWHM x worst (mm)", "{:.2f}"),
        ("fwhm_y_median_mm", "FWHM y median (mm)", "{:.2f}"), ("fwhm_y_worst_mm", "FWHM y worst (mm)", "{:.2f}"),
        ("fwhm_z_median_mm", "FWHM z median (mm)", "{:.2f}"), ("fwhm_z_worst_mm", "FWHM z worst (mm)", "{:.2f}"),
        ("fwhm_depth_median_mm", "depth FWHM median (mm)", "{:.2f}"),
        ("fwhm_depth_worst_mm", "depth FWHM worst (mm)", "{:.2f}"),
        ("noise_median", "noise median (% of flame)", "pct2"), ("noise_worst", "noise worst (% of flame)", "pct2"),
        ("seconds_per_iteration", "time per iteration (s)", "{:.3f}"),
        ("evaluation_s", "evaluation time (s)", "{:.1f}"),
        ("tradeoff_s", "of which trade-off (s)", "{:.1f}"))


def _cell(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if fmt == "pct":
        return f"{100 * value:.1f}"
    if fmt == "pct2":
        return f"{100 * value:.2f}"
    return fmt.format(value)


def table(columns: dict[str, dict]) -> str:
    """The comparison table: a row per figure, a column per set-up."""
    head = ["", *columns]
    rows = [[label, *(_cell(col.get(key), fmt) for col in columns.values())] for key, label, fmt in ROWS]
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    lines = ["  ".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(head, widths)))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
              for r in rows]
    return "\n".join(lines)


MAPS = ("fwhm_x", "fwhm_y", "fwhm_z", "fwhm_depth")


def figure(results: dict):
    """Per set-up (a row): the FWHM maps on the x–z slice through the volume's centre (one
    colour scale for all), the sample points, and the cameras that see each voxel."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    top = max(float(np.nanmax(v[m])) for _, (ev, vols) in results.items() for m in MAPS for v in [vols])
    fig, axes = plt.subplots(len(results), len(MAPS) + 1, figsize=(3.0 * (len(MAPS) + 1), 2.9 * len(results)),
                             squeeze=False, layout="constrained")
    fig.suptitle("predicted FWHM on the x–z slice through the volume's centre (one colour scale)", fontsize=9)
    for row, (name, (ev, vols)) in zip(axes, results.items()):
        vol = ev.scene.volume
        gx, _, gz = vol.axes
        extent = (gz.lo, gz.hi, gx.lo, gx.hi)
        j = vol.shape[1] // 2
        for ax, m in zip(row, MAPS):
            im = ax.imshow(vols[m][:, j, :], origin="lower", extent=extent, vmin=0, vmax=top, cmap="viridis",
                           aspect="auto")
            ax.set_title(f"{m} (mm)", fontsize=8)
            ax.set_xlabel("z (mm)", fontsize=7)
            ax.set_ylabel(f"{name}\nx (mm)" if m == MAPS[0] else "x (mm)", fontsize=7)
            ax.tick_params(labelsize=6)
        fig.colorbar(im, ax=list(row[:len(MAPS)]), fraction=0.02, pad=0.01)
        ax = row[-1]
        n_cam = len(ev.scene.cameras)
        im2 = ax.imshow(vols["coverage"][:, j, :], origin="lower", extent=extent, vmin=0, vmax=max(n_cam, 1),
                        cmap="magma", aspect="auto")
        ax.set_title("cameras that see the voxel", fontsize=8)
        ax.tick_params(labelsize=6)
        fig.colorbar(im2, ax=ax, fraction=0.05, pad=0.02)
    return fig


TRADEOFF_AXES = (("x", "FWHM x"), ("y", "FWHM y"), ("z", "FWHM z"),
                 ("depth", "depth FWHM (widest along a camera's axis)"))


def tradeoff_figure(trades: dict):
    """One panel per axis (x, y, z, the depth), a line per set-up: its FWHM at the volume's
    centre against its noise figure as β goes from β/10 to 10β, the scene's β starred: a
    set-up lower and further left resolves finer at less noise."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, axes = plt.subplots(1, len(TRADEOFF_AXES), figsize=(3.2 * len(TRADEOFF_AXES), 3.3), squeeze=False,
                             layout="constrained")
    lo, hi = min(min(t.factors) for t in trades.values()), max(max(t.factors) for t in trades.values())
    fig.suptitle(f"predicted FWHM at the volume's centre against noise, β × {lo:g} to × {hi:g} "
                 f"(★ the scene's β; small β: left, sharper and noisier)", fontsize=9)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (key, label) in zip(axes[0], TRADEOFF_AXES):
        drawn = []
        for n, (name, t) in enumerate(trades.items()):
            w = t.depth if key == "depth" else t.fwhm[:, "xyz".index(key)]
            noise = 100 * np.asarray(t.noise_relative)
            ok = np.isfinite(w) & np.isfinite(noise) & (noise > 0) & (w > 0)
            if not ok.any():
                continue
            c = colours[n % len(colours)]
            ax.plot(noise[ok], w[ok], "o-", color=c, ms=3, lw=1, label=name)
            here = ok & (np.asarray(t.factors) == 1.0)
            ax.plot(noise[here], w[here], "*", color=c, ms=11, mec="k", mew=0.5)
            drawn += list(w[ok])
        ax.set_xscale("log")
        if drawn and max(drawn) > 5 * min(drawn):    # a plenoptic camera's depth beside the others'
            ax.set_yscale("log")
        elif drawn:
            ax.set_ylim(0, 1.1 * max(drawn))         # from 0: a few % apart looks a few % apart
        ax.set_xlabel("noise (% of the flame)", fontsize=7)
        ax.set_ylabel(f"{label} (mm)", fontsize=7)
        ax.set_title(label, fontsize=8)
        ax.tick_params(labelsize=6)
        ax.grid(True, which="both", lw=0.3, alpha=0.5)
    axes[0][0].legend(fontsize=7)
    return fig


#: the files of a design comparison's set: an older run's design_<scene>.npz/.vdb belong to
#: it too, so a run with other scenes leaves no stale volume beside a design.json that does
#: not list it (output_set: wildcard family names); a run with --no-tradeoff removes an
#: older design_tradeoff.png with the rest of the old set
DESIGN_FILES = ("design.json", "design.png", "design_tradeoff.png", "design_*.npz", "design_*.vdb")
#: the files of a placement search's set (the scene's name completes the first)
OPTIMIZE_FILES = ("optimize_trace.json",)


def _warn(lines) -> None:
    import sys
    for w in lines:
        print(f"warning: {w}", file=sys.stderr, flush=True)


def cmd_compare(args) -> int:
    from ..design import resolution as design
    from ..files.io import write_json, write_vdb_grids
    from ..files.output_set import open_outputs
    from ..progress import Progress
    from ..scene.scene import Scene
    from .messages import warnings_to_stderr
    warnings_to_stderr()
    scenes = [Scene.load(p) for p in args.scenes]          # every file checked before any work
    for p, sc in zip(args.scenes, scenes):
        try:
            design.check_design_scene(sc)
            design.check_points(sc.volume, args.points)
        except design.SceneError as e:
            raise design.SceneError(f"{p}: {e}") from None
    names = _names(args.scenes)
    # coverage is cheap: a camera (or a set-up) that sees nothing is told before the work
    covs, notes = {}, {}
    for name, sc in zip(names, scenes):
        covs[name] = design.coverage(sc, args.blur_pixels)
        notes[name] = design.coverage_warnings(covs[name])
        _warn(f"{name}: {w}" for w in notes[name])
    if all(c.fractions[1] == 0 for c in covs.values()):
        raise design.SceneError("no camera of any set-up sees the volume: aim the cameras at it (look_at), or check "
                                "the [[window]]s they look through")
    outset = open_outputs(args.out, DESIGN_FILES)            # a folder, writable, locked: before the work
    out = outset.target
    try:
        results: dict[str, tuple] = {}
        columns: dict[str, dict[str, Any]] = {}
        report: dict[str, dict[str, Any]] = {}
        for name, path, sc in zip(names, args.scenes, scenes):
            cov = covs[name]
            if cov.fractions[1] == 0:                         # nothing to predict: coverage only
                columns[name] = {"cameras": len(sc.cameras), "camera_names": sc.camera_names,
                                 "seen_by_1": 0.0, "seen_by_2": 0.0, "seen_by_3": 0.0}
                report[name] = {"scene": str(path), "summary": columns[name], "coverage": cov.summary(),
                                "points": [], "warnings": notes[name]}
                vols = {"coverage": cov.count.astype("float32"), "max_angle": cov.max_angle_deg.astype("float32")}
            else:
                prog = Progress(3 * args.points, f"design {name}", enabled=True)  # at most: n footprints, 2n solves
                try:
                    ev = design.evaluate(sc, args.points, args.blur_pixels, photons=args.photons, progress=prog,
                                         backend=args.backend, device=args.device, coverage_of=cov,
                                         tradeoff_factors=design.TRADEOFF_FACTORS if args.tradeoff else None)
                finally:
                    prog.close()
                vols = ev.volumes()
                results[name] = (ev, vols)
                col = ev.summary()
                col["evaluation_s"] = ev.timings["total_s"]
                col["tradeoff_s"] = ev.timings["tradeoff_s"] if ev.tradeoff is not None else None
                columns[name] = col
                report[name] = _setup_report(path, col, cov, ev, notes[name])
            outset.write(f"design_{name}.npz", lambda p, v=vols: _save_npz(p, v))
            vol = sc.volume
            if write_vdb_grids(outset.path(f"design_{name}.vdb"), vols, vol.voxel_size, vol.center):
                outset.add(f"design_{name}.vdb")
        print(table(columns))
        outset.write("design.json", lambda p: write_json(p, {
            "settings": {"points": args.points, "blur_pixels": args.blur_pixels, "photons": args.photons,
                         "backend": args.backend, "tradeoff_factors": list(design.TRADEOFF_FACTORS)
                         if args.tradeoff else None}, "setups": report}))
        _write_figures(outset, results)
        outset.commit()                         # the new set replaces the old one as a whole
    finally:
        outset.close()
    extra = f", trade-off: {out / 'design_tradeoff.png'}" if args.tradeoff and results else ""
    print(f"results: {out / 'design.json'}, maps: {out / 'design.png'}{extra}, volumes: {out}/design_<scene>.npz")
    return 0


def _setup_report(path, col: dict, cov, ev, notes: list) -> dict:
    """design.json's entry of an evaluated set-up: its summary, coverage, every point's widths
    and noise, the solves, and the trade-off."""
    r = ev.resolution
    out = {"scene": str(path), "summary": col, "coverage": cov.summary(),
           "points": [{"voxel": [int(v) for v in r.points[i]], "mm": [float(v) for v in r.points_mm[i]],
                       "fwhm_mm": _floats(r.fwhm[i]), "equivalent_mm": _floats(r.equivalent[i]),
                       "cut": [bool(v) for v in r.cut[i]],
                       "fwhm_camera_mm": {c: _float(v[i]) for c, v in r.fwhm_camera.items()},
                       "noise_relative": _float(r.noise_relative[i])} for i in range(len(r.points))],
           "cg": r.cg, "groups": r.groups, "products": r.products,
           "photons_per_unit": ev.photons_per_unit, "warnings": notes}
    if ev.tradeoff is not None:
        out["tradeoff"] = ev.tradeoff.summary()
    return out


def _write_figures(outset, results: dict):
    """design.png (the maps) and, where a set-up has one, design_tradeoff.png."""
    import matplotlib.pyplot as plt

    from ..files.io import write_figure
    fig = figure(results)
    outset.write("design.png", lambda p: write_figure(p, fig))
    plt.close(fig)
    trades = {n: ev.tradeoff for n, (ev, _) in results.items() if ev.tradeoff is not None}
    if trades:
        fig = tradeoff_figure(trades)
        outset.write("design_tradeoff.png", lambda p: write_figure(p, fig))
        plt.close(fig)


def _save_npz(tmp: Path, vols: dict):
    import numpy as np
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **vols)


def _float(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _floats(vs):
    return [_float(v) for v in vs]


def _relocated(data, base: Path, out: Path):
    """``data`` (a scene dict) with every relative name of an existing file made relative to
    ``out`` instead of ``base`` (the written scene lives in another folder)."""
    import os
    if isinstance(data, dict):
        return {k: _relocated(v, base, out) for k, v in data.items()}
    if isinstance(data, list):
        return [_relocated(v, base, out) for v in data]
    if isinstance(data, str) and data and not Path(data).is_absolute() and (base / data).exists() \
            and base.resolve() != out.resolve():
        return os.path.relpath((base / data).resolve(), out.resolve())
    return data


def cmd_optimize(args) -> int:
    from ..design.placement import PlacementError, check_request, optimize
    from ..files.io import write_json
    from ..files.output_set import open_outputs
    from ..progress import Progress
    from ..scene.scene import Scene, dumps_toml
    from .messages import warnings_to_stderr
    warnings_to_stderr()
    scene = Scene.load(args.scene)
    check_request(scene, args.move, args.on, args.budget, args.metric, args.min_separation,
                  args.points)                                      # before any work
    if args.confirm < 0:
        raise PlacementError(f"--confirm {args.confirm}: expected an integer >= 0")
    toml_name = f"{Path(args.scene).stem}_optimized.toml"
    if (args.out / toml_name).resolve() == Path(args.scene).resolve():
        raise PlacementError(f"--out {args.out}: the result would overwrite the input {args.scene}; choose another "
                             f"folder")
    outset = open_outputs(args.out, (toml_name, *OPTIMIZE_FILES))   # a folder, writable, locked: before the work
    target = outset.final_path(toml_name)
    try:
        prog = Progress(args.budget + args.confirm + 1, "optimize", enabled=True)
        try:
            found = optimize(scene, args.move, on=args.on, min_separation=args.min_separation, budget=args.budget,
                             metric=args.metric, points=args.points, confirm=args.confirm, backend=args.backend,
                             device=args.device, progress=prog)
        finally:
            prog.close()
        data = _relocated(found.scene.to_dict(), scene.base_dir, args.out)
        outset.write(toml_name, lambda p: p.write_text(dumps_toml(data)))
        outset.write("optimize_trace.json", lambda p: write_json(p, {
            "scene": str(args.scene), "move": args.move, "on": args.on, "min_separation_deg": args.min_separation,
            "budget": args.budget, "points": args.points, **found.report()}))
        outset.commit()
    finally:
        outset.close()

    def show(e):
        if e is None:
            return "-"
        conf = e.get("confirmed")
        return f"{e['approximate']:.2f} mm approximate" + (f", {conf:.2f} mm confirmed" if conf is not None else "")
    for label, e in (("start", found.start), ("best", found.best)):
        where = ", ".join(f"{n} azimuth {a[0]:.1f}° elevation {a[1]:.1f}°" for n, a in (e or {}).get("angles",
                                                                                                   {}).items())
        print(f"{label}: {args.metric} {show(e)} ({where})")
    t = found.timings
    print(f"{t['evaluations']} evaluations ({t['refused']} candidates refused by the constraints) in "
          f"{t['search_s']:.1f} s, confirmation {t['confirm_s']:.1f} s")
    print(f"scene: {target}, trace: {args.out / 'optimize_trace.json'}")
    return 0
