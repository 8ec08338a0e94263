"""``flame-tomography devices``: every OpenCL platform and device with its probe result,
its driver and the time of one small forward+adjoint product (timed by the probe), the host
path beside them, and which one the other verbs use and why (docs/getting-started.md "OpenCL devices").

    flame-tomography devices [--reprobe] [--no-timing] [--json FILE] [--require]

``--require``: exit status 1 when no device works (``make setup`` uses it to decide whether
to install a runtime); the table is printed either way.
"""
from __future__ import annotations

from pathlib import Path

from ..model.backends import opencl as ocl


def add_parser(sub):
    d = sub.add_parser("devices", help="list the OpenCL devices, probe each, time a small product, say which is used",
                       description="Every OpenCL platform and device: whether the project's kernels build and run "
                                   "on it (probed once per driver, kept in the cache folder), its driver, and "
                                   "the seconds of one small forward+adjoint product; the host path beside "
                                   "them; and which one is used and why.")
    d.add_argument("--reprobe", action="store_true", help="build the kernels again on every device (a new "
                                                          "driver is probed by itself)")
    d.add_argument("--no-timing", action="store_true", help="leave out the timings (and the host path's assembly)")
    d.add_argument("--json", type=Path, default=None, help="also write the table as JSON to this file")
    d.add_argument("--require", action="store_true", help="exit status 1 when no OpenCL device works")
    d.set_defaults(func=cmd_devices)


def device_table(reprobe: bool = False, timing: bool = True) -> dict:
    """Every device with its probe and timing, the host path, and the device the verbs use."""
    rows = []
    try:
        devices = ocl.list_devices()
        problem = "" if devices else ocl.NO_PLATFORM_HELP
    except ocl.OpenCLUnavailable as e:
        devices, problem = [], str(e)
    cl = ocl._cl() if devices else None
    for i, dev in enumerate(devices):
        result = ocl.probe(dev, use_cache=not reprobe)
        kind = "GPU" if cl is not None and dev.type & cl.device_type.GPU else "CPU"
        row = {"index": i, "name": dev.name.strip(), "platform": dev.platform.name.strip(),
               "driver": dev.driver_version.strip(), "type": kind, "units": int(dev.max_compute_units),
               "memory_gib": float(dev.global_mem_size) / 2 ** 30, "probe": result.line(),
               "ok": result.ok, "product_s": result.product_s if timing else None}
        rows.append(row)
    from ..model.backends.assembled.threads import host_threads
    host = {"name": "host", "threads": host_threads(), "product_s": ocl.product_seconds(ocl.HOST) if timing else None}
    used = ocl.in_use()
    return {"devices": rows, "host": host, "used": used, "problem": problem}


def cmd_devices(args) -> int:
    from ..files.io import write_json
    from .messages import warnings_to_stderr
    warnings_to_stderr()
    table = device_table(args.reprobe, not args.no_timing)
    if table["problem"]:
        print(table["problem"])
    for r in table["devices"]:
        print(f"[{r['index']}] {r['type']} {r['name']} ({r['platform']}, driver {r['driver']}, {r['units']} units, "
              f"{r['memory_gib']:.1f} GiB): {r['probe']}")
        if r["ok"] and r["product_s"] is not None:
            print(f"      forward+adjoint of a 96² camera on 24³ voxels: {r['product_s'] * 1e3:.1f} ms")
    h = table["host"]
    timed = f": forward+adjoint of the same camera {h['product_s'] * 1e3:.1f} ms (after its assembly, cached)" \
        if h["product_s"] is not None else ""
    print(f"[host] assembled matrices on {h['threads']} threads{timed}")
    used = table["used"]
    print(f"used: {used['device']} — {used['why']}")
    if args.json is not None:
        write_json(args.json, table)
    return 1 if args.require and used["device"] in (None, ocl.HOST) else 0
