"""Fixtures of the solver tests (helpers: solver_helpers.py)."""
import pytest
from solver_helpers import three_camera_scene

from flame_tomography.backend.files.io import write_image
from flame_tomography.backend.model.volume import phantom
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.solver import build_operators


@pytest.fixture(scope="module")
def three():
    """Three single-lens cameras (0°, ±30°), CSR operators, the torch phantom and its images."""
    sc = Scene.from_dict(three_camera_scene())
    ops = build_operators(sc, backend="csr")
    x = phantom("torch", sc.volume, 2)
    images = {n: op.forward(x) for n, op in ops.items()}
    return sc, ops, x, images


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory, three):
    """A scene file and a folder of images as ``simulate`` writes them (.exr + .png preview)."""
    sc, ops, x, images = three
    root = tmp_path_factory.mktemp("recon")
    d = three_camera_scene(iterations=8, beta=1e-6)
    (root / "scene.toml").write_text(Scene.from_dict(d).to_toml())
    for n, y in images.items():
        write_image(root / "images" / f"{n}.exr", y)
        write_image(root / "images" / f"{n}.png", y)
    return root
