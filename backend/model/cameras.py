"""Cameras as compositions of transport steps (paper §II-F, eq. 14, 15, 18).

A camera is built into a *plan*: the list of 1-D transports (per slice, per
lenslet, per axis) with the aperture weights and masks, all in the camera
frame (docs/model.md, "Conventions").  The plan is pure geometry.  Each camera kind
names the linear stages its model is the composition of (``Camera.stages``);
``backends/reference.py`` makes them in float64 numpy, ``backends/opencl_stages.py``
on an OpenCL device and ``backends/assembled/matrices.py`` as sparse matrices.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np

from .lightfield import AngularGrid, Grid1D, basis_volume
from .occluders import CodedMask, Occluder
from .optics import RayMap, compose, disk_rect_areas, propagation, thin_lens
from .rotation import Grid3
from .transport import Transport1D, transport_parameters


@dataclass(frozen=True)
class ModelSettings:
    angular_basis: str = "pillbox"
    angular_samples: tuple[int, int] = (8, 8)
    array_pitch: float | None = None  # microlens-array plane grid; None: the detector pitch
    occluder_pitch: float | None = None  # occluders' plane grid; None: from the detector (occluder_plane_axes)
    rotation_oversample: int = 2      # camera-frame voxels per world voxel edge (rotated cameras)


@dataclass(frozen=True)
class MicrolensArray:
    distance_from_lens: float
    distance_to_detector: float
    radius: float
    focal_lengths: tuple[float, ...]
    pattern: str = "hex"
    pitch: float | None = None
    #: in-plane turn of the lattice, degrees counter-clockwise from +s toward +t (docs/model.md,
    #: "Microlens arrays"): a real array is glued on at a fraction of a degree
    rotation: float = 0.0
    #: (s, t) mm of lenslet (0, 0) from the detector's centre
    offset: tuple[float, float] = (0.0, 0.0)

    @property
    def lattice_pitch(self) -> float:
        return self.pitch if self.pitch is not None else 2.0 * self.radius

    def lenslets(self, half_extent_s: float, half_extent_t: float, origin: tuple[float, float] = (0.0, 0.0)):
        """(centre_s, centre_t, focal_length) of the lenslets centred within the half extents
        of ``origin`` (the detector's centre, which the array's ``offset`` is measured from).

        Lenslet (a, b) sits at ``origin + offset + R(rotation) · nominal(a, b)``; only the
        centres move (the lenslets stay round), and the focal-length type stays the lattice
        index's.  Enumerated by rows ``b``, then ``a``, both increasing."""
        p = self.lattice_pitch
        n = len(self.focal_lengths)
        hex_ = self.pattern == "hex"
        th = np.radians(self.rotation)
        c, sn = float(np.cos(th)), float(np.sin(th))
        os_, ot = float(origin[0]) + float(self.offset[0]), float(origin[1]) + float(self.offset[1])
        # the search rectangle's corners in the unrotated lattice frame bound the indices
        xs = np.array([-half_extent_s, half_extent_s, -half_extent_s, half_extent_s]) + (origin[0] - os_)
        ys = np.array([-half_extent_t, -half_extent_t, half_extent_t, half_extent_t]) + (origin[1] - ot)
        u, v = c * xs + sn * ys, -sn * xs + c * ys
        row = p * np.sqrt(3) / 2 if hex_ else p
        b0, b1 = int(np.floor(v.min() / row)) - 1, int(np.ceil(v.max() / row)) + 1
        slant = max(abs(b0), abs(b1)) / 2 if hex_ else 0
        a0, a1 = int(np.floor(u.min() / p - slant)) - 1, int(np.ceil(u.max() / p + slant)) + 1
        b, a = (g.ravel() for g in np.meshgrid(np.arange(b0, b1 + 1), np.arange(a0, a1 + 1), indexing="ij"))
        if hex_:
            xs_, ys_ = p * (a + b / 2), p * b * np.sqrt(3) / 2
        else:
            xs_, ys_ = p * a, p * b
        cs, ct = os_ + (c * xs_ - sn * ys_), ot + (sn * xs_ + c * ys_)
        keep = (np.abs(cs - origin[0]) <= half_extent_s) & (np.abs(ct - origin[1]) <= half_extent_t)
        kind = ((a - b) if hex_ else (a + b)) % n
        return [(float(x), float(y), self.focal_lengths[k]) for x, y, k in zip(cs[keep], ct[keep], kind[keep])]


