"""The reconstruction problem: data terms, camera gains, weights, the regulariser, the
majorizers, and the reduced cost with its gradient and KKT residual.

    F(x) = min_γ Σ_c ½‖A_c x − γ_c y_c‖²_{W_c} + ν 1ᵀx + R(x)        (x >= 0)

with the gains in closed form, ``γ_c = y_cᵀW_c A_c x / y_cᵀW_c y_c`` (camera 1: 1), and
the diagonal majorizer ``D + 36β`` of ``∇²F``, ``D = diag(Σ_c A_cᵀW_cA_c 1)`` (with
ordered subsets one per subset, ``s² diag(A_{c,S}ᵀW_cA_{c,S} 1)``).  Derivations:
docs/reconstruction.md §1, §2, §4.  The cameras are ``LinearOperator``s; every array
lives on the problem's array back-end (``arrays.py``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..measurements import CameraMeasurement, MeasurementError, prepare
from ..operators import LinearOperator
from ..scene import ReconstructionSettings, Scene
from ..schema import validate_reconstruction
from .arrays import NumpyArrays, arrays_for
from .camera_operators import build_operators
from .regularizer import regularizer_bound


@dataclass
class CameraTerm:
    """One camera's data term ``½‖A x − γ y‖²_W``, its arrays on the back-end."""
    name: str
    op: LinearOperator
    y: object                   # image, 0 where the weight is 0
    w: object                   # weights W
    wy: object                  # W y
    ywy: float                  # yᵀW y
    subsets: list = field(default_factory=list)     # [(A_S, scale s)] with ordered subsets


