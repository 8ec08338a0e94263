"""OpenCL devices for the camera model: finding one that works, its context and queue,
the compiled camera kernels (``kernels/camera.cl``) with their argument types declared
once, and a memory pool (``DeviceContext``).  The stages that run on it are in
``opencl_stages.py``.

A device is probed before it is used: the project's programs (camera, solver and sparse
kernels) are built on it once per platform, device, driver and kernel source, and the
outcome is kept in ``devices.json`` in the cache folder.  A driver that cannot compile for
this processor (an old PoCL on a new CPU) is skipped with one warning and the next device
is tried.  Of the devices that pass, GPUs come first, then the fastest at one small product
timed by the probe.  Where none works, ``working_device`` answers None and the product
runs on the host (the cameras' assembled matrices, ``system.SystemModel``).
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import os
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..resources import VECTOR

KERNEL_DIR = Path(__file__).resolve().parents[3] / "kernels"      # the repository's kernels/
_CONTEXTS: dict = {}

#: the OpenCL runtimes a user can add, and how (docs/getting-started.md "OpenCL devices")
INSTALL_HELP = ("install an OpenCL runtime that knows this processor (`apt install pocl-opencl-icd`, or "
                "`pip install 'flame_tomography[intel-cpu]'`) or a GPU driver")
NO_PLATFORM_HELP = f"no OpenCL platform found; {INSTALL_HELP}"
#: ``--device`` / ``$FLAME_TOMO_DEVICE`` word for the host path (no OpenCL at all)
HOST = "host"
DEVICE_ENV = "FLAME_TOMO_DEVICE"
#: test hook: a probe of a device whose name contains this text (any device: ``all``) fails as a
#: compiler that does not know the processor would, so the host path is exercised on any machine
FAIL_BUILDS_ENV = "FLAME_TOMO_FAIL_BUILDS"
#: the layout of devices.json (entries of another layout are probed again)
PROBE_FORMAT = 2


class OpenCLUnavailable(RuntimeError):
    pass


class DeviceWarning(UserWarning):
    """A device skipped because its probe failed, or the host path taken (one line each)."""


def _cl():
    _add_pip_runtimes()
    try:
        import pyopencl as cl
        import pyopencl.array  # noqa: F401
    except ImportError as e:
        raise OpenCLUnavailable(f"pyopencl is not installed ({e}); pip install pyopencl") from None
    return cl


_PIP_RUNTIMES_DONE = False


def _add_pip_runtimes() -> None:
    """Make an OpenCL runtime installed from PyPI into this Python visible to the ICD loader,
    without the user setting variables: Intel's CPU runtime (``intel-opencl-rt``) puts
    ``libintelocl.so`` and its libraries in ``<prefix>/lib``, where no loader looks.  Its
    dependencies are loaded first (the dynamic linker does not search there either) and the
    library is named in ``OCL_ICD_FILENAMES``, which the loader reads, beside its vendors
    folder, on the first platform query.  Nothing happens where the runtime is not installed
    or the user set ``OCL_ICD_FILENAMES`` already."""
    global _PIP_RUNTIMES_DONE
    if _PIP_RUNTIMES_DONE:
        return
    _PIP_RUNTIMES_DONE = True
    found = pip_runtime(Path(sys.prefix))
    if found is None or os.environ.get("OCL_ICD_FILENAMES"):
        return
    library, dependencies = found
    try:
        for dep in dependencies:
            ctypes.CDLL(str(dep), mode=ctypes.RTLD_GLOBAL)
    except OSError as e:
        warnings.warn(f"Intel's OpenCL CPU runtime in {library.parent} cannot be loaded ({e}); reinstall it with "
                      f"`pip install --force-reinstall intel-opencl-rt intel-cmplr-lib-rt tbb`",
                      DeviceWarning, stacklevel=3)
        return
    os.environ["OCL_ICD_FILENAMES"] = str(library)


#: the libraries Intel's CPU runtime needs besides its own, in load order
_INTEL_DEPENDENCIES = ("libintlc.so.5", "libimf.so", "libsvml.so", "libirng.so", "libtbb.so.12")


def pip_runtime(prefix: Path):
    """(the ICD library, its dependencies to load first) of Intel's CPU runtime installed
    under ``prefix`` (a venv), or None."""
    lib = prefix / "lib"
    intel = lib / "libintelocl.so"
    if not intel.is_file():
        return None
    return intel, [lib / d for d in _INTEL_DEPENDENCIES if (lib / d).is_file()]


def list_devices():
    """Every device of every platform, in the loader's order."""
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.LogicError:
        platforms = []
    devices = []
    for p in platforms:
        try:
            devices += p.get_devices()
        except cl.Error:                 # a platform without devices of its own
            pass
    return devices


