"""Memory a camera model will need, estimated from counts before anything is built, and the
checks that refuse work that cannot fit (docs/errors.md).

Building a model allocates, on the host, the plan (lenslet masks and cover lists; with
numpy, float64 matrices) and, on an OpenCL device, float32 tables (computed there), work
buffers and one output array per stage.
``estimate_model`` counts them from the scene's numbers alone (voxels, the camera-frame
box a rotation makes, angular cells, detector and microlens-array pixels, lenslets), in
microseconds and without building the plan, so that an absurd ``angular_samples``, a
giant detector or volume is refused at once with the estimate and the fix, rather than
after minutes of work with a ``MemoryError`` or an OpenCL allocation failure.

The estimate is within a small factor of what a model takes (the tests hold it against
``SystemModel.device_bytes``); the checks refuse only what exceeds the memory available.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from .cameras import Camera, PlenopticCamera, SingleLensCamera, _axis_maps
from .errors import SceneError
from .lightfield import Grid1D
from .occluder_planes import OCCLUDER_TILE, occluder_distances, occluder_plane_grids
from .rotation import look_at_rotation, shear_factors, split_quarter_turns
from .transport import Transport1D, band_taps
from .volume import VolumeGrid

#: host bytes per voxel of the grid a phantom is voxelized on (``volume.voxelize`` at its
#: 2³ midpoints: coordinates, the point stack and per-ellipsoid temporaries, measured)
PHANTOM_BYTES_PER_VOXEL = 1100
#: the array-plane light field a plenoptic model holds at most (256 MB; a larger one is held a
#: group of s-cells at a time, opencl_stages.DeviceSlicesThroughLenslets)
LIGHT_FIELD_FLOATS = 1 << 26
#: a rotated camera's shear tables at most (128 MB); larger ones are computed on the fly
SHEAR_TABLE_FLOATS = 1 << 25
#: a slice work buffer at most (64 MB): more slices go through in chunks, each adding its part
#: of the light field (the paper-size plenoptic camera: 10 chunks)
WORK_BUFFER_FLOATS = 1 << 24
#: band taps assumed per row of a shear or lenslet band (a sheared box column overlaps at most
#: a few target voxels; measured: 2-3)
SHEAR_TAPS = 3
#: lenslets whose patch holds one detector row or array-plane column, on average (the lenslet
#: stage's row and column lists)
LENSLETS_PER_LINE = 64
#: floats per vector of the row kernels on a CPU (opencl DeviceContext.vector): patches padded to it
VECTOR = 16


#: angular samples per axis beyond any use: the model converges by 32² (docs/accuracy.md), and
#: each cell costs a transport per slice and, for single-lens cameras, a cells × cells mix per
#: pixel, so 10000² would run for hours in little memory
MAX_ANGULAR_SAMPLES = 1024


class ResourceError(SceneError):
    """Work that would not fit in memory; the message gives the estimate and the fix."""


@dataclass
class ModelEstimate:
    """What one camera's model will take: bytes by part (device: float32 arrays on the
    OpenCL device; host: the peak while building, or everything with numpy)."""
    camera: str
    backend: str
    device_parts: dict[str, float] = field(default_factory=dict)
    host_parts: dict[str, float] = field(default_factory=dict)
    largest_buffer: float = 0.0        # the largest single device allocation

    @property
    def device_bytes(self) -> float:
        return float(sum(self.device_parts.values()))

    @property
    def host_bytes(self) -> float:
        return float(sum(self.host_parts.values()))

    def largest_part(self, where: str = "device") -> str:
        parts = self.device_parts if where == "device" else self.host_parts
        return max(parts, key=lambda k: parts[k]) if parts else ""


def gib(n: float) -> str:
    """Bytes as a short text (``1.5 GB``, ``120 MB``)."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n / 1e3:.3g} kB"


# -- counting -------------------------------------------------------------------------------

#: counts are clamped here (a count beyond it can never fit; keeps the arithmetic finite)
COUNT_CAP = 10 ** 15


def _count(x: float) -> int:
    """A count from a float that may be huge or not finite (a nonsensical scene)."""
    return int(min(x, COUNT_CAP)) if math.isfinite(x) else COUNT_CAP


