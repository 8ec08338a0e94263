"""The reconstruction problem: data terms, camera gains, weights, the support, the
majorizers, and the reduced cost with its gradient and KKT residual.

    F(x) = min_{g >= 0} Σ_c ½‖g_c A_c x − y_c‖²_{W_c} + ν 1ᵀx + R(x)     (x >= 0, x = 0 off the support)

camera ``c`` records ``g_c`` times the model's image; the reference camera's gain is 1 (it
sets the units of ``x``), the others' are eliminated in closed form,
``g_c = y_cᵀW_c A_c x / (A_c x)ᵀW_c A_c x``.  For fixed gains the cost is a quadratic that
majorizes ``F`` (equal at the gains' point), with the diagonal majorizer
``Σ_c g_c² D_c + 36β``, ``D_c = diag(A_cᵀW_cA_c 1)`` kept per camera (and per ordered subset:
``s² diag(A_{c,S}ᵀW_cA_{c,S} 1)``) and recombined when the gains change.  Derivations:
docs/reconstruction.md §1, §2, §4.  The cameras are ``LinearOperator``s; every array lives
on the problem's array back-end (``arrays.py``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ..measurements import CameraMeasurement, MeasurementError, prepare
from ..operators import LinearOperator
from ..scene import ReconstructionSettings, Scene
from ..schema import validate_reconstruction
from ..support import resolve_support
from .arrays import NumpyArrays, arrays_for
from .camera_operators import build_operators
from .regularizer import regularizer_bound


@dataclass
class CameraTerm:
    """One camera's data term ``½‖g A x − y‖²_W``, its arrays on the back-end."""
    name: str
    op: LinearOperator
    y: object                   # image, 0 where the weight is 0
    w: object                   # weights W
    wy: object                  # W y
    ywy: float                  # yᵀW y
    valid: object = None        # 1 where the weight is > 0 (the pixels the gains' sums run over)
    flux: float = 0.0           # Σ y over those pixels: the light this camera recorded
    subsets: list = field(default_factory=list)     # [(A_S, scale s)] with ordered subsets
    D: list = field(default_factory=list)           # diag(AᵀWA1), one per subset (or one)


