"""Camera poses refined from the flame images themselves (docs/calibration.md).

An outer loop around a few FISTA iterations: reconstruct the volume with the current poses
(``solver.reconstruct``, ``fista_iterations``), then, with that volume held, move each
refined camera by six small numbers (a rotation about its lens centre and a shift, both in
its own frame) so that its predicted image, with its gain fitted in closed form, matches its
recorded one best (``scipy.optimize.least_squares`` over the numbers, each evaluation a
model built at the trial pose).  The reference camera is never moved: it, with the volume,
fixes the frame.

A small turn of a camera and a sideways shift of it move its picture almost alike (they
differ by the parallax across the volume's depth, a fraction of a pixel), so the data alone
barely tell them apart; each number is therefore measured in units of its prior uncertainty
(``prior_deg``, ``prior_mm``) and a prior on them picks, of the poses that fit alike, the one
that needs the smallest change — a turn, for a camera bumped after its calibration.  A turn
that moves the picture along the plane of co-planar cameras is not seen at all (the
reconstruction shifts to suit it); docs/calibration.md has the measurements.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..model.cameras import Camera
from .pose_geometry import angle_between, perturbed_pose, viewing_direction

if TYPE_CHECKING:
    from ..scene.scene import Scene

#: weight of the prior against the data's relative misfit: one prior unit (0.5°, 0.1 mm) costs as much as
#: a relative misfit of ~1e-3, so numbers the data barely see (the roll, a sideways shift) stay put
PRIOR_WEIGHT = 0.03


@dataclass
class Refinement:
    scene: Scene                                        # the scene with the refined poses
    deltas: dict                                        # camera -> {"rotation_deg": [3], "shift_mm": [3]}
    misfit_before: float                                # relative data misfit, nominal poses
    misfit_after: float                                 # the same, refined poses
    per_camera: dict = field(default_factory=dict)      # camera -> misfit before/after (its own image)
    history: list = field(default_factory=list)         # misfit after each outer iteration
    reference: str = ""
    seconds: float = 0.0
    evaluations: int = 0

    def report(self) -> dict:
        return {"reference_camera": self.reference, "misfit_before": self.misfit_before,
                "misfit_after": self.misfit_after, "per_camera": self.per_camera, "deltas": self.deltas,
                "history": self.history, "seconds": self.seconds, "model_evaluations": self.evaluations,
                "turned_deg": {n: d["turned_deg"] for n, d in self.deltas.items()}}


def misfit(scene, images: dict, volume: np.ndarray, backend: str = "opencl", device=None,
           models: dict | None = None) -> tuple[float, dict]:
    """(Σ_c ‖g_c A_c x − y_c‖² / Σ_c ‖y_c‖², per camera ‖g_c A_c x − y_c‖² / ‖y_c‖²) with each
    gain ``g_c`` the least-squares one (``models``: already built system models by name)."""
    num = den = 0.0
    per = {}
    for cam in scene.cameras:
        A = (models or {}).get(cam.name) or scene.system_model(cam.name, backend=backend, device=device)
        r, y2 = _residual(A.forward(volume.astype(A.dtype)), images[cam.name])
        per[cam.name] = float(r @ r / y2)
        num += float(r @ r)
        den += y2
    return num / den, per


def _residual(p: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    p = np.asarray(p, np.float64).ravel()
    y = np.asarray(y, np.float64).ravel()
    ok = np.isfinite(y)
    p, y = p[ok], y[ok]
    g = float(p @ y / (p @ p)) if p @ p > 0 else 0.0
    return g * p - y, float(y @ y)


def search_model(cam: Camera) -> Camera:
    """The camera with the lighter model the pose search builds at each trial pose: no
    rotation oversampling and at most 4² angular cells (20x quicker to build; its image
    differs from the full model's by a blur-like NSD of ~2e-3 that does not depend on the
    pose).  The misfits reported are the full model's."""
    k = tuple(min(4, int(n)) for n in cam.model.angular_samples)
    return dataclasses.replace(cam, model=dataclasses.replace(cam.model, rotation_oversample=1,
                                                              angular_samples=k))   # type: ignore[arg-type]


def _moved(cam: Camera, v: np.ndarray, prior_deg: float, prior_mm: float) -> Camera:
    """``cam`` turned and shifted by the six pose numbers ``v`` (in prior units)."""
    pose = perturbed_pose(cam, v[:3] * prior_deg, v[3:] * prior_mm)
    return dataclasses.replace(cam, **{k: tuple(float(e) for e in xyz)     # type: ignore[arg-type]
                                       for k, xyz in pose.items()})