# -- probing ---------------------------------------------------------------------------------

@dataclass
class Probe:
    """Whether the project's programs build and run on a device, and how long that took."""
    ok: bool
    message: str = ""              # the compiler's (or driver's) first error line
    seconds: float = 0.0           # building the programs, when it was done
    product_s: float | None = None  # one forward+adjoint of the timing camera (``product_seconds``)
    cached: bool = False           # from devices.json, not built now

    def line(self) -> str:
        return "works" if self.ok else f"fails: {self.message}"


_PROBES: dict = {}


def describe(dev) -> str:
    """``name (platform, driver version)`` of a device, as the messages name it."""
    return f"{dev.name.strip()} ({dev.platform.name.strip()}, driver {dev.driver_version.strip()})"


@functools.lru_cache(maxsize=1)
def _sources_digest() -> str:
    h = hashlib.sha256()
    for f in sorted(KERNEL_DIR.glob("*.cl")):
        h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()[:16]


def _probe_key(dev) -> str:
    return "|".join([dev.platform.name.strip(), dev.platform.version.strip(), dev.name.strip(),
                     dev.driver_version.strip(), _sources_digest()])


def _probe_file() -> Path:
    from .assembled.cache import default_cache_dir
    return default_cache_dir() / "devices.json"


def _read_probes() -> dict:
    try:
        table = json.loads(_probe_file().read_text())
    except (OSError, ValueError):
        return {}
    return table if isinstance(table, dict) else {}


def _first_error(e: Exception) -> str:
    """The line of a build log that says what went wrong (else the exception's first line)."""
    text = str(e)
    for line in text.splitlines():
        if "error" in line.lower() and "clBuildProgram failed" not in line:
            return " ".join(line.split())[:300]
    return " ".join(text.split())[:300]


def probe(dev, use_cache: bool = True) -> Probe:
    """Build the project's programs on ``dev`` and run one of their kernels: once per process,
    and per platform, device, driver and kernel source in ``devices.json``."""
    hook = os.environ.get(FAIL_BUILDS_ENV, "")
    if hook and (hook == "all" or hook.lower() in dev.name.lower()):
        return Probe(False, f"error: builds made to fail ({FAIL_BUILDS_ENV}={hook})")
    key = _probe_key(dev)
    if key in _PROBES:
        return _PROBES[key]
    entry = _read_probes().get(key) if use_cache else None
    if isinstance(entry, dict) and entry.get("format") == PROBE_FORMAT:
        result = Probe(bool(entry.get("ok")), str(entry.get("message", "")), float(entry.get("seconds", 0.0)),
                       entry.get("product_s"), cached=True)
    else:
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():     # a driver's remarks on a build that succeeds
                warnings.simplefilter("ignore", getattr(_cl(), "CompilerWarning", UserWarning))
                _build_programs(dev)
                built = time.perf_counter() - t0
                result = Probe(True, seconds=built, product_s=product_seconds(dev))
        except Exception as e:           # noqa: BLE001 - any build or run failure rules the device out
            _CONTEXTS.pop(dev.int_ptr, None)
            result = Probe(False, _first_error(e), time.perf_counter() - t0)
        _store_probe(key, result)
    _PROBES[key] = result
    return result


