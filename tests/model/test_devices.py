"""Choosing an OpenCL device (``backend/model/backends/opencl.py``): devices are probed (the
project's programs built) before use, a failing one is skipped with one warning and the
next tried, GPUs first; the outcome is kept per driver in devices.json; where none works the
host path (``system.HOST``) gives the device's results to float32 rounding."""
import json
import os
import subprocess
import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pytest
import scenes

from flame_tomography.backend.model.backends import opencl as ocl
from flame_tomography.backend.model.system import HOST, SystemModel
from flame_tomography.backend.scene.scene import Scene

REPO = Path(__file__).resolve().parents[2]
GPU, CPU = 4, 2                        # CL_DEVICE_TYPE_GPU, CL_DEVICE_TYPE_CPU


def _fake(name, kind, pointer):
    platform = types.SimpleNamespace(name=f"{name} platform", version="OpenCL 3.0 fake")
    return types.SimpleNamespace(name=name, type=kind, platform=platform, driver_version="1.0", int_ptr=pointer)


@pytest.fixture
def fake_devices(monkeypatch, tmp_path):
    """A GPU whose compiler does not know the processor, then two CPUs that work, the second
    faster; builds counted."""
    monkeypatch.setenv("FLAME_TOMOGRAPHY_CACHE", str(tmp_path))
    monkeypatch.delenv(ocl.DEVICE_ENV, raising=False)
    monkeypatch.delenv(ocl.FAIL_BUILDS_ENV, raising=False)
    pytest.importorskip("pyopencl")
    devices = [_fake("Broken GPU", GPU, 1), _fake("Slow CPU", CPU, 2), _fake("Good CPU", CPU, 3)]
    built = []

    def build(dev):
        built.append(dev.name)
        if dev.name == "Broken GPU":
            raise RuntimeError("clBuildProgram failed: BUILD_PROGRAM_FAILURE - clBuildProgram failed\n"
                               "error: unknown target CPU 'generic'\nDevice Broken GPU failed to build the program")
    monkeypatch.setattr(ocl, "list_devices", lambda: devices)
    monkeypatch.setattr(ocl, "_build_programs", build)
    monkeypatch.setattr(ocl, "product_seconds", lambda dev: {"Slow CPU": 0.3, "Good CPU": 0.1}[dev.name])
    ocl.forget_probes()
    yield devices, built
    ocl.forget_probes()


def test_a_device_whose_build_fails_is_skipped_with_one_warning(fake_devices, tmp_path):
    devices, built = fake_devices
    with pytest.warns(ocl.DeviceWarning) as caught:
        assert ocl.choose_device() is devices[2]          # of the CPUs that work, the faster
    lines = [str(w.message) for w in caught]
    assert len(lines) == 1 and "Broken GPU" in lines[0] and "unknown target CPU 'generic'" in lines[0]
    assert built == ["Broken GPU", "Slow CPU", "Good CPU"]
    table = json.loads((tmp_path / "devices.json").read_text())
    assert sorted(e["ok"] for e in table.values()) == [False, True, True]
    assert sorted(e["product_s"] or 0 for e in table.values()) == [0, 0.1, 0.3]
    # a new process: the outcome is read, nothing is built again, and the known failure is quiet
    ocl.forget_probes()
    with warnings.catch_warnings():
        warnings.simplefilter("error", ocl.DeviceWarning)
        assert ocl.choose_device() is devices[2]
    assert built == ["Broken GPU", "Slow CPU", "Good CPU"]


def test_a_working_gpu_comes_before_a_faster_cpu(fake_devices, monkeypatch):
    devices, _ = fake_devices
    devices[0].name = "Good GPU"                          # its build works now
    monkeypatch.setattr(ocl, "product_seconds", lambda dev: {"Slow CPU": 0.3, "Good CPU": 0.1, "Good GPU": 1.0}
                        [dev.name])
    assert ocl.choose_device() is devices[0]


def test_a_named_device_that_fails_is_an_error(fake_devices):
    with pytest.raises(ocl.OpenCLUnavailable, match="Broken GPU.*cannot build|cannot build.*unknown target"):
        ocl.choose_device("broken")
    with pytest.raises(ocl.OpenCLUnavailable, match="cannot build"):
        ocl.working_device("gpu")
    assert ocl.choose_device("cpu").name == "Good CPU"
    assert ocl.choose_device("slow").name == "Slow CPU"
    with pytest.raises(ocl.OpenCLUnavailable, match="no OpenCL device matches"):
        ocl.choose_device("no-such-device-xyz")


def test_no_working_device_means_the_host_path(fake_devices, monkeypatch):
    devices, built = fake_devices
    monkeypatch.setenv(ocl.FAIL_BUILDS_ENV, "all")
    with pytest.warns(ocl.DeviceWarning):
        assert ocl.working_device(None) is None
    assert built == []                                  # the hook fails every build without trying
    assert ocl.in_use()["device"] == ocl.HOST
    monkeypatch.setenv(ocl.FAIL_BUILDS_ENV, "")
    assert ocl.working_device(ocl.HOST) is None         # asked for
    with pytest.raises(ocl.OpenCLUnavailable, match="host path was asked for"):
        ocl.choose_device(ocl.HOST)


def test_no_platform_says_how_to_install(monkeypatch):
    monkeypatch.setattr(ocl, "list_devices", lambda: [])
    monkeypatch.delenv(ocl.DEVICE_ENV, raising=False)
    with pytest.raises(ocl.OpenCLUnavailable, match="pocl-opencl-icd"):
        ocl.choose_device()
    assert ocl.working_device() is None


