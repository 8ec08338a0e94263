"""Build the extension zip and install it into Blender's (temporary) user folder.

The build is the real one (``tools/build_extension.py``: manifest validation,
``build`` with Blender's extension tool), run on a copy of the source tree
with one small wheel made here instead of the downloaded pyopencl ones (CI
needs no network for this test); the wheel machinery is the same.
"""
from __future__ import annotations

import base64
import hashlib
import importlib
import shutil
import sys
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.blender


def backend_name():
    from flame_tomography.backend.model.backends.opencl import OpenCLUnavailable, choose_device
    try:
        choose_device(None)
    except (OpenCLUnavailable, ImportError):
        return "numpy"
    return "opencl"

REPO = Path(__file__).resolve().parents[2]
IGNORE = shutil.ignore_patterns(".git", ".venv*", "__pycache__", "*.pyc", "tests", "out", "dist", "build",
                                "wheels", "*.egg-info", ".hypothesis", ".pytest_cache", "docs")


def _tool():
    sys.path.insert(0, str(REPO / "tools"))
    try:
        return importlib.import_module("build_extension")
    finally:
        sys.path.pop(0)


def _make_wheel(folder: Path, name="flametomo_probe", version="0.1", tag="py3-none-any") -> Path:
    """A minimal wheel (one pure module, tagged ``tag``) with a valid RECORD."""
    files = {f"{name}.py": "VALUE = 42\n",
             f"{name}-{version}.dist-info/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n",
             f"{name}-{version}.dist-info/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\n"
                                                  f"Tag: {tag}\n"}
    record = []
    for path, text in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(text.encode()).digest()).rstrip(b"=").decode()
        record.append(f"{path},sha256={digest},{len(text.encode())}")
    record.append(f"{name}-{version}.dist-info/RECORD,,")
    files[f"{name}-{version}.dist-info/RECORD"] = "\n".join(record) + "\n"
    folder.mkdir(parents=True, exist_ok=True)
    whl = folder / f"{name}-{version}-{tag}.whl"
    with zipfile.ZipFile(whl, "w") as zf:
        for path, text in files.items():
            zf.writestr(path, text)
    return whl


def test_manifest_validates():
    tool = _tool()
    out = tool.validate(REPO)
    assert "Success" in out or "success" in out.lower()
    text = (REPO / "blender_manifest.toml").read_text()
    assert "wheels" not in tomllib.loads(text) and tool.manifest_with_wheels(text, []) == text
    with_wheels = tool.manifest_with_wheels(text, ["./wheels/a-1-py3-none-any.whl"])
    data = tomllib.loads(with_wheels)
    assert data["wheels"] == ["./wheels/a-1-py3-none-any.whl"]
    assert data["id"] == "flame_tomography" and data["blender_version_min"] == "4.2.0"
    assert data["blender_version_max"] == "5.3.0"                      # tested up to 5.2 LTS
    ranged = tomllib.loads(tool.manifest_with_wheels(text, [], tool.ABIS["cp313"]))
    assert (ranged["blender_version_min"], ranged["blender_version_max"]) == ("5.1.0", "5.3.0")
    assert {a["python"] for a in tool.ABIS.values()} == {"3.11", "3.13"}
    assert tool._abi_name(Path("flame_tomography-0.1.0-linux_x64.zip"), "cp311") == \
        "flame_tomography-0.1.0-cp311-linux_x64.zip"
    assert "files" in data["permissions"]
    assert tool.manifest_with_wheels(with_wheels, []) == text          # and back
    assert tool._platform_of("manylinux_2_27_x86_64.manylinux_2_28_x86_64") == {"linux-x64"}
    assert tool._platform_of("win_amd64") == {"windows-x64"}
    assert tool._platform_of("macosx_11_0_arm64") == {"macos-arm64"}


def test_check_zip_refuses_experiments_and_tools(tmp_path):
    tool = _tool()
    good = tmp_path / "good.zip"
    with zipfile.ZipFile(good, "w") as zf:
        zf.writestr("backend/cli/main.py", "")
    tool.check_zip(good)
    for folder in ("experiments", "tools"):
        bad = tmp_path / f"{folder}.zip"
        with zipfile.ZipFile(bad, "w") as zf:
            zf.writestr("backend/cli/main.py", "")
            zf.writestr(f"{folder}/demo.py", "")
        with pytest.raises(tool.BuildError, match=f"{folder}/demo.py"):
            tool.check_zip(bad)