def forget_probes() -> None:
    """Probe again on the next choice (after a driver was installed or the test hook set)."""
    _PROBES.clear()
    _WARNED.clear()
    global _HOST_NOTED
    _HOST_NOTED = False


def _store_probe(key: str, result: Probe) -> None:
    from ...files.io import OutputError, write_json
    table = _read_probes()
    table[key] = {"format": PROBE_FORMAT, "ok": result.ok, "message": result.message, "seconds": result.seconds,
                  "product_s": result.product_s}
    try:
        _probe_file().parent.mkdir(parents=True, exist_ok=True)
        write_json(_probe_file(), table)
    except (OSError, OutputError):     # a read-only cache: probed again next time
        pass


def _build_programs(dev) -> None:
    """Every program the product builds on a device, as it builds them (so the driver's
    binary cache serves the real runs), and one kernel launched."""
    cl = _cl()
    from .assembled.products import spmv_kernels
    dc = device_context(dev)
    solver_kernels(cl, dc.context, bool(dev.double_fp_config))
    spmv_kernels(dc.context)
    x = dc.upload(np.arange(64, dtype=np.float32).reshape(4, 4, 4))
    y = dc.empty((4, 4, 4))
    dc.launch("permute3", (4, 4), x, y, 4, 4, 0, 1, 4, 16, 1)          # a transpose of axes 0 and 2
    if not np.array_equal(y.get(), x.get().transpose(2, 1, 0)):
        raise RuntimeError("error: a kernel returned wrong values (a 4³ transpose)")


#: the solver's programs (``solver_kernels``): shared definitions first, then one file per operation
SOLVER_KERNEL_FILES = ("solver_potentials.cl", "solver_partial_sum.cl", "solver_lincomb.cl", "solver_mul.cl",
                       "solver_prox.cl", "solver_wresid.cl", "solver_reg_grad.cl", "solver_reg_value.cl",
                       "solver_sum.cl", "solver_dot.cl", "solver_wcost.cl", "solver_inv_majorizer.cl")


_SOLVER_PROGRAMS: dict = {}      # (context, REAL) -> kernels by name, scalar types declared


def solver_kernels(cl, context, double: bool) -> dict:
    """Build the solver's ``kernels/solver_*.cl`` once per context (in double where ``double``)
    and declare each kernel's scalar argument types (``None``: a buffer or local memory);
    ``solver.arrays`` runs them, the device probe builds them."""
    key = (context.int_ptr, double)
    if key not in _SOLVER_PROGRAMS:
        real = np.float64 if double else np.float32
        head = ("#pragma OPENCL EXTENSION cl_khr_fp64 : enable\n#define REAL double\n" if double
                else "#define REAL float\n")
        src = head + "\n".join((KERNEL_DIR / f).read_text() for f in SOLVER_KERNEL_FILES)
        kernels = {k.function_name: k for k in cl.Program(context, src).build().all_kernels()}
        f32, i32, buf = np.float32, np.int32, None
        partial_sum = [i32, buf, buf]                 # n, out partials, local scratch
        arg_types = {
            "ft_lincomb": [buf, f32, buf, f32, buf, i32],
            "ft_mul": [buf, buf, buf, i32],
            "ft_prox": [buf, buf, buf, buf, buf, f32, i32],
            "ft_wresid": [buf, buf, buf, f32, f32, buf, i32],
            "ft_reg_grad": [buf, buf, i32, i32, i32, i32, f32, f32],
            "ft_reg_value": [buf, i32, i32, i32, i32, real] + partial_sum,
            "ft_sum": [buf] + partial_sum,
            "ft_dot": [buf, buf] + partial_sum,
            "ft_wcost": [buf, real, real, buf, buf] + partial_sum,
            "ft_inv_majorizer": [buf, buf, f32, buf, i32],
        }
        for name, types in arg_types.items():
            kernels[name].set_scalar_arg_dtypes(types)
        _SOLVER_PROGRAMS[key] = kernels
    return _SOLVER_PROGRAMS[key]


#: the camera the probe times: the automatic choice's probe single-lens camera (96², 8² cells, 24³ voxels)
TIMED_CAMERA = "single"


