"""What a camera's assembled matrix will take, from its geometry and counts, nothing built:
its non-zeros (``estimate_nnz``, within ten per cent), the host memory at the peak of its
assembly (``build_bytes``) and the work of one matrix-free product it competes with
(``product_work``)."""
from __future__ import annotations

import numpy as np

from .cache import fingerprint

#: depth layers of ``estimate_nnz``: a footprint changes slowly with depth (its defocus), so
#: each layer's voxels share the footprints of the layer's sample voxels
ESTIMATE_LAYERS = 8
#: sample voxels per layer, near the optical axis: their footprints differ by the voxel's place
#: against the lenslet lattice (plenoptic) or against the camera-frame voxels (rotated)
ESTIMATE_SAMPLES = 8
#: at most this many voxels are placed on the sensor one by one (more: every k-th per axis)
ESTIMATE_VOXELS = 1 << 18


def _open_range(centre, half, grid):
    """Indices of the cells of ``grid`` whose centre lies strictly within ``half`` of
    ``centre`` (elementwise): where a footprint entry is non-zero.  Unclamped."""
    lo = np.floor((centre - half - grid.first) / grid.pitch).astype(np.int64) + 1
    hi = np.ceil((centre + half - grid.first) / grid.pitch).astype(np.int64) - 1
    return lo, hi


def _paint(lo_s, hi_s, lo_t, hi_t):
    """The union of the index rectangles [lo_s, hi_s] × [lo_t, hi_t] (inclusive; empty ones
    skipped): (boolean window, its first s index, its first t index)."""
    keep = (hi_s >= lo_s) & (hi_t >= lo_t)
    lo_s, hi_s, lo_t, hi_t = lo_s[keep], hi_s[keep], lo_t[keep], hi_t[keep]
    if not lo_s.size:
        return np.zeros((1, 1), bool), 0, 0
    s0, t0 = int(lo_s.min()), int(lo_t.min())
    shape = (int(hi_s.max()) - s0 + 2, int(hi_t.max()) - t0 + 2)
    corners = [(lo_s, lo_t, 1), (hi_s + 1, lo_t, -1), (lo_s, hi_t + 1, -1), (hi_s + 1, hi_t + 1, 1)]
    flat = np.concatenate([(i - s0) * shape[1] + (j - t0) for i, j, _ in corners])
    sign = np.repeat([1, -1, -1, 1], lo_s.size)
    D = np.bincount(flat, sign, shape[0] * shape[1]).reshape(shape)
    return (D.cumsum(0).cumsum(1) > 0)[:-1, :-1], s0, t0


