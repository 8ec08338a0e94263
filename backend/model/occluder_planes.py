"""Occluders in a camera's plan (paper §II-D, eq. 11): planes across the light path, each
carrying the light field of every angular cell on to the next plane (``PlaneTransfer``),
the last one of a single-lens camera cut in tiles that each act as one "lenslet" whose
optics are the rest of the camera, so that every back-end's lenslet stage applies it; a
plenoptic camera's last plane is carried to its microlens array."""
from __future__ import annotations

import numpy as np

from .cameras import (
    Camera,
    CameraPlan,
    CodedMaskCamera,
    GeometryError,
    LensletPlan,
    PlaneTransfer,
    PlenopticCamera,
    SingleLensCamera,
    _array_grids,
    _axis_maps,
    _index_ranges,
    _reaching_lenslets,
    _sub_grid,
)
from .errors import SceneError
from .lightfield import Grid1D, basis_volume
from .occluders import plane_transmission
from .optics import RayMap, compose, propagation, thin_lens
from .rotation import Grid3
from .transport import Transport1D, transport_parameters

#: light-field pixels per axis of one tile of an occluder's plane
OCCLUDER_TILE = 16


def occluder_distances(camera: Camera) -> list[float]:
    """The distances of ``camera``'s occluders' planes, in the order light crosses them (from
    the scene side toward the sensor)."""
    return sorted({float(o.distance) for o in camera.plane_occluders}, reverse=True)


def occluder_plane_problem(camera: Camera) -> str | None:
    """What makes ``camera``'s occluders unusable (None: nothing): a plane at the main lens,
    or at or behind the detector (a plenoptic camera: the microlens array)."""
    if not camera.plane_occluders:
        return None
    D = camera.image_plane_distance
    if isinstance(camera, CodedMaskCamera) and camera.coded_mask.distance_to_detector >= D:
        return (f"coded_mask.distance_to_detector = {camera.coded_mask.distance_to_detector:g}: expected less than "
                f"detector.distance = {D:g} (the mask sits between the lens and the sensor)")
    for plane in occluder_distances(camera):
        if plane == 0:
            return ("an occluder at the main lens (distance 0): the aperture there is lens.radius; give a distance "
                    "> 0 (in front of the lens) or < 0 (inside the camera)")
        if plane <= -D:
            behind = "the microlens array" if isinstance(camera, PlenopticCamera) else "the detector"
            return (f"an occluder {-plane:g} mm behind the main lens is at or behind {behind} ({D:g} mm behind "
                    f"it); give a distance between {-D:g} and 0 for one inside the camera")
    return None


def _transfer_maps(camera: Camera, z1: float, z2: float) -> tuple[RayMap, RayMap]:
    """(to_target, to_angular) ray maps from the plane at signed distance ``z1`` from the main
    lens (+ in front, − inside) to the plane at ``z2`` (nearer the sensor) and to the lens."""
    if z1 > 0 > z2:
        return compose(propagation(z1), thin_lens(camera.focal_length), propagation(-z2)), propagation(z1)
    return propagation(z1 - z2), propagation(z1)


def slice_maps(camera: Camera, plane: float):
    """``maps(d)``: the ray maps of a slice ``d`` in front of the lens to the plane at signed
    distance ``plane`` and to the lens."""
    if plane > 0:
        return lambda d: (propagation(d - plane), propagation(d))
    return lambda d: _axis_maps(camera, d, -plane)