def product_seconds(device, repeats: int = 3) -> float:
    """Best time of one forward plus adjoint of the timing camera on ``device`` (an OpenCL
    device, or ``HOST`` for the host path's assembled matrix, its assembly not counted)."""
    from ..system import SystemModel
    from .assembled.choice import probe_setup
    cameras, grid = probe_setup()
    camera = next(c for c in cameras if c.name == TIMED_CAMERA)
    A = SystemModel(camera, grid, device=device, check_memory=False)
    rng = np.random.default_rng(0)
    x = rng.random(A.volume_shape).astype(np.float32)
    y = rng.random(A.image_shape).astype(np.float32)
    A.adjoint(A.forward(x))                      # builds, compiles, assembles: not timed
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        A.forward(x)
        A.adjoint(y)
        best = min(best, time.perf_counter() - t0)
    return best


def _kind(dev) -> int:
    return 0 if dev.type & _cl().device_type.GPU else 1


_WARNED: set = set()


def _skip(dev, result: Probe) -> None:
    """One warning per process for a device whose probe failed when it was built (a failure
    read from devices.json is skipped quietly: ``flame-tomography devices`` lists it)."""
    key = _probe_key(dev)
    if result.cached or key in _WARNED:
        return
    _WARNED.add(key)
    warnings.warn(f"OpenCL device {describe(dev)} skipped: it cannot build the project's kernels "
                  f"({result.message}); the next device is tried (to use this one, update its driver; "
                  f"`flame-tomography devices` lists them all)", DeviceWarning, stacklevel=4)


def _spec(spec) -> str:
    return str(spec if spec is not None else os.environ.get(DEVICE_ENV, "")).strip()


def _matching(devices, spec: str):
    cl = _cl()
    if spec.isdigit():
        i = int(spec)
        if i >= len(devices):
            raise OpenCLUnavailable(f"device index {i} out of range; devices: {[d.name for d in devices]}")
        return [devices[i]]
    kinds = {"gpu": cl.device_type.GPU, "cpu": cl.device_type.CPU}
    if spec.lower() in kinds:
        match = [d for d in devices if d.type & kinds[spec.lower()]]
    else:
        match = [d for d in devices if spec.lower() in d.name.lower()]
    if not match:
        raise OpenCLUnavailable(f"no OpenCL device matches {spec!r}; devices: {[d.name for d in devices]}")
    return match


def choose_device(spec=None):
    """The device to run on: ``spec`` None (``$FLAME_TOMO_DEVICE``, else of the devices whose
    probe passes the GPUs, then the fastest at the probe's product), 'gpu', 'cpu', an index
    into ``list_devices()`` or a fragment of a device name (of the matching devices that pass,
    the same order).  ``OpenCLUnavailable`` when no
    device (of those named) passes its probe, or ``spec`` is 'host'."""
    spec = _spec(spec)
    if spec.lower() == HOST:
        raise OpenCLUnavailable(f"the host path was asked for ({DEVICE_ENV} or --device is '{HOST}')")
    devices = list_devices()
    if not devices:
        raise OpenCLUnavailable(NO_PLATFORM_HELP)
    candidates = devices if not spec else _matching(devices, spec)
    failed, working = [], []
    for dev in candidates:
        result = probe(dev)
        if result.ok:
            working.append((_kind(dev), result.product_s if result.product_s is not None else float("inf"), dev))
            continue
        if not spec:
            _skip(dev, result)
        failed.append(f"{describe(dev)}: {result.message}")
    if working:                       # GPUs first, then the fastest of the probe's product
        return min(working, key=lambda w: w[:2])[2]
    what = f"the OpenCL device {spec!r}" if spec else "no OpenCL device"
    raise OpenCLUnavailable(f"{what} cannot build the project's kernels ({'; '.join(failed)}); {INSTALL_HELP}"
                            + ("" if spec else f", or --device {HOST}"))


