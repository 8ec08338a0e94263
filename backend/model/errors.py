"""The error of input that cannot be used, defined with the model because the model's own
checks raise it (``resources.ResourceError``) before any scene file is read; the scene
reader (``scene.schema``) and every layer above raise it, or their subclasses of it."""
from __future__ import annotations


class SceneError(ValueError):
    """An invalid scene: the message names the key, the value and what was expected."""
