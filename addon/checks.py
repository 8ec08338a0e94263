"""Warnings the panel shows before the user gets a bad result.

* the volume (partly) outside a camera's field of view: its corners projected
  through the lens centre onto the detector (plenoptic: onto the microlens
  array, which spans the sensor) land off the sensor;
* a plenoptic camera whose microlens images overlap (the main-lens aperture
  seen from a lenslet centre, ``2 R D_μd / D_μ`` across, is wider than the
  spacing of the microimage centres ``p (D_μ + D_μd) / D_μ``), are under two
  pixels across, or are wider than the sensor;
* no OpenCL device, with the fix.
"""
from __future__ import annotations

import numpy as np

from . import sync
from .units import mm_per_unit

_opencl_cache = None


def _corners(vol_ob, scene):
    v = vol_ob.flametomo.volume
    k = mm_per_unit(scene)
    center = np.array(vol_ob.matrix_world.translation) * k
    half = np.array([n * s for n, s in zip(v.shape, v.voxel_size)]) / 2
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return center + signs * half


def field_of_view(cam_ob, vol_ob, scene) -> str | None:
    """A warning when the volume is (partly) outside ``cam_ob``'s field of view, else None."""
    c = cam_ob.flametomo.camera
    k = mm_per_unit(scene)
    mw = cam_ob.matrix_world
    R = np.array(mw.to_3x3().normalized())
    pos = np.array(mw.translation) * k
    rel = (_corners(vol_ob, scene) - pos) @ R            # camera frame, mm
    depth = -rel[:, 2]
    name = sync.model_name(cam_ob)
    if np.any(depth <= 0):
        return f"{name}: the volume reaches behind the lens; move the camera away"
    plane = c.detector_distance if c.kind == "SINGLE_LENS" else c.mla_distance_from_lens
    st = -rel[:, :2] * (plane / depth)[:, None]          # chief rays through the lens centre
    half = np.array([c.pixels[0] * c.pitch, c.pixels[1] * c.pitch]) / 2
    if c.kind == "PLENOPTIC":
        half = half * plane / (plane + c.mla_distance_to_detector)
    outside = np.any(np.abs(st) > half, axis=1)
    if not outside.any():
        return None
    lo, hi = st.min(axis=0), st.max(axis=0)
    if np.any(lo > half) or np.any(hi < -half):
        return f"{name}: the volume is outside the field of view"
    seen = 2 * half * float(np.mean(depth)) / plane       # field of view at the volume's depth
    return (f"{name}: the field of view ({seen[0]:.3g} × {seen[1]:.3g} mm at the volume's depth) misses "
            f"{int(outside.sum())} of 8 volume corners; voxels no camera sees stay unconstrained")


def microimages(cam_ob) -> list[str]:
    """Warnings about a plenoptic camera's microlens images (empty when fine)."""
    c = cam_ob.flametomo.camera
    if c.kind != "PLENOPTIC":
        return []
    name = sync.model_name(cam_ob)
    out = []
    if sync.parse_focal_lengths(c.mla_focal_lengths) is None:
        out.append(f"{name}: lenslet focal lengths {c.mla_focal_lengths!r} are not comma-separated "
                   f"positive numbers")
    pitch = c.mla_pitch if c.mla_pitch > 0 else 2 * c.mla_radius
    if c.mla_pitch > 0 and c.mla_pitch < 2 * c.mla_radius:
        out.append(f"{name}: lenslet pitch {c.mla_pitch:g} mm < 2 × radius: the lenslets overlap")
    d_mu, d_md = c.mla_distance_from_lens, c.mla_distance_to_detector
    diameter = 2 * c.lens_radius * d_md / d_mu
    spacing = pitch * (d_mu + d_md) / d_mu
    if diameter > spacing * (1 + 1e-6):
        out.append(f"{name}: microimages overlap ({diameter:.4g} mm across, {spacing:.4g} mm apart); "
                   f"use a lens radius ≤ {c.lens_radius * spacing / diameter:.4g} mm, a larger lenslet "
                   f"pitch or a shorter distance to the detector")
    if diameter < 2 * c.pitch:
        out.append(f"{name}: microimages are {diameter / c.pitch:.2g} pixels across (< 2): the detector "
                   f"cannot resolve directions; use smaller pixels or a longer distance to the detector")
    if diameter > min(c.pixels[0], c.pixels[1]) * c.pitch:
        out.append(f"{name}: a microimage ({diameter:.4g} mm) is wider than the sensor: it leaves the sensor")
    return out


def scene_warnings(scene) -> list[str]:
    out = []
    vol_ob = sync.volume_object(scene)
    if len(sync.objects_with_role(scene, "VOLUME")) > 1:
        out.append("more than one volume box: only the first one is used")
    for ob in sync.camera_objects(scene):
        if vol_ob is not None:
            w = field_of_view(ob, vol_ob, scene)
            if w:
                out.append(w)
        out.extend(microimages(ob))
    return out


def opencl_status(refresh=False) -> tuple[bool, str]:
    """(ok, text): the OpenCL device the backend would use, or why there is none and the fix.
    Cached (probing drivers is slow); ``refresh`` probes again."""
    global _opencl_cache
    if _opencl_cache is not None and not refresh:
        return _opencl_cache
    try:
        from ..backend.opencl_model import OpenCLUnavailable, choose_device
    except ImportError as e:
        _opencl_cache = (False, f"the OpenCL backend cannot be loaded ({e})")
        return _opencl_cache
    try:
        dev = choose_device(None)
        _opencl_cache = (True, f"OpenCL: {dev.name.strip()}")
    except OpenCLUnavailable as e:
        text = str(e)
        if "pyopencl" in text:
            text = ("pyopencl is missing: install the extension build for your platform (it bundles "
                    "pyopencl), or use the NumPy backend (slow)")
        else:
            text = ("No OpenCL device. Fix: install your GPU's OpenCL driver (NVIDIA, AMD, Intel), or a "
                    "CPU runtime (Linux: the Linux build bundles PoCL; else `pip install "
                    "pocl-binary-distribution` into Blender's Python), or use the NumPy backend (slow)")
        _opencl_cache = (False, text)
    except Exception as e:                # a broken driver
        _opencl_cache = (False, f"OpenCL failed: {e}; update the driver or use the NumPy backend (slow)")
    return _opencl_cache


def clear_cache():
    global _opencl_cache
    _opencl_cache = None
