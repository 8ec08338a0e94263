"""A camera's simulated image of a volume: the forward model, photon and read noise
(``Noise``), and the warning of an image that is degenerate (``SimulationWarning``).  The
simulation of a whole scene (``simulate``) and the previews (``preview``) image through it."""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from .cameras import Camera
from .errors import SceneError
from .system import SystemModel
from .volume import VolumeGrid


@dataclass(frozen=True)
class Noise:
    """Poisson photon noise at ``photons_per_unit`` photons per unit of image value, plus
    Gaussian read noise of ``read_noise`` photons (rms); ``seed`` makes it repeatable."""

    photons_per_unit: float
    read_noise: float = 0.0
    seed: int = 0

    def __post_init__(self):
        # a NaN or inf here would silently drop the noise or write images of inf
        p, r, s = self.photons_per_unit, self.read_noise, self.seed
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not math.isfinite(p) or p <= 0:
            raise SceneError(f"noise photons {p!r}: expected a finite number > 0")
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r) or r < 0:
            raise SceneError(f"noise read noise {r!r}: expected a finite number >= 0")
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
            raise SceneError(f"noise seed {s!r}: expected an integer >= 0")

    def apply(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        lam = np.clip(np.nan_to_num(np.asarray(image, np.float64), nan=0.0, posinf=0.0), 0, None)
        lam = lam * self.photons_per_unit
        # numpy's Poisson sampler refuses means near 2^63; far below that it is a normal law
        big = lam > POISSON_NORMAL_ABOVE
        counts = rng.poisson(np.where(big, 0.0, lam)).astype(np.float64)
        if big.any():
            counts[big] = lam[big] + np.sqrt(lam[big]) * rng.standard_normal(int(big.sum()))
        counts += rng.normal(0.0, self.read_noise, image.shape) if self.read_noise > 0 else 0.0
        return (counts / self.photons_per_unit).astype(np.float32)


#: above this mean photon count a pixel's Poisson noise is drawn from its normal limit
POISSON_NORMAL_ABOVE = 1e15


class SimulationWarning(UserWarning):
    """A simulated image that is degenerate: all zero, or with non-finite pixels."""


def image_warnings(name: str, image: np.ndarray) -> list[str]:
    """Why a simulated image is not usable as it is (empty when fine)."""
    bad = ~np.isfinite(image)
    if bad.any():
        return [f"{name}: the simulated image has {int(bad.sum())} non-finite pixel(s) (float32 overflow: "
                f"the volume's values are too large, max {FLOAT32_MAX:.3g} per pixel); scale the volume down"]
    if not image.any():
        return [f"{name}: the simulated image is all zero: the volume lies outside this camera's field of "
                f"view (or is empty where it looks); aim the camera at the volume (look_at)"]
    return []


FLOAT32_MAX = float(np.finfo(np.float32).max)


def camera_model(camera: Camera, grid: VolumeGrid, backend: str = "opencl", device=None) -> SystemModel:
    """The system model of ``camera`` on ``grid``; a camera the model cannot be built for is a
    ``SceneError`` naming it.  Memory is checked by the caller (``resources.check_cameras``)."""
    try:
        return SystemModel(camera, grid, backend=backend, device=device, check_memory=False)
    except SceneError:
        raise
    except ValueError as e:
        raise SceneError(f"camera[{camera.name}]: {e}") from None


def camera_image(name: str, A, x: np.ndarray, noise: Noise | None = None,
                 rng: np.random.Generator | None = None) -> np.ndarray:
    """One camera's float32 image of ``x`` through its model ``A`` (with ``noise`` drawn from
    ``rng``); a degenerate image warns (``SimulationWarning``)."""
    y = A.forward(x.astype(A.dtype))
    with np.errstate(over="ignore", invalid="ignore"):
        if noise and rng is not None:
            y = noise.apply(y, rng)
        image = np.asarray(y, dtype=np.float32)
    for w in image_warnings(name, image):
        warnings.warn(w, SimulationWarning, stacklevel=3)
    return image
