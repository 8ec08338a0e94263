"""The choice between a camera's assembled matrix and its matrix-free product
(``backend = "auto"``), from estimates and device rates: the matrix must fit in memory,
then the faster to the solver's products wins (``choose``).  ``Rates`` are the seconds per
unit of work on one device, timed once on a probe set-up (``probe_setup``) and kept in
``rates.json`` in the cache folder."""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ...cameras import Camera, MicrolensArray, ModelSettings, PlenopticCamera, SingleLensCamera
from ...occluders import Occluder
from ...volume import VolumeGrid
from .cache import AssemblyCache, cached_nnz, default_cache_dir, fingerprint
from .estimates import build_bytes, estimate_nnz, product_work
from .matrices import CameraCells, assemble
from .products import AssembledOperator

#: bytes per non-zero of a matrix kept for the solver (float32 value, int32 index); applied on a
#: device, the CSR of its transpose is held too (twice this)
HELD_BYTES_PER_NNZ = 8
#: used until this device's rates are measured (this project's 2-core CPU, PoCL)
DEFAULT_RATES: dict[str, Any] = {"mf_s_per_unit": {"single_lens": 2e-9, "plenoptic": 2e-9, "occluded": 2e-9},
                                 "csr_s_per_nnz": 4e-9, "device_csr_s_per_nnz": None,
                                 "assembly_s_per_nnz": {"single_lens": 5e-7, "plenoptic": 1.5e-7, "occluded": 6e-6}}
#: the layout of rates.json (rates of another layout are measured again)
RATES_FORMAT = 4
#: runs a cached matrix is expected to serve: a reconstruct is rarely run once (its repeats with
#: other settings, the frames of a sequence, a design study's variants reuse the same matrix), so
#: with a writable cache ``choose`` charges each run this share of the assembly
CACHED_RUNS = 3


def rate_kind(camera: Camera) -> str:
    """The rates a camera is priced with: its kind, or ``occluded`` for a single-lens camera
    with occluders, whose light goes through the occluders' plane in tiles (its matrix
    assembles several times slower per non-zero than an open camera's)."""
    return "occluded" if camera.plane_occluders else camera.kind


def carried_between_planes(camera: Camera) -> bool:
    """Whether the camera's model carries a light field from an occluders' plane to another
    plane (``cameras.PlaneTransfer``): a plenoptic camera with occluders, or a single-lens
    camera with occluders on more than one plane."""
    from ...occluder_planes import occluder_distances
    planes = occluder_distances(camera)
    return len(planes) > (0 if isinstance(camera, PlenopticCamera) else 1)


def device_key(device=None) -> str:
    """Names the hardware the rates belong to: the OpenCL device (platform, name, driver,
    compute units) and the host's processor count."""
    parts = [f"cpus={os.cpu_count()}"]
    try:
        import pyopencl as cl

        from ..opencl import choose_device
        dev = device if isinstance(device, cl.Device) else choose_device(device)
        parts += [dev.platform.name.strip(), dev.name.strip(), dev.driver_version.strip(),
                  f"units={dev.max_compute_units}"]
    except Exception:                   # noqa: BLE001 - no OpenCL: the host alone
        parts.append("no-opencl")
    return "|".join(parts)


@dataclass
class Rates:
    """Seconds per unit of work on one device: matrix-free (per ``product_work`` unit, per
    camera kind), a CSR forward plus adjoint per non-zero (host scipy, and on the device),
    assembly per non-zero (the plan, which both paths build, not counted).  Measured once per
    device (``measure``) and kept in the cache
    folder (``rates.json``)."""
    mf_s_per_unit: dict
    csr_s_per_nnz: float
    device_csr_s_per_nnz: float | None
    assembly_s_per_nnz: dict          # per rate_kind (a rotated camera pays for its camera-frame matrix)
    measured: bool = False

    @staticmethod
    def for_device(device=None, cache=None, measure: bool = True) -> Rates:
        """This device's rates: from this process, else ``rates.json`` in the cache folder, else
        measured (``measure``; else ``DEFAULT_RATES``) and kept in both."""
        folder = _cache_root(cache)
        key = device_key(device)
        path = folder / "rates.json" if folder is not None else None
        if (key, path) in _RATES:
            return _RATES[key, path]
        table = {}
        if path is not None and path.is_file():
            try:
                table = json.loads(path.read_text())
            except (OSError, ValueError):
                table = {}
        entry = table.get(key) if isinstance(table, dict) else None
        if isinstance(entry, dict) and entry.get("format") == RATES_FORMAT:
            rates = Rates(entry["mf_s_per_unit"], entry["csr_s_per_nnz"], entry.get("device_csr_s_per_nnz"),
                          entry["assembly_s_per_nnz"], True)
            _RATES[key, path] = rates
            return rates
        if not measure:
            return Rates(**DEFAULT_RATES)
        rates = Rates.measure(device)
        if path is None:                      # no cache folder: kept for this process only
            _RATES[key, path] = rates
        if path is not None:
            from ....files.io import OutputError, write_json
            table = table if isinstance(table, dict) else {}
            table[key] = {"format": RATES_FORMAT, "mf_s_per_unit": rates.mf_s_per_unit,
                          "csr_s_per_nnz": rates.csr_s_per_nnz,
                          "device_csr_s_per_nnz": rates.device_csr_s_per_nnz,
                          "assembly_s_per_nnz": rates.assembly_s_per_nnz}
            try:
                write_json(path, table)
            except OutputError:
                pass
        return rates

    @staticmethod
    def measure(device=None) -> Rates:
        """Time a probe set-up (a 24³ volume, a 96² single-lens camera at 30°, the same
        behind a slit, a 128² plenoptic camera; 8² cells) matrix-free and assembled, several
        seconds."""
        cameras, grid = probe_setup()
        mf, csr, dev_csr, asm = {}, [], [], {}
        for cam in cameras:
            r = _probe_camera(cam, grid, device)
            asm[rate_kind(cam)] = r["assembly"]
            csr.append(r["csr"])
            mf[rate_kind(cam)] = r["mf"]
            if r["device_csr"] is not None:
                dev_csr.append(r["device_csr"])
        return Rates(mf, float(np.median(csr)), float(np.median(dev_csr)) if dev_csr else None, asm, True)


