"""The reconstruction problem: data terms, camera gains, weights, the support, the
majorizers, and the reduced cost with its gradient and KKT residual.

    F(x) = min_{g >= 0, Σ_c a_c g_c = 1} Σ_c ½‖g_c A_c x − y_c‖²_{W_c} + ν 1ᵀx + R(x)
           (x >= 0, x = 0 off the support)

Camera ``c`` records ``g_c`` times the model's image.  While solving, the scale is held
by every camera through the condition ``Σ_c a_c g_c = 1`` (``a_c`` from each camera's
information and starting gain), under which the gains are a closed form
(``scale_gains``); results are refitted to the reference camera, whose gain is then 1
(``to_reference``).  For fixed gains the cost is a quadratic that majorizes ``F``
(equal at the gains' point), with the diagonal majorizer ``Σ_c g_c² D_c + 36β``,
``D_c = diag(A_cᵀW_cA_c 1)`` kept per camera (and per ordered subset:
``s² diag(A_{c,S}ᵀW_cA_{c,S} 1)``) and recombined when the gains change.  Derivations:
docs/reconstruction.md §1, §2, §4, §5c.  The cameras are ``LinearOperator``s; every array
lives on the problem's array back-end (``arrays.py``).
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..measurements.images import CameraMeasurement, MeasurementError, prepare
from ..measurements.support import resolve_support
from ..model.operators import LinearOperator
from ..scene.scene import ReconstructionSettings, Scene
from ..scene.schema import validate_reconstruction
from .arrays import NumpyArrays, arrays_for
from .camera_operators import build_operators
from .regularizer import regularizer_bound

#: the percentile of the first step that ``volume_level`` takes (a high one: δ is set against
#: the flame's bright part, and the top 1 % of the voxels keeps a few stray ones out)
LEVEL_PERCENTILE = 99.0
#: a relative β below this is warned about: old scene files held β relative to median(D) (10⁻³)
WEAK_PRIOR = 0.01


class SettingsWarning(UserWarning):
    """A reconstruction setting that is valid but very likely not what was meant."""


@dataclass
class CameraTerm:
    """One camera's data term ``½‖g A x − y‖²_W``, its arrays on the back-end."""
    name: str
    op: LinearOperator
    y: object                   # image, 0 where the weight is 0
    w: object                   # weights W
    wy: object                  # W y
    ywy: float                  # yᵀW y
    subsets: list = field(default_factory=list)     # [(A_S, scale s)] with ordered subsets
    D: list = field(default_factory=list)           # diag(AᵀWA1), one per subset (or one)
    sensitivity: object = None                      # AᵀV (host), see ReconstructionProblem.sensitivity
    valid: object = None                            # V: 1 where the weight is > 0 (flux_gains)
    light: float = 0.0                              # Σ V y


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
        self.scale_weights = self._scale_weights()
        self.scale_coefficients = list(self.scale_weights)     # a_c = w_c / g⁰_c, set with the starting gains
        self._zero = a.zeros(self.volume_shape)
        self.ready = False                        # set by setup_majorizers()
        self.initial_gains: list[float] = [1.0] * len(self.cams)
        self._inverse: dict = {}                  # subset -> (gains, inverse majorizer)
        self.coverage: dict = {}                  # camera -> fraction of voxels it sees
        self.measurements: dict = {}              # camera -> CameraMeasurement.summary()
        self.operator_choices: dict = {}          # camera -> {"backend", "reason"} (build_problem)
        self.relative_settings: dict | None = None
        self.setting_warnings: list[str] = []     # set_relative's (a β far below any useful one)
        self.support_info: dict = {"mode": "none"}
        self._hull: np.ndarray | None = None      # support.lit_hull, for data_curvature
        self._start_D: np.ndarray | None = None   # Σ g⁰² D on the host (``_start_majorizer``)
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
        term = CameraTerm(m.name, op, a.put(y), a.put(w), a.put(w * y), float(np.sum(w * y * y)))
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

    def _scale_weights(self) -> np.ndarray:
        """The weights ``w_c`` of the scale condition ``Σ_c (w_c / g⁰_c) g_c = 1``: each camera's
        information about a common scale, ``yᵀWy`` less its count of weighted pixels (the
        noise's share), normalised.  Fixing one camera's gain instead (``g_ref = 1``) leaves
        only that camera's term to resist the regulariser's pull toward a smaller ``x``
        (every other term is scale-free); with the condition every camera resists, and
        with these weights as much as with known gains (docs/reconstruction.md §1).  An image
        weighted by the noise floor (a computed image, ``noise.FLOOR_PHOTONS``) has no such
        noise in it: its ``yᵀWy`` is all information, else a camera of more pixels would
        count for less."""
        if not self.settings.estimate_gains:
            return np.ones(len(self.cams)) / len(self.cams)
        info = []
        for c, m in zip(self.cams, self.data):
            noise = getattr(m, "noise", None)
            n = 0.0 if noise is not None and noise.floor else float(np.count_nonzero(np.asarray(self.arrays.get(c.w))))
            info.append(max(c.ywy - n, 1e-2 * c.ywy, 0.0))
        w = np.asarray(info, np.float64)
        return w / w.sum() if w.sum() > 0 else np.ones(len(self.cams)) / len(self.cams)

    def flux_gains(self, P) -> list[float]:
        """Every camera's gain as the ratio of its recorded light to the model's, over its
        weighted pixels: ``Σ_i V_i y_i / Σ_i V_i p_i`` (0 where that is not positive)."""
        a = self.arrays
        out = []
        for c, p in zip(self.cams, P):
            if c.valid is None:
                valid = (np.asarray(a.get(c.w)) > 0).astype(np.float64)
                c.valid = a.put(valid)
                c.light = float(np.sum(valid * np.asarray(a.get(c.y), np.float64)))
            model = a.dot(c.valid, p)
            g = c.light / model if model > 0 else 0.0
            out.append(g if math.isfinite(g) and g > 0 else 0.0)
        return out

    def to_reference(self, P) -> tuple[float, list[float]]:
        """``(s, gains)`` for projections ``P`` of an iterate ``x``: the volume in the reference
        camera's units is ``s x`` and the gains relative to the reference are ``ĝ_c / s``, with
        ``ĝ_c`` every camera's light ratio at ``x`` (``flux_gains``) and ``s = ĝ_ref``.
        Refitting the scale to the reference camera takes the regulariser's shrinkage of
        the amplitude out of what is reported (the shape is the regularised one); light
        ratios rather than the cost's weighted fits, because the model keeps every image's
        sum exactly (docs/model.md) while the coarse grid's blur, which a weighted fit
        reads as a lower or higher gain (4.5 % on the demo's set-up), moves light around
        inside the image only."""
        if not self.settings.estimate_gains or len(self.cams) == 1:
            return 1.0, [1.0] * len(self.cams)        # one camera: its gain is 1 under the condition
        g = self.flux_gains(P)
        s = g[self.ref]
        if not s > 0:                 # the reference camera's image does not fit at all: keep the solver's units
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
        for c in self.cams:
            ops = [(c.op, 1.0)] if self.n_subsets == 1 else c.subsets
            c.D = [a.scale(s * s, a.adjoint(op, a.mul(c.w, a.forward(op, ones)))) for op, s in ops]
            dh = np.sum([np.asarray(a.get(d), np.float64) for d in c.D], axis=0)
            self.coverage[c.name] = float(np.mean(dh > 1e-3 * dh.max())) if dh.max() > 0 else 0.0
        self.initial_gains = self._flux_gains()
        self.scale_coefficients = [w / g for w, g in zip(self.scale_weights, self.initial_gains)]
        self._inverse = {}
        self._start_D = None
        self.ready = True

    def sensitivity(self, i: int) -> np.ndarray:
        """Camera ``i``'s ``Aᵀ V`` (``V`` its weighted pixels): how much of its image a unit of
        emission in each voxel reaches (host float64; cached, the support uses it too)."""
        c = self.cams[i]
        if c.sensitivity is None:
            a = self.arrays
            valid = a.put((np.asarray(a.get(c.w)) > 0).astype(np.float64))
            c.sensitivity = np.asarray(a.get(a.adjoint(c.op, valid)), np.float64)
        return np.asarray(c.sensitivity)

    def _flux_gains(self) -> list[float]:
        """Starting gains, where ``A x = 0`` (``x = 0``) leaves the closed form undefined: each
        camera's recorded light over its sensitivity to the voxels every camera sees,
        ``Σ_i y_ci / median(A_cᵀV_c)`` (their information-weighted log mean scaled to 0).
        Light and sensitivity do not depend on the weights, so the strongly weighted dark
        background (1/read²) cannot tip them as it tips a weighted fit of a uniform volume
        (which started the plenoptic camera of the demo's set-up at 39× its gain)."""
        if not self.settings.estimate_gains:
            return [1.0] * len(self.cams)
        sens = [self.sensitivity(i) for i in range(len(self.cams))]
        common = self.support.copy()
        for sv in sens:
            common &= (sv > 0.1 * sv.max()) if sv.max() > 0 else np.zeros_like(common)
        flux = []
        for c, sv in zip(self.cams, sens):
            y = np.asarray(self.arrays.get(c.y), np.float64)
            level = float(np.median(sv[common])) if common.any() else 0.0
            flux.append(float(np.sum(y)) / level if level > 0 else 0.0)
        ok = [f > 0 and math.isfinite(f) for f in flux]
        if not any(ok):
            return [1.0] * len(self.cams)
        w = self.scale_weights * np.asarray(ok)
        mean = float(np.sum(w * np.log([f if o else 1.0 for f, o in zip(flux, ok)])) / w.sum())
        return [f / math.exp(mean) if o else 1.0 for f, o in zip(flux, ok)]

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

    def _start_majorizer(self) -> tuple[np.ndarray, np.ndarray]:
        """(``Σ_c g⁰_c² D_c`` averaged over the subsets, host float64; the voxels to take its
        statistics over: the free ones where the light is, ``support.lit_hull``, else all
        seen free voxels, else all seen)."""
        if not self.ready:
            self.setup_majorizers()
        if self._start_D is None:            # read from the device once per set of majorizers
            self._start_D = np.mean([np.asarray(self.arrays.get(self.majorizer(None, n)), np.float64)
                                     for n in range(self.n_subsets)], axis=0)
        D = self._start_D
        if self._hull is None:
            from ..measurements.support import lit_hull
            self._hull = lit_hull(self)
        for sel in ((D > 0) & self.support & self._hull, (D > 0) & self.support, D > 0):
            if sel.any():
                return D, sel
        return D, D > 0

    def data_curvature(self) -> float:
        """Median of the data majorizer ``Σ_c g_c² D_c`` at the starting gains (averaged over the
        subsets) over the voxels where the light is (``_start_majorizer``): the scale to set β
        against (the regulariser's bound is ``36β``)."""
        D, sel = self._start_majorizer()
        return float(np.median(D[sel])) if sel.any() else 0.0

    def volume_level(self) -> float:
        """A level of the volume in the solver's units from the data alone, to read a relative
        β and δ against: the ``LEVEL_PERCENTILE`` percentile, over the voxels of ``data_curvature``,
        of the first majorize-minimize step from 0 without the prior,
        ``Σ_c g⁰_c A_cᵀW_c y_c / Σ_c g⁰_c² D_c`` — a weighted mean of the emission along each
        voxel's rays, so it follows the images' units and not the grid (one adjoint per
        camera, at set-up; fixed before the first iteration, so the cost FISTA minimizes is
        one fixed function; docs/reconstruction.md §2b)."""
        D, sel = self._start_majorizer()
        if not sel.any():
            return 0.0
        a = self.arrays
        back = -np.asarray(a.get(self.data_gradient(self.zero_images(), self.initial_gains)), np.float64)
        step = np.maximum(back[sel], 0.0) / D[sel]
        return float(np.percentile(step, LEVEL_PERCENTILE))

    def retune(self, **changes):
        """Change β, ν, ψ, δ or the gain switch without recomputing ``D``."""
        if "subsets" in changes and changes["subsets"] != self.n_subsets:
            raise ValueError("the number of subsets is fixed when the problem is built")
        self.settings = validate_reconstruction(dataclasses.replace(self.settings, **changes))
        if "reference_camera" in changes or "estimate_gains" in changes:
            self.ref = self._reference(self.settings.reference_camera)
            self.scale_weights = self._scale_weights()
            if self.ready:
                self.setup_majorizers()           # the starting gains follow the scale condition
        self._inverse = {}
        return self

    def info(self) -> dict:
        med = self.data_curvature()
        s = self.settings
        return {"median_D": med, "regularizer_bound": regularizer_bound(s.beta),
                "beta_over_median_D": s.beta / med if med else None,
                "voxels_seen": self.coverage, "relative_settings": self.relative_settings,
                "reference_camera": self.names[self.ref],
                "scale_weights": dict(zip(self.names, self.scale_weights.tolist())),
                "initial_gains": dict(zip(self.names, self.initial_gains)),
                "support": self.support_info, "warnings": self.warnings(),
                "operators": self.operator_choices, "compute": self._compute()}

    def _compute(self) -> dict:
        """The device the solver's arrays live on, or the host (and why)."""
        from ..model.backends.opencl import HOST, in_use
        queue = getattr(self.arrays, "queue", None)
        if queue is not None:
            return in_use(queue=queue)
        used = in_use()
        if used["device"] == HOST:
            return used
        return {"device": HOST, "why": "the cameras' operators and the solver's arrays run on the host (the "
                                       "back-end's choice: assembled matrices with scipy, or the reference)"}

    def warnings(self) -> list[str]:
        """What makes this problem degenerate, for report.json (``problem.warnings``): the
        measurements' warnings (NaN pixels, a camera with no positive pixel), the support's
        (none or very few voxels free) and cameras that see no voxel of the volume (their
        data give nothing)."""
        out = [w for m in self.data for w in m.warnings]
        out += list(self.support_info.get("warnings", []))
        out += self.setting_warnings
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
        """The gains that minimize the cost for projections ``P`` under the scale condition
        ``Σ_c a_c g_c = 1`` (``scale_gains``); where ``p_c = 0``: ``initial_gains``."""
        if not self.settings.estimate_gains:
            return [1.0] * len(self.cams)
        if not self.ready:
            self.setup_majorizers()
        a = self.arrays
        yp = [a.dot(c.wy, p) for c, p in zip(self.cams, P)]
        pp = [a.wcost(p, 1.0, 0.0, c.y, c.w) for c, p in zip(self.cams, P)]
        return scale_gains(yp, pp, self.scale_coefficients, self.initial_gains)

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
        """``(F(x), gains)`` for a host volume (the solver's units, under the scale condition)."""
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


