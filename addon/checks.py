"""Warnings the panel shows before the user gets a bad result.

The set-up checks themselves live in the backend (``backend.setup_checks``:
field of view, volume behind the lens, microimages); here the Blender set-up
is turned into backend objects and the results shown.  A camera the backend
rejects shows the backend's error instead.  Also: a lenslet focal-lengths text
that does not parse, more than one volume box, and no OpenCL device, with
the fix.
"""
from __future__ import annotations

import bpy

from ..backend.model import resources
from ..backend.scene import schema, setup_checks
from ..backend.scene.scene import Scene, SceneError
from . import sync
from .units import mm_per_unit

_opencl_cache = None
_device_memory_cache: tuple[float, float] | None = None


def _backend_cameras(scene):
    """(volume grid, backend cameras, errors): the set-up as the backend reads it, each
    camera on its own so one camera's error does not hide the others' warnings."""
    try:
        d = sync.scene_dict(scene)
    except SceneError as e:
        return None, [], [str(e)]
    volume, cams, errors = None, [], []
    for cd in d["camera"]:
        try:
            sc = Scene.from_dict(dict(d, camera=[cd]), base_dir=sync.base_dir(scene))
        except SceneError as e:
            errors.append(str(e))
            continue
        volume = sc.volume
        cams.append(sc.cameras[0])
    return volume, cams, list(dict.fromkeys(errors))


def _backend_camera(cam_ob):
    """The backend camera of one camera object (its microimages depend on the camera
    alone), or None where the backend rejects it."""
    scene = cam_ob.users_scene[0] if cam_ob.users_scene else bpy.context.scene
    try:
        return schema.parse_camera(sync.camera_dict(cam_ob, scene), 0)[0]
    except SceneError:
        return None


def _focal_lengths_text(cam_ob) -> list[str]:
    c = cam_ob.flametomo.camera
    if sync.mla_object(cam_ob) is None or sync.parse_focal_lengths(c.mla_focal_lengths) is not None:
        return []
    return [f"{sync.model_name(cam_ob)}: lenslet focal lengths {c.mla_focal_lengths!r} are not "
            f"comma-separated positive numbers"]


def microimages(cam_ob) -> list[str]:
    """Warnings about a plenoptic camera's lenslets and microlens images (empty when fine)."""
    state = repr((_holder_state(cam_ob.flametomo.camera), sync.mla_object(cam_ob) is not None))
    return _cached((("camera", cam_ob.name), state), lambda: _microimages(cam_ob))


def _microimages(cam_ob) -> list[str]:
    out = _focal_lengths_text(cam_ob)
    cam = None if out else _backend_camera(cam_ob)
    if cam is not None:
        out += [f"{cam.name}: {w}" for w in setup_checks.microimages(cam)]
    return out


def _value(v):
    if isinstance(v, bpy.types.ID):
        return v.name
    if hasattr(v, "__len__") and not isinstance(v, str):
        return tuple(v)
    return v


def _holder_state(holder) -> tuple:
    return tuple((name, _value(getattr(holder, name))) for name in holder.bl_rna.properties.keys()
                 if name != "rna_type")


def _state(scene) -> str:
    """Everything the warnings depend on (units, every camera's and volume box's settings and
    placement): they are worked out again only when this changes, not on every redraw."""
    parts: list = [mm_per_unit(scene)]
    for ob in scene.objects:
        role = ob.flametomo.role
        if role in ("CAMERA", "VOLUME"):
            holder = ob.flametomo.camera if role == "CAMERA" else ob.flametomo.volume
            parts.append((ob.name, role, tuple(tuple(r) for r in ob.matrix_world), _holder_state(holder)))
    return repr(parts)


_warnings_cache: dict = {}


def _cached(key, compute):
    hit = _warnings_cache.get(key[0])
    if hit is not None and hit[0] == key[1]:
        return list(hit[1])
    value = compute()
    _warnings_cache[key[0]] = (key[1], value)
    return list(value)


def scene_warnings(scene) -> list[str]:
    """The panel's warnings about the set-up (worked out again only when it changed)."""
    return _cached((("scene", scene.name), _state(scene)), lambda: _scene_warnings(scene))


def _scene_warnings(scene) -> list[str]:
    out = []
    if len(sync.objects_with_role(scene, "VOLUME")) > 1:
        out.append("more than one volume box: only the first one is used")
    cam_obs = sync.camera_objects(scene)
    if sync.volume_object(scene) is None or not cam_obs:
        return out + [w for ob in cam_obs for w in microimages(ob)]
    unparsed = [w for ob in cam_obs for w in _focal_lengths_text(ob)]
    if unparsed:                     # the backend cannot read the set-up until these are fixed
        return out + unparsed
    volume, cams, errors = _backend_cameras(scene)
    return out + errors + setup_checks.scene_warnings(volume, cams) + resource_warnings(volume, cams)


