"""Placement search: where to put some of a set-up's cameras (``flame-tomography design optimize``).

The named cameras move on a ring (azimuth about the vertical axis through the volume's
centre, elevation kept) or a sphere cap (azimuth and elevation), their distance to the
centre kept, aimed at the centre, their ``up`` kept (it is the vertical).  The search
minimizes a width of the predicted local impulse response of the regularized
reconstruction (``METRICS``) over a cheap approximation, and confirms the best few
candidates with the full ``design.predict_resolution``.

The cheap approximation (``FourierEstimate``), after Fessler and Rogers (1996): at a
sample voxel ``j`` the local impulse response ``(F + βR)⁻¹ F e_j`` (``F = Σ_c A_cᵀW_cA_c``)
is, where ``F`` is locally shift-invariant, ``IFFT[F̂_j / (F̂_j + βR̂)]``, with ``F̂_j`` the
Fourier transform of the column ``F e_j`` centred on ``j`` (periodic over the volume's
box: a plenoptic camera's depth response spans the box, and wrapped it keeps the level it
has there; zero-padded it would spread thinner and the peak come out sharper) and ``R̂``
that of the quadratic regularizer's stencil; one ``F e_j`` per sample point
and no solve.  Its widths are equivalent widths (area over peak) along the directions: the
estimate's response has the full solve's sharp peak but a lower pedestal (the depth
response the box confines), so its FWHM hardly tells set-ups apart, while its equivalent
width, which weighs the pedestal, ranks them as the full prediction's FWHM does (docs/design.md,
"Placement search").  Every camera's matrix is assembled once (``assembled.assembled_matrix``) in
its starting pose; a moved camera sees the volume as its starting pose sees the volume
turned the other way (``_turn``: trilinear, a sparse matrix), so each candidate costs a few
sparse products and the FFTs.  The weights are ``design.design_problem``'s for the starting
poses (Poisson noise on a uniform flame at ``design.DEFAULT_PHOTONS`` photons at each camera's
brightest pixel, or the scene's ``photons_per_unit``), in their own units, and β is the
prediction's, ``β / level²`` with the flame's level in the volume's units (``Hessian``): the
same for every candidate, as ``reconstruct``'s is whatever the cameras (the estimate has no
support: periodic over the box).

Constraints: the viewing directions (centre → camera) of a moved camera and any other at
least ``min_separation`` degrees apart; with ``[[window]]`` tables, each moved camera's lines of
sight from the sample points to its lens must pass a window (``design.line_of_sight_open``).
The search: a scrambled Sobol set over the angles (two thirds of the budget), then
Nelder-Mead from the best feasible point (the rest); infeasible candidates are refused
before any evaluation and cost none of the budget.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..model.rotation import look_at_rotation
from ..model.volume import VolumeGrid
from ..progress import Progress
from ..scene.scene import Scene, SceneError

SURFACES = ("ring", "cap")
METRICS = {
    "worst_depth": "the largest width along a camera's optical axis, over the sample points and cameras",
    "median_depth": "the median over the sample points of the largest width along a camera's axis",
    "worst_fwhm": "the largest width along x, y or z over the sample points",
    "median_fwhm": "the median over the sample points of the largest width along x, y or z",
}
ELEVATION_LIMIT = 75.0          # degrees: a cap camera stays this far from looking along its up
REFUSED_TRIES = 50              # refused candidates allowed per evaluation of the budget
#: --budget above this is refused: a Sobol set plus Nelder-Mead in 1 to 4 angles per camera
#: has long converged, and the search would run for hours on any but the smallest grid
MAX_BUDGET = 10000
#: a cheap evaluation takes about EVAL_S0 + EVAL_S_PER_POINT_VOXEL × points × voxels seconds
#: (one FFT of the box per sample point; measured on 2 CPU cores: 8³ to 24³ voxels, 27 points)
EVAL_S0, EVAL_S_PER_POINT_VOXEL = 0.005, 5e-8
#: a search estimated to run longer than this (seconds) is warned about before it starts
LONG_SEARCH_S = 3600.0


class PlacementError(SceneError):
    """Bad input to the placement search (one line, naming the fix)."""


# -- poses ---------------------------------------------------------------------------------------

def _frame(camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(up, a, b): the vertical (the camera's ``up``) and the horizontal axes of azimuth 0
    (toward −z where possible) and +90° (``a × up``: azimuth +30° of the sample scenes is +x)."""
    up = np.asarray(camera.up, float)
    up = up / np.linalg.norm(up)
    ref = np.array([0.0, 0.0, -1.0]) if abs(up[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    a = ref - (ref @ up) * up
    a /= np.linalg.norm(a)
    return up, a, np.cross(a, up)


def camera_angles(scene: Scene, name: str) -> tuple[float, float, float]:
    """(azimuth °, elevation °, distance mm) of camera ``name`` about the volume's centre."""
    cam = scene.camera(name)
    up, a, b = _frame(cam)
    v = np.asarray(cam.position, float) - np.asarray(scene.volume.center, float)
    d = float(np.linalg.norm(v))
    el = math.degrees(math.asin(float(np.clip(v @ up / d, -1.0, 1.0))))
    az = math.degrees(math.atan2(float(v @ b), float(v @ a)))
    return az, el, d


def place(scene: Scene, angles: dict[str, tuple[float, float]]) -> Scene:
    """The scene with each named camera at (azimuth °, elevation °), its distance to the
    centre kept, aimed at the centre, its ``up`` kept."""
    d = scene.to_dict()
    c = np.asarray(scene.volume.center, float)
    for entry in d["camera"]:
        if entry["name"] not in angles:
            continue
        az, el = (math.radians(v) for v in angles[entry["name"]])
        _, _, dist = camera_angles(scene, entry["name"])
        up, a, b = _frame(scene.camera(entry["name"]))
        p = c + dist * (math.cos(el) * (math.cos(az) * a + math.sin(az) * b) + math.sin(el) * up)
        entry["position"] = [round(float(v), 6) for v in p]
        entry["look_at"] = [float(v) for v in c]
    return Scene.from_dict(d, base_dir=scene.base_dir)


def separation_deg(scene: Scene, moving=None) -> float:
    """The smallest angle between two cameras' viewing directions (centre → camera), °; with
    ``moving`` (names), only over pairs with one of them (the pairs a search can change)."""
    c = np.asarray(scene.volume.center, float)
    names = scene.camera_names
    dirs = [np.asarray(scene.camera(n).position, float) - c for n in names]
    dirs = [v / np.linalg.norm(v) for v in dirs]
    out = 180.0
    for i, u in enumerate(dirs):
        for k in range(i + 1, len(dirs)):
            if moving is None or names[i] in moving or names[k] in moving:
                out = min(out, math.degrees(math.acos(float(np.clip(u @ dirs[k], -1.0, 1.0)))))
    return out


def _centres(grid: VolumeGrid, idx) -> np.ndarray:
    idx = np.asarray(idx, float)
    return np.asarray(grid.center, float) + (idx + 0.5 - np.asarray(grid.shape) / 2) * np.asarray(grid.voxel_size)


# -- widths of a response --------------------------------------------------------------------------

def equivalent_along(response: np.ndarray, centre, direction, voxel_size) -> float:
    """Equivalent width (mm: area over peak, the positive part) of the periodic ``response``
    (peak at index ``centre``) along the unit world ``direction``, over the chord of the box
    through its centre, sampled trilinearly every quarter voxel."""
    from scipy.ndimage import map_coordinates
    vs = np.asarray(voxel_size, float)
    d = np.abs(np.asarray(direction, float))
    extent = np.asarray(response.shape) * vs
    chord = float(np.min(np.where(d > 1e-12, extent / np.where(d > 1e-12, d, 1.0), np.inf)))
    step = 0.25 * float(vs.min())
    t = np.arange(-chord / 2, chord / 2, step)
    coords = np.asarray(centre, float)[:, None] + (np.asarray(direction, float) / vs)[:, None] * t[None, :]
    prof = map_coordinates(response, coords, order=1, mode="grid-wrap")
    peak = float(prof[int(np.argmin(np.abs(t)))])
    if not peak > 0:
        return chord
    return float(min(chord, np.sum(np.clip(prof, 0.0, None)) * step / peak))


# -- the cheap approximation ------------------------------------------------------------------------

def _turn(grid: VolumeGrid, Q: np.ndarray):
    """Sparse ``T`` (voxels × voxels): ``(T x)(r) = x(c + Q (r − c))``, trilinear (0 outside)."""
    import scipy.sparse as sp
    n = np.asarray(grid.shape)
    vs = np.asarray(grid.voxel_size, float)
    idx = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), axis=-1).reshape(-1, 3)
    rel = (idx + 0.5 - n / 2) * vs
    src = (rel @ Q.T) / vs + n / 2 - 0.5                  # voxel coordinates the value comes from
    base = np.floor(src).astype(int)
    frac = src - base
    rows, cols, vals = [], [], []
    r = np.arange(idx.shape[0])
    for corner in np.ndindex(2, 2, 2):
        off = np.asarray(corner)
        k = base + off
        w = np.prod(np.where(off == 1, frac, 1 - frac), axis=1)
        ok = np.all((k >= 0) & (k < n), axis=1) & (w > 1e-9)
        rows.append(r[ok])
        cols.append(np.ravel_multi_index(tuple(k[ok].T), tuple(n)))
        vals.append(w[ok])
    N = int(np.prod(n))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(N, N))