def camera_frame_shape(camera: Camera, grid: VolumeGrid) -> tuple[tuple[int, int, int], int, bool]:
    """((n_s, n_t, n_z) of the camera-frame volume, oversampling used, rotated?), from the
    pose alone: the bounding box of the rotated (split) voxel grid, as ``Resampling.build``."""
    R = look_at_rotation(camera.position, camera.look_at, camera.up)
    P, M = split_quarter_turns(R)
    perm = [int(np.argmax(np.abs(P[:, a]))) for a in range(3)]
    shape = [float(grid.shape[p]) for p in perm]
    pitch = [float(grid.voxel_size[p]) for p in perm]
    if np.allclose(M, np.eye(3), atol=1e-12):
        n0, n1, n2 = (int(n) for n in shape)
        return (n0, n1, n2), 1, False
    m = int(camera.model.rotation_oversample)
    D = shear_factors(M)[0]
    extent = np.array([n * d for n, d in zip(shape, pitch)])
    box = np.abs(M).T @ extent                             # camera-frame extent along each axis
    with np.errstate(all="ignore"):
        n0, n1, n2 = (_count(b / (d / m / Di) + 1) + 3 for b, d, Di in zip(box, pitch, D))
    return (n0, n1, n2), m, True


def _slice_taps(camera: Camera, depth_range, src: tuple[Grid1D, Grid1D], dst: tuple[Grid1D, Grid1D],
                cell_widths) -> tuple[int, int, int, int]:
    """(taps_s, taps_t, transposed taps_s, transposed taps_t): the most over the nearest,
    middle and farthest slice (``Transport1D.between`` with one cell: scalars only)."""
    basis = camera.model.angular_basis
    taps = [0, 0, 0, 0]
    for d in depth_range:
        to_target, to_angular = _axis_maps(camera, float(d), camera.image_plane_distance)
        for axis in range(2):
            tr = Transport1D.between(src[axis], dst[axis], to_target, to_angular, np.zeros(1),
                                     cell_widths[axis], basis)
            taps[axis] = max(taps[axis], band_taps(tr.alpha, tr.src, tr.dst, tr.width))
            taps[2 + axis] = max(taps[2 + axis], band_taps(tr.alpha, tr.src, tr.dst, tr.width, True))
    ts, tt, tst, ttt = taps
    return ts, tt, tst, ttt


