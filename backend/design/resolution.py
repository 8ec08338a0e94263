"""Designing a camera set-up before the experiment (docs/design.md).

* ``coverage`` (``coverage.py``, re-exported here): per voxel, which cameras see it, how
  many, the widest angle between their viewing directions, and which hold it in focus.
* ``predict_resolution``: the local impulse response of the regularized reconstruction
  (Fessler & Rogers 1996) at sample points, its widths and a noise figure.
* ``evaluate``: both, with the timings, as one column of the ``design`` comparison.

Optical access: ``[[window]]`` tables of a scene (``schema.Window``) are the apertures of a
combustion chamber; with windows, a line of sight voxel → lens centre is open only where
it crosses one of their rectangles.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..model.operators import LinearOperator
from ..model.volume import VolumeGrid
from ..scene.scene import Scene, SceneError
from .coverage import (  # noqa: F401 - the design API's names, kept in one place
    Coverage,
    check_design_scene,
    check_points,
    coverage,
    coverage_warnings,
    defocus_blur_pixels,
    focus_slab,
    line_of_sight_open,
    voxel_centers,
)
from .widths import axis_profiles, direction_profile, trilinear

if TYPE_CHECKING:
    from ..solver.problem import ReconstructionProblem

__all__ = ["TRADEOFF_FACTORS", "Coverage", "Evaluation", "Hessian", "Resolution", "Tradeoff", "centre_point",
           "check_points", "coverage", "coverage_warnings", "defocus_blur_pixels", "design_problem", "evaluate",
           "focus_slab", "line_of_sight_open", "predict_resolution", "sample_points", "solver_scale", "tradeoff",
           "voxel_centers"]


# -- predicted resolution (Fessler & Rogers 1996) -------------------------------------------

#: CG stops at this residual relative to the right-hand side, or after MAX_CG iterations
CG_TOLERANCE = 1e-3
MAX_CG = 300
#: the noise solves (a delta on the right: slower to converge) stop at this residual
NOISE_TOLERANCE = 1e-2
#: a point's footprint: voxels where ``AᵀWA e_j`` exceeds this fraction of its peak, dilated
FOOTPRINT_THRESHOLD = 1e-3
FOOTPRINT_DILATION = 2
#: photons at each camera's brightest pixel of the background image (the default photon level)
DEFAULT_PHOTONS = 5000.0


def sample_points(volume: VolumeGrid, points=27) -> np.ndarray:
    """(n, 3) voxel indices: ``points`` = k³ gives a k×k×k grid at ``(i + 1)/(k + 1)`` of
    each axis (27: 1/4, 1/2, 3/4); an ``(n, 3)`` array is taken as voxel indices."""
    shape = np.asarray(volume.shape)
    if np.ndim(points) == 0:
        n = int(points)
        k = round(n ** (1 / 3))
        if n < 1 or k ** 3 != n:
            raise SceneError(f"points = {points!r}: expected a cube number (1, 8, 27, 64, ...) or voxel indices")
        q = (np.arange(k) + 1) / (k + 1)
        axes = [np.minimum((qq * s).astype(int), s - 1) for qq, s in zip([q] * 3, shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    idx = np.asarray(points)
    if idx.ndim != 2 or idx.shape[1] != 3 or not np.issubdtype(idx.dtype, np.integer):
        raise SceneError(f"points: expected a count or an (n, 3) array of voxel indices, got shape {idx.shape}")
    if (idx < 0).any() or (idx >= shape).any():
        raise SceneError(f"points: voxel indices outside the volume's shape {list(shape)}")
    return idx.astype(int)


def background_level(scene: Scene) -> float:
    """The typical emission of the scene's flame: the mean of its phantom (or volume file)
    over the voxels above 5 % of its peak, on the scene's grid."""
    from ..model.volume import downsample
    from ..simulate import source_volume
    x, grid = source_volume(scene)
    f = x.shape[0] // scene.volume.shape[0]
    x = downsample(np.asarray(x, np.float64), f) if f > 1 else np.asarray(x, np.float64)
    top = float(x.max())
    return float(np.mean(x[x > 0.05 * top])) if top > 0 else 1.0


@dataclass
class DesignProblem:
    """The reconstruction problem of a set-up imaging ``background`` (its noise-free images at
    the photon level): the operators, ``W`` and ``β`` exactly as ``reconstruct`` builds them."""
    problem: ReconstructionProblem   # β absolute
    background: np.ndarray
    level: float
    photons_per_unit: dict
    read_noise: dict
    build_s: float = 0.0
    blind: list = field(default_factory=list)     # cameras that see nothing of the volume: left out

    def hessian(self, at=None, beta: float | None = None) -> Hessian:
        """The prediction's ``H`` (``Hessian``), the regularizer's curvature read at ``at``
        (volume units; default the background, which for the uniform default is what
        ``reconstruct`` returns from its noise-free images); ``beta``: another β (volume units)."""
        return Hessian(self.problem, self.background if at is None else at, beta)


