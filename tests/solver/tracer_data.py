"""Test data the project's model did not make: a plenoptic camera head-on and two
single-lens cameras at −30° and +35° around a 16³ grid of 0.5 mm voxels, imaged by the
independent Monte Carlo tracer (oracles/mc_tracer.py) from phantoms on a grid twice as
fine, with Poisson and read noise as ``simulate.Noise`` draws it, and unknown gains.

The renders are cached per process (``render``): the test modules that share them ask
for them through module-scoped fixtures."""
from __future__ import annotations

import copy
import functools

import mc_study
import numpy as np

from flame_tomography.backend.model.volume import Ellipsoid, VolumeGrid, phantom, voxelize
from flame_tomography.backend.simulate import Noise
from flame_tomography.experiments import recorded
from flame_tomography.oracles import mc_tracer as mc

SHAPE, VOXEL = (16, 16, 16), 0.5            # the reconstruction grid (8 mm cube)
FINE = 2                                    # the truth's grid is twice as fine
#: samples per pixel (per pixel and lenslet for the plenoptic camera)
SPP = {"single_lens": 64, "plenoptic": 96}


def single_lens(name: str, yaw_deg: float, distance: float = 300.0, pixels: int = 48, field: float = 10.0,
                K: int = 6) -> dict:
    """A single-lens camera in focus at the volume's centre, yawed about +y (``recorded.focused_single_lens``)."""
    return recorded.focused_single_lens(name, yaw_deg, distance, pixels, field, K)


def scene_dict(K_plenoptic: int = 12, reconstruction: dict | None = None) -> dict:
    """The three cameras (plenoptic first: 64² pixels of 22.5 µm, microimages of 9 pixels)
    around the 16³ grid, as a scene-file dict."""
    plen = mc_study.plenoptic_camera("plen", "axial", pixels=64, pitch=0.0225, K=K_plenoptic)
    d = {"volume": mc_study.volume_section(SHAPE, VOXEL), "camera": [plen, single_lens("left", -30.0),
                                                                     single_lens("right", 35.0)]}
    if reconstruction:
        d["reconstruction"] = dict(reconstruction)
    return d


def fine_scene(d: dict) -> dict:
    out = copy.deepcopy(d)
    out["volume"] = mc_study.volume_section(tuple(n * FINE for n in SHAPE), VOXEL / FINE)
    return out


def grid(factor: int = 1) -> VolumeGrid:
    return VolumeGrid(tuple(n * factor for n in SHAPE), (VOXEL / factor,) * 3, (0.0, 0.0, 0.0))


def plume_ellipsoids(mantle: float = 0.04) -> list[Ellipsoid]:
    """A bright core inside a wide, dim mantle (``mantle`` of the core's emission)."""
    return [Ellipsoid((0.0, -0.15, 0.0), (0.22, 0.45, 0.22), 1.0),
            Ellipsoid((0.1, 0.2, -0.05), (0.15, 0.25, 0.12), 0.6, (0.3, 0.2)),
            Ellipsoid((0.0, 0.0, 0.0), (0.62, 0.8, 0.62), mantle)]


def smooth_flame(g: VolumeGrid) -> np.ndarray:
    """A flame without sharp edges (three Gaussian lobes, σ >= 1.2 voxels of the 16³ grid),
    which the 16³ grid can represent: gains then measure the solver, not the discretization."""
    X, Y, Z = np.meshgrid(*[a.centers for a in g.axes], indexing="ij")

    def lobe(c, s, v):
        return v * np.exp(-0.5 * (((X - c[0]) / s[0]) ** 2 + ((Y - c[1]) / s[1]) ** 2 + ((Z - c[2]) / s[2]) ** 2))
    return lobe((0, -0.5, 0), (0.9, 1.6, 0.9), 1.0) + lobe((0.9, 1.2, 0.3), (0.6, 0.9, 0.6), 0.7) + \
        lobe((-0.8, 1.0, -0.6), (0.6, 1.0, 0.6), 0.6)


@functools.lru_cache(maxsize=4)
def truth(kind: str = "torch") -> np.ndarray:
    """The phantom on the fine grid (float64): ``torch`` (sharp ellipsoids, the project's
    phantom), ``plume`` (a bright core in a dim mantle) or ``smooth``."""
    g = grid(FINE)
    if kind == "torch":
        return phantom("torch", g, 2)
    if kind == "plume":
        return voxelize(plume_ellipsoids(), g, 2)
    if kind == "smooth":
        return smooth_flame(g)
    raise ValueError(kind)


@functools.lru_cache(maxsize=16)
def clean(kind: str, camera: str, K_plenoptic: int = 12, look_offset: tuple = (0.0, 0.0, 0.0),
          pixels: int | None = None, spp: int | None = None) -> np.ndarray:
    """The tracer's noise-free image of the phantom (float64), camera ``look_at`` moved by
    ``look_offset`` mm (a pose error); ``pixels`` across over the same field if given
    (a plenoptic camera's microimages then grow: 9 pixels at 64², 18 at 128²)."""
    d = fine_scene(scene_dict(K_plenoptic))
    cam = next(c for c in d["camera"] if c["name"] == camera)
    cam["look_at"] = [a + b for a, b in zip(cam["look_at"], look_offset)]
    if pixels is not None:
        field = cam["detector"]["pitch"] * cam["detector"]["pixels"][0]
        cam["detector"] |= {"pixels": [pixels, pixels], "pitch": field / pixels}
    spp = spp or SPP[cam["kind"]]
    seed = 1 + sum(map(ord, camera))
    return mc.render(d, camera, truth(kind), spp, seed)[0]


@functools.lru_cache(maxsize=2)
def scene_and_operators(backend: str = "csr"):
    """The scene of ``scene_dict()`` and its operators, built once per process (CSR assembly
    takes ~15 s on 2 cores) for the modules that share them."""
    from flame_tomography.backend.scene.scene import Scene
    from flame_tomography.backend.solver import build_operators
    sc = Scene.from_dict(scene_dict())
    return sc, build_operators(sc, backend=backend)


def noisy(image: np.ndarray, peak_photons: float, read_photons: float, gain: float = 1.0, seed: int = 0):
    """``gain × image`` with Poisson noise at ``peak_photons`` at its brightest pixel and
    Gaussian read noise of ``read_photons``; returns (image, read noise in image units,
    photons per image unit)."""
    y = gain * np.asarray(image, np.float64)
    ppu = peak_photons / float(y.max())
    out = Noise(ppu, read_photons, seed).apply(y, np.random.default_rng(seed))
    return out, read_photons / ppu, ppu
