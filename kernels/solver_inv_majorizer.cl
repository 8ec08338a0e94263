/* The inverse majorizer free / (d + c) (0 where d + c <= 0 or the voxel is held at zero:
   free = 0 outside the support), recomputed on the device when the gains change. */
__kernel void ft_inv_majorizer(__global float *out, __global const float *d, const float c,
                               __global const float *free, const int n) {
    int i = get_global_id(0);
    if (i < n) {
        float dt = d[i] + c;
        out[i] = (dt > 0.0f && free[i] > 0.0f) ? 1.0f / dt : 0.0f;
    }
}
