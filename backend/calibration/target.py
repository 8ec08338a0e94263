"""Calibration targets: the TOML file that describes a checkerboard or ChArUco board and
where it stands in the world (docs/calibration.md).

    [target]
    kind = "checkerboard"          # or "charuco" (with dictionary and marker_size)
    squares = [10, 7]              # squares along the board's x and y
    square_size = 8.0              # mm
    center = [0.0, 0.0, 0.0]       # world position of the board's centre (mm)
    x_axis = [1.0, 0.0, 0.0]       # world direction of the board's x
    y_axis = [0.0, 1.0, 0.0]       # world direction of the board's y
                                   # (x right, y down on the printed side: x_axis × y_axis points
                                   # into the board, away from the cameras that see it)

    [[target.pose]]                # more poses of the same board, for --intrinsics
    images = "pose2"               # folder of <camera>.png|tif|exr, relative to the target file

The pose in ``[target]`` is the one every camera sees in ``--images``: it fixes the world
frame.  The other poses only constrain the intrinsics, so their placement is not needed.
Every key is checked as the scene's are (a misspelt key is one line listing the valid
ones); this module knows nothing of OpenCV.
"""
from __future__ import annotations

import difflib
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..scene.schema import SceneError, _Section

KINDS = ("checkerboard", "charuco")
#: ArUco dictionaries a ChArUco board may use (OpenCV's names)
DICTIONARIES = tuple(f"DICT_{b}X{b}_{n}" for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)) + (
    "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10", "DICT_APRILTAG_36h11")
#: a pose from fewer corners than this is refused (solvePnP's planar minimum is 4; a few more
#: keep one wrong corner from going unnoticed)
MIN_CORNERS = 6


class TargetError(SceneError):
    """An invalid target file: one line naming the file, the key and what was expected."""


@dataclass(frozen=True)
class TargetPose:
    """One more pose of the board (``--intrinsics``): the folder of its images."""
    images: Path


@dataclass(frozen=True)
class Target:
    kind: str
    squares: tuple[int, int]
    square_size: float
    center: tuple[float, float, float]
    x_axis: tuple[float, float, float]          # unit vectors, orthogonal
    y_axis: tuple[float, float, float]
    dictionary: str | None = None               # charuco
    marker_size: float | None = None            # charuco
    poses: tuple[TargetPose, ...] = ()
    source: str = "target"

    @property
    def inner_corners(self) -> tuple[int, int]:
        """Corners where four squares meet, along x and y (OpenCV's pattern size)."""
        return self.squares[0] - 1, self.squares[1] - 1

    @property
    def size(self) -> tuple[float, float]:
        """Board extent along x and y (mm), without its margin."""
        return self.squares[0] * self.square_size, self.squares[1] * self.square_size

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.x_axis, self.y_axis)

    def board_corners(self) -> np.ndarray:
        """(N, 2) board coordinates (mm, from the centre along x and y) of the inner corners
        in OpenCV's order: row by row along x, rows along y (corner id ``j * nx + i``)."""
        nx, ny = self.inner_corners
        i, j = np.meshgrid(np.arange(nx), np.arange(ny))
        return np.column_stack([(i.ravel() - (nx - 1) / 2) * self.square_size,
                                (j.ravel() - (ny - 1) / 2) * self.square_size])

    def to_world(self, board_xy: np.ndarray) -> np.ndarray:
        """World points (N, 3) of board coordinates (N, 2)."""
        b = np.asarray(board_xy, float)
        return (np.asarray(self.center) + b[:, :1] * np.asarray(self.x_axis)
                + b[:, 1:2] * np.asarray(self.y_axis))

    def square_is_dark(self, i, j):
        """Square (i, j) (counted from the board's -x, -y corner) is dark when i + j is even
        (the board's colouring: drawn by the Blender plane; ChArUco boards are OpenCV's)."""
        return (np.asarray(i) + np.asarray(j)) % 2 == 0


def parse_target(data, source: str = "target", base_dir: Path | None = None) -> Target:
    """The ``Target`` of a target-file dict (``TargetError`` naming the key when invalid)."""
    try:
        return _parse(data, source, Path(base_dir) if base_dir is not None else Path.cwd())
    except TargetError:
        raise
    except SceneError as e:                   # the scene reader's message, under the target's name
        raise TargetError(str(e)) from None


