/* The weighted residual a W p − b W y of one camera (W y precomputed as wy; with the
   camera's gain g: a = g², b = g, so that the adjoint gives g Aᵀ W (g A x − y)). */
__kernel void ft_wresid(__global float *out, __global const float *w, __global const float *p,
                        const float a, const float b, __global const float *wy, const int n) {
    int i = get_global_id(0);
    if (i < n) out[i] = a * w[i] * p[i] - b * wy[i];
}
