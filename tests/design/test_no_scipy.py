"""Blender's Python has no scipy: the add-on's design face (Evaluate Set-up, Preview) must
run without it; only Optimize Placement needs it (and says so)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import flame_tomography

CHILD = r"""
import sys
for m in ("scipy", "scipy.sparse", "scipy.optimize", "scipy.ndimage", "scipy.fft", "scipy.stats",
          "scipy.interpolate", "scipy.spatial", "scipy.sparse.linalg"):
    sys.modules[m] = None                          # any import of scipy fails
sys.path[:0] = [sys.argv[1], sys.argv[1] + "/design"]
from design_scenes import two_cameras
from flame_tomography.backend.design import resolution as design
from flame_tomography.backend.preview import PreviewSession
from flame_tomography.backend.scene.scene import Scene
s = Scene.from_dict(two_cameras())
ev = design.evaluate(s, points=8, backend="auto")
vols = ev.volumes()
assert all(v.shape == (8, 8, 8) for v in vols.values()), {k: v.shape for k, v in vols.items()}
assert 0 < ev.summary()["fwhm_depth_worst_mm"] < 40
assert sorted(PreviewSession(backend="numpy").preview(s).changed) == ["left", "right"]
try:
    from flame_tomography.backend.design.placement import optimize
    optimize(s, "left", budget=1)
except ImportError:
    print("placement needs scipy")
print("ok")
"""


def test_evaluate_and_preview_run_without_scipy():
    tests = Path(__file__).resolve().parents[1]
    root = str(Path(flame_tomography.__file__).resolve().parent.parent)
    env = os.environ | {"PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}
    out = subprocess.run([sys.executable, "-c", CHILD, str(tests)], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["placement", "needs", "scipy", "ok"], out.stdout
