"""Fixtures of the Blender tests: the add-on registered once per module, an empty file per
test, the compute backend to use, and a quick set-up of the small sample scene."""
from __future__ import annotations

import pytest
from blender_helpers import quick_setup


@pytest.fixture(scope="module")
def bpy(bpy_module):
    import flame_tomography
    flame_tomography.register()
    yield bpy_module
    flame_tomography.unregister()


@pytest.fixture
def fresh(bpy):
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    return bpy


@pytest.fixture(scope="module")
def backend(bpy):
    return "opencl"          # the add-on's default: on the host where no OpenCL device works (with scipy)


@pytest.fixture
def quick(fresh, backend):
    """``quick(**kw)``: the quick set-up (``quick_setup``) in the fresh file."""
    return lambda **kw: quick_setup(fresh, backend, **kw)


# The bpy 4.2 module (PyPI wheel) crashes while the interpreter shuts down once a property
# with a Python update callback has been registered, even after it is unregistered again
# (a plain `register_class` of a one-property group shows it; 4.5 and later do not).  The
# tests have all run and reported by then; so that `make test-bpy BPY=4.2.x` returns pytest's
# status and not the crash's, the process ends at once after the report, as Blender itself
# would.  Only for the bpy module (no Blender binary), before 4.3.
_status = {}


def pytest_sessionfinish(session, exitstatus):
    _status["exit"] = int(exitstatus)


def pytest_unconfigure(config):
    import os
    import sys
    bpy = sys.modules.get("bpy")
    if bpy is not None and not bpy.app.binary_path and tuple(bpy.app.version[:2]) < (4, 3) and "exit" in _status:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_status["exit"])
