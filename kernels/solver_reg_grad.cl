/* ∇R(x)_i = β Σ_{l∈N26(i)} ψ'(x_i − x_l) on a C-ordered (nx, ny, nz) volume.
   Needs solver_potentials.cl. */
__kernel void ft_reg_grad(__global float *g, __global const float *x, const int nx, const int ny,
                          const int nz, const int kind, const float delta, const float beta) {
    int i = get_global_id(0);
    if (i >= nx * ny * nz) return;
    int iz = i % nz, iy = (i / nz) % ny, ix = i / (nz * ny);
    float xc = x[i], acc = 0.0f;
    for (int a = -1; a <= 1; a++) {
        int jx = ix + a; if (jx < 0 || jx >= nx) continue;
        for (int b = -1; b <= 1; b++) {
            int jy = iy + b; if (jy < 0 || jy >= ny) continue;
            for (int c = -1; c <= 1; c++) {
                int jz = iz + c; if (jz < 0 || jz >= nz) continue;
                if (a == 0 && b == 0 && c == 0) continue;
                acc += dpsi(xc - x[(jx * ny + jy) * nz + jz], kind, delta);
            }
        }
    }
    g[i] = beta * acc;
}