class ReconstructionProblem:
    """Cameras (``LinearOperator``s volume → image, in the order of ``data``), their
    measurements and the majorizers on one array back-end; evaluates cost and gradient.
    With ``settings.subsets > 1`` each operator must offer ``ordered_subsets(n)``
    (``CameraOperator`` does).  ``support``: a boolean volume of the voxels that may be
    non-zero (None: all; ``set_support`` changes it)."""

    def __init__(self, operators: list[LinearOperator], data: list[CameraMeasurement],
                 settings: ReconstructionSettings, arrays=None, volume_shape=None, support=None):
        self.settings = validate_reconstruction(settings)
        if not operators:
            raise MeasurementError("no cameras to reconstruct from")
        self.arrays = a = arrays or NumpyArrays(np.float64)
        self.volume_shape = tuple(volume_shape or operators[0].domain_shape)
        self.n_subsets = self.settings.subsets
        self.cams = [self._term(op, m) for op, m in zip(operators, data)]
        self.data = list(data)
        self.names = [c.name for c in self.cams]
        self.ref = self._reference(self.settings.reference_camera)
        self.anchor = self._anchor()
        self._zero = a.zeros(self.volume_shape)
        self.ready = False                        # set by setup_majorizers()
        self.initial_gains: list[float] = [1.0] * len(self.cams)
        self._inverse: dict = {}                  # subset -> (gains, inverse majorizer)
        self.coverage: dict = {}                  # camera -> fraction of voxels it sees
        self.measurements: dict = {}              # camera -> CameraMeasurement.summary()
        self.relative_settings: dict | None = None
        self.support_info: dict = {"mode": "none"}
        self.set_support(support)

    def _term(self, op, m: CameraMeasurement) -> CameraTerm:
        a = self.arrays
        if tuple(op.domain_shape) != self.volume_shape:
            raise ValueError(f"camera {m.name!r}: volume shape {tuple(op.domain_shape)} != {self.volume_shape}")
        if tuple(m.image.shape) != tuple(op.range_shape):
            raise MeasurementError(f"camera {m.name!r}: image {m.image_source} is {m.image.shape}, "
                                   f"the camera gives {tuple(op.range_shape)}")
        w = np.asarray(m.weights, np.float64)
        y = np.where(w > 0, np.asarray(m.image, np.float64), 0.0)
        term = CameraTerm(m.name, op, a.put(y), a.put(w), a.put(w * y), float(np.sum(w * y * y)),
                          a.put((w > 0).astype(np.float64)), float(np.sum(y)))
        if self.n_subsets > 1:
            if not hasattr(op, "ordered_subsets"):
                raise ValueError(f"camera {m.name!r}: this operator has no angular cells to split")
            term.subsets = op.ordered_subsets(self.n_subsets)
        return term

    def _reference(self, name) -> int:
        """Index of the reference camera (gain 1): ``reference_camera``, else the first."""
        if name is None:
            return 0
        if name not in self.names:
            raise MeasurementError(f"reconstruction.reference_camera = {name!r}: no camera of this reconstruction "
                                   f"has that name (cameras with images: {self.names}); name one of them, or "
                                   f"leave it out for the first")
        return self.names.index(name)

    def _anchor(self) -> int:
        """The camera whose gain is held at 1 while solving: the one with the most
        information about the scale (largest ``yᵀWy``, the sum of its pixels' SNR²).  Only
        the anchor's term resists the regulariser's pull toward a smaller ``x`` (the other
        terms are scale-free), so anchoring a dim camera would shrink the volume and, with
        it, smooth it far more than β says; the result is then given in the reference
        camera's units (``to_reference``)."""
        if not self.settings.estimate_gains:
            return self.ref
        return int(np.argmax([c.ywy for c in self.cams]))

    def _gain(self, c: CameraTerm, p) -> float:
        """``g = Σ y / Σ p`` over the camera's weighted pixels (0 where undefined): the light it
        recorded over the light the model predicts (``gain_estimator = "least_squares"``:
        ``yᵀWp / pᵀWp``, the cost's minimiser over ``g``).  Flux by default: wherever the
        prediction is smoother than the data (a grid coarser than the flame, the
        regulariser) ``yᵀWp > pᵀWp`` and the least-squares ratio comes out high (12 % at 24³ on tracer
        images); sums are blind to blur and their noise has zero mean (docs §2)."""
        a = self.arrays
        if self.settings.gain_estimator == "least_squares":       # the cost's own minimiser over g
            predicted = a.wcost(p, 1.0, 0.0, c.y, c.w)
            g = a.dot(c.wy, p) / predicted if predicted > 0 else 0.0
        else:
            predicted = a.dot(c.valid, p)
            g = c.flux / predicted if predicted > 0 else 0.0
        return max(g, 0.0) if math.isfinite(g) else 0.0

    def fitted_gains(self, P) -> list[float]:
        """Every camera's gain for projections ``P``, the anchor's too."""
        return [self._gain(c, p) for c, p in zip(self.cams, P)]

    def to_reference(self, P) -> tuple[float, list[float]]:
        """``(s, gains)`` for projections ``P`` of an iterate ``x``: the volume in the reference
        camera's units is ``s x`` and the gains relative to the reference are ``ĝ_c / s``, with
        ``ĝ_c`` every camera's closed-form gain at ``x`` (the anchor's too) and ``s = ĝ_ref``.
        The regulariser shrinks ``x`` (as any Tikhonov term shrinks an amplitude that only the
        data hold); refitting the scale to the reference camera's own data takes that
        shrinkage out of what is reported, while the shape is the regularised one."""
        if not self.settings.estimate_gains:
            return 1.0, [1.0] * len(self.cams)
        g = self.fitted_gains(P)
        s = g[self.ref]
        if not s > 0:                 # the reference camera's image does not fit at all: keep anchor units
            return 1.0, self.gains(P)
        return s, [gi / s for gi in g]

    # -- support ------------------------------------------------------------------
    def set_support(self, support, info: dict | None = None):
        """Hold the voxels where ``support`` is False at zero (None: every voxel free)."""
        if support is None:
            free = np.ones(self.volume_shape, bool)
        else:
            free = np.asarray(support, bool)
            if free.shape != self.volume_shape:
                raise ValueError(f"support has shape {free.shape}, expected {self.volume_shape}")
        self.support = free
        self.free = self.arrays.put(free.astype(np.float64))
        n = int(free.sum())
        self.support_info = (info or {"mode": "none" if support is None else "given"}) | {
            "voxels": n, "fraction": n / free.size}
        self._inverse = {}

    # -- majorizers ---------------------------------------------------------------
    def setup_majorizers(self):
        """``D_c`` per camera (and subset) from one forward and one adjoint of a volume of
        ones per camera (and subset), and the starting gains (``initial_gains``)."""
        a = self.arrays
        ones = a.put(np.ones(self.volume_shape))
        uniform = []                                   # (Σ y, Σ A1) per camera
        for c in self.cams:
            ops = [(c.op, 1.0)] if self.n_subsets == 1 else c.subsets
            c.D, p1 = [], None
            for op, s in ops:
                p = a.forward(op, ones)
                c.D.append(a.scale(s * s, a.adjoint(op, a.mul(c.w, p))))
                p1 = p if p1 is None else a.add(p1, p)  # the subsets add up to the camera
            dh = np.sum([np.asarray(a.get(d), np.float64) for d in c.D], axis=0)
            self.coverage[c.name] = float(np.mean(dh > 1e-3 * dh.max())) if dh.max() > 0 else 0.0
            uniform.append((c.flux, a.dot(c.valid, p1)))
        self.initial_gains = self._uniform_gains(uniform)
        self._inverse = {}
        self.ready = True

    def _uniform_gains(self, uniform) -> list[float]:
        """The gains at ``x ∝ 1`` (the scale fitted to the anchor camera): where ``A x = 0``
        (the start, ``x = 0``) the closed form is undefined and these stand in."""
        if not self.settings.estimate_gains:
            return [1.0] * len(self.cams)
        yp, pp = uniform[self.anchor]
        alpha = yp / pp if pp > 0 else 0.0
        gains = []
        for i, (yp_c, pp_c) in enumerate(uniform):
            g = 1.0 if i == self.anchor else (yp_c / (alpha * pp_c) if alpha > 0 and pp_c > 0 else 1.0)
            gains.append(g if math.isfinite(g) and g > 0 else 1.0)
        return gains

    def majorizer(self, gains=None, subset: int = 0):
        """``Σ_c g_c² D_c`` (of ``subset``) on the back-end; default gains: ``initial_gains``."""
        if not self.ready:
            self.setup_majorizers()
        a = self.arrays
        gains = self.initial_gains if gains is None else gains
        total = None
        for c, g in zip(self.cams, gains):
            if g == 0:
                continue
            total = a.scale(g * g, c.D[subset]) if total is None else a.lincomb(1.0, total, g * g, c.D[subset])
        return a.zeros(self.volume_shape) if total is None else total

    def inverse_majorizer(self, gains, subset: int = 0):
        """``free / (Σ_c g_c² D_c + 36β)``, recomputed only when the gains change."""
        key = tuple(float(g) for g in gains)
        cached = self._inverse.get(subset)
        if cached is None or cached[0] != key:
            inv = self.arrays.inv_majorizer(self.majorizer(key, subset), regularizer_bound(self.settings.beta),
                                            self.free)
            self._inverse[subset] = cached = (key, inv)
        return cached[1]

    def data_curvature(self) -> float:
        """Median, over the voxels seen and free, of the data majorizer ``Σ_c g_c² D_c`` at the
        starting gains (averaged over the subsets): the scale to set β against (the
        regulariser's curvature bound is ``36β``)."""
        if not self.ready:
            self.setup_majorizers()
        D = np.mean([np.asarray(self.arrays.get(self.majorizer(None, n)), np.float64)
                     for n in range(self.n_subsets)], axis=0)
        sel = (D > 0) & self.support
        if not sel.any():
            sel = D > 0
        return float(np.median(D[sel])) if sel.any() else 0.0

    def retune(self, **changes):
        """Change β, ν, ψ, δ or the gain switch without recomputing ``D``."""
        if "subsets" in changes and changes["subsets"] != self.n_subsets:
            raise ValueError("the number of subsets is fixed when the problem is built")
        self.settings = validate_reconstruction(dataclasses.replace(self.settings, **changes))
        if "reference_camera" in changes or "estimate_gains" in changes:
            self.ref = self._reference(self.settings.reference_camera)
            anchor = self._anchor()
            if anchor != self.anchor and self.ready:
                self.anchor = anchor
                self.setup_majorizers()           # the starting gains are relative to the anchor
            self.anchor = anchor
        self._inverse = {}
        return self

    def info(self) -> dict:
        med = self.data_curvature()
        s = self.settings
        return {"median_D": med, "regularizer_bound": regularizer_bound(s.beta),
                "beta_over_median_D": s.beta / med if med else None,
                "voxels_seen": self.coverage, "relative_settings": self.relative_settings,
                "reference_camera": self.names[self.ref], "anchor_camera": self.names[self.anchor],
                "initial_gains": dict(zip(self.names, self.initial_gains)),
                "support": self.support_info, "warnings": self.warnings()}

    def warnings(self) -> list[str]:
        """What makes this problem degenerate, for report.json (``problem.warnings``): the
        measurements' warnings (NaN pixels, a camera with no positive pixel) and cameras
        that see no voxel of the volume (their data give nothing)."""
        out = [w for m in self.data for w in m.warnings]
        out += [f"camera {name!r} sees no voxel of the volume (its field of view misses it): its data "
                f"give nothing; aim it at the volume (look_at)" for name, seen in self.coverage.items() if seen == 0]
        return out

    # -- pieces ---------------------------------------------------------------------
    def project(self, x, subset=None):
        """``[A_c x]`` (with ``subset``: ``[s A_{c,S} x]``)."""
        a = self.arrays
        if subset is None:
            return [a.forward(c.op, x) for c in self.cams]
        return [a.scale(s, a.forward(op, x)) for c in self.cams for op, s in [c.subsets[subset]]]

    def zero_images(self):
        return [self.arrays.zeros(c.op.range_shape) for c in self.cams]

    def gains(self, P) -> list[float]:
        """``g_c = Σ y_c / Σ p_c`` (``_gain``; the anchor camera: 1; where ``p_c = 0``:
        ``initial_gains``)."""
        if not self.settings.estimate_gains:
            return [1.0] * len(self.cams)
        if not self.ready:
            self.setup_majorizers()
        out = []
        for i, (c, p) in enumerate(zip(self.cams, P)):
            if i == self.anchor:
                out.append(1.0)
                continue
            g = self._gain(c, p)
            out.append(g if g > 0 else self.initial_gains[i])
        return out

    def cost(self, x, P, gains=None) -> float:
        """``F(x)`` from the projections ``P = project(x)``."""
        a, s = self.arrays, self.settings
        gains = self.gains(P) if gains is None else gains
        data = sum(0.5 * a.wcost(p, g, 1.0, c.y, c.w) for c, p, g in zip(self.cams, P, gains))
        return data + s.l1 * a.total(x) + a.reg_value(x, s.beta, s.potential, s.delta)

    def data_gradient(self, P, gains, subset=None):
        """``Σ_c g_c A_cᵀW_c(g_c p_c − y_c)`` (with ``subset``: ``Σ_c s A_{c,S}ᵀ(…)``)."""
        a = self.arrays
        parts = []
        for c, p, g in zip(self.cams, P, gains):
            r = a.wresid(p, g * g, g, c.w, c.wy)
            if subset is None:
                parts.append(a.adjoint(c.op, r))
            else:
                op, s = c.subsets[subset]
                parts.append(a.scale(s, a.adjoint(op, r)))
        return _total(a, parts)

    def regularizer_gradient(self, x):
        """``∇R(x)`` (a shared zero volume when β = 0)."""
        s = self.settings
        return self.arrays.reg_grad(x, s.beta, s.potential, s.delta) if s.beta else self._zero

    def gradient(self, x) -> np.ndarray:
        """Host ``∇F(x)`` of the reduced cost without the ℓ1 term (tests, KKT)."""
        a = self.arrays
        xd = a.put(x)
        P = self.project(xd)
        g = a.add(self.data_gradient(P, self.gains(P)), self.regularizer_gradient(xd))
        return np.asarray(a.get(g), np.float64)

    def evaluate(self, x) -> tuple[float, dict]:
        """``(F(x), gains)`` for a host volume (anchor units: the anchor's gain is 1)."""
        xd = self.arrays.put(x)
        P = self.project(xd)
        gains = self.gains(P)
        return self.cost(xd, P, gains), dict(zip(self.names, gains))

    def kkt_residual(self, x) -> dict:
        """KKT of ``min F(x) + ν1ᵀx, x >= 0`` over the free voxels (the others are fixed at 0):
        ``g = ∇F + ν``; ``g_j = 0`` where ``x_j > 0``, ``g_j >= 0`` where ``x_j = 0``.  Returns the
        worst violation relative to ``max|g(0)|`` (the gradient scale at the start) and its parts."""
        x = np.asarray(x, np.float64)
        free = self.support
        g = self.gradient(x) + self.settings.l1
        g0 = self.gradient(np.zeros(self.volume_shape)) + self.settings.l1
        scale = float(np.max(np.abs(g0[free]))) if free.any() else 1.0
        scale = scale or 1.0
        pos, zero = (x > 0) & free, (x <= 0) & free
        stationarity = float(np.max(np.abs(g[pos]))) if pos.any() else 0.0
        dual = float(max(0.0, -np.min(g[zero]))) if zero.any() else 0.0
        return {"relative": max(stationarity, dual) / scale, "stationarity": stationarity / scale,
                "dual_feasibility": dual / scale, "complementarity": float(np.max(np.abs(x * g)[free])) / scale,
                "scale": scale}


