"""``bench roofline`` (``experiments/roofline.py``): the cost model knows every kernel a camera
product launches, and one camera's profile through the command line gives each launched
kernel its time, its floor and their ratio."""
import ast
import json
import math
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flame_tomography.backend.cli.main import main
from flame_tomography.backend.model.backends.opencl import KERNEL_ARGS
from flame_tomography.experiments import roofline

REPO = Path(__file__).resolve().parents[2]


def _camera_kernels() -> set[str]:
    return set(re.findall(r"__kernel\s+void\s+(\w+)", (REPO / "kernels" / "camera.cl").read_text()))


def _stage_launches() -> set[str]:
    """The kernels the device stages' methods launch (the model's tables are built by the
    module's functions, outside the classes)."""
    tree = ast.parse((REPO / "backend" / "model" / "backends" / "opencl_stages.py").read_text())
    return {node.args[0].value for cls in ast.walk(tree) if isinstance(cls, ast.ClassDef)
            for node in ast.walk(cls) if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
            and node.func.attr in ("launch", "launch_rows") and node.args and isinstance(node.args[0], ast.Constant)}


def _dummy_args(name: str) -> tuple:
    """Arguments of a small launch of ``name``: 2×2×2 arrays for the buffers, 2 for every
    integer and 1.0 for every float (the types KERNEL_ARGS declares)."""
    return tuple(np.zeros((2, 2, 2), np.float32) if t is None else t(2 if t is np.int32 else 1.0)
                 for t in KERNEL_ARGS[name])


def test_kernel_cost_knows_every_kernel_a_product_launches():
    kernels = _camera_kernels()
    assert roofline.BUILD_KERNELS <= kernels                 # no stale build-only name
    launched = _stage_launches()
    assert launched and launched <= kernels
    assert not launched & roofline.BUILD_KERNELS, "a product stage launches a kernel listed as build-only"
    for name in sorted(kernels - roofline.BUILD_KERNELS):
        moved, flops = roofline.kernel_cost(name, (4, 4, 4), _dummy_args(name))
        assert moved > 0 and math.isfinite(moved), name
        assert flops >= 0 and math.isfinite(flops), name
    with pytest.raises(KeyError, match="no cost model"):
        roofline.kernel_cost("band_table", (4, 4, 4), _dummy_args("band_table"))


def test_the_floor_of_a_device_that_is_not_a_cpu_is_the_h100s():
    cl = pytest.importorskip("pyopencl")
    limits = roofline.device_limits(SimpleNamespace(type=cl.device_type.GPU))
    assert (limits["bandwidth"], limits["peak"]) == (roofline.H100_SXM["bandwidth"], roofline.H100_SXM["peak"])
    assert "H100 SXM (datasheet" in limits["name"]


def test_bench_roofline_arguments(monkeypatch):
    calls = []
    monkeypatch.setattr(roofline, "roofline", lambda *a, **k: calls.append((a, k)) or {"table": "| roofline |"})
    assert main(["bench", "roofline"]) == 0
    assert main(["bench", "roofline", "--problem", "scaled8", "--cameras", "left", "right"]) == 0
    assert calls == [(("three40",), {"cameras": None, "device": None}),
                     (("scaled8",), {"cameras": ["left", "right"], "device": None})]
    with pytest.raises(SystemExit) as e:
        main(["bench", "roofline", "--problem", "huge"])
    assert e.value.code == 2


def test_bench_roofline_of_one_camera(opencl_device, tmp_path, capsys):
    path = tmp_path / "roofline.json"
    assert main(["bench", "roofline", "--problem", "small", "--cameras", "left", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "| left | forward |" in out and "| left | adjoint |" in out and "time / floor" in out
    report = json.loads(path.read_text())
    assert report["problem"] == "small" and [c["camera"] for c in report["cameras"]] == ["left"]
    assert report["machines"]["floor"]["name"] in out
    for what in ("forward", "adjoint"):
        p = report["cameras"][0][what]
        rows = p["kernels"]
        assert rows and sum(r["launches"] for r in rows) == sum(s["launches"] for s in p["stages"])
        assert len({r["kernel"] for r in rows}) == len(rows)         # one row per kernel
        assert not {r["kernel"] for r in rows} & roofline.BUILD_KERNELS
        for r in rows:
            assert r["seconds"] > 0 and r["floor_s"] > 0 and r["floor_h100_s"] > 0, r
            assert r["ratio"] == pytest.approx(r["seconds"] / r["floor_s"], rel=1e-12)
            assert r["bound"] in ("memory", "compute")
        assert p["kernel_s"] == pytest.approx(sum(r["seconds"] for r in rows))
        assert p["floor_s"] == pytest.approx(sum(r["floor_s"] for r in rows))
        assert p["wall_s"] >= p["kernel_s"] * 0.5 > 0
    import pyopencl as cl
    gpu_limits = roofline.device_limits(SimpleNamespace(type=cl.device_type.GPU))
    gpu = {**report, "device_type": "GPU", "machines": {**report["machines"], "floor": gpu_limits}}
    assert "floor from H100 SXM (datasheet; the device is not a CPU)" in roofline.markdown(gpu).splitlines()[0]
