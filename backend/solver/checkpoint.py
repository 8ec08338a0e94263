"""The solver's state between runs: what a checkpoint holds, its file, and the resume checks."""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..measurements.images import MeasurementError


@dataclass
class ReconstructionState:
    """Everything a resumed run needs to continue exactly where this one stopped."""
    iteration: int
    x: np.ndarray
    x_prev: np.ndarray
    t: float
    momentum: float
    cost_x: float
    cost: list
    iteration_times: list
    restarts: list
    initial_cost: float
    meta: dict = field(default_factory=dict)
    final: bool = False          # the last call of a run (done, cancelled or interrupted)


def run_meta(settings, names, shape) -> dict:
    """What a resumed run must share with the checkpoint: the settings (all but the
    iteration count), the cameras and the volume shape."""
    s = dataclasses.asdict(settings)
    s.pop("iterations")
    return {"settings": s, "cameras": list(names), "volume_shape": list(shape)}


def _sha(data) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def array_sha(a) -> str:
    """sha256 of an array's dtype, shape and bytes."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()[:16]


#: reconstruction settings a resumed run must share (not the iteration count)
FINGERPRINT_SETTINGS = ("beta", "l1", "potential", "delta", "subsets", "estimate_gains", "reference_camera",
                        "support")


def run_fingerprint(scene, settings, relative: bool, backend: str, images: dict, weights: dict,
                    support=None) -> dict:
    """What a checkpoint depends on: the scene's model settings and each camera's geometry
    (``scene.to_dict()`` without [reconstruction] and measurement paths), the images and
    weights actually used (sha256 of the arrays), the support (the voxels held at zero),
    the reconstruction settings as given, relative/absolute, the back-end and the volume
    shape."""
    d = scene.to_dict()
    cameras = {}
    for cam in d.get("camera", d.get("cameras", [])) or []:
        cam = {k: v for k, v in cam.items() if k != "measurement"}
        cameras[str(cam.get("name"))] = _sha(cam)
    others = {k: _sha(v) for k, v in d.items()
              if k not in ("camera", "cameras", "reconstruction", "phantom", "measurement", "measurements")}
    s = dataclasses.asdict(settings)
    return {"scene": others, "cameras": cameras,
            "images": {n: array_sha(v) for n, v in images.items()},
            "weights": {n: array_sha(v) for n, v in weights.items()},
            "reconstruction": {k: s.get(k) for k in FINGERPRINT_SETTINGS} | {"relative": bool(relative),
                                                                            "backend": str(backend)},
            "volume_shape": list(scene.volume.shape),
            "support": array_sha(np.asarray(support, bool)) if support is not None else None}


def fingerprint_changes(old: dict | None, new: dict) -> list[str]:
    """What differs between two fingerprints, in words."""
    if not old:
        return ["the checkpoint has no fingerprint of its inputs (written by an older version)"]
    out = []
    for section, words in (("scene", "scene [{}] changed"),):
        for k in sorted(set(old.get(section, {})) | set(new.get(section, {}))):
            if old.get(section, {}).get(k) != new.get(section, {}).get(k):
                out.append(words.format(k))
    oc, nc = old.get("cameras", {}), new.get("cameras", {})
    for n in nc:
        if n not in oc:
            out.append(f"camera {n!r} is new")
        elif oc[n] != nc[n]:
            out.append(f"camera {n!r} geometry changed")
    out += [f"camera {n!r} was removed" for n in oc if n not in nc]
    for key in ("images", "weights"):
        o, n_ = old.get(key, {}), new.get(key, {})
        word = "image" if key == "images" else "weights"
        for n in sorted(set(o) | set(n_), key=lambda c: list(nc).index(c) if c in nc else 1 << 30):
            if n not in o:
                out.append(f"camera {n!r} now has {'an image' if key == 'images' else 'weights'}")
            elif n not in n_:
                out.append(f"camera {n!r} {word} no longer used")
            elif o[n] != n_[n]:
                out.append(f"{word} of camera {n!r} changed")
    orr, nr = old.get("reconstruction", {}), new.get("reconstruction", {})
    for k in nr:
        if orr.get(k) != nr[k]:
            if k == "relative":
                def how(relative):
                    return "relative to median(D)" if relative else "absolute (--absolute)"
                out.append(f"beta and l1 are read {how(nr[k])} now, {how(orr.get(k))} in the checkpoint")
            else:
                out.append(f"reconstruction.{k} changed (checkpoint {orr.get(k)!r}, now {nr[k]!r})")
    if old.get("support") != new.get("support") and "reconstruction.support changed" not in " ".join(out):
        out.append("the support (the voxels held at zero, from the images or the support file) changed")
    if old.get("volume_shape") != new.get("volume_shape"):
        out.append(f"volume shape changed (checkpoint {old.get('volume_shape')}, now {new.get('volume_shape')})")
    return out


def check_fingerprint(state: ReconstructionState, fingerprint: dict) -> None:
    """A clear error naming every input that changed since ``state`` was written."""
    changes = fingerprint_changes(state.meta.get("fingerprint"), fingerprint)
    if changes:
        raise MeasurementError("the checkpoint does not match this reconstruction: " + "; ".join(changes)
                               + "; start afresh without --resume (or in another --out folder)")


def save_checkpoint(path, state: ReconstructionState):
    """``state`` as an .npz file, written atomically."""
    from ..files.io import atomic_write

    def write(tmp: Path):
        with open(tmp, "wb") as fh:
            np.savez(fh, x=state.x, x_prev=state.x_prev,
                     scalars=np.array([state.iteration, state.t, state.momentum, state.cost_x,
                                       state.initial_cost], np.float64),
                     cost=np.asarray(state.cost, np.float64),
                     iteration_times=np.asarray(state.iteration_times, np.float64),
                     restarts=np.asarray(state.restarts, np.int64),
                     meta=np.array(json.dumps(state.meta)))
    atomic_write(Path(path), write)


def load_checkpoint(path) -> ReconstructionState:
    """The state in ``path``, every array checked (shape, dtype, finite values): a file cut
    short, bit-flipped or from elsewhere is a ``MeasurementError`` with one line."""
    path = Path(path)
    if not path.is_file():
        raise MeasurementError(f"no checkpoint {str(path)!r} to resume from; run without --resume")

    def bad(why):
        return MeasurementError(f"{path}: not a usable reconstruction checkpoint ({why}); "
                                f"start afresh without --resume")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("x", "x_prev", "scalars", "cost", "iteration_times", "restarts", "meta")}
    except KeyError as e:
        raise bad(f"missing {e}") from None
    except Exception as e:                 # zip/CRC/header errors of a damaged file, of any type
        raise bad(f"{type(e).__name__}: {e}") from None
    x, xp, sc = arrays["x"], arrays["x_prev"], arrays["scalars"]
    for name in ("x", "x_prev", "scalars", "cost", "iteration_times"):
        a = arrays[name]
        if not np.issubdtype(a.dtype, np.floating):
            raise bad(f"{name} has dtype {a.dtype}, expected floating point")
    if x.ndim != 3 or x.size == 0 or xp.shape != x.shape:
        raise bad(f"x has shape {x.shape} and x_prev {xp.shape}; expected two equal 3-D volumes")
    if sc.shape != (5,):
        raise bad(f"scalars has shape {sc.shape}, expected (5,)")
    if arrays["cost"].ndim != 1 or arrays["iteration_times"].shape != arrays["cost"].shape:
        raise bad("cost and iteration_times are not histories of equal length")
    if arrays["restarts"].ndim != 1 or not np.issubdtype(arrays["restarts"].dtype, np.integer):
        raise bad("restarts is not a list of iterations")
    for name in ("x", "x_prev", "scalars", "cost"):
        if not np.isfinite(arrays[name]).all():
            raise bad(f"{name} holds NaN or inf")
    iteration = int(sc[0])
    if sc[0] != iteration or iteration < 0 or len(arrays["cost"]) > iteration:
        raise bad(f"iteration {sc[0]!r} does not match a history of {len(arrays['cost'])} costs")
    try:
        meta = json.loads(str(arrays["meta"]))
        if not isinstance(meta, dict):
            raise ValueError("not an object")
    except ValueError as e:
        raise bad(f"meta: {e}") from None
    return ReconstructionState(iteration, x, xp, float(sc[1]), float(sc[2]), float(sc[3]),
                               arrays["cost"].tolist(), arrays["iteration_times"].tolist(),
                               [int(r) for r in arrays["restarts"]], float(sc[4]), meta)


def check_resume(state: ReconstructionState, settings, names, shape):
    """A clear error when ``state`` was made with other settings, cameras or volume."""
    if tuple(state.x.shape) != tuple(shape):
        raise MeasurementError(f"the checkpoint does not match this reconstruction: its volume has shape "
                               f"{tuple(state.x.shape)}, the scene's {tuple(shape)}; start afresh without "
                               f"--resume (or in another --out folder)")
    want = run_meta(settings, names, shape)
    diff = [k for k in want if state.meta.get(k) != want[k]]
    if diff:
        detail = "; ".join(f"{k}: checkpoint {state.meta.get(k)} vs now {want[k]}" for k in diff)
        raise MeasurementError(f"the checkpoint does not match this reconstruction ({detail}); "
                               f"start afresh without --resume (or in another --out folder)")
