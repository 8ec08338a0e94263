// Separable light-transport and volume-resampling kernels (paper §IV-B).
//
// Every 1-D operator (one slice/lenslet/column and one angular cell, one
// axis) is a band: output row r reads N[b][r] <= TAPS consecutive inputs from
// start J[b][r] with coefficients C[b][r][tap] (TAPS: the row stride of C; N:
// the row's run of taps up to its last non-zero entry, so no gather multiplies
// the zeros that pad the narrower rows).  The forward and the adjoint each
// gather with their own band (the adjoint's is the transpose, built from the
// same footprint values on the host), so every work-item owns exactly one
// output element: no atomics, no races, and <Ax, y> = <x, A^T y> up to
// float32 summation order.  Arrays are float32, C order; the fastest index
// of each work-item grid is the fastest memory axis so neighbouring
// work-items read and write neighbouring addresses.

// Footprint entries (transport.py, README "The model", *Footprint*) evaluated on the device,
// in double precision where the device has it (REAL_DOUBLE), so tables need not be computed on
// the host and the rotation's shears need none at all.
#ifdef REAL_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real;
#else
typedef float real;
#endif

// Antiderivative from -inf of the unit trapezoid with half plateau p and ramp w.
inline real trap_F(real x, const real p, const real w)
{
    const real b = p + w;
    x = clamp(x, -b, b);
    if (x < -p) return w > 0 ? (x + b) * (x + b) / (2 * w) : (real)0;
    if (x <= p) return (real)0.5 * w + (x + p);
    return 2 * p + w - (w > 0 ? (b - x) * (b - x) / (2 * w) : (real)0);
}

inline real trap_value(const real x, const real p, const real w)
{
    const real ax = fabs(x);
    if (ax <= p) return (real)1;
    if (ax < p + w) return (p + w - ax) / (w > 0 ? w : (real)1);
    return (real)0;
}

// Entry between source centre sj (pitch sp) and target centre si: alpha, offset of the ray map,
// plateau/ramp of the trapezoid, hs = height * scale; sharp: the source pixel is not a point.
inline real footprint_entry(const real alpha, const real offset, const real sj, const real si,
                            const real sp, const real p, const real w, const real hs, const int sharp)
{
    if (sharp) {
        const real xa = alpha * (sj - (real)0.5 * sp) + offset - si;
        const real xb = alpha * (sj + (real)0.5 * sp) + offset - si;
        const real lo = fmin(xa, xb), hi = fmax(xa, xb);
        if (hi <= -(p + w) || lo >= p + w) return (real)0;     // outside the trapezoid: exactly 0
        return hs * ((trap_F(hi, p, w) - trap_F(lo, p, w)) / fabs(alpha));
    }
    return hs * (sp * trap_value(alpha * sj + offset - si, p, w));
}

// Band tables of a stack of 1-D transports (transport.stacked_band): block b, cell k, row r.
// P[b] = alpha, width, height*scale, src pitch, src centre, src n, dst pitch, dst centre, dst n,
// own taps (NPARAM reals); O[b][k] the cell offsets.  Rows beyond a block's own are zero.
// J[row] = start, C[row][t] for t < width (the band as transport.footprint_band has it) and
// S[row] = the run of taps from the row's first to its last non-zero entry (0: none), which
// band_compact then drops the zero taps around.
#define NPARAM 10
__kernel void band_table(__global int *J, __global float *C, __global int *S, __global const real *P,
                         __global const real *O, const int n_cells, const int n_rows, const int width)
{
    const int r = get_global_id(0), k = get_global_id(1), b = get_global_id(2);
    if (r >= n_rows || k >= n_cells) return;
    __global const real *q = P + (size_t)b * (NPARAM + 1);
    const real alpha = q[0], wd = q[1], hs = q[2], sp = q[3], sc = q[4], dp = q[6], dc = q[7];
    const int sn = (int)q[5], dn = (int)q[8], taps = (int)q[9], transpose = (int)q[10];
    const real offset = O[(size_t)b * n_cells + k];
    const real reach = (real)0.5 * (dp + wd) + (real)0.5 * fabs(alpha) * sp;
    const int sharp = fabs(alpha) * sp > (real)1e-9 * dp;
    const real plateau = (real)0.5 * fabs(dp - wd), ramp = fmin(dp, wd);
    const size_t row = ((size_t)b * n_cells + k) * n_rows + r;
    __global float *c = C + row * width;
    const real rp = transpose ? sp : dp, rc = transpose ? sc : dc;
    const int rn = transpose ? sn : dn;
    const real cp = transpose ? dp : sp, cc = transpose ? dc : sc;
    const int cn = transpose ? dn : sn;
    if (r >= rn) {
        J[row] = 0;
        S[row] = 0;
        for (int t = 0; t < width; ++t) c[t] = 0.0f;
        return;
    }
    const real rcen = rc + (r - (rn - 1) / (real)2) * rp;
    const real first = cc - (cn - 1) / (real)2 * cp;
    real lo;
    if (transpose)
        lo = floor((alpha * rcen + offset - reach - first) / cp);
    else
        lo = sharp ? floor(((rcen - offset) / alpha - reach / fabs(alpha) - first) / cp) : (real)0;
    const int start = (int)clamp(lo, (real)0, (real)max(cn - taps, 0));
const int stop = min(start + taps, cn);          // the row's window: [start, stop)
    J[row] = start;
    int f = -1, l = -1;
    for (int t = 0; t < width; ++t) {
        const int j = start + t;
        float v = 0.0f;
        if (j < stop)
            v = (float)(transpose ? footprint_entry(alpha, offset, rcen, first + j * cp, sp, plateau, ramp, hs, sharp)
                                  : footprint_entry(alpha, offset, first + j * cp, rcen, sp, plateau, ramp, hs, sharp));
        c[t] = v;
        if (v != 0.0f) {
            if (f < 0) f = t;
            l = t;
        }
    }
    S[row] = f < 0 ? 0 : l - f + 1;
}