def _regularizer_spectrum(shape) -> np.ndarray:
    """R̂ on the padded grid ``shape``: the FFT of the quadratic regularizer's Hessian stencil
    (``regularizer_gradient`` of a unit impulse, β = 1), centred on index 0."""
    from scipy import fft

    from ..solver.regularizer import regularizer_gradient
    delta = np.zeros((5, 5, 5))
    delta[2, 2, 2] = 1.0
    stencil = regularizer_gradient(delta, 1.0, "quadratic")[1:4, 1:4, 1:4]
    pad = np.zeros(shape)
    for off in np.ndindex(3, 3, 3):
        pad[tuple(o - 1 for o in off)] = stencil[off]
    return fft.rfftn(pad).real


def _without_windows(scene: Scene) -> Scene:
    if not scene.windows:
        return scene
    d = scene.to_dict()
    d.pop("window", None)
    return Scene.from_dict(d, base_dir=scene.base_dir)


class FourierEstimate:
    """The search's cheap local impulse responses (module doc) for candidate poses of the
    cameras in ``move`` of ``scene``.  ``evaluate(scene)`` gives the widths at the sample
    points, equivalent widths (area over peak, ``equivalent_along``; mm): ``fwhm`` (n, 3)
    along x, y, z and ``depth`` {camera: (n,)} along each camera's axis."""

    def __init__(self, scene: Scene, move, points: int = 27, beta: float | None = None, cache=None):
        from ..model.backends.assembled.cache import assembled_matrix
        from ..model.operators import MatrixOperator
        from .resolution import design_problem, sample_points, solver_scale
        self.scene, self.move = scene, list(move)
        self.grid = g = scene.volume
        self.points = sample_points(g, points)
        self.flat = np.ravel_multi_index(tuple(self.points.T), tuple(g.shape))
        self.A = {cam.name: assembled_matrix(cam, g, cache=cache).astype(np.float64) for cam in scene.cameras}
        # W and β from design_problem on these matrices (the windows left to the search's
        # constraint, as the estimate's matrices ignore them): the weights' scale and the
        # flame's level are the full prediction's, so β weighs the data as it does there
        # (β / level², a fixed prior: a candidate pose changes the data, not the penalty)
        ops = {n: MatrixOperator(A, scene.camera(n).image_shape, g.shape) for n, A in self.A.items()}
        dp = design_problem(_without_windows(scene), operators=ops)
        p = dp.problem
        self.W = {n: np.zeros(A.shape[0]) for n, A in self.A.items()}      # a blind camera: no data
        for c in p.cams:
            self.W[c.name] = np.ravel(np.asarray(p.arrays.get(c.w), np.float64))
        self.beta_rel = float(scene.reconstruction.beta if beta is None else beta)
        #: the flame's level in the volume's units (``volume_level`` over the solver's scale)
        self.level = float((p.relative_settings or {}).get("level", 0.0)) / solver_scale(p)
        self.beta = self.beta_rel / self.level ** 2 if self.level > 0 else 0.0
        self.R0 = {n: look_at_rotation(scene.camera(n).position, scene.camera(n).look_at, scene.camera(n).up)
                   for n in self.move}
        E = self._unit_columns()
        fixed = [c.name for c in scene.cameras if c.name not in self.move]
        self._fixed_F = sum((self._F(n, E) for n in fixed), np.zeros((E.shape[0], E.shape[1])))
        self.padded = tuple(int(k) for k in g.shape)
        self.Rhat = _regularizer_spectrum(self.padded)

    def _unit_columns(self):
        import scipy.sparse as sp
        N = int(np.prod(self.grid.shape))
        m = len(self.flat)
        return sp.csc_matrix((np.ones(m), (self.flat, np.arange(m))), shape=(N, m))

    def _F(self, name, X, T=None):
        """``A_cᵀ W_c A_c X`` (camera in its starting pose), or ``Tᵀ A_cᵀ W_c A_c T X`` (turned)."""
        A, W = self.A[name], self.W[name]
        AY = A @ (X if T is None else T @ X)
        AY = AY.toarray() if hasattr(AY, "toarray") else np.asarray(AY)
        Z = np.asarray(A.T @ (W[:, None] * AY))
        return Z if T is None else np.asarray(T.T @ Z)

    def _turns(self, scene: Scene) -> dict:
        out = {}
        for n in self.move:
            cam = scene.camera(n)
            Q = look_at_rotation(cam.position, cam.look_at, cam.up) @ self.R0[n].T
            out[n] = _turn(self.grid, Q)
        return out

    def responses(self, scene: Scene) -> tuple[np.ndarray, float]:
        """((n, padded...) local impulse responses, centred at the padded grid's middle; β)."""
        from scipy import fft
        turns = self._turns(scene)
        E = self._unit_columns()
        F = self._fixed_F + sum((self._F(n, E, T) for n, T in turns.items()), np.zeros(self._fixed_F.shape))
        beta = self.beta
        shape = tuple(int(k) for k in self.grid.shape)
        out = np.zeros((len(self.flat),) + self.padded)
        for i, j in enumerate(self.points):
            col = F[:, i].reshape(shape)
            pad = np.zeros(self.padded)
            ix = [(np.arange(k) - jj) % P for k, jj, P in zip(shape, j, self.padded)]
            pad[np.ix_(*ix)] = col
            Fh = np.clip(fft.rfftn(pad).real, 0.0, None)
            den = Fh + beta * self.Rhat
            L = np.divide(Fh, den, out=np.zeros_like(Fh), where=den > 0)
            out[i] = np.fft.fftshift(fft.irfftn(L, s=self.padded))
        return out, beta

    def evaluate(self, scene: Scene) -> dict:
        l, beta = self.responses(scene)
        vs = np.asarray(self.grid.voxel_size, float)
        centre = np.asarray(self.padded) // 2
        fwhm = np.array([[equivalent_along(l[i], centre, np.eye(3)[a], vs) for a in range(3)]
                         for i in range(len(l))])
        depth = {}
        for cam in scene.cameras:
            axis = np.asarray(cam.look_at, float) - np.asarray(cam.position, float)
            axis /= np.linalg.norm(axis)
            depth[cam.name] = np.array([equivalent_along(l[i], centre, axis, vs) for i in range(len(l))])
        return {"fwhm": fwhm, "depth": depth, "beta": beta}


