#!/usr/bin/env python3
"""How long one slider step takes in the add-on's panel, at 40 000 lenslets.

A plenoptic camera with a 2048² sensor of 10 µm pixels under a hexagonal array of
0.1 mm pitch (about 48 000 lenslets over the sensor, the 40 000 the add-on draws), a
volume box and a single-lens camera.  For each setting, ``--steps`` changes of its
value are timed: the property's update callback (what Blender runs while the slider
is dragged) and the redraw of the panels that show it (their warnings).  Prints the
median per step in ms; ``--json FILE`` writes them.

    python tools/bench_sliders.py [--steps 10] [--json out/bench_sliders.json]
    blender -b --factory-startup --python tools/bench_sliders.py -- [same options]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parent.parent

# (label, holder, property, two values the slider steps between[, settings made first])
SETTINGS = (
    ("angular samples", "plen", "angular_samples", ((8, 8), (9, 9))),
    ("rotation oversample", "plen", "rotation_oversample", (2, 3)),
    ("main lens focal length", "plen", "focal_length", (105.0, 106.0)),
    ("main lens radius", "plen", "lens_radius", (4.5, 4.6)),
    ("array distance from lens", "plen", "mla_distance_from_lens", (112.0, 112.5)),
    ("array to detector", "plen", "mla_distance_to_detector", (2.2, 2.3)),
    ("lenslet radius", "plen", "mla_radius", (0.05, 0.051)),
    ("lenslet focal lengths", "plen", "mla_focal_lengths", ("2.8, 3.0, 3.2", "2.8, 3.0, 3.3")),
    ("detector pitch", "plen", "pitch", (0.01, 0.0101)),
    ("lenslet radius, pitch 0.1 set", "plen", "mla_radius", (0.05, 0.049), {"mla_pitch": 0.1}),
    ("single-lens detector distance", "single", "detector_distance", (31.3, 31.4)),
    ("volume voxel size", "volume", "voxel_size", ((3.125,) * 3, (3.2,) * 3)),
    ("iterations (no callback)", "scene", "iterations", (30, 31)),
)


def _args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--json", default=None)
    return p.parse_args(argv)


def _bpy():
    from blender_session import registered_bpy  # tools/, beside this script
    return registered_bpy("flametomo_bench_")


class _Layout:
    """Stands in for a panel's layout: takes every call, draws nothing."""

    def __getattr__(self, name):
        return lambda *a, **k: self


def _redraw(bpy, panels):
    for cls in panels:
        if not hasattr(cls, "poll") or cls.poll(bpy.context):
            cls.draw(SimpleNamespace(layout=_Layout()), bpy.context)


def main() -> int:
    args = _args()
    bpy = _bpy()
    from flame_tomography import addon
    from flame_tomography.addon import sync
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    bpy.ops.flametomo.add_volume()
    bpy.ops.flametomo.add_camera(kind="SINGLE_LENS")
    bpy.ops.flametomo.add_camera(kind="PLENOPTIC")
    single, plen = sync.camera_objects(scene)
    c = plen.flametomo.camera
    with sync.suspended():
        c.pixels = (2048, 2048)
        c.pitch = 0.01
        c.mla_radius = 0.05
    sync.sync_camera(plen, scene)
    bpy.context.view_layer.objects.active = plen
    drawn = plen.children[0].data["lenslets"]
    total = plen.children[0].data["lenslets_total"]
    print(f"microlens array: {drawn} lenslets drawn (about {total} over the sensor), Blender "
          f"{bpy.app.version_string}")
    holders = {"plen": c, "single": single.flametomo.camera, "volume": sync.volume_object(scene).flametomo.volume,
               "scene": scene.flametomo}
    panel_classes = [cls for cls in addon.CLASSES if issubclass(cls, bpy.types.Panel)]
    _redraw(bpy, panel_classes)                # warm caches (the OpenCL probe)
    rows = []
    print(f"{'setting':32s} {'callback ms':>12s} {'+ redraw ms':>12s}")
    for label, holder, prop, values, *before in SETTINGS:
        h = holders[holder]
        for name, value in (before[0] if before else {}).items():
            setattr(h, name, value)
        callback, total_ms = [], []
        for i in range(args.steps + 1):
            t0 = time.perf_counter()
            setattr(h, prop, values[(i + 1) % 2])
            t1 = time.perf_counter()
            _redraw(bpy, panel_classes)
            t2 = time.perf_counter()
            if i:                                   # the first step may fill caches
                callback.append((t1 - t0) * 1e3)
                total_ms.append((t2 - t0) * 1e3)
        row = {"setting": label, "property": prop, "callback_ms": statistics.median(callback),
               "with_redraw_ms": statistics.median(total_ms)}
        rows.append(row)
        print(f"{label:32s} {row['callback_ms']:12.1f} {row['with_redraw_ms']:12.1f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"blender": bpy.app.version_string, "lenslets_drawn": drawn,
                                               "steps": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