class ReconstructionProblem:
    """Cameras (``LinearOperator``s volume → image, in the order of ``data``), their
    measurements and the majorizers on one array back-end; evaluates cost and gradient.
    With ``settings.subsets > 1`` each operator must offer ``ordered_subsets(n)``
    (``CameraOperator`` does)."""

    def __init__(self, operators: list[LinearOperator], data: list[CameraMeasurement],
                 settings: ReconstructionSettings, arrays=None, volume_shape=None):
        self.settings = validate_reconstruction(settings)
        if not operators:
            raise MeasurementError("no cameras to reconstruct from")
        self.arrays = a = arrays or NumpyArrays(np.float64)
        self.volume_shape = tuple(volume_shape or operators[0].domain_shape)
        self.n_subsets = self.settings.subsets
        self.cams = [self._term(op, m) for op, m in zip(operators, data)]
        self.data = list(data)
        self.names = [c.name for c in self.cams]
        self._zero = a.zeros(self.volume_shape)
        self.inv_d: list | None = None            # set with D by setup_majorizers()
        self.D: list | None = None
        self.coverage: dict = {}                  # camera -> fraction of voxels it sees
        self.measurements: dict = {}              # camera -> CameraMeasurement.summary()
        self.relative_settings: dict | None = None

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

    # -- majorizers ---------------------------------------------------------------
    def setup_majorizers(self):
        """``D`` (one volume, or one per subset) from one forward and one adjoint of a
        volume of ones per camera (and subset); ``inv_d = 1 / (D + 36β)``."""
        a = self.arrays
        ones = a.put(np.ones(self.volume_shape))
        if self.n_subsets == 1:
            parts = []
            for c in self.cams:
                d = a.adjoint(c.op, a.mul(c.w, a.forward(c.op, ones)))
                dh = np.asarray(a.get(d))
                self.coverage[c.name] = float(np.mean(dh > 1e-3 * dh.max())) if dh.max() > 0 else 0.0
                parts.append(d)
            self.D = [_total(a, parts)]
        else:
            self.D = [_total(a, [a.scale(s * s, a.adjoint(op, a.mul(c.w, a.forward(op, ones))))
                                 for c in self.cams for op, s in [c.subsets[n]]])
                      for n in range(self.n_subsets)]
        c_r = regularizer_bound(self.settings.beta)
        self.inv_d = [a.inv_majorizer(D, c_r) for D in self.D]

    def data_curvature(self) -> float:
        """Median over the seen voxels of the data majorizer ``D`` (the scale to set β against:
        the regulariser's curvature bound is ``36β``)."""
        if self.inv_d is None:
            self.setup_majorizers()
        assert self.D is not None, "setup_majorizers() sets D"
        D = np.mean([np.asarray(self.arrays.get(d), np.float64) for d in self.D], axis=0)
        return float(np.median(D[D > 0])) if (D > 0).any() else 0.0

    def retune(self, **changes):
        """Change β, ν, ψ, δ or the gain switch without recomputing ``D``."""
        if "subsets" in changes and changes["subsets"] != self.n_subsets:
            raise ValueError("the number of subsets is fixed when the problem is built")
        self.settings = validate_reconstruction(dataclasses.replace(self.settings, **changes))
        if self.inv_d is not None:
            c_r = regularizer_bound(self.settings.beta)
            self.inv_d = [self.arrays.inv_majorizer(d, c_r) for d in self.D]
        return self

    def info(self) -> dict:
        med = self.data_curvature()
        s = self.settings
        return {"median_D": med, "regularizer_bound": regularizer_bound(s.beta),
                "beta_over_median_D": s.beta / med if med else None,
                "voxels_seen": self.coverage, "relative_settings": self.relative_settings,
                "warnings": self.warnings()}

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
        """Closed-form ``γ_c = y_cᵀW_c p_c / y_cᵀW_c y_c`` (camera 1: 1)."""
        if not self.settings.estimate_gains:
            return [1.0] * len(self.cams)
        return [1.0] + [self.arrays.dot(c.wy, p) / c.ywy for c, p in zip(self.cams[1:], P[1:])]

    def cost(self, x, P, gains=None) -> float:
        """``F(x)`` from the projections ``P = project(x)``."""
        a, s = self.arrays, self.settings
        gains = self.gains(P) if gains is None else gains
        data = sum(0.5 * a.wcost(p, g, c.y, c.w) for c, p, g in zip(self.cams, P, gains))
        return data + s.l1 * a.total(x) + a.reg_value(x, s.beta, s.potential, s.delta)

    def data_gradient(self, P, gains, subset=None):
        """``Σ_c A_cᵀ(W_c p_c − γ_c W_c y_c)`` (with ``subset``: ``Σ_c s A_{c,S}ᵀ(…)``)."""
        a = self.arrays
        parts = []
        for c, p, gam in zip(self.cams, P, gains):
            r = a.wresid(p, gam, c.w, c.wy)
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
        """``(F(x), gains)`` for a host volume."""
        xd = self.arrays.put(x)
        P = self.project(xd)
        gains = self.gains(P)
        return self.cost(xd, P, gains), dict(zip(self.names, gains))

    def kkt_residual(self, x) -> dict:
        """KKT of ``min F(x) + ν1ᵀx, x >= 0``: ``g = ∇F + ν``; ``g_j = 0`` where ``x_j > 0``,
        ``g_j >= 0`` where ``x_j = 0``.  Returns the worst violation relative to
        ``max|g(0)|`` (the gradient scale at the start) and its parts."""
        x = np.asarray(x, np.float64)
        g = self.gradient(x) + self.settings.l1
        g0 = self.gradient(np.zeros(self.volume_shape)) + self.settings.l1
        scale = float(np.max(np.abs(g0))) or 1.0
        pos = x > 0
        stationarity = float(np.max(np.abs(g[pos]))) if pos.any() else 0.0
        dual = float(max(0.0, -np.min(g[~pos]))) if (~pos).any() else 0.0
        return {"relative": max(stationarity, dual) / scale, "stationarity": stationarity / scale,
                "dual_feasibility": dual / scale, "complementarity": float(np.max(np.abs(x * g))) / scale,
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
                  arrays=None, relative: bool = True) -> ReconstructionProblem:
    """Validate the data (``measurements.prepare``) and set up the problem on a back-end.
    ``images`` maps camera names to arrays or to ``CameraMeasurement`` (from
    ``load_measurements``); only those cameras are used, in scene order.  ``operators``:
    camera name -> ``LinearOperator`` (default ``build_operators``).  ``relative``: read β
    and ν in units of the data curvature ``median(D)`` (so β = 1e-3 means a regulariser
    bound of 3.6% of the typical data curvature, whatever the image units)."""
    settings = validate_reconstruction(settings or scene.reconstruction)
    if images and all(isinstance(v, CameraMeasurement) for v in images.values()):
        if weights:
            raise ValueError("weights come with CameraMeasurement objects; do not pass them twice")
        data = {n: images[n] for n in scene.camera_names if n in images}
        unknown = [n for n in images if n not in scene.camera_names]
        if unknown:
            raise MeasurementError(f"images for unknown camera(s) {unknown}; the scene has {scene.camera_names}")
    else:
        data = prepare(scene, images, weights, bayer, allow_negative)
    names = list(data)
    if operators is None:
        operators = build_operators(scene, names, backend, device, settings.subsets)
    missing = [n for n in names if n not in operators]
    if missing:
        raise ValueError(f"no operator for camera(s) {missing}")
    ops = [operators[n] for n in names]
    problem = ReconstructionProblem(ops, [data[n] for n in names], settings, arrays_for(backend, ops, arrays),
                                    tuple(scene.volume.shape))
    problem.measurements = {n: d.summary() for n, d in data.items()}
    if relative:
        med = problem.data_curvature()
        problem.relative_settings = {"beta": settings.beta, "l1": settings.l1, "median_D": med}
        problem.retune(beta=settings.beta * med, l1=settings.l1 * med)
    return problem