@dataclass(frozen=True, kw_only=True)
class Camera:
    """What every camera kind has: a pose, a main lens and a detector.  A kind is a
    subclass (``CAMERA_KINDS``); its ``kind`` is the word scene files use.  Each kind
    builds its own plan (``build_plan``) and says which stages its model is made of
    (``stages``), so nothing outside the kind classes asks which kind a camera is."""
    kind: ClassVar[str]
    name: str
    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float]
    focal_length: float
    lens_radius: float
    pixels: tuple[int, int]         # (cols, rows) = (n_s, n_t)
    pitch: float
    model: ModelSettings = field(default_factory=ModelSettings)
    #: the detector's centre shifted in its own plane from the optical axis, (s, t) mm: the
    #: principal-point offset a calibration finds (docs/model.md "Images"); plenoptic: the main
    #: lens's axis off the sensor's centre (the microlens array moves with the sensor)
    detector_offset: tuple[float, float] = (0.0, 0.0)
    #: planes across the light path (``occluders.Occluder``); those at one distance share a plane
    occluders: tuple[Occluder, ...] = ()

    @property
    def plane_occluders(self) -> tuple[Occluder, ...]:
        """Every occluder in this camera's light path."""
        return tuple(self.occluders)

    @property
    def image_shape(self) -> tuple[int, int]:
        return (self.pixels[1], self.pixels[0])

    @property
    def lens_to_detector(self) -> float:
        raise NotImplementedError

    @property
    def image_plane_distance(self) -> float:
        """Distance behind the main lens of the plane the volume slices are transported to."""
        raise NotImplementedError

    @property
    def image_plane_half_size(self) -> tuple[float, float]:
        """Half extents (s, t) of the part of that plane whose light reaches the sensor,
        seen through the main-lens centre (the field stop of the chief rays)."""
        raise NotImplementedError

    @property
    def image_plane_center(self) -> tuple[float, float]:
        """(s, t) of the centre of that part of the plane (a shifted detector moves it)."""
        shrink = self.image_plane_distance / self.lens_to_detector
        return (float(self.detector_offset[0]) * shrink, float(self.detector_offset[1]) * shrink)

    @property
    def focus_distance(self) -> float:
        """Object distance in front of the lens imaged sharply onto the image plane (thin
        lens); infinity when the image plane is at or inside the focal length."""
        v, f = self.image_plane_distance, self.focal_length
        return f * v / (v - f) if v > f else float("inf")

    @property
    def detector_grids(self) -> tuple[Grid1D, Grid1D]:
        # the transports land on the shifted pixels; the image layout is unchanged
        ds, dt = self.detector_offset
        return Grid1D(self.pixels[0], self.pitch, float(ds)), Grid1D(self.pixels[1], self.pitch, float(dt))

    @property
    def angular_grid(self) -> AngularGrid:
        ns, nt = self.model.angular_samples
        return AngularGrid(self.lens_radius, (ns, nt), self.model.angular_basis)

    # -- the model of this kind ----------------------------------------------------
    def build_plan(self, grid: Grid3, lens_position: np.ndarray) -> CameraPlan:
        """The geometry of this camera's transports.  ``grid``: camera-frame volume grid
        centred on the volume; ``lens_position``: the lens centre in that frame."""
        raise NotImplementedError

    def stages(self, plan: CameraPlan, factory) -> list:
        """The linear stages from the camera-frame volume to the image, outermost first
        (``Composition`` order), made by ``factory`` (a back-end: ``reference.STAGES``, an
        ``opencl_stages.DeviceStages`` or ``assembled.matrices.STAGES``)."""
        raise NotImplementedError

    def _slice_plan(self, grid: Grid3, lens_position: np.ndarray, target: tuple[Grid1D, Grid1D],
                    maps=None) -> CameraPlan:
        """Transports of every volume slice to the image plane, sampled on ``target``
        (``maps(d)``: the ray maps of a slice ``d`` in front of the lens to another plane)."""
        maps = maps or (lambda d: _axis_maps(self, d, self.image_plane_distance))
        gs, gt, gz = grid
        vol_s = gs.shifted(-lens_position[0])
        vol_t = gt.shifted(-lens_position[1])
        distances = lens_position[2] - gz.centers
        # the camera-frame grid is padded around the volume (rotated cameras), so this
        # can fail even where the volume's own corners are in front of the lens
        if np.min(distances) - gz.pitch / 2 <= 0:
            raise GeometryError(f"camera {self.name!r}: the volume reaches behind the main lens "
                                f"(nearest slice {np.min(distances):.3g} mm in front); move the camera back")
        ang = self.angular_grid
        ws, wt = ang.cell_widths
        basis = self.model.angular_basis
        target_s, target_t = target
        slices = []
        for k, d in enumerate(distances):
            to_target, to_angular = maps(float(d))
            s = Transport1D.between(vol_s, target_s, to_target, to_angular, ang.s_grid.centers, ws, basis)
            t = Transport1D.between(vol_t, target_t, to_target, to_angular, ang.t_grid.centers, wt, basis)
            slices.append(SlicePlan(k, s, t))
        return CameraPlan(self, (vol_s, vol_t, gz), gz.pitch, ang.weights, slices)


