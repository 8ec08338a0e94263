/* Partial sums of R(x)/β = Σ_{pairs} ψ(x_j − x_l).  Needs solver_potentials.cl and
   solver_partial_sum.cl. */

/* Σ over the 13 neighbours o > 0 (lexicographic) of voxel i: each pair once. */
inline REAL reg_pairs(int i, __global const float *x, int nx, int ny, int nz, int kind, REAL delta) {
    int iz = i % nz, iy = (i / nz) % ny, ix = i / (nz * ny);
    REAL xc = x[i], acc = 0;
    for (int a = 0; a <= 1; a++) {
        int jx = ix + a; if (jx >= nx) continue;
        for (int b = -1; b <= 1; b++) {
            if (a == 0 && b < 0) continue;
            int jy = iy + b; if (jy < 0 || jy >= ny) continue;
            for (int c = -1; c <= 1; c++) {
                if (a == 0 && b == 0 && c <= 0) continue;
                int jz = iz + c; if (jz < 0 || jz >= nz) continue;
                acc += psi(xc - (REAL)x[(jx * ny + jy) * nz + jz], kind, delta);
            }
        }
    }
    return acc;
}

PARTIAL_SUM(ft_reg_value, __global const float *x COMMA const int nx COMMA const int ny COMMA const int nz
            COMMA const int kind COMMA const REAL delta, reg_pairs(i, x, nx, ny, nz, kind, delta))
