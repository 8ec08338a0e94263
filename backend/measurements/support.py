"""The support: which voxels the solver may make non-zero (``[reconstruction] support``,
docs/reconstruction.md §5b).

* ``"auto"`` (default): a voxel is held at zero when some camera that sees it records
  nothing there — every ray of it lands on dark pixels.  Per camera, the *lit* pixels are
  those whose 3×3 mean lies ``LIT_SIGMAS`` standard deviations of the read noise (of that
  mean) above zero (``noise.lit_pixels``), dilated by ``DILATE_PIXELS`` pixels (a margin for
  the pose of the camera and the blur of the model); with ``V`` the weighted pixels, the
  voxel's footprint on them is ``Aᵀ V`` and its part on lit pixels ``Aᵀ (V · lit)`` (two
  adjoints per camera).  A camera sees a voxel where ``Aᵀ V`` is more than ``SEEN`` of its
  largest value, and calls it dark where less than ``DARK`` of that footprint is lit.  The
  free voxels are then dilated by ``DILATE_VOXELS`` voxel (26 neighbours).  Pixels of
  weight 0 say nothing, so dead pixels and the other Bayer sites never darken a voxel.
* ``"none"``: every voxel free.
* a ``.npy`` / ``.vdb`` volume file (a path relative to the scene file) of the grid's
  shape: voxels with a value > 0 are free.

The solver holds the other voxels at zero by giving them a zero step (the inverse
majorizer is 0 there; ``x`` starts at 0, a warm start is clipped to the support).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..files.io import FileFormatError, read_volume
from ..model.volume import read_volume_on_grid
from ..scene.key_types import SUPPORT_WORDS
from ..scene.scene import SceneError
from .noise import dilate, estimate_noise, lit_pixels

LIT_SIGMAS = 4.0
DILATE_PIXELS = 2
DILATE_VOXELS = 1
SEEN = 1e-6
DARK = 1e-3
OBSERVED = 0.1
#: a support keeping less than this fraction of the grid, or fewer voxels than this (a 3³
#: block: the smallest with a voxel whose 26 neighbours are all free), gets a warning
FEW_FRACTION = 0.01
FEW_VOXELS = 27


class SupportError(SceneError):
    """A support that cannot be used (the message names the file and the fix)."""


class SupportWarning(UserWarning):
    """A support that leaves (almost) nothing to reconstruct."""


def dilate3d(mask: np.ndarray, r: int = 1) -> np.ndarray:
    """Binary dilation of a 3-D mask by the (2r+1)³ cube (26 neighbours for r = 1)."""
    out = np.asarray(mask, bool)
    for axis in range(3):                 # the cube is separable: dilate along each axis in turn
        grown = out.copy()
        for k in range(1, r + 1):
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[axis], hi[axis] = slice(k, None), slice(None, -k)
            grown[tuple(lo)] |= out[tuple(hi)]
            grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def lit_mask(measurement, sigmas: float | None = None, dilation: int | None = None):
    """(lit pixels of one camera's ``CameraMeasurement``, dilated; the read noise used)."""
    sigmas = LIT_SIGMAS if sigmas is None else sigmas
    dilation = DILATE_PIXELS if dilation is None else dilation
    img = np.asarray(measurement.image, np.float64)
    valid = np.asarray(measurement.weights) > 0
    model = measurement.noise
    if model is None:
        try:
            model = estimate_noise(img, valid, measurement.bayer)
        except ValueError:
            model = None
    if model is None:                    # too few pixels to see the noise: 1 % of the peak counts as light
        lit = valid & (img > 0.01 * float(np.max(img[valid])))
        read = None
    else:
        lit = lit_pixels(img, model, valid, sigmas)
        read = model.read_noise
    return dilate(lit, dilation) & valid, read


def auto_support(problem) -> tuple[np.ndarray, dict]:
    """The ``"auto"`` support of a ``ReconstructionProblem`` (module doc) and its report."""
    a = problem.arrays
    dark = np.zeros(problem.volume_shape, bool)
    cams = {}
    for i, (c, m) in enumerate(zip(problem.cams, problem.data)):
        lit, read = lit_mask(m)
        seen = problem.sensitivity(i)
        on_lit = np.asarray(a.get(a.adjoint(c.op, a.put(lit.astype(np.float64)))), np.float64)
        top = float(seen.max())
        dark_c = (seen > SEEN * top) & (on_lit <= DARK * seen) if top > 0 else np.zeros_like(dark)
        dark |= dark_c
        cams[c.name] = {"lit_pixels": int(lit.sum()), "dark_voxels": int(dark_c.sum()),
                        "threshold": (LIT_SIGMAS * read / 3.0) if read is not None else None}
    free = dilate3d(~dark, DILATE_VOXELS)
    return free, {"mode": "auto", "cameras": cams, "lit_sigmas": LIT_SIGMAS, "dilate_pixels": DILATE_PIXELS,
                  "dilate_voxels": DILATE_VOXELS}


def lit_hull(problem) -> np.ndarray:
    """The voxels where the light is: every camera that sees the voxel lands at least half
    of its footprint on lit pixels (not dilated).  The data curvature ``median(D)`` that β
    is read against is taken here (``ReconstructionProblem.data_curvature``): with
    inverse-variance weights the dark background weighs hundreds of times more per pixel
    than the flame, and a median over all voxels would make β that much stronger where
    the flame is (307× on the demo's set-up)."""
    a = problem.arrays
    hull = np.ones(problem.volume_shape, bool)
    for i, (c, m) in enumerate(zip(problem.cams, problem.data)):
        lit, _ = lit_mask(m, dilation=0)
        seen = problem.sensitivity(i)
        if not seen.max() > 0:
            continue
        on_lit = np.asarray(a.get(a.adjoint(c.op, a.put(lit.astype(np.float64)))), np.float64)
        hull &= (seen <= OBSERVED * seen.max()) | (on_lit >= 0.5 * seen)
    return hull


def file_support(scene, value: str) -> np.ndarray:
    """The support in the volume file ``value`` (relative to the scene): > 0 is free."""
    path = scene.resolve(value)
    where = f"reconstruction.support = {value!r}"
    grid = scene.volume
    if not Path(path).is_file():
        what = "is a folder, not a file" if Path(path).is_dir() else "does not exist"
        raise SupportError(f"{where}: {str(path)!r} {what}; give a .npy or .vdb volume of the grid's shape "
                           f"{list(grid.shape)}, or support = \"auto\" or \"none\"")
    try:
        vol = read_volume_on_grid(path, grid) if str(path).lower().endswith(".vdb") else read_volume(path)
    except FileFormatError as e:
        raise SupportError(f"{where}: {e}") from None
    if tuple(vol.shape) != tuple(grid.shape):
        raise SupportError(f"{where}: {path} has shape {list(vol.shape)} but the grid ([volume].shape) is "
                           f"{list(grid.shape)}; give a volume of the grid's shape (> 0 where emission may be), "
                           f"or support = \"auto\" or \"none\"")
    free = vol > 0
    if not free.any():
        raise SupportError(f"{where}: {path} has no voxel > 0 (max {float(vol.max()):g}): it leaves no voxel to "
                           f"reconstruct; give a volume that is > 0 where emission may be, or support = \"auto\" "
                           f"or \"none\"")
    return free


def few_voxels(free: np.ndarray, where: str) -> str | None:
    """A warning when a support keeps fewer than ``FEW_FRACTION`` of the grid's voxels or
    fewer than ``FEW_VOXELS``, else None: the emission can only go there, whatever the
    images show."""
    n, total = int(np.count_nonzero(free)), int(np.size(free))
    if n >= FEW_VOXELS and n >= FEW_FRACTION * total:
        return None
    return (f"{where} keeps {n} of {total} voxels ({100 * n / total:.2g} %): the reconstruction can put emission "
            f"only there; check the support (voxels > 0 are free), or use support = \"auto\"")


def observed(problem) -> np.ndarray:
    """The voxels at least two cameras see (``Aᵀ V`` above ``OBSERVED`` of its maximum), when
    the reconstruction has two cameras or more; else every voxel.  A voxel only one camera
    sees has no depth: light can move along that camera's rays to it at no cost in any
    other camera, so it collects whatever the camera's image disagrees with the others
    on (model mismatch, noise, a gain error) — the emission found on the first and last
    slices along the plenoptic camera's axis (docs/reconstruction.md §5c)."""
    n = len(problem.cams)
    if n < 2:
        return np.ones(problem.volume_shape, bool)
    count = np.zeros(problem.volume_shape, int)
    for i in range(n):
        sv = problem.sensitivity(i)
        count += sv > OBSERVED * sv.max() if sv.max() > 0 else 0
    return count >= 2


def resolve_support(scene, problem):
    """Set ``problem``'s support from its settings (``"auto"``, ``"none"`` or a file), less
    the voxels fewer than two cameras see (``observed``)."""
    value = problem.settings.support
    if value == "none":
        mask, info = np.ones(problem.volume_shape, bool), {"mode": "none"}
    elif value == "auto":
        mask, info = auto_support(problem)
    elif value in SUPPORT_WORDS:
        raise SupportError(f"reconstruction.support = {value!r}: not handled")      # a new word in the schema
    else:
        mask, info = file_support(scene, value), {"mode": "file", "file": str(scene.resolve(value))}
    seen = observed(problem)
    info["unobserved_voxels"] = int((~seen).sum())     # held at zero: fewer than two cameras see them
    free = mask & seen
    found = []
    if not free.any():
        found.append(f"reconstruction.support = {value!r}: no voxel is free ({int(mask.sum())} in the support, "
                     f"{int(seen.sum())} seen by two cameras or more, none both): the result is all zero")
    elif value not in SUPPORT_WORDS:        # a file: "auto" follows the light, a small flame is no fault
        found += [w for w in [few_voxels(free, f"reconstruction.support = {value!r}")] if w]
    for w in found:
        warnings.warn(w, SupportWarning, stacklevel=2)
    if found:                               # report.json's problem.warnings collects them
        info["warnings"] = found
    problem.set_support(free, info)
    return problem
