"""Scene files: TOML in millimetres, every field validated (README, "Scene files").

A bad file raises ``SceneError`` naming the key, the value and what was
expected; an unknown key (a typo) is an error, never a silent default.
"""
from __future__ import annotations

import copy
import difflib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cameras import CAMERA_KINDS, Camera, GeometryError, MicrolensArray, ModelSettings
from .lightfield import ANGULAR_BASES
from .volume import PHANTOMS, VolumeGrid


class SceneError(ValueError):
    """An invalid scene: the message names the key, the value and what was expected."""


_MISSING = object()


class _Section:
    """Typed reads from one TOML table; ``done()`` rejects keys nobody read."""

    def __init__(self, data, path: str):
        if not isinstance(data, dict):
            raise SceneError(f"{path}: expected a table, got {data!r}")
        self.data, self.path, self.seen = data, path, set()

    def _get(self, key, default):
        self.seen.add(key)
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise SceneError(f"{self.path}.{key}: missing (required)")
        return default

    def _fail(self, key, value, expected):
        raise SceneError(f"{self.path}.{key} = {value!r}: expected {expected}")

    def number(self, key, default=_MISSING, *, positive=False, nonnegative=False, nonzero=False):
        v = self._get(key, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self._fail(key, v, "a finite number")
        if positive and v <= 0:
            self._fail(key, v, "a number > 0")
        if nonnegative and v < 0:
            self._fail(key, v, "a number >= 0")
        if nonzero and v == 0:
            self._fail(key, v, "a non-zero number")
        return float(v)

    def integer(self, key, default=_MISSING, *, minimum=None):
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            self._fail(key, v, "an integer")
        if minimum is not None and v < minimum:
            self._fail(key, v, f"an integer >= {minimum}")
        return int(v)

    def vector(self, key, n, default=_MISSING, *, kind=float, positive=False):
        v = self._get(key, default)
        what = f"a list of {n} {'positive ' if positive else ''}{'integers' if kind is int else 'numbers'}"
        if not isinstance(v, (list, tuple)) or len(v) != n:
            self._fail(key, v, what)
        for e in v:
            if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e):
                self._fail(key, v, what)
            if kind is int and not isinstance(e, int):
                self._fail(key, v, what)
            if positive and e <= 0:
                self._fail(key, v, what)
        return tuple(kind(e) for e in v)

    def numbers(self, key, default=_MISSING, *, positive=False):
        v = self._get(key, default)
        if not isinstance(v, (list, tuple)) or not v:
            self._fail(key, v, "a non-empty list of numbers")
        return self.vector(key, len(v), positive=positive)

    def choice(self, key, options, default=_MISSING):
        v = self._get(key, default)
        if v not in options:
            self._fail(key, v, "one of " + ", ".join(repr(o) for o in options))
        return v

    def string(self, key, default=_MISSING):
        v = self._get(key, default)
        if v is not None and not isinstance(v, str):
            self._fail(key, v, "a string")
        return v

    def boolean(self, key, default=_MISSING):
        v = self._get(key, default)
        if not isinstance(v, bool):
            self._fail(key, v, "true or false")
        return v

    def table(self, key, default=_MISSING):
        v = self._get(key, default)
        if v is None:
            return None
        return _Section(v, f"{self.path}.{key}")

    def done(self):
        for key in self.data:
            if key not in self.seen:
                close = difflib.get_close_matches(key, sorted(self.seen), n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                known = ", ".join(sorted(self.seen))
                raise SceneError(f"{self.path}.{key}: unknown key{hint}; known keys: {known}")


# --------------------------------------------------------------------------

@dataclass
class PhantomSpec:
    kind: str | None = "torch"
    file: str | None = None
    supersample: int = 2


@dataclass
class ReconstructionSettings:
    iterations: int = 100
    beta: float = 1e-3
    l1: float = 0.0
    potential: str = "quadratic"
    delta: float = 0.01
    subsets: int = 1
    estimate_gains: bool = True


@dataclass
class Measurement:
    image: str | None = None
    weights: str | None = None
    bayer: str | None = None


POTENTIALS = ("quadratic", "huber", "fair")
BAYER_CHANNELS = ("red", "green", "blue")


def _parse_volume(d) -> VolumeGrid:
    sec = _Section(d, "volume")
    shape = sec.vector("shape", 3, kind=int, positive=True)
    size = sec.vector("voxel_size", 3, positive=True)
    center = sec.vector("center", 3, (0.0, 0.0, 0.0))
    sec.done()
    return VolumeGrid(shape, size, center)


def _parse_phantom(d) -> PhantomSpec:
    if d is None:
        return PhantomSpec()
    sec = _Section(d, "phantom")
    file = sec.string("file", None)
    kind = None if file else sec.choice("kind", tuple(sorted(PHANTOMS)), "torch")
    spec = PhantomSpec(kind, file, sec.integer("supersample", 2, minimum=1))
    sec.done()
    return spec


def _parse_camera(d, index) -> tuple[Camera, Measurement]:
    sec = _Section(d, f"camera[{index}]")
    name = sec.string("name")
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        sec._fail("name", name, "a non-empty name of letters, digits, '_' or '-'")
    sec.path = f"camera[{name}]"
    kind = sec.choice("kind", ("single_lens", "plenoptic"))
    position = sec.vector("position", 3)
    look_at = sec.vector("look_at", 3)
    up = sec.vector("up", 3, (0.0, 1.0, 0.0))
    fwd = np.subtract(look_at, position)
    if np.linalg.norm(fwd) == 0:
        sec._fail("look_at", list(look_at), "a point different from position")
    if np.linalg.norm(np.cross(fwd, up)) < 1e-9 * np.linalg.norm(fwd) * max(np.linalg.norm(up), 1e-300):
        sec._fail("up", list(up), "a direction not parallel to look_at - position")

    lens = sec.table("lens")
    f = lens.number("focal_length", positive=True)
    radius = lens.number("radius", positive=True)
    lens.done()

    det = sec.table("detector")
    pixels = det.vector("pixels", 2, kind=int, positive=True)
    pitch = det.number("pitch", positive=True)
    distance = None
    mla = None
    if kind == "single_lens":
        distance = det.number("distance", positive=True)
        if "microlens_array" in d:
            sec._fail("microlens_array", d["microlens_array"], "no microlens_array for a single_lens camera "
                      "(use kind = \"plenoptic\")")
    det.done()
    if kind == "plenoptic":
        m = sec.table("microlens_array")
        mla = MicrolensArray(
            distance_from_lens=m.number("distance_from_lens", positive=True),
            distance_to_detector=m.number("distance_to_detector", positive=True),
            radius=m.number("radius", positive=True),
            focal_lengths=m.numbers("focal_lengths", positive=True),
            pattern=m.choice("pattern", ("hex", "rect"), "hex"),
            pitch=m.number("pitch", None, positive=True),
        )
        if mla.pitch is not None and mla.pitch < 2 * mla.radius:
            m._fail("pitch", mla.pitch, f"a pitch >= 2 * radius = {2 * mla.radius} (lenslets would overlap)")
        m.done()
    mod = sec.table("model", {})
    samples = mod.vector("angular_samples", 2, (8, 8), kind=int, positive=True)
    settings = ModelSettings(mod.choice("angular_basis", ANGULAR_BASES, "pillbox"), samples,
                             mod.number("array_pitch", None, positive=True),
                             mod.integer("rotation_oversample", ModelSettings.rotation_oversample, minimum=1))
    mod.done()
    meas_sec = sec.table("measurement", None)
    meas = Measurement()
    if meas_sec is not None:
        meas = Measurement(meas_sec.string("image", None), meas_sec.string("weights", None),
                           meas_sec.choice("bayer", BAYER_CHANNELS + (None,), None))
        meas_sec.done()
    sec.done()
    common = dict(name=name, position=position, look_at=look_at, up=up, focal_length=f, lens_radius=radius,
                  pixels=pixels, pitch=pitch, model=settings)
    extra = dict(detector_distance=distance) if kind == "single_lens" else dict(microlens_array=mla)
    cam = CAMERA_KINDS[kind](**common, **extra)
    return cam, meas


def _parse_reconstruction(d) -> ReconstructionSettings:
    if d is None:
        return ReconstructionSettings()
    sec = _Section(d, "reconstruction")
    r = ReconstructionSettings(
        iterations=sec.integer("iterations", 100, minimum=1),
        beta=sec.number("beta", 1e-3, nonnegative=True),
        l1=sec.number("l1", 0.0, nonnegative=True),
        potential=sec.choice("potential", POTENTIALS, "quadratic"),
        delta=sec.number("delta", 0.01, positive=True),
        subsets=sec.integer("subsets", 1, minimum=1),
        estimate_gains=sec.boolean("estimate_gains", True),
    )
    sec.done()
    return r


@dataclass
class Scene:
    """A validated scene: the volume grid, the cameras, and what to image or reconstruct."""

    volume: VolumeGrid
    cameras: list[Camera]
    phantom: PhantomSpec = field(default_factory=PhantomSpec)
    reconstruction: ReconstructionSettings = field(default_factory=ReconstructionSettings)
    measurements: dict[str, Measurement] = field(default_factory=dict)
    source: dict = field(default_factory=dict, repr=False)
    base_dir: Path = field(default_factory=Path.cwd)

    @staticmethod
    def load(path) -> "Scene":
        path = Path(path)
        if not path.exists():
            raise SceneError(f"scene file {str(path)!r} does not exist")
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as e:
            raise SceneError(f"{path}: not valid TOML: {e}") from None
        return Scene.from_dict(data, base_dir=path.parent)

    @staticmethod
    def from_dict(data: dict, base_dir=None) -> "Scene":
        top = _Section(data, "scene")
        volume = _parse_volume(top._get("volume", _MISSING))
        phantom = _parse_phantom(top._get("phantom", None))
        cams_raw = top._get("camera", _MISSING)
        if not isinstance(cams_raw, list) or not cams_raw:
            top._fail("camera", cams_raw, "one or more [[camera]] tables")
        cameras, meas = [], {}
        for i, c in enumerate(cams_raw):
            cam, m = _parse_camera(c, i)
            if cam.name in meas:
                raise SceneError(f"camera[{i}].name = {cam.name!r}: expected a unique name (used twice)")
            cameras.append(cam)
            meas[cam.name] = m
        recon = _parse_reconstruction(top._get("reconstruction", None))
        top.done()
        scene = Scene(volume, cameras, phantom, recon, meas, copy.deepcopy(data),
                      Path(base_dir) if base_dir is not None else Path.cwd())
        for cam in cameras:
            scene._check_geometry(cam)
        return scene

    def _check_geometry(self, cam: Camera):
        """Physical sanity that the parser cannot see field by field."""
        where = f"camera[{cam.name}]"
        if cam.kind == "plenoptic":
            m = cam.microlens_array
            if any(abs(fl) < 1e-12 for fl in m.focal_lengths):
                raise SceneError(f"{where}.microlens_array.focal_lengths: a focal length of zero")
        from .rotation import look_at_rotation
        R = look_at_rotation(cam.position, cam.look_at, cam.up)
        rel = self.volume.corners() - np.asarray(cam.position)
        depth = -(rel @ R[:, 2])  # distance in front of the lens along the view axis
        if np.min(depth) <= 0:
            raise SceneError(f"{where}.position = {list(cam.position)}: the volume reaches behind the "
                             f"main lens (nearest corner {np.min(depth):.3g} mm in front); move the "
                             f"camera away from the volume")

    # -- access ---------------------------------------------------------------
    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def camera(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise SceneError(f"no camera named {name!r}; the scene has {self.camera_names}")

    def system_model(self, name: str, backend: str = "opencl", device=None):
        from .system import SystemModel
        try:
            return SystemModel(self.camera(name), self.volume, backend=backend, device=device)
        except GeometryError as e:
            raise SceneError(str(e)) from None

    def resolve(self, path: str) -> Path:
        p = Path(path)
        return p if p.is_absolute() else self.base_dir / p

    def to_dict(self) -> dict:
        """A plain dict in the scene-file schema (round-trips through ``from_dict``)."""
        v = self.volume
        out = {"volume": {"shape": list(v.shape), "voxel_size": list(v.voxel_size), "center": list(v.center)}}
        ph = self.phantom
        out["phantom"] = ({"file": ph.file} if ph.file else {"kind": ph.kind}) | {"supersample": ph.supersample}
        cams = []
        for c in self.cameras:
            d = {"name": c.name, "kind": c.kind, "position": list(c.position), "look_at": list(c.look_at),
                 "up": list(c.up), "lens": {"focal_length": c.focal_length, "radius": c.lens_radius},
                 "detector": {"pixels": list(c.pixels), "pitch": c.pitch}}
            if c.kind == "single_lens":
                d["detector"]["distance"] = c.detector_distance
            else:
                m = c.microlens_array
                d["microlens_array"] = {"distance_from_lens": m.distance_from_lens,
                                        "distance_to_detector": m.distance_to_detector,
                                        "radius": m.radius, "focal_lengths": list(m.focal_lengths),
                                        "pattern": m.pattern}
                if m.pitch is not None:
                    d["microlens_array"]["pitch"] = m.pitch
            d["model"] = {"angular_basis": c.model.angular_basis,
                          "angular_samples": list(c.model.angular_samples)}
            if c.model.array_pitch is not None:
                d["model"]["array_pitch"] = c.model.array_pitch
            d["model"]["rotation_oversample"] = c.model.rotation_oversample
            meas = self.measurements.get(c.name)
            if meas is not None:
                md = {k: getattr(meas, k) for k in ("image", "weights", "bayer") if getattr(meas, k)}
                if md:
                    d["measurement"] = md
            cams.append(d)
        out["camera"] = cams
        r = self.reconstruction
        out["reconstruction"] = {"iterations": r.iterations, "beta": r.beta, "l1": r.l1,
                                 "potential": r.potential, "delta": r.delta, "subsets": r.subsets,
                                 "estimate_gains": r.estimate_gains}
        return out

    def to_toml(self) -> str:
        return dumps_toml(self.to_dict())

    def save(self, path):
        Path(path).write_text(self.to_toml())


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(e) for e in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(e)}" for k, e in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(data: dict) -> str:
    """Minimal TOML writer for the scene schema (tables, arrays of tables, inline tables)."""
    lines = []
    for key, val in data.items():
        if isinstance(val, dict):
            lines.append(f"[{key}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in val.items()]
            lines.append("")
        elif isinstance(val, list) and val and isinstance(val[0], dict):
            for item in val:
                lines.append(f"[[{key}]]")
                lines += [f"{k} = {_toml_value(v)}" for k, v in item.items()]
                lines.append("")
        else:
            lines.insert(0, f"{key} = {_toml_value(val)}")
    return "\n".join(lines)