@dataclass(frozen=True, kw_only=True)
class SingleLensCamera(Camera):
    """A main lens imaging onto the detector ``detector_distance`` behind it (eq. 14).

    Stages: slice transport to the detector (angular cells summed with the aperture
    weights), then the image layout.  With occluders (``occluders.Occluder``): slice
    transport to the first occluders' plane (one light field per angular cell), each plane's
    transmission and transport to the next plane and at last to the detector, then the image
    layout (``occluder_planes.occluded_plan``)."""
    kind: ClassVar[str] = "single_lens"
    detector_distance: float

    @property
    def lens_to_detector(self) -> float:
        return self.detector_distance

    @property
    def image_plane_distance(self) -> float:
        return self.detector_distance

    @property
    def image_plane_half_size(self) -> tuple[float, float]:
        return (self.pixels[0] * self.pitch / 2, self.pixels[1] * self.pitch / 2)

    def build_plan(self, grid: Grid3, lens_position: np.ndarray) -> CameraPlan:
        if self.plane_occluders:
            from .occluder_planes import occluded_plan
            return occluded_plan(self, grid, lens_position)
        return self._slice_plan(grid, lens_position, self.detector_grids)

    def stages(self, plan: CameraPlan, factory) -> list:
        if plan.planes:                 # several occluders' planes, the last in tiles
            return [factory.image_layout(plan)] + factory.through_planes(plan)
        if plan.lenslets:               # the occluders' plane in tiles: the lenslet stage's structure
            return [factory.image_layout(plan)] + factory.through_lenslets(plan)
        return [factory.image_layout(plan), factory.slices_to_image(plan)]


@dataclass(frozen=True, kw_only=True)
class CodedMaskCamera(SingleLensCamera):
    """A single-lens camera with a coded mask a short distance in front of its sensor
    (``occluders.CodedMask``); the mask moves with the sensor (``detector_offset``)."""
    kind: ClassVar[str] = "coded_mask"
    coded_mask: CodedMask

    @property
    def plane_occluders(self) -> tuple[Occluder, ...]:
        sensor = (self.pixels[0] * self.pitch, self.pixels[1] * self.pitch)
        mask = self.coded_mask.occluder(self.detector_distance, sensor)
        ds, dt = self.detector_offset
        return tuple(self.occluders) + (replace(mask, center=(float(ds), float(dt))),)