def design_problem(scene: Scene, settings=None, photons=None, read_noise: float = 0.0, background=None,
                   backend: str = "auto", device=None, operators=None, noise: dict | None = None) -> DesignProblem:
    """The problem ``reconstruct`` would solve for images of ``background`` (default: a
    uniform volume at ``background_level``) at ``photons`` photons at each camera's brightest
    pixel (default ``DEFAULT_PHOTONS``; a camera's ``[camera.measurement] photons_per_unit``
    when the scene gives it and ``photons`` is None) and ``read_noise`` photons rms: the
    weights are that noise model's ``noise.noise_weights`` of the mean images, β and δ are
    relative (``build_problem``: ``β / level²``, ``δ · level``), the support "auto" of those
    images (and voxels two cameras see).
    ``noise``: camera -> ``NoiseModel`` to use instead (e.g. what ``reconstruct`` estimated from
    recorded images, ``result.measurements[camera]["noise"]``).  With ``[[window]]``s, each
    camera's operator leaves out the voxels whose line of sight to it is blocked
    (``ThroughWindows``)."""
    import time

    from ..measurements.images import CameraMeasurement
    from ..measurements.noise import NoiseModel, noise_weights
    from ..scene.schema import validate_reconstruction
    from ..solver.camera_operators import build_operators
    from ..solver.problem import build_problem
    check_design_scene(scene)
    t0 = time.perf_counter()
    settings = validate_reconstruction(settings or scene.reconstruction)
    if photons is not None and not (photons > 0 and math.isfinite(photons)):
        raise SceneError(f"photons = {photons!r}: expected a number > 0 (photons at the brightest pixel)")
    if not (read_noise >= 0 and math.isfinite(read_noise)):
        raise SceneError(f"read_noise = {read_noise!r}: expected a number >= 0 (photons rms)")
    if background is None:
        level = background_level(scene)
        x = np.full(scene.volume.shape, level)
    else:
        x = np.asarray(background, np.float64)
        if x.shape != tuple(scene.volume.shape):
            raise SceneError(f"background volume of shape {list(x.shape)}: expected the grid's "
                             f"{list(scene.volume.shape)}")
        level = float(np.mean(x[x > 0.05 * x.max()])) if x.max() > 0 else 1.0
    names = scene.camera_names
    if operators is None:
        operators = build_operators(scene, names, backend, device, 1, 2 * MAX_CG)
    operators = _through_windows(scene, operators)
    settings = dataclasses.replace(settings, subsets=1)      # the converged solution does not depend on them
    data, ppu, read, blind = {}, {}, {}, []
    for n in names:
        y = np.asarray(operators[n].forward(x.astype(operators[n].dtype)), np.float64)
        peak = float(y.max())
        if not peak > 0:                # outside its field of view, or behind the walls: no data
            blind.append(n)
            continue
        if noise is not None and n in noise:
            model = noise[n]
            ppu[n], read[n] = float(model.photons_per_unit), float(model.read_noise)
        else:
            given = scene.measurements[n].photons_per_unit if n in scene.measurements else None
            ppu[n] = float(photons / peak if photons is not None else (given or DEFAULT_PHOTONS / peak))
            read[n] = read_noise / ppu[n]                       # image units
            model = NoiseModel(read[n], ppu[n])
        valid = np.ones(y.shape, bool)
        data[n] = CameraMeasurement(n, y.astype(np.float32), noise_weights(y, model, valid).astype(np.float32),
                                    "<design background>", noise=model)
    if not data:
        raise SceneError(f"no camera sees the volume (cameras {blind}): aim them at it (look_at), or check the "
                         f"[[window]]s they must look through")
    problem = build_problem(scene, data, settings=settings, backend=backend, device=device, operators=operators)
    return DesignProblem(problem, x, level, ppu, read, time.perf_counter() - t0, blind)


class ThroughWindows(LinearOperator):
    """A camera behind the chamber's walls: voxels whose line of sight to its lens centre is
    blocked (``line_of_sight_open``) send it nothing, ``A diag(open)``; host or device arrays."""

    def __init__(self, op, open_mask: np.ndarray):
        self.op = op
        self.domain_shape, self.range_shape = tuple(op.domain_shape), tuple(op.range_shape)
        self.dtype, self.on_device = op.dtype, op.on_device
        self.choice = getattr(op, "choice", None)
        self.mask = np.asarray(open_mask, op.dtype)
        self._device_mask = None

    def _masked(self, v):
        if isinstance(v, np.ndarray):
            return v * self.mask
        if self._device_mask is None:
            import pyopencl.array as cla
            self._device_mask = cla.to_device(v.queue, self.mask)
        return v * self._device_mask

    def _forward(self, x, out):
        return self.op.forward(self._masked(x), out)

    def _adjoint(self, y, out):
        return self._masked(self.op.adjoint(y))


