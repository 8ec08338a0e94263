// y = A x for a CSR matrix (float32 values, int32 indices): one work-item per row, a gather
// with no atomics.  The adjoint runs the same kernel on the stored CSR of Aᵀ.
__kernel void ft_csr_spmv(__global float *y, __global const int *indptr, __global const int *indices,
                          __global const float *data, __global const float *x, const int rows) {
    const int r = get_global_id(0);
    if (r >= rows) return;
    float acc = 0.0f;
    for (int p = indptr[r]; p < indptr[r + 1]; ++p) acc += data[p] * x[indices[p]];
    y[r] = acc;
}

// The same with a work-group per row (rows with hundreds of entries on a GPU): each work-item
// sums a strided share, then a tree reduction in local memory.  The local size is a power of two.
__kernel void ft_csr_spmv_group(__global float *y, __global const int *indptr, __global const int *indices,
                                __global const float *data, __global const float *x, const int rows,
                                __local float *part) {
    const int r = get_group_id(0);
    const int l = get_local_id(0), n = get_local_size(0);
    float acc = 0.0f;
    if (r < rows)
        for (int p = indptr[r] + l; p < indptr[r + 1]; p += n) acc += data[p] * x[indices[p]];
    part[l] = acc;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int s = n / 2; s > 0; s >>= 1) {
        if (l < s) part[l] += part[l + s];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (l == 0 && r < rows) y[r] = part[0];
}
