"""Reconstruction test data that the project's model did not make.

The three-camera set-up (``experiments/recorded.py``: ``Setup``, ``SMALL`` for the default
suite, ``THREE_CAMERA_40`` its 40³ version): a plenoptic camera head-on (paper Table VI optics),
single-lens cameras at −30° ("left") and +35° ("right") (Table VII optics), a 100 mm box
reconstructed on ``n³`` voxels.  The phantom is voxelized at twice the grid's resolution
(``2n``³, each fine voxel from 2³ midpoints of the analytic shapes) and imaged by the
independent Monte Carlo tracer (``oracles/mc_tracer.py``) or by Cycles
(``oracles/cycles_render.py``, single-lens cameras head-on and at ±30°), never by the
project's model; then recorded as a camera records it (``experiments/recorded.py``): gains
0.8 and 1.25 on the non-reference cameras, shot noise, Gaussian read noise (negative
pixels), upright files.  The tracer's cameras differ in brightness per pixel by more than
10× (the plenoptic camera, the reference, is the dimmest).

Rendered images are cached in a folder (the tests: the pytest cache) under a hash of
everything they depend on; noise is drawn afresh (seeded), which is cheap.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from flame_tomography.experiments import recorded
from flame_tomography.experiments.recorded import (  # noqa: E402,F401 - the set-up, re-exported for the tests
    BOX_MM,
    CAMERAS,
    CYCLES_GAINS,
    CYCLES_YAWS,
    FILE_FORMATS,
    GAINS,
    PLENOPTIC_DISTANCE,
    PNG_FULL_SCALE,
    SINGLE_DISTANCE,
    SMALL,
    THREE_CAMERA_40,
    YAWS,
    Recording,
    Setup,
    blob_widths,
    cache_key,
    cached,
    fine_phantom,
    make_blob_data,
    make_cycles_data,
    make_data,
    noise_seed,
    single_lens,
)


def write_camera_files(rec: Recording, root: Path) -> tuple[Path, dict]:
    return recorded.write_camera_files(rec, root, FILE_FORMATS)


def summary(rec: Recording) -> dict:
    return {"phantom": rec.phantom, "setup": dataclasses.asdict(rec.setup)} | rec.summary()


def opencl_available() -> tuple[bool, str]:
    """(whether the default back-end has a device, why not)."""
    try:
        from flame_tomography.backend.model.backends.opencl import choose_device
        choose_device(None)
        return True, ""
    except Exception as e:  # noqa: BLE001 - any failure means: no device to run the default back-end on
        return False, f"no OpenCL device: {e}"


# -- what the end-to-end tests assert -----------------------------------------------------

#: the quality targets: Dice of the 40 % isosurfaces and correlation against the truth on the
#: grid (at least), relative errors of the gains and of the volume's sum (the reference
#: camera's units, at most).  Not met yet at the suite's 24³ (docs/reconstructing.md "Reconstruction quality").
TARGET = {"dice_40": 0.8, "correlation": 0.9, "gain": 0.02, "sum": 0.05}
#: what the default settings reach today: the suite's regression floor.  Gains and sums are held
#: to the targets; Dice and correlation to what 24³ reaches, with a margin (before the
#: model-side gains, upright images and noise weights: Dice 0.0–0.25).  The plume's Dice on 24³
#: is 0.68–0.69 with the default β (0.70–0.71 with β three times larger, which costs the torch
#: 0.04 in Dice and 0.03 in correlation there, and both phantoms at 40³)
FLOOR = {"dice_40": 0.65, "correlation": 0.78, "gain": TARGET["gain"], "sum": TARGET["sum"]}


def assess(volume: np.ndarray, gains: dict, truth: np.ndarray, expected_gains: dict) -> dict:
    """Quality of a reconstruction (``metrics.quality``) and the relative error of each
    camera's gain (``gains[c]``: camera ``c`` records ``g_c`` times the model's image)."""
    from flame_tomography.backend.measurements.metrics import quality
    q = quality(volume, truth)
    q["gain_errors"] = {n: float(gains[n]) / expected_gains[n] - 1.0 for n in expected_gains}
    q["gains"] = {n: float(gains[n]) for n in expected_gains}
    return q


def shortfalls(q: dict, bar: dict = FLOOR) -> list[str]:
    """What misses ``bar`` (``FLOOR`` or ``TARGET``; empty: all met)."""
    out = [f"{k} {q[k]:.3f} < {bar[k]}" for k in ("dice_40", "correlation") if not q[k] >= bar[k]]
    out += [f"gain of {n} {q['gains'][n]:.4g}: {e:+.1%} off" for n, e in q["gain_errors"].items()
            if not abs(e) <= bar["gain"]]
    if not abs(q["sum_ratio"] - 1.0) <= bar["sum"]:
        out.append(f"volume sum {q['sum_ratio']:.3f} of the truth's")
    return out


def describe(q: dict) -> str:
    gains = ", ".join(f"{n} {g:.4g} ({q['gain_errors'][n]:+.1%})" for n, g in q["gains"].items())
    return (f"Dice {q['dice_40']:.3f}, correlation {q['correlation']:.3f}, relative L2 {q['relative_l2']:.3f}, "
            f"sum ratio {q['sum_ratio']:.3f}, gains {gains}")