def _through_windows(scene: Scene, operators: dict) -> dict:
    """The operators with each camera's blocked voxels masked, where the scene has windows."""
    if not scene.windows:
        return operators
    pts = voxel_centers(scene.volume)
    return {n: ThroughWindows(op, line_of_sight_open(scene, pts, scene.camera(n).position))
            for n, op in operators.items()}


def solver_scale(problem) -> float:
    """The solver's volume per unit of the true volume where the data fit: ``Σ_c a_c`` (the
    scale condition's coefficients) with estimated gains, else 1.  Images consistent with a
    volume ``x`` are fitted by ``x_s = s x`` with every gain ``1/s`` (``Σ_c a_c g_c = 1``), so the
    cost in the true units has β ``s² β_solver`` and δ ``δ_solver / s``."""
    if not problem.settings.estimate_gains:
        return 1.0
    if not problem.ready:
        problem.setup_majorizers()
    return float(np.sum(problem.scale_coefficients))


class Hessian:
    """``H = Σ_c A_cᵀW_cA_c + ∇²R`` on the free voxels, in the true volume's units (gains 1),
    and ``F = Σ_c A_cᵀW_cA_c`` alone, on the problem's array back-end.  ``∇²R`` is the
    regularizer's curvature at the volume ``at`` (volume units; taken as 0 off the support):
    ``β Σ_pairs ψ''(x_a − x_b) (e_a − e_b)(e_a − e_b)ᵀ`` with the problem's absolute β and δ
    carried to these units (``solver_scale``; ``beta`` given: that β, in these units, instead);
    for the quadratic potential, or without ``at``, ``ψ'' = 1`` (the quadratic Hessian ``β L``).
    Fessler & Rogers linearize at the estimate from noise-free data: for a structured flame
    pass that reconstruction (an edge-preserving ψ'' follows the edges the estimate has, not
    the flame's)."""

    def __init__(self, problem, at=None, beta: float | None = None):
        from ..solver.regularizer import HALF_NEIGHBOURS, ddpsi, neighbour_counts, pair_slices
        self.p, self.a = problem, problem.arrays
        s = problem.settings
        self.scale = solver_scale(problem)
        self.beta = float(s.beta) * self.scale ** 2 if beta is None else float(beta)
        a = self.a
        if not problem.ready:
            problem.setup_majorizers()
        free = np.asarray(problem.support, bool)
        shape = problem.volume_shape
        #: per half-neighbour offset, ψ'' of the background's differences; None where all are 1
        self.curvature = None
        self.delta = float(s.delta) / self.scale if s.potential != "quadratic" else None
        if self.delta is not None and at is not None and self.beta:
            xb = np.where(free, np.asarray(at, np.float64), 0.0)
            curv = []
            for off in HALF_NEIGHBOURS:
                i, j = pair_slices(shape, off)
                curv.append((i, j, ddpsi(xb[i] - xb[j], s.potential, self.delta)))
            if not all(np.all(c == 1.0) for _, _, c in curv):
                self.curvature = curv
        if self.curvature is None:
            counts = neighbour_counts(shape).astype(np.float64)
        else:
            counts = np.zeros(shape)
            for i, j, c in self.curvature:
                counts[i] += c
                counts[j] += c
        diag = np.asarray(a.get(problem.majorizer([1.0] * len(problem.cams))), np.float64)
        diag = diag + self.beta * counts
        self.free = a.put(free.astype(np.float64))
        self.minv = a.put(np.where(free & (diag > 0), 1.0 / np.where(diag > 0, diag, 1.0), 0.0))
        self.products = 0

    def data(self, v):
        a = self.a
        parts = [a.adjoint(c.op, a.mul(c.w, a.forward(c.op, v))) for c in self.p.cams]
        self.products += 1
        total = parts[0]
        for q in parts[1:]:
            total = a.add(total, q)
        return total

    def regularizer(self, v):
        """``∇²R v`` (``v`` zero off the support)."""
        a = self.a
        if self.curvature is None:
            return a.reg_grad(v, self.beta, "quadratic", 1.0)
        x = np.asarray(a.get(v), np.float64)          # ψ'' varies: the weighted stencil on the host
        out = np.zeros_like(x)
        for i, j, c in self.curvature:
            d = c * (x[i] - x[j])
            out[i] += d
            out[j] -= d
        return a.put(self.beta * out)

    def __call__(self, v):
        a = self.a
        v = a.mul(self.free, v)
        out = self.data(v)
        if self.beta:
            out = a.add(out, self.regularizer(v))
        return a.mul(self.free, out)