def working_device(spec=None):
    """The device ``choose_device(spec)`` picks, or None where none was named and none works:
    the host path.  A named device that fails its probe is an error (``OpenCLUnavailable``)."""
    s = _spec(spec)
    if s.lower() == HOST:
        return None
    try:
        return choose_device(spec)
    except OpenCLUnavailable:
        if s:
            raise
        return None


_HOST_NOTED = False


def note_host_path() -> None:
    """Say once per process, in one line, that no OpenCL device works and the host is used."""
    global _HOST_NOTED
    if _HOST_NOTED:
        return
    _HOST_NOTED = True
    warnings.warn(host_line(), DeviceWarning, stacklevel=3)


def host_line() -> str:
    from ..system import have_scipy
    why = "asked for" if _spec(None).lower() == HOST else "no OpenCL device works"
    how = ("each camera's matrix is assembled once (cached) and applied on the host's threads" if have_scipy() else
           "with the float64 reference (slow: this Python has no scipy for the assembled matrices)")
    return f"running on the host ({why}): {how}; to use OpenCL, {INSTALL_HELP}"


def in_use(device=None, queue=None) -> dict:
    """What the computing runs on, for manifests and reports: ``{"device": ..., "why": ...}``;
    with ``queue``, that queue's device."""
    if queue is not None:
        return {"device": describe(queue.device), "why": "the device the cameras' models were built on"}
    try:
        dev = working_device(device)
    except OpenCLUnavailable as e:
        return {"device": None, "why": str(e)}
    if dev is None:
        return {"device": HOST, "why": host_line()}
    return {"device": describe(dev), "why": f"named ({_spec(device)!r})" if _spec(device) else
            "of the devices whose probe passes, GPUs first, then the fastest"}


_I, _F = np.int32, np.float32
# Scalar argument types of every kernel in camera.cl, in order (None: a buffer).  Declared
# once per kernel, so calls pass plain Python numbers; checked against the compiled
# kernels' argument counts.
KERNEL_ARGS: dict[str, tuple] = {
    "permute3": (None, None) + (_I,) * 7,                 # in, out; n1 n2 base st0 st1 st2 m
    "transpose3": (None, None) + (_I,) * 8,               # in, out; n0 n1 n2 base st0 st1 st2 a
    "block_sum3": (None, None) + (_I,) * 3,               # fine, coarse; n1 n2 m
    "band_table": (None,) * 5 + (_I,) * 3,                # J C S P O; n_cells n_rows width
    "band_compact": (None,) * 6 + (_I,) * 4,              # J C Jc Cc Nc P; n_cells n_rows w_in w_out
    "shear_axis": (None,) * 3 + (_I,) * 6,                # in out G; n_in n_out n_inner n2 taps transpose
    "shear_table": (None,) * 3 + (_I,) * 6,               # J C G; n_in n_out n_inner n2 taps transpose
    "shear_table_apply": (None,) * 4 + (_I,) * 4,         # in out C J; n_in n_out n_inner taps
    # the band gathers: coefficients, starts and counts of their band, then the sizes
    "t_filter": (None,) * 5 + (_I,) * 5 + (_F, _I),       # X T Ct Jt Nt; nkt ns nt_in nt_out taps; scale; z0
    "t_filter_adjoint": (None,) * 5 + (_I,) * 5 + (_F, _I, _I),   # ...; z0 accumulate
    "mix_cells": (None,) * 3 + (_I,) * 3,                 # in out W; na nb m
    "s_gather_sum": (None,) * 5 + (_I,) * 8,              # U Y Cs Js Ns; nz nks ns_in ns_out nt taps z0 accumulate
    "s_scatter": (None,) * 5 + (_I,) * 6,                 # Y G CsT Is NsT; ns_in ns_out nt taps nks z0
    "s_gather_cells": (None,) * 6 + (_I,) * 10,           # T F Cs Js Ns W; nz nks nkt ns_in ns_out nt taps z0 acc. k0
    "s_scatter_cells": (None,) * 6 + (_I,) * 9,           # F G CsT Is NsT W; nks nkt ns_in ns_out nt taps z0 g0 ng
    "lenslet_t": (None,) * 8 + (_I,) * 12,                # F Q CtT It NtT MT S0 T0; nks nkt nas nat ps ps_pad pt
                                                          #   dt taps g0 ng n_items
    "lenslet_s": (None,) * 9 + (_I,) * 7,                 # Q Y Cs Js Ns R0 Rmu D0s D0t; nks ps ds dt_pad ns nt taps
    "lenslet_s_adjoint": (None,) * 7 + (_I,) * 7,         # Y QaT CsT Is NsT D0s D0t; nks ps ps_pad dt ns nt taps
    "lenslet_t_adjoint": (None,) * 10 + (_I,) * 11,       # QaT Fa CtT It NtT MT C0 Cmu S0 T0; nks nkt nas nat ps
                                                          #   ps_pad pt dt taps g0 ng
    "plane_t": (None,) * 6 + (_I,) * 7,                   # in out C J N M; nkt rows n_in n_out taps mask_in mask_out
    "plane_s": (None,) * 5 + (_I,) * 5 + (_F,),           # in out C J N; nkt cols n_in n_out taps; scale
}


