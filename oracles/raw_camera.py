"""A synthetic raw plenoptic camera: what a real one's files look like, made without the
project's model (test data, like ``mc_tracer.py``; also the demo's pictures).

No real raw files are available here, so this module makes them.  A ``RawCamera`` is a
camera of a scene-file dict whose microlens array sits on the sensor as a real one does:
turned by ``rotation`` (deg), shifted by ``offset`` (mm), maybe with a ``pitch`` and a main
lens–array distance off their nominal values, and the main lens's axis off the sensor's centre
(``detector_offset``) — the "Microlens arrays" convention of docs/model.md.  The independent Monte
Carlo tracer (``mc_tracer.render``) images through those true optics, with a second aperture
behind the main lens (``stop``, default ``barrel_stop``: a lens barrel, which the project's
model lacks) so that the
microimages vignette toward the sensor's corners as in a real camera:

* ``white``: a uniform diffuser filling the main lens (constant radiance on every ray through it);
* ``target``: a textured plane perpendicular to the axis at a known distance (random dots);
* ``flame``: a volume (the phantom at twice the grid's resolution, as elsewhere);
* ``dark``: no light.

Each exposure then goes through a raw sensor model (``Sensor``): per-pixel gain (PRNU), a
Bayer mosaic (``bayer``: RGGB, GRBG, GBRG or BGGR, the colour of the file's pixel (0, 0) first,
row by row) with channel responses per light source (white light in all three; the flame's
chemiluminescence mostly in green), photo-electrons with Poisson noise, a dark level plus a
fixed dark pattern, hot pixels (a large dark signal, in the dark frame too), dead pixels (no
response: one cluster and a few single ones, all inside lit microimages), Gaussian read noise,
12-bit quantization saturating at 4095, written as 16-bit TIFF through OpenImageIO with the
12 bits in the high bits (``value << 4``, as many 12-bit cameras write 16-bit files; ``shift=0``
writes them as they are).  ``truth`` holds what was made: the true array parameters, the true
microimage centres, the dead and hot pixel masks, the sensor's numbers.

Traced images are cached (``cache_dir``, keyed by everything they depend on) so that tests
do not retrace; the sensor's noise is drawn afresh, seeded, which is cheap.
"""
from __future__ import annotations

import copy
import hashlib
import inspect
import json
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import mc_tracer as mc

BAYER_PATTERNS = ("RGGB", "GRBG", "GBRG", "BGGR")
CHANNELS = "RGB"
#: the plenoptic camera of sample_scenes/paper_plenoptic_small.toml (paper Table VI optics,
#: 320² pixels of 32 µm: 6.3-pixel microimages)
SAMPLE_SCENE = Path(__file__).resolve().parents[1] / "sample_scenes" / "paper_plenoptic_small.toml"


@dataclass(frozen=True)
class Sensor:
    """The raw sensor: digital numbers (DN) of ``bits`` bits."""
    bits: int = 12
    shift: int = 4                      # written << shift into 16-bit files (0: as they are)
    dark_level: float = 64.0            # DN, the black level
    dark_pattern: float = 1.5           # DN rms: the dark frame's fixed pattern
    read_noise: float = 2.0             # DN rms
    gain: float = 0.4                   # DN per photo-electron
    prnu: float = 0.01                  # rms per-pixel gain
    hot_pixels: int = 12                # dark signal 300-2000 DN, in every frame
    dead_pixels: int = 8                # single dead pixels, inside lit microimages
    dead_cluster: tuple[int, int] = (4, 5)   # rows x cols of dead pixels on a lit microimage
    white_peak: float = 3000.0          # DN above the dark level of the white image's brightest site
    #: channel responses (R, G, B) to each light source, relative
    white_colour: tuple[float, float, float] = (0.62, 1.0, 0.48)
    flame_colour: tuple[float, float, float] = (0.06, 1.0, 0.18)
    target_colour: tuple[float, float, float] = (0.62, 1.0, 0.48)

    @property
    def full_scale(self) -> int:
        return (1 << self.bits) - 1