@dataclass(frozen=True, kw_only=True)
class PlenopticCamera(Camera):
    """A main lens, a microlens array and the detector behind it (plenoptic 2.0, eq. 15, 18).

    Stages: slice transport to the microlens-array plane (one light field per angular
    cell), the lenslet stage (array plane → detector), then the image layout.  With
    occluders (in front of the main lens or between it and the array): slice transport to
    the first occluders' plane, each plane's transmission and transport to the next plane and
    at last to the array plane (``PlaneTransfer``), then the lenslet stage."""
    kind: ClassVar[str] = "plenoptic"
    microlens_array: MicrolensArray

    @property
    def lens_to_detector(self) -> float:
        m = self.microlens_array
        return m.distance_from_lens + m.distance_to_detector

    @property
    def image_plane_distance(self) -> float:
        return self.microlens_array.distance_from_lens

    @property
    def image_plane_half_size(self) -> tuple[float, float]:
        # the chief ray through the lens centre that ends on the sensor's edge crosses the array here
        shrink = self.image_plane_distance / self.lens_to_detector
        return (self.pixels[0] * self.pitch / 2 * shrink, self.pixels[1] * self.pitch / 2 * shrink)

    def build_plan(self, grid: Grid3, lens_position: np.ndarray) -> CameraPlan:
        reaching = _reaching_lenslets(self)
        array_s, array_t = _array_grids(self, reaching)
        ws, wt = self.angular_grid.cell_widths
        b_a = -self.microlens_array.distance_from_lens
        array_norm = 1.0 / (basis_volume(array_s.pitch, ws, b_a) * basis_volume(array_t.pitch, wt, b_a))
        if self.plane_occluders:
            from .occluder_planes import occluders_plane_plan, plane_transfers
            plan = occluders_plane_plan(self, grid, lens_position)
            plan.planes = plane_transfers(self, plan.planes_grids, (array_s, array_t), array_norm)
        else:
            plan = self._slice_plan(grid, lens_position, (array_s, array_t))
            plan.array_norm = array_norm
        plan.array_grids = (array_s, array_t)
        plan.lenslets = _lenslet_plans(self, reaching, array_s, array_t, *self.detector_grids)
        return plan

    def stages(self, plan: CameraPlan, factory) -> list:
        if plan.planes:
            return [factory.image_layout(plan)] + factory.through_planes(plan)
        # [lenslets, slices_to_light_field], or one stage where a back-end bounds the light field's memory
        return [factory.image_layout(plan)] + factory.through_lenslets(plan)


class AngularCells:
    """Shapes, angular cells, their aperture weights and ordered subsets of ``camera`` on
    ``grid``: what the solver asks of a camera besides its products, shared by the built
    model (``SystemModel``) and the camera of an assembled matrix (``assembled.CameraCells``)."""
    camera: Camera
    grid: Any

    @property
    def cell_weights(self) -> np.ndarray:
        return self.camera.angular_grid.weights

    @property
    def volume_shape(self) -> tuple[int, int, int]:
        nx, ny, nz = (int(n) for n in self.grid.shape)
        return nx, ny, nz

    @property
    def image_shape(self) -> tuple[int, int]:
        return self.camera.image_shape

    @property
    def angular_shape(self) -> tuple[int, int]:
        """(n_ks, n_kt) angular cells; ``cells`` masks of this shape select ordered subsets."""
        nks, nkt = self.cell_weights.shape
        return nks, nkt

    def subset_weights(self, cells) -> np.ndarray:
        """Aperture weights restricted to a boolean mask of cells (None: all cells)."""
        if cells is None:
            return self.cell_weights
        cells = np.asarray(cells, dtype=bool)
        if cells.shape != self.angular_shape:
            raise ValueError(f"cells mask has shape {cells.shape}, expected {self.angular_shape}")
        return self.cell_weights * cells

    def subsets(self, n: int) -> list[np.ndarray]:
        """``n`` disjoint masks covering every cell once, each spread over the whole aperture
        (``lightfield.spread_subsets``: cell (i, j) in subset (q·i + j) mod n)."""
        from .lightfield import spread_subsets
        return spread_subsets(self.cell_weights, n)


class StageFactory:
    """What ``Camera.stages`` builds its stages with; each back-end names its stage classes
    (``resampling``, ``slices_to_image``, ``slices_to_light_field``, ``lenslets``,
    ``plane_transfer``, ``image_layout``).  ``through_lenslets``: camera-frame volume → detector through the
    microlens array, ``[lenslets, slices_to_light_field]`` (outermost first); a back-end that
    bounds the light field's memory overrides it with one stage."""
    lenslets: Callable[[CameraPlan], Any]
    slices_to_light_field: Callable[[CameraPlan], Any]
    plane_transfer: Callable[[CameraPlan, int], Any]

    def through_lenslets(self, plan: CameraPlan) -> list:
        return [self.lenslets(plan), self.slices_to_light_field(plan)]

    def through_planes(self, plan: CameraPlan) -> list:
        """Camera-frame volume → detector through the occluders' planes (``plan.planes``, each
        carried to the next one) and the lenslet stage, outermost first."""
        transfers = [self.plane_transfer(plan, i) for i in reversed(range(len(plan.planes)))]
        return [self.lenslets(plan)] + transfers + [self.slices_to_light_field(plan)]


CAMERA_KINDS: dict[str, type[Camera]] = {c.kind: c for c in (SingleLensCamera, PlenopticCamera, CodedMaskCamera)}


# --------------------------------------------------------------------------
# Plans

