/* Node poses of a discretized rod from its strains: g_{j+1} = g_j exp(Omega_j), g_0 = (R0, 0).
 *
 * Segment j (length h) has strains x0 (node j), xm (midpoint) and x1 (node j+1), twists
 * (v, u). Omega_j is the fourth-order Magnus step of tdcr_torch.robot.lie.magnus4_simpson,
 *     Omega = h/6 (x0 + 4 xm + x1) + h^2/12 [x0, x1],  [x0, x1] = (u0 x v1 - u1 x v0, u0 x u1),
 * and exp the exact SE(3) exponential (R = I + A phi^ + B phi^2, t = rho + B phi x rho +
 * C phi x (phi x rho) with A = sin(th)/th, B = (1 - cos th)/th^2, C = (th - sin th)/th^3).
 * A, B, C come from their Taylor series (8 terms: below 1e-19 relative for th^2 < 1/4, where
 * a segment's bending angle almost always lies) and from sin/cos for the rare larger angles.
 *
 * The composition is sequential along the rod but independent across the batch: the loop runs
 * over the segments outside and over a block of BLK configurations inside (vectorized by the
 * compiler), OpenMP threads split the batch.
 *
 * Compiled at run time by tdcr_torch/robot/native.py with -DREAL=double|float; called through
 * ctypes.
 *
 * Layouts (element strides; the batch index always has stride 1):
 *   nodes (6, K+1, B) strains at the nodes: component stride ncs, node stride njs
 *   mids  (6, K, B)   strains at the segment midpoints: mcs, mjs
 *   h     (B)         segment length, batch stride hs (0: one for all)
 *   R0    (B, 3, 3)   base rotation, batch stride r0s (0: one for all)
 *   Rs    (B, K+1, 3, 3) out: node rotations;  ps (B, K+1, 3) out: node positions
 */
#include <math.h>
#include <stdint.h>

#ifndef REAL
#define REAL double
#endif
#define BLK 32

/* Taylor coefficients (-1)^k / (2k+1)!, (2k+2)!, (2k+3)!, k = 0..7 */
static const double CA[8] = {1.0, -1.0 / 6, 1.0 / 120, -1.0 / 5040, 1.0 / 362880, -1.0 / 39916800,
                             1.0 / 6227020800.0, -1.0 / 1307674368000.0};
static const double CB[8] = {1.0 / 2, -1.0 / 24, 1.0 / 720, -1.0 / 40320, 1.0 / 3628800, -1.0 / 479001600,
                             1.0 / 87178291200.0, -1.0 / 20922789888000.0};
static const double CC[8] = {1.0 / 6, -1.0 / 120, 1.0 / 5040, -1.0 / 362880, 1.0 / 39916800,
                             -1.0 / 6227020800.0, 1.0 / 1307674368000.0, -1.0 / 355687428096000.0};