_RATES: dict = {}                       # (device key, rates.json or None) -> rates read or measured in this process


def _probe_camera(cam, grid, device) -> dict:
    """Seconds per unit of one probe camera: assembly and CSR products per non-zero (host and
    device), matrix-free products per ``product_work`` unit (inf without OpenCL)."""
    rng = np.random.default_rng(0)
    cells = CameraCells(cam, grid)
    model = cells.model()             # the plan: both paths build it (a cached matrix needs none)
    t0 = time.perf_counter()
    M = assemble(model)
    out = {"assembly": (time.perf_counter() - t0) / max(M.nnz, 1), "mf": float("inf"), "device_csr": None}
    x = rng.random(cells.volume_shape).astype(np.float32)
    y = rng.random(cam.image_shape).astype(np.float32)
    out["csr"] = product_time(AssembledOperator(M, cam.image_shape, cells.volume_shape), x, y) / M.nnz
    try:
        from ...system import SystemModel
        A = SystemModel(cam, grid, device=device, check_memory=False)
    except Exception:                   # noqa: BLE001 - no OpenCL device: the matrix-free path is not offered
        return out
    if not A.on_device:                 # the host path: no matrix-free products either
        return out
    import pyopencl.array as cla
    out["mf"] = product_time(A, x, y) / product_work(cam, grid)
    dop = AssembledOperator(M, cam.image_shape, cells.volume_shape, queue=A.queue)
    out["device_csr"] = product_time(dop, cla.to_device(A.queue, x), cla.to_device(A.queue, y), A.queue) / M.nnz
    return out


def product_time(op, x, y, queue=None, repeats=3) -> float:
    """Best time of ``op.forward(x)`` and ``op.adjoint(y)`` (waiting for ``queue``)."""
    def product():
        op.forward(x)
        op.adjoint(y)
        if queue is not None:
            queue.finish()
    return _best(product, repeats)


def _best(f, repeats=3) -> float:
    f()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def probe_setup() -> tuple[list[Camera], VolumeGrid]:
    """The cameras and grid the device timings use (``Rates.measure``,
    ``opencl.product_seconds``): a 24³ volume of 2 mm voxels, a 96² single-lens camera at 30°,
    the same behind a 24 mm slit 400 mm in front of its lens, and a 128² plenoptic camera (hex
    lattice, three focal lengths), 8² pillbox cells each."""
    cells = ModelSettings(angular_basis="pillbox", angular_samples=(8, 8))
    look_at, up = (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)
    yaw = np.radians(30.0)
    d = 1.0 / (1.0 / 30.0 - 1.0 / 31.3)               # in focus at the volume's centre
    single = SingleLensCamera(name="single", position=(float(d * np.sin(yaw)), 0.0, float(-d * np.cos(yaw))),
                              look_at=look_at, up=up, focal_length=30.0, lens_radius=5.0, pixels=(96, 96), pitch=0.04,
                              model=cells, detector_distance=31.3)
    mla = MicrolensArray(distance_from_lens=112.0, distance_to_detector=2.2, radius=0.1,
                         focal_lengths=(2.8, 3.0, 3.2), pattern="hex")
    plenoptic = PlenopticCamera(name="plenoptic", position=(0.0, 0.0, -828.0), look_at=look_at, up=up,
                                focal_length=105.0, lens_radius=4.5, pixels=(128, 128), pitch=0.032, model=cells,
                                microlens_array=mla)
    occluded = replace(single, name="occluded", occluders=(Occluder(distance=400.0, shape="slit", width=24.0),))
    grid = VolumeGrid(shape=(24, 24, 24), voxel_size=(2.0, 2.0, 2.0), center=(0.0, 0.0, 0.0))
    return [single, occluded, plenoptic], grid