@dataclass
class SlicePlan:
    """Transport of one camera-frame volume slice (index ``k`` along the camera axis)."""
    index: int
    s: Transport1D
    t: Transport1D


@dataclass
class LensletPlan:
    center: tuple[float, float]
    focal_length: float
    src_s: slice                    # patch of the array-plane grid
    src_t: slice
    dst_s: slice                    # patch of the detector grid
    dst_t: slice
    mask: np.ndarray                # (n_src_s, n_src_t) open fraction of each array pixel
    s: Transport1D
    t: Transport1D


@dataclass
class PlaneTransfer:
    """The light field on one occluders' plane → the light field on the next plane (another
    occluders' plane, or the microlens array's), per angular cell: the plane's transmission,
    then each cell's transport along s and t (one offset per cell), times ``norm`` (1 / V of
    the next plane's basis)."""
    mask: np.ndarray                # (n_s, n_t) transmission of the plane's pixels
    s: Transport1D
    t: Transport1D
    norm: float


@dataclass
class CameraPlan:
    camera: Camera
    volume_grid: Grid3              # camera-frame volume grid (lens-axis coordinates)
    slice_thickness: float
    weights: np.ndarray             # (n_ks, n_kt) aperture weights
    slices: list[SlicePlan]         # to the detector (single lens), the array plane or the first occluders' plane
    array_grids: tuple[Grid1D, Grid1D] | None = None
    array_norm: float = 1.0         # 1 / V of the plane the slices are carried to
    lenslets: list[LensletPlan] = field(default_factory=list)
    planes: list[PlaneTransfer] = field(default_factory=list)      # occluders' planes → the next, in light order
    planes_grids: list[tuple[Grid1D, Grid1D]] = field(default_factory=list)   # each occluders' plane's, in light order

    @property
    def volume_shape(self) -> tuple[int, int, int]:
        """Camera-frame volume (s, t, z)."""
        gs, gt, gz = self.volume_grid
        return (gs.n, gt.n, gz.n)

    @property
    def image_plane_shape(self) -> tuple[int, int]:
        """(n_s, n_t) of the grid the slices are transported to."""
        return (self.slices[0].s.dst.n, self.slices[0].t.dst.n)

    @property
    def detector_shape(self) -> tuple[int, int]:
        """Internal detector array (n_s, n_t) = (cols, rows)."""
        ns, nt = self.camera.pixels
        return (int(ns), int(nt))

    @property
    def light_field_shape(self) -> tuple[int, int, int, int]:
        """(n_ks, n_kt, n_s, n_t): one array per angular cell on the plane the slices are
        carried to."""
        nks, nkt = self.weights.shape
        return (nks, nkt) + self.image_plane_shape

    def transfer_shapes(self, i: int) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
        """The light-field shapes (n_ks, n_kt, n_s, n_t) ``planes[i]`` carries from and to:
        the ``i``-th occluders' plane's, and the next one's (the last: the lenslet stage's)."""
        nks, nkt = self.weights.shape
        shapes = [(nks, nkt, gs.n, gt.n) for gs, gt in self.planes_grids[i:i + 2]]
        return shapes[0], (shapes[1] if i + 1 < len(self.planes) else self.array_light_field_shape)

    @property
    def array_light_field_shape(self) -> tuple[int, int, int, int]:
        """(n_ks, n_kt, n_s, n_t) of the light field the lenslet stage takes."""
        if self.array_grids is None:
            return self.light_field_shape
        nks, nkt = self.weights.shape
        return (nks, nkt, self.array_grids[0].n, self.array_grids[1].n)


def with_aperture_weights(stages, weights):
    """A composition of camera stages with the stage that weights the angular cells (the
    slice transport: it has ``with_weights``) restricted to ``weights``, e.g. zero outside
    a subset of cells; the other stages are shared."""
    return stages.map(lambda op: op.with_weights(weights) if hasattr(op, "with_weights") else op)


class GeometryError(ValueError):
    """A camera/volume arrangement the model cannot represent (named in the message)."""


def _axis_maps(camera: Camera, distance: float, to: float) -> tuple[RayMap, RayMap]:
    """Ray maps from a plane ``distance`` in front of the main lens to the plane ``to``
    behind it, and to the angular (main-lens) plane."""
    to_angular = propagation(distance)
    to_target = compose(to_angular, thin_lens(camera.focal_length), propagation(to))
    return to_target, to_angular


