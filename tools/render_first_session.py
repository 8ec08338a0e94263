#!/usr/bin/env python3
"""The pictures of docs/blender.md "Your first session", made by the walk-through the tests
run (``tests/blender/blender_helpers.first_session``: the operators only), at a size worth
looking at:

* ``first_session_images.png``: the four simulated images (plenoptic, left, right and the
  added fourth camera), each scaled to its maximum;
* ``first_session_f12.png``: F12 right after Reconstruct (through the Flame View camera);
* ``first_session_reopened.png``: F12 after saving, closing and reopening the .blend.

    python tools/render_first_session.py [--out docs/img] [--iterations 30] [--shape 32] [--samples 32]
    blender -b --factory-startup --python tools/render_first_session.py -- [same options]
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(ROOT / "docs" / "img"))
    p.add_argument("--iterations", type=int, default=30)
    p.add_argument("--shape", type=int, default=32, help="voxels per axis")
    p.add_argument("--angular", type=int, default=4, help="angular samples per axis")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--samples", type=int, default=32, help="Cycles samples per pixel")
    p.add_argument("--backend", default="opencl", choices=("opencl", "numpy"))
    return p.parse_args(argv)


def _bpy():
    from blender_session import registered_bpy  # tools/, beside this script
    return registered_bpy("flametomo_figures_")


def _square(image, side=256):
    """Nearest-neighbour resampling onto side x side (the images differ in size)."""
    rows, cols = image.shape
    r = (np.arange(side) * rows // side).clip(0, rows - 1)
    c = (np.arange(side) * cols // side).clip(0, cols - 1)
    return image[np.ix_(r, c)]


def main() -> int:
    args = _args()
    bpy = _bpy()
    sys.path.insert(0, str(ROOT / "tests" / "blender"))
    from blender_helpers import display, first_session, save_png
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="flametomo_first_session_") as tmp:
        done = first_session(bpy, tmp, backend=args.backend, iterations=args.iterations, shape=args.shape,
                             angular=args.angular, size=(args.width, args.width * 3 // 4), samples=args.samples)
        shutil.copy(Path(tmp) / "f12.png", out / "first_session_f12.png")           # the renders as written
        shutil.copy(Path(tmp) / "f12_reopened.png", out / "first_session_reopened.png")
    order = ["plenoptic.sim", "left.sim", "right.sim", "fourth.sim"]
    gap = np.ones((256, 8))
    strip = [part for name in order for part in (display(_square(done["images"][name])), gap)][:-1]
    save_png(bpy, out / "first_session_images.png", np.concatenate(strip, axis=1))
    print(f"wrote {out}/first_session_{{images,f12,reopened}}.png in {time.perf_counter() - t0:.0f} s "
          f"(Blender {bpy.app.version_string})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