def metric_value(metric: str, fwhm: np.ndarray, depth: dict) -> float:
    """The value of ``metric`` (``METRICS``) from widths at the sample points."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)          # a point out of the support: NaN
        worst_axis = np.nanmax(np.asarray(fwhm, float), axis=1)
        worst_cam = np.nanmax(np.stack([np.asarray(v, float) for v in depth.values()]), axis=0)
        return float({"worst_depth": np.nanmax(worst_cam), "median_depth": np.nanmedian(worst_cam),
                      "worst_fwhm": np.nanmax(worst_axis), "median_fwhm": np.nanmedian(worst_axis)}[metric])


def confirmed_metric(scene: Scene, metric: str, points: int, backend: str = "auto", device=None) -> float | None:
    """``metric`` from the full ``design.predict_resolution`` (None where the design module
    offers none)."""
    from . import resolution as design
    predict = getattr(design, "predict_resolution", None)
    if predict is None:
        return None
    r = predict(scene, points=points, backend=backend, device=device, with_noise=False)
    return metric_value(metric, r.fwhm, r.fwhm_camera)


# -- the search ------------------------------------------------------------------------------------

@dataclass
class Search:
    """What ``optimize`` found: ``scene`` the best set-up, ``angles`` its moved cameras'
    (azimuth, elevation) °, ``start``/``best`` the metric (approximate and confirmed) of the
    starting and the best set-up, ``trace`` every candidate (JSON-ready), ``timings`` s."""
    scene: Scene
    angles: dict[str, tuple[float, float]]
    metric: str
    start: dict | None                       # None where the start could not be scored
    best: dict
    trace: list[dict] = field(default_factory=list)
    timings: dict = field(default_factory=dict)

    def report(self) -> dict:
        return {"metric": self.metric, "metric_means": METRICS[self.metric],
                "angles": {n: list(v) for n, v in self.angles.items()},
                "start": self.start, "best": self.best, "timings": self.timings, "trace": self.trace}


def evaluation_seconds(scene: Scene, points: int) -> float:
    """The rough time of one cheap evaluation (``EVAL_S0``, ``EVAL_S_PER_POINT_VOXEL``)."""
    return EVAL_S0 + EVAL_S_PER_POINT_VOXEL * int(points) * int(np.prod(scene.volume.shape))


def check_request(scene: Scene, move, on: str, budget: int, metric: str, min_separation: float,
                  points: int | None = None) -> list[str]:
    """The cameras to move, checked (one-line ``PlacementError`` naming the fix otherwise);
    with ``points``, the sample grid too, and a budget estimated to run over
    ``LONG_SEARCH_S`` is warned about (``UserWarning``) with the estimate."""
    if not scene.cameras:
        raise PlacementError("the scene has no camera: add [[camera]] tables (the set-up to improve)")
    if int(np.prod(scene.volume.shape)) == 0:
        raise PlacementError("the scene's volume has no voxel: give [volume] shape")
    names = [n.strip() for n in (move.split(",") if isinstance(move, str) else move) if n.strip()]
    if not names:
        raise PlacementError(f"--move: no camera named; name some of {scene.camera_names}, comma-separated")
    unknown = [n for n in names if n not in scene.camera_names]
    if unknown:
        raise PlacementError(f"--move: no camera named {', '.join(map(repr, unknown))}; the scene's cameras are "
                             f"{', '.join(scene.camera_names)}")
    if len(set(names)) != len(names):
        raise PlacementError(f"--move: a camera named twice ({','.join(names)})")
    if on not in SURFACES:
        raise PlacementError(f"--on {on!r}: expected 'ring' (azimuth) or 'cap' (azimuth and elevation)")
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise PlacementError(f"--budget {budget!r}: expected an integer >= 1 (the number of cheap evaluations)")
    if budget > MAX_BUDGET:
        each = evaluation_seconds(scene, points or 27)
        raise PlacementError(f"--budget {budget}: at most {MAX_BUDGET} cheap evaluations (each about {each:.2g} s "
                             f"on this grid, {budget * each / 3600:.3g} h in all; the search converges in far "
                             f"fewer): give --budget {MAX_BUDGET} or less")
    if points is not None:
        from .resolution import check_points
        check_points(scene.volume, points)
        each = evaluation_seconds(scene, points)
        if budget * each > LONG_SEARCH_S:
            warnings.warn(f"--budget {budget}: the search takes about {budget * each / 3600:.2g} h (about "
                          f"{each:.2g} s per cheap evaluation of {points} points on "
                          f"{'×'.join(map(str, scene.volume.shape))} voxels); a smaller --budget or --points "
                          f"is faster", stacklevel=2)
    if metric not in METRICS:
        raise PlacementError(f"--metric {metric!r}: expected one of {', '.join(METRICS)}")
    if not (math.isfinite(min_separation) and 0 <= min_separation < 180):
        raise PlacementError(f"--min-separation {min_separation!r}: expected degrees in [0, 180)")
    return names


class _Spent(Exception):
    """The budget of cheap evaluations (or of refused candidates) is used up: the search ends."""


class _Objective:
    """The search's cost of a vector of angles: the cheap estimate of ``metric`` for the
    cameras ``names`` placed there, or a large value for a refused candidate (cameras too
    close, a line of sight that misses every window).  ``trace``: every candidate evaluated
    or refused, in order; a candidate seen before is not evaluated again."""

    def __init__(self, scene: Scene, names: list[str], on: str, min_separation: float, budget: int, metric: str,
                 estimate: FourierEstimate, progress: Progress, clock):
        self.scene, self.names, self.on, self.min_separation = scene, names, on, min_separation
        self.budget, self.metric, self.estimate, self.progress, self.clock = budget, metric, estimate, progress, clock
        self.start = {n: camera_angles(scene, n)[:2] for n in names}
        self.points_mm = _centres(scene.volume, estimate.points)
        self.per = 1 if on == "ring" else 2            # angles per camera in the search vector
        self.trace: list[dict] = []
        self.seen: dict = {}
        self.evals = 0
        self.refused = 0

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.array([v for n in self.names for v in ([-180.0] if self.on == "ring" else [-180.0, -ELEVATION_LIMIT])])
        return lo, -lo

    def start_vector(self) -> np.ndarray:
        return np.array([v for n in self.names for v in ((self.start[n][0],) if self.on == "ring" else self.start[n])])

    def angles_of(self, v) -> dict[str, tuple[float, float]]:
        v = np.asarray(v, float)
        out = {}
        for k, n in enumerate(self.names):
            az = (float(v[k * self.per]) + 180.0) % 360.0 - 180.0
            el = (self.start[n][1] if self.on == "ring"
                  else float(np.clip(v[k * self.per + 1], -ELEVATION_LIMIT, ELEVATION_LIMIT)))
            out[n] = (round(az, 4), round(el, 4))
        return out

    def refusal(self, candidate: Scene) -> str | None:
        from .resolution import line_of_sight_open
        sep = separation_deg(candidate, self.names)
        if sep < self.min_separation:
            return f"two cameras {sep:.1f}° apart (< {self.min_separation:g}°)"
        for n in self.names:
            if not np.all(line_of_sight_open(candidate, self.points_mm, candidate.camera(n).position)):
                return f"camera {n}: a line of sight misses every window"
        return None

    def __call__(self, v, check: bool = True) -> float:
        ang = self.angles_of(v)
        key = tuple(sorted(ang.items()))
        if key in self.seen:
            return self.seen[key]
        candidate = place(self.scene, ang)
        why = self.refusal(candidate)
        if why is not None and check:
            self.refused += 1
            self.trace.append({"angles": {n: list(a) for n, a in ang.items()}, "refused": why})
            if self.refused > REFUSED_TRIES * self.budget:
                raise _Spent
            return 1e9 + self.refused
        if self.evals >= self.budget:
            raise _Spent
        self.progress.check()
        t = self.clock()
        w = self.estimate.evaluate(candidate)
        value = metric_value(self.metric, w["fwhm"], w["depth"])
        self.evals += 1
        self.trace.append({"angles": {n: list(a) for n, a in ang.items()}, "approximate": value,
                           "evaluation": self.evals, "seconds": round(self.clock() - t, 3)}
                          | ({} if check else {"start": True, "feasible": why is None}))
        self.seen[key] = value if why is None else 1e9          # an infeasible start is no place to go
        self.progress.step(f"{self.metric} {value:.2f} mm")
        return value

    def scored(self) -> list[dict]:
        """The feasible candidates evaluated so far, best first."""
        return sorted((e for e in self.trace if "approximate" in e and e.get("feasible", True)),
                      key=lambda e: e["approximate"])


def _explore(objective: _Objective, budget: int, seed: int) -> None:
    """The search on the cheap estimate: the starting set-up (for comparison, feasible or not),
    about two thirds of the budget on a scrambled Sobol sequence over the surface, then
    Nelder-Mead from the best of those, until the budget is spent."""
    from scipy.optimize import minimize
    from scipy.stats import qmc
    lo, hi = objective.bounds()
    try:
        objective(objective.start_vector(), check=False)
        n_global = max(0, (2 * budget) // 3 - 1)
        if n_global:
            sobol = qmc.Sobol(d=len(lo), scramble=True, seed=seed)
            for v in qmc.scale(sobol.random(max(2, 1 << math.ceil(math.log2(n_global * 4)))), lo, hi):
                if objective.evals >= n_global + 1:
                    break
                objective(v)
        scored = [e for e in objective.trace if "approximate" in e and e.get("feasible", True)]
        if scored:
            best0 = min(scored, key=lambda e: e["approximate"])
            v0 = np.array([x for n in objective.names for x in (best0["angles"][n][:objective.per])])
            simplex = [v0] + [v0 + 15.0 * np.eye(len(v0))[i] for i in range(len(v0))]
            minimize(objective, v0, method="Nelder-Mead",
                     options={"initial_simplex": np.array(simplex), "xatol": 0.5, "fatol": 1e-3,
                              "maxfev": 10 * budget})
    except _Spent:
        pass


def _confirm(scene: Scene, objective: _Objective, scored: list[dict], confirm: int, metric: str, points: int,
             backend: str, device, progress: Progress) -> tuple[list[dict], dict | None]:
    """(the best ``confirm`` distinct candidates, the start or None): each given its full
    prediction (``confirmed``), the start too (when it was evaluated and ``confirm`` > 0)."""
    names = objective.names
    distinct: list[dict] = []
    for e in scored if confirm > 0 else []:
        if all(max(abs(a - b) for n in names for a, b in zip(e["angles"][n], d["angles"][n])) > 2.0
               for d in distinct):
            distinct.append(e)
        if len(distinct) >= confirm:
            break
    trace = objective.trace
    first = trace[0] if "approximate" in trace[0] else None
    for e in distinct + ([first] if first is not None and first not in distinct and confirm else []):
        progress.check()
        e["confirmed"] = confirmed_metric(place(scene, {n: tuple(a) for n, a in e["angles"].items()}),
                                          metric, points, backend, device)
        progress.step("confirm")
    return distinct, first


def optimize(scene: Scene, move, on: str = "ring", min_separation: float = 10.0, budget: int = 40,
             metric: str = "worst_depth", points: int = 27, confirm: int = 3, backend: str = "auto", device=None,
             progress: Progress | None = None, seed: int = 0, cache=None) -> Search:
    """Move the cameras ``move`` (names, or one comma-separated string) of ``scene`` on the
    ``on`` surface to minimize ``metric`` (module doc).  ``budget``: cheap evaluations;
    ``confirm``: how many of the best distinct candidates the full prediction checks (0:
    none).  Raises ``PlacementError`` for bad input and when no candidate is feasible."""
    names = check_request(scene, move, on, budget, metric, min_separation)
    clock = time.perf_counter
    t0 = clock()
    progress = progress or Progress(budget + confirm + 1, "optimize", enabled=False)
    est = FourierEstimate(scene, names, points, cache=cache)
    timings = {"setup_s": clock() - t0}
    objective = _Objective(scene, names, on, min_separation, budget, metric, est, progress, clock)
    _explore(objective, budget, seed)
    timings["search_s"] = clock() - t0 - timings["setup_s"]
    scored = objective.scored()
    if not scored:
        raise PlacementError(f"no feasible placement found for {', '.join(names)} (min separation "
                             f"{min_separation:g}°, windows: {len(scene.windows)}); lower --min-separation or "
                             f"check the windows")
    # the full prediction confirms the best distinct candidates and the start
    t1 = clock()
    distinct, first = _confirm(scene, objective, scored, confirm, metric, points, backend, device, progress)
    timings["confirm_s"] = clock() - t1
    confirmed = [e for e in distinct + [first] if e is not None and e.get("confirmed") is not None
                 and e.get("feasible", True)]
    best = min(confirmed, key=lambda e: e["confirmed"]) if confirmed else scored[0]
    angles = {n: (float(a[0]), float(a[1])) for n, a in best["angles"].items()}
    keys = ("angles", "approximate", "confirmed", "feasible")
    timings["total_s"] = clock() - t0
    timings["evaluations"] = objective.evals
    timings["refused"] = objective.refused
    return Search(place(scene, angles), angles, metric, {k: first[k] for k in keys if k in first} if first else None,
                  {k: best[k] for k in keys if k in best}, trace=objective.trace, timings=timings)


__all__ = ["MAX_BUDGET", "METRICS", "SURFACES", "FourierEstimate", "PlacementError", "Search", "camera_angles",
           "check_request",
           "equivalent_along", "evaluation_seconds", "metric_value", "optimize", "place", "separation_deg"]