def _lenslet_maps(camera: PlenopticCamera, c, f):
    """(to_target, to_angular) ray maps of lenslets centred at ``c`` (an array: one axis of
    many lenslets at once) with focal lengths ``f``."""
    mla = camera.microlens_array
    f = np.asarray(f, dtype=float)
    lens = RayMap(D=-1.0 / f, F=np.asarray(c, dtype=float) / f)      # thin_lens(f, c), elementwise
    return propagation(mla.distance_to_detector), compose(propagation(mla.distance_from_lens), lens).inverse()


def _lenslet_parameters(camera: PlenopticCamera, cs, ct, f):
    """Per axis (s, t): (alpha, offsets (L, cells), width, height, scale) of every lenslet's
    transport (``Transport1D.between`` for arrays of lenslets)."""
    ang = camera.angular_grid
    ws, wt = ang.cell_widths
    out = []
    for c, cells, width in ((cs, ang.s_grid, ws), (ct, ang.t_grid, wt)):
        to_target, to_angular = _lenslet_maps(camera, c, f)
        out.append(transport_parameters(to_target, to_angular, cells.centers, width,
                                        camera.model.angular_basis, camera.pitch))
    return out


def _lenslet_footprints(camera: PlenopticCamera, cs, ct, f):
    """Detector interval per axis reached through each lenslet, over the whole aperture:
    ((s0, s1), (t0, t1)), arrays over the lenslets (``Transport1D.target_range`` of a
    one-pixel source as wide as the lenslet)."""
    r = camera.microlens_array.radius
    out = []
    for c, (alpha, offsets, width, _, _) in zip((cs, ct), _lenslet_parameters(camera, cs, ct, f)):
        a, b = alpha * (c - r), alpha * (c + r)
        out.append((np.minimum(a, b) + offsets.min(axis=-1) - 0.5 * width,
                    np.maximum(a, b) + offsets.max(axis=-1) + 0.5 * width))
    return out


def _array_grids(camera: PlenopticCamera, lenslets) -> tuple[Grid1D, Grid1D]:
    """Array-plane grid over every lenslet whose light can reach the sensor (not only the
    sensor's own area)."""
    pitch = camera.model.array_pitch or camera.pitch
    r = camera.microlens_array.radius
    if not lenslets:
        raise GeometryError(f"camera {camera.name!r}: no microlens sends light onto the detector")
    cs = np.array([l[0] for l in lenslets])
    ct = np.array([l[1] for l in lenslets])
    # a few pixels of margin so every padded lenslet patch lies inside the grid
    m = r + 4 * pitch
    return (Grid1D.covering(cs.min() - m, cs.max() + m, pitch, anchor=-pitch / 2),
            Grid1D.covering(ct.min() - m, ct.max() + m, pitch, anchor=-pitch / 2))


def _reaching_lenslets(camera: PlenopticCamera):
    det_s, det_t = camera.detector_grids
    mla = camera.microlens_array
    # lenslets map roughly 1:1 onto the detector (magnified (D_μm + D_μd)/D_μm about the optical
    # axis, so a shifted detector sees lenslets shifted by its offset times D_μd/(D_μm + D_μd)
    # less); search a generous margin around it
    margin = 4 * mla.lattice_pitch + mla.radius
    slip = mla.distance_to_detector / camera.lens_to_detector
    cand = mla.lenslets(det_s.n * det_s.pitch / 2.0 + margin + abs(det_s.center) * slip,
                        det_t.n * det_t.pitch / 2.0 + margin + abs(det_t.center) * slip,
                        origin=(det_s.center, det_t.center))
    if not cand:
        return []
    cs, ct, f = (np.array(v, dtype=float) for v in zip(*cand))
    (s0, s1), (t0, t1) = _lenslet_footprints(camera, cs, ct, f)
    keep = (s1 > det_s.lo) & (s0 < det_s.hi) & (t1 > det_t.lo) & (t0 < det_t.hi)
    return [l for l, k in zip(cand, keep) if k]


def _sub_grid(grid: Grid1D, sl: slice) -> Grid1D:
    n = sl.stop - sl.start
    return Grid1D(n, grid.pitch, grid.first + (sl.start + (n - 1) / 2) * grid.pitch)