def test_check_zip_refuses_a_zip_that_lacks_a_module(tmp_path):
    """Given the tree it was built from, a zip without one file of a backend sub-package (or
    of the add-on, the kernels, the samples) is refused, naming the file."""
    tool = _tool()
    src = tmp_path / "src"
    for name in ("__init__.py", "addon/__init__.py", "addon/operators/scene.py", "backend/model/backends/opencl.py",
                 "kernels/camera.cl", "sample_scenes/small.toml", "backend/__pycache__/x.pyc", "tests/test_x.py"):
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        (src / name).write_text("")
    shipped = tool.shipped_files(src)
    assert "backend/model/backends/opencl.py" in shipped and "kernels/camera.cl" in shipped
    assert not any("__pycache__" in n or n.startswith("tests/") for n in shipped)
    full = tmp_path / "full.zip"
    with zipfile.ZipFile(full, "w") as zf:
        for name in shipped:
            zf.writestr(name, "")
    tool.check_zip(full, src)
    short = tmp_path / "short.zip"
    with zipfile.ZipFile(short, "w") as zf:
        for name in shipped:
            if name != "backend/model/backends/opencl.py":
                zf.writestr(name, "")
    tool.check_zip(short)                                   # without the tree: not checked
    with pytest.raises(tool.BuildError, match="backend/model/backends/opencl.py"):
        tool.check_zip(short, src)

def test_build_install_enable_run(bpy_module, tmp_path):
    """The real build (on a copy of the tree, a small local wheel) installed into the
    temporary user folder and enabled; the wheel importable; the first-session walk-through
    run with the installed copy; uninstalled without leftovers."""
    bpy = bpy_module
    import flame_tomography
    tool = _tool()
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=IGNORE)
    manifest_before = (src / "blender_manifest.toml").read_text()
    _make_wheel(src / "wheels")
    zips = tool.build(tmp_path / "dist", download=False, split=False, source=src,
                      local_wheels=sorted((src / "wheels").glob("*.whl")))
    assert (src / "blender_manifest.toml").read_text() == manifest_before   # restored
    assert len(zips) == 1
    names = zipfile.ZipFile(zips[0]).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names and "addon/operators/scene.py" in names
    assert not [n for n in tool.shipped_files(src) if n not in names]       # every sub-package, kernel, sample
    assert "kernels/camera.cl" in names and any(n.startswith("sample_scenes/") for n in names)
    assert "wheels/flametomo_probe-0.1-py3-none-any.whl" in names
    assert not any(n.startswith(("tests/", "tools/", "experiments/", ".venv/", "docs/", "oracles/"))
                   or "__pycache__" in n for n in names)
    assert "backend/cli/main.py" in names and "backend/simulate.py" in names        # the library is all there

    # the development copy steps aside while the installed one is registered
    dev = sys.modules.get("flame_tomography.addon")
    was_registered = bool(dev is not None and dev._registered)
    flame_tomography.unregister()
    repos = list(bpy.context.preferences.extensions.repos)
    repo_index = next(i for i, r in enumerate(repos) if r.module == "user_default")
    user_dir = Path(repos[repo_index].directory)
    assert str(user_dir).startswith(str(Path(bpy.utils.user_resource("EXTENSIONS")))), user_dir
    module = "bl_ext.user_default.flame_tomography"
    try:
        assert bpy.ops.extensions.package_install_files(filepath=str(zips[0]), repo="user_default",
                                                        enable_on_install=True) == {"FINISHED"}
        assert module in [a.module for a in bpy.context.preferences.addons]
        op_cls = bpy.types.FLAMETOMO_OT_load_sample_scene
        assert op_cls.__module__.startswith(module)
        assert Path(sys.modules[module].__file__).resolve().is_relative_to(user_dir.resolve())
        from blender_helpers import check_operators, first_session
        check_operators(bpy, sys.modules[module + ".addon"])   # the installed copy's operators, guarded
        # the bundled wheel is importable
        probe = importlib.import_module("flametomo_probe")
        assert probe.VALUE == 42
        # the walk-through of docs/blender.md with the installed copy: add a volume and a camera,
        # load a sample, add a camera, simulate, reconstruct, save, reopen, render
        done = first_session(bpy, tmp_path / "session", backend=backend_name())
        assert done["added"] == ["CAMERA", "MLA", "VOLUME"]
        assert sorted(done["images"]) == ["fourth.sim", "left.sim", "plenoptic.sim", "right.sim"]
        assert all(a.max() > 0 for a in done["images"].values())
        assert done["camera"] == "Flame View"
        for picture in (done["render"], done["reopened"]):
            assert picture.max() > 0.2 and (picture >= 0.99).sum() == 0      # the flame, not blown out
        np.testing.assert_allclose(done["reopened"], done["render"], atol=0.1)
        assert (tmp_path / "session" / "flame_tomography_out" / "first" / "reconstruction" / "recon.vdb").is_file()
    finally:
        bpy.ops.preferences.addon_disable(module=module)
        bpy.ops.extensions.package_uninstall(repo_index=repo_index, pkg_id="flame_tomography")
        sys.modules.pop("flametomo_probe", None)
    assert not (user_dir / "flame_tomography").exists()
    assert not hasattr(bpy.types, "FLAMETOMO_OT_load_sample_scene")       # nothing left behind
    assert not hasattr(bpy.types.Scene, "flametomo")
    flame_tomography.register()                                           # the development copy again
    assert bpy.types.FLAMETOMO_OT_load_sample_scene.__module__.startswith("flame_tomography.")
    if not was_registered:
        flame_tomography.unregister()