def resource_warnings(volume, cams) -> list[str]:
    """Cameras whose model would not fit in memory (the backend refuses them before any work),
    from counts alone (``backend.resources``: microseconds, nothing is built)."""
    if volume is None:
        return []
    out = []
    for cam in cams:
        try:
            resources.check_model(cam, volume, "opencl", device_memory=_device_memory())
        except resources.ResourceError as e:
            out.append(str(e))
    return out


def _device_memory() -> tuple[float, float]:
    """(global memory, largest allocation) of the OpenCL device, probed once (no device: no
    limit, the OpenCL status line says so)."""
    global _device_memory_cache
    if _device_memory_cache is None:
        limits = resources.device_limits(None)
        _device_memory_cache = (limits[0], limits[1]) if limits else (float("inf"), float("inf"))
    return _device_memory_cache


def opencl_status(refresh=False) -> tuple[bool, str]:
    """(ok, text): the OpenCL device the backend uses (the first whose probe passes), or the
    host path it falls back to and the fix.  Cached (probing drivers is slow); ``refresh``
    probes again."""
    global _opencl_cache
    if _opencl_cache is not None and not refresh:
        return _opencl_cache
    import importlib.util
    try:
        from ..backend.model.backends import opencl as ocl
    except ImportError as e:
        _opencl_cache = (False, f"the OpenCL backend cannot be loaded ({e})")
        return _opencl_cache
    if refresh:
        ocl.forget_probes()
    try:
        dev = ocl.working_device(None)
    except Exception as e:               # noqa: BLE001 - a broken driver or loader
        dev, why = None, str(e)
    else:
        why = ""
    if dev is not None:
        _opencl_cache = (True, f"OpenCL: {ocl.describe(dev)}")
    elif importlib.util.find_spec("scipy") is not None:
        _opencl_cache = (False, f"No working OpenCL device{f' ({why})' if why else ''}: runs on the host "
                                f"(each camera's matrix assembled once, cached). For OpenCL, {ocl.INSTALL_HELP}")
    else:
        _opencl_cache = (False, f"No working OpenCL device, and this Python has no scipy for the host path: use "
                                f"the NumPy backend (slow), or {ocl.INSTALL_HELP}")
    return _opencl_cache


# -- Python modules this Blender may lack (Blender 4.2 and 4.3 have no openvdb and OpenImageIO
# modules, no Blender bundles matplotlib): what goes without them, and the fix that applies here

_module_cache: dict[str, bool] = {}


def have_module(name: str) -> bool:
    """Whether this Blender's Python has module ``name`` (looked for once; the panel asks on
    every redraw)."""
    if name not in _module_cache:
        _module_cache[name] = _find_module(name)
    return _module_cache[name]


def _find_module(name: str) -> bool:
    from ..backend.files import io
    if name == "openvdb":
        return io.openvdb_module() is not None
    if name == "OpenImageIO":
        try:
            io._oiio()
        except io.FileFormatError:
            return False
        return True
    try:
        __import__(name)
    except ImportError:
        return False
    return True


_PIP_NAMES = {"OpenImageIO": "openimageio", "openvdb": None, "matplotlib": "matplotlib"}
_BUNDLED_SINCE = {"OpenImageIO": (4, 4), "openvdb": (4, 4)}


def module_fix(name: str) -> str:
    """How to get module ``name`` into this Blender, in words."""
    import sys
    ways = []
    since = _BUNDLED_SINCE.get(name)
    if since is not None and tuple(bpy.app.version[:2]) < since:
        ways.append(f"Blender {since[0]}.{since[1]} and later bundle it")
    pip = _PIP_NAMES.get(name)
    if pip:
        ways.append(f"install it into this Blender's Python: {sys.executable} -m pip install {pip}")
    return "; ".join(ways) or "a Blender build that has it"


def module_notes() -> list[str]:
    """What works differently in this Blender for want of a module, for the panel."""
    version = bpy.app.version_string.split()[0]
    out = []
    if not have_module("OpenImageIO"):
        out.append(f"Blender {version} has no OpenImageIO module: images are read with Blender's own reader, "
                   f"simulations are kept in the .blend without EXR/PNG files ({module_fix('OpenImageIO')})")
    if not have_module("openvdb"):
        out.append(f"Blender {version} has no openvdb module: results are written with the add-on's own VDB "
                   f"writer; a phantom file must be .npy, not .vdb ({module_fix('openvdb')})")
    return out


def clear_cache():
    global _opencl_cache, _device_memory_cache
    _opencl_cache = None
    _device_memory_cache = None
    _warnings_cache.clear()
    _module_cache.clear()