def bayer_sites(shape, pattern: str) -> np.ndarray:
    """(rows, cols) array of the colour letter ('R', 'G', 'B') of each site of the mosaic."""
    if pattern not in BAYER_PATTERNS:
        raise ValueError(f"unknown Bayer pattern {pattern!r}; expected one of {BAYER_PATTERNS}")
    rows, cols = shape
    tile = np.array(list(pattern)).reshape(2, 2)
    return np.tile(tile, ((rows + 1) // 2, (cols + 1) // 2))[:rows, :cols]


def random_dots(cell: float = 1.5, seed: int = 0):
    """A random-dot texture for ``mc_tracer.plane_radiance``: one disk of random radius
    (20-40 % of ``cell``) at a random place in each ``cell``-mm square, 1 on a 0.15 ground."""
    def texture(x, y):
        i, j = np.floor(x / cell).astype(np.int64), np.floor(y / cell).astype(np.int64)
        h = (i * 73856093) ^ (j * 19349663) ^ (seed * 83492791)
        r = [((h * k + 0x9E3779B9) % 1000003) / 1000003.0 for k in (7919, 104729, 1299709)]
        cx, cy = (i + 0.3 + 0.4 * r[0]) * cell, (j + 0.3 + 0.4 * r[1]) * cell
        rad = cell * (0.2 + 0.2 * r[2])
        return np.where((x - cx) ** 2 + (y - cy) ** 2 <= rad * rad, 1.0, 0.15)
    return texture


def barrel_stop(cam: dict) -> tuple[float, float]:
    """A lens barrel for ``mc_tracer.render(stop=...)``: a circular stop 5/14 of the way from the
    main lens to its image plane (the array, or a single lens's detector), wide enough that the
    vignetting starts half way out to the sensor's edge (Table VI optics: 40 mm behind the lens,
    radius 3.79 mm; the corner microimages lose about 28 % of their light)."""
    R = float(cam["lens"]["radius"])
    mla = cam.get("microlens_array")
    D = float(mla["distance_from_lens"]) if mla else float(cam["detector"]["distance"])
    total = D + (float(mla["distance_to_detector"]) if mla else 0.0)
    half = max(int(n) for n in cam["detector"]["pixels"]) * float(cam["detector"]["pitch"]) / 2 * D / total
    z = D * 5 / 14
    return z, R * (1 - z / D) + 0.5 * (z / D) * half


def _load(scene) -> dict:
    if isinstance(scene, dict):
        return copy.deepcopy(scene)
    import tomllib
    with open(scene, "rb") as fh:
        return tomllib.load(fh)


def write_tiff16(path, data: np.ndarray):
    """A one-channel 16-bit TIFF of ``data`` (rows, cols), through a temporary file."""
    import OpenImageIO as oiio
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.ascontiguousarray(np.asarray(data, dtype=np.uint16)[:, :, None])
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tif")
    os.close(fd)
    try:
        out = oiio.ImageOutput.create(tmp)
        spec = oiio.ImageSpec(arr.shape[1], arr.shape[0], 1, "uint16")
        spec.attribute("Software", "flame_tomography oracles/raw_camera.py")
        if not (out.open(tmp, spec) and out.write_image(arr)) or out.close() is False:
            raise OSError(f"{path}: cannot write ({out.geterror()})")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_tiff16(path) -> np.ndarray:
    """The (rows, cols) uint16 array of a file ``write_tiff16`` wrote."""
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"{path}: {oiio.geterror()}")
    try:
        return np.asarray(inp.read_image("uint16"))[:, :, 0]
    finally:
        inp.close()


@dataclass
class RawCamera:
    """Camera ``camera`` of ``scene`` (a scene-file dict or path; default: the small Table VI
    plenoptic camera) as a real camera records it.  The scene's values are the nominal ones a
    user starts from; ``rotation``, ``offset``, ``pitch`` (the true lattice pitch; None: the
    nominal), ``distance_from_lens`` (true main lens–array distance; None: nominal) and
    ``detector_offset`` are the truth the tracer images with.  ``samples``: tracer samples per
    (pixel, lenslet) pair of each kind of image.  ``noise_seed``: the exposures' photon and read
    noise draws (None: from ``seed``); the tracing and the sensor's fixed patterns (PRNU, dark
    pattern, hot and dead pixels) stay those of ``seed``, so that noise realizations pair."""
    scene: dict | str | Path = SAMPLE_SCENE
    camera: str = "plenoptic"
    rotation: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)
    pitch: float | None = None
    distance_from_lens: float | None = None
    detector_offset: tuple[float, float] = (0.0, 0.0)
    bayer: str | None = "RGGB"                        # None: a monochrome sensor
    seed: int = 0
    sensor: Sensor = field(default_factory=Sensor)
    stop: tuple[float, float] | str | None = "auto"   # (mm behind the main lens, radius mm); None: none
    samples: dict = field(default_factory=lambda: {"white": 256, "target": 64, "flame": 128})
    cache_dir: str | Path | None = None
    noise_seed: int | None = None

    def __post_init__(self):
        self.nominal_scene = _load(self.scene)
        cams = {c["name"]: c for c in self.nominal_scene["camera"]}
        if self.camera not in cams:
            raise KeyError(f"no camera {self.camera!r} in the scene; it has {sorted(cams)}")
        if self.bayer is not None and self.bayer not in BAYER_PATTERNS:
            raise ValueError(f"unknown Bayer pattern {self.bayer!r}; expected one of {BAYER_PATTERNS}")
        cam = copy.deepcopy(cams[self.camera])
        if any(self.detector_offset):
            cam["detector"]["offset"] = [float(v) for v in self.detector_offset]
        mla = cam.get("microlens_array")
        if mla is not None:
            self.nominal_pitch = float(mla.get("pitch", 2 * mla["radius"]))
            mla["rotation"] = float(self.rotation)
            mla["offset"] = [float(v) for v in self.offset]
            if self.pitch is not None:
                mla["pitch"] = float(self.pitch)
            if self.distance_from_lens is not None:
                mla["distance_from_lens"] = float(self.distance_from_lens)
        self.true_camera = cam
        if self.stop == "auto":
            self.stop = barrel_stop(cam)
        self.true_scene = dict(copy.deepcopy(self.nominal_scene),
                               camera=[cam if c["name"] == self.camera else copy.deepcopy(c)
                                       for c in self.nominal_scene["camera"]])
        cols, rows = (int(n) for n in cam["detector"]["pixels"])
        self.shape = (rows, cols)
        self._exposures = 0
        s = self.sensor
        if s.bits + s.shift > 16:
            raise ValueError(f"{s.bits} bits shifted by {s.shift} do not fit a 16-bit file")
        rng = np.random.default_rng([self.seed, 1])         # the sensor's fixed patterns
        self._prnu = 1.0 + s.prnu * rng.standard_normal(self.shape)
        self._dark_pattern = s.dark_pattern * rng.standard_normal(self.shape)
        self._hot = np.zeros(self.shape, bool)
        self._hot.flat[rng.choice(rows * cols, s.hot_pixels, replace=False)] = True
        self._hot_signal = np.where(self._hot, rng.uniform(300.0, 2000.0, self.shape), 0.0)
        self._dead = None                 # placed on lit microimages once the white image is traced
        self._scale: float | None = None  # photo-electrons per model unit (from the white image)
        self._memo: dict = {}

    # -- the truth ------------------------------------------------------------------
    @property
    def truth(self) -> dict:
        """What was made: the true array parameters, the true microimage centres (row, col)
        and each one's focal length, the dead and hot pixel masks, the sensor."""
        cam = self.true_camera
        out = {"camera": self.camera, "bayer": self.bayer, "sensor": asdict(self.sensor), "stop": self.stop,
               "detector_offset": tuple(float(v) for v in cam["detector"].get("offset", (0.0, 0.0))),
               "dead": self.dead_mask, "hot": self._hot.copy(), "prnu": self._prnu.copy(),
               "dark_level": self.sensor.dark_level, "scene": copy.deepcopy(self.true_scene)}
        mla = cam.get("microlens_array")
        if mla is not None:
            centres, focal = self.microimage_centres()
            out |= {"rotation": float(mla["rotation"]), "offset": tuple(mla["offset"]),
                    "pitch": float(mla.get("pitch", 2 * mla["radius"])), "nominal_pitch": self.nominal_pitch,
                    "distance_from_lens": float(mla["distance_from_lens"]),
                    "distance_to_detector": float(mla["distance_to_detector"]),
                    "microimage_pitch_px": float(mla.get("pitch", 2 * mla["radius"])) * self._mag()
                    / float(cam["detector"]["pitch"]),
                    "centres": centres, "focal_lengths": focal}
        return out

    def _mag(self) -> float:
        mla = self.true_camera["microlens_array"]
        return (mla["distance_from_lens"] + mla["distance_to_detector"]) / mla["distance_from_lens"]

    def microimage_centres(self):
        """((n, 2) (row, col), (n,) focal lengths) of the lenslets whose microimage centre (the
        chief ray through the main lens's centre) lies on the sensor (docs/model.md "Microlens arrays")."""
        cam = self.true_camera
        rows, cols = self.shape
        p = float(cam["detector"]["pitch"])
        ds, dt = cam["detector"].get("offset", (0.0, 0.0))
        mag = self._mag()
        half = max(rows, cols) * p / 2
        c, f = mc.lenslet_centres(cam, half / mag + p, (ds / mag, dt / mag))
        s, t = c[:, 0] * mag - ds, c[:, 1] * mag - dt
        rc = np.stack([(rows - 1) / 2 + t / p, (cols - 1) / 2 - s / p], axis=1)
        on = (rc[:, 0] >= -0.5) & (rc[:, 0] <= rows - 0.5) & (rc[:, 1] >= -0.5) & (rc[:, 1] <= cols - 0.5)
        return rc[on], f[on]

    @property
    def dead_mask(self) -> np.ndarray:
        if self._dead is None:
            self._place_dead(self.traced("white"))
        assert self._dead is not None
        return self._dead.copy()

    def _place_dead(self, white: np.ndarray):
        """A cluster centred on a lit microimage pixel (above half the peak; the cluster, wider
        than a microimage, also covers dark pixels around it) and single dead pixels on lit
        pixels, away from the sensor's edge and from the hot pixels."""
        s, rng = self.sensor, np.random.default_rng([self.seed, 2])
        lit = (white > 0.5 * white.max()) & ~self._hot
        lit[:8], lit[-8:], lit[:, :8], lit[:, -8:] = False, False, False, False
        dead = np.zeros(self.shape, bool)
        r0, c0 = np.argwhere(lit)[rng.integers(lit.sum())]
        h, w = s.dead_cluster
        dead[r0 - h // 2:r0 - h // 2 + h, c0 - w // 2:c0 - w // 2 + w] = True
        dead &= ~self._hot
        free = np.flatnonzero(lit & ~dead)
        dead.flat[rng.choice(free, s.dead_pixels, replace=False)] = True
        self._dead = dead

    # -- tracing (cached) -------------------------------------------------------------
    def _cached(self, kind: str, parts, make) -> np.ndarray:
        """``make()``, kept in memory and, with ``cache_dir``, on disk under a hash of everything
        the traced image depends on (the optics, the stop, the samples, the seed, ``parts``, the
        tracer's code and the target's texture; not the sensor's, which is applied afterwards)."""
        h = hashlib.sha256(json.dumps([kind, self.true_camera, self.stop, self.samples.get(kind), self.seed,
                                       parts], sort_keys=True, default=str).encode())
        h.update(Path(mc.__file__).read_bytes())
        h.update(inspect.getsource(random_dots).encode())
        key = f"raw_{kind}_{h.hexdigest()[:20]}"
        if key in self._memo:
            return self._memo[key]
        path = None if self.cache_dir is None else Path(self.cache_dir) / f"{key}.npy"
        if path is not None and path.is_file():
            out = np.load(path)
        else:
            out = make()
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(path.stem + ".partial.npy")
                np.save(tmp, out)
                tmp.replace(path)
        self._memo[key] = out
        return out

    def traced(self, kind: str, distance: float | None = None, volume=None, grid=None, cell: float = 1.5) -> np.ndarray:
        """The tracer's image (rows, cols), model units, before the sensor: ``kind`` "white",
        "target" (a plane ``distance`` mm in front of the main lens showing ``random_dots(cell)``)
        or "flame" (``volume`` on ``grid``, a ``VolumeGrid``-like object with shape, voxel_size,
        center)."""
        spp, seed = self.samples[kind], self.seed * 100 + {"white": 1, "target": 2, "flame": 3}[kind]
        scene = {"volume": self.true_scene["volume"], "camera": [self.true_camera]}
        if kind == "white":
            return self._cached(kind, [], lambda: mc.render(
                scene, self.camera, None, spp, seed, radiance=mc.uniform_radiance(), stop=self.stop)[0])
        if kind == "target":
            assert distance is not None and distance > 0
            tex = random_dots(cell, seed=self.seed)
            return self._cached(kind, [distance, cell], lambda: mc.render(
                scene, self.camera, None, spp, seed, radiance=mc.plane_radiance(distance, tex), stop=self.stop)[0])
        vol = np.ascontiguousarray(volume, np.float64)
        table, block = _cropped(vol, grid)
        key = hashlib.sha256(block.tobytes()).hexdigest()[:16]
        return self._cached(kind, [table, key], lambda: mc.render(
            {"volume": table, "camera": [self.true_camera]}, self.camera, block, spp, seed, stop=self.stop)[0])

    # -- the sensor ---------------------------------------------------------------------
    def electrons_per_unit(self) -> float:
        """The exposure of every image: the white image's brightest site at ``white_peak`` DN."""
        if self._scale is None:
            white = self.traced("white")
            colour = self._colour("white")
            self._scale = self.sensor.white_peak / self.sensor.gain / float((white * colour * self._prnu).max())
        return self._scale

    def _colour(self, source: str) -> np.ndarray:
        resp = getattr(self.sensor, f"{source}_colour")
        if self.bayer is None:
            return np.full(self.shape, resp[1])
        sites = bayer_sites(self.shape, self.bayer)
        return np.select([sites == c for c in CHANNELS], [float(r) for r in resp])

    def expose(self, image: np.ndarray | None, source: str = "white", exposure: float = 1.0) -> np.ndarray:
        """The raw frame (rows, cols) uint16 as written (``<< shift``) of ``image`` (model units;
        None: a dark frame) at ``exposure`` times the white image's exposure."""
        s = self.sensor
        rng = np.random.default_rng([self.seed, 3, self._exposures] if self.noise_seed is None
                                    else [self.seed, 3, self._exposures, self.noise_seed, 1])
        self._exposures += 1
        dn = s.dark_level + self._dark_pattern + self._hot_signal
        if image is not None:
            e = np.clip(image, 0, None) * (self.electrons_per_unit() * exposure) * self._prnu * self._colour(source)
            e[self.dead_mask] = 0.0
            dn = dn + s.gain * rng.poisson(e)
        dn = dn + s.read_noise * rng.standard_normal(self.shape)
        raw = np.clip(np.rint(dn), 0, s.full_scale).astype(np.uint16)
        return (raw << s.shift).astype(np.uint16)

    def _write(self, raw: np.ndarray, path) -> np.ndarray:
        if path is not None:
            write_tiff16(path, raw)
        return raw

    # -- the images -----------------------------------------------------------------------
    def white(self, path=None) -> np.ndarray:
        """A white image: a uniform diffuser over the main lens, brightest site ``white_peak`` DN."""
        return self._write(self.expose(self.traced("white"), "white"), path)

    def dark(self, path=None) -> np.ndarray:
        """A dark frame: the lens capped, the same exposure time."""
        return self._write(self.expose(None), path)

    def target(self, path=None, distance_mm: float = 828.0, peak: float = 2500.0, cell: float = 1.5) -> np.ndarray:
        """The random-dot target plane (``random_dots(cell)``) ``distance_mm`` in front of the main
        lens, brightest site about ``peak`` DN above the dark level."""
        y = self.traced("target", distance=float(distance_mm), cell=cell)
        return self._write(self.expose(y, "target", self._exposure(y, "target", peak)), path)

    def flame(self, volume, path=None, grid=None, peak: float = 2500.0) -> np.ndarray:
        """The flame ``volume`` (on ``grid``: default the scene's volume refined by 2 when the
        volume is twice its shape, else the scene's), brightest site about ``peak`` DN."""
        grid = grid if grid is not None else _scene_grid(self.true_scene, np.shape(volume))
        y = self.traced("flame", volume=volume, grid=grid)
        return self._write(self.expose(y, "flame", self._exposure(y, "flame", peak)), path)

    def _exposure(self, y, source, peak) -> float:
        top = float((np.clip(y, 0, None) * self._colour(source) * self._prnu).max())
        return peak / self.sensor.gain / (self.electrons_per_unit() * top) if top > 0 else 1.0


@dataclass(frozen=True)
class _Grid:
    shape: tuple
    voxel_size: tuple
    center: tuple


def _scene_grid(scene: dict, shape) -> _Grid:
    """The scene's volume grid, refined to ``shape`` (a whole factor) when the volume is finer."""
    vol = scene["volume"]
    base = np.asarray(vol["shape"], int)
    k = np.asarray(shape, int) // base
    if not np.all(k * base == np.asarray(shape)) or len(set(k.tolist())) != 1:
        raise ValueError(f"a volume of shape {tuple(shape)} is not the scene's {tuple(base)} refined by a whole factor")
    return _Grid(tuple(int(n) for n in shape), tuple(float(v) / k[0] for v in vol["voxel_size"]),
                 tuple(float(c) for c in vol.get("center", (0.0, 0.0, 0.0))))


def _cropped(volume: np.ndarray, grid) -> tuple[dict, np.ndarray]:
    """(the tracer's [volume] table, the block) cut to the box of the non-zero voxels."""
    nz = np.argwhere(volume != 0)
    if nz.size == 0:
        raise ValueError("the volume is empty (all zero)")
    lo, hi = nz.min(axis=0), nz.max(axis=0)
    block = np.ascontiguousarray(volume[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1, lo[2]:hi[2] + 1], np.float64)
    vs = np.asarray(grid.voxel_size, float)
    centre = np.asarray(grid.center, float) + ((lo + hi) / 2 - (np.asarray(grid.shape) - 1) / 2) * vs
    return {"shape": list(block.shape), "voxel_size": vs.tolist(), "center": centre.tolist()}, block



def demo_picture(camera: RawCamera, scale: int = 1, zoom: int = 4, crop: int = 40) -> np.ndarray:
    """(rows, cols) uint8: the raw white frame (dark level off, the Bayer mosaic left in;
    ``scale`` screen pixels per sensor pixel) beside two ``crop``-pixel corners of it ``zoom``
    times enlarged — the sensor's top-left corner (cat's-eye microimages of the lens barrel)
    and the dead-pixel cluster (docs/development.md "The synthetic raw camera")."""
    s = camera.sensor
    raw = (camera.white() >> s.shift).astype(float) - s.dark_level
    grey = np.clip(raw / np.percentile(raw, 99.5), 0, 1)
    rows, cols = grey.shape
    dead = camera.dead_mask
    near = sum(np.roll(np.roll(dead, i, 0), j, 1) for i in (-1, 0, 1) for j in (-1, 0, 1))
    r0, c0 = np.unravel_index(np.argmax(near * dead), dead.shape)       # inside the cluster
    r0, c0 = int(np.clip(r0 - crop // 2, 0, rows - crop)), int(np.clip(c0 - crop // 2, 0, cols - crop))
    big = [np.kron(g, np.ones((zoom, zoom))) for g in (grey[:crop, :crop], grey[r0:r0 + crop, c0:c0 + crop])]
    side = np.concatenate([big[0], np.ones((zoom, big[0].shape[1])), big[1]], axis=0)
    full = np.kron(grey, np.ones((scale, scale)))
    h = max(full.shape[0], side.shape[0])
    pad = [np.pad(a, ((0, h - a.shape[0]), (0, 0)), constant_values=1.0) for a in (full, side)]
    out = np.concatenate([pad[0], np.ones((h, zoom)), pad[1]], axis=1)
    return (out * 255).astype(np.uint8)


if __name__ == "__main__":          # python -m flame_tomography.oracles.raw_camera docs/img/raw_white.png
    import sys

    import cv2
    pic = demo_picture(RawCamera(rotation=0.3, offset=(0.004, -0.003), detector_offset=(0.02, -0.01), pitch=0.2002,
                                 seed=3))
    cv2.imwrite(sys.argv[1] if len(sys.argv) > 1 else "raw_white.png", pic)
