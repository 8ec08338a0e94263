"""The add-on registered in a headless Blender (the bpy module, or a Blender running a tool
script) with a throw-away user folder: what the figure and benchmark tools share."""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def registered_bpy(prefix: str):
    """``bpy`` with the extension registered; ``prefix`` names the temporary user folder."""
    if "bpy" not in sys.modules:
        os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix=prefix)
    import bpy
    try:
        import flame_tomography
    except ImportError:                       # inside a Blender: this checkout as the package
        sys.path.insert(0, str(ROOT / "tests"))
        from run_in_blender import _import_checkout
        _import_checkout()
        import flame_tomography
    flame_tomography.register()
    return bpy
