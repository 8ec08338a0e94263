/* Partial sums of Σ x_i (the ℓ1 term on x >= 0).  Needs solver_partial_sum.cl. */
PARTIAL_SUM(ft_sum, __global const float *x, (REAL)x[i])
