"""The camera kernels give the same products at every vector width: a GPU builds them with 4
floats per vector and a CPU with 16, and each width has its own tails (rows, patches and
detector columns that are not whole vectors).  The products at widths 2 and 4, each built in
its own process, against this process's."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.usefixtures("opencl_device")

#: odd sizes everywhere: grid, detector, patches; a turned plenoptic camera and a rotated
#: single-lens one (shears, transposes)
CAMERAS = {"plen": dict(kind="plenoptic", pixels=61, k=5, yaw=12.0),
           "cam": dict(kind="single_lens", pixels=37, k=3, yaw=30.0)}
SHAPE = (9, 11, 7)

PRODUCTS = r"""
import json, sys
import numpy as np
sys.path.insert(0, {tests!r})
import scenes
from flame_tomography.backend import Scene
from flame_tomography.backend.model.system import SystemModel
spec = json.loads({spec!r})
kind = spec.pop("kind")
cam = (scenes.plenoptic if kind == "plenoptic" else scenes.single_lens)(**spec)
sc = Scene.from_dict(scenes.scene(cam, shape={shape!r}, voxel=4.0))
A = SystemModel(sc.camera(sc.camera_names[0]), sc.volume)
rng = np.random.default_rng(3)
x = rng.random(A.volume_shape).astype(np.float32)
y = rng.random(A.image_shape).astype(np.float32)
np.savez({out!r}, forward=A.forward(x), adjoint=A.adjoint(y))
"""


def _products(spec: dict, out: Path, vector: int | None = None) -> dict:
    code = PRODUCTS.format(tests=str(Path(__file__).resolve().parents[1]), spec=json.dumps(spec),
                           shape=SHAPE, out=str(out))
    env = dict(os.environ)
    if vector is not None:
        env["FLAME_TOMO_VECTOR"] = str(vector)
    subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True)
    with np.load(out) as f:
        return {k: f[k] for k in f.files}


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_every_vector_width_gives_the_same_products(name, tmp_path):
    spec = dict(CAMERAS[name])
    here = _products(spec, tmp_path / "here.npz")
    for vector in (2, 4):
        there = _products(spec, tmp_path / f"v{vector}.npz", vector)
        for what in ("forward", "adjoint"):
            scale = float(np.abs(here[what]).max())
            assert scale > 0
            np.testing.assert_allclose(there[what], here[what], rtol=0, atol=1e-6 * scale,
                                       err_msg=f"{name} {what} at {vector} floats per vector")


def test_an_unknown_vector_width_is_refused():
    code = ("from flame_tomography.backend.model.backends.opencl import device_context, choose_device\n"
            "device_context(choose_device(None))")
    run = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, FLAME_TOMO_VECTOR="3"),
                         capture_output=True, text=True)
    assert run.returncode != 0 and "FLAME_TOMO_VECTOR=3" in run.stderr