// The band of band_table (width w_in) with the taps that are zero in every row dropped
// (w_out: the widest run S): each row starts at its first non-zero entry, kept inside its
// block's columns, and Nc[row] counts its taps up to the last non-zero one; the same entries,
// so gathers sum the same non-zero terms in the same order.
__kernel void band_compact(__global const int *J, __global const float *C, __global int *Jc,
                           __global float *Cc, __global int *Nc, __global const real *P, const int n_cells,
                           const int n_rows, const int w_in, const int w_out)
{
    const int r = get_global_id(0), k = get_global_id(1), b = get_global_id(2);
    if (r >= n_rows || k >= n_cells) return;
    __global const real *q = P + (size_t)b * (NPARAM + 1);
    const int cn = (int)q[10] ? (int)q[8] : (int)q[5];
    const size_t row = ((size_t)b * n_cells + k) * n_rows + r;
    __global const float *c = C + row * w_in;
    int f = 0;
    while (f < w_in && c[f] == 0.0f) ++f;
    const int j0 = J[row];
    const int s2 = clamp(f < w_in ? j0 + f : j0, 0, max(cn - w_out, 0));
    Jc[row] = s2;
    int count = 0;
    for (int t = 0; t < w_out; ++t) {
        const int u = s2 + t - j0;
        const float v = (u >= 0 && u < w_in) ? c[u] : 0.0f;
        Cc[row * w_out + t] = v;
        if (v != 0.0f) count = t + 1;
    }
    Nc[row] = count;
}

// Work-items of the hot gathers own VEC consecutive outputs along the fastest axis (vector
// loads and stores; the last one of a row may own fewer).  The host sets VEC per device
// (DeviceContext.vector): 16 on CPUs, one AVX-512 register or two AVX2 ones per accumulator.
#ifndef VEC
#define VEC 16
#endif
#define VCAT_(a, b) a##b
#define VCAT(a, b) VCAT_(a, b)
typedef VCAT(float, VEC) floatv;

inline floatv loadv(__global const float *p, const int n)
{
    if (n >= VEC) return VCAT(vload, VEC)(0, p);
    float tail[VEC];
    for (int i = 0; i < VEC; ++i) tail[i] = i < n ? p[i] : 0.0f;
    return VCAT(vload, VEC)(0, tail);
}

inline void storev(__global float *p, const floatv v, const int n)
{
    if (n >= VEC) { VCAT(vstore, VEC)(v, 0, p); return; }
    float tail[VEC];
    VCAT(vstore, VEC)(v, 0, tail);
    for (int i = 0; i < n; ++i) p[i] = tail[i];
}

#define INLINE inline __attribute__((always_inline))

// loadv / storev, or plain vector accesses where the caller knows the vector is whole
INLINE floatv ld(__global const float *p, const int n, const int whole)
{
    return whole ? VCAT(vload, VEC)(0, p) : loadv(p, n);
}

INLINE void st(__global float *p, const floatv v, const int n, const int whole)
{
    if (whole) VCAT(vstore, VEC)(v, 0, p);
    else storev(p, v, n);
}

// VEC rows of VEC floats transposed in registers: log2(VEC) stages, each swapping the
// off-diagonal blocks of the stage's size (8, 4, 2, 1 for 16 lanes).
#define SWAP_BLOCKS(b, LO, HI)                                                      \
    for (int i = 0; i < VEC; ++i)                                                   \
        if ((i & (b)) == 0) {                                                       \
            const floatv x = r[i], y = r[i + (b)];                                  \
            r[i] = shuffle2(x, y, (VCAT(uint, VEC))LO);                             \
            r[i + (b)] = shuffle2(x, y, (VCAT(uint, VEC))HI);                       \
        }
inline void transpose_lanes(floatv *r)
{
#if VEC == 16
    SWAP_BLOCKS(8, (0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23), (8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31))
    SWAP_BLOCKS(4, (0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27), (4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31))
    SWAP_BLOCKS(2, (0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29), (2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31))
    SWAP_BLOCKS(1, (0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30), (1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31))
#elif VEC == 8
    SWAP_BLOCKS(4, (0, 1, 2, 3, 8, 9, 10, 11), (4, 5, 6, 7, 12, 13, 14, 15))
    SWAP_BLOCKS(2, (0, 1, 8, 9, 4, 5, 12, 13), (2, 3, 10, 11, 6, 7, 14, 15))
    SWAP_BLOCKS(1, (0, 8, 2, 10, 4, 12, 6, 14), (1, 9, 3, 11, 5, 13, 7, 15))
#elif VEC == 4
    SWAP_BLOCKS(2, (0, 1, 4, 5), (2, 3, 6, 7))
    SWAP_BLOCKS(1, (0, 4, 2, 6), (1, 5, 3, 7))
#elif VEC == 2
    SWAP_BLOCKS(1, (0, 2), (1, 3))
#endif
}
#undef SWAP_BLOCKS

// out = permute/flip(in), each source voxel split m^3 times (m = 1: a plain permutation):
// out[i0][i1][i2] = in[base + (i0/m)*st0 + (i1/m)*st1 + (i2/m)*st2] (strides may be negative).
// A work-item copies one output row (i0, i1); the transposes, whose rows are strided in the
// input, go through transpose3.
__kernel void permute3(__global const float *in, __global float *out,
                       const int n1, const int n2,
                       const int base, const int st0, const int st1, const int st2, const int m)
{
    const int i1 = get_global_id(0), i0 = get_global_id(1);
    if (i1 >= n1) return;
    __global float *o = out + ((size_t)i0 * n1 + i1) * n2;
    __global const float *src = in + base + (i0 / m) * st0 + (i1 / m) * st1;
    if (m == 1 && st2 == 1)
        for (int i2 = 0; i2 < n2; ++i2) o[i2] = src[i2];
    else if (m == 1 && st2 == -1)
        for (int i2 = 0; i2 < n2; ++i2) o[i2] = src[-i2];
    else
        for (int i2 = 0; i2 < n2; ++i2) o[i2] = src[(i2 / m) * st2];
}