def conjugate_gradients(H, b, tol: float = CG_TOLERANCE, max_iter: int = MAX_CG, progress=None):
    """Solve ``H x = b`` (``H`` a ``Hessian``) by conjugate gradients preconditioned with the
    diagonal ``D + β Σ_l ψ''_jl`` (``D = AᵀWA1``; ``β n_j`` for the quadratic potential).
    Returns (x, iterations, relative residual)."""
    a = H.a
    b = a.mul(H.free, b)
    nb = math.sqrt(max(a.dot(b, b), 0.0))
    x = a.zeros(H.p.volume_shape)
    if nb == 0:
        return x, 0, 0.0
    r = b
    z = a.mul(H.minv, r)
    p = z
    rz = a.dot(r, z)
    rel, k = 1.0, 0
    while k < max_iter:
        k += 1
        if progress is not None:
            progress.check()
        q = H(p)
        alpha = rz / a.dot(p, q)
        x = a.lincomb(1.0, x, alpha, p)
        r = a.lincomb(1.0, r, -alpha, q)
        rel = math.sqrt(max(a.dot(r, r), 0.0)) / nb
        if rel < tol:
            break
        z = a.mul(H.minv, r)
        rz_new = a.dot(r, z)
        p = a.lincomb(1.0, z, rz_new / rz, p)
        rz = rz_new
    return x, k, rel


def group_points(masks: list[np.ndarray]) -> list[list[int]]:
    """Greedy grouping of points whose footprints (boolean volumes) are pairwise disjoint:
    each point joins the first group none of whose footprints it overlaps."""
    groups: list[list[int]] = []
    unions: list[np.ndarray] = []
    for i, m in enumerate(masks):
        for g, u in zip(groups, unions):
            if not (u & m).any():
                g.append(i)
                u |= m
                break
        else:
            groups.append([i])
            unions.append(m.copy())
    return groups


@dataclass
class Resolution:
    """What ``predict_resolution`` finds at each of ``n`` sample points."""
    points: np.ndarray                       # (n, 3) voxel indices
    points_mm: np.ndarray                    # (n, 3) their centres, mm
    fwhm: np.ndarray                         # (n, 3) mm along x, y, z (equivalent width where cut)
    equivalent: np.ndarray                   # (n, 3) area-over-peak widths, mm
    cut: np.ndarray                          # (n, 3) bool: the volume's box cuts the profile
    fwhm_camera: dict[str, np.ndarray]       # camera -> (n,) mm along its optical axis
    cut_camera: dict[str, np.ndarray]        # camera -> (n,) bool
    equivalent_camera: dict[str, np.ndarray]  # camera -> (n,) mm
    noise: np.ndarray                        # (n,) predicted standard deviation, volume units
    noise_relative: np.ndarray               # (n,) that over the background level
    level: float                             # background emission (volume units)
    photons: float | None                    # photons at each camera's brightest pixel
    beta: float                              # absolute β of the prediction's H, in the volume's units
    groups: list[list[int]]                  # the points solved together
    cg: list[dict]                           # per solve: group, kind, iterations, residual
    products: int                            # forward+adjoint products of all cameras
    timings: dict = field(default_factory=dict)
    responses: dict[int, np.ndarray] | None = None   # point -> its response (keep_responses)
    free: np.ndarray | None = None           # (n,) bool: the point is in the support
    peak: np.ndarray | None = None           # (n,) the response at its own point (1: no contrast lost)

    @property
    def depth(self) -> np.ndarray:
        """(n,) the widest width along a camera's axis (the depth resolution of the set-up)."""
        return np.max(np.stack(list(self.fwhm_camera.values())), axis=0)


def predict_resolution(scene: Scene, points=27, settings=None, photons=None, progress=None, backend: str = "auto",
                       device=None, *, read_noise: float = 0.0, background=None, operators=None,
                       tol: float = CG_TOLERANCE, noise_tol: float = NOISE_TOLERANCE, max_iter: int = MAX_CG,
                       keep_responses: bool = False,
                       design: DesignProblem | None = None, with_noise: bool = True) -> Resolution:
    """The local impulse response of the penalized weighted least squares ``reconstruct``
    solves (Fessler & Rogers 1996) at sample points ``j``:

        l_j = (Σ_c A_cᵀW_cA_c + ∇²R)⁻¹ Σ_c A_cᵀW_cA_c e_j,

    with ``W``, β, δ and the support of ``design_problem`` (the images of a background flame at
    the photon level), ``∇²R`` the regularizer's curvature at the background (``Hessian``),
    solved by preconditioned conjugate gradients.  Points whose footprints (``AᵀWA e_j``
    above ``FOOTPRINT_THRESHOLD`` of its peak, dilated by ``FOOTPRINT_DILATION`` voxels) are
    disjoint share one solve.  Widths are
    measured through each response's peak along x, y, z and along each camera's axis
    (trilinear); where the box cuts a profile, its equivalent width stands for the FWHM.
    The noise figure is Fessler's ``Var x̂_j ≈ e_jᵀH⁻¹FH⁻¹e_j = u_jᵀ F u_j``, ``u = H⁻¹ Σ e_j``
    per group (one more solve), ``u_j`` its part on point j's footprint; ``with_noise=False``
    skips those solves (the noise figures are then NaN: the placement search's confirmation)."""
    import time
    t0 = time.perf_counter()
    idx = sample_points(scene.volume, points)
    dp = design or design_problem(scene, settings, photons, read_noise, background, backend, device, operators)
    problem = dp.problem
    timings = {"build_s": dp.build_s}
    H = dp.hessian()
    free = np.asarray(problem.support, bool)
    n = len(idx)
    t1 = time.perf_counter()
    Fe, masks = _footprints(H, idx, free, progress)
    groups = group_points(masks)
    if progress is not None:            # now the number of solves is known: n footprints + 2 per group
        progress.total = n + 2 * len(groups)
    timings["footprints_s"] = time.perf_counter() - t1
    responses, noise, cg, timings["responses_s"], timings["noise_s"] = _solve_groups(
        H, idx, groups, Fe, masks, tol, noise_tol, max_iter, with_noise, progress)
    in_support = np.array([bool(free[tuple(p)]) for p in idx])
    fwhm, eq, cut, fc, cc, ec = _response_widths(scene, idx, responses, in_support)
    noise[~in_support] = math.nan
    timings["total_s"] = time.perf_counter() - t0
    centers = voxel_centers(scene.volume)
    pts_mm = centers[idx[:, 0], idx[:, 1], idx[:, 2]]
    peak = np.array([responses[j][tuple(p)] if in_support[j] else math.nan for j, p in enumerate(idx)])
    return Resolution(idx, pts_mm, fwhm, eq, cut, fc, cc, ec, noise, noise / dp.level, dp.level, photons,
                      H.beta, groups, cg, H.products, timings,
                      responses if keep_responses else None, in_support, peak)


