"""Run the Blender tests inside a real Blender (the suite otherwise uses the bpy wheel).

    blender -b --factory-startup --python tests/run_in_blender.py [-- PYTEST ARGS]

The script starts a second Blender with an empty temporary user folder
(BLENDER_USER_RESOURCES), so the install test never touches your own
preferences or extensions, makes this checkout importable as
``flame_tomography``, and runs tests/blender/ with pytest; Blender
exits with pytest's status.

Blender's Python needs pytest: ``<blender>/…/python/bin/python3.11 -m pip
install pytest``, or point FLAMETOMO_SITE_PACKAGES at a Python 3.11
site-packages that has it (for example this repository's
``.venv/lib/python3.11/site-packages``; it is appended after Blender's own
modules, so Blender's numpy is the one used).
"""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TESTS = ["tests/blender"]


def _pytest_args() -> list[str]:
    return sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []


def _relaunch(bpy) -> int:
    env = dict(os.environ, FLAMETOMO_IN_BLENDER_CHILD="1")
    with tempfile.TemporaryDirectory(prefix="flametomo_blender_user_") as user:
        env["BLENDER_USER_RESOURCES"] = user
        cmd = [bpy.app.binary_path, "-b", "--factory-startup", "--python-exit-code", "1",
               "--python", str(Path(__file__).resolve()), "--", *_pytest_args()]
        return subprocess.call(cmd, env=env, cwd=REPO)


def _import_checkout():
    """This checkout as the package ``flame_tomography`` (its folder may have any name)."""
    if "flame_tomography" in sys.modules:
        return
    spec = importlib.util.spec_from_file_location("flame_tomography", REPO / "__init__.py",
                                                  submodule_search_locations=[str(REPO)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["flame_tomography"] = module
    spec.loader.exec_module(module)


def _run_tests() -> int:
    extra = os.environ.get("FLAMETOMO_SITE_PACKAGES")
    if extra and extra not in sys.path:
        sys.path.append(extra)
    try:
        import pytest
    except ImportError:
        print("run_in_blender: Blender's Python has no pytest. Install it "
              f"({sys.executable} -m pip install pytest) or set FLAMETOMO_SITE_PACKAGES to a "
              "Python 3.11 site-packages that has it.", file=sys.stderr)
        return 2
    _import_checkout()
    os.chdir(REPO)
    return int(pytest.main(["-q", "-p", "no:cacheprovider", *TESTS, *_pytest_args()]))


def main() -> int:
    try:
        import bpy
    except ImportError:
        print(__doc__)
        return 2
    if not bpy.app.binary_path:
        print("run_in_blender: this is the bpy module, not a Blender; run `pytest tests/blender`",
              file=sys.stderr)
        return 2
    if not os.environ.get("FLAMETOMO_IN_BLENDER_CHILD"):
        return _relaunch(bpy)
    return _run_tests()


if __name__ == "__main__":
    rc = main()
    sys.stdout.flush()
    sys.exit(rc)
