"""The issue's end-to-end check of raw images and the white-image calibration (issue 15):
tracer-made raw images (``tests/raw_camera.py``: Bayer, 12 bits in 16-bit TIFFs, dark level,
PRNU, Poisson and read noise, dead and hot pixels, a lens barrel's vignetting) of a flame
seen by a plenoptic camera whose array is turned, shifted and of another pitch than the
scene says, and by two single-lens cameras (sample_scenes/paper_three_cameras_small.toml);
then ``calibrate`` and ``reconstruct`` — against reconstructing from the tracer's ideal float
images with the true array, and from the raw images with the nominal (uncalibrated) array.

    PYTHONPATH=<pp-dir> python tests/microlens/raw_study.py OUT_DIR [--cache DIR]

writes OUT_DIR/raw_study.json (the Dice of each and the calibration's report) and the files.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent)]

import raw_camera as rc  # noqa: E402

from flame_tomography.backend.io import write_image  # noqa: E402

SCENE = HERE.parents[1] / "sample_scenes" / "paper_three_cameras_small.toml"
#: the plenoptic camera's true array: turned, shifted by a fraction of a pitch, 0.4 % off its pitch
TRUE = dict(rotation=-0.45, offset=(0.031, 0.017), pitch=0.2008)
TARGET_MM, TARGET_CELL = 743.0, 4.0


def _measurement(name: str, folder: Path, bayer: str) -> dict:
    return {"image": f"{name}_flame.tif", "dark": f"{name}_dark.tif", "white": f"{name}_white.tif",
            "bayer": "green", "bayer_pattern": bayer, "bit_depth": 12}


def make_files(out: Path, cache=None, seed: int = 7) -> dict:
    """The raw files (and the ideal float images) of every camera in ``out``; returns the
    scene dicts: "nominal" (raw files, the nominal array), "ideal" (float images, true array)."""
    from flame_tomography.backend.volume import VolumeGrid, phantom
    out.mkdir(parents=True, exist_ok=True)
    base = rc._load(SCENE)
    v = base["volume"]
    grid = VolumeGrid(tuple(v["shape"]), tuple(v["voxel_size"]), tuple(v["center"]))
    fine = phantom("torch", grid.refined(2), supersample=2)
    np.save(out / "truth_fine.npy", fine)
    nominal, ideal = copy.deepcopy(base), copy.deepcopy(base)
    bayers = {"plenoptic": "GRBG", "left": "RGGB", "right": "BGGR"}
    for i, cam in enumerate(base["camera"]):
        name = cam["name"]
        plen = "microlens_array" in cam
        raw = rc.RawCamera(base, name, **(TRUE if plen else {}), bayer=bayers[name], seed=seed + i,
                           stop=(40.0, 3.8) if plen else None, cache_dir=cache)
        raw.white(out / f"{name}_white.tif")
        raw.dark(out / f"{name}_dark.tif")
        raw.flame(fine, out / f"{name}_flame.tif")
        if plen:
            raw.target(out / f"{name}_target.tif", TARGET_MM, cell=TARGET_CELL)
        write_image(out / f"{name}_ideal.exr", raw.traced("flame", volume=fine, grid=rc._scene_grid(base, fine.shape)))
        nominal["camera"][i]["measurement"] = _measurement(name, out, bayers[name])
        ideal["camera"][i] = copy.deepcopy(raw.true_camera)
        ideal["camera"][i]["measurement"] = {"image": f"{name}_ideal.exr"}
    return {"nominal": nominal, "ideal": ideal}


def run(out: Path, cache=None, backend: str = "auto") -> dict:
    from flame_tomography.backend import Scene
    from flame_tomography.backend.measurements import load_measurements
    from flame_tomography.backend.metrics import quality
    from flame_tomography.backend.microlens_calibration import calibrate_white
    from flame_tomography.backend.solver import reconstruct
    from flame_tomography.backend.volume import downsample
    out = Path(out)
    scenes = make_files(out, cache)
    truth = downsample(np.load(out / "truth_fine.npy"), 2)
    nominal = Scene.from_dict(scenes["nominal"], base_dir=out)
    (out / "scene_nominal.toml").write_text(nominal.to_toml())
    cal = calibrate_white(nominal, "plenoptic", "plenoptic_white.tif", target="plenoptic_target.tif",
                          target_distance=TARGET_MM)
    cal.write(out / "scene_nominal.toml", out / "scene_calibrated.toml")
    result = {"calibration": {k: v for k, v in cal.report().items() if not k.startswith("_")}}
    for label, scene in (("ideal", Scene.from_dict(scenes["ideal"], base_dir=out)),
                         ("calibrated", Scene.load(out / "scene_calibrated.toml")), ("nominal", nominal)):
        data = load_measurements(scene)
        r = reconstruct(scene, data, backend=backend)
        result[label] = {"quality": quality(r.volume, truth),
                         "removed": {n: m.removed for n, m in data.items()}}
        print(label, result[label], flush=True)
    (out / "raw_study.json").write_text(json.dumps(result, indent=1, default=float))
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--cache", type=Path, default=None)
    a = ap.parse_args()
    run(a.out, a.cache)