def _footprints(H: Hessian, idx: np.ndarray, free: np.ndarray, progress) -> tuple[list, list]:
    """(``F e_j`` for each sample point ``j``, its footprint: where it is above
    ``FOOTPRINT_THRESHOLD`` of its peak, dilated by ``FOOTPRINT_DILATION`` voxels)."""
    from ..measurements.support import dilate3d
    a = H.a
    n = len(idx)
    Fe, masks = [], []
    for j, (i0, i1, i2) in enumerate(idx):
        e = np.zeros(H.p.volume_shape)
        e[i0, i1, i2] = 1.0
        f = np.where(free, np.asarray(a.get(H.data(a.put(e))), np.float64), 0.0)
        Fe.append(f)
        top = float(f.max())
        masks.append(dilate3d(f > FOOTPRINT_THRESHOLD * top, FOOTPRINT_DILATION) if top > 0
                     else np.zeros(free.shape, bool))
        if progress is not None:
            progress.step(f"footprint {j + 1}/{n}")
    return Fe, masks


def _solve_groups(H: Hessian, idx: np.ndarray, groups: list, Fe: list, masks: list, tol: float, noise_tol: float,
                  max_iter: int, with_noise: bool, progress) -> tuple[dict, np.ndarray, list, float, float]:
    """(point -> its response, the noise figure per point (NaN without ``with_noise``), the
    conjugate-gradient record of each solve, seconds of the response and of the noise
    solves): one response solve per group of points with disjoint footprints, and one more
    for the noise (``predict_resolution``'s doc)."""
    import time
    a = H.a
    responses: dict[int, np.ndarray] = {}
    cg, noise = [], np.full(len(idx), math.nan)
    t_resp = t_noise = 0.0
    for g, members in enumerate(groups):
        ts = time.perf_counter()
        b = np.sum([Fe[j] for j in members], axis=0)
        x, it, rel = conjugate_gradients(H, a.put(b), tol, max_iter, progress)
        cg.append({"group": g, "solve": "response", "points": list(members), "iterations": it, "residual": rel})
        l_all = np.asarray(a.get(x), np.float64)
        for j in members:
            responses[j] = l_all * masks[j]
        t_resp += time.perf_counter() - ts
        if progress is not None:
            progress.step(f"responses {g + 1}/{len(groups)}")
        if not with_noise:
            continue
        ts = time.perf_counter()
        e = np.zeros(H.p.volume_shape)
        for j in members:
            e[tuple(idx[j])] = 1.0
        u, it, rel = conjugate_gradients(H, a.put(e), noise_tol, max_iter, progress)
        cg.append({"group": g, "solve": "noise", "points": list(members), "iterations": it, "residual": rel})
        u_host = np.asarray(a.get(u), np.float64)
        Fu = np.asarray(a.get(H.data(a.put(u_host))), np.float64)
        for j in members:
            noise[j] = math.sqrt(max(float(np.sum(u_host * masks[j] * Fu)), 0.0))
        t_noise += time.perf_counter() - ts
        if progress is not None:
            progress.step(f"noise {g + 1}/{len(groups)}")
    return responses, noise, cg, t_resp, t_noise


