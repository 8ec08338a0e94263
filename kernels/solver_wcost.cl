/* Partial sums of Σ w_i (a p_i − b y_i)², one camera's data term (×2; a = g, b = 1) or
   pᵀW p (a = 1, b = 0).  Needs solver_partial_sum.cl. */
PARTIAL_SUM(ft_wcost, __global const float *p COMMA const REAL a COMMA const REAL b COMMA
            __global const float *y COMMA __global const float *w,
            (REAL)w[i] * (a * (REAL)p[i] - b * (REAL)y[i]) * (a * (REAL)p[i] - b * (REAL)y[i]))
