"""The assembled operator (backend/model/backends/assembled/): the matrix equals the matrix-free operator,
the disk cache is keyed by everything the matrix depends on and survives a restart, and
``auto`` picks what its estimates say."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import scenes

from flame_tomography.backend.files import io
from flame_tomography.backend.model.backends.assembled import cache as matrix_cache
from flame_tomography.backend.model.backends.assembled import matrices
from flame_tomography.backend.model.backends.assembled.cache import (
    _WRITER,
    IDLE_WRITER,
    AssemblyCache,
    assembled_matrix,
    cache_writes_after,
    clear_memory,
    fingerprint,
    wait_for_cache_writes,
)
from flame_tomography.backend.model.backends.assembled.choice import (
    CACHED_RUNS,
    Rates,
    choose,
    device_key,
    probe_setup,
    rate_kind,
)
from flame_tomography.backend.model.backends.assembled.estimates import BUILD_BYTES_PER_NNZ, estimate_nnz, product_work
from flame_tomography.backend.model.backends.assembled.matrices import (
    CameraCells,
    _canonical_csr,
    _csr_from_parts,
    assemble,
)
from flame_tomography.backend.model.backends.assembled.products import AssembledOperator
from flame_tomography.backend.model.backends.assembled.threads import host_threads, thread_limit
from flame_tomography.backend.scene.scene import Scene


def _opencl_ok() -> bool:
    try:
        from flame_tomography.backend.model.backends.opencl import choose_device
        choose_device(None)
        return True
    except Exception:  # noqa: BLE001
        return False


OPENCL = _opencl_ok()

CAMERAS = {
    "single axial": scenes.single_lens(k=4, defocus=40.0),
    "single rotated": scenes.single_lens(yaw=30.0, pitch_deg=12.0, k=4),
    "single rotated, oversample 1": scenes.single_lens(yaw=-25.0, k=3) | {
        "model": {"angular_basis": "pillbox", "angular_samples": [3, 3], "rotation_oversample": 1}},
    "plenoptic hex": scenes.plenoptic(k=4),
    "plenoptic rect, rotated": scenes.plenoptic(k=3, yaw=20.0, pattern="rect", focal_lengths=(2.9, 3.1)),
    "plenoptic hex, array turned and shifted": scenes.plenoptic(k=3, rotation=7.0, offset=(0.061, -0.017),
                                                               detector_offset=(0.033, 0.021)),
}


def _rel(a, b):
    return float(np.linalg.norm(np.ravel(a) - np.ravel(b)) / np.linalg.norm(np.ravel(b)))


@pytest.mark.parametrize("basis", ["pillbox", "dirac"])
@pytest.mark.parametrize("name", list(CAMERAS))
def test_assembled_equals_matrix_free(name, basis, rng):
    """Forward and adjoint of the float32 matrix against the matrix-free operator (OpenCL,
    float32) and the float64 reference, over all cells and over ordered subsets; the float64
    assembly against the reference to 1e-12."""
    cam = dict(CAMERAS[name])
    cam["model"] = dict(cam["model"], angular_basis=basis)
    sc = Scene.from_dict(scenes.scene(cam, shape=(9, 8, 10)))
    ref = sc.system_model("cam" if "single" in name else "plen", backend="numpy")
    mf = sc.system_model(ref.camera.name) if OPENCL else None
    x = rng.random(ref.volume_shape)
    y = rng.random(ref.image_shape)
    masks = [None, ref.subsets(3)[1], rng.random(ref.angular_shape) < 0.4]
    for cells in masks:
        M = assemble(ref, cells)
        assert M.dtype == np.float32 and M.indices.dtype == np.int32 and M.indptr.dtype == np.int32
        assert M.shape == ref.shape
        fx, gy = ref.forward(x, cells=cells), ref.adjoint(y, cells=cells)
        assert _rel(M @ x.ravel(), fx) < 1e-5
        assert _rel(M.T @ y.ravel(), gy) < 1e-5
        if mf is not None:
            assert _rel(M @ x.ravel(), mf.forward(x.astype(np.float32), cells=cells)) < 1e-5
            assert _rel(M.T @ y.ravel(), mf.adjoint(y.astype(np.float32), cells=cells)) < 1e-5
    M64 = assemble(ref, masks[1], dtype=np.float64)
    assert _rel(M64 @ x.ravel(), ref.forward(x, cells=masks[1])) < 1e-12
    assert _rel(M64.T @ y.ravel(), ref.adjoint(y, cells=masks[1])) < 1e-12


def test_assembled_matches_old_to_sparse():
    """The fast assembly and the reference's explicit CSR are the same matrix."""
    sc = Scene.from_dict(scenes.scene(scenes.single_lens(yaw=20.0, k=2, pixels=24),
                                      scenes.plenoptic(k=2, pixels=32), shape=(8, 8, 8)))
    for name in sc.camera_names:
        A = sc.system_model(name, backend="numpy")
        old = A.to_sparse().toarray()
        new = assemble(A, dtype=np.float64).toarray()
        assert np.abs(new - old).max() <= 1e-12 * np.abs(old).max()