def _response_widths(scene: Scene, idx: np.ndarray, responses: dict, in_support: np.ndarray) -> tuple:
    """(FWHM, equivalent width, cut by the box) along x, y, z, (n, 3) each, and by camera the
    FWHM, cut and equivalent width along its axis, (n,) each: through each response's peak;
    NaN for a point outside the support or without a response."""
    n = len(idx)
    vs = np.asarray(scene.volume.voxel_size, float)
    fwhm, eq, cut = np.full((n, 3), math.nan), np.full((n, 3), math.nan), np.ones((n, 3), bool)
    cams = scene.cameras
    fc = {c.name: np.full(n, math.nan) for c in cams}
    ec = {c.name: np.full(n, math.nan) for c in cams}
    cc = {c.name: np.ones(n, bool) for c in cams}
    for j in range(n):
        r = responses[j]
        if not in_support[j] or not r.max() > 0:
            continue
        peak = np.unravel_index(int(np.argmax(r)), r.shape)
        for k, (w, e_, c_) in enumerate(axis_profiles(r, peak, vs)):
            fwhm[j, k], eq[j, k], cut[j, k] = w, e_, c_
        for cam in cams:
            axis = np.asarray(cam.look_at, float) - np.asarray(cam.position, float)
            fc[cam.name][j], ec[cam.name][j], cc[cam.name][j] = direction_profile(r, peak, axis, vs)
    return fwhm, eq, cut, fc, cc, ec


# -- the resolution-noise trade-off ---------------------------------------------------------

#: the trade-off's β, as factors of the set-up's (1: what ``reconstruct`` uses)
TRADEOFF_FACTORS = (0.1, 0.3, 1.0, 3.0, 10.0)


@dataclass
class Tradeoff:
    """Widths and noise of the local impulse response at a few points as β varies
    (``tradeoff``): per factor of β, medians over the points."""
    factors: np.ndarray                      # (k,) of the set-up's β
    beta: np.ndarray                         # (k,) β of H, volume units
    beta_relative: np.ndarray                # (k,) the scene's relative β times the factor
    points: np.ndarray                       # (n, 3) voxel indices
    fwhm: np.ndarray                         # (k, 3) median FWHM along x, y, z, mm
    depth: np.ndarray                        # (k,) median of the widest along a camera's axis, mm
    noise_relative: np.ndarray               # (k,) median noise figure over the background level
    cut: np.ndarray                          # (k,) bool: the box cut a profile at some point
    fwhm_camera: dict = field(default_factory=dict)   # camera -> (k,) median FWHM along its axis, mm
    equivalent: np.ndarray | None = None     # (k, 3) median equivalent width along x, y, z, mm
    peak: np.ndarray | None = None           # (k,) median response at its own point (1: no loss of contrast)
    seconds: float = 0.0
    solves: int = 0

    def summary(self) -> dict:
        """JSON-ready: a row per β."""
        def f(v):
            v = float(v)
            return v if math.isfinite(v) else None
        return {"points": [[int(v) for v in p] for p in self.points], "seconds": self.seconds,
                "solves": self.solves,
                "rows": [{"factor": f(self.factors[k]), "beta_relative": f(self.beta_relative[k]),
                          "beta_absolute": f(self.beta[k]), "fwhm_x_mm": f(self.fwhm[k, 0]),
                          "fwhm_y_mm": f(self.fwhm[k, 1]), "fwhm_z_mm": f(self.fwhm[k, 2]),
                          "fwhm_depth_mm": f(self.depth[k]), "noise_relative": f(self.noise_relative[k]),
                          "fwhm_camera_mm": {c: f(v[k]) for c, v in self.fwhm_camera.items()},
                          "peak": f(self.peak[k]) if self.peak is not None else None,
                          "cut": bool(self.cut[k])} for k in range(len(self.factors))]}


