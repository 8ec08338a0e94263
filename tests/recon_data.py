"""Reconstruction test data that the project's model did not make (issue 8).

The set-up of the issue, scaled down: a plenoptic camera head-on (paper Table VI optics),
single-lens cameras at −30° ("left") and +35° ("right") (Table VII optics), a 100 mm box
reconstructed on ``n³`` voxels.  The phantom is voxelized at twice the grid's resolution
(``2n``³, each fine voxel from 2³ midpoints of the analytic shapes) and imaged by the
independent Monte Carlo tracer (``tests/mc_tracer.py``) or by Cycles
(``tests/cycles_render.py``, single-lens cameras head-on and at ±30°), never by the
project's model; then recorded as a camera records it (``experiments/recorded.py``): gains
0.8 and 1.25 on the non-reference cameras, shot noise, Gaussian read noise (negative
pixels), upright files.  The tracer's cameras differ in brightness per pixel by more than
10× (the plenoptic camera, the reference, is the dimmest).

Rendered images are cached in a folder (the tests: the pytest cache) under a hash of
everything they depend on; noise is drawn afresh (seeded), which is cheap.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flame_tomography.backend.volume import VolumeGrid, phantom
from flame_tomography.experiments import recorded
from flame_tomography.experiments.recorded import Recording, cache_key, cached

CAMERAS = ("plenoptic", "left", "right")
#: what each camera records against the physical image (the first is the reference)
GAINS = {"plenoptic": 1.0, "left": 0.8, "right": 1.25}
YAWS = {"left": -30.0, "right": 35.0}
CYCLES_YAWS = {"center": 0.0, "left": -30.0, "right": 30.0}
CYCLES_GAINS = {"center": 1.0, "left": 0.8, "right": 1.25}
BOX_MM = 100.0
#: focus: single lens f = 30 mm, D = 31.3 mm images the plane at 722.3 mm; the plenoptic
#: camera's middle lenslets (3.0 mm at 2.2 mm) with f = 105 mm the plane at 828 mm
SINGLE_DISTANCE, PLENOPTIC_DISTANCE = 1.0 / (1.0 / 30.0 - 1.0 / 31.3), 828.0
#: each camera's file in the format another camera might write (the CLI test)
FILE_FORMATS = {"plenoptic": "exr", "left": "tif", "right": "png"}
PNG_FULL_SCALE = recorded.PNG_FULL_SCALE


def single_lens(name: str, yaw: float, pixels: int) -> dict:
    y = np.radians(yaw)
    return {"name": name, "kind": "single_lens",
            "position": [round(SINGLE_DISTANCE * np.sin(y), 4), 0.0, round(-SINGLE_DISTANCE * np.cos(y), 4)],
            "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "lens": {"focal_length": 30.0, "radius": 5.0},
            "detector": {"pixels": [pixels] * 2, "pitch": 5.12 / pixels, "distance": 31.3}}


@dataclass(frozen=True)
class Setup:
    """Sizes of one version of the set-up: grid ``n³`` over the box, detectors over the
    full-size sensors (plenoptic 10.24 mm, single lens 5.12 mm), tracer samples."""

    n: int
    plenoptic_pixels: int
    single_pixels: int
    plenoptic_spp: int          # per (pixel, lenslet) pair
    single_spp: int             # per pixel
    read_noise: float = 0.01    # rms, of each camera's maximum
    peak_photons: float = 5000.0
    seed: int = 8
    #: the plenoptic model's array-plane grid in detector pitches (README "Accuracy": ×2 costs
    #: 1.5e-3 NSD against 1.0e-3 at a third of the projection time, "a sound trade for iterative work")
    array_pitch_factor: int = 1
    cycles_samples: int = 32    # per pixel
    cycles_step: float = 0.5    # Cycles' volume step, in fine voxels

    def volume(self) -> dict:
        return {"shape": [self.n] * 3, "voxel_size": [BOX_MM / self.n] * 3, "center": [0.0, 0.0, 0.0]}

    def scene_dict(self) -> dict:
        """The reconstruction's scene: grid and cameras; no [reconstruction] (its defaults)."""
        plen = {"name": "plenoptic", "kind": "plenoptic", "position": [0.0, 0.0, -PLENOPTIC_DISTANCE],
                "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "lens": {"focal_length": 105.0, "radius": 4.5},
                "detector": {"pixels": [self.plenoptic_pixels] * 2, "pitch": 10.24 / self.plenoptic_pixels},
                "microlens_array": {"distance_from_lens": 112.0, "distance_to_detector": 2.2, "radius": 0.1,
                                    "focal_lengths": [2.8, 3.0, 3.2], "pattern": "hex"}}
        if self.array_pitch_factor != 1:
            plen["model"] = {"array_pitch": self.array_pitch_factor * 10.24 / self.plenoptic_pixels}
        return {"volume": self.volume(),
                "camera": [plen] + [single_lens(n, yaw, self.single_pixels) for n, yaw in YAWS.items()]}

    def cycles_scene_dict(self) -> dict:
        """Single-lens cameras head-on and at ±30° (what Cycles can render)."""
        return {"volume": self.volume(),
                "camera": [single_lens(n, yaw, self.single_pixels) for n, yaw in CYCLES_YAWS.items()]}

    @property
    def grid(self) -> VolumeGrid:
        return VolumeGrid((self.n,) * 3, (BOX_MM / self.n,) * 3)

    def samples(self) -> dict:
        return {"plenoptic": self.plenoptic_spp, "left": self.single_spp, "right": self.single_spp}