def _index_ranges(grid: Grid1D, lo, hi):
    """The cells of ``grid`` that [lo, hi] overlaps, elementwise: (start, stop) arrays."""
    a = np.floor((lo - grid.lo) / grid.pitch).astype(np.int64)
    b = np.ceil((hi - grid.lo) / grid.pitch).astype(np.int64)
    return np.maximum(a, 0), np.minimum(b, grid.n)


def _lenslet_plans(camera, lenslets, arr_s, arr_t, det_s, det_t) -> list[LensletPlan]:
    """Every lenslet's patches, mask and transports, computed for all lenslets at once (the
    same arithmetic as one lenslet at a time, elementwise)."""
    if not lenslets:
        return []
    r = camera.microlens_array.radius
    cs, ct, f = (np.array(v, dtype=float) for v in zip(*lenslets))
    src = [_index_ranges(g, c - r, c + r) for g, c in ((arr_s, cs), (arr_t, ct))]
    (s0, s1), (t0, t1) = _lenslet_footprints(camera, cs, ct, f)
    dst = [_index_ranges(det_s, s0, s1), _index_ranges(det_t, t0, t1)]
    masks = _lenslet_masks(arr_s, arr_t, src, cs, ct, r)
    (as_, os_, ws_, hs_, ss_), (at_, ot_, wt_, ht_, st_) = _lenslet_parameters(camera, cs, ct, f)
    plans = []
    for m in range(len(lenslets)):
        sls, slt = slice(int(src[0][0][m]), int(src[0][1][m])), slice(int(src[1][0][m]), int(src[1][1][m]))
        dls, dlt = slice(int(dst[0][0][m]), int(dst[0][1][m])), slice(int(dst[1][0][m]), int(dst[1][1][m]))
        if dls.stop <= dls.start or dlt.stop <= dlt.start:
            continue
        gs, gt = _sub_grid(arr_s, sls), _sub_grid(arr_t, slt)
        ts = Transport1D(gs, _sub_grid(det_s, dls), float(as_[m]), os_[m], float(ws_[m]), float(hs_[m]),
                         float(ss_[m]))
        tt = Transport1D(gt, _sub_grid(det_t, dlt), float(at_[m]), ot_[m], float(wt_[m]), float(ht_[m]),
                         float(st_[m]))
        mask = masks[m, :sls.stop - sls.start, :slt.stop - slt.start]
        plans.append(LensletPlan((float(cs[m]), float(ct[m])), float(f[m]), sls, slt, dls, dlt, mask, ts, tt))
    return plans


def _lenslet_masks(arr_s: Grid1D, arr_t: Grid1D, src, cs, ct, r) -> np.ndarray:
    """(L, p_s, p_t) open fraction of each pixel of each lenslet's source patch (padded with
    zeros): ``disk_coverage`` of every lenslet at once."""
    (a0, a1), (b0, b1) = src
    ps, pt = int((a1 - a0).max()), int((b1 - b0).max())
    i = a0[:, None] + np.arange(ps)[None, :]
    j = b0[:, None] + np.arange(pt)[None, :]
    # the centres of each sub-grid, as _sub_grid(...).centers computes them
    ns, nt = (a1 - a0), (b1 - b0)
    cen_s = arr_s.first + (a0 + (ns - 1) / 2) * arr_s.pitch
    cen_t = arr_t.first + (b0 + (nt - 1) / 2) * arr_t.pitch
    gs = cen_s[:, None] + (np.arange(ps)[None, :] - (ns[:, None] - 1) / 2.0) * arr_s.pitch
    gt = cen_t[:, None] + (np.arange(pt)[None, :] - (nt[:, None] - 1) / 2.0) * arr_t.pitch
    hs, ht = arr_s.pitch / 2, arr_t.pitch / 2
    s = (gs - cs[:, None])[:, :, None]
    t = (gt - ct[:, None])[:, None, :]
    near = np.hypot(np.maximum(np.abs(s) - hs, 0), np.maximum(np.abs(t) - ht, 0))
    far = np.hypot(np.abs(s) + hs, np.abs(t) + ht)
    out = np.where(far <= r, 1.0, 0.0)
    rim = (near < r) & (far > r)
    m, a, b = np.nonzero(rim)
    area = disk_rect_areas(s[m, a, 0] - hs, s[m, a, 0] + hs, t[m, 0, b] - ht, t[m, 0, b] + ht, r)
    out[m, a, b] = area / (4 * hs * ht)
    inside = (i < a1[:, None])[:, :, None] & (j < b1[:, None])[:, None, :]
    return np.where(inside, out, 0.0)