class _FootprintGeometry:
    """What ``estimate_nnz`` needs of a camera, without its plan: the camera-frame grid, the
    cells, the grid the slices land on and (plenoptic) the lenslets and their transports;
    ``footprint`` gives the exact non-zero pattern of one voxel's column by the rules the
    assembly's entries follow (an entry is non-zero where the footprint's trapezoid overlaps)."""

    def __init__(self, camera, grid, camera_frame: bool):
        from ...cameras import (
            PlenopticCamera,
            _array_grids,
            _lenslet_footprints,
            _lenslet_parameters,
            _reaching_lenslets,
        )
        from ...lightfield import Grid1D
        from ...rotation import Resampling, look_at_rotation
        self.camera, self.grid = camera, grid
        self.R = look_at_rotation(camera.position, camera.look_at, camera.up)
        self.rs = Resampling.build(self.R, grid.shape, grid.voxel_size, camera.model.rotation_oversample)
        self.lens = self.R.T @ (np.asarray(camera.position, float) - np.asarray(grid.center, float))
        self.camera_frame = camera_frame and not self.rs.is_permutation
        ang = camera.angular_grid
        self.cells = np.argwhere(ang.weights != 0)                         # (cells, 2): (a, b)
        self.cell_centres = (ang.s_grid.centers, ang.t_grid.centers)
        self.cell_widths = ang.cell_widths
        self.detector = camera.detector_grids
        self.plenoptic = isinstance(camera, PlenopticCamera)
        self.to_detector = 1.0
        if self.plenoptic:
            # the lattice and the array-plane grid a sensor's width beyond the sensor on every side:
            # a sample voxel's pattern is found whole and then clipped where other voxels lie
            reaching = _reaching_lenslets(camera)
            real = _array_grids(camera, reaching)
            det_s, det_t = self.detector
            lenslets = camera.microlens_array.lenslets(1.5 * det_s.n * det_s.pitch, 1.5 * det_t.n * det_t.pitch,
                                                        origin=(det_s.center, det_t.center)) or reaching
            self.target = tuple(Grid1D.covering(g.lo - g.n * g.pitch, g.hi + g.n * g.pitch, g.pitch,
                                                anchor=-g.pitch / 2) for g in real)
            self.cs, self.ct, self.f = (np.array(v, float) for v in zip(*lenslets))
            self.lens_params = _lenslet_parameters(camera, self.cs, self.ct, self.f)   # per axis
            (s0, s1), (t0, t1) = _lenslet_footprints(camera, self.cs, self.ct, self.f)
            self.lens_dst = [(np.floor((a - g.lo) / g.pitch), np.ceil((b - g.lo) / g.pitch) - 1)
                             for (a, b), g in zip(((s0, s1), (t0, t1)), self.detector)]
            self.to_detector = camera.lens_to_detector / camera.image_plane_distance
        else:
            self.target = self.detector
        # a single-lens camera's occluders: the slices land on their plane, which carries each
        # pixel on to the detector through the rest of the camera (occluder_planes.occluded_plan)
        self.occluded = not self.plenoptic and bool(camera.plane_occluders)
        if self.occluded:
            from ...occluder_planes import occluder_distances, occluder_plane_axes, slice_maps
            axes = occluder_plane_axes(camera)
            self.target = tuple(Grid1D.covering(lo, hi, pitch) for (lo, hi), pitch, _ in axes)
            self.plane_params = [(float(p[0]), np.asarray(p[1], float), float(p[2])) for _, _, p in axes]
            self.slice_maps = slice_maps(camera, occluder_distances(camera)[0])

    def slice_parameters(self, distance: float):
        """Per axis (α, offsets per cell, width) of the slice transport at ``distance``."""
        from ...cameras import _axis_maps
        from ...transport import transport_parameters
        if self.occluded:
            to_target, to_angular = self.slice_maps(float(distance))
        else:
            to_target, to_angular = _axis_maps(self.camera, float(distance), self.camera.image_plane_distance)
        out = []
        for axis in range(2):
            a, off, w, _, _ = transport_parameters(to_target, to_angular, self.cell_centres[axis],
                                                   self.cell_widths[axis], self.camera.model.angular_basis,
                                                   self.target[axis].pitch)
            out.append((float(a), np.asarray(off, float), float(w)))
        return out

    def support(self, q: np.ndarray):
        """The camera-frame voxels (lens-axis s, t, distance in front of the lens, and their
        pitches) that the world voxel centred at camera-frame ``q`` reaches: itself after a
        quarter turn, else its split voxels carried through the three shears (an output takes
        from every input whose sheared box it overlaps, as ``Shear.band``)."""
        from ...rotation import shear_factors
        rs = self.rs
        if rs.is_permutation or self.camera_frame:
            g = rs.out_grid
            pts = np.array([q])
        else:
            m = rs.oversample
            grid = rs.shears[0].in_grid
            # the split voxels of the world voxel, on the first shear's grid (the quarter-turned
            # frame, axes scaled by D: coordinates (M q) / D)
            at = (rs.M @ q) / shear_factors(rs.M)[0]
            idx = [np.flatnonzero(np.abs(g.centers - c) < 0.5 * g.pitch * m) for g, c in zip(grid, at)]
            cur = np.array(np.meshgrid(*idx, indexing="ij")).reshape(3, -1).T
            for sh in rs.shears:
                o1, o2 = sh.others
                src, dst = sh.in_grid[sh.axis], sh.out_grid[sh.axis]
                pit = [sh.in_grid[i].pitch for i in range(3)]
                sweep = float(np.hypot(sh.coeffs[0] * pit[o1], sh.coeffs[1] * pit[o2]))
                off = (sh.coeffs[0] * sh.in_grid[o1].centers[cur[:, o1]]
                       + sh.coeffs[1] * sh.in_grid[o2].centers[cur[:, o2]])
                lo, hi = _open_range(src.centers[cur[:, sh.axis]] - off, 0.5 * (dst.pitch + sweep + src.pitch), dst)
                lo, hi = np.maximum(lo, 0), np.minimum(hi, dst.n - 1)
                n = np.maximum(hi - lo + 1, 0)
                rows = np.repeat(cur, n, axis=0)
                rows[:, sh.axis] = np.repeat(lo, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
                cur = np.unique(rows, axis=0)
            g = rs.out_grid
            pts = np.stack([g[i].centers[cur[:, i]] for i in range(3)], axis=1)
        return (pts[:, 0] - self.lens[0], pts[:, 1] - self.lens[1], self.lens[2] - pts[:, 2],
                (g[0].pitch, g[1].pitch))

    def footprint(self, q: np.ndarray):
        """The detector pixels of the column of the voxel at camera-frame ``q``, unclipped by
        the sensor: (boolean window, first s index, first t index)."""
        s, t, z, pitches = self.support(q)
        parts = []                               # per depth: (cell, lo_s, hi_s, lo_t, hi_t) over cells × voxels
        for depth in np.unique(z):
            at = z == depth
            ranges = []
            for axis, (alpha, off, width), x, k in zip(range(2), self.slice_parameters(depth), (s[at], t[at]),
                                                     self.cells.T):
                half = 0.5 * (self.target[axis].pitch + width) + 0.5 * abs(alpha) * pitches[axis]
                ranges += list(_open_range(alpha * x[None, :] + off[k][:, None], half, self.target[axis]))
            cell = np.broadcast_to(np.arange(len(self.cells))[:, None], ranges[0].shape)
            parts.append([cell.ravel()] + [r.ravel() for r in ranges])
        cell, lo_s, hi_s, lo_t, hi_t = (np.concatenate(p) for p in zip(*parts))
        if self.occluded:
            return self._through_plane(cell, lo_s, hi_s, lo_t, hi_t)
        if not self.plenoptic:
            return _paint(lo_s, hi_s, lo_t, hi_t)
        return self._through_lenslets(cell, lo_s, hi_s, lo_t, hi_t)

    def _through_plane(self, cell, lo_s, hi_s, lo_t, hi_t):
        """The detector pixels that the occluders' plane pixels lit in each cell reach (the
        transmission taken as open everywhere: an upper bound where it blocks)."""
        out = []
        for axis, (lo, hi) in enumerate(((lo_s, hi_s), (lo_t, hi_t))):
            plane, det = self.target[axis], self.detector[axis]
            alpha, off, width = self.plane_params[axis]
            ends = alpha * (plane.first + np.stack([lo, hi]) * plane.pitch) + off[self.cells[cell, axis]]
            half = 0.5 * (det.pitch + width) + 0.5 * abs(alpha) * plane.pitch
            out += [_open_range(ends.min(axis=0), half, det)[0], _open_range(ends.max(axis=0), half, det)[1]]
        return _paint(*out)

    def _through_lenslets(self, cell, lo_s, hi_s, lo_t, hi_t):
        """The detector pixels that the array-plane pixels lit in each cell reach through every
        lenslet whose disk they overlap (its mask is non-zero there)."""
        gs, gt = self.target
        ns, nt = gs.n, gt.n
        lo_s, hi_s = np.maximum(lo_s, 0), np.minimum(hi_s, ns - 1)      # the array-plane grid's rows
        lo_t, hi_t = np.maximum(lo_t, 0), np.minimum(hi_t, nt - 1)
        base = int(lo_s.min())
        width = int(hi_s.max()) - base + 1
        # one window for all cells: each cell's rows stacked along s
        lit, s0, t0 = _paint(cell * width + lo_s - base, cell * width + hi_s - base, lo_t, hi_t)
        row, p_t = np.nonzero(lit)
        c_i, p_s, p_t = (row + s0) // width, (row + s0) % width + base, p_t + t0
        if not c_i.size:
            return lit[:0], 0, 0
        r = self.camera.microlens_array.radius
        # the lenslets whose mask opens each lit array pixel (its square comes within r of the centre)
        pix, where = np.unique(p_s * nt + p_t, return_inverse=True)
        us, ut = gs.first + (pix // nt) * gs.pitch, gt.first + (pix % nt) * gt.pitch
        near = np.flatnonzero((self.cs >= us.min() - r - gs.pitch) & (self.cs <= us.max() + r + gs.pitch) &
                              (self.ct >= ut.min() - r - gt.pitch) & (self.ct <= ut.max() + r + gt.pitch))
        ds = np.maximum(np.abs(us[:, None] - self.cs[near][None, :]) - 0.5 * gs.pitch, 0)
        dt = np.maximum(np.abs(ut[:, None] - self.ct[near][None, :]) - 0.5 * gt.pitch, 0)
        px, j = np.nonzero(np.hypot(ds, dt) < r)
        # join (cell, pixel) with (pixel, lenslet)
        order = np.argsort(where, kind="stable")
        start = np.searchsorted(where[order], np.arange(pix.size))
        count = np.bincount(where, minlength=pix.size)
        n = count[px]
        e = order[np.repeat(start[px], n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))]
        m, c = np.repeat(near[j], n), c_i[e]
        us, ut = us[np.repeat(px, n)], ut[np.repeat(px, n)]
        out = []
        for axis, u, k in ((0, us, self.cells[c, 0]), (1, ut, self.cells[c, 1])):
            alpha, off, width, _, _ = self.lens_params[axis]
            det = self.detector[axis]
            half = 0.5 * (det.pitch + width[m]) + 0.5 * np.abs(alpha[m]) * self.target[axis].pitch
            lo, hi = _open_range(alpha[m] * u + off[m, k], half, det)
            first, last = self.lens_dst[axis]
            out += [np.maximum(lo, first[m]).astype(np.int64), np.minimum(hi, last[m]).astype(np.int64)]
        return _paint(*out)

    def chief_pixel(self, s, t, depth: float):
        """Where the chief rays of voxels at lens-axis (s, t) and ``depth`` meet the detector, in
        (fractional) pixel indices: the image-plane point carried on to the sensor (plenoptic:
        the microimages lie about their lenslets, which sit on the chief rays)."""
        out = []
        for axis, ((alpha, off, _), x, det) in enumerate(zip(self.slice_parameters(depth), (s, t), self.detector)):
            on_plane = alpha * x + off.mean()
            if self.occluded:                 # on through the rest of the camera
                a, o, _ = self.plane_params[axis]
                on_detector = a * on_plane + o.mean()
            else:
                on_detector = on_plane * self.to_detector
            out.append((on_detector - det.first) / det.pitch)
        return out


def _voxel_centres(geo: _FootprintGeometry, limit: int):
    """Camera-frame centres (n, 3) of the matrix's columns (every k-th per axis beyond
    ``limit``) and how many columns each stands for."""
    if geo.camera_frame:
        axes = [g.centers for g in geo.rs.out_grid]
    else:
        axes = [g.centers for g in geo.grid.axes]
    total = float(np.prod([len(a) for a in axes]))
    step = max(1, int(np.ceil((total / limit) ** (1 / 3))))
    axes = [a[(len(a) % step) // 2::step] for a in axes]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    if not geo.camera_frame:
        p = (p - np.asarray(geo.grid.center, float)) @ geo.R      # world → camera frame: Rᵀ (p - centre)
    return p, total / len(p)


_NNZ_ESTIMATES: dict[tuple[str, bool], float] = {}   # (fingerprint, camera_frame) -> estimate, this process


def estimate_nnz(camera, grid, camera_frame: bool = False) -> float:
    """``_estimate_nnz``, once per camera optics and grid in a process (the choice, the memory
    checks and the assembly order all ask for it; a large plenoptic camera takes about a second)."""
    key = (fingerprint(camera, grid), camera_frame)
    if key not in _NNZ_ESTIMATES:
        _NNZ_ESTIMATES[key] = _estimate_nnz(camera, grid, camera_frame)
    return _NNZ_ESTIMATES[key]


def _estimate_nnz(camera, grid, camera_frame: bool = False) -> float:
    """Non-zeros of the camera's matrix from its geometry, nothing assembled (milliseconds):
    the voxels fall into ``ESTIMATE_LAYERS`` depth layers; in each, the exact column pattern of
    ``ESTIMATE_SAMPLES`` voxels near the optical axis is found by the entries' own support rules
    (``_FootprintGeometry.footprint``: each cell's trapezoid footprint on the image plane, for a
    plenoptic camera through every lenslet whose mask the lit array pixels open, for a rotated
    camera over the camera-frame voxels its shears spread a voxel to), and every voxel of the
    layer counts that pattern moved to its chief ray and clipped by the sensor.  ``camera_frame``:
    of the matrix from the camera-frame volume a rotated camera is assembled through (its finer,
    padded voxels: ``rotation_oversample``)."""
    geo = _FootprintGeometry(camera, grid, camera_frame)
    q, weight = _voxel_centres(geo, ESTIMATE_VOXELS)
    lateral = np.hypot(q[:, 0] - geo.lens[0], q[:, 1] - geo.lens[1])
    depth = geo.lens[2] - q[:, 2]
    edges = np.linspace(depth.min(), depth.max(), ESTIMATE_LAYERS + 1)
    layer = np.clip(np.searchsorted(edges, depth, side="right") - 1, 0, ESTIMATE_LAYERS - 1)
    n_s, n_t = (g.n for g in geo.detector)
    total = 0.0
    pick = np.random.default_rng(0)             # the same samples every time
    for k in np.unique(layer):
        members = np.flatnonzero(layer == k)
        # samples whose chief ray lands in the sensor's middle half: their footprints lie whole on
        # the sensor (a plenoptic footprint needs the lenslets around it); at random places, so
        # that their places against the pixels and lenslets spread
        ms, mt = geo.chief_pixel(q[members, 0] - geo.lens[0], q[members, 1] - geo.lens[1], float(edges[k:k + 2].mean()))
        central = members[(np.abs(ms - (n_s - 1) / 2) <= n_s / 4) & (np.abs(mt - (n_t - 1) / 2) <= n_t / 4)]
        if central.size:
            samples = pick.choice(central, min(ESTIMATE_SAMPLES, central.size), replace=False)
        else:
            samples = members[np.argsort(lateral[members], kind="stable")[:ESTIMATE_SAMPLES]]
        counts = []
        for i in samples:
            F, f_s, f_t = geo.footprint(q[i])
            if not F.any():
                counts.append(0.0)
                continue
            sat = np.zeros((F.shape[0] + 1, F.shape[1] + 1), np.int64)
            sat[1:, 1:] = F.cumsum(0).cumsum(1)
            # every voxel of the layer: the sample's pattern moved by the difference of their chief rays
            ref_s, ref_t = geo.chief_pixel(q[i, 0] - geo.lens[0], q[i, 1] - geo.lens[1], depth[i])
            vs, vt = geo.chief_pixel(q[members, 0] - geo.lens[0], q[members, 1] - geo.lens[1], depth[i])
            a_s = f_s + np.rint(vs - ref_s).astype(np.int64)
            a_t = f_t + np.rint(vt - ref_t).astype(np.int64)
            i0, i1 = np.clip(-a_s, 0, F.shape[0]), np.clip(n_s - a_s, 0, F.shape[0])
            j0, j1 = np.clip(-a_t, 0, F.shape[1]), np.clip(n_t - a_t, 0, F.shape[1])
            inside = sat[i1, j1] - sat[i0, j1] - sat[i1, j0] + sat[i0, j0]
            counts.append(float(np.where((i1 > i0) & (j1 > j0), inside, 0).sum()))
        total += float(np.mean(counts))
    return total * weight


#: host bytes per non-zero while a matrix is assembled (the triplets and the CSR;
#: measured 26-35 for the plenoptic cameras of ``bench assembled``, 52 before the blocked sort)
BUILD_BYTES_PER_NNZ = 56
#: ... per non-zero of a rotated camera's camera-frame matrix (its dense blocks with their zeros,
#: their indices, the product with the resampling; measured 105 in float64 for the small problem)
FRAME_BYTES_PER_NNZ = 100


def build_bytes(camera, grid, nnz: float | None = None) -> float:
    """Host bytes at the peak of assembling the camera's matrix: its triplets and CSR
    (``BUILD_BYTES_PER_NNZ``), or for a rotated camera the larger camera-frame matrix and its
    dense blocks (``FRAME_BYTES_PER_NNZ``) before the resampling folds it onto the voxels."""
    from ...resources import camera_frame_shape
    nnz = estimate_nnz(camera, grid) if nnz is None else nnz
    if not camera_frame_shape(camera, grid)[2]:       # a quarter turn: no camera-frame matrix
        return BUILD_BYTES_PER_NNZ * nnz
    return max(BUILD_BYTES_PER_NNZ * nnz, FRAME_BYTES_PER_NNZ * estimate_nnz(camera, grid, camera_frame=True))


def product_work(camera, grid) -> float:
    """Multiply-adds of one matrix-free forward plus adjoint (the gathers of the slice
    transport, the cell mix, the lenslets and the shears), from counts: the time of a
    matrix-free product is this times a rate measured once per device (``Rates``)."""
    from ... import resources as rsc
    from ...cameras import PlenopticCamera
    from ...lightfield import Grid1D
    (ns, nt, nz), m, rotated = rsc.camera_frame_shape(camera, grid)
    nks, nkt = (int(k) for k in camera.model.angular_samples)
    Ns, Nt = (int(n) for n in camera.pixels)
    pitch = float(np.mean(grid.voxel_size)) / m
    src = (Grid1D(ns, pitch), Grid1D(nt, pitch))
    plen = isinstance(camera, PlenopticCamera)
    nas, nat, lenslets, dst = rsc.image_plane_grids(camera)
    depth = float(np.linalg.norm(np.subtract(camera.position, grid.center)))
    widths = (2 * camera.lens_radius / nks, 2 * camera.lens_radius / nkt)
    ts, tt, _, _ = rsc._slice_taps(camera, [depth], src, dst, widths)
    if plen:
        mla = camera.microlens_array
        patch = 2 * mla.radius / dst[0].pitch + 2
        det_patch = max(mla.lattice_pitch, 2 * camera.lens_radius * mla.distance_to_detector
                        / mla.distance_from_lens) / camera.pitch + 3
        per_slice = nkt * ns * nat * tt + nks * nkt * nas * nat * ts
        extra = nks * nkt * lenslets * patch * det_patch * min(patch, rsc.SHEAR_TAPS)
    else:
        per_slice = nkt * ns * Nt * tt + nks * nkt * ns * Nt + nks * Ns * Nt * ts
        extra = 0.0
    shears = 3.0 * ns * nt * nz * rsc.SHEAR_TAPS if rotated else 0.0
    return 2.0 * (float(nz) * per_slice + extra + shears)
