/* Partial sums of Σ a_i b_i (the gains' inner products).  Needs solver_partial_sum.cl. */
PARTIAL_SUM(ft_dot, __global const float *a COMMA __global const float *b, (REAL)a[i] * (REAL)b[i])
