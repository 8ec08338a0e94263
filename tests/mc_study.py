"""Scenes for comparing the camera model with the Monte Carlo tracer, and a study.

The scene builders return plain dicts in the scene-file schema (what
``tomllib.load`` returns), so the same dict feeds both the independent tracer
(``mc_tracer.render``) and the model (``Scene.from_dict``).

Run the study (NSD of the model against the tracer for K = 2..32 angular
cells per axis, both cameras, both angular bases) with::

    python tests/mc_study.py            # prints a markdown table
    python -m pytest tests/model/test_model_vs_monte_carlo.py -m slow

Optical design (thin-lens equation ``1/d_o + 1/d_i = 1/f``):

* single lens, f = 30 mm, R = 5 mm, volume centre at ``d_o`` = 300 mm:
  ``D = 1/(1/30 − 1/300)`` = 33.333 mm puts the volume in focus; the
  defocused case keeps the camera at 300 mm but focuses at 240 mm
  (``D`` = 34.286 mm; blur-circle diameter ``2R·ΔD/d_i`` = 10·0.953/33.33 ≈ 0.29 mm,
  12 pixels at 48² and 16 at 64²).
  The pitch makes the volume's width fill the sensor width:
  ``pitch = extent · (D/d_o) / cols``.
* plenoptic (paper Table VI optics): f = 105 mm, R = 4.5 mm, ``D_μm`` = 112 mm,
  ``D_μd`` = 2.2 mm, lenslet radius 0.1 mm, focal lengths 2.8/3.0/3.2 mm, hex.
  The 3.0 mm lenslets image a plane ``b`` behind the array with
  ``1/2.2 = 1/3.0 + 1/b`` → ``b`` = 8.25 mm, i.e. the main lens must image the
  object 120.25 mm behind it: ``d_o = 1/(1/105 − 1/120.25)`` = 828 mm.  (The
  2.8 and 3.2 mm lenslets focus at 743 mm and 890 mm.)
"""
from __future__ import annotations

import copy
import math
import os
import time

import numpy as np

from flame_tomography.oracles import mc_tracer

# ---------------------------------------------------------------------------
# volumes
# ---------------------------------------------------------------------------


def blob_volume(shape, n_blobs: int = 8, seed: int = 0, margin: float = 0.25) -> np.ndarray:
    """A few random smooth ellipsoidal blobs, sampled at voxel centres (float64).

    Blob profile ``(1 - q)²`` for ``q = |A (p - c)|² < 1`` (compact, C¹); centres
    within the central ``1 - 2·margin`` of the box, semi-axes 10–30 % of the box.
    Values are per-voxel emission densities of order one.
    """
    rng = np.random.default_rng(seed)
    shape = tuple(int(n) for n in shape)
    grids = np.meshgrid(*[(np.arange(n) + 0.5) / n for n in shape], indexing="ij")
    p = np.stack(grids, axis=-1)  # unit cube coordinates
    x = np.zeros(shape)
    for _ in range(n_blobs):
        c = rng.uniform(margin, 1 - margin, 3)
        axes = rng.uniform(0.10, 0.30, 3)
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        A = (q / axes[None, :]).T  # rows: rotated axes scaled by 1/semi-axis
        d = (p - c) @ A.T
        r2 = np.sum(d * d, axis=-1)
        x += rng.uniform(0.5, 1.5) * np.where(r2 < 1, (1 - r2) ** 2, 0.0)
    return x


# ---------------------------------------------------------------------------
# cameras
# ---------------------------------------------------------------------------

#: (azimuth°, elevation°, up) of the direction from the volume centre to the camera.
POSES = {
    "axial": None,  # camera on world +z looking down -z, up = +y: camera frame = world frame
    "oblique": (35.0, 20.0, (0.0, 0.0, 1.0)),
    "steep": (-120.0, -50.0, (0.2, 0.1, 1.0)),
    "diagonal": (45.0, 0.0, (0.0, 0.0, 1.0)),
}


def _pose(center, distance, pose):
    center = np.asarray(center, dtype=float)
    if pose is None:
        return (center + [0.0, 0.0, distance]).tolist(), [0.0, 1.0, 0.0]
    az, el, up = pose
    a, e = math.radians(az), math.radians(el)
    d = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    return (center + distance * d).tolist(), list(up)


