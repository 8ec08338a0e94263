"""Scene files: TOML in millimetres, every field validated (docs/scene-files.md).

A bad file raises ``SceneError`` naming the key, the value and what was
expected; an unknown key (a typo) is an error, never a silent default.
"""
from __future__ import annotations

import copy
import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ..model.cameras import Camera, CodedMaskCamera, GeometryError
from ..model.occluder_planes import occluder_plane_problem
from ..model.volume import VolumeGrid
from . import schema, setup_checks
from .key_types import BAYER_CHANNELS, POTENTIALS
from .schema import (
    Measurement,
    PhantomSpec,
    ReconstructionSettings,
    SceneError,
    SequenceSpec,
    Window,
)

# The schema (every key, its type, default and bounds) and the settings it builds live in
# schema.py; this module is the Scene built from a file.
__all__ = ["BAYER_CHANNELS", "POTENTIALS", "Measurement", "PhantomSpec", "ReconstructionSettings", "Scene",
           "SceneError", "SequenceSpec", "Window", "dumps_toml"]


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
    sequence: SequenceSpec | None = None          # [sequence]: the frames of an image sequence
    windows: list[Window] = field(default_factory=list)   # [[window]]: optical access (design.py)

    @staticmethod
    def load(path) -> Scene:
        path = Path(path)
        if not path.exists():
            raise SceneError(f"scene file {str(path)!r} does not exist")
        if path.is_dir():
            raise SceneError(f"scene file {str(path)!r} is a folder; give the .toml file in it")
        if not path.is_file():
            raise SceneError(f"scene file {str(path)!r} is not a regular file")
        try:
            raw = path.read_bytes()
        except OSError as e:
            raise SceneError(f"scene file {str(path)!r} cannot be read: {e.strerror or e}") from None
        try:
            data = tomllib.loads(_scene_text(path, raw))
        except tomllib.TOMLDecodeError as e:
            raise SceneError(f"{path}: not valid TOML: {e}") from None
        except RecursionError:
            raise SceneError(f"{path}: not valid TOML: arrays or tables nested too deeply") from None
        return Scene.from_dict(data, base_dir=path.parent)

    @staticmethod
    def from_dict(data: dict, base_dir=None) -> Scene:
        volume, phantom, cameras, meas, recon, sequence, windows = schema.parse_scene(data)
        scene = Scene(volume, cameras, phantom, recon, meas, copy.deepcopy(data),
                      Path(base_dir) if base_dir is not None else Path.cwd(), sequence, windows)
        scene.cameras = [scene._with_mask_folder(cam) for cam in cameras]
        for cam in scene.cameras:
            scene._check_geometry(cam)
        return scene

    def _check_geometry(self, cam: Camera):
        """Physical sanity that the parser cannot see field by field."""
        behind = setup_checks.volume_behind_lens(cam, self.volume)
        if behind:
            raise SceneError(f"camera[{cam.name}].position = {list(cam.position)}: {behind}")
        occluded = occluder_plane_problem(cam)
        if occluded:
            raise SceneError(f"camera[{cam.name}]: {occluded}")

    def _with_mask_folder(self, cam: Camera) -> Camera:
        """``cam`` with the scene's folder on its occluders and coded mask, whose image files
        are read from there when the model is built."""
        folder = str(self.base_dir)
        cam = dataclasses.replace(cam, occluders=tuple(dataclasses.replace(o, folder=folder) for o in cam.occluders))
        if isinstance(cam, CodedMaskCamera):
            cam = dataclasses.replace(cam, coded_mask=dataclasses.replace(cam.coded_mask, folder=folder))
        return cam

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
        from ..model.system import SystemModel
        try:
            return SystemModel(self.camera(name), self.volume, backend=backend, device=device)
        except GeometryError as e:
            raise SceneError(str(e)) from None

    def resolve(self, path: str) -> Path:
        p = Path(path)
        return p if p.is_absolute() else self.base_dir / p

    def to_dict(self) -> dict:
        """A plain dict in the scene-file schema (round-trips through ``from_dict``)."""
        return schema.scene_dict(self.volume, self.phantom, self.cameras, self.measurements, self.reconstruction,
                                 self.sequence, self.windows)

    def to_toml(self) -> str:
        return dumps_toml(self.to_dict())

    def save(self, path):
        Path(path).write_text(self.to_toml())


def _scene_text(path: Path, raw: bytes) -> str:
    """The text of a scene file: UTF-8 (TOML's encoding); binary data or another encoding
    is an error naming the first bad byte and its line."""
    if b"\x00" in raw:
        at = raw.index(b"\x00")
        raise SceneError(f"{path}: not a text file (a NUL byte at offset {at}); a scene file is UTF-8 TOML text")
    try:
        return raw.decode("utf-8-sig")          # a byte-order mark is harmless
    except UnicodeDecodeError as e:
        line = raw[:e.start].count(b"\n") + 1
        raise SceneError(f"{path}: not UTF-8 text (byte 0x{raw[e.start]:02x} at line {line}); a scene file is "
                         f"UTF-8 TOML: re-save it as UTF-8 (e.g. iconv -f latin1 -t utf-8)") from None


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