// permute3 (m = 1) where the input runs along output axis `a` (0 or 1), not the fastest one:
// a work-item moves a VEC x VEC tile (axis a by axis 2, of one index of the third axis),
// read as VEC runs along a, turned in registers, written as VEC runs along axis 2, so that
// the reads and the writes are both contiguous.
__kernel void transpose3(__global const float *in, __global float *out, const int n0, const int n1, const int n2,
                         const int base, const int st0, const int st1, const int st2, const int a)
{
    const int ia0 = VEC * get_global_id(0), i20 = VEC * get_global_id(1), other = get_global_id(2);
    const int na = a == 0 ? n0 : n1;
    if (ia0 >= na || i20 >= n2) return;
    const int sa = a == 0 ? st0 : st1, so = a == 0 ? st1 : st0;
    const int ma = min(VEC, na - ia0), m2 = min(VEC, n2 - i20);
    __global const float *src = in + base + ia0 * sa + other * so + i20 * st2;
    floatv r[VEC];                                    // r[j]: the run along a at i2 = i20 + j
    for (int j = 0; j < VEC; ++j) {
        float run[VEC];
        for (int i = 0; i < VEC; ++i)
            run[i] = i < ma && j < m2 ? src[i * sa + j * st2] : 0.0f;
        r[j] = VCAT(vload, VEC)(0, run);
    }
    transpose_lanes(r);                               // r[i]: the run along axis 2 at ia = ia0 + i
    for (int i = 0; i < ma; ++i) {
        const int ia = ia0 + i;
        st(out + ((size_t)(a == 0 ? ia : other) * n1 + (a == 0 ? other : ia)) * n2 + i20, r[i], m2, m2 == VEC);
    }
}

// Adjoint of the voxel split: coarse[c0][c1][c2] = sum of the m^3 fine voxels inside it.
__kernel void block_sum3(__global const float *fine, __global float *coarse,
                         const int n1, const int n2, const int m)
{
    const int c2 = get_global_id(0), c1 = get_global_id(1), c0 = get_global_id(2);
    if (c2 >= n2 || c1 >= n1) return;
    const int f1 = n1 * m, f2 = n2 * m;
    float acc = 0.0f;
    for (int a = 0; a < m; ++a)
        for (int b = 0; b < m; ++b)
            for (int c = 0; c < m; ++c)
                acc += fine[((size_t)(c0 * m + a) * f1 + (c1 * m + b)) * f2 + (c2 * m + c)];
    coarse[((size_t)c0 * n1 + c1) * n2 + c2] = acc;
}

// Shear along one axis of a 3-D array, split as (outer, axis, inner) (rotation.Shear: an L2
// projection of each sheared column, alpha = 1):
// out[o][r][n] = sum_j B_col(r, j) * in[o][j][n], col = o * n_inner + n the column over the two
// other axes (i1, i2) = (col / n2, col % n2), whose offset is -(k1 c1[i1] + k2 c2[i2]).
// G = (k1, c1 first, c1 pitch, k2, c2 first, c2 pitch, in first, in pitch, out first, out pitch,
// sweep width, height * scale).  transpose: the adjoint (rows over the input cells).
// SHEAR_ROW sets up one output row: its first column `start` and what its entries need.
#define SHEAR_ROW                                                                                        \
    const int n_rows = transpose ? n_in : n_out, n_cols = transpose ? n_out : n_in;                     \
    if (n >= n_inner || r >= n_rows) return;                                                            \
    const int col = o * n_inner + n;                                                                    \
    const real offset = -(G[0] * (G[1] + (col / n2) * G[2]) + G[3] * (G[4] + (col % n2) * G[5]));      \
    const real sf = G[6], sp = G[7], df = G[8], dp = G[9], wd = G[10], hs = G[11];                      \
    const real plateau = (real)0.5 * fabs(dp - wd), ramp = fmin(dp, wd);                                \
    const real reach = (real)0.5 * (dp + wd) + (real)0.5 * sp;                                          \
    const real rcen = transpose ? sf + r * sp : df + r * dp;                                            \
    const real cf = transpose ? df : sf, cp = transpose ? dp : sp;                                      \
    const real lo = transpose ? floor((rcen + offset - reach - cf) / cp)                                \
                              : floor(((rcen - offset) - reach - cf) / cp);                             \
    const int start = (int)clamp(lo, (real)0, (real)max(n_cols - taps, 0));
#define SHEAR_ENTRY(j) ((float)(transpose ? footprint_entry(1, offset, rcen, cf + (j) * cp, sp, plateau, ramp, hs, 1) \
                                          : footprint_entry(1, offset, cf + (j) * cp, rcen, sp, plateau, ramp, hs, 1)))

// The entries computed on the fly (no tables: at the paper's size they would be GBs).
__kernel void shear_axis(__global const float *in, __global float *out, __global const real *G,
                         const int n_in, const int n_out, const int n_inner, const int n2,
                         const int taps, const int transpose)
{
    const int n = get_global_id(0), r = get_global_id(1), o = get_global_id(2);
    SHEAR_ROW
    float acc = 0.0f;
    for (int t = 0; t < taps; ++t) {
        const int j = start + t;
        if (j >= n_cols) break;
        acc += SHEAR_ENTRY(j) * in[((size_t)o * n_cols + j) * n_inner + n];
    }
    out[((size_t)o * n_rows + r) * n_inner + n] = acc;
}

// The same entries as a table (J[row] = start, C[row][t]; row = col * n_rows + r), for
// shear_table_apply: where the tables fit, a product reads them instead of recomputing.
__kernel void shear_table(__global int *J, __global float *C, __global const real *G,
                          const int n_in, const int n_out, const int n_inner, const int n2,
                          const int taps, const int transpose)
{
    const int n = get_global_id(0), r = get_global_id(1), o = get_global_id(2);
    SHEAR_ROW
    const size_t row = (size_t)col * n_rows + r;
    J[row] = start;
    for (int t = 0; t < taps; ++t)
        C[row * taps + t] = start + t < n_cols ? SHEAR_ENTRY(start + t) : 0.0f;
}
#undef SHEAR_ROW
#undef SHEAR_ENTRY

// shear_axis through the table of shear_table:
// out[o][r][n] = sum_tap C[col][r][tap] * in[o][J[col][r] + tap][n]
__kernel void shear_table_apply(__global const float *in, __global float *out,
                                __global const float *C, __global const int *J,
                                const int n_in, const int n_out, const int n_inner, const int taps)
{
    const int n = get_global_id(0), r = get_global_id(1), o = get_global_id(2);
    if (n >= n_inner || r >= n_out) return;
    const int col = o * n_inner + n;
    const size_t row = (size_t)col * n_out + r;
    const int j0 = J[row];
    __global const float *c = C + row * taps;
    float acc = 0.0f;
    for (int t = 0; t < taps; ++t) {
        if (j0 + t >= n_in) break;
        acc += c[t] * in[((size_t)o * n_in + j0 + t) * n_inner + n];
    }
    out[((size_t)o * n_out + r) * n_inner + n] = acc;
}