def _whole_tiles(n: float) -> int:
    return -(-int(np.ceil(n)) // OCCLUDER_TILE) * OCCLUDER_TILE


def _occluder_targets(camera: Camera) -> tuple[Grid1D, Grid1D]:
    """The grids the occluders' planes are carried to at last: the detector's, or a
    plenoptic camera's array plane."""
    if isinstance(camera, PlenopticCamera):
        return _array_grids(camera, _reaching_lenslets(camera))
    return camera.detector_grids


def occluder_plane_axes(camera: Camera, plane: float | None = None):
    """Per axis (s, t) of the occluders' plane at ``plane`` (None: the first light crosses):
    the interval whose light reaches the detector (or the microlens array) through some
    angular cell, the plane's grid pitch, and the transport parameters
    (``transport_parameters``) from the plane to there."""
    plane = occluder_distances(camera)[0] if plane is None else plane
    to_det, to_ang = _transfer_maps(camera, plane, -camera.image_plane_distance)
    ang, basis = camera.angular_grid, camera.model.angular_basis
    out = []
    for det, cells, width in zip(_occluder_targets(camera), (ang.s_grid, ang.t_grid), ang.cell_widths):
        params = transport_parameters(to_det, to_ang, cells.centers, width, basis, det.pitch)
        alpha, offsets, w = float(params[0]), params[1], float(params[2])
        ends = np.array([det.lo - offsets.max() - w / 2, det.hi - offsets.min() + w / 2]) / alpha
        # a plane pixel seen on the detector: half a detector pixel, or a quarter of a cell's
        # own blur there where that is wider (a plane far from focus: finer only adds pixels)
        pitch = camera.model.occluder_pitch or max(det.pitch / 2, w / 4) / abs(alpha)
        out.append(((float(ends.min()), float(ends.max())), pitch, params))
    return out


def occluder_plane_grids(camera: Camera, plane: float | None = None) -> tuple[Grid1D, Grid1D]:
    """An upper bound of an occluders' plane's grids (whole tiles; None: the first plane),
    from the camera alone (the volume's light may reach less of the plane)."""
    g_s, g_t = (Grid1D(_whole_tiles((hi - lo) / pitch + 4), pitch, 0.5 * (lo + hi))
                for (lo, hi), pitch, _ in occluder_plane_axes(camera, plane))
    return g_s, g_t


def _plane_norm(camera: Camera, plane: float, grids) -> float:
    """1 / V of the basis of a light field on the plane at ``plane`` on ``grids``."""
    (ws, wt), b = camera.angular_grid.cell_widths, propagation(plane).B
    return 1.0 / (basis_volume(grids[0].pitch, ws, b) * basis_volume(grids[1].pitch, wt, b))


def occluders_plane_plan(camera: Camera, grid: Grid3, lens_position: np.ndarray) -> CameraPlan:
    """Every slice transported to the first occluders' plane light crosses (``plan.slices``;
    ``plan.array_norm``: that light field's normalization), each plane's grid on the part of
    it that the volume's light reaches and that reaches the camera's image plane
    (``plan.planes_grids``, in light order); ``plan.array_grids``: the last plane's grids."""
    problem = occluder_plane_problem(camera)
    if problem:
        raise GeometryError(f"camera {camera.name!r}: {problem}")
    planes = occluder_distances(camera)
    gz = grid[2]
    nearest = float(np.min(lens_position[2] - gz.centers)) - gz.pitch / 2
    if planes[0] > 0 and nearest <= planes[0]:
        raise GeometryError(f"camera {camera.name!r}: an occluder {planes[0]:g} mm in front of the lens is inside "
                            f"the volume (which reaches {nearest:.4g} mm from the lens); place it between the volume "
                            "and the lens")
    ang, basis = camera.angular_grid, camera.model.angular_basis
    vol = (grid[0].shifted(-lens_position[0]), grid[1].shifted(-lens_position[1]))
    distances = lens_position[2] - gz.centers
    plan_grids: list[tuple[Grid1D, Grid1D]] = []
    for plane in planes:
        to_plane_of, grids = slice_maps(camera, plane), []
        for axis, ((lo, hi), pitch, _) in enumerate(occluder_plane_axes(camera, plane)):
            cells, width = (ang.s_grid, ang.t_grid)[axis], ang.cell_widths[axis]
            # the part of it that some slice's light reaches
            lit_lo, lit_hi = np.inf, -np.inf
            for d in distances:
                to_plane, to_lens = to_plane_of(float(d))
                a, o, sw, _, _ = transport_parameters(to_plane, to_lens, cells.centers, width, basis, 1.0)
                span = float(a) * np.array([vol[axis].lo, vol[axis].hi])
                lit_lo = min(lit_lo, span.min() + o.min() - sw / 2)
                lit_hi = max(lit_hi, span.max() + o.max() + sw / 2)
            lo, hi = max(lo, lit_lo), min(hi, lit_hi)
            if not lo < hi:
                raise GeometryError(f"camera {camera.name!r}: no light from the volume reaches the detector "
                                    f"through the occluders' plane at {plane:g} mm")
            grids.append(Grid1D(_whole_tiles((hi - lo) / pitch + 4), pitch, 0.5 * (lo + hi)))
        plan_grids.append((grids[0], grids[1]))
    plan = camera._slice_plan(grid, lens_position, plan_grids[0], slice_maps(camera, planes[0]))
    plan.planes_grids = plan_grids
    plan.array_grids = plan_grids[-1]
    plan.array_norm = _plane_norm(camera, planes[0], plan_grids[0])
    return plan


def _plane_mask(camera: Camera, plane: float, grids) -> np.ndarray:
    """The transmission of the occluders at ``plane`` on ``grids`` (their product)."""
    try:
        mask = plane_transmission([o for o in camera.plane_occluders if float(o.distance) == plane], *grids)
    except SceneError as e:                   # a mask image that cannot be used
        raise SceneError(f"camera {camera.name!r}: {e}") from None
    if not np.any(mask > 0):
        raise GeometryError(f"camera {camera.name!r}: its occluders block every ray that reaches the detector")
    return mask


def plane_transfers(camera: Camera, planes_grids, last=None, last_norm: float = 1.0) -> list[PlaneTransfer]:
    """Each occluders' plane's light field → the next plane's (``planes_grids``, in light
    order), and the last plane's → ``last`` (a plenoptic camera's array-plane grids, whose
    light field's normalization is ``last_norm``; None: the last plane is the lenslet
    stage's own, as a single-lens camera's tiles)."""
    planes = occluder_distances(camera)
    ang, basis = camera.angular_grid, camera.model.angular_basis
    targets = [(planes[i + 1], planes_grids[i + 1], _plane_norm(camera, planes[i + 1], planes_grids[i + 1]))
               for i in range(len(planes) - 1)]
    if last is not None:
        targets.append((-camera.image_plane_distance, last, last_norm))
    out = []
    for (z1, src), (z2, dst, norm) in zip(zip(planes, planes_grids), targets):
        to_target, to_ang = _transfer_maps(camera, z1, z2)
        axes = [_transport(g_src, g_dst, transport_parameters(to_target, to_ang, cells.centers, width, basis,
                                                               g_dst.pitch))
                for g_src, g_dst, cells, width in zip(src, dst, (ang.s_grid, ang.t_grid), ang.cell_widths)]
        out.append(PlaneTransfer(_plane_mask(camera, z1, src), axes[0], axes[1], norm))
    return out


def _transport(src: Grid1D, dst: Grid1D, params) -> Transport1D:
    """The transport between two grids with ``transport_parameters``' (alpha, offsets, width,
    height, scale)."""
    alpha, offsets, width, height, scale = params
    return Transport1D(src, dst, float(alpha), offsets, float(width), float(height), float(scale))


def occluded_plan(camera: SingleLensCamera, grid: Grid3, lens_position: np.ndarray) -> CameraPlan:
    """The plan of a single-lens camera with occluders: every slice transported to the first
    occluders' plane (``occluders_plane_plan``), carried to each next plane
    (``plan.planes``), and the last plane cut in ``OCCLUDER_TILE``² tiles
    (``plan.lenslets``), each masked by that plane's transmission and transported to the
    detector through the rest of the camera.  Tiles that pass no light are left out."""
    plan = occluders_plane_plan(camera, grid, lens_position)
    plan.planes = plane_transfers(camera, plan.planes_grids)
    plane, grids = occluder_distances(camera)[-1], plan.planes_grids[-1]
    to_detector = [params for _, _, params in occluder_plane_axes(camera, plane)]
    # no lenslet: a tile's "focal length" is the main lens's in front of it, none behind it
    tiles = _occluder_tiles(_plane_mask(camera, plane, grids), grids, camera.detector_grids, to_detector,
                            camera.focal_length if plane > 0 else float("inf"))
    if not tiles:
        raise GeometryError(f"camera {camera.name!r}: its occluders block every ray that reaches the detector")
    plan.lenslets = tiles
    return plan


def _occluder_tiles(mask, plane_grids, det, to_detector, focal: float) -> list[LensletPlan]:
    """The ``OCCLUDER_TILE``² tiles of the occluders' plane (``plane_grids``) that pass light
    (``mask``: the plane's transmission) and reach the detector (``det``), each with its
    transports to the detector (``to_detector``: the plane's transport parameters per axis)."""
    gs, gt = plane_grids
    tiles = []
    for a0 in range(0, gs.n, OCCLUDER_TILE):
        for b0 in range(0, gt.n, OCCLUDER_TILE):
            src = (slice(a0, a0 + OCCLUDER_TILE), slice(b0, b0 + OCCLUDER_TILE))
            tile_mask = mask[src]
            if not np.any(tile_mask > 0):
                continue
            subs = (_sub_grid(gs, src[0]), _sub_grid(gt, src[1]))
            dst, transports = [], []
            for sub, grid, params in zip(subs, det, to_detector):
                t = _transport(sub, grid, params)
                a, b = _index_ranges(grid, *t.target_range())
                dst.append(slice(int(a), int(b)))
                transports.append(Transport1D(sub, _sub_grid(grid, dst[-1]), t.alpha, t.offsets, t.width,
                                              t.height, t.scale))
            if any(d.stop <= d.start for d in dst):           # its light misses the detector
                continue
            tiles.append(LensletPlan((subs[0].center, subs[1].center), focal, src[0], src[1], dst[0], dst[1],
                                     tile_mask, transports[0], transports[1]))
    return tiles