@dataclass
class DeviceContext:
    """One device: its context, in-order queue, the compiled camera kernels (argument
    types declared) and a memory pool for the arrays each call returns."""
    context: object
    queue: object
    kernels: dict
    pool: object
    #: profiling only (``profiling_context``): (kernel, global size, args, event) per launch
    #: and the shape of every pool array handed out
    events: list | None = None
    allocations: list | None = None
    #: the float type footprint entries are computed in on this device (float64 where it has
    #: cl_khr_fp64, as the host reference; else float32)
    real: type = np.float32
    #: work-items per work-group along the fastest dimension ($FLAME_TOMO_LOCAL0; 0: the driver's choice)
    local0: int = 64
    #: floats per vector of the kernels (camera.cl VEC): 16 on a CPU, one AVX-512 register, 4 on a
    #: GPU, whose lanes are the work-items ($FLAME_TOMO_VECTOR: 2, 4, 8 or 16)
    vector: int = VECTOR
    #: work-items per work-group along the rows of the row kernels: on a CPU a few (measured on
    #: PoCL: 2-8 are 1.3x faster than 64 for s_gather_cells at 16 floats each), else ``local0``
    vector_local0: int = 8

    def launch(self, name: str, size: tuple, *args, local0: int | None = None, local: tuple | None = None):
        """Run kernel ``name`` over the global ``size``; arrays are passed as their buffers.
        The fastest dimension goes in work-groups of up to ``local0`` work-items, the global
        size rounded up to a whole number of them (every camera kernel checks its bound on
        that dimension): left to the driver, a prime size such as 2089 gets work-groups of one
        item, which neither PoCL's vectorizer nor a GPU can use.  A dimension shorter than
        ``local0`` is one work-group of exactly its size.  ``local``: the whole work-group shape
        (the global size a whole number of them)."""
        l0 = self.local0 if local0 is None else local0
        if local is None and l0 >= 1:
            n0 = int(size[0])
            l0 = n0 if n0 <= l0 else l0
            size = (-(-n0 // l0) * l0,) + tuple(int(n) for n in size[1:])
            local = (l0,) + (1,) * (len(size) - 1)
        evt = self.kernels[name](self.queue, size, local, *[getattr(a, "data", a) for a in args])
        if self.events is not None:
            self.events.append((name, tuple(size), args, evt))

    def fill_zero(self, array, count: int):
        """The first ``count`` floats of a device array set to 0 (one fill, not a kernel's stores)."""
        evt = _cl().enqueue_fill_buffer(self.queue, array.data, np.float32(0), 0, 4 * int(count))
        if self.events is not None:
            self.events.append(("fill", (int(count),), (), evt))

    def launch_rows(self, name: str, size: tuple, *args):
        """``launch`` of a row kernel, whose work-items own 4 vectors of ``vector`` consecutive
        outputs of the fastest dimension (``size[0]`` outputs; camera.cl RUN)."""
        rows = (-(-int(size[0]) // (4 * self.vector)),) + tuple(size[1:])
        self.launch(name, rows, *args, local0=self.vector_local0)

    def empty(self, shape):
        """An uninitialised float32 array from the pool."""
        if self.allocations is not None:
            self.allocations.append(tuple(int(n) for n in shape))
        return _cl().array.empty(self.queue, tuple(int(n) for n in shape), np.float32, allocator=self.pool)

    def upload(self, a: np.ndarray, dtype=None):
        """A host array copied into an array from the pool."""
        a = np.ascontiguousarray(a, dtype=dtype)
        return _cl().array.to_device(self.queue, a, allocator=self.pool)

    def upload_table(self, a: np.ndarray):
        """A table kept for the model's lifetime (outside the pool, counted on its own)."""
        return _cl().array.to_device(self.queue, np.ascontiguousarray(a))

    def work_buffer(self, shape, dtype=np.float32):
        """A buffer kept for the model's lifetime, overwritten by every call."""
        return _cl().array.empty(self.queue, tuple(int(n) for n in shape), dtype)


def device_context(device=None) -> DeviceContext:
    """The ``DeviceContext`` of a device (``choose_device`` spec or a ``pyopencl.Device``),
    cached per device."""
    cl = _cl()
    import pyopencl.tools
    if isinstance(device, DeviceContext):
        return device
    dev = device if isinstance(device, cl.Device) else choose_device(device)
    key = dev.int_ptr
    if key not in _CONTEXTS:
        ctx = cl.Context([dev])
        queue = cl.CommandQueue(ctx)
        src = (KERNEL_DIR / "camera.cl").read_text()
        fp64 = "cl_khr_fp64" in dev.extensions
        gpu = not dev.type & cl.device_type.CPU
        vector = int(os.environ.get("FLAME_TOMO_VECTOR", 4 if gpu else VECTOR))
        if vector not in (2, 4, 8, 16):
            raise ValueError(f"FLAME_TOMO_VECTOR={vector}: expected 2, 4, 8 or 16")
        # constant options, so pyopencl's binary cache (keyed by source and options) is reused
        prg = cl.Program(ctx, src).build(options=(["-DREAL_DOUBLE"] if fp64 else []) + [f"-DVEC={vector}"])
        kernels = {k.function_name: k for k in prg.all_kernels()}
        for name, types in KERNEL_ARGS.items():
            k = kernels[name]
            if k.num_args != len(types):
                raise AssertionError(f"camera.cl {name} takes {k.num_args} arguments, KERNEL_ARGS lists {len(types)}")
            k.set_scalar_arg_dtypes(list(types))
        pool = pyopencl.tools.MemoryPool(pyopencl.tools.ImmediateAllocator(queue))
        local0 = int(os.environ.get("FLAME_TOMO_LOCAL0", "64"))
        _CONTEXTS[key] = DeviceContext(ctx, queue, kernels, pool, real=np.float64 if fp64 else np.float32,
                                       local0=local0, vector=vector, vector_local0=local0 if gpu else 8)
    return _CONTEXTS[key]


def profiling_context(device=None) -> DeviceContext:
    """A fresh ``DeviceContext`` on the same device, context and kernels whose queue records
    OpenCL profiling events for every launch (``events``) and counts pool arrays
    (``allocations``); pass it as ``device`` to ``SystemModel``.  For profile runs only:
    profiling queues may serialise work."""
    cl = _cl()
    import pyopencl.tools
    base = device_context(device)
    queue = cl.CommandQueue(base.context, properties=cl.command_queue_properties.PROFILING_ENABLE)
    pool = pyopencl.tools.MemoryPool(pyopencl.tools.ImmediateAllocator(queue))
    return DeviceContext(base.context, queue, base.kernels, pool, events=[], allocations=[], real=base.real,
                         local0=base.local0, vector=base.vector, vector_local0=base.vector_local0)


def context_for(device=None):
    """(context, queue, kernels by name), cached per device."""
    dc = device_context(device)
    return dc.context, dc.queue, dc.kernels
