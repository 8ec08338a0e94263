/* out = a x + b y */
__kernel void ft_lincomb(__global float *out, const float a, __global const float *x, const float b,
                         __global const float *y, const int n) {
    int i = get_global_id(0);
    if (i < n) out[i] = a * x[i] + b * y[i];
}
