"""Resource limits are checked before any work, from counts, and refused
with the estimate and the fix; Ctrl-C stops model building (``backend/model/resources.py``)."""
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import scenes

from flame_tomography.backend import Scene
from flame_tomography.backend.cli.main import main
from flame_tomography.backend.model import resources
from flame_tomography.backend.model.resources import ResourceError, check_model, estimate_model
from flame_tomography.backend.model.system import SystemModel

# problems far too large for any machine, each refused within a couple of seconds (measured: milliseconds)
HUGE = {
    "volume 2000³ at 0.05 mm": lambda d: d["volume"].update(shape=[2000] * 3, voxel_size=[0.05] * 3),
    "detector 200000²": lambda d: d["camera"][0]["detector"].update(pixels=[200000, 200000]),
    "angular_samples [10000, 10000]": lambda d: d["camera"][0]["model"].update(angular_samples=[10000, 10000]),
}


def _scene(kind="single_lens"):
    cam = scenes.single_lens(pixels=32, pitch=0.1, k=4) if kind == "single_lens" else \
        scenes.plenoptic(pixels=64, pitch=0.02, k=4)
    return scenes.scene(cam, shape=(8, 8, 8), voxel=4.0)


@pytest.mark.parametrize("kind", ["single_lens", "plenoptic"])
@pytest.mark.parametrize("case", list(HUGE))
def test_absurd_sizes_refused_at_once_with_the_estimate(case, kind, tmp_path, capsys):
    d = _scene(kind)
    HUGE[case](d)
    path = tmp_path / "huge.toml"
    path.write_text(Scene.from_dict(d).to_toml())
    for verb in (["check", str(path)], ["simulate", str(path), "--out", str(tmp_path / "o"), "--quiet"],
                 ["simulate", str(path), "--out", str(tmp_path / "o"), "--quiet", "--backend", "numpy"]):
        t0 = time.perf_counter()
        assert main(verb) == 2, verb
        assert time.perf_counter() - t0 < 3.0, verb
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), err
        assert "needs about" in err[0] and (" GB" in err[0] or " TB" in err[0]), err
        assert "use " in err[0], err                                   # the fix
    assert not (tmp_path / "o").exists()                               # nothing was written


