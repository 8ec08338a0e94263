"""``flame-tomography bench``: matrix-free OpenCL operators against the same operator
as an explicit CSR matrix (scipy), side by side in one run; and time per FISTA iteration.
Not a timed test."""
from __future__ import annotations

import copy
import dataclasses
import json
import tempfile
import time
import tomllib
import tracemalloc
from pathlib import Path

import numpy as np

from ..backend.files.io import write_figure
from ..backend.files.output_set import outputs_of
from ..backend.files.outputs import pyplot
from ..backend.measurements.metrics import quality
from ..backend.model.backends.opencl import HOST, working_device
from ..backend.model.system import SystemModel
from ..backend.model.volume import downsample
from ..backend.scene.scene import Scene
from ..backend.simulate import simulate, source_volume
from ..backend.solver import build_operators, reconstruct

SAMPLES = Path(__file__).resolve().parent.parent / "sample_scenes"


def scaled_scene(n: int) -> Scene:
    """The three-camera set-up at n³ voxels, detectors scaled with n (10n plenoptic, 4n
    single-lens pixels over the full-size sensors)."""
    with open(SAMPLES / "paper_three_cameras.toml", "rb") as fh:
        d = tomllib.load(fh)
    d["volume"].update(shape=[n] * 3, voxel_size=[100.0 / n] * 3)
    d["camera"][0]["detector"].update(pixels=[10 * n] * 2, pitch=10.24 / (10 * n))
    for c in d["camera"][1:]:
        c["detector"].update(pixels=[4 * n] * 2, pitch=5.12 / (4 * n))
    for c in d["camera"]:
        c["model"] = {"angular_basis": "pillbox", "angular_samples": [8, 8]}
    return Scene.from_dict(d)


def scaling_series(sizes=(8, 12, 16, 24), device=None, out="out/bench_scaling") -> dict:
    """Per-product time ratio CSR / matrix-free as the problem grows (one plenoptic and
    one rotated single-lens camera), with a plot."""
    with outputs_of(out, ("scaling.png",)) as outset:     # the folder checked and locked before the work
        return _scaling_series(sizes, device, outset)


