"""Occluders: planes across a camera's optical path that pass a fraction of the light
(paper §II-D, eq. 11).  An occluder multiplies the light field on its plane by its
transmission, the same for every angular cell: a port's slot or a window frame in front
of the main lens, a mesh or a bluff body between flame and lens, a coded mask between
the lens and the sensor (docs/model.md, "Occluders").

Coordinates are the camera frame's: ``(s, t)`` mm from the optical axis on a plane
perpendicular to it, ``s`` to the right and ``t`` up as seen from behind the camera
looking at the scene.  ``distance`` is signed: positive in front of the main lens (the
scene side), negative behind it (inside the camera).  The transmission is rasterized
onto the light-field grid of the plane with area weights (``rasterize``).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from .lightfield import Grid1D

#: the openings an occluder can have; ``invert`` turns an opening into a body
OCCLUDER_SHAPES = ("rectangle", "disc", "slit", "holes", "image")
#: samples per light-field pixel and axis of the area-weighted rasterization
RASTER_SAMPLES = 8
#: which of an occluder's fields each shape needs (an image's file: or its array, ``image``)
SHAPE_FIELDS = {"rectangle": ("size",), "disc": ("radius",), "slit": ("width",), "holes": ("radius", "pitch"),
                "image": ("size", "file")}


@dataclass(frozen=True)
class Occluder:
    """A plane ``distance`` mm from the main lens (signed: + scene side, − inside the camera)
    whose transmission is 1 inside its opening and 0 outside (``invert``: the other way
    round; ``image``: the image's values, 0 outside it).

    Shapes, in the occluder's own frame (centred at ``center``, turned by ``rotation``
    degrees counter-clockwise from +s toward +t): ``rectangle`` of ``size`` (width along
    s, height along t); ``disc`` of ``radius``; ``slit`` of ``width`` across the whole
    plane along t; ``holes``, round holes of ``radius`` on a square lattice of ``pitch``
    (within ``size`` when given, else everywhere); ``image``, a transmission image
    spanning ``size``, row 0 at the top (+t), column 0 on the left (−s)."""
    distance: float
    shape: str = "rectangle"
    size: tuple[float, float] | None = None
    radius: float | None = None
    width: float | None = None
    pitch: float | None = None
    file: str | None = None
    center: tuple[float, float] = (0.0, 0.0)
    rotation: float = 0.0
    invert: bool = False
    #: the transmission (rows, cols) in 0..1 of an image occluder made in code; else ``file``
    #: is read (relative to ``folder``, the scene file's) when the model is built
    image: np.ndarray | None = field(default=None, compare=False, repr=False)
    folder: str | None = field(default=None, compare=False, repr=False)

    def missing(self) -> str | None:
        """The first field this shape needs that is not given (None: all given)."""
        for key in SHAPE_FIELDS[self.shape]:
            if getattr(self, key) is None and not (key == "file" and self.image is not None):
                return key
        return None

    def _local(self, s, t):
        th = np.radians(self.rotation)
        c, sn = np.cos(th), np.sin(th)
        ds, dt = s - self.center[0], t - self.center[1]
        return c * ds + sn * dt, -sn * ds + c * dt

    def transmission(self, s, t) -> np.ndarray:
        """Transmission 0..1 at the points ``(s, t)`` of the plane (arrays, broadcast)."""
        x, y = self._local(np.asarray(s, float), np.asarray(t, float))
        missing = self.missing()
        if missing:
            raise ValueError(f"a {self.shape} occluder needs {missing}")
        size, radius = self.size or (0.0, 0.0), float(self.radius or 0.0)
        if self.shape == "rectangle":
            w, h = size
            open_ = ((np.abs(x) <= w / 2) & (np.abs(y) <= h / 2)).astype(float)
        elif self.shape == "disc":
            open_ = (x * x + y * y <= radius ** 2).astype(float)
        elif self.shape == "slit":
            open_ = (np.abs(x) <= float(self.width or 0.0) / 2).astype(float) + 0.0 * y
        elif self.shape == "holes":
            p = float(self.pitch or 1.0)
            ix, iy = np.round(x / p), np.round(y / p)
            inside = (x - ix * p) ** 2 + (y - iy * p) ** 2 <= radius ** 2
            if self.size is not None:
                inside &= (np.abs(ix * p) <= size[0] / 2) & (np.abs(iy * p) <= size[1] / 2)
            open_ = inside.astype(float)
        elif self.shape == "image":
            image = self.image if self.image is not None else read_transmission(str(self.file), self.folder)
            rows, cols = image.shape
            w, h = size
            c = np.floor((x / w + 0.5) * cols).astype(np.int64)
            r = np.floor((0.5 - y / h) * rows).astype(np.int64)
            inside = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
            open_ = np.where(inside, image[np.clip(r, 0, rows - 1), np.clip(c, 0, cols - 1)], 0.0)
        else:
            raise ValueError(f"occluder shape must be one of {OCCLUDER_SHAPES}, got {self.shape!r}")
        return 1.0 - open_ if self.invert else open_

    def rasterize(self, grid_s: Grid1D, grid_t: Grid1D, samples: int = RASTER_SAMPLES) -> np.ndarray:
        """(n_s, n_t) mean transmission over each pixel of the plane's grid: its open area
        fraction, from ``samples``² points per pixel (the centres of a regular sub-grid)."""
        sub = (np.arange(samples) + 0.5) / samples - 0.5
        ts = (grid_t.centers[:, None] + sub[None, :] * grid_t.pitch).ravel()
        out = np.empty((grid_s.n, grid_t.n))
        rows = max(1, 2_000_000 // (ts.size * samples))          # bounded temporaries
        for i0 in range(0, grid_s.n, rows):
            cs = grid_s.centers[i0:i0 + rows]
            ss = (cs[:, None] + sub[None, :] * grid_s.pitch).ravel()
            v = self.transmission(ss[:, None], ts[None, :])
            out[i0:i0 + cs.size] = v.reshape(cs.size, samples, grid_t.n, samples).mean(axis=(1, 3))
        return out


def plane_transmission(occluders, grid_s: Grid1D, grid_t: Grid1D) -> np.ndarray:
    """The product of the occluders' rasterized transmissions on one plane's grid."""
    out = np.ones((grid_s.n, grid_t.n))
    for o in occluders:
        out *= o.rasterize(grid_s, grid_t)
    return out


@dataclass(frozen=True)
class CodedMask:
    """The mask of a coded-mask camera: a transmission pattern ``distance_to_detector`` mm in
    front of the sensor, as large as the sensor.  The pattern is the image ``file`` or, without
    one, a random binary pattern of ``cells`` (cols, rows), each open with probability
    ``open_fraction`` (``numpy.random.default_rng(seed)``)."""
    distance_to_detector: float
    file: str | None = None
    cells: tuple[int, int] = (32, 32)
    seed: int = 0
    open_fraction: float = 0.5
    image: np.ndarray | None = field(default=None, compare=False, repr=False)     # as Occluder's
    folder: str | None = field(default=None, compare=False, repr=False)

    def pattern(self) -> np.ndarray:
        """(rows, cols) transmission 0..1: the image, or the random binary pattern."""
        if self.image is not None:
            return self.image
        if self.file is not None:
            return read_transmission(self.file, self.folder)
        cols, rows = self.cells
        return (np.random.default_rng(self.seed).random((rows, cols)) < self.open_fraction).astype(float)

    def occluder(self, detector_distance: float, sensor_size: tuple[float, float]) -> Occluder:
        """The mask as an occluder inside a camera whose sensor is ``detector_distance`` behind
        the lens."""
        return Occluder(distance=-(detector_distance - self.distance_to_detector), shape="image",
                        size=(float(sensor_size[0]), float(sensor_size[1])), file=self.file, folder=self.folder,
                        image=self.image if self.file is not None else self.pattern())


def read_transmission(file: str, folder: str | None) -> np.ndarray:
    """The transmission 0..1 in an image file (``file`` relative to ``folder``; an integer
    file's codes divided by its largest), or a one-line ``SceneError`` naming the file.  Read
    once per version of the file (read-only array)."""
    from pathlib import Path
    path = Path(file) if folder is None else Path(folder) / file
    try:
        st = path.stat()
        version = (st.st_mtime_ns, st.st_size)
    except OSError:
        version = None                          # the reader names what is wrong
    return _read_transmission(str(path), file, version)


@functools.lru_cache(maxsize=16)
def _read_transmission(path: str, file: str, version) -> np.ndarray:
    from ..files.io import FileFormatError, integer_bits, read_image
    from .errors import SceneError
    try:
        image = read_image(path).astype(np.float64)
        bits = integer_bits(path)
    except FileFormatError as e:
        raise SceneError(f"mask image {file!r}: {e}") from None
    if bits:
        image /= 2.0 ** bits - 1
    lo, hi = float(np.min(image)), float(np.max(image))
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo < 0 or hi > 1:
        raise SceneError(f"mask image {file!r}: transmission values from {lo:g} to {hi:g}; expected 0..1 (a float "
                         "image of 0..1, or an 8- or 16-bit grey image)")
    image.flags.writeable = False
    return image