def test_reconstruct_refuses_before_reading_images(tmp_path, capsys):
    d = _scene()
    HUGE["angular_samples [10000, 10000]"](d)
    path = tmp_path / "huge.toml"
    path.write_text(Scene.from_dict(d).to_toml())
    t0 = time.perf_counter()
    assert main(["reconstruct", str(path), "--images", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert time.perf_counter() - t0 < 3.0
    err = capsys.readouterr().err
    assert "model.angular_samples" in err and "needs about" in err


def test_api_refuses_too(tmp_path):
    d = _scene("plenoptic")
    HUGE["detector 200000²"](d)
    sc = Scene.from_dict(d)
    t0 = time.perf_counter()
    with pytest.raises(ResourceError, match=r"camera\[plen\]: the model needs about .* smaller detector"):
        SystemModel(sc.cameras[0], sc.volume, backend="numpy")
    assert time.perf_counter() - t0 < 2.0


def test_limits_given_explicitly():
    sc = Scene.from_dict(_scene("plenoptic"))
    cam, vol = sc.cameras[0], sc.volume
    est = check_model(cam, vol, "opencl", host_bytes=1e12, device_memory=(1e12, 1e12))
    with pytest.raises(ResourceError, match="OpenCL device memory"):
        check_model(cam, vol, "opencl", host_bytes=1e12, device_memory=(est.device_bytes / 2, 1e12))
    with pytest.raises(ResourceError, match="allocates at most"):
        check_model(cam, vol, "opencl", host_bytes=1e12, device_memory=(1e12, est.largest_buffer / 2))
    with pytest.raises(ResourceError, match="host memory"):
        check_model(cam, vol, "opencl", host_bytes=est.host_bytes / 2, device_memory=(1e12, 1e12))
    assert resources.host_available() is None or resources.host_available() > 0


@pytest.mark.parametrize("kind", ["single_lens", "plenoptic"])
@pytest.mark.parametrize("yaw", [0.0, 30.0])
def test_estimate_is_close_to_what_a_model_takes(kind, yaw, opencl_device):
    """The estimate from counts against ``SystemModel.device_bytes`` of the built model."""
    cam = scenes.single_lens(pixels=48, pitch=0.05, k=4, yaw=yaw) if kind == "single_lens" else \
        scenes.plenoptic(pixels=96, pitch=0.02, k=4, yaw=yaw)
    sc = Scene.from_dict(scenes.scene(cam, shape=(12, 12, 12), voxel=3.0))
    try:
        A = sc.system_model(sc.cameras[0].name)
    except Exception as e:                     # no OpenCL device here
        pytest.skip(f"no OpenCL model: {e}")
    est = estimate_model(sc.cameras[0], sc.volume)
    ratio = est.device_bytes / A.device_bytes()
    assert 0.6 < ratio < 2.5, (ratio, est.device_parts, A.device_bytes())


def test_estimate_is_fast_and_builds_nothing():
    d = _scene("plenoptic")
    HUGE["angular_samples [10000, 10000]"](d)
    HUGE["detector 200000²"](d)
    sc = Scene.from_dict(d)
    t0 = time.perf_counter()
    est = estimate_model(sc.cameras[0], sc.volume)
    assert time.perf_counter() - t0 < 0.5
    assert est.device_bytes > 1e15


@pytest.mark.parametrize("verb", ["simulate", "reconstruct"])
def test_ctrl_c_stops_model_building_and_prints_cancelled(verb, tmp_path):
    """SIGINT while a (slow, numpy) model is being built: one line ``cancelled``, status 130,
    nothing written; also under ``reconstruct``, whose own handler only asks iterations to stop."""
    cam = scenes.plenoptic(pixels=1000, pitch=0.01, k=4)
    cam["microlens_array"]["radius"] = 0.05             # 11557 lenslets: about 10 s of plan building
    d = scenes.scene(cam, shape=(8, 8, 8), voxel=4.0)
    path = tmp_path / "slow.toml"
    path.write_text(Scene.from_dict(d).to_toml())
    extra = ""
    if verb == "reconstruct":
        from flame_tomography.backend.files.io import write_image
        write_image(tmp_path / "images" / "plen.exr", np.ones((1000, 1000), np.float32))
        extra = f", '--images', {str(tmp_path / 'images')!r}"
    code = ("import sys; from flame_tomography.backend.cli.main import main; "
            f"sys.exit(main([{verb!r}, {str(path)!r}, '--out', {str(tmp_path / 'o')!r}, '--quiet', "
            f"'--backend', 'numpy'{extra}]))")
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)                          # imports done, building the lenslet plans
    if proc.poll() is not None:
        pytest.skip(f"the model was built before the interrupt (status {proc.returncode})")
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("Ctrl-C did not stop model building within 20 s")
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "cancelled", err
    assert "Traceback" not in err
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())      # nothing written


def test_estimate_counts_rotated_boxes():
    sc = Scene.from_dict(scenes.scene(scenes.single_lens(yaw=30.0), shape=(10, 10, 10), voxel=1.0))
    shape, m, rotated = resources.camera_frame_shape(sc.cameras[0], sc.volume)
    assert rotated and m == 2 and all(n >= 20 for n in shape)
    straight = Scene.from_dict(scenes.scene(scenes.single_lens(), shape=(10, 12, 14), voxel=1.0))
    assert resources.camera_frame_shape(straight.cameras[0], straight.volume) == ((10, 12, 14), 1, False)
    assert np.isclose(resources.estimate_model(straight.cameras[0], straight.volume, "numpy").device_bytes, 0)


def test_reconstruction_counts_every_model_at_once():
    d = scenes.scene(scenes.single_lens("a", pixels=32, pitch=0.1, k=4),
                     scenes.single_lens("b", pixels=32, pitch=0.1, k=4, yaw=30), shape=(8, 8, 8), voxel=4.0)
    sc = Scene.from_dict(d)
    ests = resources.check_reconstruction(sc.cameras, sc.volume, device_memory=(1e12, 1e12))
    each = max(e.device_bytes for e in ests)
    total = sum(e.device_bytes for e in ests)
    with pytest.raises(ResourceError, match=r"the reconstruction needs about .*\(2 camera model\(s\) held at once"):
        resources.check_reconstruction(sc.cameras, sc.volume, device_memory=((each + total) / 2, 1e12))