def centre_point(volume: VolumeGrid) -> np.ndarray:
    """(1, 3): the voxel at the volume's centre (the middle point of the odd k³ grids)."""
    return np.array([[int(s) // 2 for s in volume.shape]])


def tradeoff(scene: Scene, design: DesignProblem, points=None, factors=TRADEOFF_FACTORS, *,
             known: Resolution | None = None, tol: float = CG_TOLERANCE, noise_tol: float = NOISE_TOLERANCE,
             max_iter: int = MAX_CG, progress=None) -> Tradeoff:
    """The resolution–noise trade-off of a set-up: ``predict_resolution``'s widths and noise
    figure at ``points`` (voxel indices or a count; default the centre, ``centre_point``) for β
    times each of ``factors``, the rest of ``design`` kept (a smaller β: a sharper response
    and more noise).  The footprints and groups are found once; each factor costs one
    response and one noise solve per group.  ``known``: a prediction of the same design
    whose points include these, taken for the factor 1 instead of solving again."""
    import time
    t0 = time.perf_counter()
    idx = centre_point(scene.volume) if points is None else sample_points(scene.volume, points)
    H0 = design.hessian()
    free = np.asarray(design.problem.support, bool)
    in_support = np.array([bool(free[tuple(p)]) for p in idx])
    factors = np.asarray(factors, float)
    k = len(factors)
    fwhm, eqw, depth = np.full((k, 3), math.nan), np.full((k, 3), math.nan), np.full(k, math.nan)
    noise, cut, peak = np.full(k, math.nan), np.zeros(k, bool), np.full(k, math.nan)
    cams = {c.name: np.full(k, math.nan) for c in scene.cameras}
    rows = _rows_of(known, idx)
    Fe: list = []
    masks: list = []
    groups: list = []
    solves = 0
    if progress is not None:                # a step per factor, after what the caller counted
        progress.total += k
    for i, f in enumerate(factors):
        if f == 1.0 and known is not None and rows is not None and np.isfinite(known.noise[rows]).all() \
                and known.peak is not None:
            fw, eq, nz, pk = known.fwhm[rows], known.equivalent[rows], known.noise_relative[rows], known.peak[rows]
            fc = {c: v[rows] for c, v in known.fwhm_camera.items()}
            ct = known.cut[rows].any(axis=1) | np.any([known.cut_camera[c][rows] for c in known.cut_camera], axis=0)
        else:
            if not groups:
                Fe, masks = _footprints(H0, idx, free, None)
                groups = group_points(masks)
            H = design.hessian(beta=f * H0.beta)
            responses, nz, _, _, _ = _solve_groups(H, idx, groups, Fe, masks, tol, noise_tol, max_iter, True, None)
            solves += 2 * len(groups)
            fw, eq, c3, fc, cc, _ = _response_widths(scene, idx, responses, in_support)
            nz = np.where(in_support, nz, math.nan) / design.level
            ct = c3.any(axis=1) | np.any(list(cc.values()), axis=0)
            pk = [responses[n][tuple(p)] if in_support[n] else math.nan for n, p in enumerate(idx)]
        fwhm[i] = [_median(fw[:, a]) for a in range(3)]
        eqw[i] = [_median(eq[:, a]) for a in range(3)]
        depth[i] = _median(np.max(np.stack(list(fc.values())), axis=0))
        for c, v in fc.items():
            cams[c][i] = _median(v)
        noise[i], cut[i] = _median(nz), bool(np.any(ct & in_support))
        peak[i] = _median(pk)
        if progress is not None:
            progress.step(f"trade-off β × {f:g}")
    rel = float(design.problem.relative_settings["beta"]) if design.problem.relative_settings else math.nan
    return Tradeoff(factors, factors * H0.beta, factors * rel, idx, fwhm, depth, noise, cut, cams, eqw, peak,
                    time.perf_counter() - t0, solves)


def _rows_of(res: Resolution | None, idx: np.ndarray):
    """The rows of ``res.points`` that are ``idx``'s points, in order (None: not all there)."""
    if res is None:
        return None
    where = {tuple(int(v) for v in p): i for i, p in enumerate(res.points)}
    rows = [where.get(tuple(int(v) for v in p)) for p in idx]
    return None if any(r is None for r in rows) else np.asarray(rows)


# -- evaluation of a set-up -----------------------------------------------------------------

def time_per_iteration(problem, repeats: int = 2) -> float:
    """Seconds of one forward and one adjoint of every camera (what one solver iteration
    costs at least), the best of ``repeats``."""
    import time
    a = problem.arrays
    x = a.put(np.ones(problem.volume_shape))
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for c in problem.cams:
            a.adjoint(c.op, a.forward(c.op, x))
        a.finish()
        best = min(best, time.perf_counter() - t0)
    return best


def _median(v) -> float:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else math.nan


def _worst(v) -> float:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    return float(np.max(v)) if v.size else math.nan


@dataclass
class Evaluation:
    """``evaluate``'s result: coverage, predicted resolution and the time of each phase."""
    scene: Scene
    coverage: Coverage
    resolution: Resolution
    timings: dict
    seconds_per_iteration: float
    photons_per_unit: dict = field(default_factory=dict)    # camera -> photons per image unit used
    tradeoff: Tradeoff | None = None                        # the resolution–noise trade-off, if asked

    def summary(self) -> dict:
        """One column of the comparison table (``flame-tomography design``)."""
        r, c = self.resolution, self.coverage
        out: dict = {"cameras": len(self.scene.cameras), "camera_names": self.scene.camera_names,
                     "seen_by_1": c.fractions[1], "seen_by_2": c.fractions[2], "seen_by_3": c.fractions[3]}
        for k, axis in enumerate("xyz"):
            out[f"fwhm_{axis}_median_mm"] = _median(r.fwhm[:, k])
            out[f"fwhm_{axis}_worst_mm"] = _worst(r.fwhm[:, k])
        out["fwhm_depth_median_mm"] = _median(r.depth)
        out["fwhm_depth_worst_mm"] = _worst(r.depth)
        out["cut_by_box"] = int(np.sum(r.cut))
        out["noise_median"] = _median(r.noise_relative)
        out["noise_worst"] = _worst(r.noise_relative)
        out["in_focus"] = {n: float(np.mean(m)) for n, m in c.in_focus.items()}
        out["seconds_per_iteration"] = self.seconds_per_iteration
        out["points"] = int(len(r.points))
        out["groups"] = len(r.groups)
        out["beta_absolute"] = r.beta
        out["background_level"] = r.level
        out["timings_s"] = dict(self.timings)
        return out

    def volumes(self) -> dict[str, np.ndarray]:
        """name -> (nx, ny, nz) float32: ``coverage`` (cameras that see the voxel),
        ``max_angle`` (degrees) and the resolution maps ``fwhm_x``, ``fwhm_y``, ``fwhm_z``,
        ``fwhm_depth`` (mm) and ``noise`` (relative to the background), interpolated
        trilinearly between the sample points where they form a grid (the default k³), else
        from the nearest sample point; NaN-free (a point outside the support takes its
        nearest neighbour's value)."""
        r = self.resolution
        out = {"coverage": self.coverage.count.astype(np.float32),
               "max_angle": self.coverage.max_angle_deg.astype(np.float32)}
        shape = tuple(self.scene.volume.shape)
        maps = {"fwhm_x": r.fwhm[:, 0], "fwhm_y": r.fwhm[:, 1], "fwhm_z": r.fwhm[:, 2], "fwhm_depth": r.depth,
                "noise": r.noise_relative}
        for name, v in maps.items():
            out[name] = interpolate_points(r.points, v, shape)
        return out


def _filled(points: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` with each NaN replaced by the value of the nearest finite point."""
    v = np.asarray(values, float).copy()
    ok = np.isfinite(v)
    if not ok.any():
        return np.zeros_like(v)
    for i in np.flatnonzero(~ok):
        d = np.sum((points[ok] - points[i]) ** 2, axis=1)
        v[i] = v[ok][int(np.argmin(d))]
    return v


def interpolate_points(points: np.ndarray, values: np.ndarray, shape) -> np.ndarray:
    """A (nx, ny, nz) float32 map of ``values`` at voxel indices ``points``: trilinear on the
    grid they form when they are a full grid (clamped beyond its outer points), else the
    nearest point's value."""
    pts = np.asarray(points)
    v = _filled(pts, values)
    axes = [np.unique(pts[:, k]) for k in range(3)]
    grid_idx = np.stack(np.meshgrid(*(np.arange(s) for s in shape), indexing="ij"), axis=-1).reshape(-1, 3)
    if len(pts) == int(np.prod([len(a) for a in axes])) and all(len(a) >= 2 for a in axes):
        table = np.full([len(a) for a in axes], math.nan)
        for p, val in zip(pts, v):
            table[tuple(int(np.searchsorted(axes[k], p[k])) for k in range(3))] = val
        if np.isfinite(table).all():
            # each voxel's fractional place in the table (clamped beyond its outer points)
            where = np.stack([np.interp(grid_idx[:, k], axes[k], np.arange(len(axes[k]))) for k in range(3)])
            return trilinear(table, where).reshape(shape).astype(np.float32)
    nearest = np.empty(len(grid_idx), int)
    for i in range(0, len(grid_idx), 32768):            # numpy, in slices: no k-d tree (no scipy)
        chunk = grid_idx[i:i + 32768]
        nearest[i:i + 32768] = np.argmin(((chunk[:, None, :] - pts[None, :, :]) ** 2).sum(axis=2), axis=1)
    return v[nearest].reshape(shape).astype(np.float32)


def evaluate(scene: Scene, points=27, blur_pixels: float = 2.0, settings=None, photons=None, progress=None,
             backend: str = "auto", device=None, coverage_of: Coverage | None = None, tradeoff_factors=None,
             **kwargs) -> Evaluation:
    """Coverage and predicted resolution of a set-up, with the time of each phase
    (``build_s``: the operators and the design problem; ``coverage_s``; ``footprints_s``;
    ``responses_s``; ``noise_s``; ``tradeoff_s``; ``iteration_s``: one forward+adjoint of every
    camera).  ``coverage_of``: the scene's ``coverage`` when the caller has it already
    (checked before the work).  ``tradeoff_factors``: also the resolution–noise trade-off at
    the centre for β times these (``tradeoff``; None: not).  ``kwargs`` go to
    ``predict_resolution``."""
    import time
    t0 = time.perf_counter()
    cov = coverage_of if coverage_of is not None else coverage(scene, blur_pixels)
    t_cov = time.perf_counter() - t0
    dp = kwargs.pop("design", None) or design_problem(scene, settings, photons, kwargs.pop("read_noise", 0.0),
                                                      kwargs.pop("background", None), backend, device,
                                                      kwargs.pop("operators", None))
    res = predict_resolution(scene, points, settings, photons, progress, backend, device, design=dp, **kwargs)
    trade = None
    if tradeoff_factors is not None:
        trade = tradeoff(scene, dp, None, tradeoff_factors, known=res, progress=progress)
    per_iteration = time_per_iteration(dp.problem)
    timings = {"build_s": dp.build_s, "coverage_s": t_cov, "footprints_s": res.timings["footprints_s"],
               "responses_s": res.timings["responses_s"], "noise_s": res.timings["noise_s"],
               "tradeoff_s": trade.seconds if trade is not None else 0.0,
               "total_s": time.perf_counter() - t0}
    return Evaluation(scene, cov, res, timings, per_iteration, dict(dp.photons_per_unit), trade)