// Merge angular cells with the aperture weights: the source light field of a
// slice does not depend on angle, so the t-filtered images of all t-cells are
// combined per s-cell before the s-transport (exact; saves n_kt s-transports).
// out[z][a][m] = sum_b W[a][b] * in[z][b][m]   (W is n_a x n_b)
__kernel void mix_cells(__global const float *in, __global float *out, __global const float *W,
                        const int na, const int nb, const int m)
{
    const int e = get_global_id(0), a = get_global_id(1), z = get_global_id(2);
    if (e >= m || a >= na) return;
    float acc = 0.0f;
    for (int b = 0; b < nb; ++b)
        acc += W[a * nb + b] * in[((size_t)z * nb + b) * m + e];
    out[((size_t)z * na + a) * m + e] = acc;
}

// The s-axis row kernels: a work-item owns RUN = 4 vectors of one row of the fastest axis and
// keeps them in registers, so a band row's start, count and entries are read once for
// 4 * VEC outputs.  Each kernel's body is an always-inline function of `whole`: called with 1
// for a work-item whose vectors lie inside the row (plain vector loads and stores; a tail
// check in every load costs as much as the arithmetic) and with 0 for a row's last one.
#define RUN (4 * VEC)

// a0..a3 += c * the 4 vectors at p (n: the outputs left in the row from p); FMA4_TO names
// another set of accumulators (b: b0..b3)
#define FMA4_TO(a, c, p, n, whole)                                                            \
    do {                                                                                      \
        a##0 += (c) * ld(p, n, whole);                   a##1 += (c) * ld((p) + VEC, (n) - VEC, whole); \
        a##2 += (c) * ld((p) + 2 * VEC, (n) - 2 * VEC, whole); a##3 += (c) * ld((p) + 3 * VEC, (n) - 3 * VEC, whole); \
    } while (0)
