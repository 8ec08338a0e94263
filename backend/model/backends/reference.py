"""Float64 numpy evaluation of camera plans and volume resampling.

This is the reference the OpenCL path is held against: dense 1-D transport
matrices per slice/lenslet and axis, applied with einsum.  It is meant for
small problems and tests, not speed.  Every stage of a camera is a
``LinearOperator`` (``STAGES`` makes them for ``Camera.stages``) with its
explicit sparse ``matrix()``.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ..cameras import CameraPlan, StageFactory, with_aperture_weights
from ..operators import Composition, LinearOperator
from ..rotation import Resampling, Shear

# -- volume resampling ---------------------------------------------------------

def shear_forward(sh: Shear, x: np.ndarray) -> np.ndarray:
    xm = np.moveaxis(x, sh.axis, -1)
    y = np.einsum("abij,abj->abi", sh.matrices(), xm)
    return np.moveaxis(y, -1, sh.axis)


def shear_adjoint(sh: Shear, y: np.ndarray) -> np.ndarray:
    ym = np.moveaxis(y, sh.axis, -1)
    x = np.einsum("abij,abi->abj", sh.matrices(), ym)
    return np.moveaxis(x, -1, sh.axis)


def resample_forward(rs: Resampling, x: np.ndarray) -> np.ndarray:
    y = np.ascontiguousarray(rs.permute(np.asarray(x, dtype=float)))
    for sh in rs.shears:
        y = shear_forward(sh, y)
    return y


def resample_adjoint(rs: Resampling, y: np.ndarray) -> np.ndarray:
    x = np.asarray(y, dtype=float)
    for sh in reversed(rs.shears):
        x = shear_adjoint(sh, x)
    return np.ascontiguousarray(rs.unpermute(x))


# -- the stages -----------------------------------------------------------------
# Internal detector/array arrays are indexed [s, t]; images are upright (rows, cols):
# the lens inverts the scene, so rows run along +t and columns along -s (docs/model.md,
# "Conventions": image[r, c] = internal[n_s - 1 - c, r]).

def to_image(internal: np.ndarray) -> np.ndarray:
    return internal.T[:, ::-1]


def from_image(image: np.ndarray) -> np.ndarray:
    return image[:, ::-1].T


class VolumeResampling(LinearOperator):
    """World volume (x, y, z) → camera-frame volume (s, t, z): quarter turns, the
    voxel split, then the shears (``rotation.Resampling``)."""

    def __init__(self, resampling: Resampling):
        self.resampling = resampling
        self.domain_shape = tuple(resampling.world_shape)
        self.range_shape = tuple(g.n for g in resampling.out_grid)

    def _forward(self, x, out):
        return _into(out, resample_forward(self.resampling, x))

    def _adjoint(self, y, out):
        return _into(out, resample_adjoint(self.resampling, y))

    def matrix(self):
        return resample_matrix(self.resampling)


class _SliceTransport(LinearOperator):
    """Shared by the two slice transports: the camera-frame volume (s, t, z) is the
    domain, each slice goes through its per-cell 1-D transports ``plan.slices``."""

    def __init__(self, plan: CameraPlan, weights: np.ndarray | None = None):
        self.plan = plan
        self.weights = np.asarray(plan.weights if weights is None else weights, dtype=float)
        self.domain_shape = plan.volume_shape

    def with_weights(self, weights):
        """The same transport restricted to other aperture weights (a subset of cells)."""
        return type(self)(self.plan, weights)

    def _slice_matrices(self):
        return [(sp.index, sp.s.matrices(), sp.t.matrices()) for sp in self.plan.slices]

    def _place(self, block, k):
        """``block`` acting on slice ``k`` of the (s, t, z) volume, as columns of the whole volume."""
        import scipy.sparse as sp
        vs, vt, vz = self.domain_shape
        cols = np.arange(vs * vt) * vz + k
        P = sp.csr_matrix((np.ones(vs * vt), (np.arange(vs * vt), cols)), shape=(vs * vt, vs * vt * vz))
        return block @ P

    def _cells(self):
        w = self.weights
        return [(a, b) for a in range(w.shape[0]) for b in range(w.shape[1]) if w[a, b] > 0]


class SlicesToImage(_SliceTransport):
    """Camera-frame volume → the image plane [s, t], angular cells summed with the
    aperture weights (single lens: the image plane is the detector)."""

    def __init__(self, plan: CameraPlan, weights=None):
        super().__init__(plan, weights)
        self.range_shape = plan.image_plane_shape

    def _forward(self, x, out):
        dz, w = self.plan.slice_thickness, self.weights
        y = np.zeros(self.range_shape)
        for sp in self.plan.slices:
            Bs, Bt = sp.s.matrices(), sp.t.matrices()
            T = np.einsum("kij,sj->kis", Bt, x[:, :, sp.index] * dz)      # [kt, it, js]
            U = np.einsum("ab,bij->aij", w, T)                           # [ks, it, js]
            y += np.einsum("kis,kts->it", Bs, U)                         # [is, it]
        return _into(out, y)

    def _adjoint(self, g, out):
        dz, w = self.plan.slice_thickness, self.weights
        x = np.zeros(self.domain_shape)
        for sp in self.plan.slices:
            Bs, Bt = sp.s.matrices(), sp.t.matrices()
            U = np.einsum("kis,it->kts", Bs, g)
            T = np.einsum("ab,aij->bij", w, U)
            x[:, :, sp.index] = dz * np.einsum("kij,kis->sj", Bt, T)
        return _into(out, x)

    def matrix(self):
        import scipy.sparse as sp
        w, dz = self.weights, self.plan.slice_thickness
        A = sp.csr_matrix((int(np.prod(self.range_shape)), int(np.prod(self.domain_shape))))
        for index, Bs, Bt in self._slice_matrices():
            blk = sum(w[a, b] * sp.kron(_sparse(Bs[a]), _sparse(Bt[b]), format="csr") for a, b in self._cells())
            A = A + dz * self._place(blk, index)
        return A


class SlicesToLightField(_SliceTransport):
    """Camera-frame volume → the light field at the image plane, one [s, t] array per
    angular cell (n_ks, n_kt, n_s, n_t), weighted and normalized by ``plan.array_norm``
    (plenoptic: the image plane is the microlens-array plane)."""

    def __init__(self, plan: CameraPlan, weights=None):
        super().__init__(plan, weights)
        self.range_shape = plan.light_field_shape

    def _cell_scale(self):
        return self.weights[:, :, None, None] * self.plan.array_norm

    def _forward(self, x, out):
        dz = self.plan.slice_thickness
        f = np.zeros(self.range_shape)
        for sp in self.plan.slices:
            Bs, Bt = sp.s.matrices(), sp.t.matrices()
            T = np.einsum("kij,sj->kis", Bt, x[:, :, sp.index] * dz)      # [kt, it, js]
            f += np.einsum("ais,bts->abit", Bs, T)                       # [ks, kt, is, it]
        return _into(out, f * self._cell_scale())

    def _adjoint(self, g, out):
        dz = self.plan.slice_thickness
        g = g * self._cell_scale()
        x = np.zeros(self.domain_shape)
        for sp in self.plan.slices:
            Bs, Bt = sp.s.matrices(), sp.t.matrices()
            T = np.einsum("ais,abit->bts", Bs, g)
            x[:, :, sp.index] = dz * np.einsum("kij,kis->sj", Bt, T)
        return _into(out, x)

    def cell_matrices(self):
        """{(a, b): CSR of cell (a, b) (image-plane pixels × volume)} for the cells with weight."""
        import scipy.sparse as sp
        dz, w = self.plan.slice_thickness, self.weights
        n_arr = int(np.prod(self.range_shape[2:]))
        mats = self._slice_matrices()          # the 1-D footprints once, not once per cell
        out = {}
        for a, b in self._cells():
            first = sp.csr_matrix((n_arr, int(np.prod(self.domain_shape))))
            for index, Bs, Bt in mats:
                first = first + dz * self._place(sp.kron(_sparse(Bs[a]), _sparse(Bt[b]), format="csr"), index)
            out[a, b] = (w[a, b] * self.plan.array_norm) * first
        return out

    def matrix(self):
        import scipy.sparse as sp
        nks, nkt, n_s, n_t = self.range_shape
        blocks = self.cell_matrices()
        empty = sp.csr_matrix((n_s * n_t, int(np.prod(self.domain_shape))))
        return sp.vstack([blocks.get((a, b), empty) for a in range(nks) for b in range(nkt)], format="csr")


class Lenslets(LinearOperator):
    """The lenslet stage: the light field at the microlens-array plane (n_ks, n_kt,
    n_as, n_at) → detector [s, t], each lenslet masking its patch and transporting it
    to its detector patch."""

    def __init__(self, plan: CameraPlan):
        self.plan = plan
        self.domain_shape = plan.array_light_field_shape
        self.range_shape = plan.detector_shape

    def _forward(self, f, out):
        det = np.zeros(self.range_shape)
        for lp in self.plan.lenslets:
            patch = f[:, :, lp.src_s, lp.src_t] * lp.mask
            Bs, Bt = lp.s.matrices(), lp.t.matrices()
            T = np.einsum("bij,abkj->abki", Bt, patch)          # [ks, kt, js, it]
            det[lp.dst_s, lp.dst_t] += np.einsum("aij,abjk->ik", Bs, T)
        return _into(out, det)

    def _adjoint(self, g, out):
        f = np.zeros(self.domain_shape)
        for lp in self.plan.lenslets:
            Bs, Bt = lp.s.matrices(), lp.t.matrices()
            T = np.einsum("aij,ik->ajk", Bs, g[lp.dst_s, lp.dst_t])       # [ks, js, it]
            patch = np.einsum("bij,aki->abkj", Bt, T)                      # [ks, kt, js, jt]
            f[:, :, lp.src_s, lp.src_t] += patch * lp.mask
        return _into(out, f)

    def cell_matrix(self, a, b, lens_mats=None):
        """CSR of cell (a, b): detector pixels × array-plane pixels."""
        import scipy.sparse as sp
        _, _, n_as, n_at = self.domain_shape
        ns, nt = self.range_shape
        arr_idx = np.arange(n_as * n_at).reshape(n_as, n_at)
        det_idx = np.arange(ns * nt).reshape(ns, nt)
        lens_mats = lens_mats or self.lenslet_matrices()
        rows, cols, vals = [], [], []
        for lp, (Ls, Lt) in zip(self.plan.lenslets, lens_mats, strict=True):
            blk = sp.kron(_sparse(Ls[a]), _sparse(Lt[b]), format="coo")
            src = arr_idx[lp.src_s, lp.src_t].ravel()
            dst = det_idx[lp.dst_s, lp.dst_t].ravel()
            mask = lp.mask.ravel()
            rows.append(dst[blk.row]); cols.append(src[blk.col]); vals.append(blk.data * mask[blk.col])
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(ns * nt, n_as * n_at))

    def lenslet_matrices(self):
        return [(lp.s.matrices(), lp.t.matrices()) for lp in self.plan.lenslets]

    def matrix(self):
        import scipy.sparse as sp
        nks, nkt = self.domain_shape[:2]
        mats = self.lenslet_matrices()
        return sp.hstack([self.cell_matrix(a, b, mats) for a in range(nks) for b in range(nkt)], format="csr")

    def matrix_after(self, light_field: SlicesToLightField):
        """CSR of ``self ∘ light_field`` multiplied cell by cell (never stacking the cells)."""
        import scipy.sparse as sp
        mats = self.lenslet_matrices()
        A = sp.csr_matrix((int(np.prod(self.range_shape)), int(np.prod(light_field.domain_shape))))
        for (a, b), first in light_field.cell_matrices().items():
            A = A + self.cell_matrix(a, b, mats) @ first
        return A


class PlaneTransferStage(LinearOperator):
    """The light field on the ``index``-th occluders' plane → the next plane's
    (``plan.planes[index]``): the plane's transmission, then each cell's transport along t
    and s."""

    def __init__(self, plan: CameraPlan, index: int):
        self.plane = plan.planes[index]
        self.domain_shape, self.range_shape = plan.transfer_shapes(index)

    def _forward(self, f, out):
        p = self.plane
        T = np.einsum("bij,abkj->abki", p.t.matrices(), f * p.mask)             # [ks, kt, ps, at]
        return _into(out, p.norm * np.einsum("aij,abjk->abik", p.s.matrices(), T))

    def _adjoint(self, g, out):
        p = self.plane
        T = np.einsum("aij,abik->abjk", p.s.matrices(), g)                      # [ks, kt, ps, at]
        return _into(out, p.norm * p.mask * np.einsum("bij,abki->abkj", p.t.matrices(), T))

    def cell_matrix(self, a, b):
        """CSR of cell (a, b): the next plane's pixels × this plane's."""
        import scipy.sparse as sp
        p = self.plane
        K = sp.kron(_sparse(p.s.matrices()[a]), _sparse(p.t.matrices()[b]), format="csr")
        return (p.norm * K) @ sp.diags(p.mask.ravel())

    def matrix(self):
        import scipy.sparse as sp
        nks, nkt = self.domain_shape[:2]
        return sp.block_diag([self.cell_matrix(a, b) for a in range(nks) for b in range(nkt)], format="csr")


class ImageLayout(LinearOperator):
    """Internal detector array [s, t] → upright image (rows, cols): rows along +t,
    columns along -s."""

    def __init__(self, plan: CameraPlan):
        self.domain_shape = plan.detector_shape
        self.range_shape = (self.domain_shape[1], self.domain_shape[0])

    def _forward(self, x, out):
        return _into(out, to_image(x))

    def _adjoint(self, y, out):
        return _into(out, from_image(y))

    def matrix(self):
        import scipy.sparse as sp
        ns, nt = self.domain_shape
        r = np.arange(ns * nt)
        is_, it = r // nt, r % nt
        return sp.csr_matrix((np.ones(r.size), (it * ns + (ns - 1 - is_), r)), shape=(r.size, r.size))


class ReferenceStages(StageFactory):
    """The float64 numpy back-end's stage factory (``Camera.stages``)."""

    resampling = VolumeResampling
    slices_to_image = SlicesToImage
    slices_to_light_field = SlicesToLightField
    lenslets = Lenslets
    plane_transfer = PlaneTransferStage
    image_layout = ImageLayout


