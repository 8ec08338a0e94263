/* The FISTA update x⁺ = [z − D_t⁻¹ (g + ∇R + ν)]_+ (the ℓ1 term is linear on x >= 0). */
__kernel void ft_prox(__global float *out, __global const float *z, __global const float *g,
                      __global const float *gr, __global const float *inv_d, const float nu, const int n) {
    int i = get_global_id(0);
    if (i < n) out[i] = fmax(z[i] - inv_d[i] * (g[i] + gr[i] + nu), 0.0f);
}