def scale_gains(yp, pp, coef, fallback) -> list[float]:
    """``argmin_{g >= 0} Σ_c ½(g_c² pp_c − 2 g_c yp_c)`` subject to ``Σ_c coef_c g_c = 1``: a convex
    quadratic on a plane, in closed form, ``g_c = (yp_c − λ coef_c) / pp_c`` with λ from the
    condition; gains that come out negative are set to 0 and the rest solved again.
    Cameras with ``pp_c = 0`` (``p_c = 0``: the start) keep ``fallback_c``, the rest meet
    what is left of the condition."""
    n = len(yp)
    out = [0.0] * n
    free, budget = [], 1.0
    for c in range(n):
        if not (pp[c] > 0 and math.isfinite(pp[c]) and math.isfinite(yp[c])):
            out[c] = float(fallback[c])
            budget -= coef[c] * out[c]
        else:
            free.append(c)
    while free:
        s_ay = sum(coef[c] * yp[c] / pp[c] for c in free)
        s_aa = sum(coef[c] * coef[c] / pp[c] for c in free)
        lam = (s_ay - budget) / s_aa if s_aa > 0 else 0.0
        g = {c: (yp[c] - lam * coef[c]) / pp[c] for c in free}
        negative = [c for c in free if g[c] < 0]
        if not negative:
            for c in free:
                out[c] = float(g[c])
            break
        free = [c for c in free if c not in negative]
    return out


