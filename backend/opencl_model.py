"""OpenCL devices for the camera model: finding one, its context and queue, the
compiled camera kernels (``kernels/camera.cl``) with their argument types
declared once, and a memory pool (``DeviceContext``).  The stages that run
on it are in ``opencl_stages.py``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

KERNEL_DIR = Path(__file__).resolve().parent.parent / "kernels"
_CONTEXTS: dict = {}

NO_PLATFORM_HELP = ("no OpenCL platform found. Install one: `pip install pocl-binary-distribution` "
                    "(CPU, any Linux/macOS machine), or Debian's `apt install pocl-opencl-icd`, or "
                    "your GPU vendor's OpenCL driver")


class OpenCLUnavailable(RuntimeError):
    pass


def _cl():
    try:
        import pyopencl as cl
        import pyopencl.array  # noqa: F401
    except ImportError as e:
        raise OpenCLUnavailable(f"pyopencl is not installed ({e}); pip install pyopencl") from None
    return cl


def list_devices():
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.LogicError:
        platforms = []
    return [d for p in platforms for d in p.get_devices()]


def choose_device(spec=None):
    """``spec``: None (``$FLAME_TOMO_DEVICE``, else a GPU if present, else the CPU),
    'gpu', 'cpu', an index into ``list_devices()``, or a fragment of a device name."""
    cl = _cl()
    devices = list_devices()
    if not devices:
        raise OpenCLUnavailable(NO_PLATFORM_HELP)
    spec = spec if spec is not None else os.environ.get("FLAME_TOMO_DEVICE")
    if spec is None or spec == "":
        gpus = [d for d in devices if d.type & cl.device_type.GPU]
        return gpus[0] if gpus else devices[0]
    spec = str(spec)
    if spec.isdigit():
        i = int(spec)
        if i >= len(devices):
            raise OpenCLUnavailable(f"device index {i} out of range; devices: {[d.name for d in devices]}")
        return devices[i]
    kinds = {"gpu": cl.device_type.GPU, "cpu": cl.device_type.CPU}
    if spec.lower() in kinds:
        match = [d for d in devices if d.type & kinds[spec.lower()]]
    else:
        match = [d for d in devices if spec.lower() in d.name.lower()]
    if not match:
        raise OpenCLUnavailable(f"no OpenCL device matches {spec!r}; devices: {[d.name for d in devices]}")
    return match[0]


_I, _F = np.int32, np.float32
# Scalar argument types of every kernel in camera.cl, in order (None: a buffer).  Declared
# once per kernel, so calls pass plain Python numbers; checked against the compiled
# kernels' argument counts.
KERNEL_ARGS: dict[str, tuple] = {
    "permute3": (None, None) + (_I,) * 7,                 # in, out; n1 n2 base st0 st1 st2 m
    "block_sum3": (None, None) + (_I,) * 3,               # fine, coarse; n1 n2 m
    "band_table": (None,) * 5 + (_I,) * 3,                # J C S P O; n_cells n_rows width
    "band_compact": (None,) * 5 + (_I,) * 4,              # J C Jc Cc P; n_cells n_rows w_in w_out
    "shear_axis": (None,) * 3 + (_I,) * 6,                # in out G; n_in n_out n_inner n2 taps transpose
    "shear_table": (None,) * 3 + (_I,) * 6,               # J C G; n_in n_out n_inner n2 taps transpose
    "shear_table_apply": (None,) * 4 + (_I,) * 4,         # in out C J; n_in n_out n_inner taps
    "t_filter": (None,) * 4 + (_I,) * 5 + (_F, _I),       # X T Ct Jt; nkt ns nt_in nt_out taps; scale; z0
    "t_filter_adjoint": (None,) * 4 + (_I,) * 5 + (_F, _I, _I),   # ...; z0 accumulate
    "mix_cells": (None,) * 3 + (_I,) * 3,                 # in out W; na nb m
    "s_gather_sum": (None,) * 4 + (_I,) * 8,              # U Y Cs Js; nz nks ns_in ns_out nt taps z0 accumulate
    "s_scatter": (None,) * 4 + (_I,) * 6,                 # Y G CsT Is; ns_in ns_out nt taps nks z0
    "s_gather_cells": (None,) * 5 + (_I,) * 10,           # T F Cs Js W; nz nks nkt ns_in ns_out nt taps z0 acc. k0
    "s_scatter_cells": (None,) * 5 + (_I,) * 9,           # F G CsT Is W; nks nkt ns_in ns_out nt taps z0 g0 ng
    "lenslet_t": (None,) * 7 + (_I,) * 10,                # F Q Ct Jt M S0 T0; nks nkt nas nat ps pt dt taps g0 ng
    "lenslet_s": (None,) * 7 + (_I,) * 8,                 # Q Y Cs Js cover D0s D0t; nks ps ds dt ns nt max taps
    "lenslet_s_adjoint": (None,) * 6 + (_I,) * 6,         # Y Qa CsT Is D0s D0t; nks ps dt ns nt taps
    "lenslet_t_adjoint": (None,) * 8 + (_I,) * 10,        # Qa Fa CtT It M cover S0 T0; nks nkt nas nat ps pt dt
}                                                         #   max_cover taps k0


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

    def launch(self, name: str, size: tuple, *args):
        """Run kernel ``name`` over the global ``size``; arrays are passed as their buffers.
        The fastest dimension goes in work-groups of up to ``local0`` work-items, the global
        size rounded up to a whole number of them (every camera kernel checks its bound on
        that dimension): left to the driver, a prime size such as 2089 gets work-groups of one
        item, which neither PoCL's vectorizer nor a GPU can use."""
        local = None
        if self.local0 > 1:
            l0 = min(self.local0, 1 << max(int(size[0]) - 1, 0).bit_length())
            size = (-(-int(size[0]) // l0) * l0,) + tuple(int(n) for n in size[1:])
            local = (l0,) + (1,) * (len(size) - 1)
        evt = self.kernels[name](self.queue, size, local, *[getattr(a, "data", a) for a in args])
        if self.events is not None:
            self.events.append((name, tuple(size), args, evt))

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
        # constant options, so pyopencl's binary cache (keyed by source and options) is reused
        prg = cl.Program(ctx, src).build(options=["-DREAL_DOUBLE"] if fp64 else [])
        kernels = {k.function_name: k for k in prg.all_kernels()}
        for name, types in KERNEL_ARGS.items():
            k = kernels[name]
            if k.num_args != len(types):
                raise AssertionError(f"camera.cl {name} takes {k.num_args} arguments, KERNEL_ARGS lists {len(types)}")
            k.set_scalar_arg_dtypes(list(types))
        pool = pyopencl.tools.MemoryPool(pyopencl.tools.ImmediateAllocator(queue))
        local0 = int(os.environ.get("FLAME_TOMO_LOCAL0", "64"))
        _CONTEXTS[key] = DeviceContext(ctx, queue, kernels, pool, real=np.float64 if fp64 else np.float32,
                                       local0=local0)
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
                         local0=base.local0)


def context_for(device=None):
    """(context, queue, kernels by name), cached per device."""
    dc = device_context(device)
    return dc.context, dc.queue, dc.kernels
