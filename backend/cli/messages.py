"""What the verbs print besides their results: warnings as one ``warning: ...`` line each, and
a scene's set-up warnings."""
from __future__ import annotations

import sys
import warnings

from ..scene.scene import Scene


def warnings_to_stderr() -> None:
    """Print warnings as one ``warning: ...`` line each (no file and line number)."""
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"warning: {message}", file=sys.stderr)
    warnings.showwarning = show


def print_warnings(lines) -> None:
    for w in lines:
        print(f"warning: {w}", file=sys.stderr)


def setup_warnings(scene: Scene) -> list[str]:
    """The set-up checks' warnings of a scene (field of view, microimages), camera by camera."""
    from ..scene import setup_checks
    return setup_checks.scene_warnings(scene.volume, scene.cameras)
