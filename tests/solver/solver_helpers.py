"""Shared set-ups of the solver tests: small problems (8³–10³ voxels, 16²–64² pixels) on
scipy CSR matrices or the float64 reference, so each file runs in seconds on 2 cores."""
import functools

import numpy as np
import scenes

from flame_tomography.backend import solver
from flame_tomography.backend.scene.scene import ReconstructionSettings

# These tests state β and ν as absolute weights of the cost (the API default reads them
# relative to the data curvature, see test_relative_strength_is_beta_times_median_d).
reconstruct = functools.partial(solver.reconstruct, relative=False)
build_problem = functools.partial(solver.build_problem, relative=False)

S = ReconstructionSettings


def three_camera_scene(k=3, pixels=20, shape=(8, 8, 8), voxel=5.0, **recon):
    d = scenes.scene(scenes.single_lens("a", pixels=pixels, pitch=0.1, k=k),
                     scenes.single_lens("b", pixels=pixels, pitch=0.1, k=k, yaw=30),
                     scenes.single_lens("c", pixels=pixels, pitch=0.1, k=k, yaw=-30), shape=shape, voxel=voxel)
    if recon:
        d["reconstruction"] = recon
    return d


def median_d(sc, ops, images, **kw):
    """Median over the seen and free voxels where the light is (support.lit_hull) of the
    data majorizer Σ_c g_c² D_c at the starting gains, D_c = diag(A_cᵀW_cA_c 1) from the
    explicit matrices."""
    from flame_tomography.backend.measurements.support import lit_hull
    pb = build_problem(sc, images, settings=S(iterations=1, beta=0.0), backend="csr", operators=ops, **kw)
    pb.setup_majorizers()
    ones = np.ones(pb.support.size)
    D = sum(g * g * (ops[c.name].matrix.T @ (np.asarray(c.w).ravel() * (ops[c.name].matrix @ ones)))
            for c, g in zip(pb.cams, pb.initial_gains)).reshape(pb.volume_shape)
    sel = (D > 0) & pb.support & lit_hull(pb)
    return float(np.median(D[sel]))


def _opencl_ok():
    try:
        from flame_tomography.backend.model.backends.opencl import choose_device
        choose_device(None)
        return True
    except Exception:
        return False