def refine_poses(scene, images: dict, cameras=None, outer: int = 4, fista_iterations: int = 15,
                 prior_deg: float = 0.5, prior_mm: float = 0.1, backend: str = "opencl", device=None,
                 evaluations_per_camera: int = 120, light: bool = True, step: float = 0.02,
                 progress=None) -> Refinement:
    """Refine the poses of ``cameras`` (default: every camera but the reference) from flame
    ``images`` (camera -> upright image, as ``solver.reconstruct`` takes them).  Returns the
    refined scene, the six numbers per camera and the data misfit before and after (each
    from a reconstruction of ``fista_iterations`` with those poses).

    ``outer``: reconstruct-then-fit rounds; ``evaluations_per_camera``: about how many trial
    models each camera's fits build in all; ``light``: the fits build ``search_model`` of each
    trial pose (else the camera's own model); ``step``: the finite-difference step of the
    numbers, in prior units (0.01° and 0.002 mm by default: small against the curvature of
    the misfit, large against the float32 model's rounding); ``progress(k, misfit)`` after
    each round."""
    from ..solver import reconstruct
    t0 = time.perf_counter()
    ref = scene.reconstruction.reference_camera or scene.cameras[0].name
    names = _refined_names(scene, cameras, ref)
    settings = dataclasses.replace(scene.reconstruction, iterations=fista_iterations)
    nominal = {n: scene.camera(n) for n in names}
    v = {n: np.zeros(6) for n in names}
    current = scene
    evaluations = 0

    def solve(sc):
        return reconstruct(sc, images, settings=settings, backend=backend, device=device).volume

    x = solve(current)
    before, per_before = misfit(current, images, x, backend, device)
    history = [before]
    for _ in range(outer):
        for n in names:
            fit = _PoseFit(scene.volume, nominal[n], images[n], x, prior_deg, prior_mm, backend, device, light, step)
            v[n] = fit.solve(v[n], max_nfev=max(2, evaluations_per_camera // (7 * max(1, outer)) + 1))
            evaluations += fit.evaluations
        current = _with_cameras(scene, {n: _moved(nominal[n], v[n], prior_deg, prior_mm) for n in names})
        x = solve(current)
        history.append(misfit(current, images, x, backend, device)[0])
        if progress is not None:
            progress(len(history) - 1, history[-1])
    after, per_after = misfit(current, images, x, backend, device)
    deltas = {n: {"rotation_deg": [float(e) for e in v[n][:3] * prior_deg],
                  "shift_mm": [float(e) for e in v[n][3:] * prior_mm],
                  "turned_deg": angle_between(viewing_direction(current.camera(n)), viewing_direction(nominal[n]))}
              for n in names}
    return Refinement(current, deltas, before, after,
                      {n: {"before": per_before[n], "after": per_after[n]} for n in per_before}, history, ref,
                      time.perf_counter() - t0, evaluations)


def _refined_names(scene, cameras, ref: str) -> list[str]:
    """The cameras to refine (default: every camera but the reference ``ref``), each a camera of
    ``scene`` and none the reference."""
    names = list(cameras) if cameras else [c.name for c in scene.cameras if c.name != ref]
    for n in names:
        scene.camera(n)
        if n == ref:
            raise ValueError(f"camera {n!r} is the reference camera: it is never moved (it fixes the frame)")
    return names


def _with_cameras(scene, cams: dict):
    """``scene`` with the cameras of ``cams`` (name -> camera) in place of its own."""
    from ..scene.scene import Scene
    new = [cams.get(c.name, c) for c in scene.cameras]
    return Scene(scene.volume, new, scene.phantom, scene.reconstruction, dict(scene.measurements), scene.source,
                 scene.base_dir)


class _PoseFit:
    """One camera's six pose numbers fitted to its image ``y`` with the volume ``x`` held: the
    residuals (the data's relative misfit, then the prior) at a trial pose, their Jacobian by
    forward differences of a fixed ``step``, and the least-squares fit of them."""

    def __init__(self, grid, nominal: Camera, y, x, prior_deg: float, prior_mm: float, backend: str, device,
                 light: bool, step: float):
        self.grid, self.nominal, self.y, self.x = grid, nominal, y, x
        self.prior_deg, self.prior_mm = prior_deg, prior_mm
        self.backend, self.device, self.light, self.step = backend, device, light, step
        self.evaluations = 0                            # models built
        self.last: dict = {}

    def residuals(self, p):
        from ..model.system import SystemModel
        self.evaluations += 1
        trial = _moved(self.nominal, p, self.prior_deg, self.prior_mm)
        A = SystemModel(search_model(trial) if self.light else trial, self.grid, backend=self.backend,
                        device=self.device, check_memory=False)
        r, y2 = _residual(A.forward(self.x.astype(A.dtype)), self.y)
        return np.concatenate([r / np.sqrt(y2), PRIOR_WEIGHT * p])

    def cached(self, p):
        """``residuals`` of the last ``p`` asked again (scipy asks for the point its Jacobian is at)."""
        key = np.asarray(p, float).tobytes()
        if key not in self.last:
            self.last.clear()
            self.last[key] = self.residuals(p)
        return self.last[key]

    def jacobian(self, p):
        # forward differences of a fixed step: scipy's relative steps fall back to ~1e-8 at
        # zero, where the float32 model's rounding, not the pose, sets the difference
        r0 = self.cached(p)
        cols = []
        for i in range(len(p)):
            e = np.array(p, float)
            e[i] += self.step
            cols.append((self.residuals(e) - r0) / self.step)
        return np.column_stack(cols)

    def solve(self, v0, max_nfev: int) -> np.ndarray:
        from scipy.optimize import least_squares
        # x_scale: the first trial steps are 0.3 prior units (0.15°), the size of what is sought
        fit = least_squares(self.cached, v0, jac=self.jacobian, method="trf", x_scale=0.3, max_nfev=max_nfev,
                            xtol=1e-4, ftol=1e-6)
        return fit.x


def refine_from_images(scene, folder, **kw) -> Refinement:
    """``refine_poses`` with the flame images of ``folder`` (``<camera>.exr|tif|png``, read as
    ``reconstruct --images`` reads them)."""
    from ..measurements.images import load_measurements
    meas = load_measurements(scene, folder)
    return refine_poses(scene, {n: m.image for n, m in meas.items()}, **kw)
