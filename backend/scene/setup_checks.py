"""Checks of a camera set-up, before the user gets a bad result (paper §II-F).

Pure functions of backend objects (a ``Camera`` and the ``VolumeGrid``), so the
scene loader, the CLI, the add-on's panel and tests without Blender share one
copy of each:

* ``volume_behind_lens``: a volume corner at or behind the main-lens plane (the
  model cannot represent it; the scene loader refuses it);
* ``field_of_view``: the volume (partly) outside a camera's view: its corners,
  projected through the lens centre onto the image plane (plenoptic: the
  microlens array, over the part whose light reaches the sensor), land off it;
* ``microimages``: a plenoptic camera whose lenslets overlap, whose microlens
  images overlap (the main-lens aperture seen from a lenslet centre,
  ``2 R D_μd / D_μ`` across, is wider than the spacing of the microimage
  centres ``p (D_μ + D_μd) / D_μ``), are under two pixels across, or are
  wider than the sensor.

Each returns the reasons without the camera's name; ``camera_warnings`` and
``scene_warnings`` prefix them with it.
"""
from __future__ import annotations

import numpy as np

from ..model.cameras import Camera, PlenopticCamera
from ..model.rotation import look_at_rotation
from ..model.volume import VolumeGrid


def camera_frame_corners(camera: Camera, volume: VolumeGrid) -> np.ndarray:
    """(8, 3) volume corners in the camera frame (x right, y up, z toward the camera), mm
    from the lens centre."""
    return camera_frame(camera, volume.corners())


def nearest_depth(camera: Camera, volume: VolumeGrid) -> float:
    """Distance in front of the main lens (along its axis) of the nearest volume corner, mm."""
    return float(np.min(-camera_frame_corners(camera, volume)[:, 2]))


def volume_behind_lens(camera: Camera, volume: VolumeGrid) -> str | None:
    """Why the volume cannot be imaged because it reaches behind the main lens, else None:
    the whole volume behind the camera (it points away: aim it), or a part of it (the camera
    is too close or inside it: move it back)."""
    depth = -camera_frame_corners(camera, volume)[:, 2]
    nearest, farthest = float(depth.min()), float(depth.max())
    if nearest > 0:
        return None
    if farthest <= 0:
        return (f"the volume is behind the camera (all of it, {-farthest:.3g} to {-nearest:.3g} mm behind the "
                f"lens): the camera points away from it; aim it at the volume (look_at)")
    return (f"the volume reaches behind the main lens (its nearest corner is {-nearest:.3g} mm behind the lens); "
            f"move the camera back, away from the volume")


def camera_frame(camera: Camera, points) -> np.ndarray:
    """(n, 3) world points in the camera frame (x right, y up, z toward the camera), mm from
    the lens centre."""
    R = look_at_rotation(camera.position, camera.look_at, camera.up)
    return (np.asarray(points, dtype=float).reshape(-1, 3) - np.asarray(camera.position, dtype=float)) @ R


def chief_ray_offsets(camera: Camera, rel: np.ndarray) -> np.ndarray:
    """(n, 2) where the chief rays (through the lens centre) of camera-frame points ``rel``
    (in front of the lens) cross the image plane, relative to the centre of its part that
    reaches the sensor; inside the field of view where ``|offset| <= image_plane_half_size``."""
    depth = -rel[:, 2]
    plane = camera.image_plane_distance
    return -rel[:, :2] * (plane / depth)[:, None] - np.array(camera.image_plane_center)


def field_of_view(camera: Camera, volume: VolumeGrid) -> str | None:
    """A warning when the volume is (partly) outside the camera's field of view, else None."""
    behind = volume_behind_lens(camera, volume)
    if behind:
        return behind
    rel = camera_frame_corners(camera, volume)
    depth = -rel[:, 2]
    plane = camera.image_plane_distance
    st = chief_ray_offsets(camera, rel)
    half = np.array(camera.image_plane_half_size)
    outside = np.any(np.abs(st) > half, axis=1)
    if not outside.any():
        return None
    lo, hi = st.min(axis=0), st.max(axis=0)
    if np.any(lo > half) or np.any(hi < -half):
        return "the volume is outside the field of view"
    seen = 2 * half * float(np.mean(depth)) / plane       # field of view at the volume's depth
    return (f"the field of view ({seen[0]:.3g} × {seen[1]:.3g} mm at the volume's depth) misses "
            f"{int(outside.sum())} of 8 volume corners; voxels no camera sees stay unconstrained")


def microimage_size(camera: PlenopticCamera) -> tuple[float, float]:
    """(diameter, spacing) of the microlens images on the detector, mm."""
    m = camera.microlens_array
    d_mu, d_md = m.distance_from_lens, m.distance_to_detector
    return 2 * camera.lens_radius * d_md / d_mu, m.lattice_pitch * (d_mu + d_md) / d_mu


def microimages(camera: Camera) -> list[str]:
    """Warnings about a plenoptic camera's microlens images (empty when fine, and for every
    other kind).  Overlapping lenslets are a scene error (schema.py), not a warning."""
    if not isinstance(camera, PlenopticCamera):
        return []
    out = []
    diameter, spacing = microimage_size(camera)
    if diameter > spacing * (1 + 1e-6):
        out.append(f"microimages overlap ({diameter:.4g} mm across, {spacing:.4g} mm apart); "
                   f"use a lens radius ≤ {camera.lens_radius * spacing / diameter:.4g} mm, a larger lenslet "
                   f"pitch or a shorter distance to the detector")
    if diameter < 2 * camera.pitch:
        out.append(f"microimages are {diameter / camera.pitch:.2g} pixels across (< 2): the detector "
                   f"cannot resolve directions; use smaller pixels or a longer distance to the detector")
    if diameter > min(camera.pixels) * camera.pitch:
        out.append(f"a microimage ({diameter:.4g} mm) is wider than the sensor: it leaves the sensor")
    return out


def camera_warnings(camera: Camera, volume: VolumeGrid | None) -> list[str]:
    """Every warning about one camera, each as ``"name: reason"``."""
    reasons = [] if volume is None else [field_of_view(camera, volume)]
    reasons += microimages(camera)
    return [f"{camera.name}: {r}" for r in reasons if r]


def scene_warnings(volume: VolumeGrid | None, cameras) -> list[str]:
    """Every warning about a set-up, camera by camera."""
    return [w for cam in cameras for w in camera_warnings(cam, volume)]
