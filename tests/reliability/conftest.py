"""Fixtures of the reliability tests (helpers: reliability_helpers.py)."""
import pytest
import scenes
from reliability_helpers import scene_dict


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    """scene.toml and images/<camera>.exr (+ .png) of the torch phantom."""
    return scenes.write_scene_files(tmp_path_factory.mktemp("reliability"), scene_dict())