def _total(a, parts):
    """``parts[0] + parts[1] + …`` on the back-end, in order."""
    total = parts[0]
    for p in parts[1:]:
        total = a.add(total, p)
    return total


def build_problem(scene: Scene, images: dict, weights: dict | None = None,
                  settings: ReconstructionSettings | None = None, backend: str = "opencl", device=None,
                  operators: dict | None = None, bayer: dict | None = None, allow_negative: bool = True,
                  arrays=None, relative: bool = True, noise_weights: bool = True) -> ReconstructionProblem:
    """Validate the data (``measurements.prepare``) and set up the problem on a back-end.
    ``images`` maps camera names to arrays or to ``CameraMeasurement`` (from
    ``load_measurements``); only those cameras are used, in scene order.  ``operators``:
    camera name -> ``LinearOperator`` (default ``build_operators``).  ``relative``: read β
    and ν in units of the data curvature ``median(D)`` (so β = 1e-3 means a regulariser
    bound of 3.6% of the typical data curvature, whatever the image units).  The support
    (``settings.support``: "auto", "none" or a volume file) is set here (``support.py``).
    ``noise_weights``: pixel weights from each camera's noise model, times ``weights``
    (``measurements.prepare``; False: ``weights`` alone, default 1)."""
    settings = validate_reconstruction(settings or scene.reconstruction)
    if images and all(isinstance(v, CameraMeasurement) for v in images.values()):
        if weights:
            raise ValueError("weights come with CameraMeasurement objects; do not pass them twice")
        data = {n: images[n] for n in scene.camera_names if n in images}
        unknown = [n for n in images if n not in scene.camera_names]
        if unknown:
            raise MeasurementError(f"images for unknown camera(s) {unknown}; the scene has {scene.camera_names}")
    else:
        data = prepare(scene, images, weights, bayer, allow_negative, noise_weights=noise_weights)
    names = list(data)
    ref = settings.reference_camera
    if ref is not None and ref not in names:         # before the (costly) operators are built
        where = ("has no image in this reconstruction" if ref in scene.camera_names
                 else f"is not a camera of the scene (cameras: {scene.camera_names})")
        raise MeasurementError(f"reconstruction.reference_camera = {ref!r} {where}; name one of the cameras with "
                               f"images {names}, or leave it out for the first")
    if operators is None:
        operators = build_operators(scene, names, backend, device, settings.subsets)
    missing = [n for n in names if n not in operators]
    if missing:
        raise ValueError(f"no operator for camera(s) {missing}")
    ops = [operators[n] for n in names]
    problem = ReconstructionProblem(ops, [data[n] for n in names], settings, arrays_for(backend, ops, arrays),
                                    tuple(scene.volume.shape))
    problem.measurements = {n: d.summary() for n, d in data.items()}
    resolve_support(scene, problem)          # before β: median(D) is taken over the free voxels
    if relative:
        med = problem.data_curvature()
        problem.relative_settings = {"beta": settings.beta, "l1": settings.l1, "median_D": med}
        problem.retune(beta=settings.beta * med, l1=settings.l1 * med)
    return problem