def image_plane_grids(camera):
    """``(n_s, n_t, lenslets, (grid_s, grid_t))`` of the plane the slices are carried to: the
    microlens-array plane's grid (and its lenslet count) for a plenoptic camera, else the detector."""
    if isinstance(camera, PlenopticCamera):
        nas, nat, lenslets = _array_plane(camera)
        ap = camera.model.array_pitch or camera.pitch
        return nas, nat, lenslets, (Grid1D(nas, ap), Grid1D(nat, ap))
    if _occluded(camera):               # the occluders' plane, in tiles (occluder_planes.occluded_plan)
        g_s, g_t = occluder_plane_grids(camera)
        return g_s.n, g_t.n, (g_s.n // OCCLUDER_TILE) * (g_t.n // OCCLUDER_TILE), (g_s, g_t)
    Ns, Nt = (int(n) for n in camera.pixels)
    return Ns, Nt, 0, camera.detector_grids


def _array_plane(camera: PlenopticCamera) -> tuple[int, int, int]:
    """(n_as, n_at, lenslets) of the microlens-array plane grid (``cameras._array_grids``):
    the sensor's extent plus the ring of lenslets whose microimages spill onto it."""
    mla = camera.microlens_array
    pitch = camera.model.array_pitch or camera.pitch
    p = mla.lattice_pitch
    margin = 2 * (p + mla.radius + 4 * pitch)
    ext = [n * camera.pitch + margin for n in camera.pixels]
    cell = p * p * (math.sqrt(3) / 2 if mla.pattern == "hex" else 1.0)
    reach = [n * camera.pitch + 2 * p for n in camera.pixels]
    return _count(ext[0] / pitch + 1), _count(ext[1] / pitch + 1), _count(reach[0] * reach[1] / cell + 1)


F32, I32, F64 = 4.0, 4.0, 8.0           # bytes per float32, int32, float64


def estimate_model(camera: Camera, grid: VolumeGrid, backend: str = "opencl") -> ModelEstimate:
    """The memory ``SystemModel(camera, grid, backend)`` will take, from counts alone."""
    est = ModelEstimate(camera.name, backend)
    frame = camera_frame_shape(camera, grid)
    _resampling_parts(est, grid, frame, backend)
    nas, nat, lenslets = _slice_parts(est, camera, grid, frame, backend)
    detector = _detector_pixels(camera)
    if isinstance(camera, PlenopticCamera):
        _lenslet_parts(est, camera, nas, nat, lenslets, *_microlens_patches(camera), backend)
    elif _occluded(camera):             # each tile's light can reach the whole detector
        _lenslet_parts(est, camera, nas, nat, lenslets, OCCLUDER_TILE, max(camera.pixels), backend)
    else:
        est.device_parts["image plane"] = F32 * detector
    _plane_parts(est, camera, nat)
    est.device_parts["detector and image"] = 2 * F32 * detector
    (ns, nt, nz), m, _ = frame
    n_cam = float(ns) * nt * nz
    n_world = float(np.prod([float(n) for n in grid.shape]))
    est.largest_buffer = max(est.largest_buffer, F32 * detector, F32 * n_cam, F32 * n_world * m ** 3)
    _held_on_the_host(est, backend)
    return est


def _detector_pixels(camera: Camera) -> float:
    Ns, Nt = (int(n) for n in camera.pixels)
    return float(Ns) * Nt


def _resampling_parts(est: ModelEstimate, grid: VolumeGrid, frame, backend: str) -> None:
    """The volume resampling: quarter turn with the voxel split, three shears."""
    dev, host = est.device_parts, est.host_parts
    n_world = float(np.prod([float(n) for n in grid.shape]))
    (ns, nt, nz), m, rotated = frame
    n_cam = float(ns) * nt * nz
    dev["volume and camera-frame copies"] = F32 * (n_world + n_world * m ** 3 + 3 * n_cam)
    host["volume index tables"] = 24 * n_world
    if rotated and backend == "numpy":               # dense (n_o1, n_o2, n_out, n_in) per shear
        host["rotation shear matrices"] = 2 * F64 * n_cam * max(ns, nt, nz)
    shear_floats = 3 * 2 * n_cam * (1 + SHEAR_TAPS)
    if rotated and shear_floats <= SHEAR_TABLE_FLOATS:   # else computed on the fly, no tables
        dev["rotation shear tables"] = F32 * shear_floats


def _slice_parts(est: ModelEstimate, camera: Camera, grid: VolumeGrid, frame, backend: str) -> tuple[int, int, int]:
    """The slice transport to the image plane (the detector, or the microlens-array plane);
    returns that plane's (n_s, n_t, lenslets)."""
    dev, host = est.device_parts, est.host_parts
    (ns, nt, nz), m, _ = frame
    n_cam = float(ns) * nt * nz
    nks, nkt = (int(k) for k in camera.model.angular_samples)
    cam_pitch = [float(np.mean(grid.voxel_size)) / m] * 3
    src = (Grid1D(ns, cam_pitch[0]), Grid1D(nt, cam_pitch[1]))
    nas, nat, lenslets, dst = image_plane_grids(camera)
    lens_depth = float(np.linalg.norm(np.subtract(camera.position, grid.center)))
    half_depth = 0.5 * nz * cam_pitch[2]
    depths = [d for d in (lens_depth - half_depth, lens_depth, lens_depth + half_depth) if d > 0] or [lens_depth]
    widths = (2 * camera.lens_radius / nks, 2 * camera.lens_radius / nkt)
    ts, tt, tst, ttt = _slice_taps(camera, depths, src, dst, widths)
    entries_s = nks * (nas * ts + ns * tst)
    entries_t = nkt * (nat * tt + nt * ttt)
    dev["slice tables"] = nz * (F32 + I32) * (entries_s + entries_t)     # computed on the device
    per_slice = float(max(nks, nkt)) * ns * nat
    z_chunk = max(1.0, min(float(nz), WORK_BUFFER_FLOATS // max(per_slice, 1.0)))
    mixed = not (isinstance(camera, PlenopticCamera) or _occluded(camera))
    dev["slice work buffers"] = F32 * z_chunk * per_slice * (2 if mixed else 1) + 2 * F32 * n_cam
    est.largest_buffer = max(est.largest_buffer, F32 * z_chunk * per_slice)
    if backend == "numpy":                           # dense per-slice matrices, float64
        host["slice matrices"] = 3 * F64 * (nks * nas * ns + nkt * nat * nt)
    cells = float(nks) * nkt
    host["aperture weights"] = 6 * F64 * cells
    return nas, nat, lenslets


def _plane_parts(est: ModelEstimate, camera: Camera, nat: int) -> None:
    """The light fields carried between occluders' planes (``cameras.PlaneTransfer``): the
    planes' light fields the slice parts do not count (a plenoptic camera's slices end on the
    first plane, a single-lens camera's there too, its last plane in tiles), and each
    transfer's half-transported copy."""
    planes = occluder_distances(camera)
    plenoptic = isinstance(camera, PlenopticCamera)
    if len(planes) < (1 if plenoptic else 2):
        return
    cells = float(np.prod(camera.model.angular_samples))
    grids = [occluder_plane_grids(camera, z) for z in planes]
    held = sum(g_s.n * g_t.n for g_s, g_t in (grids if plenoptic else grids[1:]))
    onward = [g_t.n for _, g_t in grids[1:]] + ([nat] if plenoptic else [])
    copies = sum(g_s.n * n for (g_s, _), n in zip(grids, onward))
    est.device_parts["occluders' planes"] = F32 * cells * (held + copies)


def _occluded(camera: Camera) -> bool:
    return isinstance(camera, SingleLensCamera) and bool(camera.plane_occluders)


def _microlens_patches(camera: PlenopticCamera) -> tuple[int, int]:
    """(array-plane patch, detector patch) of one lenslet, pixels per axis."""
    mla = camera.microlens_array
    ap = camera.model.array_pitch or camera.pitch
    patch = _count(2 * mla.radius / ap + 2)
    micro = 2 * camera.lens_radius * mla.distance_to_detector / mla.distance_from_lens
    spread = mla.lattice_pitch * (mla.distance_from_lens + mla.distance_to_detector) / mla.distance_from_lens
    return patch, _count(max(spread, micro) / camera.pitch + 3)


def _lenslet_parts(est: ModelEstimate, camera: Camera, nas: int, nat: int, lenslets: int, patch: int,
                   det_patch: int, backend: str) -> None:
    """The stages after a light field (a plenoptic camera's array plane, the occluders' plane):
    the per-cell light field and the lenslets (or occluder tiles) of ``patch`` pixels that
    reach ``det_patch`` detector pixels per axis."""
    dev, host = est.device_parts, est.host_parts
    nks, nkt = (int(k) for k in camera.model.angular_samples)
    cells = float(nks) * nkt
    detector = _detector_pixels(camera)
    light_field = F32 * cells * nas * nat
    if light_field > F32 * LIGHT_FIELD_FLOATS:   # held a group of s-cells at a time (opencl_stages)
        light_field = F32 * nkt * nas * nat * max(1, LIGHT_FIELD_FLOATS // (nkt * nas * nat))
    dev["array-plane light field"] = light_field
    est.largest_buffer = max(est.largest_buffer, light_field)
    taps = min(patch, SHEAR_TAPS)
    padded = -(-patch // VECTOR) * VECTOR          # patches padded to whole vectors (the kernels' lanes)
    q = F32 * lenslets * nks * max(patch * -(-det_patch // VECTOR) * VECTOR, det_patch * padded)
    dev["lenslet work buffer"] = q
    est.largest_buffer = max(est.largest_buffer, q)
    rows = float(nks + nkt) * (det_patch + patch)
    # bands (start, count and entries per row), the mask and its transpose, the row/column lists
    dev["lenslet tables"] = lenslets * (rows * (2 * I32 + F32 * taps) + F32 * patch * (patch + padded)) \
        + I32 * LENSLETS_PER_LINE * (float(detector) ** 0.5 + nat)
    # the plan's masks and cover lists on the host while building (tables: on the device)
    host["lenslet tables"] = lenslets * F64 * (4 * patch * patch) + 24.0 * (detector + nas * nat)
    if backend == "numpy":
        host["array-plane light field"] = 2 * F64 * cells * nas * nat


def _held_on_the_host(est: ModelEstimate, backend: str) -> None:
    """Where the model runs on the host, its parts as the host holds them: ``HOST`` (the
    ``system`` module's host path) keeps the plan and the arrays (its matrix: ``check_model``);
    numpy has no band tables, but dense matrices per call and arrays in float64."""
    dev, host = est.device_parts, est.host_parts
    arrays = ("volume and camera-frame copies", "image plane", "detector and image")
    if backend == "host":
        est.host_parts = host | {k: dev[k] for k in arrays if k in dev}
        est.device_parts = {}
    if backend == "numpy":
        dense = ("volume index tables", "aperture weights", "slice matrices", "rotation shear matrices",
                 "array-plane light field")
        est.host_parts = {k: v for k, v in host.items() if k in dense} | {k: 2 * dev[k] for k in arrays if k in dev}
        est.device_parts = {}


# -- what is available ----------------------------------------------------------------------

def host_available() -> float | None:
    """Bytes of host memory available now (``MemAvailable``), or None where unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES")) * float(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def device_limits(device=None) -> tuple[float, float, str] | None:
    """(global memory, largest single allocation, name) of the OpenCL device a model would
    use, or None where there is none (the model reports that itself)."""
    try:
        from .backends.opencl import OpenCLUnavailable, choose_device
        try:
            import pyopencl as cl
            if hasattr(device, "queue"):         # a DeviceContext (e.g. a profiling one)
                device = device.queue.device
            dev = device if isinstance(device, cl.Device) else choose_device(device)
        except OpenCLUnavailable:
            return None
        return float(dev.global_mem_size), float(dev.max_mem_alloc_size), dev.name.strip()
    except Exception:                    # a broken driver: the model's own set-up reports it
        return None


# -- the checks -----------------------------------------------------------------------------

_FIXES = {
    "array-plane light field": "fewer angular cells (model.angular_samples), a coarser model.array_pitch "
                               "or a smaller detector",
    "lenslet work buffer": "fewer angular cells (model.angular_samples) or a smaller detector",
    "lenslet tables": "a smaller detector or fewer angular cells",
    "slice tables": "fewer angular cells (model.angular_samples), a smaller detector or fewer voxels",
    "slice work buffers": "fewer angular cells (model.angular_samples) or a smaller detector",
    "slice matrices": "the opencl backend, fewer angular cells or fewer voxels",
    "rotation shear tables": "model.rotation_oversample = 1 or fewer voxels",
    "rotation shear matrices": "the opencl backend, model.rotation_oversample = 1 or fewer voxels",
    "volume and camera-frame copies": "fewer voxels ([volume].shape) or model.rotation_oversample = 1",
    "volume index tables": "fewer voxels ([volume].shape)",
    "aperture weights": "fewer angular cells (model.angular_samples)",
    "assembled matrix": "a working OpenCL device (docs/getting-started.md, \"OpenCL devices\"), fewer angular cells "
                        "(model.angular_samples), a smaller detector or fewer voxels",
    "image plane": "a smaller detector (detector.pixels)",
    "detector and image": "a smaller detector (detector.pixels)",
}


def _refusal(est: ModelEstimate, where: str, need: float, have: float, what: str) -> ResourceError:
    part = est.largest_part(where)
    parts = est.device_parts if where == "device" else est.host_parts
    return ResourceError(
        f"camera[{est.camera}]: the model needs about {gib(need)} of {what} but {gib(have)} "
        f"{'is' if where == 'host' else 'are'} available (largest part: {part}, {gib(parts[part])}); "
        f"use {_FIXES.get(part, 'a smaller problem')}")


def check_model(camera: Camera, grid: VolumeGrid, backend: str = "opencl", device=None,
                host_bytes: float | None = None, device_memory=None) -> ModelEstimate:
    """Refuse (``ResourceError``) a model that would not fit; returns its estimate.
    ``host_bytes``/``device_memory`` ((global, max allocation)) override what is probed."""
    if device_memory is None:           # else a device's limits were given: a device is meant
        from .system import on_host_or_device
        backend = on_host_or_device(backend, device)
    est = estimate_model(camera, grid, backend)
    samples = list(camera.model.angular_samples)
    if max(samples) > MAX_ANGULAR_SAMPLES:
        raise ResourceError(
            f"camera[{camera.name}].model.angular_samples = {samples}: at most {MAX_ANGULAR_SAMPLES} per axis "
            f"({float(np.prod(samples)):.3g} cells: the model needs about {gib(est.host_bytes)} of host and "
            f"{gib(est.device_bytes)} of device memory and hours per image; it converges by 32 × 32); "
            f"use fewer angular cells")
    have = host_available() if host_bytes is None else host_bytes
    if have is not None and est.host_bytes > have:
        raise _refusal(est, "host", est.host_bytes, have, "host memory")
    if backend == "host":               # the matrix's estimate walks its footprints: once the rest fits
        from .backends.assembled.estimates import build_bytes
        est.host_parts["assembled matrix"] = build_bytes(camera, grid)
        if have is not None and est.host_bytes > have:
            raise _refusal(est, "host", est.host_bytes, have, "host memory")
        warn_host_assembly(camera, grid)
    if backend == "opencl":
        limits = device_limits(device) if device_memory is None else (*device_memory, "the device")
        if limits is not None:
            total, max_alloc, name = limits
            if est.device_bytes > total:
                raise _refusal(est, "device", est.device_bytes, total, f"OpenCL device memory ({name})")
            if est.largest_buffer > max_alloc:
                raise ResourceError(
                    f"camera[{camera.name}]: the model needs one buffer of about {gib(est.largest_buffer)} "
                    f"but the OpenCL device ({name}) allocates at most {gib(max_alloc)} at once "
                    f"(largest part: {est.largest_part()}); use {_FIXES.get(est.largest_part(), 'a smaller problem')}")
    return est


#: on the host path, an assembly expected to take longer than this is announced before it starts
SLOW_ASSEMBLY_S = 60.0


def warn_host_assembly(camera: Camera, grid: VolumeGrid) -> None:
    """On the host path, say before the work when assembling a camera's matrix will take long
    (the estimate from its counts and this machine's rate; nothing is said for a cached matrix)."""
    import warnings

    from .backends.assembled.cache import AssemblyCache, cached_nnz, fingerprint
    from .backends.assembled.choice import Rates, rate_kind
    from .backends.assembled.estimates import estimate_nnz
    from .backends.opencl import INSTALL_HELP, DeviceWarning
    if cached_nnz(AssemblyCache.of(None), fingerprint(camera, grid)) is not None:
        return
    nnz = estimate_nnz(camera, grid)
    rates = Rates.for_device(None, measure=False).assembly_s_per_nnz
    seconds = nnz * rates.get(rate_kind(camera), max(rates.values()))
    if seconds > SLOW_ASSEMBLY_S:
        warnings.warn(f"camera[{camera.name}]: on the host its matrix (about {nnz / 1e6:.0f}M non-zeros) takes "
                      f"about {seconds / 60:.0f} min to assemble before its first image (cached for the next runs); "
                      f"to start at once, {INSTALL_HELP}", DeviceWarning, stacklevel=3)


def check_cameras(cameras, grid: VolumeGrid, backend: str = "opencl", device=None) -> list[ModelEstimate]:
    """``check_model`` for every camera, before the first is built (``csr`` counts as numpy)."""
    backend = "numpy" if backend == "csr" else backend
    return [check_model(cam, grid, backend, device) for cam in cameras]


def check_phantom(grid: VolumeGrid) -> None:
    """Refuse a phantom that would not fit in host memory while it is voxelized."""
    need = PHANTOM_BYTES_PER_VOXEL * float(np.prod([float(n) for n in grid.shape]))
    have = host_available()
    if have is not None and need > have:
        raise ResourceError(
            f"[phantom]: voxelizing the phantom on {' × '.join(str(int(n)) for n in grid.shape)} voxels needs "
            f"about {gib(need)} of host memory but {gib(have)} is available; use fewer voxels "
            f"([volume].shape) or phantom.supersample = 1")


#: volume-sized float32 arrays a reconstruction keeps besides the models (iterate, previous
#: iterate, momentum point, gradient, majorizer and its inverse, regulariser work), per subset
#: one majorizer more
SOLVER_VOLUMES = 10


def check_reconstruction(cameras, grid: VolumeGrid, backend: str = "opencl", device=None, subsets: int = 1,
                         device_memory=None) -> list[ModelEstimate]:
    """``check_cameras``, then the whole reconstruction: every camera's model lives on the device
    at once, with the solver's volumes and the images; refused when their sum does not fit."""
    estimates = check_cameras(cameras, grid, backend, device) if device_memory is None else \
        [check_model(c, grid, backend, host_bytes=float("inf"), device_memory=device_memory) for c in cameras]
    if backend != "opencl":
        return estimates
    limits = device_limits(device) if device_memory is None else (*device_memory, "the device")
    if limits is None:
        return estimates
    voxels = float(np.prod([float(n) for n in grid.shape]))
    pixels = float(sum(float(c.pixels[0]) * float(c.pixels[1]) for c in cameras))
    solver = 4.0 * (voxels * (SOLVER_VOLUMES + 2 * subsets) + 4 * pixels)
    total = sum(e.device_bytes for e in estimates) + solver
    if total > limits[0]:
        biggest = max(estimates, key=lambda e: e.device_bytes)
        raise ResourceError(
            f"the reconstruction needs about {gib(total)} of OpenCL device memory ({len(estimates)} camera "
            f"model(s) held at once, the largest camera[{biggest.camera}] {gib(biggest.device_bytes)}; the "
            f"solver {gib(solver)}) but {gib(limits[0])} are available ({limits[2]}); use "
            f"{_FIXES.get(biggest.largest_part(), 'a smaller problem')} for camera[{biggest.camera}], or fewer cameras")
    return estimates