def _scaling_series(sizes, device, outset) -> dict:
    dev = working_device(device)              # None: the host path (no OpenCL device works)
    rows = []
    for n in sizes:
        sc = scaled_scene(n)
        for name in ("plenoptic", "left"):
            r = bench_camera(sc, name, device=dev)
            r["n"] = n
            rows.append(r)
            print(f"n={n} {name}: matrix-free {r['mf_product_s']:.4f} s, CSR "
                  f"{r.get('csr_product_s', float('nan')):.4f} s per fwd+adj", flush=True)
    lines = ["| camera | n³ | pixels | MF fwd+adj (s) | CSR fwd+adj (s) | CSR/MF | MF MB | CSR MB | CSR build (s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c = r.get("csr_product_s")
        lines.append(f"| {r['camera']} | {r['n']}³ | {r['pixels']} | {r['mf_product_s']:.4f} | "
                     + (f"{c:.4f} | {c / r['mf_product_s']:.3f} | {r['mf_bytes'] / 1e6:.1f} | "
                        f"{r['csr_bytes'] / 1e6:.1f} | {r['csr_first_image_s']:.1f} |" if c else
                        f"n/a | n/a | {r['mf_bytes'] / 1e6:.1f} | {_estimate_text(r)} n/a |"))
    report = {"device": _name(dev), "rows": rows, "table": "\n".join(lines)}
    outset.write("scaling.png", lambda p: _plot_scaling(rows, p))
    return report


def _plot_scaling(rows, path):
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    for name, style in (("plenoptic", "o-"), ("left", "s--")):
        rs = [r for r in rows if r["camera"] == name and r.get("csr_product_s")]
        v = [r["voxels"] for r in rs]
        a.plot(v, [r["csr_product_s"] / r["mf_product_s"] for r in rs], style, label=name)
        b.plot(v, [r["csr_bytes"] / r["mf_bytes"] for r in rs], style, label=name)
    for ax, title in ((a, "time per product: CSR / matrix-free"), (b, "memory: CSR / matrix-free")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.axhline(1.0, color="grey", lw=0.8)
        ax.set_xlabel("voxels")
        ax.set_title(title)
        ax.legend()
    fig.tight_layout()
    write_figure(path, fig)
    plt.close(fig)


def problem_scene(problem: str) -> Scene:
    """Three-camera set-ups as in the paper at three sizes (8² pillbox)."""
    with open(SAMPLES / "paper_three_cameras.toml", "rb") as fh:
        d = tomllib.load(fh)
    sizes = {"small": (32, 320, 0.032, 128, 0.04), "medium": (64, 1024, 0.01, 512, 0.01),
             "paper": (100, 2048, 0.005, 1024, 0.005)}
    if problem == "authors":
        # the authors' own timing set-up: 50³ voxels of 2 mm; 256² single-lens pixels of 20 µm;
        # a 1024² plenoptic camera spanning 24 × 24 lenslets (rect, 576 on the sensor)
        d["volume"].update(shape=[50, 50, 50], voxel_size=[2.0] * 3)
        # (equal work: the authors resample rotated views at the world voxel size)
        plen, left = d["camera"][0], d["camera"][1]
        plen["detector"]["pixels"] = [1024, 1024]
        plen["microlens_array"].update(pattern="rect", pitch=1024 * 0.005 / 24)
        left["detector"].update(pixels=[256, 256], pitch=0.02)
        d["camera"] = [plen, left]
    else:
        n, pp, ppitch, sp, spitch = sizes[problem]
        d["volume"].update(shape=[n] * 3, voxel_size=[100.0 / n] * 3)
        d["camera"][0]["detector"].update(pixels=[pp, pp], pitch=ppitch)
        for c in d["camera"][1:]:
            c["detector"].update(pixels=[sp, sp], pitch=spitch)
    for c in d["camera"]:
        c["model"] = {"angular_basis": "pillbox", "angular_samples": [8, 8]}
        if problem == "authors":
            c["model"]["rotation_oversample"] = 1
    return Scene.from_dict(d)


def _best(f, repeats=3):
    f()
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def _name(dev) -> str:
    """The device's name in a report, or the host path's."""
    return HOST if dev is None else dev.name.strip()


def bench_camera(scene: Scene, name: str, device=None, csr=True, numpy_reference=False,
                 csr_limit_nnz=4e8) -> dict:
    cam = scene.camera(name)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    A = SystemModel(cam, scene.volume, device=device)
    x = rng.random(A.volume_shape).astype(np.float32)
    y = rng.random(A.image_shape).astype(np.float32)
    A.forward(x)
    first = time.perf_counter() - t0
    row = {"camera": name, "kind": cam.kind, "voxels": int(np.prod(A.volume_shape)),
           "pixels": int(np.prod(A.image_shape)), "lenslets": len(A.plan.lenslets),
           "mf_first_image_s": first,
           "mf_forward_s": _best(lambda: A.forward(x)),
           "mf_adjoint_s": _best(lambda: A.adjoint(y)),
           "mf_bytes": A.device_bytes(), "mf_on": A.backend}
    row["mf_product_s"] = row["mf_forward_s"] + row["mf_adjoint_s"]
    if numpy_reference:
        R = SystemModel(cam, scene.volume, backend="numpy")
        row["numpy_product_s"] = _best(lambda: (R.forward(x), R.adjoint(y)), repeats=1)
    if csr:
        R = SystemModel(cam, scene.volume, backend="numpy")
        est = _estimate_nnz(R)
        row["csr_nnz_estimate"] = est
        if est <= csr_limit_nnz:
            tracemalloc.start()
            t0 = time.perf_counter()
            M = R.to_sparse().astype(np.float32)
            M.sort_indices()
            _ = M @ x.ravel()
            row["csr_first_image_s"] = time.perf_counter() - t0
            row["csr_peak_build_bytes"] = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            MT = M.T.tocsr()
            row["csr_bytes"] = M.data.nbytes + M.indices.nbytes + M.indptr.nbytes
            row["csr_nnz"] = int(M.nnz)
            row["csr_forward_s"] = _best(lambda: M @ x.ravel())
            row["csr_adjoint_s"] = _best(lambda: MT @ y.ravel())
            row["csr_product_s"] = row["csr_forward_s"] + row["csr_adjoint_s"]
            del M, MT
    return row


def _estimate_text(r) -> str:
    est = r.get("csr_nnz_estimate")
    return f"≈{est * 8 / 1e6:.0f} (est.) |" if est else "not run |"


def _estimate_nnz(R) -> float:
    """nnz of the CSR from one column: a voxel near the centre, times the voxel count."""
    x = np.zeros(R.volume_shape)
    x[tuple(n // 2 for n in R.volume_shape)] = 1.0
    return float(np.count_nonzero(R.forward(x)) * np.prod(R.volume_shape))


def run_bench(problem="small", device=None, csr=True, numpy_reference=False) -> dict:
    scene = problem_scene(problem)
    dev = working_device(device)              # None: the host path (no OpenCL device works)
    rows = [bench_camera(scene, n, device=dev, csr=csr, numpy_reference=numpy_reference)
            for n in scene.camera_names]
    head = ("| camera | voxels | pixels | fwd+adj matrix-free (s) | fwd+adj CSR (s) | ratio CSR/MF | "
            "first image MF (s) | first image CSR (s) | memory MF (MB) | memory CSR (MB) |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        c = r.get("csr_product_s")
        lines.append(
            f"| {r['camera']} | {r['voxels']} | {r['pixels']} | {r['mf_product_s']:.4f} | "
            + (f"{c:.4f} | {c / r['mf_product_s']:.2f} | " if c else "n/a (too large) | n/a | ")
            + f"{r['mf_first_image_s']:.3f} | "
            + (f"{r['csr_first_image_s']:.2f} | " if c else "n/a | ")
            + f"{r['mf_bytes'] / 1e6:.1f} | " + (f"{r['csr_bytes'] / 1e6:.1f} |" if c else
                                                _estimate_text(r)))
    if numpy_reference:
        lines.append("")
        lines += [f"numpy float64 reference {r['camera']}: {r['numpy_product_s']:.3f} s per fwd+adj "
                  f"({r['numpy_product_s'] / r['mf_product_s']:.1f}× the OpenCL path)" for r in rows]
    return {"problem": problem, "device": _name(dev), "rows": rows, "table": "\n".join(lines)}


def _peak_rss() -> float:
    """This process's peak resident memory in bytes (Linux: ru_maxrss is in kB)."""
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0


def build_only(problem: str = "paper", device=None, trace: bool = False) -> dict:
    """Build every camera's matrix-free model of ``problem`` and hold them all at once (as a
    reconstruction does): seconds per camera and per build step, the peak host memory (RSS,
    and the peak of Python allocations traced by tracemalloc) and each model's device bytes.
    On a CPU OpenCL device (PoCL) the device buffers are host memory, so the RSS includes
    them; on a GPU the total is RSS + device bytes.  ``trace``: also the peak of Python
    allocations (tracemalloc; slows building)."""
    scene = problem_scene(problem)
    dev = working_device(device)              # None: the host path (no OpenCL device works)
    if trace:
        tracemalloc.start()
    rss0 = _peak_rss()
    rows: list[dict] = []
    models = []
    t_all = time.perf_counter()
    for camera in scene.cameras:            # built and held, never imaging (simulate.py does that)
        name = camera.name
        t0 = time.perf_counter()
        A = SystemModel(camera, scene.volume, device=dev)
        A._device.queue.finish()
        rows.append({"camera": name, "build_s": time.perf_counter() - t0, "steps_s": A.build_timings,
                     "device_bytes": A.device_bytes(), "peak_rss_bytes": _peak_rss()})
        models.append(A)
    total = time.perf_counter() - t_all
    traced = tracemalloc.get_traced_memory()[1] if trace else 0
    if trace:
        tracemalloc.stop()
    cpu = dev is None or dev.type & 2 != 0                     # CL_DEVICE_TYPE_CPU: device buffers are in the RSS
    device_total = float(sum(r["device_bytes"] for r in rows))
    peak = _peak_rss() + (0.0 if cpu else device_total)
    lines = ["| camera | build (s) | " + " | ".join(rows[0]["steps_s"]) + " | device MB | peak RSS so far (MB) |",
             "|---|---|" + "---|" * len(rows[0]["steps_s"]) + "---|---|"]
    lines += [f"| {r['camera']} | {r['build_s']:.1f} | " + " | ".join(f"{v:.2f}" for v in r["steps_s"].values())
              + f" | {r['device_bytes'] / 1e6:.0f} | {r['peak_rss_bytes'] / 1e6:.0f} |" for r in rows]
    lines.append(f"\nall {len(rows)} cameras: {total:.1f} s; peak memory {peak / 1e9:.2f} GB "
                 f"({'RSS, device buffers included (CPU device)' if cpu else 'RSS + device bytes'}; "
                 f"RSS before building {rss0 / 1e9:.2f} GB; device bytes {device_total / 1e9:.2f} GB"
                 + (f"; traced Python allocations peak {traced / 1e9:.2f} GB)" if trace else ")"))
    return {"problem": problem, "device": _name(dev), "rows": rows, "total_build_s": total,
            "peak_bytes": peak, "peak_rss_bytes": _peak_rss(), "rss_before_bytes": rss0,
            "device_bytes": device_total, "traced_peak_bytes": traced, "table": "\n".join(lines)}


def authors_reconstruction_scene() -> Scene:
    """The authors' reconstruction timing set-up: three 256² single-lens cameras of 20 µm
    pixels (head-on and ±30°), 50³ voxels of 2 mm, 4² pillbox."""
    with open(SAMPLES / "paper_three_cameras.toml", "rb") as fh:
        d = tomllib.load(fh)
    d["volume"].update(shape=[50] * 3, voxel_size=[2.0] * 3)
    single = d["camera"][1]
    cams = []
    for name, yaw in (("center", 0.0), ("left", -30.0), ("right", 30.0)):
        c = copy.deepcopy(single)
        y = np.radians(yaw)
        c.update(name=name, position=[722.3 * np.sin(y), 0.0, -722.3 * np.cos(y)])
        c["detector"].update(pixels=[256, 256], pitch=0.02)
        c["model"] = {"angular_basis": "pillbox", "angular_samples": [4, 4], "rotation_oversample": 1}
        cams.append(c)
    d["camera"] = cams
    return Scene.from_dict(d)


def images_to_volume(out="out/bench_reconstruction", device=None, iterations: int | None = None,
                     cache_dir=None) -> dict:
    """The time from images on disk to ``recon.vdb`` for the small three-camera problem
    (``sample_scenes/paper_three_cameras_small.toml``, the default settings), phase by phase,
    as ``reconstruct`` runs them: reading the scene and images, set-up (the models, the
    problem, its majorizers), support, iterations, writing the set (recon.vdb, .npy, report,
    plots).  The images are the demo's (tracer images recorded with gains and noise, written
    as EXR camera files into ``out/input``); only the timed run counts."""
    from ..backend.files.output_set import OutputSet
    from ..backend.files.outputs import RECONSTRUCTION_FILES, stage_reconstruction
    from ..backend.measurements.images import load_measurements
    from ..backend.scene.scene import ReconstructionSettings
    from . import recorded
    from .demo import DEMO_SCENE, default_cache, tracer_recording
    out = Path(out)
    scene = Scene.load(DEMO_SCENE)
    rec = tracer_recording(scene, cache_dir=cache_dir if cache_dir is not None else default_cache(out))
    scene_file, _ = recorded.write_camera_files(rec, out / "input", {n: "exr" for n in scene.camera_names})
    settings = ReconstructionSettings() if iterations is None else \
        dataclasses.replace(ReconstructionSettings(), iterations=int(iterations))
    phases: dict = {}
    t0 = time.perf_counter()
    sc = Scene.load(scene_file)
    outset = OutputSet(out / "result", RECONSTRUCTION_FILES).open()
    try:
        data = load_measurements(sc)
        t1 = time.perf_counter()
        phases["read_s"] = t1 - t0
        result = reconstruct(sc, data, settings=settings, device=device)     # the default back-end, auto
        t2 = time.perf_counter()
        stage_reconstruction(sc, result, outset, extra={"scene": str(scene_file), "bench": True})
        outset.commit()
    finally:
        outset.close()
    t3 = time.perf_counter()
    t = result.timings
    phases["support_s"] = t.get("support_s")               # None: not a separate phase of this solver
    phases["iterations_s"] = float(np.sum(result.iteration_times))
    phases["setup_s"] = (t2 - t1) - phases["iterations_s"] - (phases["support_s"] or 0.0)
    phases["writing_s"] = t3 - t2
    phases["total_s"] = t3 - t0
    vdb = out / "result" / "recon.vdb"
    row = {"problem": "small", "scene": str(DEMO_SCENE), "images": "tracer, EXR camera files",
           "iterations": result.iterations_done, "s_per_iteration": float(np.median(result.iteration_times)),
           "voxels": int(np.prod(sc.volume.shape)), "recon_vdb": str(vdb) if vdb.is_file() else None,
           "support_voxels": (result.info or {}).get("support_voxels"), "phases": phases,
           "operators": (result.info or {}).get("operators"),
           "solver_timings": dict(t)}
    head = ("| problem | read (s) | set-up (s) | support (s) | iterations (s) | writing (s) | total (s) | "
            "s / iteration |")
    sup = phases["support_s"]
    table = "\n".join([head, "|---|---|---|---|---|---|---|---|",
                       f"| small three-camera, {result.iterations_done} iterations | {phases['read_s']:.2f} | "
                       f"{phases['setup_s']:.1f} | {'n/a' if sup is None else f'{sup:.2f}'} | "
                       f"{phases['iterations_s']:.1f} | {phases['writing_s']:.2f} | {phases['total_s']:.1f} | "
                       f"{row['s_per_iteration']:.3f} |"])
    return {"row": row, "table": table}


def reconstruction_bench(problems=("small", "authors"), iterations=5, csr=True, device=None,
                         out="out/bench_reconstruction") -> dict:
    """From images on disk to recon.vdb, phase by phase (``images_to_volume``); then the time
    per FISTA iteration, matrix-free (OpenCL) against the same iteration with CSR matrices,
    with the share of forward, adjoint and update; on the authors' set-up also the
    correlation with the truth after 21 iterations.  The report also goes to
    ``out/bench_reconstruction.json``."""
    with outputs_of(out, ("bench_reconstruction.json",)) as outset:   # checked and locked before the work
        return _reconstruction_bench(problems, iterations, csr, device, outset)


def _reconstruction_bench(problems, iterations, csr, device, outset) -> dict:
    end_to_end = images_to_volume(outset.target, device=device)
    print(end_to_end["table"], flush=True)
    rows = []
    for problem in problems:
        sc = authors_reconstruction_scene() if problem == "authors" else problem_scene(problem)
        images, _ = simulate(sc, backend="opencl", device=device)
        truth = downsample(source_volume(sc)[0], sc.phantom.supersample)
        backends = ("opencl", "csr") if csr else ("opencl",)
        for backend in backends:
            n = 21 if (problem == "authors" and backend == "opencl") else iterations
            st = dataclasses.replace(sc.reconstruction, iterations=n, subsets=1)
            result = reconstruct(sc, images, settings=st, backend=backend, device=device)
            t = result.timings
            per = float(np.median(result.iteration_times))
            busy = sum(t.get(k, 0.0) for k in ("forward_s", "adjoint_s", "update_s")) or 1.0
            row = {"problem": problem, "backend": backend, "iterations": n, "s_per_iteration": per,
                   "forward_share": t.get("forward_s", 0) / busy, "adjoint_share": t.get("adjoint_s", 0) / busy,
                   "update_share": t.get("update_s", 0) / busy, "setup_s": t.get("build_s")}
            if problem == "authors" and backend == "opencl":
                row["quality_after_21"] = quality(result.volume, truth)
            rows.append(row)
    lines = ["| problem | backend | s / iteration | forward | adjoint | update |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['problem']} | {r['backend']} | {r['s_per_iteration']:.3f} | {r['forward_share']:.0%} | "
              f"{r['adjoint_share']:.0%} | {r['update_share']:.0%} |" for r in rows]
    for r in rows:
        if "quality_after_21" in r:
            q = r["quality_after_21"]
            lines.append(f"\nauthors' set-up after 21 iterations: correlation {q['correlation']:.3f}, "
                         f"Dice {q['dice_40']:.3f}, relative L2 {q['relative_l2']:.3f}")
    report = {"images_to_volume": end_to_end["row"], "rows": rows,
              "table": end_to_end["table"] + "\n\n" + "\n".join(lines)}
    outset.write("bench_reconstruction.json", lambda p: p.write_text(json.dumps(report, indent=2, default=str)))
    return report


# -- the assembled operator against matrix-free (bench assembled) -----------------------

def three_camera_40_scene() -> Scene:
    """The 40³ three-camera set-up: a 512² plenoptic camera and two 128² single-lens cameras at
    ±30°, 6² pillbox cells (``recorded.THREE_CAMERA_40``'s geometry)."""
    from . import recorded
    setup = dataclasses.replace(recorded.THREE_CAMERA_40, plenoptic_pixels=512, single_pixels=128)
    d = setup.scene_dict()
    for c in d["camera"]:
        c["model"] = {"angular_basis": "pillbox", "angular_samples": [6, 6]}
    return Scene.from_dict(d)


def assembled_problem(problem: str) -> Scene:
    if problem == "three40":
        return three_camera_40_scene()
    if problem.startswith("scaled"):
        return scaled_scene(int(problem[len("scaled"):]))
    return problem_scene(problem)


def bench_assembled_camera(scene: Scene, name: str, device=None, old_csr=False) -> dict:
    """One camera: matrix-free build and products; the plan, the assembly (no cache), the
    matrix's size and its products with scipy and on the OpenCL device; optionally the old
    float64 ``to_sparse`` assembly."""
    import pyopencl.array as cla

    from ..backend.model.backends.assembled.cache import AssemblyCache
    from ..backend.model.backends.assembled.choice import product_time
    from ..backend.model.backends.assembled.estimates import estimate_nnz
    from ..backend.model.backends.assembled.matrices import CameraCells, assemble
    from ..backend.model.backends.assembled.products import AssembledOperator
    cam = scene.camera(name)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    A = SystemModel(cam, scene.volume, device=device, check_memory=False)
    x = rng.random(A.volume_shape).astype(np.float32)
    y = rng.random(A.image_shape).astype(np.float32)
    A.forward(x)
    row = {"camera": name, "kind": cam.kind, "voxels": int(np.prod(A.volume_shape)),
           "pixels": int(np.prod(A.image_shape)), "mf_first_image_s": time.perf_counter() - t0,
           "mf_product_s": product_time(A, x, y, A.queue if A.on_device else None), "mf_bytes": A.device_bytes(),
           "mf_on": A.backend,
           "nnz_estimate": estimate_nnz(cam, scene.volume)}
    t0 = time.perf_counter()
    cells = CameraCells(cam, scene.volume)
    model = cells.model()
    row["plan_s"] = time.perf_counter() - t0
    tracemalloc.start()
    t0 = time.perf_counter()
    M = assemble(model)
    row["assembly_s"] = time.perf_counter() - t0
    row["assembly_peak_bytes"] = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    t0 = time.perf_counter()
    host = AssembledOperator(M, A.image_shape, A.volume_shape)
    row["transpose_s"] = time.perf_counter() - t0
    row["nnz"] = int(M.nnz)
    row["csr_bytes"] = host.nbytes
    row["csr_host_product_s"] = product_time(host, x, y)
    row["csr_device_product_s"] = None
    if A.on_device:                      # else the host path: no device to apply the matrix on
        dev = AssembledOperator(M, A.image_shape, A.volume_shape, queue=A.queue)
        row["csr_device_product_s"] = product_time(dev, cla.to_device(A.queue, x), cla.to_device(A.queue, y),
                                                   A.queue)
    row["max_rel_error"] = max(
        float(np.linalg.norm(host.forward(x) - A.forward(x)) / np.linalg.norm(A.forward(x))),
        float(np.linalg.norm(host.adjoint(y) - A.adjoint(y)) / np.linalg.norm(A.adjoint(y))))
    with tempfile.TemporaryDirectory() as d:
        AssemblyCache.of(d).store("k" * 64, M, wait=True)
        t0 = time.perf_counter()
        AssemblyCache.of(d).load("k" * 64)
        row["cache_load_s"] = time.perf_counter() - t0
    if old_csr:
        R = SystemModel(cam, scene.volume, backend="numpy", check_memory=False)
        t0 = time.perf_counter()
        R.to_sparse()
        row["old_to_sparse_s"] = time.perf_counter() - t0
    return row


def bench_assembled(problems=("small", "three40"), device=None, iterations=3, old_csr=False,
                    out="out/bench_assembled") -> dict:
    """Matrix-free against assembled, side by side in one run (``bench assembled``): per camera
    the products and the assembly; per problem the FISTA iteration with each back-end and the
    time to solution (model building or assembly plus 100 iterations: the build measured, 100 ×
    the median of ``iterations`` measured iterations), ``auto`` with an empty cache and again
    with the matrices cached (a second run, another frame)."""
    with outputs_of(out, ("bench_assembled.json",)) as outset:     # checked and locked before the work
        return _bench_assembled(problems, device, iterations, old_csr, outset)


def _bench_assembled(problems, device, iterations, old_csr, outset) -> dict:
    import os

    from ..backend.model.backends.assembled.cache import CACHE_ENV, CACHE_SUFFIX, clear_memory, wait_for_cache_writes
    from ..backend.model.backends.assembled.choice import Rates
    dev = working_device(device)              # None: the host path (no OpenCL device works)
    rows, runs = [], []
    for problem in problems:
        scene = assembled_problem(problem)
        cams = [bench_assembled_camera(scene, n, dev, old_csr and problem == "small") for n in scene.camera_names]
        for r in cams:
            r["problem"] = problem
            print(json.dumps(r), flush=True)
        rows += cams
        images, _ = simulate(scene, backend="opencl", device=dev)
        st = dataclasses.replace(scene.reconstruction, iterations=iterations)
        with tempfile.TemporaryDirectory() as cache:
            old = os.environ.get(CACHE_ENV)
            os.environ[CACHE_ENV] = cache
            try:
                Rates.for_device(dev)                   # measured once per device (not part of a run)
                for label, backend in (("matrix-free", "opencl"), ("assembled", "assembled"),
                                       ("auto, empty cache", "auto"), ("auto, cached", "auto")):
                    clear_memory()                      # a new process: at most the disk cache
                    if label != "auto, cached":         # (each run below waits for its writes)
                        for f in Path(cache, "matrices").glob("*" + CACHE_SUFFIX):
                            f.unlink()
                    t0 = time.perf_counter()
                    # auto decides for the 100 iterations of a real run (the default), of which a few are timed
                    ops = build_operators(scene, backend=backend, device=dev, iterations=100)
                    res = reconstruct(scene, images, settings=st, backend=backend, device=dev, operators=ops)
                    wall = time.perf_counter() - t0
                    t1 = time.perf_counter()
                    wait_for_cache_writes()             # what the process still waits for at exit
                    cache_wait = time.perf_counter() - t1
                    per = float(np.median(res.iteration_times))
                    setup = wall - float(np.sum(res.iteration_times))
                    run = {"problem": problem, "run": label, "backend": res.backend, "setup_s": setup,
                           "s_per_iteration": per, "iterations": iterations,
                           "time_to_solution_100_s": setup + 100 * per, "time_20_s": setup + 20 * per,
                           "cache_write_wait_s": cache_wait,
                           "operators": res.info.get("operators")}
                    print(json.dumps(run, default=str), flush=True)
                    runs.append(run)
            finally:
                if old is None:
                    os.environ.pop(CACHE_ENV, None)
                else:
                    os.environ[CACHE_ENV] = old
    head = ("| problem | camera | nnz | matrix (MB) | MF fwd+adj (s) | CSR host fwd+adj (s) | CSR device fwd+adj (s) "
            "| MF / CSR | MF build (s) | plan (s) | assembly (s) | cache load (s) | old to_sparse (s) |")
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        on_device = r["csr_device_product_s"]
        best = min(r["csr_host_product_s"], on_device if on_device is not None else float("inf"))
        lines.append(f"| {r['problem']} | {r['camera']} | {r['nnz'] / 1e6:.2f}M | {r['csr_bytes'] / 1e6:.0f} | "
                     f"{r['mf_product_s']:.3f} | {r['csr_host_product_s']:.4f} | "
                     f"{'-' if on_device is None else f'{on_device:.4f}'} | "
                     f"{r['mf_product_s'] / best:.0f}× | {r['mf_first_image_s']:.2f} | {r['plan_s']:.2f} | "
                     f"{r['assembly_s']:.2f} | {r['cache_load_s']:.2f} | "
                     + (f"{r['old_to_sparse_s']:.0f} |" if "old_to_sparse_s" in r else "n/a |"))
    lines += ["", "| problem | run | set-up (s) | s / iteration | build + 20 iterations (s) | "
                  "build + 100 iterations (s) |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['problem']} | {r['run']} | {r['setup_s']:.1f} | {r['s_per_iteration']:.3f} | "
              f"{r['time_20_s']:.1f} | {r['time_to_solution_100_s']:.1f} |" for r in runs]
    report = {"device": _name(dev), "cameras": rows, "runs": runs, "table": "\n".join(lines)}
    outset.write("bench_assembled.json", lambda p: p.write_text(json.dumps(report, indent=2, default=str)))
    return report
