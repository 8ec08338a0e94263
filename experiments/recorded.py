"""Images the project's model did not make, recorded as a camera records them: for the demo,
the studies and the end-to-end quality tests; and their three-camera set-up (``Setup``).

The images come from the independent Monte Carlo tracer
(``oracles/mc_tracer.py``: continuous rays, exact line integrals through the voxel boxes, no
angular discretization, no code shared with the model), of a volume on a grid finer than the
reconstruction's.  Then, as a camera records them (``record``):

* gains: camera ``c`` records ``gains[c]`` times the physical image (the reference camera's
  gain is 1: its units are the truth's);
* shot noise: Poisson photon counts, ``peak_photons`` at each camera's brightest pixel;
* read noise: Gaussian, ``read_noise`` times each camera's maximum (rms), so that dark
  pixels go negative, as dark-subtracted data does;
* orientation: a camera file is the upright picture seen through the camera (docs/model.md,
  "Images"); ``camera_file`` makes sure of it whatever frame the tracer images in.

Tracer images are expensive (tens of seconds to minutes); ``trace`` caches them in a folder
under a hash of everything they depend on (the camera, the volume's bytes, samples, seed
and the tracer's source).  ``write_camera_files`` writes a scene and its images as a user
brings them (EXR, TIFF, 16-bit PNG).
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..backend.model.volume import VolumeGrid, downsample, phantom
from ..oracles import cycles_render, mc_tracer

#: the tracer's source is part of the key of every cached tracer image
TRACER_PATH = Path(mc_tracer.__file__)


def camera_file(raw: np.ndarray, camera: dict) -> np.ndarray:
    """The upright picture a camera file holds (docs/model.md "Images": row 0 the top of the picture
    seen through the camera, column 0 its left edge; the lens inverts, so column 0 lies at
    ``+s`` and row 0 at ``-t`` on the detector) from the tracer's image of ``camera``: as it
    is when the tracer's pixel 0 lies there, else turned by 180° (a tracer that images in
    the older frame, row 0 at ``+t``: the sensor seen from behind)."""
    cols, rows = camera["detector"]["pixels"]
    S, T = mc_tracer._pixel_centres(int(cols), int(rows), float(camera["detector"]["pitch"]))
    raw = np.asarray(raw)
    return raw if (S[0] > 0 and T[0] < 0) else np.ascontiguousarray(raw[::-1, ::-1])


def cropped_volume(volume: np.ndarray, grid: VolumeGrid) -> tuple[dict, np.ndarray]:
    """(the tracer's ``[volume]`` table, the block) of ``volume`` on ``grid`` cut to the box of
    its non-zero voxels: the same emission, and rays cross fewer planes."""
    nz = np.argwhere(volume != 0)
    lo, hi = nz.min(axis=0), nz.max(axis=0)
    block = np.ascontiguousarray(volume[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1, lo[2]:hi[2] + 1], np.float64)
    vs = np.asarray(grid.voxel_size, float)
    centre = np.asarray(grid.center, float) + ((lo + hi) / 2 - (np.asarray(grid.shape) - 1) / 2) * vs
    return {"shape": list(block.shape), "voxel_size": vs.tolist(), "center": centre.tolist()}, block


def cache_key(*parts, arrays=(), files=()) -> str:
    """A hash of JSON-able ``parts``, the bytes of ``arrays`` and the contents of ``files``."""
    h = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode())
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    for f in files:
        h.update(Path(f).read_bytes())
    return h.hexdigest()[:20]


def cached(path: Path | None, make) -> tuple[dict, bool]:
    """``make()`` (a dict of arrays and numbers) kept in ``path`` (.npz) when given; (the
    dict, whether it came from the file)."""
    if path is not None and path.is_file():
        with np.load(path) as f:
            return {k: f[k] for k in f.files}, True
    out = make()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".partial.npz")
        np.savez(tmp, **out)
        tmp.replace(path)
    return out, False


def trace(scene: dict, camera: str, volume: np.ndarray, grid: VolumeGrid, samples: int, seed: int,
          cache_dir: Path | None = None) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """(image, its standard error, seconds, from the cache) of ``scene``'s camera ``camera``
    (a scene-file dict) looking at ``volume`` on ``grid``, by the tracer, in the tracer's
    frame and physical units; ``samples`` per pixel (per pixel and lenslet, plenoptic)."""
    cam = next(c for c in scene["camera"] if c["name"] == camera)
    table, block = cropped_volume(volume, grid)
    path = None
    if cache_dir is not None:
        optics = {k: v for k, v in cam.items() if k not in ("model", "measurement")}   # what the tracer reads
        key = cache_key(optics, table, samples, seed, arrays=[block], files=[TRACER_PATH])
        path = Path(cache_dir) / f"{camera}_{key}.npz"

    def make():
        t0 = time.perf_counter()
        y, se = mc_tracer.render({"volume": table, "camera": [cam]}, camera, block, samples, seed)
        return {"image": y, "stderr": se, "seconds": time.perf_counter() - t0}
    out, hit = cached(path, make)
    return out["image"], out["stderr"], float(out["seconds"]), hit


def record(image: np.ndarray, gain: float, rng: np.random.Generator, read_noise: float = 0.01,
           peak_photons: float = 5000.0) -> tuple[np.ndarray, float, float]:
    """(recorded image float32, read noise rms, photons per unit): ``gain`` times ``image``
    with Poisson shot noise (``peak_photons`` at the brightest pixel; ``inf``: none) and
    Gaussian read noise of ``read_noise`` times the brightest pixel (rms), in the image's
    units times the gain."""
    signal = gain * np.clip(np.asarray(image, np.float64), 0, None)
    peak = float(signal.max())
    read = read_noise * peak
    if np.isinf(peak_photons):
        return (signal + rng.normal(0.0, read, signal.shape)).astype(np.float32), read, np.inf
    ppu = peak_photons / peak
    counts = rng.poisson(signal * ppu).astype(np.float64) + rng.normal(0.0, read * ppu, signal.shape)
    return (counts / ppu).astype(np.float32), read, ppu


@dataclass
class Recording:
    """Images of a volume recorded by a scene's cameras, with what made them."""

    source: str                          # "tracer" or "cycles"
    scene: dict                          # the reconstruction's scene dict
    truth_fine: np.ndarray               # the imaged volume, on ``fine_grid``
    fine_grid: VolumeGrid
    truth: np.ndarray                    # the imaged volume averaged onto the scene's grid
    clean: dict                          # camera -> physical image, upright, no gain or noise
    stderr: dict                         # camera -> the renderer's standard error (upright), or None
    images: dict                         # camera -> what the camera file holds: upright, gain, noise
    gains: dict                          # camera -> its gain (the first camera's 1)
    read_noise: dict                     # camera -> rms read noise, image units
    photons_per_unit: dict               # camera -> photons per image unit
    render_s: dict = field(default_factory=dict)     # camera -> rendering seconds (0 when cached)
    cached: dict = field(default_factory=dict)       # camera -> read from the cache
    phantom: str = ""                                # what was imaged (for reports)
    setup: Any = None                                # the caller's description of the set-up

    @property
    def cameras(self) -> list[str]:
        return [c["name"] for c in self.scene["camera"]]

    def renderer_noise_over_read_noise(self, camera: str) -> float:
        """rms of the renderer's error (as recorded, with the gain) over the read noise."""
        se = self.stderr.get(camera)
        if se is None:
            return float("nan")
        return float(np.sqrt(np.mean((self.gains[camera] * se) ** 2)) / self.read_noise[camera])

    def summary(self) -> dict:
        return {"source": self.source, "cameras": self.cameras, "render_s": self.render_s, "cached": self.cached,
                "gains": self.gains, "max": {n: float(self.images[n].max()) for n in self.cameras},
                "negative_pixels": {n: int((self.images[n] < 0).sum()) for n in self.cameras},
                "renderer_noise_over_read_noise": {n: self.renderer_noise_over_read_noise(n) for n in self.cameras},
                "read_noise": self.read_noise, "photons_per_unit": self.photons_per_unit}


def recorded(source: str, scene: dict, fine: np.ndarray, fine_grid: VolumeGrid, clean: dict, stderr: dict,
             gains: dict, seed: int, read_noise: float, peak_photons: float, render_s: dict,
             hits: dict) -> Recording:
    """The ``Recording`` of upright physical images ``clean``: gains and noise (``record``),
    seeded by ``seed``."""
    factor = fine_grid.shape[0] // int(scene["volume"]["shape"][0])
    images, read, ppu = _record_all(clean, gains, seed, read_noise, peak_photons)
    return Recording(source, scene, fine, fine_grid, downsample(fine, factor) if factor > 1 else fine, clean,
                     stderr, images, dict(gains), read, ppu, {n: (0.0 if hits[n] else render_s[n]) for n in clean},
                     dict(hits))


def _record_all(clean: dict, gains: dict, seed: int, read_noise: float, peak_photons: float):
    """(images, read noise, photons per unit) per camera: each of ``clean`` recorded (``record``),
    the cameras in order from one generator seeded by ``seed``."""
    rng = np.random.default_rng(seed)
    images, read, ppu = {}, {}, {}
    for name, y in clean.items():
        images[name], read[name], ppu[name] = record(y, gains[name], rng, read_noise, peak_photons)
    return images, read, ppu


def rerecord(rec: Recording, read_noise: float, peak_photons: float, seed: int) -> Recording:
    """``rec`` with its clean images recorded afresh (``record``): the same gains, other noise."""
    images, read, ppu = _record_all(rec.clean, rec.gains, seed, read_noise, peak_photons)
    return replace(rec, images=images, read_noise=read, photons_per_unit=ppu)


def record_with_tracer(scene: dict, fine: np.ndarray, fine_grid: VolumeGrid, gains: dict, samples: dict,
                       seed: int = 8, read_noise: float = 0.01, peak_photons: float = 5000.0,
                       cache_dir: Path | None = None) -> Recording:
    """Each camera of ``scene`` (a scene-file dict; the first is the reference) images
    ``fine`` by the tracer (``samples[camera]`` per pixel), then records it (``record``)."""
    clean, stderr, seconds, hits = {}, {}, {}, {}
    for k, cam in enumerate(scene["camera"]):
        name = cam["name"]
        y, se, seconds[name], hits[name] = trace(scene, name, fine, fine_grid, samples[name], seed + k, cache_dir)
        clean[name], stderr[name] = camera_file(y, cam), camera_file(se, cam)
    return recorded("tracer", scene, fine, fine_grid, clean, stderr, gains, seed, read_noise, peak_photons,
                    seconds, hits)


# -- camera files, as a user brings them --------------------------------------------------------

PNG_FULL_SCALE = 65535


def write_camera_files(rec: Recording, root: Path, formats: dict) -> tuple[Path, dict]:
    """``root/scene.toml`` naming ``root/images/<camera>.<ext>`` (``formats[camera]``: exr,
    tif or png) in ``[camera.measurement]``, and no ``[reconstruction]`` (the defaults): EXR
    and TIFF float32 with their negative pixels; a 16-bit PNG of integer counts, clipped at 0
    and scaled to full range, as a camera's own software writes one.  Returns the scene's
    path and each camera's gain in its file's units (the PNG's scale multiplies in)."""
    from ..backend.files.io import _oiio, write_image
    from ..backend.scene.scene import Scene
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    d = copy.deepcopy(rec.scene)
    d.pop("reconstruction", None)
    gains = dict(rec.gains)
    for cam in d["camera"]:
        name, ext = cam["name"], formats[cam["name"]]
        path = root / "images" / f"{name}.{ext}"
        img = rec.images[name]
        if ext == "png":
            scale = PNG_FULL_SCALE / float(img.max())
            counts = np.clip(np.rint(img * scale), 0, PNG_FULL_SCALE).astype(np.uint16)
            oiio = _oiio()
            out = oiio.ImageOutput.create(str(path))
            if out is None or not out.open(str(path), oiio.ImageSpec(counts.shape[1], counts.shape[0], 1, "uint16")) \
                    or not out.write_image(counts[:, :, None]) or out.close() is False:
                raise OSError(f"{path}: cannot write the 16-bit PNG ({oiio.geterror()})")
            gains[name] *= scale
        else:
            write_image(path, img)
        cam["measurement"] = {"image": f"images/{name}.{ext}"}
    scene_path = root / "scene.toml"
    scene_path.write_text(Scene.from_dict(d).to_toml())
    return scene_path, gains


# -- the three-camera set-up of the quality tests and studies -----------------------------------
# A plenoptic camera head-on (paper Table VI optics), single-lens cameras at −30° ("left") and
# +35° ("right") (Table VII optics), a 100 mm box on n³ voxels; the phantom voxelized at twice
# the grid's resolution (each fine voxel from 2³ midpoints of the analytic shapes).  The
# tracer's cameras differ in brightness per pixel by more than 10× (the plenoptic camera, the
# reference, is the dimmest).  The end-to-end tests (tests/quality) and ``study
# reconstruction`` use it.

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


def focused_single_lens(name: str, yaw_deg: float, distance: float = 300.0, pixels: int = 48,
                        field: float = 10.0, samples: int = 4) -> dict:
    """A single-lens camera (f = 30 mm, R = 11 mm) in focus at the origin from ``distance`` mm on
    +z, yawed about +y; ``field`` mm across the sensor at the origin; ``samples``² pillbox cells."""
    f = 30.0
    D = 1.0 / (1.0 / f - 1.0 / distance)
    a = math.radians(yaw_deg)
    return {"name": name, "kind": "single_lens", "position": [distance * math.sin(a), 0.0, distance * math.cos(a)],
            "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "lens": {"focal_length": f, "radius": 11.0},
            "detector": {"pixels": [pixels, pixels], "pitch": field * (D / distance) / pixels, "distance": D},
            "model": {"angular_basis": "pillbox", "angular_samples": [samples, samples]}}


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
    #: the plenoptic model's array-plane grid in detector pitches (docs/accuracy.md: ×2 costs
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
#: the 40³ version: a 400² plenoptic camera and two 160² single-lens cameras, read noise of 0.5 % and the
#: plenoptic camera's default model (slow tests and ``study reconstruction``; more tracer samples to keep
#: the tracer's noise below the read noise)
THREE_CAMERA_40 = Setup(n=40, plenoptic_pixels=400, single_pixels=160, plenoptic_spp=288, single_spp=128,
                        read_noise=0.005)


def fine_phantom(kind: str, setup: Setup) -> tuple[np.ndarray, VolumeGrid]:
    """The phantom on the grid refined by 2, each fine voxel from 2³ midpoints."""
    fine_grid = setup.grid.refined(2)
    return phantom(kind, fine_grid, supersample=2), fine_grid


def noise_seed(setup: Setup, kind: str) -> int:
    """Seed of the tracer and the noise for phantom ``kind`` (each phantom its own draws)."""
    return setup.seed * 1000 + sum(map(ord, kind))


def make_data(kind: str, setup: Setup = SMALL, cache_dir: Path | None = None) -> Recording:
    """Tracer images of phantom ``kind`` recorded by the set-up's cameras."""
    fine, fine_grid = fine_phantom(kind, setup)
    rec = record_with_tracer(setup.scene_dict(), fine, fine_grid, GAINS, setup.samples(), noise_seed(setup, kind),
                             setup.read_noise, setup.peak_photons, cache_dir)
    rec.phantom, rec.setup = kind, setup
    return rec


def make_cycles_data(kind: str, setup: Setup = SMALL, cache_dir: Path | None = None) -> Recording:
    """Cycles renders of phantom ``kind`` (upright, in the model's units: ``oracles/cycles_render.py``)
    recorded by single-lens cameras head-on and at ±30°."""
    from ..backend.scene.scene import Scene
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
    rec = recorded("cycles", d, fine, fine_grid, clean, {n: None for n in clean}, CYCLES_GAINS,
                   noise_seed(setup, kind), setup.read_noise, setup.peak_photons, seconds, hits)
    rec.phantom, rec.setup = kind, setup
    return rec


# -- small blobs on a dim flame: the resolution a reconstruction delivers ------------------------

#: where the blobs sit, as fractions of each axis (apart, and not on one camera's line of sight)
BLOB_POSITIONS = ((0.5, 0.5, 0.5), (0.3, 0.6, 0.65), (0.68, 0.35, 0.35))
#: the dim flame around them: its level inside a sphere of radius 30 % of the box
BLOB_BACKGROUND = 0.1


def blob_centres(setup: Setup) -> np.ndarray:
    """(3, 3) the blobs' centres in voxel indices of the set-up's grid."""
    return np.asarray(BLOB_POSITIONS) * (setup.n - 1)


def blob_phantom(setup: Setup) -> tuple[np.ndarray, VolumeGrid]:
    """Gaussian blobs of unit peak and σ = one voxel of the set-up's grid (cut at 4σ) on a dim
    sphere (``BLOB_BACKGROUND``, radius 30 % of the box), on the grid refined by 2."""
    grid = setup.grid
    fine_grid = grid.refined(2)
    X = np.meshgrid(*[a.centers for a in fine_grid.axes], indexing="ij")
    h = grid.voxel_size[0]
    fine = BLOB_BACKGROUND * (sum(x * x for x in X) <= (0.3 * BOX_MM) ** 2)
    for c in blob_centres(setup):
        mm = [float(np.interp(ci, np.arange(setup.n), ax.centers)) for ci, ax in zip(c, grid.axes)]
        r2 = sum((x - m) ** 2 for x, m in zip(X, mm)) / h ** 2
        fine = fine + np.where(r2 <= 16.0, np.exp(-0.5 * r2), 0.0)
    return fine, fine_grid


def make_blob_data(setup: Setup, cache_dir: Path | None = None, read_noise: float = 0.005) -> Recording:
    """Tracer images of ``blob_phantom`` by the set-up's cameras, recorded with the suite's
    gains, shot noise and ``read_noise`` of each camera's maximum."""
    fine, fine_grid = blob_phantom(setup)
    rec = record_with_tracer(setup.scene_dict(), fine, fine_grid, GAINS, setup.samples(), noise_seed(setup, "blobs"),
                             read_noise, setup.peak_photons, cache_dir)
    rec.phantom, rec.setup = "blobs", setup
    return rec


def blob_widths(volume: np.ndarray, setup: Setup) -> np.ndarray:
    """(3 blobs, 3 axes) FWHM in voxels along x, y, z through each blob's peak (the largest
    voxel within 2 of its centre), above the local background (the median over a shell of
    4–6 voxels around the peak)."""
    from ..backend.design.widths import axis_profiles
    vol = np.asarray(volume, np.float64)
    idx = np.indices(vol.shape)
    out = []
    for c in blob_centres(setup):
        i0 = np.round(c).astype(int)
        box = tuple(slice(max(k - 2, 0), k + 3) for k in i0)
        local = np.unravel_index(int(np.argmax(vol[box])), vol[box].shape)
        peak = tuple(int(s.start + p) for s, p in zip(box, local))
        d2 = sum((idx[k] - peak[k]) ** 2 for k in range(3))
        background = float(np.median(vol[(d2 >= 16) & (d2 <= 36)]))
        widths = axis_profiles(np.clip(vol - background, 0.0, None), peak, (1.0, 1.0, 1.0))
        out.append([w[0] for w in widths])
    return np.asarray(out)