def test_intel_runtime_from_pypi_is_found_in_the_venv(tmp_path):
    assert ocl.pip_runtime(tmp_path) is None
    lib = tmp_path / "lib"
    lib.mkdir()
    for name in ("libintelocl.so", "libimf.so", "libtbb.so.12"):
        (lib / name).write_bytes(b"")
    library, deps = ocl.pip_runtime(tmp_path)
    assert library == lib / "libintelocl.so" and deps == [lib / "libimf.so", lib / "libtbb.so.12"]


@pytest.mark.skipif(ocl.pip_runtime(Path(sys.prefix)) is None, reason="Intel's CPU runtime is not installed here")
def test_intel_runtime_installed_here_is_listed():
    code = ("from flame_tomography.backend.model.backends import opencl as m; "
            "print([d.platform.name for d in m.list_devices()])")
    env = {k: v for k, v in os.environ.items() if k != "OCL_ICD_FILENAMES"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert "Intel(R) OpenCL" in out.stdout


# -- the host path -----------------------------------------------------------------------------

CAMERAS = {"single rotated": scenes.single_lens(yaw=30.0, pitch_deg=12.0, k=4),
           "plenoptic": scenes.plenoptic(k=3)}


@pytest.mark.parametrize("name", CAMERAS)
def test_host_path_gives_the_devices_results(name, rng, monkeypatch):
    """The host path's products equal the float64 reference to float32 rounding, and the
    device's where one works."""
    monkeypatch.delenv(ocl.DEVICE_ENV, raising=False)
    sc = Scene.from_dict(scenes.scene(CAMERAS[name]))
    cam = sc.cameras[0]
    H = SystemModel(cam, sc.volume, device=ocl.HOST)
    assert H.backend == HOST and H.dtype == np.float32 and not H.on_device
    R = SystemModel(cam, sc.volume, backend="numpy")
    x = rng.random(R.volume_shape)
    y = rng.random(R.image_shape)
    fr, ar = R.forward(x), R.adjoint(y)
    fh, ah = H.forward(x), H.adjoint(y)
    assert np.abs(fh - fr).max() <= 1e-5 * np.abs(fr).max()
    assert np.abs(ah - ar).max() <= 1e-5 * np.abs(ar).max()
    cells = np.zeros(R.angular_shape, bool)
    cells[0] = True
    np.testing.assert_allclose(H.forward(x, cells=cells), R.forward(x, cells=cells), rtol=0,
                               atol=1e-5 * np.abs(fr).max())
    dev = ocl.working_device()
    if dev is not None:
        D = SystemModel(cam, sc.volume, device=dev)
        fd = D.forward(x.astype(np.float32))
        assert np.abs(fh - fd).max() <= 1e-5 * np.abs(fd).max()


def test_simulate_without_a_working_device_runs_on_the_host(tmp_path):
    env = dict(os.environ, **{ocl.FAIL_BUILDS_ENV: "all"})
    env.pop(ocl.DEVICE_ENV, None)
    scene = tmp_path / "scene.toml"
    scene.write_text(Scene.from_dict(scenes.scene(scenes.single_lens("a", yaw=20.0), scenes.plenoptic("p"))).to_toml())
    cmd = [sys.executable, "-m", "flame_tomography", "simulate", str(scene), "--out", str(tmp_path / "sim"), "--quiet"]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    assert "internal error" not in p.stderr
    assert sum("running on the host" in line for line in p.stderr.splitlines()) == 1
    manifest = json.loads((tmp_path / "sim" / "manifest.json").read_text())
    assert manifest["compute"]["device"] == ocl.HOST
    p = subprocess.run(cmd[:-3] + ["--device", "cpu", "--out", str(tmp_path / "named")], capture_output=True,
                       text=True, env=env)
    assert p.returncode == 2 and p.stderr.strip().startswith("error:")
    assert "cannot build" in p.stderr or "no OpenCL platform" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    p = subprocess.run([sys.executable, "-m", "flame_tomography", "devices", "--require", "--no-timing"],
                       capture_output=True, text=True, env=env)
    assert p.returncode == 1 and "used: host" in p.stdout


def test_a_slow_host_assembly_is_announced_before_it_starts(monkeypatch, tmp_path):
    """On the host path a matrix whose assembly would take minutes is said before any work,
    with the estimate and the fix; a fast one is not."""
    from flame_tomography.backend.model.backends.assembled.choice import DEFAULT_RATES, Rates
    from flame_tomography.backend.model.backends.assembled.estimates import estimate_nnz
    from flame_tomography.backend.model.resources import check_model
    monkeypatch.setenv("FLAME_TOMOGRAPHY_CACHE", str(tmp_path))
    monkeypatch.setenv(ocl.FAIL_BUILDS_ENV, "all")
    sc = Scene.from_dict(scenes.scene(scenes.plenoptic("p")))
    nnz = estimate_nnz(sc.cameras[0], sc.volume)

    def rates(seconds_per_nnz):
        r = Rates(**DEFAULT_RATES)
        r.assembly_s_per_nnz = {"plenoptic": seconds_per_nnz, "single_lens": seconds_per_nnz}
        return r
    monkeypatch.setattr(Rates, "for_device", staticmethod(lambda *a, **k: rates(600.0 / nnz)))
    with pytest.warns(ocl.DeviceWarning, match=r"camera\[p\]: on the host its matrix .* takes about 10 min"):
        est = check_model(sc.cameras[0], sc.volume, "opencl")
    assert est.host_parts["assembled matrix"] > 0
    monkeypatch.setattr(Rates, "for_device", staticmethod(lambda *a, **k: rates(1.0 / nnz)))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*takes about")
        check_model(sc.cameras[0], sc.volume, "opencl")
