/* out = x ⊙ y */
__kernel void ft_mul(__global float *out, __global const float *x, __global const float *y, const int n) {
    int i = get_global_id(0);
    if (i < n) out[i] = x[i] * y[i];
}
