/* Partial sums of Σ w_i (p_i − γ y_i)², one camera's data term (×2).  Needs
   solver_partial_sum.cl. */
PARTIAL_SUM(ft_wcost, __global const float *p COMMA const REAL g COMMA __global const float *y COMMA
            __global const float *w,
            (REAL)w[i] * ((REAL)p[i] - g * (REAL)y[i]) * ((REAL)p[i] - g * (REAL)y[i]))
