"""The add-on's design tools timed headless (the ``bpy`` module), on a sample scene:
Preview (the first in the process: cold; after turning one camera 5°: warm; unchanged),
and Evaluate Set-up (``design.evaluate`` as the operator runs it, and bringing its volumes
and slabs into Blender).  A benchmark, not a test.

    PYTHONPATH=<dir holding flame_tomography> python tools/bench_design_blender.py
        [--scene paper_three_cameras_small] [--points 27] [--no-evaluate] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="paper_three_cameras_small", help="a sample scene's name")
    p.add_argument("--points", type=int, default=27)
    p.add_argument("--no-evaluate", action="store_true")
    p.add_argument("--json")
    a = p.parse_args(argv)
    import bpy
    from mathutils import Matrix

    import flame_tomography
    from flame_tomography.addon import jobs, preview, sync
    from flame_tomography.addon.operators import design as design_ops
    flame_tomography.register()
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    assert bpy.ops.flametomo.load_sample_scene(name=a.scene) == {"FINISHED"}
    out: dict = {"scene": a.scene}
    t = time.perf_counter()
    preview.preview(scene)
    out["preview_cold_s"] = time.perf_counter() - t
    cams = sync.camera_objects(scene)
    ob = cams[-1]
    ob.matrix_world = Matrix.Rotation(math.radians(5.0), 4, "Y") @ ob.matrix_world
    t = time.perf_counter()
    r = preview.preview(scene)
    out["preview_moved_s"] = time.perf_counter() - t
    out["preview_moved_backend"] = r.timings
    t = time.perf_counter()
    preview.preview(scene)
    out["preview_unchanged_s"] = time.perf_counter() - t
    if not a.no_evaluate:
        with tempfile.TemporaryDirectory() as tmp:
            scene.flametomo.output_dir = tmp
            scene.flametomo.design_points = a.points
            job = design_ops.EvaluateJob.from_blender(scene)
            t = time.perf_counter()
            job.run()
            out["evaluate_s"] = time.perf_counter() - t
            t = time.perf_counter()
            reports = job.finish(bpy.context)
            out["evaluate_into_blender_s"] = time.perf_counter() - t
            out["evaluate_phases_s"] = job.summary["timings_s"]
            out["reports"] = reports
    jobs.stop_all()
    print(json.dumps(out, indent=2, default=str))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
