"""Fixtures of the reliability tests (helpers: reliability_helpers.py)."""
import pytest
from reliability_helpers import scene_dict

from flame_tomography.backend.io import write_image
from flame_tomography.backend.scene import Scene
from flame_tomography.backend.simulate import image_volume
from flame_tomography.backend.volume import phantom


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    """scene.toml and images/<camera>.exr (+ .png) of the torch phantom."""
    root = tmp_path_factory.mktemp("reliability")
    sc = Scene.from_dict(scene_dict())
    (root / "scene.toml").write_text(sc.to_toml())
    images, _ = image_volume(sc, phantom("torch", sc.volume, 2), backend="numpy")
    for n, y in images.items():
        write_image(root / "images" / f"{n}.exr", y)
        write_image(root / "images" / f"{n}.png", y)
    return root