def volume_section(shape, voxel, center=(0.0, 0.0, 0.0)) -> dict:
    return {"shape": list(shape), "voxel_size": [float(voxel)] * 3, "center": [float(c) for c in center]}


def single_lens_camera(name="cam", pose="oblique", distance=300.0, focus=None, shape=(20, 20, 20),
                       voxel=0.5, pixels=64, f=30.0, R=5.0, center=(0.0, 0.0, 0.0),
                       basis="pillbox", K=8) -> dict:
    focus = distance if focus is None else focus
    D = 1.0 / (1.0 / f - 1.0 / focus)
    extent = max(shape) * voxel
    pitch = extent * (D / distance) / pixels
    position, up = _pose(center, distance, POSES[pose] if isinstance(pose, str) else pose)
    return {
        "name": name, "kind": "single_lens", "position": position, "look_at": list(center), "up": up,
        "lens": {"focal_length": f, "radius": R},
        "detector": {"pixels": [pixels, pixels], "pitch": pitch, "distance": D},
        "model": {"angular_basis": basis, "angular_samples": [K, K]},
    }


def plenoptic_camera(name="plen", pose="axial", distance=828.0, pixels=96, pitch=0.015,
                     center=(0.0, 0.0, 0.0), basis="pillbox", K=16) -> dict:
    position, up = _pose(center, distance, POSES[pose] if isinstance(pose, str) else pose)
    return {
        "name": name, "kind": "plenoptic", "position": position, "look_at": list(center), "up": up,
        "lens": {"focal_length": 105.0, "radius": 4.5},
        "detector": {"pixels": [pixels, pixels], "pitch": pitch},
        "microlens_array": {"distance_from_lens": 112.0, "distance_to_detector": 2.2, "radius": 0.1,
                            "focal_lengths": [2.8, 3.0, 3.2], "pattern": "hex"},
        "model": {"angular_basis": basis, "angular_samples": [K, K]},
    }


def scene_with(camera: dict, shape, voxel, center=(0.0, 0.0, 0.0)) -> dict:
    return {"volume": volume_section(shape, voxel, center), "camera": [camera]}


def single_lens_scene(**kw) -> dict:
    shape = kw.get("shape", (20, 20, 20))
    voxel = kw.get("voxel", 0.5)
    return scene_with(single_lens_camera(**kw), shape, voxel, kw.get("center", (0.0, 0.0, 0.0)))


def plenoptic_scene(shape=(24, 24, 24), voxel=0.5, **kw) -> dict:
    return scene_with(plenoptic_camera(**kw), shape, voxel, kw.get("center", (0.0, 0.0, 0.0)))


def with_model(scene: dict, basis: str, K: int) -> dict:
    """A copy of ``scene`` whose cameras use ``basis`` with K×K angular cells."""
    out = copy.deepcopy(scene)
    for cam in out["camera"]:
        cam["model"] = {"angular_basis": basis, "angular_samples": [int(K), int(K)]}
    return out


# ---------------------------------------------------------------------------
# the model under test
# ---------------------------------------------------------------------------


def model_available() -> tuple[bool, str]:
    try:
        from flame_tomography.backend import Scene  # noqa: F401
    except Exception as e:  # noqa: BLE001 - any failure means the model cannot be compared
        return False, f"flame_tomography.backend.Scene not importable: {e!r}"
    return True, ""


def model_image(scene: dict, camera_name: str, x: np.ndarray, basis: str, K: int) -> np.ndarray:
    """The model's image of ``x`` (float64 copy of its float32 output).

    Uses the default (OpenCL) system model, or the numpy reference backend
    when the OpenCL one cannot be imported; ``MC_MODEL_BACKEND=numpy`` (or
    ``opencl``) forces one.
    """
    from flame_tomography.backend import Scene

    sc = Scene.from_dict(with_model(scene, basis, K))
    backend = os.environ.get("MC_MODEL_BACKEND")
    if backend:
        A = sc.system_model(camera_name, backend=backend)
    else:
        try:
            A = sc.system_model(camera_name)
        except ImportError:  # no pyopencl: the numpy reference shares the OpenCL model's plan
            A = sc.system_model(camera_name, backend="numpy")
    return np.asarray(A.forward(np.asarray(x, dtype=np.float32)), dtype=np.float64)


# ---------------------------------------------------------------------------
# the study
# ---------------------------------------------------------------------------

