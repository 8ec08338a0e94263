"""End-to-end reconstruction quality from Cycles renders: single-lens cameras
head-on ("center", the reference) and at ±30°, the phantom at twice the grid's resolution
rendered by Blender's Cycles (``oracles/cycles_render.py``: the add-on's Blender cameras, an
emission-only OpenVDB volume, linear EXR, box filter) and converted to the model's units
(radiance × pixel area × πR²/D²), then recorded with gains 0.8 and 1.25, shot and read noise
(``recon_data``).  Reconstructed with the default settings through the public API; the
same floor and targets as the tracer's data.  The default suite runs the plume (no symmetry: an
image turned the wrong way cannot pass); ``-m slow`` adds the torch."""
from __future__ import annotations

import importlib.util
import time

import pytest
import recon_data as rd

from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.solver import reconstruct

_OK, _WHY = rd.opencl_available()
pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs the bpy module"),
              pytest.mark.skipif(importlib.util.find_spec("flame_tomography.oracles.cycles_render") is None,
                                 reason="needs oracles/cycles_render.py"),
              pytest.mark.skipif(not _OK, reason=_WHY)]


def _check(rec, what):
    s = rd.summary(rec)
    assert all(n > 100 for n in s["negative_pixels"].values()), s["negative_pixels"]
    t0 = time.perf_counter()
    result = reconstruct(Scene.from_dict(rec.scene), rec.images)
    q = rd.assess(result.volume, result.gains, rec.truth, rec.gains)
    print(f"\n{what}: {rd.describe(q)} (Cycles {sum(rec.render_s.values()):.0f} s, "
          f"reconstruction {time.perf_counter() - t0:.0f} s)")
    print(f"  against the targets: {'; '.join(rd.shortfalls(q, rd.TARGET)) or 'all met'}")
    missed = rd.shortfalls(q)
    assert not missed, f"{what}: {'; '.join(missed)} ({rd.describe(q)})"


def test_plume_from_cycles_renders(cycles_data):
    _check(cycles_data("plume"), "plume, Cycles renders, API defaults")


@pytest.mark.slow
def test_torch_from_cycles_renders(cycles_data):
    _check(cycles_data("torch"), "torch, Cycles renders, API defaults")
