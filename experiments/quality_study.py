"""What caps the reconstruction's quality on independent data (``flame-tomography study quality``).

The three-camera set-up at 40³ (``recorded.THREE_CAMERA_40``: a 400² plenoptic camera head-on, 160² single-lens
cameras at −30° and +35°, tracer images of a phantom at 80³, gains 0.8 and 1.25, read noise of
0.5 %) is traced once (cached) and reconstructed with variants of the default settings.  Each
row: Dice of the 40 % isosurfaces, correlation, relative L2 and sum ratio against the truth,
the estimated gains, seconds; every ``every`` iterations the cost and the shape measures of the
iterate (Dice and correlation do not depend on the volume's scale), so one long run answers
whether more iterations help.
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
import time
from pathlib import Path

import numpy as np

from ..backend.files.io import write_json
from ..backend.files.output_set import outputs_of
from ..backend.measurements.metrics import correlation, dice, quality
from ..backend.scene.scene import ReconstructionSettings, Scene, SceneError
from ..backend.scene.schema import BOOLEAN, CHOICE, INTEGER, NUMBER, validate_reconstruction
from ..backend.scene.schema import fields as schema_fields
from ..backend.solver import build_problem, reconstruct
from . import recorded

#: name -> (settings changed, reconstruct keywords); "beta×k" multiplies the default β
VARIANTS: dict[str, tuple[dict, dict]] = {
    "defaults": ({}, {}),
    "known gains": ({}, {"gains": "true"}),
    "iterations 400": ({"iterations": 400}, {}),
    "beta×0.1": ({"beta": 0.1}, {}),
    "beta×0.3": ({"beta": 0.3}, {}),
    "beta×3": ({"beta": 3.0}, {}),
    "support none": ({"support": "none"}, {}),
    "unit weights": ({}, {"noise_weights": False}),
    "huber": ({"potential": "huber"}, {}),
    "huber beta×3": ({"potential": "huber", "beta": 3.0}, {}),
    "subsets 4": ({"subsets": 4}, {}),
}
SETUPS = {"three40": recorded.THREE_CAMERA_40, "small": recorded.SMALL}
#: who made the images: the tracer (plenoptic + two single-lens cameras) or Cycles (three single-lens)
SOURCES = {"tracer": recorded.make_data, "cycles": recorded.make_cycles_data}


#: the study's output set (``output_set.OutputSet``)
QUALITY_FILES = ("quality_study.json",)


def parse_variant(name: str) -> tuple[dict, dict]:
    """A ``VARIANTS`` name, or ``key=value`` words of ``[reconstruction]`` keys (``beta=×3``: a
    factor on the default β) and ``gains=true`` (the true gains held), ``weights=unit`` (no noise
    model), e.g. ``"potential=huber beta=×10 delta=0.03"``.  Diagnostics (the project's model
    makes the images, so they say what caps the quality, never how good it is): ``images=model40``
    the model's images of the truth on the reconstruction grid (40³ in the ``three40`` set-up),
    ``images=model80`` of the phantom on the grid refined by 2, each with the gains and the
    same noise as the tracer's images; with them ``cameras=N`` adds single-lens cameras up to N
    (``EXTRA_YAWS``); ``oversample=N`` sets every camera's ``model.rotation_oversample`` (the
    reconstruction's model and the model's images); ``exact=left,right`` gives the named
    cameras the model40 images and the others what they had (which camera's mismatch costs
    what); ``read=F`` and ``photons=N`` (``inf``: no shot noise) record the clean images afresh
    with that read noise (a fraction of each camera's maximum) and photon count (at each
    camera's brightest pixel)."""
    if name in VARIANTS:
        return VARIANTS[name]
    settings = {f.key: f for f in schema_fields("reconstruction")}
    changes: dict = {}
    kwargs: dict = {}
    for word in name.split():
        key, eq, value = word.partition("=")
        bad = _complaint(name, word)
        if not eq or not key:
            if key in settings or key in DIAGNOSTIC_WORDS:
                raise bad(f"{key}=VALUE")
            raise SceneError(f"quality study: unknown variant {name!r}; expected one of {', '.join(VARIANTS)} "
                             f"or key=value words (e.g. 'potential=huber beta=×10'; see --help)")
        if key == "gains":
            if value != "true":
                raise bad("gains=true (the true gains held)")
            kwargs["gains"] = "true"
        elif key == "weights":
            if value != "unit":
                raise bad("weights=unit (no noise model)")
            kwargs["noise_weights"] = False
        elif key == "images":
            if value not in ("model40", "model80"):
                raise bad("images=model40 or images=model80")
            kwargs["images"] = value
        elif key in ("cameras", "oversample"):
            kwargs[key] = _count(value, bad)
        elif key == "exact":
            if not value or "" in value.split(","):
                raise bad("exact=CAMERA[,CAMERA] (camera names of the set-up)")
            kwargs["exact"] = tuple(value.split(","))
        elif key in ("read", "photons"):
            number = _real(value, bad, "a number >= 0" if key == "read" else "a number > 0 or inf")
            if not (number >= 0 if key == "read" else number > 0):
                raise bad("a number >= 0" if key == "read" else "a number > 0 or inf")
            kwargs[key] = number
        elif key == "beta":                # ×k: a factor on the default; else the value
            before, times, factor = value.partition("×")
            if times and before:
                raise bad("beta=×K (K a number >= 0) or beta=VALUE")
            number = _real(factor if times else value, bad, "a number >= 0 (beta=×K or beta=VALUE)")
            if not 0 <= number < math.inf:
                raise bad("a number >= 0 (beta=×K or beta=VALUE)")
            changes["beta"] = number if times else ("absolute", number)
        elif key in settings:
            changes[key] = _setting(settings[key], value, bad)
        else:
            known = ", ".join(sorted(settings)) + ", " + ", ".join(DIAGNOSTIC_WORDS)
            raise SceneError(f"quality study: variant {name!r}: {word}: unknown key {key!r}; the keys are {known}")
    if "cameras" in kwargs and "images" not in kwargs:
        raise SceneError(f"quality study: variant {name!r}: cameras=N needs images=model40 or images=model80 "
                         f"(the added cameras have no tracer images)")
    return changes, kwargs


def _complaint(name: str, word: str):
    """``bad(expected)``: the error naming the variant, the word and what it should be."""
    def bad(expected: str) -> SceneError:
        return SceneError(f"quality study: variant {name!r}: {word}: expected {expected}")
    return bad


#: the key=value words besides the [reconstruction] keys (``parse_variant``)
DIAGNOSTIC_WORDS = ("gains", "weights", "images", "cameras", "exact", "oversample", "read", "photons")


def _count(text: str, bad) -> int:
    """A positive integer written as one (``0``, ``-5``, ``2.5`` refused, naming the sign)."""
    if not re.fullmatch(r"[+-]?[0-9]+", text):
        raise bad("a positive integer")
    if int(text) < 1:
        raise bad("a positive integer")
    return int(text)


def _real(text: str, bad, expected: str) -> float:
    """A number that is not NaN (``inf`` allowed; the caller checks the range)."""
    try:
        number = float(text)
    except ValueError:
        raise bad(expected) from None
    if math.isnan(number):
        raise bad(expected)
    return int(text) if re.fullmatch(r"[0-9]+", text) else number


def _setting(f, text: str, bad):
    """The value of ``[reconstruction] <f.key>`` in ``text``, checked as the scene file checks it."""
    if f.type == INTEGER:
        if (f.minimum or 0) >= 1:
            return _count(text, bad)
        if not re.fullmatch(r"[+-]?[0-9]+", text) or int(text) < (f.minimum or 0):
            raise bad(f"an integer >= {f.minimum or 0}")
        return int(text)
    if f.type == NUMBER:
        what = "a number > 0" if f.positive else "a number >= 0" if f.nonnegative else "a finite number"
        number = _real(text, bad, what)
        if not math.isfinite(number) or (f.positive and number <= 0) or (f.nonnegative and number < 0):
            raise bad(what)
        return number
    if f.type == BOOLEAN:
        if text not in ("true", "false"):
            raise bad("true or false")
        return text == "true"
    if f.type == CHOICE:
        if text not in f.choices:
            raise bad("one of " + ", ".join(f.choices))
        return text
    expected = f.check(text) if f.check is not None else None
    if not text or expected:
        raise bad(expected or "a value")
    return text


def check_exact(name: str, exact, cameras):
    """``exact=`` names cameras of the set-up."""
    unknown = [n for n in exact if n not in cameras]
    if unknown:
        raise SceneError(f"quality study: variant {name!r}: exact={','.join(unknown)}: no such camera; "
                         f"the set-up has {', '.join(cameras)}")


def variant_settings(base, changes: dict):
    """The default ``base`` settings with ``changes`` (``beta``: a factor on the default, or
    ``("absolute", value)``)."""
    changes = dict(changes)
    if "beta" in changes:
        b = changes["beta"]
        changes["beta"] = b[1] if isinstance(b, tuple) else base.beta * b
    return dataclasses.replace(base, **changes)


class _Trace:
    """Checkpoint callback: the cost and the shape measures every ``every`` iterations."""

    def __init__(self, truth: np.ndarray, every: int, t0: float, echo):
        self.truth, self.every, self.t0, self.echo = truth, every, t0, echo
        self.rows: list[dict] = []

    def __call__(self, state):
        if state.iteration % self.every and not state.final:
            return
        if self.rows and self.rows[-1]["iteration"] == state.iteration:
            return
        x = np.asarray(state.x, np.float64).reshape(self.truth.shape)
        row = {"iteration": int(state.iteration), "cost": float(state.cost_x),
               "dice_40": dice(x, self.truth, 0.4), "correlation": correlation(x, self.truth),
               "seconds": time.perf_counter() - self.t0}
        self.rows.append(row)
        self.echo(f"    it {row['iteration']:4d}  cost {row['cost']:.6g}  Dice {row['dice_40']:.3f}  "
                  f"corr {row['correlation']:.3f}  ({row['seconds']:.0f} s)")


class DataFit:
    """χ² per pixel of each camera, ``mean(w (y − g A x)²)`` over the weighted pixels, with the
    default noise weights: about 1 where a volume explains the data to the noise."""

    def __init__(self, rec: recorded.Recording, device=None, assembly_cache=None):
        self.problem = build_problem(Scene.from_dict(rec.scene), rec.images, device=device,
                                     assembly_cache=assembly_cache)
        a = self.problem.arrays
        self.data = [(c.name, np.asarray(a.get(c.y), np.float64), np.asarray(a.get(c.w), np.float64))
                     for c in self.problem.cams]

    def __call__(self, volume: np.ndarray, gains: dict) -> dict:
        a = self.problem.arrays
        P = self.problem.project(a.put(np.asarray(volume, a.dtype)))
        out = {}
        for (name, y, w), p in zip(self.data, P):
            r = y - gains[name] * np.asarray(a.get(p), np.float64)
            out[name] = float(np.sum(w * r * r) / max(1, np.count_nonzero(w)))
        return out


#: yaws of the single-lens cameras the ``cameras=N`` diagnostic adds (model images only)
EXTRA_YAWS = (65.0, -70.0, 90.0)


def model_images(rec: recorded.Recording, which: str, device=None, cameras: int = 0) -> tuple[Scene, dict]:
    """(scene, images): the tracer's images with the tracer's clean image replaced by the
    model's (``which``: model40, of the truth on the grid; model80, of the phantom on the fine
    grid): the same gains and noise draw, no mismatch between renderer and model (model40:
    none at all).  ``cameras`` > the set-up's: single-lens cameras at ``EXTRA_YAWS`` added,
    their model images recorded with gain 1 and the set-up's noise."""
    from ..backend.simulate import image_volume
    d = {**rec.scene, "camera": list(rec.scene["camera"])}
    extra = [f"extra{k}" for k in range(max(0, cameras - len(rec.cameras)))]
    if len(extra) > len(EXTRA_YAWS):
        raise SceneError(f"quality study: cameras={cameras}: at most {len(rec.cameras) + len(EXTRA_YAWS)}")
    d["camera"] += [recorded.single_lens(n, yaw, rec.setup.single_pixels) for n, yaw in zip(extra, EXTRA_YAWS)]
    scene = Scene.from_dict(d)
    x, grid = (rec.truth, scene.volume) if which == "model40" else (rec.truth_fine, rec.fine_grid)
    made, _ = image_volume(scene, np.asarray(x, np.float32), grid, device=device)
    images = {n: (rec.images[n] + rec.gains[n] * (made[n] - rec.clean[n])).astype(np.float32) for n in rec.cameras}
    rng = np.random.default_rng(rec.setup.seed)
    for n in extra:
        images[n] = recorded.record(made[n], 1.0, rng, rec.setup.read_noise, rec.setup.peak_photons)[0]
    return scene, images


def run_variant(rec: recorded.Recording, name: str, every: int = 50, device=None, assembly_cache=None,
                echo=print, fit: DataFit | None = None) -> dict:
    """Reconstruct ``rec`` with variant ``name`` of the defaults; its row of the table."""
    changes, kwargs = parse_variant(name)
    scene = Scene.from_dict(rec.scene)
    settings = variant_settings(scene.reconstruction, changes)
    kwargs = dict(kwargs)
    if kwargs.get("gains") == "true":
        kwargs["gains"] = dict(rec.gains)
    if "oversample" in kwargs:
        cams = [{**c, "model": {**c.get("model", {}), "rotation_oversample": kwargs["oversample"]}}
                for c in rec.scene["camera"]]
        rec = dataclasses.replace(rec, scene={**rec.scene, "camera": cams})
        scene = Scene.from_dict(rec.scene)
        del kwargs["oversample"]
        fit = None                   # its model is the scene's own
    if "read" in kwargs or "photons" in kwargs:
        read, photons = kwargs.pop("read", rec.setup.read_noise), kwargs.pop("photons", rec.setup.peak_photons)
        rec = recorded.rerecord(rec, read, photons, recorded.noise_seed(rec.setup, rec.phantom))
        fit = None                   # its weights are of the images as first recorded
    images = rec.images
    exact = kwargs.pop("exact", ())
    check_exact(name, exact, rec.cameras)
    if "images" in kwargs:
        scene, images = model_images(rec, kwargs.pop("images"), device, kwargs.pop("cameras", 0))
    if exact:
        grid_images = model_images(rec, "model40", device)[1]
        images = {**images, **{n: grid_images[n] for n in exact}}
    echo(f"  {rec.source} {rec.phantom}, {name}: {settings.iterations} iterations, β {settings.beta:g}, "
         f"potential {settings.potential}, subsets {settings.subsets}, support {settings.support}")
    t0 = time.perf_counter()
    trace = _Trace(rec.truth, every, t0, echo)
    result = reconstruct(scene, images, settings=settings, device=device, checkpoint=trace,
                         checkpoint_every=every, assembly_cache=assembly_cache, **kwargs)
    seconds = time.perf_counter() - t0
    q = quality(result.volume, rec.truth)
    if fit is not None and images is rec.images:      # the fit is to the tracer's images
        q["chi2_per_pixel"] = fit(result.volume, result.gains)
    return {"source": rec.source, "phantom": rec.phantom, "variant": name, "beta": settings.beta, **q,
            "gains": {n: float(result.gains[n]) for n in rec.gains},
            "seconds": seconds, "iterations": result.iterations_done, "scale": result.scale, "trace": trace.rows,
            "support_voxels": result.info["support"].get("voxels")}


def table(rows: list[dict], cameras) -> str:
    head = (f"| data | phantom | variant | relative β | Dice | correlation | relative L2 | sum ratio | gains | "
            f"χ²/pixel ({', '.join(cameras)}) | s |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        gains = ", ".join(f"{r['gains'][n]:.3f}" for n in cameras[1:])
        chi2 = ", ".join(f"{r['chi2_per_pixel'][n]:.2f}" for n in cameras) if r.get("chi2_per_pixel") else ""
        lines.append(f"| {r['source']} | {r['phantom']} | {r['variant']} | {r['beta']:.3g} | {r['dice_40']:.3f} | "
                     f"{r['correlation']:.3f} | "
                     f"{r['relative_l2']:.3f} | {r['sum_ratio']:.3f} | {gains} | {chi2} | {r['seconds']:.0f} |")
    return "\n".join(lines)


def quality_study(out_dir="out/study_quality", phantoms=("plume",), variants=("defaults",), setup: str = "three40",
                  every: int = 50, cache_dir=None, device=None, echo=print, sources=("tracer",)) -> dict:
    """Each phantom's images from each of ``sources`` (``SOURCES``: rendered once, kept in
    ``cache_dir``, default beside ``out_dir``) reconstructed with each variant; the report
    (also ``quality_study.json``, rewritten after every run so an interrupted study keeps
    what it measured)."""
    if setup not in SETUPS:
        raise SceneError(f"quality study: unknown set-up {setup!r}; expected one of {', '.join(SETUPS)}")
    bad = [s for s in sources if s not in SOURCES]
    if bad:
        raise SceneError(f"quality study: unknown image source(s) {bad}; expected {', '.join(SOURCES)}")
    if "cycles" in sources and any("images=" in v or "exact=" in v for v in variants):
        raise SceneError("quality study: the images=model40|model80 and exact= diagnostics replace the tracer's "
                         "images; run them with the tracer source only")
    cameras = [c["name"] for c in SETUPS[setup].scene_dict()["camera"]]
    for v in variants:             # a bad variant fails before anything is traced
        changes, kwargs = parse_variant(v)
        validate_reconstruction(variant_settings(ReconstructionSettings(), changes))
        check_exact(v, kwargs.get("exact", ()), cameras)
    # the folder checked and locked before the work; the report is committed after every run
    with outputs_of(out_dir, QUALITY_FILES) as outset:
        return _quality_study(outset, phantoms, variants, setup, every, cache_dir, device, echo, sources)


def _quality_study(outset, phantoms, variants, setup, every, cache_dir, device, echo, sources) -> dict:
    out = outset.target
    cache = Path(cache_dir) if cache_dir is not None else out.resolve().parent / ".render_cache"
    # assembled matrices reused across runs (FLAME_TOMOGRAPHY_CACHE wins when set)
    assembly = Path(os.environ["FLAME_TOMOGRAPHY_CACHE"]) if os.environ.get("FLAME_TOMOGRAPHY_CACHE") \
        else cache / "assembled"
    rows: dict[str, list[dict]] = {}
    truth_fits: dict = {}
    all_rows: list[dict] = []
    report = {"setup": dataclasses.asdict(SETUPS[setup]), "truth_chi2_per_pixel": truth_fits,
              "rows": all_rows, "table": ""}
    tables: dict[str, str] = {}
    for source in sources:
        for kind in phantoms:
            t0 = time.perf_counter()
            rec = SOURCES[source](kind, SETUPS[setup], cache)
            fit = DataFit(rec, device, assembly)
            truth_fit = fit(rec.truth, rec.gains)     # the floor: the truth on the grid, the true gains
            echo(f"{source} {kind}: data in {time.perf_counter() - t0:.0f} s (cached: {rec.cached}); χ²/pixel of "
                 f"the truth " + ", ".join(f"{n} {v:.2f}" for n, v in truth_fit.items()))
            truth_fits[f"{source} {kind}" if source != "tracer" else kind] = truth_fit
            for name in variants:
                row = run_variant(rec, name, every, device, assembly, echo, fit)
                rows.setdefault(source, []).append(row)
                all_rows.append(row)
                tables[source] = table(rows[source], rec.cameras)      # each source its cameras
                report["table"] = "\n\n".join(tables.values())
                outset.write("quality_study.json", lambda p: write_json(p, report))
                outset.commit()
    return report
