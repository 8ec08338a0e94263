"""What cameras see of the volume before any reconstruction (docs/design.md): per voxel,
which cameras see it (its chief ray lands on the part of the image plane whose light reaches
the sensor, and no chamber wall blocks its line of sight), how many, the widest angle between
the viewing directions of those that do, and which cameras hold it within their depth of
field (``coverage``).

Optical access: ``[[window]]`` tables of a scene (``schema.Window``) are the apertures of a
combustion chamber; with windows, a line of sight voxel → lens centre is open only where
it crosses one of their rectangles.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..model.cameras import Camera, PlenopticCamera
from ..model.volume import VolumeGrid
from ..scene.scene import Scene, SceneError
from ..scene.setup_checks import camera_frame, chief_ray_offsets


def voxel_centers(volume: VolumeGrid) -> np.ndarray:
    """(nx, ny, nz, 3) world coordinates of the voxel centres, mm."""
    gx, gy, gz = volume.axes
    return np.stack(np.meshgrid(gx.centers, gy.centers, gz.centers, indexing="ij"), axis=-1)


def line_of_sight_open(scene: Scene, points, lens_pos) -> np.ndarray:
    """Whether the segment from each point (``(..., 3)`` mm) to ``lens_pos`` passes through
    a window of the scene (``[[window]]``); all True when the scene has no windows (nothing
    blocks).  A segment that does not cross a window's plane, or crosses it outside the
    rectangle, is blocked by the chamber's walls."""
    pts = np.asarray(points, dtype=float)
    lens = np.asarray(lens_pos, dtype=float)
    if not scene.windows:
        return np.ones(pts.shape[:-1], bool)
    ray = lens - pts
    out = np.zeros(pts.shape[:-1], bool)
    for w in scene.windows:
        n, across, up = w.frame()
        denom = ray @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((np.asarray(w.center, float) - pts) @ n) / denom
        hit = pts + np.where(np.isfinite(t), t, 0.0)[..., None] * ray
        rel = hit - np.asarray(w.center, float)
        inside = (np.abs(rel @ across) <= w.size[0] / 2) & (np.abs(rel @ up) <= w.size[1] / 2)
        out |= np.isfinite(t) & (t >= 0) & (t <= 1) & inside
    return out


#: points spread over the main lens that a voxel's light through a camera's occluders is averaged over
LENS_SAMPLES = 64
#: a voxel less of whose light than this passes a camera's occluders is hidden from it
HIDDEN = 0.01


def occluder_transmission(camera: Camera, rel: np.ndarray) -> np.ndarray:
    """The fraction of each camera-frame point's (``rel``, (n, 3), in front of the lens)
    light into the main lens that passes the camera's occluders (docs/model.md "Occluders"):
    the mean transmission of its rays to ``LENS_SAMPLES`` points spread evenly over the
    aperture (a sunflower pattern); ones for a camera without occluders."""
    occluders = camera.plane_occluders
    out = np.ones(len(rel))
    if not occluders:
        return out
    k = np.arange(LENS_SAMPLES) + 0.5
    r, a = camera.lens_radius * np.sqrt(k / LENS_SAMPLES), k * math.pi * (3 - math.sqrt(5))
    ls, lt = r * np.cos(a), r * np.sin(a)
    for i0 in range(0, len(rel), 20000):
        p = rel[i0:i0 + 20000]
        depth = np.maximum(-p[:, 2:3], 1e-9)
        u, v = (ls - p[:, 0:1]) / depth, (lt - p[:, 1:2]) / depth      # slopes in front of the lens
        through = np.ones(u.shape)
        for o in occluders:
            plane = float(o.distance)
            if plane > 0:
                s, t = ls - plane * u, lt - plane * v
            else:                                                    # behind the lens, past its refraction
                s, t = ls - plane * (u - ls / camera.focal_length), lt - plane * (v - lt / camera.focal_length)
            through *= o.transmission(s, t)
        out[i0:i0 + len(p)] = through.mean(axis=1)
    return out