def _total(a, parts):
    """``parts[0] + parts[1] + …`` on the back-end, in order."""
    total = parts[0]
    for p in parts[1:]:
        total = a.add(total, p)
    return total


def build_problem(scene: Scene, images: dict, weights: dict | None = None,
                  settings: ReconstructionSettings | None = None, backend: str = "auto", device=None,
                  operators: dict | None = None, bayer: dict | None = None, allow_negative: bool = True,
                  arrays=None, relative: bool = True, noise_weights: bool = True,
                  assembly_cache=None) -> ReconstructionProblem:
    """Validate the data (``measurements.prepare``) and set up the problem on a back-end.
    ``images`` maps camera names to arrays or to ``CameraMeasurement`` (from
    ``load_measurements``); only those cameras are used, in scene order.  ``operators``:
    camera name -> ``LinearOperator`` (default ``build_operators``).  ``relative``: read β
    and ν in units of the data curvature ``median(D)`` (so β = 1e-3 means a regulariser
    bound of 3.6% of the typical data curvature, whatever the image units).  The support
    (``settings.support``: "auto", "none" or a volume file) is set here (``support.py``).
    ``noise_weights``: pixel weights from each camera's noise model, times ``weights``
    (``measurements.prepare``; False: ``weights`` alone, default 1).  ``assembly_cache``: the
    folder of assembled matrices (``assembled.AssemblyCache.of``: None the default, False none)."""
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
        operators = build_operators(scene, names, backend, device, settings.subsets, settings.iterations,
                                    cache=assembly_cache)
    missing = [n for n in names if n not in operators]
    if missing:
        raise ValueError(f"no operator for camera(s) {missing}")
    ops = [operators[n] for n in names]
    problem = ReconstructionProblem(ops, [data[n] for n in names], settings, arrays_for(backend, ops, arrays),
                                    tuple(scene.volume.shape))
    problem.measurements = {n: d.summary() for n, d in data.items()}
    problem.operator_choices = {n: getattr(operators[n], "choice", None) for n in names}
    resolve_support(scene, problem)          # before β: median(D) is taken over the free voxels
    if relative:
        set_relative(problem, settings)
    return problem


