"""The installed extension against the command line, side by side (docs/benchmarks.md,
"Blender"): the built zip installed into a fresh Blender user folder of the ``bpy`` module this
Python has, then on the sample set-up ``paper_three_cameras_small`` Simulate, Evaluate Set-up and
Reconstruct run as the add-on's jobs (the installed copy, with its bundled wheels), and the same
``design`` and ``reconstruct`` of the same scene and images through the command line of
``--cli-python``; wall times and their ratios, and the operators' choices (assembled or
matrix-free).  A benchmark, not a test.

    BPY_PYTHON tools/bench_blender_zip.py dist/flame_tomography-0.1.0-cp311-linux_x64.zip \\
        --cli-python .venv/bin/python [--points 27] [--json out/bench_blender_zip.json]
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SAMPLE = "paper_three_cameras_small"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("zip", type=Path)
    ap.add_argument("--cli-python", required=True, help="the Python whose flame-tomography is the command line")
    ap.add_argument("--points", type=int, default=27)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="ft-zip-bench-"))
    os.environ["BLENDER_USER_RESOURCES"] = str(work / "user")
    os.environ["FLAME_TOMOGRAPHY_CACHE"] = str(work / "cache-blender")   # both sides start on an empty cache
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    assert bpy.ops.extensions.package_install_files(filepath=str(args.zip.resolve()), repo="user_default",
                                                    enable_on_install=True) == {"FINISHED"}
    root = "bl_ext.user_default.flame_tomography"
    reconstruct = importlib.import_module(root + ".addon.operators.reconstruct")
    design_ops = importlib.import_module(root + ".addon.operators.design")
    scene = bpy.context.scene
    assert bpy.ops.flametomo.load_sample_scene(name=SAMPLE) == {"FINISHED"}
    scene.flametomo.output_dir = str(work / "blender")
    scene.flametomo.design_points = args.points
    out = {"blender": bpy.app.version_string, "python": sys.version.split()[0], "zip": args.zip.name,
           "points": args.points}

    def timed(job):
        t0 = time.perf_counter()
        job.run()
        seconds = time.perf_counter() - t0
        assert job.state == "finished", (job.state, job.error)
        job.finish(bpy.context)
        return seconds

    out["blender_simulate_s"] = timed(reconstruct.SimulateJob.from_blender(scene))
    out["blender_evaluate_s"] = timed(design_ops.EvaluateJob.from_blender(scene))
    rec = reconstruct.ReconstructJob.from_blender(scene)
    out["iterations"] = rec.scene.reconstruction.iterations
    out["blender_reconstruct_s"] = timed(rec)
    out["blender_choices"] = {k: v["backend"] for k, v in rec.result.info["operators"].items()}
    # the command line on the same scene file and images
    scene_file = work / "scene.toml"
    scene_file.write_text(rec.scene.to_toml())
    images = work / "blender" / "simulate"
    env = dict(os.environ, FLAME_TOMOGRAPHY_CACHE=str(work / "cache-cli"))
    env.pop("BLENDER_USER_RESOURCES")
    for verb, cmd in (("design", ["design", str(scene_file), "--points", str(args.points), "--out",
                                  str(work / "cli-design")]),
                      ("reconstruct", ["reconstruct", str(scene_file), "--images", str(images), "--out",
                                       str(work / "cli-recon"), "--quiet"])):
        t0 = time.perf_counter()
        p = subprocess.run([args.cli_python, "-m", "flame_tomography", *cmd], env=env, capture_output=True, text=True)
        out[f"cli_{verb}_s"] = time.perf_counter() - t0
        if p.returncode != 0:
            raise SystemExit(f"{verb}: {p.stderr[-2000:]}")
    report = json.loads((work / "cli-recon" / "report.json").read_text())
    out["cli_choices"] = {k: v["backend"] for k, v in report["problem"]["operators"].items()}
    out["evaluate_ratio"] = out["blender_evaluate_s"] / out["cli_design_s"]
    out["reconstruct_ratio"] = out["blender_reconstruct_s"] / out["cli_reconstruct_s"]
    print(json.dumps(out, indent=2))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