#: The study set-ups: scene builder, MC samples per pixel, volume seed.  The blobs
#: live in unit-box coordinates, so "single_lens_fine" is the "single_lens" scene
#: voxelized twice as finely (same physical blobs).
STUDY_CASES = {
    # oblique (az 35°, el 20°), in focus: resampling of the volume into the camera frame
    "single_lens": dict(scene=lambda: single_lens_scene(pose="oblique", shape=(20, 20, 20), pixels=64),
                        spp=512, seed_volume=1),
    "single_lens_fine": dict(scene=lambda: single_lens_scene(pose="oblique", shape=(40, 40, 40),
                                                             voxel=0.25, pixels=64),
                             spp=256, seed_volume=1),
    # axial, focused at 240 mm: no resampling; isolates the angular discretization
    "single_lens_axial_defocused": dict(
        scene=lambda: single_lens_scene(pose="axial", shape=(20, 20, 20), pixels=64, focus=240.0),
        spp=512, seed_volume=1),
    "single_lens_defocused": dict(
        scene=lambda: single_lens_scene(pose="oblique", shape=(20, 20, 20), pixels=64, focus=240.0),
        spp=512, seed_volume=1),
    "plenoptic": dict(scene=lambda: plenoptic_scene(shape=(24, 24, 24), pixels=96, pitch=0.015),
                      spp=1024, seed_volume=2),
    "plenoptic_oblique": dict(scene=lambda: plenoptic_scene(shape=(24, 24, 24), pixels=96, pitch=0.015,
                                                            pose="oblique"),
                              spp=1024, seed_volume=2),
}


def nsd_table(Ks=(2, 4, 8, 16, 32), bases=("pillbox", "dirac"), cases=tuple(STUDY_CASES),
              seed=12345, print_table=True, spp_scale=1.0) -> dict:
    """NSD of the model against the tracer for every (case, basis, K).

    Returns ``{case: {"noise_floor": float, "mc_seconds": float,
    (basis, K): {"nsd": float, "scale": sum ratio, "seconds": model time}}}``
    and prints a markdown table.
    """
    results = {}
    for case in cases:
        spec = STUDY_CASES[case]
        scene = spec["scene"]()
        cam = scene["camera"][0]["name"]
        x = blob_volume(scene["volume"]["shape"], seed=spec["seed_volume"])
        t0 = time.perf_counter()
        y_mc, se = mc_tracer.render(scene, cam, x, int(spec["spp"] * spp_scale), seed)
        res = {"noise_floor": mc_tracer.noise_floor(y_mc, se), "mc_seconds": time.perf_counter() - t0}
        for basis in bases:
            for K in Ks:
                t0 = time.perf_counter()
                try:
                    y = model_image(scene, cam, x, basis, K)
                except Exception as e:  # noqa: BLE001 - report and continue
                    res[(basis, K)] = {"error": repr(e)}
                    continue
                res[(basis, K)] = {"nsd": mc_tracer.nsd(y, y_mc), "scale": float(y.sum() / y_mc.sum()),
                                   "seconds": time.perf_counter() - t0}
        results[case] = res
    if print_table:
        print(format_table(results, Ks, bases))
    return results


def format_table(results: dict, Ks, bases) -> str:
    lines = ["| camera | basis | " + " | ".join(f"K={K}²" for K in Ks) + " |",
             "|---|---|" + "---|" * len(Ks)]
    for case, res in results.items():
        for basis in bases:
            cells = []
            for K in Ks:
                r = res.get((basis, K), {})
                if "nsd" in r:
                    cells.append(f"{r['nsd']:.2e} (×{r['scale']:.4f}, {r['seconds']:.1f}s)")
                else:
                    cells.append("error" if "error" in r else "–")
            lines.append(f"| {case} | {basis} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Each cell: NSD = ||y_model − y_mc||² / ||y_mc||² (model/MC image-sum ratio, model time).")
    for case, res in results.items():
        lines.append(f"- {case}: MC noise floor sum(se²)/sum(y²) = {res['noise_floor']:.2e} "
                     f"(MC render {res['mc_seconds']:.1f}s)")
        errs = [f"{k}: {v['error']}" for k, v in res.items() if isinstance(v, dict) and "error" in v]
        for e in errs:
            lines.append(f"  - error {e}")
    return "\n".join(lines)


if __name__ == "__main__":
    nsd_table()