static void chain_range(int64_t lo, int64_t hi, int64_t B, int64_t K, const REAL *nodes, int64_t ncs,
                        int64_t njs, const REAL *mids, int64_t mcs, int64_t mjs, const REAL *h, int64_t hs,
                        const REAL *R0, int64_t r0s, REAL *Rs, REAL *ps)
{
    const int64_t S = K + 1;
    REAL R[9][BLK], p[3][BLK], rho[3][BLK], phi[3][BLK], cA[BLK], cB[BLK], cC[BLK];
    for (int64_t b0 = lo; b0 < hi; b0 += BLK) {
        const int n = (int)(hi - b0 < BLK ? hi - b0 : BLK);
        for (int b = 0; b < n; ++b) {
            const REAL *r0 = R0 + (b0 + b) * r0s;
            REAL *Ro = Rs + (b0 + b) * S * 9, *po = ps + (b0 + b) * S * 3;
            for (int c = 0; c < 9; ++c) R[c][b] = Ro[c] = r0[c];
            for (int c = 0; c < 3; ++c) p[c][b] = po[c] = 0;
        }
        for (int64_t j = 0; j < K; ++j) {
            const REAL *a = nodes + j * njs + b0, *e = nodes + (j + 1) * njs + b0, *m = mids + j * mjs + b0;
            int big = 0;
#pragma omp simd reduction(+ : big)
            for (int b = 0; b < n; ++b) { /* Magnus step and the exponential's coefficients */
                const REAL hb = h[(b0 + b) * hs], w = hb / 6, c = hb * hb / 12;
                REAL av[3], au[3], ev[3], eu[3];
#pragma GCC unroll 3
                for (int i = 0; i < 3; ++i) {
                    av[i] = a[i * ncs + b]; au[i] = a[(3 + i) * ncs + b];
                    ev[i] = e[i * ncs + b]; eu[i] = e[(3 + i) * ncs + b];
                }
                const REAL bv[3] = {au[1] * ev[2] - au[2] * ev[1] - (eu[1] * av[2] - eu[2] * av[1]),
                                    au[2] * ev[0] - au[0] * ev[2] - (eu[2] * av[0] - eu[0] * av[2]),
                                    au[0] * ev[1] - au[1] * ev[0] - (eu[0] * av[1] - eu[1] * av[0])};
                const REAL bu[3] = {au[1] * eu[2] - au[2] * eu[1], au[2] * eu[0] - au[0] * eu[2],
                                    au[0] * eu[1] - au[1] * eu[0]};
#pragma GCC unroll 3
                for (int i = 0; i < 3; ++i) {
                    rho[i][b] = (av[i] + 4 * m[i * mcs + b] + ev[i]) * w + c * bv[i];
                    phi[i][b] = (au[i] + 4 * m[(3 + i) * mcs + b] + eu[i]) * w + c * bu[i];
                }
                const REAL t2 = phi[0][b] * phi[0][b] + phi[1][b] * phi[1][b] + phi[2][b] * phi[2][b];
                REAL sa = (REAL)CA[7], sb = (REAL)CB[7], sc = (REAL)CC[7];
#pragma GCC unroll 7
                for (int k = 6; k >= 0; --k) {
                    sa = sa * t2 + (REAL)CA[k]; sb = sb * t2 + (REAL)CB[k]; sc = sc * t2 + (REAL)CC[k];
                }
                cA[b] = sa; cB[b] = sb; cC[b] = sc;
                big += t2 >= (REAL)0.25;
            }
            if (big) {
                for (int b = 0; b < n; ++b) {
                    const REAL t2 = phi[0][b] * phi[0][b] + phi[1][b] * phi[1][b] + phi[2][b] * phi[2][b];
                    if (t2 >= (REAL)0.25) {
                        const REAL t = sqrt(t2), s = sin(t), co = cos(t);
                        cA[b] = s / t; cB[b] = (1 - co) / t2; cC[b] = (t - s) / (t2 * t);
                    }
                }
            }
#pragma omp simd
            for (int b = 0; b < n; ++b) { /* g <- g exp(Omega) */
                const REAL px = phi[0][b], py = phi[1][b], pz = phi[2][b], A = cA[b], Bc = cB[b], C = cC[b];
                const REAL T[9] = {1 - Bc * (py * py + pz * pz), Bc * px * py - A * pz, Bc * px * pz + A * py,
                                   Bc * px * py + A * pz, 1 - Bc * (px * px + pz * pz), Bc * py * pz - A * px,
                                   Bc * px * pz - A * py, Bc * py * pz + A * px, 1 - Bc * (px * px + py * py)};
                const REAL r0 = rho[0][b], r1 = rho[1][b], r2 = rho[2][b];
                const REAL c0 = py * r2 - pz * r1, c1 = pz * r0 - px * r2, c2 = px * r1 - py * r0;
                const REAL d0 = py * c2 - pz * c1, d1 = pz * c0 - px * c2, d2 = px * c1 - py * c0;
                const REAL t[3] = {r0 + Bc * c0 + C * d0, r1 + Bc * c1 + C * d1, r2 + Bc * c2 + C * d2};
                REAL Rn[9];
#pragma GCC unroll 3
                for (int i = 0; i < 3; ++i) {
                    const REAL q0 = R[3 * i][b], q1 = R[3 * i + 1][b], q2 = R[3 * i + 2][b];
                    p[i][b] += q0 * t[0] + q1 * t[1] + q2 * t[2]; /* p_{j+1} = p_j + R_j t_j */
#pragma GCC unroll 3
                    for (int k = 0; k < 3; ++k) Rn[3 * i + k] = q0 * T[k] + q1 * T[3 + k] + q2 * T[6 + k];
                }
#pragma GCC unroll 9
                for (int c = 0; c < 9; ++c) R[c][b] = Rn[c];
            }
            for (int b = 0; b < n; ++b) {
                REAL *Ro = Rs + ((b0 + b) * S + j + 1) * 9, *po = ps + ((b0 + b) * S + j + 1) * 3;
                for (int c = 0; c < 9; ++c) Ro[c] = R[c][b];
                for (int c = 0; c < 3; ++c) po[c] = p[c][b];
            }
        }
    }
}

void tdcr_pose_chain(int64_t B, int64_t K, const REAL *nodes, int64_t ncs, int64_t njs, const REAL *mids,
                     int64_t mcs, int64_t mjs, const REAL *h, int64_t hs, const REAL *R0, int64_t r0s,
                     REAL *Rs, REAL *ps, int nthreads)
{
    const int64_t blocks = (B + BLK - 1) / BLK;
    if (nthreads > blocks) nthreads = (int)blocks;
    if (nthreads < 1) nthreads = 1;
    const int64_t per = (blocks + nthreads - 1) / nthreads * BLK;
#pragma omp parallel for num_threads(nthreads) schedule(static, 1)
    for (int w = 0; w < nthreads; ++w) {
        const int64_t lo = w * per < B ? w * per : B, hi = lo + per < B ? lo + per : B;
        chain_range(lo, hi, B, K, nodes, ncs, njs, mids, mcs, mjs, h, hs, R0, r0s, Rs, ps);
    }
}
