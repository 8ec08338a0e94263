import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
REPO = Path(__file__).resolve().parent.parent


def pytest_terminal_summary(terminalreporter):
    """Which device the OpenCL tests ran on (or the host path, and why), also under -q."""
    from flame_tomography.backend.model.backends.opencl import in_use
    used = in_use()
    terminalreporter.write_line(f"OpenCL tests ran on: {used['device']} ({used['why']})")


@pytest.fixture(scope="session", autouse=True)
def assembly_cache(tmp_path_factory):
    """Assembled matrices and the measured rates (backend/model/backends/assembled/) go to a folder of this
    test session, never to the user's cache; subprocesses inherit it."""
    folder = tmp_path_factory.mktemp("flame_tomography_cache")
    old = os.environ.get("FLAME_TOMOGRAPHY_CACHE")
    os.environ["FLAME_TOMOGRAPHY_CACHE"] = str(folder)
    yield folder
    if old is None:
        os.environ.pop("FLAME_TOMOGRAPHY_CACHE", None)
    else:
        os.environ["FLAME_TOMOGRAPHY_CACHE"] = old


@pytest.fixture(scope="session", autouse=True)
def ctrl_c_reaches_children():
    """Ctrl-C as a terminal delivers it, to every command the tests start.  A suite started in
    the background of a non-interactive shell (``make test &``) inherits SIGINT ignored, and an
    ignored signal stays ignored across exec, so the Ctrl-C tests' commands would never see
    theirs; a handled one is reset to the default there, which Python turns into
    KeyboardInterrupt."""
    if signal.getsignal(signal.SIGINT) != signal.SIG_IGN:
        yield
        return
    signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.fixture
def opencl_device():
    """The OpenCL device the product would use; the test is skipped where none works (the
    host path, ``tests/model/test_devices.py``, runs there instead)."""
    from flame_tomography.backend.model.backends.opencl import working_device
    dev = working_device()
    if dev is None:
        pytest.skip("no working OpenCL device (the product runs on the host here)")
    return dev


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def bpy_module(tmp_path_factory):
    """``bpy``, imported once per test session (it cannot be re-imported cleanly).  As a
    module (the PyPI wheel) it gets an empty temporary user folder, so tests never read or
    change real preferences and extensions; inside a real Blender the caller sets
    BLENDER_USER_RESOURCES before starting it (tests/run_in_blender.py does)."""
    if "bpy" not in sys.modules:
        os.environ["BLENDER_USER_RESOURCES"] = str(tmp_path_factory.mktemp("blender_user"))
    return pytest.importorskip("bpy")