#define FMA4(c, p, n, whole) FMA4_TO(a, c, p, n, whole)
// the 4 vectors of a set E(a0, 0) .. E(a3, 3) stored at p
#define STORE4_OF(a, p, n, whole, E)                                                          \
    do {                                                                                      \
        st(p, E(a##0, 0), n, whole);                   st((p) + VEC, E(a##1, 1), (n) - VEC, whole);  \
        st((p) + 2 * VEC, E(a##2, 2), (n) - 2 * VEC, whole); st((p) + 3 * VEC, E(a##3, 3), (n) - 3 * VEC, whole); \
    } while (0)
#define STORE4(p, n, whole, E) STORE4_OF(a, p, n, whole, E)
#define AS_IS(a, v) (a)

// s-axis transport to the detector summed over slices and s-cells (single lens):
// y[is][it] = sum_z sum_ks sum_tap Cs[z][ks][is][tap] * U[z][ks][Js + tap][it]
INLINE void s_gather_sum_run(__global const float *U, __global float *y, __global const float *Cs,
                             __global const int *Js, __global const int *Ns, const int nzk, const int ns_in,
                             const int ns_out, const int nt, const int taps, const int n, const int accumulate,
                             const int whole)
{
    floatv a0 = (floatv)(0.0f), a1 = a0, a2 = a0, a3 = a0;
    if (accumulate) {                            // the earlier slices' sum first, as it was added
        a0 = ld(y, n, whole);                   a1 = ld(y + VEC, n - VEC, whole);
        a2 = ld(y + 2 * VEC, n - 2 * VEC, whole); a3 = ld(y + 3 * VEC, n - 3 * VEC, whole);
    }
    for (int zk = 0; zk < nzk; ++zk, U += (size_t)ns_in * nt, Js += ns_out, Ns += ns_out, Cs += (size_t)ns_out * taps) {
        __global const float *u = U + (size_t)Js[0] * nt;
        for (int t = 0; t < Ns[0]; ++t, u += nt)
            FMA4(Cs[t], u, n, whole);
    }
    STORE4(y, n, whole, AS_IS);
}

__kernel void s_gather_sum(__global const float *U, __global float *Y,
                           __global const float *Cs, __global const int *Js, __global const int *Ns,
                           const int nz, const int nks, const int ns_in, const int ns_out,
                           const int nt, const int taps, const int z0, const int accumulate)
{
    const int it = RUN * get_global_id(0), is = get_global_id(1);
    if (it >= nt || is >= ns_out) return;
    const size_t row = (size_t)z0 * nks * ns_out + is;
    const int n = nt - it;
    if (n >= RUN)
        s_gather_sum_run(U + it, Y + (size_t)is * nt + it, Cs + row * taps, Js + row, Ns + row, nz * nks, ns_in,
                         ns_out, nt, taps, n, accumulate, 1);
    else
        s_gather_sum_run(U + it, Y + (size_t)is * nt + it, Cs + row * taps, Js + row, Ns + row, nz * nks, ns_in,
                         ns_out, nt, taps, n, accumulate, 0);
}

// Adjoint of s_gather_sum for one slice block:
// G[z][ks][js][it] = sum_tap CsT[z][ks][js][tap] * Y[Is + tap][it]
INLINE void s_scatter_run(__global const float *y, __global float *g, __global const float *c, const int count,
                          const int nt, const int n, const int whole)
{
    floatv a0 = (floatv)(0.0f), a1 = a0, a2 = a0, a3 = a0;
    for (int t = 0; t < count; ++t, y += nt)
        FMA4(c[t], y, n, whole);
    STORE4(g, n, whole, AS_IS);
}

__kernel void s_scatter(__global const float *Y, __global float *G,
                        __global const float *CsT, __global const int *Is, __global const int *NsT,
                        const int ns_in, const int ns_out, const int nt, const int taps,
                        const int nks, const int z0)
{
    const int it = RUN * get_global_id(0), js = get_global_id(1), zk = get_global_id(2);
    if (it >= nt || js >= ns_in) return;
    const int n = nt - it;
    const size_t row = ((size_t)z0 * nks + zk) * ns_in + js;
    __global const float *y = Y + (size_t)Is[row] * nt + it;
    __global float *g = G + ((size_t)zk * ns_in + js) * nt + it;
    if (n >= RUN) s_scatter_run(y, g, CsT + row * taps, NsT[row], nt, n, 1);
    else s_scatter_run(y, g, CsT + row * taps, NsT[row], nt, n, 0);
}

// s-axis transport to the microlens-array plane, every cell kept (plenoptic), for the cells
// k0 .. k0 + cells - 1 (F holds those cells only):
// F[k - k0][as][at] = W[ks][kt] * sum_z sum_tap Cs[z][ks][as][tap] * T[z][kt][Js + tap][at]
// The s-band depends on the s-cell only, so a work-item does two t-cells kt, kt + 1 of one
// s-cell (`pair`; one where n_kt is odd) and reads each band row once for both.
INLINE void s_gather_cells_run(__global const float *T, __global float *f, __global const float *Cs,
                               __global const int *Js, __global const int *Ns, const float w0, const float w1,
                               const int nz, const size_t row_step, const size_t slice_step,
                               const size_t cell_step, const size_t out_step, const int nt, const int taps,
                               const int n, const int accumulate, const int pair, const int whole)
{
    floatv a0 = (floatv)(0.0f), a1 = a0, a2 = a0, a3 = a0, b0 = a0, b1 = a0, b2 = a0, b3 = a0;
    if (w0 != 0.0f || w1 != 0.0f)
        for (int z = 0; z < nz; ++z, T += slice_step, Js += row_step, Ns += row_step, Cs += row_step * taps) {
            __global const float *p = T + (size_t)Js[0] * nt;
            for (int t = 0; t < Ns[0]; ++t, p += nt) {
                FMA4_TO(a, Cs[t], p, n, whole);
                if (pair) FMA4_TO(b, Cs[t], p + cell_step, n, whole);
            }
        }
#define WEIGHED(a, v) (accumulate ? ld(f + (v) * VEC, n - (v) * VEC, whole) + w0 * (a) : w0 * (a))
    STORE4_OF(a, f, n, whole, WEIGHED);
#undef WEIGHED
    if (pair) {
        f += out_step;
#define WEIGHED(a, v) (accumulate ? ld(f + (v) * VEC, n - (v) * VEC, whole) + w1 * (a) : w1 * (a))
        STORE4_OF(b, f, n, whole, WEIGHED);
#undef WEIGHED
    }
}

__kernel void s_gather_cells(__global const float *T, __global float *F,
                             __global const float *Cs, __global const int *Js, __global const int *Ns,
                             __global const float *W,
                             const int nz, const int nks, const int nkt,
                             const int ns_in, const int ns_out, const int nt, const int taps,
                             const int z0, const int accumulate, const int k0)
{
    const int at = RUN * get_global_id(0), as = get_global_id(1), pairs = (nkt + 1) / 2;
    if (at >= nt || as >= ns_out) return;
    const int g = get_global_id(2) / pairs, kt = 2 * (get_global_id(2) % pairs);
    const int ks = k0 / nkt + g, k = ks * nkt + kt, n = nt - at, pair = kt + 1 < nkt;
    const size_t row = ((size_t)z0 * nks + ks) * ns_out + as;
    __global const float *t = T + (size_t)kt * ns_in * nt + at;
    __global float *f = F + ((size_t)(k - k0) * ns_out + as) * nt + at;
    const size_t row_step = (size_t)nks * ns_out, slice_step = (size_t)nkt * ns_in * nt;
    const size_t cell_step = (size_t)ns_in * nt, out_step = (size_t)ns_out * nt;
    const float w0 = W[k], w1 = pair ? W[k + 1] : 0.0f;
#define RUN_WITH(pair, whole) s_gather_cells_run(t, f, Cs + row * taps, Js + row, Ns + row, w0, w1, nz, row_step, \
                                                 slice_step, cell_step, out_step, nt, taps, n, accumulate, pair, whole)
    if (pair) { if (n >= RUN) RUN_WITH(1, 1); else RUN_WITH(1, 0); }
    else      { if (n >= RUN) RUN_WITH(0, 1); else RUN_WITH(0, 0); }
#undef RUN_WITH
}

// Adjoint of s_gather_cells for one slice block and the s-cells g0 .. g0 + ng - 1 (F holds
// those cells only), the slices of the block the fastest work-group index: neighbouring
// work-groups read the same few rows of F (one row js of every slice), so F comes from
// memory about once per call rather than once per slice:
// G[z][kt][js][at] = sum_ks W[ks][kt] * sum_tap CsT[z][ks][js][tap] * F[ks - g0][kt][Is + tap][at]
INLINE void s_scatter_cells_run(__global const float *F, __global float *g, __global const float *CsT,
                                __global const int *Is, __global const int *NsT, __global const float *W,
                                const int ng, const int nkt, const int ns_in, const int ns_out, const int nt,
                                const int taps, const int n, const int whole)
{
    floatv a0 = (floatv)(0.0f), a1 = a0, a2 = a0, a3 = a0;
    for (int q = 0; q < ng; ++q, F += (size_t)nkt * ns_out * nt, Is += ns_in, NsT += ns_in, CsT += (size_t)ns_in * taps) {
        const float w = W[q * nkt];
        if (w == 0.0f) continue;
        floatv p0 = (floatv)(0.0f), p1 = p0, p2 = p0, p3 = p0;
        __global const float *f = F + (size_t)Is[0] * nt;
        for (int t = 0; t < NsT[0]; ++t, f += nt) {
            const float c = CsT[t];
            p0 += c * ld(f, n, whole);                   p1 += c * ld(f + VEC, n - VEC, whole);
            p2 += c * ld(f + 2 * VEC, n - 2 * VEC, whole); p3 += c * ld(f + 3 * VEC, n - 3 * VEC, whole);
        }
        a0 += w * p0; a1 += w * p1; a2 += w * p2; a3 += w * p3;
    }
    STORE4(g, n, whole, AS_IS);
}

__kernel void s_scatter_cells(__global const float *F, __global float *G,
                              __global const float *CsT, __global const int *Is, __global const int *NsT,
                              __global const float *W,
                              const int nks, const int nkt, const int ns_in, const int ns_out,
                              const int nt, const int taps, const int z0, const int g0, const int ng)
{
    const int at = RUN * get_global_id(0), z = get_global_id(1), kj = get_global_id(2);
    if (at >= nt) return;
    const int kt = kj / ns_in, js = kj % ns_in, n = nt - at;
    const size_t row = ((size_t)(z0 + z) * nks + g0) * ns_in + js;
    __global const float *f = F + (size_t)kt * ns_out * nt + at;
    __global float *g = G + (((size_t)z * nkt + kt) * ns_in + js) * nt + at;
    if (n >= RUN)
        s_scatter_cells_run(f, g, CsT + row * taps, Is + row, NsT + row, W + g0 * nkt + kt, ng, nkt, ns_in, ns_out,
                            nt, taps, n, 1);
    else
        s_scatter_cells_run(f, g, CsT + row * taps, Is + row, NsT + row, W + g0 * nkt + kt, ng, nkt, ns_in, ns_out,
                            nt, taps, n, 0);
}

// Lenslets.  Each lenslet mu has a source patch of the array plane starting at
// (S0[mu], T0[mu]) of size (ps, pt) (padded), a mask over it, and a detector
// patch starting at (D0s[mu], D0t[mu]) of size (ds, dt) (padded).

// The t-axis filters' core: acc[j] (a column of VEC rows, j < cols) += the band row row0 + j
// (entries C, first column J, count N) applied along the rows of src (`rows` real rows of
// `width` floats).  The columns the band rows reach are loaded VEC at a time as rows and
// turned into columns in registers, so each entry multiplies a whole column as a scalar (no
// gathers); each output's terms arrive in tap order.
INLINE void band_rows_by_tiles(floatv *acc, __global const float *src, const int rows, const int width,
                               __global const float *C, __global const int *J, __global const int *N,
                               const int row0, const int cols, const int taps)
{
    int lo = width, hi = 0;                             // the columns the band rows reach
    for (int j = 0; j < cols; ++j)
        if (N[row0 + j] > 0) {
            lo = min(lo, J[row0 + j]);
            hi = max(hi, J[row0 + j] + N[row0 + j]);
        }
    for (int c0 = lo; c0 < hi; c0 += VEC) {
        floatv tile[VEC];
        const int left = width - c0;
        for (int l = 0; l < VEC; ++l)
            tile[l] = l < rows ? ld(src + (size_t)l * width + c0, left, left >= VEC) : (floatv)(0.0f);
        transpose_lanes(tile);                          // tile[i]: column c0 + i down the rows
        for (int j = 0; j < cols; ++j) {
            const int row = row0 + j, n = N[row], i = J[row] - c0;
            if (n == 0 || i >= VEC || i + n <= 0) continue;
            __global const float *c = C + (size_t)row * taps;
            for (int t = max(0, -i); t < min(n, VEC - i); ++t)
                acc[j] += c[t] * tile[i + t];
        }
    }
}

// t-axis transport of every slice for every t-cell (forward, step 1).  A work-item owns VEC
// rows js and VEC columns it of one slice, for every t-cell (band_rows_by_tiles, its outputs
// turned back into rows at the end):
// T[z][kt][js][it] = scale * sum_tap Ct[z][kt][it][tap] * X[z][js][Jt + tap]
__kernel void t_filter(__global const float *X, __global float *T,
                       __global const float *Ct, __global const int *Jt, __global const int *Nt,
                       const int nkt, const int ns, const int nt_in, const int nt_out,
                       const int taps, const float scale, const int z0)
{
    const int it0 = VEC * get_global_id(0), js0 = VEC * get_global_id(1), zs = get_global_id(2);
    if (it0 >= nt_out || js0 >= ns) return;
    const int rows = min(VEC, ns - js0), cols = min(VEC, nt_out - it0);
    __global const float *x = X + ((size_t)(z0 + zs) * ns + js0) * nt_in;
    for (int kt = 0; kt < nkt; ++kt) {
        const int zk = zs * nkt + kt, row0 = (z0 * nkt + zk) * nt_out + it0;
        floatv acc[VEC];                                // acc[j]: column it0 + j down the rows
        for (int j = 0; j < VEC; ++j)
            acc[j] = (floatv)(0.0f);
        band_rows_by_tiles(acc, x, rows, nt_in, Ct, Jt, Nt, row0, cols, taps);
        transpose_lanes(acc);                           // acc[l]: row js0 + l along the columns
        __global float *out = T + ((size_t)zk * ns + js0) * nt_out + it0;
        for (int l = 0; l < rows; ++l)
            st(out + (size_t)l * nt_out, (floatv)(scale) * acc[l], cols, cols == VEC);
    }
}

// Adjoint of t_filter summed over t-cells (accumulate: added to X).  A work-item owns VEC
// rows js and VEC columns jt of one slice (band_rows_by_tiles for each t-cell in turn, so each
// output's terms arrive by kt, then tap; turned back into rows at the end):
// X[z][js][jt] (+)= scale * sum_kt sum_tap CtT[z][kt][jt][tap] * V[z][kt][js][It + tap]
__kernel void t_filter_adjoint(__global const float *V, __global float *X,
                               __global const float *CtT, __global const int *It, __global const int *NtT,
                               const int nkt, const int ns, const int nt_in, const int nt_out,
                               const int taps, const float scale, const int z0, const int accumulate)
{
    const int jt0 = VEC * get_global_id(0), js0 = VEC * get_global_id(1), z = get_global_id(2);
    if (jt0 >= nt_in || js0 >= ns) return;
    const int rows = min(VEC, ns - js0), cols = min(VEC, nt_in - jt0);
    floatv acc[VEC];                                    // acc[j]: column jt0 + j down the rows
    for (int j = 0; j < VEC; ++j)
        acc[j] = (floatv)(0.0f);
    for (int kt = 0; kt < nkt; ++kt) {
        const int row0 = ((z0 + z) * nkt + kt) * nt_in + jt0;
        band_rows_by_tiles(acc, V + (((size_t)z * nkt + kt) * ns + js0) * nt_out, rows, nt_out, CtT, It, NtT,
                           row0, cols, taps);
    }
    transpose_lanes(acc);                               // acc[l]: row js0 + l along the columns
    __global float *x = X + ((size_t)(z0 + z) * ns + js0) * nt_in + jt0;
    for (int l = 0; l < rows; ++l) {
        __global float *xr = x + (size_t)l * nt_in;
        const floatv out = (floatv)(scale) * acc[l];
        st(xr, accumulate ? ld(xr, cols, cols == VEC) + out : out, cols, cols == VEC);
    }
}

// For the s-cells ks = g0 .. g0 + ng - 1 (F holds those cells only):
// Q[mu][ks][js][it] = sum_kt sum_tap Ct[mu][kt][it][tap] * M[mu][js][jt] * F[ks - g0][kt][S0+js][T0+jt],
// jt = Jt[mu][kt][it] + tap.  A work-item owns VEC rows js (its lanes) and TILE outputs it of
// one lenslet and s-cell, kept in private memory, and goes through the transposed band (rows
// over the patch's jt: CtT/It/NtT), so every entry is used once, for VEC rows at a time, and
// an unlit jt costs nothing (a t-cell lights a few detector pixels of the patch); each
// output's terms still arrive in the forward band's order (kt, then jt ascending).  MT: the
// mask transposed, (mu, pt, ps_pad), its rows padded with zeros to whole vectors; Q's rows
// are dt_pad long (whole vectors, zeros past dt).  TILE: 4 VEC-vectors of outputs per VEC
// floats, 64 on a CPU (a paper-size patch's row in one work-item, its columns loaded once),
// 16 on a GPU (64 registers).
#define TILE (4 * VEC)
__kernel void lenslet_t(__global const float *F, __global float *Q,
                        __global const float *CtT, __global const int *It, __global const int *NtT,
                        __global const float *MT, __global const int *S0, __global const int *T0,
                        const int nks, const int nkt, const int nas, const int nat, const int ps,
                        const int ps_pad, const int pt, const int dt, const int taps, const int g0, const int ng,
                        const int n_items)
{
    const int mk = get_global_id(0), js0 = VEC * get_global_id(1), i0 = TILE * get_global_id(2);
    if (mk >= n_items || js0 >= ps || i0 >= dt) return;
    const int mu = mk / ng, ks = g0 + mk % ng;
    const int lanes = min(VEC, ps - js0), open = min(lanes, nas - S0[mu] - js0);
    floatv acc[TILE];
    for (int o = 0; o < TILE; ++o)
        acc[o] = (floatv)(0.0f);
    __global const float *mt = MT + (size_t)mu * pt * ps_pad + js0;
    for (int kt = 0; kt < nkt; ++kt) {
        __global const float *f = F + (((size_t)((ks - g0) * nkt + kt)) * nas + S0[mu] + js0) * nat + T0[mu];
        floatv columns[VEC];                       // F down the patch's rows, VEC columns at a time
        int block = -1;                            // the columns held: jt / VEC
        for (int jt = 0; jt < pt; ++jt) {
            const int row = (mu * nkt + kt) * pt + jt, n = NtT[row], i = It[row] - i0;
            if (n == 0 || i >= TILE || i + n <= 0) continue;
            if (jt / VEC != block) {               // rows loaded as vectors, turned into columns,
                block = jt / VEC;                  // only where this tile's outputs need them
                const int j0 = block * VEC, left = nat - T0[mu] - j0;
                for (int l = 0; l < VEC; ++l)
                    columns[l] = l < open ? ld(f + (size_t)l * nat + j0, left, left >= VEC) : (floatv)(0.0f);
                transpose_lanes(columns);
            }
            const floatv mv = VCAT(vload, VEC)(0, mt + jt * ps_pad), fv = columns[jt % VEC];
            __global const float *c = CtT + (size_t)row * taps;
            for (int t = max(0, -i); t < min(n, TILE - i); ++t)
                acc[i + t] += c[t] * mv * fv;
        }
    }
    __global float *q = Q + (((size_t)mu * nks + ks) * ps + js0) * dt + i0;
    for (int o = 0; o < min(TILE, dt - i0); ++o) {
        float out[VEC];
        VCAT(vstore, VEC)(acc[o], 0, out);
        for (int l = 0; l < lanes; ++l)
            q[(size_t)l * dt + o] = out[l];
    }
}

// The detector image from Q: one work-item owns one detector row is, and the lenslets whose
// detector patch holds the row (R0/Rmu, ascending, the cover lists' order) add their rows
// into it, VEC columns at a time (Q's rows are padded with zeros to dt_pad, which adds zeros
// inside the row):
// y[is][it] = sum over lenslets mu covering (is, it) of
//             sum_ks sum_tap Cs[mu][ks][is-D0s][tap] * Q[mu][ks][Js + tap][it-D0t]
__kernel void lenslet_s(__global const float *Q, __global float *Y,
                        __global const float *Cs, __global const int *Js, __global const int *Ns,
                        __global const int *R0, __global const int *Rmu,
                        __global const int *D0s, __global const int *D0t,
                        const int nks, const int ps, const int ds, const int dt_pad,
                        const int ns, const int nt, const int taps)
{
    const int is = get_global_id(0);
    if (is >= ns) return;
    __global float *y = Y + (size_t)is * nt;
    for (int it = 0; it < nt; ++it)
        y[it] = 0.0f;
    for (int q = R0[is]; q < R0[is + 1]; ++q) {
        const int mu = Rmu[q], ls = is - D0s[mu];
        __global float *yt = y + D0t[mu];
        for (int lt = 0; lt < dt_pad; lt += VEC) {
            const int n = nt - D0t[mu] - lt, whole = n >= VEC;
            floatv acc = ld(yt + lt, n, whole);
            for (int ks = 0; ks < nks; ++ks) {
                const int row = (mu * nks + ks) * ds + ls, nr = Ns[row];
                __global const float *c = Cs + (size_t)row * taps;
                __global const float *qq = Q + (((size_t)mu * nks + ks) * ps + Js[row]) * dt_pad + lt;
                for (int t = 0; t < nr; ++t)
                    acc += c[t] * VCAT(vload, VEC)(0, qq + (size_t)t * dt_pad);
            }
            st(yt + lt, acc, n, whole);
        }
    }
}

// Adjoint of lenslet_s, its rows js the fastest index (padded with zeros to ps_pad), so that
// lenslet_t_adjoint reads VEC rows as one vector; a work-item reads the detector rows of one
// patch row js VEC columns it at a time:
// QaT[mu][ks][it][js] = sum_tap CsT[mu][ks][js][tap] * Y[D0s + Is + tap][D0t + it]
__kernel void lenslet_s_adjoint(__global const float *Y, __global float *QaT,
                                __global const float *CsT, __global const int *Is, __global const int *NsT,
                                __global const int *D0s, __global const int *D0t,
                                const int nks, const int ps, const int ps_pad, const int dt,
                                const int ns, const int nt, const int taps)
{
    const int js = get_global_id(0), mk = get_global_id(1);
    if (js >= ps_pad) return;
    __global float *q = QaT + (size_t)mk * dt * ps_pad + js;
    if (js >= ps) {
        for (int it = 0; it < dt; ++it)
            q[(size_t)it * ps_pad] = 0.0f;
        return;
    }
    const int mu = mk / nks, row = mk * ps + js;
    const int n = min(NsT[row], ns - D0s[mu] - Is[row]);           // taps inside the detector
    __global const float *c = CsT + (size_t)row * taps;
    __global const float *y = Y + (size_t)(D0s[mu] + Is[row]) * nt + D0t[mu];
    for (int it = 0; it < dt; it += VEC) {
        const int left = nt - D0t[mu] - it, whole = left >= VEC;      // columns inside the detector
        floatv acc = (floatv)(0.0f);
        for (int t = 0; t < n; ++t)
            acc += c[t] * ld(y + (size_t)t * nt + it, left, whole);
        float out[VEC];
        VCAT(vstore, VEC)(acc, 0, out);
        for (int l = 0; l < min(VEC, dt - it); ++l)
            q[(size_t)(it + l) * ps_pad] = out[l];
    }
}

// Adjoint of lenslet_t for the s-cells ks = g0 .. g0 + ng - 1 (Fa holds those cells only).
// One work-item owns one column at of the array plane and one t-cell kt, for every s-cell of
// the group: the lenslets whose patch holds the column (Cmu[C0[at]] .. Cmu[C0[at + 1] - 1],
// ascending, the cover lists' order) add their terms into it, VEC patch rows ls at a time
// (the lanes), which share the column's band row and mask, looked up once for all s-cells;
// MT: the mask transposed, (mu, pt, ps_pad); QaT: lenslet_s_adjoint's (mu, ks, dt, ps_pad):
// Fa[ks - g0][kt][as][at] = sum over lenslets mu whose source patch covers (as, at) of
// M[mu][ls][lt] * sum_tap CtT[mu][kt][lt][tap] * QaT[mu][ks][It + tap][ls]
__kernel void lenslet_t_adjoint(__global const float *QaT, __global float *Fa,
                                __global const float *CtT, __global const int *It, __global const int *NtT,
                                __global const float *MT, __global const int *C0, __global const int *Cmu,
                                __global const int *S0, __global const int *T0,
                                const int nks, const int nkt, const int nas, const int nat, const int ps,
                                const int ps_pad, const int pt, const int dt, const int taps, const int g0,
                                const int ng)
{
    const int at = get_global_id(0), kt = get_global_id(1);
    if (at >= nat) return;
    const size_t cell = (size_t)nkt * nas * nat;                  // Fa's stride between s-cells
    __global float *fa = Fa + (size_t)kt * nas * nat + at;        // zero-filled by the host
    for (int q = C0[at]; q < C0[at + 1]; ++q) {
        const int mu = Cmu[q], lt = at - T0[mu];
        const int row = (mu * nkt + kt) * pt + lt, n = NtT[row];
        if (n == 0) continue;
        __global const float *c = CtT + (size_t)row * taps;
        __global const float *mt = MT + ((size_t)mu * pt + lt) * ps_pad;
        for (int v = 0; v < ps; v += VEC) {
            const floatv mv = VCAT(vload, VEC)(0, mt + v);
            const int lanes = min(VEC, ps - v);
            for (int g = 0; g < ng; ++g) {
                __global const float *qa = QaT + ((size_t)(mu * nks + g0 + g) * dt + It[row]) * ps_pad + v;
                floatv part = (floatv)(0.0f);
                for (int t = 0; t < n; ++t)
                    part += c[t] * VCAT(vload, VEC)(0, qa + (size_t)t * ps_pad);
                float p[VEC];
                VCAT(vstore, VEC)(mv * part, 0, p);
                __global float *col = fa + g * cell + (size_t)(S0[mu] + v) * nat;
                for (int l = 0; l < lanes; ++l)
                    col[(size_t)l * nat] += p[l];
            }
        }
    }
}

// The light field's transport from the occluders' plane to the microlens-array plane, one
// axis at a time, each angular cell c = ks * nkt + kt through its own band (Band layout:
// rows of cell b start at J[b][i], N[b][i] taps).  Along the rows (t; band of kt), the
// plane's transmission M (rows, t) applied to the input (mask_in) or to the output (mask_out):
// out[c][r][i] = sum_tap C[kt][i][tap] * M[r][J + tap] * in[c][r][J[kt][i] + tap]
__kernel void plane_t(__global const float *in, __global float *out, __global const float *C,
                      __global const int *J, __global const int *N, __global const float *M,
                      const int nkt, const int rows, const int n_in, const int n_out, const int taps,
                      const int mask_in, const int mask_out)
{
    const int i = get_global_id(0), r = get_global_id(1), c = get_global_id(2);
    if (i >= n_out) return;
    const int band = (c % nkt) * n_out + i, j0 = J[band], n = N[band];
    __global const float *x = in + ((size_t)c * rows + r) * n_in + j0;
    __global const float *m = M + (size_t)r * n_in + j0;
    __global const float *w = C + (size_t)band * taps;
    float acc = 0.0f;
    for (int t = 0; t < n; ++t)
        acc += w[t] * (mask_in ? m[t] * x[t] : x[t]);
    out[((size_t)c * rows + r) * n_out + i] = mask_out ? M[(size_t)r * n_out + i] * acc : acc;
}

// Along the columns (s; band of ks), times `scale`:
// out[c][i][x] = scale * sum_tap C[ks][i][tap] * in[c][J[ks][i] + tap][x]
__kernel void plane_s(__global const float *in, __global float *out, __global const float *C,
                      __global const int *J, __global const int *N, const int nkt, const int cols,
                      const int n_in, const int n_out, const int taps, const float scale)
{
    const int x = get_global_id(0), i = get_global_id(1), c = get_global_id(2);
    if (x >= cols) return;
    const int band = (c / nkt) * n_out + i, n = N[band];
    __global const float *src = in + ((size_t)c * n_in + J[band]) * cols + x;
    __global const float *w = C + (size_t)band * taps;
    float acc = 0.0f;
    for (int t = 0; t < n; ++t)
        acc += w[t] * src[(size_t)t * cols];
    out[((size_t)c * n_out + i) * cols + x] = scale * acc;
}