def test_one_zip_per_python_abi(bpy_module, tmp_path):
    """Per Python ABI one zip per platform, each with the wheels of its Python and the
    Blender range of that line in its manifest; this Blender refuses the other line's zip
    and installs and enables its own."""
    bpy = bpy_module
    tool = _tool()
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=IGNORE)
    wheels = {abi: [_make_wheel(tmp_path / abi, tag=f"{abi}-{abi}-manylinux_2_28_x86_64")] for abi in tool.ABIS}
    zips = tool.build(tmp_path / "dist", source=src, platforms=["linux-x64"], local_wheels=wheels)
    assert sorted(z.name for z in zips) == ["flame_tomography-0.1.0-cp311-linux_x64.zip",
                                            "flame_tomography-0.1.0-cp313-linux_x64.zip"]
    ours = f"cp{sys.version_info[0]}{sys.version_info[1]}"
    for z in zips:
        abi = z.name.split("-")[2]
        with zipfile.ZipFile(z) as zf:
            manifest = tomllib.loads(zf.read("blender_manifest.toml").decode())
            names = zf.namelist()
        assert manifest["blender_version_min"] == tool.ABIS[abi]["blender_version_min"]
        assert manifest["blender_version_max"] == tool.ABIS[abi]["blender_version_max"]
        assert [n for n in names if n.endswith(".whl")] == [f"wheels/{abi}/flametomo_probe-0.1-{abi}-{abi}-"
                                                            f"manylinux_2_28_x86_64.whl"]
    other = next(z for z in zips if ours not in z.name)
    dev = sys.modules.get("flame_tomography.addon")
    was_registered = bool(dev is not None and dev._registered)
    import flame_tomography
    flame_tomography.unregister()
    try:
        repos = list(bpy.context.preferences.extensions.repos)
        user_dir = Path(next(r for r in repos if r.module == "user_default").directory)
        try:     # refused (this Blender is outside the zip's range, its Python not the wheels'): a report
            bpy.ops.extensions.package_install_files(filepath=str(other), repo="user_default", enable_on_install=True)
        except RuntimeError as e:
            assert "version" in str(e) or "compatible" in str(e)
        assert "bl_ext.user_default.flame_tomography" not in [a.module for a in bpy.context.preferences.addons]
        assert not (user_dir / "flame_tomography").exists()
        mine = next(z for z in zips if ours in z.name)
        module = "bl_ext.user_default.flame_tomography"
        try:
            assert bpy.ops.extensions.package_install_files(filepath=str(mine), repo="user_default",
                                                            enable_on_install=True) == {"FINISHED"}
            assert module in [a.module for a in bpy.context.preferences.addons]
            assert importlib.import_module("flametomo_probe").VALUE == 42
        finally:
            bpy.ops.preferences.addon_disable(module=module)
            repo_index = next(i for i, r in enumerate(repos) if r.module == "user_default")
            bpy.ops.extensions.package_uninstall(repo_index=repo_index, pkg_id="flame_tomography")
            sys.modules.pop("flametomo_probe", None)
        assert not (user_dir / "flame_tomography").exists()
    finally:
        if was_registered:
            flame_tomography.register()