def defocus_blur_pixels(camera: Camera, depth) -> np.ndarray:
    """Diameter, in detector pixels, of the geometric (thin-lens) blur spot of a point
    ``depth`` mm in front of the main lens along its axis.

    Single lens (focal ``f``, aperture radius ``R``, detector at ``D``): the cone converging
    to the image at ``1/v = 1/f − 1/d`` is ``2R |1 − D/v|`` wide on the detector.

    Plenoptic: the main lens forms that image at ``v``, ``a = D_μ − v`` in front of the
    microlens array; a lenslet of focal ``f_μ`` images it to ``1/b = 1/f_μ − 1/a`` and the
    detector ``D_μd`` behind the array sees it ``2 ρ |1 − D_μd/b|`` wide, ``ρ`` the part of the
    lenslet the cone fills (``min(r, R |a/v|)``: an image on the array fills one lenslet's
    whole microimage).  The result is the sharpest lenslet type's blur (each type has its
    own depth of field; a multi-focus array is in focus where one of them is)."""
    d = np.asarray(depth, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_v = 1.0 / camera.focal_length - 1.0 / d
        if not isinstance(camera, PlenopticCamera):
            blur = 2 * camera.lens_radius * np.abs(1.0 - camera.lens_to_detector * inv_v)
            return np.where(d > 0, blur / camera.pitch, np.inf)
        m = camera.microlens_array
        # a = D_μ − 1/inv_v, written without dividing by inv_v (0 for a point at the front focus)
        inv_a = inv_v / (m.distance_from_lens * inv_v - 1.0)
        cone = camera.lens_radius * np.abs(m.distance_from_lens * inv_v - 1.0)      # R |a / v|
        rho = np.minimum(m.radius, cone)
        best = np.full(d.shape, np.inf)
        for f_mu in sorted(set(m.focal_lengths)):
            blur = 2 * rho * np.abs(1.0 - m.distance_to_detector * (1.0 / f_mu - inv_a))
            best = np.fmin(best, np.where(np.isfinite(inv_a), blur, 2 * rho * m.distance_to_detector / f_mu))
    return np.where(d > 0, best / camera.pitch, np.inf)


def focus_slab(camera: Camera, blur_pixels: float, around: float) -> tuple[float, float] | None:
    """(near, far) mm along the axis within which the blur is under ``blur_pixels`` pixels
    (the hull of the in-focus depths, searched from ``around``/2 to 2·``around``), or None."""
    d = np.geomspace(around / 2, around * 2, 40001)
    ok = defocus_blur_pixels(camera, d) < blur_pixels
    if not ok.any():
        return None
    return float(d[ok].min()), float(d[ok].max())


@dataclass
class Coverage:
    """What ``coverage`` finds; arrays are ``(nx, ny, nz)`` over the scene's voxels."""
    seen: dict[str, np.ndarray]             # camera -> bool: in its field of view and not blocked
    count: np.ndarray                       # int: cameras that see the voxel
    max_angle_deg: np.ndarray               # largest angle between viewing directions that see it
    in_focus: dict[str, np.ndarray]         # camera -> bool: defocus blur < blur_pixels
    fractions: dict[int, float]             # {1, 2, 3}: fraction of the volume seen by >= k cameras
    slabs: dict[str, tuple[float, float] | None]   # camera -> in-focus (near, far) mm along its axis
    blur: dict[str, np.ndarray] = field(default_factory=dict)   # camera -> defocus blur, pixels
    blocked: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> in view but behind a wall or
    #                                                                  its occluders
    through_occluders: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> light share passing them
    blur_pixels: float = 2.0

    def summary(self) -> dict:
        return {"fractions": {str(k): v for k, v in self.fractions.items()},
                "in_focus": {n: float(np.mean(m)) for n, m in self.in_focus.items()},
                "seen": {n: float(np.mean(m)) for n, m in self.seen.items()},
                "blocked": {n: float(np.mean(m)) for n, m in self.blocked.items()},
                "through_occluders": {n: float(np.mean(m)) for n, m in self.through_occluders.items()},
                "slabs_mm": {n: (list(s) if s else None) for n, s in self.slabs.items()},
                "blur_pixels": self.blur_pixels}


def coverage_warnings(cov: Coverage) -> list[str]:
    """One line per camera that sees none of the volume's voxels (outside its field of view
    or behind the walls: it adds nothing to the set-up), and one when no camera sees any."""
    out = [f"camera {n} sees 0 % of the volume: aim it at the volume (look_at) or check its field of view"
           + (" and the [[window]]s it looks through" if cov.blocked.get(n) is not None and cov.blocked[n].any()
              else "") for n, m in cov.seen.items() if not m.any()]
    if cov.fractions[1] == 0:
        out.append("no camera of the set-up sees the volume")
    return out


def check_points(volume: VolumeGrid, points: int) -> None:
    """Refuse a k×k×k sample grid with more points along an axis than the volume has voxels
    there (they would share voxels): one line with the numbers and the largest count."""
    n = int(points)
    k = round(n ** (1 / 3)) if n > 0 else 0
    shape = [int(v) for v in volume.shape]
    if k > min(shape):
        m = min(shape)
        raise SceneError(f"--points {n} is a {k}×{k}×{k} grid, but the volume is "
                         f"{'×'.join(map(str, shape))} voxels ({int(np.prod(shape))}): {k} points along an axis "
                         f"of {m} voxels would share voxels; give --points {m ** 3} or fewer")


def check_design_scene(scene: Scene):
    """Refuse a scene there is nothing to evaluate in (one line, naming the fix)."""
    if not scene.cameras:
        raise SceneError("the scene has no camera: add a [[camera]] table to evaluate a set-up")
    if int(np.prod(scene.volume.shape)) == 0:
        raise SceneError("the scene's volume has no voxel: give [volume] shape")


def coverage(scene: Scene, blur_pixels: float = 2.0) -> Coverage:
    """Coverage of the scene's volume by its cameras (module doc).  A voxel is seen by a
    camera when its centre is in front of the lens, its chief ray through the lens centre
    lands on the part of the image plane whose light reaches the sensor (for plenoptic
    cameras the microlens array, ``setup_checks``), its line of sight to the lens centre is
    open (``line_of_sight_open``) and at least ``HIDDEN`` of its light passes the camera's
    occluders (``occluder_transmission``).  Its viewing direction is voxel → lens centre."""
    if not (blur_pixels > 0 and math.isfinite(blur_pixels)):
        raise SceneError(f"blur_pixels = {blur_pixels!r}: expected a number > 0")
    check_design_scene(scene)
    pts = voxel_centers(scene.volume)
    shape = pts.shape[:-1]
    flat = pts.reshape(-1, 3)
    seen, in_focus, blur, blocked, dirs, slabs, through = {}, {}, {}, {}, {}, {}, {}
    for cam in scene.cameras:
        rel = camera_frame(cam, flat)
        depth = -rel[:, 2]
        front = depth > 0
        st = chief_ray_offsets(cam, np.where(front[:, None], rel, -1.0))
        inside = front & np.all(np.abs(st) <= np.asarray(cam.image_plane_half_size), axis=1)
        passed = np.where(front, occluder_transmission(cam, np.where(front[:, None], rel, -1.0)), 0.0)
        through[cam.name] = passed.reshape(shape).astype(np.float32)
        open_ = line_of_sight_open(scene, flat, cam.position) & (passed >= HIDDEN)
        seen[cam.name] = (inside & open_).reshape(shape)
        blocked[cam.name] = (inside & ~open_).reshape(shape)
        b = defocus_blur_pixels(cam, depth)
        blur[cam.name] = b.reshape(shape).astype(np.float32)
        in_focus[cam.name] = (b < blur_pixels).reshape(shape)
        d = np.asarray(cam.position, float) - flat
        dirs[cam.name] = d / np.linalg.norm(d, axis=1, keepdims=True)
        centre = float(-camera_frame(cam, np.asarray(scene.volume.center, float))[0, 2])
        slabs[cam.name] = focus_slab(cam, blur_pixels, centre) if centre > 0 else None
    names = [c.name for c in scene.cameras]
    count = np.sum([seen[n] for n in names], axis=0).astype(np.int32)
    angle = np.zeros(flat.shape[0])
    for i, a in enumerate(names):
        for b_ in names[i + 1:]:
            both = seen[a].ravel() & seen[b_].ravel()
            cos = np.clip(np.sum(dirs[a] * dirs[b_], axis=1), -1.0, 1.0)
            angle = np.where(both, np.maximum(angle, np.degrees(np.arccos(cos))), angle)
    fractions = {k: float(np.mean(count >= k)) for k in (1, 2, 3)}
    return Coverage(seen, count, angle.reshape(shape).astype(np.float32), in_focus, fractions, slabs, blur,
                    blocked, through, float(blur_pixels))