#: cameras beyond ``CAMERAS`` for the estimate: other pixels, pitch, cells, lattice, basis, pose
ESTIMATE_CAMERAS = [scenes.single_lens(pixels=96, pitch=0.03, k=6), scenes.single_lens(yaw=45.0, k=5, defocus=-60.0),
                    scenes.plenoptic(pixels=96, k=5, pattern="rect"),
                    scenes.plenoptic(pixels=96, k=4, yaw=-30.0, basis="dirac")]


def test_nnz_estimate_within_ten_percent():
    """The estimate that decides whether a matrix fits and what its assembly costs, from the
    geometry alone, against the assembled matrices of single-lens and plenoptic cameras (hex and
    square lattices, turned and shifted arrays, rotated and axis-aligned)."""
    cams = list(CAMERAS.values()) + ESTIMATE_CAMERAS
    sc = Scene.from_dict(scenes.scene(*(dict(c, name=f"c{i}") for i, c in enumerate(cams))))
    for cam in sc.cameras:
        true = assemble(CameraCells(cam, sc.volume).model()).nnz      # not kept: no other test finds it
        assert 0.9 < estimate_nnz(cam, sc.volume) / true < 1.1, cam.name


def test_camera_frame_nnz_estimate_within_ten_percent(monkeypatch):
    """... and of the camera-frame matrix a rotated camera is assembled through (its build memory)."""
    import scipy.sparse as sp
    sc = Scene.from_dict(scenes.scene(CAMERAS["single rotated"], CAMERAS["plenoptic rect, rotated"]))
    estimates = {cam.name: estimate_nnz(cam, sc.volume, camera_frame=True) for cam in sc.cameras}
    monkeypatch.setattr(matrices, "resampling_matrix", lambda rs: sp.identity(
        int(np.prod([g.n for g in rs.out_grid])), format="csr"))            # stop before the resampling
    for cam in sc.cameras:
        true = assemble(CameraCells(cam, sc.volume).model()).nnz
        assert 0.9 < estimates[cam.name] / true < 1.1, cam.name


# -- the cache --------------------------------------------------------------------------

def _scene(**model):
    cam = scenes.single_lens(yaw=30.0, k=3, pixels=24)
    cam["model"] = dict(cam["model"], **model)
    return Scene.from_dict(scenes.scene(cam, shape=(8, 8, 8)))