#: the default suite's version (24³; 45-90 s of tracing per phantom on 2 cores, once: cached)
SMALL = Setup(n=24, plenoptic_pixels=240, single_pixels=96, plenoptic_spp=128, single_spp=64, array_pitch_factor=2)
#: the issue's 40³ set-up (slow tests and ``study``)
ISSUE = Setup(n=40, plenoptic_pixels=400, single_pixels=160, plenoptic_spp=128, single_spp=64,
              read_noise=0.005)


def fine_phantom(kind: str, setup: Setup) -> tuple[np.ndarray, VolumeGrid]:
    """The phantom on the grid refined by 2, each fine voxel from 2³ midpoints."""
    fine_grid = setup.grid.refined(2)
    return phantom(kind, fine_grid, supersample=2), fine_grid


def _seed(setup: Setup, kind: str) -> int:
    return setup.seed * 1000 + sum(map(ord, kind))


def make_data(kind: str, setup: Setup = SMALL, cache_dir: Path | None = None) -> Recording:
    """Tracer images of phantom ``kind`` recorded by the set-up's cameras."""
    fine, fine_grid = fine_phantom(kind, setup)
    rec = recorded.record_with_tracer(setup.scene_dict(), fine, fine_grid, GAINS, setup.samples(),
                                      _seed(setup, kind), setup.read_noise, setup.peak_photons, cache_dir)
    rec.phantom, rec.setup = kind, setup
    return rec


def make_cycles_data(kind: str, setup: Setup = SMALL, cache_dir: Path | None = None) -> Recording:
    """Cycles renders of phantom ``kind`` (upright, in the model's units: ``cycles_render``)
    recorded by single-lens cameras head-on and at ±30°."""
    import cycles_render

    from flame_tomography.backend.scene import Scene
    d = setup.cycles_scene_dict()
    sc = Scene.from_dict(d)
    fine, fine_grid = fine_phantom(kind, setup)
    clean, seconds, hits = {}, {}, {}
    for k, cam in enumerate(d["camera"]):
        name = cam["name"]
        path = None
        if cache_dir is not None:
            key = cache_key(cam, d["volume"], setup.cycles_samples, setup.cycles_step, k,
                            arrays=[fine.astype(np.float32)], files=[cycles_render.__file__])
            path = Path(cache_dir) / f"cycles_{name}_{key}.npz"

        def make(name=name, k=k):
            image = cycles_render.render_camera(sc, name, fine.astype(np.float32), fine_grid,
                                                samples=setup.cycles_samples, seed=k, step_rate=setup.cycles_step)
            return {"image": image, "seconds": cycles_render.LAST_TIMES.get("total", 0.0)}
        out, hits[name] = cached(path, make)
        clean[name], seconds[name] = out["image"], float(out["seconds"])
    rec = recorded.recorded("cycles", d, fine, fine_grid, clean, {n: None for n in clean}, CYCLES_GAINS,
                            _seed(setup, kind), setup.read_noise, setup.peak_photons, seconds, hits)
    rec.phantom, rec.setup = kind, setup
    return rec


def write_camera_files(rec: Recording, root: Path) -> tuple[Path, dict]:
    return recorded.write_camera_files(rec, root, FILE_FORMATS)


def summary(rec: Recording) -> dict:
    return {"phantom": rec.phantom, "setup": dataclasses.asdict(rec.setup)} | rec.summary()


def opencl_available() -> tuple[bool, str]:
    """(whether the default back-end has a device, why not)."""
    try:
        from flame_tomography.backend.opencl_model import choose_device
        choose_device(None)
        return True, ""
    except Exception as e:  # noqa: BLE001 - any failure means: no device to run the default back-end on
        return False, f"no OpenCL device: {e}"


# -- what the end-to-end tests assert (issue 8) -----------------------------------------------

#: Dice of the 40 % isosurfaces and correlation against the truth on the grid, at least
MINIMUM = {"dice_40": 0.8, "correlation": 0.9}
#: relative errors of the gains and of the volume's sum (the reference camera's units), at most
GAIN_TOLERANCE, SUM_TOLERANCE = 0.02, 0.05


def assess(volume: np.ndarray, gains: dict, truth: np.ndarray, expected_gains: dict) -> dict:
    """Quality of a reconstruction (``metrics.quality``) and the relative error of each
    camera's gain (``gains[c]``: camera ``c`` records ``g_c`` times the model's image)."""
    from flame_tomography.backend.metrics import quality
    q = quality(volume, truth)
    q["gain_errors"] = {n: float(gains[n]) / expected_gains[n] - 1.0 for n in expected_gains}
    q["gains"] = {n: float(gains[n]) for n in expected_gains}
    return q


def shortfalls(q: dict) -> list[str]:
    """What misses the issue's thresholds (empty: all met)."""
    out = [f"{k} {q[k]:.3f} < {v}" for k, v in MINIMUM.items() if not q[k] >= v]
    out += [f"gain of {n} {q['gains'][n]:.4g}: {e:+.1%} off" for n, e in q["gain_errors"].items()
            if not abs(e) <= GAIN_TOLERANCE]
    if not abs(q["sum_ratio"] - 1.0) <= SUM_TOLERANCE:
        out.append(f"volume sum {q['sum_ratio']:.3f} of the truth's")
    return out


def describe(q: dict) -> str:
    gains = ", ".join(f"{n} {g:.4g} ({q['gain_errors'][n]:+.1%})" for n, g in q["gains"].items())
    return (f"Dice {q['dice_40']:.3f}, correlation {q['correlation']:.3f}, relative L2 {q['relative_l2']:.3f}, "
            f"sum ratio {q['sum_ratio']:.3f}, gains {gains}")