def load_target(path) -> Target:
    path = Path(path)
    if not path.is_file():
        what = "is a folder" if path.is_dir() else "does not exist"
        raise TargetError(f"target file {str(path)!r} {what}; give the target's .toml file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8-sig"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise TargetError(f"{path}: not valid TOML text: {e}") from None
    return parse_target(data, str(path), path.parent)


def _unit(sec: _Section, key: str, v) -> np.ndarray:
    a = np.asarray(v, float)
    n = float(np.linalg.norm(a))
    if not n > 1e-12:
        sec._fail(key, list(v), "a non-zero direction")
    return a / n


#: the keys of each table of a target file (a misspelt one is named with these)
KEYS = {"": ("target",), "target": ("kind", "squares", "square_size", "center", "x_axis", "y_axis", "dictionary",
                                    "marker_size", "pose"), "target.pose": ("images",)}


def _known_keys(data, where: str, source: str) -> None:
    """An unknown key first (a typo of a required one is not reported as missing)."""
    if not isinstance(data, dict):
        raise TargetError(f"{source}: {where or 'the file'}: expected a table, got {data!r}")
    valid = KEYS[where.split("[")[0]]
    for key in data:
        if key not in valid:
            close = difflib.get_close_matches(str(key), valid, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise TargetError(f"{source}: {where + '.' if where else ''}{key}: unknown key{hint}; valid keys: "
                              f"{', '.join(valid)}")


def _parse(data, source: str, base_dir: Path) -> Target:
    _known_keys(data, "", source)
    top = _Section(data, source)
    sec = top.table("target")
    top.done()
    _known_keys(sec.data, "target", source)
    sec.path = f"{source}: target"
    kind = sec.choice("kind", KINDS)
    squares = sec.vector("squares", 2, kind=int, positive=True)
    low = 3 if kind == "checkerboard" else 2
    if min(squares) < low:
        sec._fail("squares", list(squares), f"at least {low} squares along each side of a {kind}")
    size = sec.number("square_size", positive=True)
    center = sec.vector("center", 3)
    x_axis = sec.vector("x_axis", 3)
    y_axis = sec.vector("y_axis", 3)
    dictionary = sec.choice("dictionary", DICTIONARIES + (None,), None)
    marker = sec.number("marker_size", None, positive=True)
    poses_raw = sec._get("pose", [])
    sec.done()
    if kind == "charuco":
        if dictionary is None:
            sec._fail("dictionary", None, f"the board's ArUco dictionary, one of {', '.join(DICTIONARIES)}")
        if marker is None:
            sec._fail("marker_size", None, "the markers' side (mm) for a charuco board")
        if not marker < size:
            sec._fail("marker_size", marker, f"a size below square_size = {size} mm")
    else:
        for key, v in (("dictionary", dictionary), ("marker_size", marker)):
            if v is not None:
                sec._fail(key, v, "no such key for a checkerboard (only kind = \"charuco\" has it)")
    ux, uy = _unit(sec, "x_axis", x_axis), _unit(sec, "y_axis", y_axis)
    if abs(float(ux @ uy)) > 1e-3:
        sec._fail("y_axis", list(y_axis), f"a direction perpendicular to x_axis = {list(x_axis)} "
                                          f"(they are {np.degrees(np.arccos(np.clip(ux @ uy, -1, 1))):.2f}° apart)")
    uy = uy - (ux @ uy) * ux                     # exactly perpendicular: the board is rigid
    uy /= np.linalg.norm(uy)
    if not isinstance(poses_raw, list):
        sec._fail("pose", poses_raw, "[[target.pose]] tables, each with images = \"FOLDER\"")
    poses = []
    for k, p in enumerate(poses_raw):
        _known_keys(p, f"target.pose[{k}]", source)
        ps = _Section(p, f"{source}: target.pose[{k}]")
        images = ps.string("images")
        ps.done()
        if not images:
            ps._fail("images", images, "the folder of this pose's images")
        folder = Path(images)
        poses.append(TargetPose(folder if folder.is_absolute() else base_dir / folder))
    return Target(kind, (int(squares[0]), int(squares[1])), float(size), tuple(center), tuple(ux), tuple(uy),
                  dictionary, marker, tuple(poses), source)
