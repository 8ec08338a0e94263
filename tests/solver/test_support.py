"""The support (backend/measurements/support.py): "auto" from the images keeps the flame (tracer images of
phantoms at twice the grid's resolution with read noise; also with a camera's pose off by
a pixel and a flame whose mantle is dim), "none", a volume file, and a file of the wrong
shape as one clear line through the CLI."""
import json

import numpy as np
import pytest
import tracer_data as T
from solver_helpers import _opencl_ok

from flame_tomography.backend.measurements.support import SupportError, dilate3d
from flame_tomography.backend.model.volume import downsample
from flame_tomography.backend.scene.scene import ReconstructionSettings as S
from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.solver import build_operators, build_problem, reconstruct

BACKEND = "opencl" if _opencl_ok() else "csr"
GAINS = {"plen": 1.0, "left": 2.0, "right": 0.5}
#: one pixel of the single-lens cameras, at the volume's centre (10 mm over 48 pixels)
PIXEL_MM = 10.0 / 48


def images(kind, peak=1000.0, read=2.0):
    return {cam: T.noisy(T.clean(kind, cam), peak, read, GAINS[cam], seed=i)[0]
            for i, cam in enumerate(("plen", "left", "right"))}


@pytest.fixture(scope="module")
def scene_ops():
    return T.scene_and_operators(BACKEND)


def leakage(support, kind):
    truth = downsample(T.truth(kind), T.FINE)
    return float(truth[~support].sum() / truth.sum())


@pytest.mark.parametrize("kind,pose_error", [("torch", None), ("torch", (1, 0)), ("torch", (0, 1)),
                                             ("plume", None)])
def test_auto_support_keeps_the_flame(scene_ops, kind, pose_error):
    """Less than 0.5 % of the truth's emission lies outside the support (measured: 0 in every
    case; the support is 68–72 % of the voxels for the torch, 86 % for the plume, whose mantle
    shines at 4 % of the core).  With ``pose_error`` the scene's left camera looks one pixel
    off (right, up) from the camera that took the images."""
    sc, ops = scene_ops
    if pose_error is not None:
        d = T.scene_dict()
        cam = d["camera"][1]
        cam["look_at"] = [pose_error[0] * PIXEL_MM, pose_error[1] * PIXEL_MM, 0.0]
        sc = Scene.from_dict(d)
        ops = dict(ops) | build_operators(sc, ["left"], backend=BACKEND)
    pb = build_problem(sc, images(kind), settings=S(iterations=1), backend=BACKEND, operators=ops)
    info = pb.info()["support"]
    assert info["mode"] == "auto" and info["voxels"] == int(pb.support.sum())
    assert leakage(pb.support, kind) < 0.005
    assert info["fraction"] < (0.8 if kind == "torch" else 0.9)        # it holds voxels at zero
    assert all(c["dark_voxels"] > 0 for n, c in info["cameras"].items() if n != "plen")


def test_support_holds_voxels_at_zero_and_is_reported(scene_ops, tmp_path):
    """Voxels off the support stay 0 (a warm start there is clipped); "none" frees all;
    report.json gives the support's size."""
    from flame_tomography.backend.files.outputs import write_reconstruction
    sc, ops = scene_ops
    data = images("torch")
    r = reconstruct(sc, data, settings=S(iterations=5), backend=BACKEND, operators=ops,
                    x0=np.ones(sc.volume.shape))
    pb = build_problem(sc, data, settings=S(iterations=1), backend=BACKEND, operators=ops)
    assert np.all(r.volume[~pb.support] == 0) and r.volume[pb.support].max() > 0
    write_reconstruction(sc, r, tmp_path)
    rep = json.loads((tmp_path / "report.json").read_text())["problem"]["support"]
    assert rep["voxels"] == int(pb.support.sum()) and rep["fraction"] == pytest.approx(pb.support.mean())
    none = build_problem(sc, data, settings=S(iterations=1, support="none"), backend=BACKEND, operators=ops)
    assert none.support.all()
    assert none.info()["support"] == {"mode": "none", "voxels": 4096, "fraction": 1.0, "unobserved_voxels": 0}


def test_support_from_a_volume_file(scene_ops, tmp_path):
    sc, ops = scene_ops
    mask = np.zeros(sc.volume.shape)
    mask[4:12, 2:14, 4:12] = 0.5
    np.save(tmp_path / "mask.npy", mask)
    sc = Scene.from_dict(T.scene_dict(reconstruction={"support": "mask.npy"}), base_dir=tmp_path)
    r = reconstruct(sc, images("torch"), backend=BACKEND, operators=ops, settings=S(iterations=3, support="mask.npy"))
    assert np.all(r.volume[mask == 0] == 0) and r.info["support"]["mode"] == "file"
    assert r.info["support"]["voxels"] == int((mask > 0).sum())
    with pytest.raises(SupportError, match=r"reconstruction.support = 'nowhere.npy': .* does not exist"):
        build_problem(sc, images("torch"), settings=S(support="nowhere.npy"), backend=BACKEND, operators=ops)


def test_wrong_shape_support_file_is_one_line_through_the_cli(tmp_path, capsys):
    """`reconstruct` with a support volume of the wrong shape: exit status 2, one line naming
    the file, both shapes and the fix; nothing written."""
    import scenes

    from flame_tomography.backend.cli.main import main
    from flame_tomography.backend.files.io import write_image
    d = scenes.scene(scenes.single_lens("a", pixels=16, pitch=0.1, k=2), shape=(6, 6, 6), voxel=5.0)
    d["reconstruction"] = {"iterations": 2, "support": "mask.npy"}
    (tmp_path / "scene.toml").write_text(Scene.from_dict(d).to_toml())
    np.save(tmp_path / "mask.npy", np.ones((4, 5, 6)))
    write_image(tmp_path / "images" / "a.exr", np.random.default_rng(0).uniform(0, 1, (16, 16)).astype(np.float32))
    out = tmp_path / "out"
    code = main(["reconstruct", str(tmp_path / "scene.toml"), "--images", str(tmp_path / "images"), "--out", str(out),
                 "--backend", "numpy", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("error: reconstruction.support = 'mask.npy': ")
    assert "mask.npy has shape [4, 5, 6]" in err[0]
    assert "the grid ([volume].shape) is [6, 6, 6]" in err[0] and "give a volume of the grid's shape" in err[0]
    assert not (out / "recon.npy").exists()


def test_dilation_is_the_26_neighbourhood():
    m = np.zeros((5, 5, 5), bool)
    m[2, 2, 2] = True
    d = dilate3d(m, 1)
    assert d.sum() == 27 and d[1:4, 1:4, 1:4].all()
    assert dilate3d(m, 2).sum() == 125
