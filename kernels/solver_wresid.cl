/* The weighted residual W p − γ W y of one camera (W y precomputed as wy). */
__kernel void ft_wresid(__global float *out, __global const float *w, __global const float *p,
                        const float gamma, __global const float *wy, const int n) {
    int i = get_global_id(0);
    if (i < n) out[i] = w[i] * p[i] - gamma * wy[i];
}