def set_relative(problem: ReconstructionProblem, settings: ReconstructionSettings):
    """Read ``settings``' β, ν and δ as relative (``build_problem(relative=True)``): the cost uses
    ``β / level²``, ``ν·median(D)·level`` and, for the edge-preserving potentials, ``δ·level``, with
    ``level`` the flame's level in the volume's units (``volume_level``).  β so read is the
    weight of a prior on the flame itself (neighbour differences of about ``level / √β``), the
    same whatever the cameras: a camera added adds data and never a heavier penalty
    (docs/reconstruction.md §2b); none of them depends on the images' units."""
    med = problem.data_curvature()
    level = problem.volume_level()
    if 0 < settings.beta < WEAK_PRIOR:
        why = (f"reconstruction.beta = {settings.beta:g} is a very weak prior (neighbour voxels may differ by "
               f"{1 / math.sqrt(settings.beta):.0f}× the flame's level); beta is relative to the flame's level "
               f"(default 1): a value from an older scene file, relative to the data curvature, is about 10³ "
               f"times too small")
        warnings.warn(why, SettingsWarning, stacklevel=3)
        problem.setting_warnings.append(why)
    changes: dict = {"beta": settings.beta / level ** 2 if level > 0 else 0.0, "l1": settings.l1 * med * level}
    problem.relative_settings = {"beta": settings.beta, "l1": settings.l1, "median_D": med, "level": level}
    if settings.potential != "quadratic":
        problem.relative_settings["delta"] = settings.delta
        if level > 0:
            changes["delta"] = settings.delta * level
    # the absolute weights follow the data's units (with inverse-variance weights they can be
    # far beyond the scene file's range); the relative ones were checked
    problem.settings = dataclasses.replace(problem.settings, **changes)
    problem._inverse = {}
