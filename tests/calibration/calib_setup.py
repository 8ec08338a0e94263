"""The calibration tests' set-up: three single-lens cameras about 722 mm from the volume
(head-on, at -30° and +35°, Table VII optics, 384² pixels over the 5.12 mm sensor), whose
true poses differ from the scene's nominal ones by a few mm and a fraction of a degree, and
a 12 x 9 checkerboard of 8 mm squares tilted toward them (the tilt makes the board's
foreshortening, and so each camera's direction, measurable from one pose)."""
from __future__ import annotations

import copy

import numpy as np
import target_render

from flame_tomography.backend.calibration.pose_geometry import perturbed_pose
from flame_tomography.backend.files.io import write_image
from flame_tomography.backend.scene.scene import Scene, dumps_toml

DISTANCE = 1.0 / (1.0 / 30.0 - 1.0 / 31.3)          # in focus at the volume's centre
YAWS = {"center": 0.0, "left": -30.0, "right": 35.0}
PIXELS = 384


def camera(name: str, yaw: float, pixels: int = PIXELS) -> dict:
    y = np.radians(yaw)
    return {"name": name, "kind": "single_lens",
            "position": [round(DISTANCE * np.sin(y), 4), 0.0, round(-DISTANCE * np.cos(y), 4)],
            "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "lens": {"focal_length": 30.0, "radius": 5.0},
            "detector": {"pixels": [pixels, pixels], "pitch": 5.12 / pixels, "distance": 31.3}}


def nominal_dict(n: int = 24) -> dict:
    return {"volume": {"shape": [n] * 3, "voxel_size": [100.0 / n] * 3},
            "camera": [camera(k, v) for k, v in YAWS.items()]}


def true_dict(nominal: dict, seed: int = 3, degrees: float = 0.3, mm: float = 3.0) -> dict:
    """The nominal scene with each camera turned by up to ``degrees`` about each of its axes
    and moved by up to ``mm`` along each (uniform, seeded)."""
    rng = np.random.default_rng(seed)
    sc = Scene.from_dict(nominal)
    out = copy.deepcopy(nominal)
    for cam, d in zip(sc.cameras, out["camera"]):
        pose = perturbed_pose(cam, rng.uniform(-degrees, degrees, 3), rng.uniform(-mm, mm, 3))
        d.update({k: [float(v) for v in val] for k, val in pose.items()})
    return out


BOARD = target_render.tilted_board([2.0, -3.0, 5.0], (12, 9), 8.0, 20.0, 35.0, 5.0)
#: more poses of the same board for --intrinsics (placement unknown to the calibration)
EXTRA_POSES = [target_render.tilted_board(c, (12, 9), 8.0, yaw, pitch, roll) for c, yaw, pitch, roll in
               (([4.0, 0.0, -10.0], -25.0, 30.0, -10.0), ([4.0, 4.0, 15.0], 30.0, -25.0, 15.0),
                ([0.0, 2.0, 0.0], 0.0, -35.0, 20.0), ([-3.0, -4.0, 10.0], -30.0, 0.0, -20.0))]


def target_table(board: dict = BOARD, **extra) -> dict:
    return {"target": {"kind": "checkerboard", **{k: board[k] for k in ("squares", "square_size", "center",
                                                                        "x_axis", "y_axis")}, **extra}}


def write_target(path, table: dict) -> None:
    path.write_text(dumps_toml(table) if "pose" not in table["target"] else _with_poses(table))


def _with_poses(table: dict) -> str:
    t = dict(table["target"])
    poses = t.pop("pose")
    text = dumps_toml({"target": t})
    return text + "".join(f'\n[[target.pose]]\nimages = "{p["images"]}"\n' for p in poses)


def render_all(scene_dict: dict, board: dict, folder, seed: int = 1, cameras=None, **kw) -> None:
    """Each camera's (of ``cameras``, default all) upright picture of ``board`` as
    ``folder/<camera>.exr``."""
    folder.mkdir(parents=True, exist_ok=True)
    for k, cam in enumerate(scene_dict["camera"]):
        if cameras is not None and cam["name"] not in cameras:
            continue
        write_image(folder / f"{cam['name']}.exr", target_render.render_board(cam, board, seed=seed + k, **kw))


#: a board with squares large enough for 128² cameras (10 mm squares: 6 to 11 pixels across at 722 mm; the
#: 8 mm squares of BOARD are too small for the side cameras there), tilted as BOARD, at the volume's centre
COARSE_BOARD = target_render.tilted_board([0.0, 0.0, 0.0], (8, 6), 10.0, 20.0, 35.0, 5.0)


def nominal_at(pixels: int) -> dict:
    """``nominal_dict`` with ``pixels``² detectors over the same 5.12 mm sensor."""
    return {"volume": {"shape": [24] * 3, "voxel_size": [100.0 / 24] * 3},
            "camera": [camera(k, v, pixels) for k, v in YAWS.items()]}


def ideal_lab(root, pixels: int, board: dict = COARSE_BOARD, noise: float = 0.0, ss: int = 8, **target) -> dict:
    """scene.toml (nominal poses), target.toml (``board``, changed by ``target``) and images/
    rendered from the nominal poses themselves (``noise`` 0 and ``ss``² rays a pixel: ideal
    renders) in ``root``."""
    nominal = nominal_at(pixels)
    (root / "scene.toml").write_text(Scene.from_dict(nominal).to_toml())
    table = target_table(board)
    table["target"].update(target)
    write_target(root / "target.toml", table)
    render_all(nominal, board, root / "images", noise=noise, ss=ss)
    return nominal
