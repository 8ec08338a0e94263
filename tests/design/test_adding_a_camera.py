"""Adding a camera to a set-up never makes its predicted resolution worse at an equal or lower
noise: for every subset of a set-up's cameras and every camera added to it, the predicted FWHM
along x, y, z and along each of the smaller set's camera axes, read off the larger set's
resolution–noise trade-off (``design.tradeoff``: β from β/10 to 30β) at the smaller set's noise,
is no wider than the smaller set's at each of its β.

Where the prediction does not hold to it, the case is an expected failure (strict: it fails
once it holds) whose reason gives the measured numbers and what sets them; ``KNOWN`` below.
"""
from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from design_scenes import three_cameras, two_cameras

from flame_tomography.backend.design import resolution as design
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.solver.camera_operators import build_operators

SAMPLE_SCENES = Path(__file__).resolve().parents[2] / "sample_scenes"
FACTORS = (0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
#: the widths' own accuracy: CG to 1e-3 (1 % on a width) and the interpolation in log noise
#: between the trade-off's β
TOLERANCE = 0.02

#: name -> (the scene, its cameras, operators' back-end, sample points (None: the centre), slow)
SETUPS = {
    "design_two": (lambda: Scene.from_dict(two_cameras()), ("left", "right"), "csr", None, False),
    "design_three": (lambda: Scene.from_dict(three_cameras()), ("plen", "left", "right"), "csr", None, False),
    "paper_three_small": (lambda: Scene.load(SAMPLE_SCENES / "paper_three_cameras_small.toml"),
                          ("plenoptic", "left", "right"), "auto", ((16, 16, 16), (8, 16, 24), (24, 8, 8)), True),
}

#: what sets the measured failures (the numbers are in each case's reason)
PEDESTAL = ("the head-on plenoptic camera pins the line sum along its axis, so the contrast the prior takes "
            "from the peak comes back spread along that line (a pedestal and a wider core)")
SPIKE = ("one single-lens camera's response is a line along its axis with a spike at the point: its FWHM "
         "across the line is the spike's; with a second view the line goes and the noise is spent on depth")
ONE_BETA = ("an isotropic prior has one β for every direction: at the noise of the smaller set the larger one "
            "needs a larger β, which the depth gains and the transverse widths pay for")

#: (set-up, smaller set, camera added, axis) -> (why, the smaller set's width (mm) at β × factor and
#: its noise (%), the larger set's width at that noise): each case's worst β, as measured
KNOWN: dict[tuple[str, str, str, str], tuple[str, float, float, float, float]] = {
    ("design_three", "left+right", "plen", "z"): (PEDESTAL, 6.30, 30, 0.80, 12.33),
    ("design_three", "left", "plen", "y"): (SPIKE, 1.93, 0.1, 2.00, 2.01),
    ("design_three", "left", "plen", "z"): (PEDESTAL, 3.13, 30, 0.58, 13.06),
    ("design_three", "left", "right", "x"): (SPIKE, 2.21, 0.3, 1.90, 2.56),
    ("design_three", "left", "right", "y"): (SPIKE, 2.11, 10, 0.95, 2.31),
    ("design_three", "left", "right", "z"): (SPIKE, 2.79, 0.3, 1.90, 4.95),
    ("design_three", "plen+left", "right", "x"): (ONE_BETA, 1.89, 1, 2.23, 1.95),
    ("design_three", "plen+right", "left", "x"): (ONE_BETA, 1.86, 1, 2.45, 1.94),
    ("design_three", "right", "left", "x"): (SPIKE, 2.11, 0.1, 2.27, 2.41),
    ("design_three", "right", "left", "y"): (SPIKE, 1.95, 0.3, 2.16, 2.06),
    ("design_three", "right", "left", "z"): (SPIKE, 3.77, 10, 0.97, 5.99),
    ("design_three", "right", "plen", "y"): (SPIKE, 1.95, 0.1, 2.27, 2.02),
    ("design_three", "right", "plen", "z"): (PEDESTAL, 3.77, 10, 0.97, 12.59),
    ("design_two", "left", "right", "y"): (SPIKE, 3.98, 10, 0.97, 4.20),
    ("design_two", "left", "right", "z"): (SPIKE, 4.74, 10, 0.97, 8.97),
    ("design_two", "right", "left", "right"): (SPIKE, 3.98, 0.3, 3.97, 4.24),
    ("design_two", "right", "left", "x"): (SPIKE, 3.40, 0.3, 3.97, 3.49),
    ("design_two", "right", "left", "y"): (SPIKE, 3.91, 3, 1.70, 4.08),
    ("design_two", "right", "left", "z"): (SPIKE, 7.10, 10, 0.99, 8.92),
    ("paper_three_small", "left+right", "plenoptic", "left"): (PEDESTAL, 3.18, 0.3, 8.02, 3.97),
    ("paper_three_small", "left+right", "plenoptic", "right"): (PEDESTAL, 3.42, 1, 4.07, 4.26),
    ("paper_three_small", "left+right", "plenoptic", "z"): (PEDESTAL, 6.57, 10, 1.00, 13.39),
    ("paper_three_small", "left", "plenoptic", "left"): (PEDESTAL, 3.50, 0.3, 6.37, 4.71),
    ("paper_three_small", "left", "plenoptic", "y"): (SPIKE, 3.08, 10, 0.73, 3.22),
    ("paper_three_small", "left", "plenoptic", "z"): (PEDESTAL, 6.69, 10, 0.73, 32.61),
    ("paper_three_small", "left", "right", "y"): (SPIKE, 3.08, 10, 0.73, 3.30),
    ("paper_three_small", "left", "right", "z"): (SPIKE, 4.27, 1, 3.19, 4.64),
    ("paper_three_small", "plenoptic+right", "left", "x"): (ONE_BETA, 2.93, 10, 1.05, 3.00),
    ("paper_three_small", "plenoptic", "left", "x"): (ONE_BETA, 2.89, 10, 1.05, 3.02),
    ("paper_three_small", "plenoptic", "left", "y"): (ONE_BETA, 3.09, 10, 1.05, 3.18),
    ("paper_three_small", "plenoptic", "right", "y"): (ONE_BETA, 3.09, 10, 1.05, 3.17),
    ("paper_three_small", "right", "left", "x"): (SPIKE, 3.43, 10, 0.70, 3.66),
    ("paper_three_small", "right", "left", "y"): (SPIKE, 3.06, 10, 0.70, 3.31),
    ("paper_three_small", "right", "left", "z"): (SPIKE, 4.69, 10, 0.70, 7.26),
    ("paper_three_small", "right", "plenoptic", "right"): (PEDESTAL, 4.02, 0.1, 8.09, 4.84),
    ("paper_three_small", "right", "plenoptic", "x"): (SPIKE, 2.62, 0.3, 5.31, 2.71),
    ("paper_three_small", "right", "plenoptic", "y"): (SPIKE, 3.06, 10, 0.70, 3.21),
    ("paper_three_small", "right", "plenoptic", "z"): (PEDESTAL, 4.69, 10, 0.70, 39.14),
}


def _reason(setup: str, base: str, added: str, axis: str) -> str:
    why, w, factor, noise, wl = KNOWN[(setup, base, added, axis)]
    cams = SETUPS[setup][1]
    larger = "+".join(c for c in cams if c in base.split("+") or c == added)
    return (f"along {axis}: {base} {w:.2f} mm at β × {factor:g} (noise {noise:.2f} %), {larger} {wl:.2f} mm at "
            f"that noise (× {wl / w:.2f}): {why}")


def _cases():
    for name, (_, cams, _, _, slow) in SETUPS.items():
        for k in range(1, len(cams)):
            for base in itertools.combinations(cams, k):
                for added in (c for c in cams if c not in base):
                    for axis in ("x", "y", "z", *base):
                        key = (name, "+".join(base), added, axis)
                        marks = [pytest.mark.slow] if slow else []
                        if key in KNOWN:
                            marks.append(pytest.mark.xfail(strict=True, reason=_reason(*key)))
                        yield pytest.param(*key, marks=marks, id="-".join(key))


_CURVES: dict[str, dict[str, design.Tradeoff]] = {}


def curves(name: str) -> dict[str, design.Tradeoff]:
    """Every subset's trade-off (subset names joined by '+', in scene order), computed once."""
    if name not in _CURVES:
        make, cams, backend, points, _ = SETUPS[name]
        scene = make()
        assert tuple(scene.camera_names) == cams
        ops = build_operators(scene, scene.camera_names, backend, None, 1, 2 * design.MAX_CG)
        pts = None if points is None else np.asarray(points)
        out = {}
        for k in range(1, len(cams) + 1):
            for sub in itertools.combinations(cams, k):
                d = scene.to_dict()
                d["camera"] = [c for c in d["camera"] if c["name"] in sub]
                s = Scene.from_dict(d, base_dir=scene.base_dir)
                dp = design.design_problem(s, backend=backend, operators={n: ops[n] for n in sub})
                out["+".join(sub)] = design.tradeoff(s, dp, pts, FACTORS)
        _CURVES[name] = out
    return _CURVES[name]


def widths(t: design.Tradeoff, axis: str) -> np.ndarray:
    return t.fwhm[:, "xyz".index(axis)] if axis in ("x", "y", "z") else t.fwhm_camera[axis]


def width_at_noise(t: design.Tradeoff, axis: str, noise: float) -> float | None:
    """The trade-off's width along ``axis`` at ``noise`` (linear in log noise and log width
    between its β), None outside its range of noise."""
    n, w = np.asarray(t.noise_relative), widths(t, axis)
    ok = np.isfinite(n) & np.isfinite(w) & (n > 0) & (w > 0)
    n, w = n[ok], w[ok]
    order = np.argsort(n)
    n, w = n[order], w[order]
    if not len(n) or not n[0] <= noise <= n[-1]:
        return None
    return float(np.exp(np.interp(math.log(noise), np.log(n), np.log(w))))


def comparisons(small: design.Tradeoff, large: design.Tradeoff, axis: str) -> list[dict]:
    """At each β of the smaller set: its width and noise, and the larger set's width there."""
    out = []
    for f, n, w in zip(small.factors, small.noise_relative, widths(small, axis)):
        wl = width_at_noise(large, axis, float(n)) if np.isfinite(n) and np.isfinite(w) else None
        if wl is not None:
            out.append({"factor": float(f), "noise": float(n), "small": float(w), "large": wl, "ratio": wl / w})
    return out


@pytest.mark.parametrize("setup, base, added, axis", list(_cases()))
def test_a_camera_added_never_widens_the_response_at_the_same_noise(setup, base, added, axis):
    cams = SETUPS[setup][1]
    cur = curves(setup)
    larger = "+".join(c for c in cams if c in base.split("+") or c == added)
    rows = comparisons(cur[base], cur[larger], axis)
    assert rows, f"{base} and {larger}: no β of {base} whose noise {larger}'s trade-off reaches"
    worst = max(rows, key=lambda r: r["ratio"])
    assert worst["ratio"] <= 1 + TOLERANCE, (
        f"{setup}: along {axis}, {base} at β × {worst['factor']:g} (noise {100 * worst['noise']:.2f} %) "
        f"{worst['small']:.2f} mm, {larger} at that noise {worst['large']:.2f} mm (× {worst['ratio']:.3f}); "
        f"every β: " + ", ".join(f"×{r['factor']:g}: {r['small']:.2f} → {r['large']:.2f}" for r in rows))
