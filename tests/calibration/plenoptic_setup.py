"""A plenoptic camera's images of the calibration board, by the Monte Carlo tracer
(``oracles/mc_tracer.py``, not the model): the board is a thin emissive checkerboard slab (a
volume at twice the resolution of the 24³ reconstruction grid of ``recon_data.SMALL``, two
fine voxels thick, squares of three fine voxels so their edges are the voxels' faces) at
the volume's centre, seen head-on by the SMALL set-up's plenoptic camera (paper Table VI
optics, 240² pixels) from a true pose a few mm and a fraction of a degree off the nominal
one; then recorded with an unknown gain, shot and read noise."""
from __future__ import annotations

import copy

import numpy as np

from flame_tomography.backend.calibration.pose_geometry import perturbed_pose
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.experiments import recorded
from flame_tomography.oracles import mc_tracer

SETUP = recorded.SMALL
FINE = recorded.BOX_MM / SETUP.n / 2                 # the fine voxel (mm): twice the grid's resolution
SQUARES = (7, 5)
SQUARE_VOXELS = 3
SQUARE = SQUARE_VOXELS * FINE                        # 6.25 mm
#: the board's centre (on the fine grid's lattice) and the world directions of its x and y as the
#: camera at -z (up +y) sees the printed side: x right (-x world), y down (-y world)
CENTER = (2 * FINE, -FINE, 0.0)
BOARD = {"center": list(CENTER), "x_axis": [-1.0, 0.0, 0.0], "y_axis": [0.0, -1.0, 0.0], "squares": list(SQUARES),
         "square_size": SQUARE}
#: the true pose: moved in the camera's frame (right, up, back; mm) and turned about its axes (degrees)
SHIFT_MM = (2.2, -1.6, 1.5)
ROTATION_DEG = (0.0, 0.0, 0.4)
BRIGHT, DARK = 1.0, 0.06
SAMPLES = 32                                         # tracer samples per (pixel, lenslet) pair


def plenoptic_dict() -> dict:
    cam = next(c for c in SETUP.scene_dict()["camera"] if c["kind"] == "plenoptic")
    return {"volume": SETUP.volume(), "camera": [cam]}


def true_dict(nominal: dict, rotation_deg=ROTATION_DEG, shift_mm=SHIFT_MM) -> dict:
    out = copy.deepcopy(nominal)
    cam = Scene.from_dict(nominal).cameras[0]
    out["camera"][0].update({k: [float(v) for v in val]
                             for k, val in perturbed_pose(cam, rotation_deg, shift_mm).items()})
    return out


def board_slab() -> tuple[dict, np.ndarray]:
    """(the tracer's [volume] table, the emission): the board's squares and a bright margin of
    one square, two fine voxels thick, centred on ``CENTER``.  Square (i, j) from the board's
    -x, -y corner (world +x, +y here) is dark when i + j is even (``Target.square_is_dark``)."""
    nx, ny = SQUARES
    cells = np.ones((nx + 2, ny + 2))
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    cells[1:-1, 1:-1] = np.where((i + j) % 2 == 0, DARK, BRIGHT)
    # board x runs along world -x and board y along world -y: flip both to index world x, y upward
    cells = cells[::-1, ::-1]
    slab = np.repeat(np.repeat(cells, SQUARE_VOXELS, axis=0), SQUARE_VOXELS, axis=1)[:, :, None].repeat(2, axis=2)
    table = {"shape": list(slab.shape), "voxel_size": [FINE] * 3, "center": list(CENTER)}
    return table, np.ascontiguousarray(slab, np.float64)


def render(scene_dict: dict, seed: int = 0, cache_dir=None) -> np.ndarray:
    """The camera's upright image of the board: traced (cached), times a gain, with noise."""
    cam = scene_dict["camera"][0]
    table, block = board_slab()
    path = None
    if cache_dir is not None:
        key = recorded.cache_key(cam, table, SAMPLES, seed, arrays=[block], files=[recorded.TRACER_PATH])
        path = cache_dir / f"plenoptic_board_{key}.npz"
    out, _ = recorded.cached(path, lambda: {"image": mc_tracer.render({"volume": table, "camera": [cam]}, cam["name"],
                                                                block, SAMPLES, seed)[0]})
    clean = out["image"]
    rng = np.random.default_rng(seed + 100)
    image, _, _ = recorded.record(clean, 0.7, rng, SETUP.read_noise, SETUP.peak_photons)
    return image.astype(np.float32)