def test_cache_survives_a_restart(tmp_path):
    sc = _scene()
    cam, grid = sc.cameras[0], sc.volume
    info: dict = {}
    M = assembled_matrix(cam, grid, cache=tmp_path, info=info)
    assert info["source"] == "built"
    wait_for_cache_writes()                      # written on a background thread
    assert [f.suffix for f in (tmp_path / "matrices").iterdir()] == [".csr"]
    clear_memory()
    info = {}
    M2 = assembled_matrix(cam, grid, cache=tmp_path, info=info)
    assert info["source"] == "disk" and (M != M2).nnz == 0
    # a new process finds it too, without assembling
    code = ("import sys; sys.path.insert(0, 'tests'); import scenes;"
            "from flame_tomography.backend.model.backends.assembled import cache as a;"
            "from flame_tomography.backend.scene.scene import Scene; a.assemble = None;"
            "c = scenes.single_lens(yaw=30.0, k=3, pixels=24); sc = Scene.from_dict(scenes.scene(c, shape=(8, 8, 8)));"
            f"i = {{}}; M = a.assembled_matrix(sc.cameras[0], sc.volume, cache={str(tmp_path)!r}, info=i);"
            "print(i['source'], M.nnz)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=str(Path(__file__).resolve().parents[2]))
    assert out.stdout.split() == ["disk", str(M.nnz)]


def test_cache_key_follows_every_input():
    sc = _scene()
    cam, grid = sc.cameras[0], sc.volume
    base = fingerprint(cam, grid)
    assert fingerprint(dataclasses.replace(cam, name="other"), grid) == base      # names do not matter
    changed = [dataclasses.replace(cam, position=(cam.position[0] + 1e-6,) + tuple(cam.position[1:])),
               dataclasses.replace(cam, look_at=(0.0, 0.1, 0.0)), dataclasses.replace(cam, up=(0.1, 1.0, 0.0)),
               dataclasses.replace(cam, focal_length=cam.focal_length * 1.001),
               dataclasses.replace(cam, lens_radius=4.0), dataclasses.replace(cam, pixels=(24, 25)),
               dataclasses.replace(cam, pitch=0.041), dataclasses.replace(cam, detector_distance=31.0)]
    for field, value in (("angular_basis", "dirac"), ("angular_samples", (3, 4)), ("rotation_oversample", 1),
                         ("array_pitch", 0.02)):
        changed.append(dataclasses.replace(cam, model=dataclasses.replace(cam.model, **{field: value})))
    plen = Scene.from_dict(scenes.scene(scenes.plenoptic(k=2))).cameras[0]
    mla = plen.microlens_array
    plen_keys = {fingerprint(plen, grid)} | {
        fingerprint(dataclasses.replace(plen, microlens_array=dataclasses.replace(mla, **{f: v})), grid)
        for f, v in (("distance_from_lens", 111.0), ("distance_to_detector", 2.1), ("radius", 0.09),
                     ("focal_lengths", (2.8, 3.0)), ("pattern", "rect"), ("pitch", 0.21),
                     ("rotation", 0.01), ("offset", (0.0, 1e-4)))}
    plen_keys.add(fingerprint(dataclasses.replace(plen, detector_offset=(1e-4, 0.0)), grid))
    assert len(plen_keys) == 10
    grids = [dataclasses.replace(grid, shape=(8, 8, 9)), dataclasses.replace(grid, voxel_size=(4.0, 4.0, 4.1)),
             dataclasses.replace(grid, center=(0.0, 0.0, 0.5))]
    keys = {base} | {fingerprint(c, grid) for c in changed} | {fingerprint(cam, g) for g in grids}
    keys |= {fingerprint(cam, grid, np.eye(3, dtype=bool))}
    assert len(keys) == 1 + len(changed) + len(grids) + 1


@pytest.mark.parametrize("damage", ["truncated", "garbage", "other key", "bad index"])
def test_damaged_cache_file_is_rebuilt(tmp_path, damage):
    sc = _scene()
    cam, grid = sc.cameras[0], sc.volume
    M = assembled_matrix(cam, grid, cache=tmp_path)
    clear_memory()
    key = fingerprint(cam, grid)
    path = AssemblyCache.of(tmp_path).path(key)
    wait_for_cache_writes()
    raw = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(raw[: len(raw) // 2])
    elif damage == "garbage":
        path.write_bytes(b"not a matrix" * 10)
    else:
        with open(path, "rb") as fh:
            records = [np.load(fh) for _ in range(5)]          # header, key, data, indices, indptr
        if damage == "other key":
            records[1] = np.frombuffer(("0" * 64).encode(), np.uint8)
        else:
            records[3] = records[3].copy()
            records[3][0] = 10 ** 6
        with open(path, "wb") as fh:
            for r in records:
                np.save(fh, r)
    info: dict = {}
    M2 = assembled_matrix(cam, grid, cache=tmp_path, info=info)
    assert info["source"] == "built" and "cache_problem" in info
    assert (M != M2).nnz == 0
    clear_memory()
    info = {}
    assembled_matrix(cam, grid, cache=tmp_path, info=info)
    assert info["source"] == "disk"                  # the rebuilt file replaced the damaged one


def test_cache_is_written_in_the_background_and_tidied(tmp_path, monkeypatch):
    sc = _scene()
    cam, grid = sc.cameras[0], sc.volume
    folder = tmp_path / "matrices"
    folder.mkdir()
    stale, fresh, old = folder / ".abc.csr", folder / ".def.csr", folder / ("1" * 64 + ".npz")
    for f in (stale, fresh, old):
        f.write_bytes(b"left by a killed run")
    os.utime(stale, (1e9, 1e9))
    release = threading.Event()
    atomic_write = io.atomic_write

    def slow(path, write):
        release.wait(10)
        return atomic_write(path, write)
    monkeypatch.setattr(io, "atomic_write", slow)
    M = assembled_matrix(cam, grid, cache=tmp_path)
    path = AssemblyCache.of(tmp_path).path(fingerprint(cam, grid))
    assert not path.exists()                         # returned before its file is written
    clear_memory()
    release.set()
    info: dict = {}
    M2 = assembled_matrix(cam, grid, cache=tmp_path, info=info)   # waits for the write, reads it
    assert info["source"] == "disk" and (M != M2).nnz == 0
    assert sorted(f.name for f in folder.iterdir()) == sorted([path.name, fresh.name])


@pytest.mark.skipif(not IDLE_WRITER, reason="idle scheduling is Linux's")
def test_cache_writer_runs_at_idle_priority(tmp_path):
    sc = _scene()
    assembled_matrix(sc.cameras[0], sc.volume, cache=tmp_path)
    assert _WRITER[0].submit(os.sched_getscheduler, 0).result() == os.SCHED_IDLE
    assert os.sched_getscheduler(0) != os.SCHED_IDLE          # not the caller's


def test_cache_writes_wait_for_the_end_of_a_solve(tmp_path, monkeypatch):
    monkeypatch.setattr(matrix_cache, "IDLE_WRITER", False)           # elsewhere than Linux: held
    sc = _scene()
    cam, grid = sc.cameras[0], sc.volume
    path = AssemblyCache.of(tmp_path).path(fingerprint(cam, grid))
    with cache_writes_after():
        assembled_matrix(cam, grid, cache=tmp_path)
        wait_for_cache_writes()                  # nothing is queued yet: the write is held
        assert not path.exists()
    wait_for_cache_writes()
    assert path.is_file()


def test_thread_limit_is_the_threads_own():
    seen = {}
    with thread_limit(1):
        seen["inside"] = host_threads()
        t = threading.Thread(target=lambda: seen.setdefault("other thread", host_threads()))
        t.start()
        t.join()
    assert seen["inside"] == 1 and seen["other thread"] == host_threads()


def test_cameras_assembled_side_by_side_keep_the_scene_order(tmp_path):
    from flame_tomography.backend.solver import build_operators
    sc = Scene.from_dict(scenes.scene(scenes.single_lens(yaw=30.0, k=3, pixels=24), scenes.plenoptic(k=2),
                                      scenes.single_lens(yaw=-30.0, k=3, pixels=24, name="right"),
                                      shape=(8, 8, 8)))
    ops = build_operators(sc, backend="assembled", cache=tmp_path)
    assert list(ops) == sc.camera_names
    x = np.random.default_rng(1).random(sc.volume.shape).astype(np.float32)
    for name, op in ops.items():
        alone = assemble(sc.system_model(name, backend="numpy"))
        assert np.array_equal(op.forward(x).ravel(), alone @ x.ravel())


# -- the automatic choice ---------------------------------------------------------------

RATES = Rates({"single_lens": 2e-9, "plenoptic": 2e-9}, 4e-9, None, {"single_lens": 1e-6, "plenoptic": 5e-7})


def test_auto_picks_what_the_estimates_say(tmp_path):
    sc = Scene.from_dict(scenes.scene(scenes.plenoptic(k=4), scenes.single_lens(yaw=30.0, k=4)))
    for cam in sc.cameras:
        small = choose(cam, sc.volume, 200, cache=tmp_path, rates=RATES, host_bytes=8e9)
        assert small.backend == "assembled" and "assembly" in small.reason
        assert small.seconds_assembled < small.seconds_matrix_free
        nnz = estimate_nnz(cam, sc.volume)
        tight = choose(cam, sc.volume, 200, cache=tmp_path, rates=RATES,
                       host_bytes=BUILD_BYTES_PER_NNZ * nnz)       # the matrix does not fit
        assert tight.backend == "opencl" and "host memory" in tight.reason
        slow_csr = dataclasses.replace(RATES, csr_s_per_nnz=1.0)
        assert choose(cam, sc.volume, 200, cache=tmp_path, rates=slow_csr, host_bytes=8e9).backend == "opencl"
        slow_build = dataclasses.replace(RATES, assembly_s_per_nnz={cam.kind: 1e-3})
        one = choose(cam, sc.volume, 1, cache=tmp_path, rates=slow_build, host_bytes=8e9)
        assert one.backend == "opencl"               # one product does not pay for a slow assembly
        assembled_matrix(cam, sc.volume, cache=tmp_path)
        cached = choose(cam, sc.volume, 1, cache=tmp_path, rates=slow_build, host_bytes=8e9)
        assert cached.backend == "assembled" and "cache" in cached.reason


def test_auto_prices_an_occluded_camera_with_its_own_assembly_rate(tmp_path):
    """A camera behind an occluder assembles through the occluders' plane, several times slower
    per non-zero: its rate (``occluded``), not its kind's, decides."""
    from flame_tomography.backend.model.occluders import Occluder
    sc = Scene.from_dict(scenes.scene(scenes.single_lens(yaw=30.0, k=4)))
    open_cam = sc.cameras[0]
    behind = dataclasses.replace(open_cam, occluders=(Occluder(distance=50.0, shape="slit", width=20.0),))
    assert rate_kind(open_cam) == "single_lens" and rate_kind(behind) == "occluded"
    rates = dataclasses.replace(RATES, assembly_s_per_nnz={"single_lens": 1e-6, "plenoptic": 5e-7, "occluded": 1e-3})
    assert choose(open_cam, sc.volume, 200, cache=tmp_path, rates=rates, host_bytes=8e9).backend == "assembled"
    slow = choose(behind, sc.volume, 200, cache=tmp_path, rates=rates, host_bytes=8e9)
    assert slow.backend == "opencl" and slow.seconds_assembled > 1e-3 * estimate_nnz(behind, sc.volume) / CACHED_RUNS


def test_auto_keeps_a_camera_carried_between_planes_matrix_free(tmp_path):
    """Through two occluders' planes (or one on a plenoptic camera) the light field goes plane
    to plane, which the assembly builds cell by cell: matrix-free, whatever the rates say."""
    from flame_tomography.backend.model.occluders import Occluder
    sc = Scene.from_dict(scenes.scene(scenes.plenoptic(k=3), scenes.single_lens(yaw=30.0, k=3)))
    plen, single = sc.cameras
    cheap = dataclasses.replace(RATES, assembly_s_per_nnz={"single_lens": 1e-12, "plenoptic": 1e-12,
                                                           "occluded": 1e-12})
    slit = Occluder(distance=50.0, shape="slit", width=20.0)
    one = dataclasses.replace(single, occluders=(slit,))
    two = dataclasses.replace(single, occluders=(slit, Occluder(distance=-5.0, shape="disc", radius=0.2, invert=True)))
    behind = dataclasses.replace(plen, occluders=(slit,))
    assert choose(one, sc.volume, 200, cache=tmp_path, rates=cheap, host_bytes=64e9).backend == "assembled"
    for cam in (two, behind):
        ch = choose(cam, sc.volume, 200, cache=tmp_path, rates=cheap, host_bytes=64e9)
        assert ch.backend == "opencl" and "plane" in ch.reason


def _paying_off_in(runs: float, cam, grid, products=50):
    """Rates under which the camera's assembly costs ``runs`` times its matrix-free products
    (host products free)."""
    nnz, t_mf = estimate_nnz(cam, grid), products * 2e-9 * product_work(cam, grid)
    return Rates({cam.kind: 2e-9}, 1e-15, None, {cam.kind: runs * t_mf / nnz}, True)


def test_auto_shares_the_assembly_among_the_runs_a_cached_matrix_serves(tmp_path):
    """An assembly that pays off over two runs is chosen when the cache keeps the matrix for the
    next runs; with the cache off (or not writable) the whole assembly is counted."""
    sc = Scene.from_dict(scenes.scene(scenes.plenoptic(k=3), scenes.single_lens(yaw=30.0, k=3)))
    for cam in sc.cameras:
        rates = _paying_off_in(2.0, cam, sc.volume)
        shared = choose(cam, sc.volume, 50, cache=tmp_path, rates=rates, host_bytes=8e9)
        assert shared.backend == "assembled", shared.reason
        assert f"shared by the {CACHED_RUNS} runs" in shared.reason
        whole = choose(cam, sc.volume, 50, cache=False, rates=rates, host_bytes=8e9)
        assert whole.backend == "opencl" and "counted whole (cache off)" in whole.reason
        assert whole.seconds_assembled > shared.seconds_assembled
        slow = _paying_off_in(CACHED_RUNS + 1.0, cam, sc.volume)       # not even over the cached runs
        assert choose(cam, sc.volume, 50, cache=tmp_path, rates=slow, host_bytes=8e9).backend == "opencl"
    if os.geteuid() != 0:                         # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        try:
            ch = choose(sc.cameras[1], sc.volume, 50, cache=locked, rates=_paying_off_in(2.0, sc.cameras[1],
                        sc.volume), host_bytes=8e9)
            assert ch.backend == "opencl" and "cache not writable" in ch.reason
        finally:
            locked.chmod(0o700)


def test_auto_measures_the_rates_of_this_machine(tmp_path, monkeypatch):
    """``auto`` without rates measures them once on this machine and keeps them under its device
    key; no working OpenCL device (any error from the device chooser) leaves only the host's
    rates, the matrix-free one infinite, and the matrix is assembled."""
    from flame_tomography.backend.model import system
    from flame_tomography.backend.model.backends import opencl as opencl_model

    def no_device(*args, **kwargs):
        raise RuntimeError("no OpenCL device works")

    real_model = system.SystemModel

    def host_only(*args, backend="opencl", **kwargs):
        if backend != "numpy":
            no_device()
        return real_model(*args, backend=backend, **kwargs)

    monkeypatch.setattr(opencl_model, "choose_device", no_device)
    monkeypatch.setattr(system, "SystemModel", host_only)
    key = device_key(None)
    assert key.endswith("no-opencl")
    measured = []
    real_measure = Rates.measure
    monkeypatch.setattr(Rates, "measure", staticmethod(lambda device=None: measured.append(1)
                                                           or real_measure(device)))
    sc = Scene.from_dict(scenes.scene(scenes.single_lens(yaw=30.0, k=3, pixels=24), shape=(8, 8, 8)))
    ch = choose(sc.cameras[0], sc.volume, 50, cache=tmp_path, host_bytes=8e9)
    assert measured == [1] and ch.backend == "assembled" and ch.seconds_matrix_free == float("inf")
    kept = json.loads((tmp_path / "rates.json").read_text())[key]
    assert kept["mf_s_per_unit"]["single_lens"] == float("inf") and kept["device_csr_s_per_nnz"] is None
    assert kept["csr_s_per_nnz"] > 0 and all(r > 0 for r in kept["assembly_s_per_nnz"].values())
    choose(sc.cameras[0], sc.volume, 50, cache=tmp_path, host_bytes=8e9)
    assert measured == [1]                        # read back, not measured again


def test_rates_are_measured_once_and_kept(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(Rates, "measure", staticmethod(lambda device=None: calls.append(1) or RATES))
    a = Rates.for_device(None, tmp_path)
    b = Rates.for_device(None, tmp_path)
    assert calls == [1] and (tmp_path / "rates.json").is_file()
    assert b.measured and b.csr_s_per_nnz == a.csr_s_per_nnz


def test_build_operators_auto_reports_each_choice(tmp_path, monkeypatch):
    from flame_tomography.backend.solver import build_operators
    monkeypatch.setattr(Rates, "for_device", staticmethod(lambda device=None, cache=None, measure=True: RATES))
    sc = Scene.from_dict(scenes.scene(scenes.single_lens(yaw=30.0, k=3, pixels=24), shape=(8, 8, 8)))
    ops = build_operators(sc, backend="auto", cache=tmp_path, iterations=50)
    ch = ops["cam"].choice
    assert ch["backend"] == "assembled" and "applied" in ch["reason"]
    A = sc.system_model("cam", backend="numpy")
    x = np.random.default_rng(0).random(A.volume_shape)
    assert _rel(ops["cam"].forward(x), A.forward(x)) < 1e-5


@pytest.mark.skipif(not OPENCL, reason="no OpenCL device")
def test_device_products_equal_host(rng):
    import pyopencl.array as cla
    sc = Scene.from_dict(scenes.scene(scenes.plenoptic(k=3), scenes.single_lens(yaw=30.0, k=3)))
    for cam in sc.cameras:
        A = sc.system_model(cam.name)
        M = assembled_matrix(cam, sc.volume, cache=False)
        host = AssembledOperator(M, A.image_shape, A.volume_shape)
        dev = AssembledOperator(M, A.image_shape, A.volume_shape, queue=A.queue)
        x = rng.random(A.volume_shape).astype(np.float32)
        y = rng.random(A.image_shape).astype(np.float32)
        assert _rel(dev.forward(cla.to_device(A.queue, x)).get(), host.forward(x)) < 1e-6
        assert _rel(dev.adjoint(cla.to_device(A.queue, y)).get(), host.adjoint(y)) < 1e-6
        assert _rel(dev.forward(x), host.forward(x)) < 1e-6        # host arrays in, host arrays out
        assert _rel(dev.adjoint(y), host.adjoint(y)) < 1e-6
        for d in dev._dev:                        # the work-group-per-row kernel too
            d.group = 32
        assert _rel(dev.forward(cla.to_device(A.queue, x)).get(), host.forward(x)) < 1e-6
        assert _rel(dev.adjoint(cla.to_device(A.queue, y)).get(), host.adjoint(y)) < 1e-6


@pytest.mark.skipif(not OPENCL, reason="no OpenCL device")
@pytest.mark.parametrize("subsets", [1, 2])
def test_reconstruct_assembled_equals_matrix_free(subsets, tmp_path):
    """The same FISTA iterates from either operator (float32 both), with ordered subsets
    (only the subset matrices are assembled)."""
    from flame_tomography.backend.simulate import simulate
    from flame_tomography.backend.solver import reconstruct
    sc = Scene.from_dict(scenes.scene(scenes.plenoptic(k=4), scenes.single_lens(yaw=30.0, k=4), shape=(10, 10, 10)))
    images, _ = simulate(sc, backend="opencl")
    st = dataclasses.replace(sc.reconstruction, iterations=6, subsets=subsets)
    mf = reconstruct(sc, images, settings=st, backend="opencl")
    r = reconstruct(sc, images, settings=st, backend="assembled")
    assert _rel(r.volume, mf.volume) < 1e-4
    assert {n: c["backend"] for n, c in r.info["operators"].items()} == {"plen": "assembled", "cam": "assembled"}


def test_host_product_on_several_threads_is_bit_identical():
    """HostCSR splits the rows across threads; every row's sum is the plain product's; the
    adjoint equals ``M.T @ y`` to float32 rounding."""
    import scipy.sparse as sp

    from flame_tomography.backend.model.backends.assembled.products import HostCSR
    rng = np.random.default_rng(3)
    M = sp.random(5000, 3000, density=0.08, format="csr", random_state=rng, dtype=np.float32)
    x = rng.standard_normal(3000).astype(np.float32)
    split = HostCSR(M, threads=3)
    assert len(split.blocks) == 3 and split.blocks[0][0] == 0 and split.blocks[-1][1] == 5000
    assert np.array_equal(split @ x, M @ x)
    assert np.array_equal(HostCSR(M, threads=1) @ x, M @ x)
    # the adjoint reads the same CSR (no transpose): per-block scatters summed in block order
    y = rng.standard_normal(5000).astype(np.float32)
    ref = M.T.astype(np.float64) @ y.astype(np.float64)
    got = split.rmatvec(y)
    assert got.dtype == np.float32 and got.shape == (3000,)
    assert np.abs(got - ref).max() < 1e-5 * np.abs(ref).max()
    assert np.array_equal(split.rmatvec(y), got)                  # the same blocks, the same sums
    assert np.array_equal(HostCSR(M, threads=1).rmatvec(y), M.T @ y)


# -- the fast assembly: threads, batches, blocks of rows -------------------------------------

@pytest.mark.parametrize("name", ["plenoptic hex", "plenoptic rect, rotated", "single rotated",
                                  "single rotated, oversample 1"])
def test_assembly_is_the_same_on_any_number_of_threads(name, monkeypatch, rng):
    """Lenslets in many small batches, rows in many CSR blocks, slices split across threads:
    the matrix is bit for bit the one of one thread, equal to rounding to the one of a single
    batch and block, and equal to the matrix-free reference."""
    sc = Scene.from_dict(scenes.scene(CAMERAS[name], shape=(9, 8, 10)))
    ref = sc.system_model("cam" if "single" in name else "plen", backend="numpy")
    whole = assemble(ref)
    monkeypatch.setattr(matrices, "LENSLET_BATCH_FLOATS", 1)          # one lenslet per batch
    monkeypatch.setattr(matrices, "CSR_BLOCK_TRIPLETS", 300)
    built = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("FLAME_TOMOGRAPHY_THREADS", threads)
        built[threads] = assemble(ref)
    one, many = built["1"], built["3"]
    assert many.has_canonical_format and one.nnz == many.nnz
    assert np.array_equal(one.indptr, many.indptr) and np.array_equal(one.indices, many.indices)
    assert np.array_equal(one.data, many.data)
    assert np.abs(many - whole).max() <= 1e-6 * np.abs(whole).max()
    x = rng.random(ref.volume_shape)
    assert _rel(many @ x.ravel(), ref.forward(x)) < 1e-5


def test_csr_from_parts_equals_scipy(monkeypatch):
    """The counting-sort CSR of triplets with duplicates, in parts of narrow row ranges and in
    many blocks of rows, is scipy's (sorted, duplicates summed; integer values: exact sums)."""
    import scipy.sparse as sp
    rng = np.random.default_rng(5)
    shape = (700, 90)
    parts = []
    for lo in range(0, 700, 50):
        n = int(rng.integers(0, 400))
        r = rng.integers(lo, min(700, lo + 80), n).astype(np.int32)
        parts.append((rng.integers(1, 9, n).astype(np.float32), r, rng.integers(0, 90, n).astype(np.int32)))
    monkeypatch.setattr(matrices, "CSR_BLOCK_TRIPLETS", 200)
    M = _csr_from_parts(parts, shape, np.float32)
    v, r, c = (np.concatenate(a) for a in zip(*parts))
    S = sp.coo_matrix((v, (r, c)), shape=shape).tocsr()
    S.sum_duplicates()
    assert np.array_equal(M.indptr, S.indptr) and np.array_equal(M.indices, S.indices)
    assert np.array_equal(M.data, S.data)
    C = _canonical_csr(v, r, c, shape)
    assert np.array_equal(C.indices, S.indices) and np.array_equal(C.data, S.data)


def test_probe_setup_is_the_scene_file_it_stands_for():
    """The device timings' cameras and grid, built from the model's classes, are what the same
    set-up written as a scene file reads as (the rates measured before stay valid)."""
    def cam(name, kind, yaw, pixels, pitch):
        c = {"name": name, "kind": kind, "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0],
             "detector": {"pixels": [pixels, pixels], "pitch": pitch},
             "model": {"angular_basis": "pillbox", "angular_samples": [8, 8]}}
        if kind == "single_lens":
            d, y = 1.0 / (1.0 / 30.0 - 1.0 / 31.3), np.radians(yaw)
            c.update(position=[d * np.sin(y), 0.0, -d * np.cos(y)], lens={"focal_length": 30.0, "radius": 5.0})
            c["detector"]["distance"] = 31.3
        else:
            c.update(position=[0.0, 0.0, -828.0], lens={"focal_length": 105.0, "radius": 4.5},
                     microlens_array={"distance_from_lens": 112.0, "distance_to_detector": 2.2, "radius": 0.1,
                                      "focal_lengths": [2.8, 3.0, 3.2], "pattern": "hex"})
        return c
    behind = dict(cam("occluded", "single_lens", 30.0, 96, 0.04),
                  occluder=[{"distance": 400.0, "shape": "slit", "width": 24.0}])
    sc = Scene.from_dict({"volume": {"shape": [24, 24, 24], "voxel_size": [2.0] * 3, "center": [0.0, 0.0, 0.0]},
                          "camera": [cam("single", "single_lens", 30.0, 96, 0.04), behind,
                                     cam("plenoptic", "plenoptic", 0.0, 128, 0.032)]})
    cameras, grid = probe_setup()
    assert cameras == list(sc.cameras) and grid == sc.volume
    assert [fingerprint(c, grid) for c in cameras] == [fingerprint(c, sc.volume) for c in sc.cameras]
