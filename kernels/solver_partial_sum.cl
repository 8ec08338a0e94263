/* Work-group partial sums (grid-stride loop, tree in local memory): each reduction kernel
   writes one partial per work-group to out[]; the host adds the few partials.
   PARTIAL_SUM(NAME, ARGS, MAP) defines
       NAME(ARGS, const int n, __global REAL *out, __local REAL *scratch)
   summing MAP (an expression of i) over i < n.  COMMA separates ARGS. */
#define PARTIAL_SUM(NAME, ARGS, MAP)                                                   \
__kernel void NAME(ARGS, const int n, __global REAL *out, __local REAL *scratch) {     \
    int lid = get_local_id(0);                                                         \
    REAL acc = 0;                                                                      \
    for (int i = get_global_id(0); i < n; i += get_global_size(0)) acc += (MAP);       \
    scratch[lid] = acc;                                                                \
    barrier(CLK_LOCAL_MEM_FENCE);                                                      \
    for (int s = get_local_size(0) / 2; s > 0; s >>= 1) {                              \
        if (lid < s) scratch[lid] += scratch[lid + s];                                 \
        barrier(CLK_LOCAL_MEM_FENCE);                                                  \
    }                                                                                  \
    if (lid == 0) out[get_group_id(0)] = scratch[0];                                   \
}
#define COMMA ,
