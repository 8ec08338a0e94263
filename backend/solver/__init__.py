"""Flame reconstruction (paper §V, Table V, Appendix A): FISTA with camera gains.

Minimize over ``x >= 0`` and per-camera gains ``γ_c`` (the first camera's fixed at 1)

    Ψ(x, γ) = Σ_c ½‖A_c x − γ_c y_c‖²_{W_c} + ν‖x‖₁ + R(x),
    R(x)    = (β/2) Σ_j Σ_{l∈N26(j)} ψ(x_j − x_l),

with the gains eliminated in closed form and a diagonal majorizer ``D + 36β`` of the
reduced cost's Hessian; derivations and measurements in docs/reconstruction.md.

    regularizer.py       ψ, ψ', ψ'', R with its gradient, Hessian and majorizer bound
    camera_operators.py  the cameras as LinearOperators with ordered subsets (build_operators)
    arrays.py            numpy / OpenCL array back-ends (kernels/solver_*.cl)
    problem.py           data terms, gains, weights, majorizers, cost, gradient, KKT
    fista.py             one FISTA iteration (with and without subsets)
    callbacks.py         progress and cancel, checkpoints, phase timing
    run.py               solve (the loop) and reconstruct (build + solve)
    checkpoint.py        the resumable state and its file
    result.py            ReconstructionResult
    console.py           a run in a terminal: Ctrl-C, the progress bar, the printed summary

``reconstruct(scene, images)`` is the one-call entry point; ``build_problem`` +
``solve`` keep the problem (majorizers) for several runs.
"""
from .arrays import NumpyArrays, OpenCLArrays, arrays_for
from .callbacks import CheckpointCallback, PhaseTimer, ProgressCallback, SolverCallback
from .camera_operators import BACKENDS, CameraOperator, CellRestriction, MatrixCamera, build_operators
from .checkpoint import ReconstructionState, check_resume, load_checkpoint, save_checkpoint
from .problem import ReconstructionProblem, build_problem
from .regularizer import (
                          HALF_NEIGHBOURS,
                          POTENTIAL_CODES,
                          REGULARIZER_CURVATURE,
                          ddpsi,
                          dpsi,
                          neighbour_counts,
                          psi,
                          regularizer_bound,
                          regularizer_gradient,
                          regularizer_hessian,
                          regularizer_value,
)
from .result import ReconstructionResult
from .run import Run, reconstruct, solve

__all__ = ["BACKENDS", "CameraOperator", "CellRestriction", "CheckpointCallback", "HALF_NEIGHBOURS",
           "MatrixCamera", "NumpyArrays", "OpenCLArrays", "POTENTIAL_CODES", "PhaseTimer", "ProgressCallback",
           "REGULARIZER_CURVATURE", "ReconstructionProblem", "ReconstructionResult", "ReconstructionState",
           "Run", "SolverCallback", "arrays_for", "build_operators", "build_problem", "check_resume", "ddpsi",
           "dpsi", "load_checkpoint", "neighbour_counts", "psi", "reconstruct", "regularizer_bound",
           "regularizer_gradient", "regularizer_hessian", "regularizer_value", "save_checkpoint", "solve"]