STAGES = ReferenceStages()


def camera_operator(plan: CameraPlan, weights: np.ndarray | None = None) -> Composition:
    """Camera-frame volume → image, as the composition of the camera's stages."""
    op = Composition(plan.camera.stages(plan, STAGES))
    return op if weights is None else with_aperture_weights(op, weights)


def camera_forward(plan: CameraPlan, xr: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """``weights``: the aperture weights, optionally zeroed outside a subset of cells."""
    return camera_operator(plan, weights).forward(np.asarray(xr, dtype=float))


def camera_adjoint(plan: CameraPlan, image: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    return camera_operator(plan, weights).adjoint(np.asarray(image, dtype=float))


# -- explicit sparse matrices (the CSR baseline of the benchmark) ----------------

def _sparse(m: np.ndarray):
    import scipy.sparse as sp
    return sp.csr_matrix(np.where(np.abs(m) > 0, m, 0.0))


def sparse_matrix(op: LinearOperator):
    """CSR of a reference stage or a composition of them (C-ordered arrays), multiplied
    from the image side; a stage with ``matrix_after`` multiplies itself with the stage
    it follows in one pass."""
    # reference stages: each has ``matrix()``, which ``LinearOperator`` does not declare
    ops: list[Any] = list(op.ops) if isinstance(op, Composition) else [op]
    M, i = None, 0
    while i < len(ops):
        if i + 1 < len(ops) and hasattr(ops[i], "matrix_after") and isinstance(ops[i + 1], SlicesToLightField):
            block, i = ops[i].matrix_after(ops[i + 1]), i + 2
        else:
            block, i = ops[i].matrix(), i + 1
        M = block if M is None else M @ block
    assert M is not None, "a composition has at least one stage"
    return M.tocsr()


def resample_matrix(rs: Resampling):
    """CSR of world volume (C order) → camera-frame volume (C order)."""
    import scipy.sparse as sp
    world_shape = rs.world_shape
    idx = np.arange(int(np.prod(world_shape))).reshape(world_shape)
    fine = np.ascontiguousarray(rs.permute(idx))
    cols = fine.ravel()
    M = sp.csr_matrix((np.ones(cols.size), (np.arange(cols.size), cols)), shape=(cols.size, idx.size))
    cur = fine.shape
    for sh in rs.shears:
        E = sh.matrices()                     # (n_o1, n_o2, n_out, n_in)
        out_shape = tuple(g.n for g in sh.out_grid)
        out_idx = np.moveaxis(np.arange(int(np.prod(out_shape))).reshape(out_shape), sh.axis, -1)
        in_idx = np.moveaxis(np.arange(int(np.prod(cur))).reshape(cur), sh.axis, -1)
        a, b, i, j = np.nonzero(E)
        S = sp.csr_matrix((E[a, b, i, j], (out_idx[a, b, i], in_idx[a, b, j])),
                          shape=(int(np.prod(out_shape)), int(np.prod(cur))))
        M = S @ M
        cur = out_shape
    return M.tocsr()


def camera_matrix(plan: CameraPlan):
    """CSR of camera-frame volume (C order) → image (C order, rows × cols)."""
    return sparse_matrix(camera_operator(plan))


def _into(out, value):
    if out is None:
        return value
    out[...] = value
    return out


def white_image(camera) -> np.ndarray:
    """The model's upright image (float64, largest value 1) of a uniform radiance filling the
    main lens: a white (flat-field) image as the model predicts it, vignetting included.  A
    plenoptic camera's is the lenslet stage applied to a light field that is the same at
    every array-plane pixel in every angular cell (each cell weighted by its aperture
    weight); a single-lens camera's is uniform (the model has no vignetting there)."""
    from ..cameras import PlenopticCamera
    from ..lightfield import Grid1D
    if not isinstance(camera, PlenopticCamera):
        return np.ones(camera.image_shape)
    one = Grid1D(1, 1.0)
    # a one-voxel volume far in front of the lens: only the plan's lenslets are used (the
    # flat field is the microlens array's, in front of whatever occludes the camera)
    plan = dataclasses.replace(camera, occluders=()).build_plan((one, one, one),
                                                                np.array([0.0, 0.0, 10.0 * camera.focal_length]))
    light = np.broadcast_to(plan.weights[:, :, None, None], plan.light_field_shape)
    det = Lenslets(plan).forward(np.ascontiguousarray(light, dtype=np.float64))
    img = to_image(det)
    peak = float(img.max())
    return img / peak if peak > 0 else img