def _cache_root(cache) -> Path | None:
    if cache is False or (isinstance(cache, AssemblyCache) and not cache.enabled):
        return None
    if isinstance(cache, AssemblyCache):
        assert cache.folder is not None
        return cache.folder.parent
    return default_cache_dir() if cache in (None, True) else Path(cache)


@dataclass
class Choice:
    """What ``backend = "auto"`` picked for one camera and why (one line)."""
    camera: str
    backend: str                     # "assembled" or "opencl"
    reason: str
    nnz_estimate: float
    seconds_assembled: float
    seconds_matrix_free: float


def choose(camera, grid, products: int = 200, cache=None, device=None, rates: Rates | None = None,
           host_bytes: float | None = None, device_bytes: float | None = None, on_device: bool = False,
           cells=None) -> Choice:
    """Matrix-free or assembled for one camera: the matrix must fit (``BUILD_BYTES_PER_NNZ``
    per estimated non-zero on the host while it is built; ``HELD_BYTES_PER_NNZ``, twice on a
    device with its transpose), then the faster to ``products`` forward+adjoint pairs.  A matrix
    in the cache costs no assembly; one to be built into a writable cache costs this run a
    ``CACHED_RUNS``-th of its assembly (the later runs load it), without a cache the whole."""
    from ...resources import gib, host_available
    store = AssemblyCache.of(cache)
    key = fingerprint(camera, grid, cells)
    stored_nnz = cached_nnz(store, key)
    nnz = float(stored_nnz) if stored_nnz is not None else estimate_nnz(camera, grid)
    rates = rates or Rates.for_device(device, cache)
    have = host_available() if host_bytes is None else host_bytes
    kind = rate_kind(camera)
    mf_rate = rates.mf_s_per_unit.get(kind, max(rates.mf_s_per_unit.values()))
    t_mf = products * mf_rate * product_work(camera, grid)
    csr_rate = rates.device_csr_s_per_nnz if (on_device and rates.device_csr_s_per_nnz) else rates.csr_s_per_nnz
    asm_rate = rates.assembly_s_per_nnz.get(kind, max(rates.assembly_s_per_nnz.values()))
    t_build = 0.0 if stored_nnz is not None else asm_rate * nnz
    runs = CACHED_RUNS if stored_nnz is None and _cache_writable(store) else 1
    t_asm = t_build / runs + products * csr_rate * nnz
    held = HELD_BYTES_PER_NNZ * nnz * (2 if on_device else 1)
    need = held if stored_nnz is not None else build_bytes(camera, grid, nnz)
    size = f"{nnz / 1e6:.3g}M non-zeros{' (cached)' if stored_nnz is not None else ' (estimated)'}"
    if have is not None and need > 0.8 * have:
        return Choice(camera.name, "opencl", f"matrix-free: the matrix ({size}) needs about {gib(need)} of "
                      f"host memory, {gib(have)} available", nnz, t_asm, t_mf)
    if on_device and device_bytes is not None and held > 0.8 * device_bytes:
        return Choice(camera.name, "opencl", f"matrix-free: the matrix ({size}) needs about "
                      f"{gib(held)} of device memory, {gib(device_bytes)} there", nnz, t_asm, t_mf)
    if stored_nnz is None and np.isfinite(t_mf) and carried_between_planes(camera):
        return Choice(camera.name, "opencl", "matrix-free: its light is carried from one occluders' plane to the "
                      "next, which the assembly builds cell by cell (slow, its size not estimated)", nnz, t_asm, t_mf)
    if stored_nnz is not None:
        how = "from the cache"
    elif runs > 1:
        how = f"assembly ≈ {t_build:.1f} s shared by the {runs} runs the cached matrix serves"
    else:
        how = f"assembly ≈ {t_build:.1f} s counted whole ({'cache off' if not store.enabled else 'cache not writable'})"
    if t_asm < t_mf:
        return Choice(camera.name, "assembled", f"assembled: {size}, {how}, ≈ {t_asm:.1f} s for {products} "
                      f"products against ≈ {t_mf:.1f} s matrix-free", nnz, t_asm, t_mf)
    return Choice(camera.name, "opencl", f"matrix-free: ≈ {t_mf:.1f} s for {products} products against "
                  f"≈ {t_asm:.1f} s assembled ({size}, {how})", nnz, t_asm, t_mf)


def _cache_writable(store: AssemblyCache) -> bool:
    """Whether a matrix built now would be stored: the cache is on and its folder (or the
    nearest folder above it that exists, where it would be made) is writable."""
    if not store.enabled or store.folder is None:
        return False
    folder = Path(store.folder)
    while not folder.exists():
        if folder.parent == folder:
            return False
        folder = folder.parent
    return folder.is_dir() and os.access(folder, os.W_OK | os.X_OK)
