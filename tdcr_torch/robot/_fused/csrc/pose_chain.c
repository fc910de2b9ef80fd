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
#include <stddef.h>
#include <stdlib.h>

#ifndef REAL
#define REAL double
#endif
#define BLK 8
#define NPL 21 /* chain_backward_block: lane-copied fields per node */

/* Taylor coefficients (-1)^k / (2k+1)!, (2k+2)!, (2k+3)!, k = 0..7 */
static const double CA[8] = {1.0, -1.0 / 6, 1.0 / 120, -1.0 / 5040, 1.0 / 362880, -1.0 / 39916800,
                             1.0 / 6227020800.0, -1.0 / 1307674368000.0};
static const double CB[8] = {1.0 / 2, -1.0 / 24, 1.0 / 720, -1.0 / 40320, 1.0 / 3628800, -1.0 / 479001600,
                             1.0 / 87178291200.0, -1.0 / 20922789888000.0};
static const double CC[8] = {1.0 / 6, -1.0 / 120, 1.0 / 5040, -1.0 / 362880, 1.0 / 39916800,
                             -1.0 / 6227020800.0, 1.0 / 1307674368000.0, -1.0 / 355687428096000.0};

/* The SE(3) exponential of the twist (rho, phi) from its coefficients A, B, C (of th^2 = |phi|^2):
 * the rotation T = I + A phi^ + B phi^2 (row-major) and the translation t = rho + B phi x rho +
 * C phi x (phi x rho). The forward's step and the backward's recomputed segment transform. */
static inline void se3_exp(REAL px, REAL py, REAL pz, REAL r0, REAL r1, REAL r2, REAL A, REAL Bc, REAL C,
                           REAL *restrict T, REAL *restrict t)
{
    T[0] = 1 - Bc * (py * py + pz * pz); T[1] = Bc * px * py - A * pz; T[2] = Bc * px * pz + A * py;
    T[3] = Bc * px * py + A * pz; T[4] = 1 - Bc * (px * px + pz * pz); T[5] = Bc * py * pz - A * px;
    T[6] = Bc * px * pz - A * py; T[7] = Bc * py * pz + A * px; T[8] = 1 - Bc * (px * px + py * py);
    const REAL c0 = py * r2 - pz * r1, c1 = pz * r0 - px * r2, c2 = px * r1 - py * r0;
    const REAL d0 = py * c2 - pz * c1, d1 = pz * c0 - px * c2, d2 = px * c1 - py * c0;
    t[0] = r0 + Bc * c0 + C * d0; t[1] = r1 + Bc * c1 + C * d1; t[2] = r2 + Bc * c2 + C * d2;
}

/* Configurations lo..hi-1 of the chain, from g_0 = (R0, p0) (p0 NULL: the origin; batch strides
 * r0s, p0s), writing node j of configuration b at Rs + (b S + j) 9 and ps + (b S + j) 3: S >= K + 1
 * is the outputs' node stride (a segment of a longer rod, tdcr_fk_forward). */
static void chain_range(int64_t lo, int64_t hi, int64_t B, int64_t K, const REAL *nodes, int64_t ncs,
                        int64_t njs, const REAL *mids, int64_t mcs, int64_t mjs, const REAL *h, int64_t hs,
                        const REAL *R0, int64_t r0s, const REAL *p0, int64_t p0s, int64_t S, REAL *Rs, REAL *ps)
{
    REAL R[9][BLK], p[3][BLK], rho[3][BLK], phi[3][BLK], cA[BLK], cB[BLK], cC[BLK];
    for (int64_t b0 = lo; b0 < hi; b0 += BLK) {
        const int n = (int)(hi - b0 < BLK ? hi - b0 : BLK);
        for (int b = 0; b < n; ++b) {
            const REAL *r0 = R0 + (b0 + b) * r0s;
            REAL *Ro = Rs + (b0 + b) * S * 9, *po = ps + (b0 + b) * S * 3;
            for (int c = 0; c < 9; ++c) R[c][b] = Ro[c] = r0[c];
            for (int c = 0; c < 3; ++c) p[c][b] = po[c] = p0 ? p0[(b0 + b) * p0s + c] : 0;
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
                REAL T[9], t[3];
                se3_exp(phi[0][b], phi[1][b], phi[2][b], rho[0][b], rho[1][b], rho[2][b], cA[b], cB[b], cC[b], T, t);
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
    const int64_t blocks = (B + BLK - 1) / BLK, per = 4; /* chunks of 4 blocks, taken as threads free up */
    if (nthreads < 1) nthreads = 1;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 1)
    for (int64_t w = 0; w < (blocks + per - 1) / per; ++w) {
        const int64_t lo = w * per * BLK, hi = lo + per * BLK < B ? lo + per * BLK : B;
        chain_range(lo, hi, B, K, nodes, ncs, njs, mids, mcs, mjs, h, hs, R0, r0s, NULL, 0, K + 1, Rs, ps);
    }
}

/* Backward pass of tdcr_pose_chain: from the cotangents gR (B, K+1, 3, 3) and gp (B, K+1, 3) of
 * the node poses (either may be NULL: zero) to those of the strains at the nodes (g_nodes (6, K+1, B), contiguous), at the
 * midpoints (g_mids (6, K, B)), of h (gh (B), per configuration) and of R0 (gR0 (B, 3, 3)).
 *
 * Reverse sweep of the composition R_{j+1} = R_j A_j, p_{j+1} = p_j + R_j b_j from the tip:
 *     gA_j = R_j^T GR,  gb_j = R_j^T Gp;   GR <- gR_j + GR A_j^T + Gp b_j^T,  Gp <- gp_j + Gp
 * (A_j = R_j^T R_{j+1}, b_j = R_j^T (p_{j+1} - p_j): the segment transforms exp(Omega_j), recomputed
 * from the strains as the forward computed them; ps, the positions, are not needed), and
 * per segment the vector-Jacobian products of the SE(3) exponential and of the Magnus step in
 * closed form (tdcr_torch.robot._fused.ops.segment_vjp is the same in torch; tests check both against
 * finite differences):
 *     R = I + A phi^ + B phi^2, t = rho + B phi x rho + C phi x (phi x rho), A, B, C of th^2 = |phi|^2;
 *     rho = h/6 (v0 + 4 vm + v1) + h^2/12 (u0 x v1 - u1 x v0), phi = h/6 (u0 + 4 um + u1) + h^2/12 u0 x u1.
 * Strains are read with the forward's strides (ncs, njs; mcs, mjs); a block of BLK
 * configurations per iteration of the parallel loop, swept together segment by segment. */
static inline void cross3(const REAL *a, const REAL *b, REAL *o)
{
    o[0] = a[1] * b[2] - a[2] * b[1];
    o[1] = a[2] * b[0] - a[0] * b[2];
    o[2] = a[0] * b[1] - a[1] * b[0];
}

static inline REAL dot3(const REAL *a, const REAL *b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

/* Configurations b0 .. b0+nl-1 (nl <= BLK) of the backward sweep. Rs (node stride So) are the
 * forward's; gR, gp (node stride gS; NULL: zero) the cotangents of the node poses; g_nodes
 * (6, K+1, gB) and g_mids (6, K, gB) are written at batch index b, gh (b), gR0 (b, 9) and, when
 * not NULL, gp0 (b, 3): the cotangent of a chain's starting position (the sum of the positions').
 * cR (b, 9), cp (b, 3) (NULL: zero) are added to the last node's cotangents (a later segment's
 * starting frame's, tdcr_fk_backward); skip0: node 0's own cotangents are not this chain's (they
 * belong to the previous segment's last node). work: S NPL BLK elements (NULL: allocated here). */
static void chain_backward_block(int64_t b0, int64_t nl, int64_t K, const REAL *nodes, int64_t ncs, int64_t njs,
                                 const REAL *mids, int64_t mcs, int64_t mjs, const REAL *h, int64_t hs,
                                 const REAL *Rs, int64_t So, const REAL *gR, const REAL *gp,
                                 int64_t gS, const REAL *cR, const REAL *cp, int skip0, REAL *g_nodes, int64_t gB,
                                 REAL *g_mids, REAL *gh, REAL *gR0, REAL *gp0, REAL *work)
{
    /* up to BLK configurations side by side in the vector lanes (structure of arrays: the lane
     * index last); per segment, from the tip, two vectorized passes: the twist and the
     * exponential's coefficients (their series; the rare large angles then by sin/cos per lane),
     * then the composition's and the segment's vector-Jacobian products */
    const int64_t S = K + 1;
    /* the block's node rotations and the node poses' cotangents copied lane-contiguous,
     * PL[j][c][l] (c < 9: R, then gR (9), gp (3), zero where absent): the lane loops read no
     * strided data. The segment transforms A_j, b_j are the exponential's (T, t), recomputed from
     * the twist as the forward computed them (R_j^T R_{j+1} equals T to rounding), so the positions
     * are not read at all. */
    REAL *PL = work ? work : malloc((size_t)S * NPL * BLK * sizeof(REAL));
    if (!PL) return; /* the caller's outputs stay unwritten; fk.c checks its own allocations first */
    int64_t rb[BLK]; /* the lanes' configurations (a partial block repeats its first) */
    for (int64_t l = 0; l < BLK; ++l) rb[l] = b0 + (l < nl ? l : 0);
    for (int64_t jj = 0; jj < S; ++jj) { /* node by node: each field's BLK lanes are one cache line */
        REAL *o = PL + jj * NPL * BLK;
        const int own = !(skip0 && jj == 0);
        for (int c = 0; c < 9; ++c)
            for (int64_t l = 0; l < BLK; ++l) o[c * BLK + l] = Rs[(rb[l] * So + jj) * 9 + c];
        for (int c = 0; c < 9; ++c)
            for (int64_t l = 0; l < BLK; ++l) o[(9 + c) * BLK + l] = gR && own ? gR[(rb[l] * gS + jj) * 9 + c] : 0;
        for (int c = 0; c < 3; ++c)
            for (int64_t l = 0; l < BLK; ++l) o[(18 + c) * BLK + l] = gp && own ? gp[(rb[l] * gS + jj) * 3 + c] : 0;
    }
    for (int64_t l = 0; l < BLK; ++l) {
        if (cR)
            for (int c = 0; c < 9; ++c) PL[(K * NPL + 9 + c) * BLK + l] += cR[rb[l] * 9 + c];
        if (cp)
            for (int c = 0; c < 3; ++c) PL[(K * NPL + 18 + c) * BLK + l] += cp[rb[l] * 3 + c];
    }
    REAL Gs[9][BLK], gs[3][BLK], carry[6][BLK], ghs[BLK];
    REAL PH[3][BLK], RH[3][BLK], HB[BLK], cA[BLK], cB[BLK], cC[BLK], dA[BLK], dB[BLK], dC[BLK];
    for (int64_t l = 0; l < nl; ++l) {
        const int64_t b = b0 + l;
        (void)b;
        for (int q = 0; q < 9; ++q) Gs[q][l] = PL[(K * NPL + 9 + q) * BLK + l];
        for (int q = 0; q < 3; ++q) gs[q][l] = PL[(K * NPL + 18 + q) * BLK + l];
        for (int q = 0; q < 6; ++q) carry[q][l] = 0;
        ghs[l] = 0;
    }
    for (int64_t j = K - 1; j >= 0; --j) {
        int big = 0;
        for (int64_t l = 0; l < nl; ++l) HB[l] = h[(b0 + l) * hs]; /* a strided load would keep the pass scalar */
#pragma GCC ivdep
        for (int64_t l = 0; l < nl; ++l) {
            const int64_t b = b0 + l;
            const REAL hb = HB[l], w = hb / 6, c = hb * hb / 12;
            REAL v0[3], u0[3], v1[3], u1[3], vm[3], um[3];
#pragma GCC unroll 3
            for (int i = 0; i < 3; ++i) {
                v0[i] = nodes[i * ncs + j * njs + b]; u0[i] = nodes[(3 + i) * ncs + j * njs + b];
                v1[i] = nodes[i * ncs + (j + 1) * njs + b]; u1[i] = nodes[(3 + i) * ncs + (j + 1) * njs + b];
                vm[i] = mids[i * mcs + j * mjs + b]; um[i] = mids[(3 + i) * mcs + j * mjs + b];
            }
            REAL c1[3], c2[3], bu[3];
            cross3(u0, v1, c1); cross3(u1, v0, c2); cross3(u0, u1, bu);
#pragma GCC unroll 3
            for (int i = 0; i < 3; ++i) {
                RH[i][l] = (v0[i] + 4 * vm[i] + v1[i]) * w + c * (c1[i] - c2[i]);
                PH[i][l] = (u0[i] + 4 * um[i] + u1[i]) * w + c * bu[i];
            }
            const REAL t2 = PH[0][l] * PH[0][l] + PH[1][l] * PH[1][l] + PH[2][l] * PH[2][l];
            REAL sa = (REAL)CA[7], sb = (REAL)CB[7], sc = (REAL)CC[7];
#pragma GCC unroll 7
            for (int k = 6; k >= 0; --k) {
                sa = sa * t2 + (REAL)CA[k]; sb = sb * t2 + (REAL)CB[k]; sc = sc * t2 + (REAL)CC[k];
            }
            REAL da = 7 * (REAL)CA[7], db = 7 * (REAL)CB[7], dc = 7 * (REAL)CC[7];
#pragma GCC unroll 6
            for (int k = 6; k >= 1; --k) {
                da = da * t2 + k * (REAL)CA[k]; db = db * t2 + k * (REAL)CB[k]; dc = dc * t2 + k * (REAL)CC[k];
            }
            cA[l] = sa; cB[l] = sb; cC[l] = sc; dA[l] = da; dB[l] = db; dC[l] = dc;
            big += t2 >= (REAL)0.25;
        }
        if (big)
            for (int64_t l = 0; l < nl; ++l) {
                const REAL t2 = PH[0][l] * PH[0][l] + PH[1][l] * PH[1][l] + PH[2][l] * PH[2][l];
                if (t2 >= (REAL)0.25) {
                    const REAL t = sqrt(t2), sn = sin(t), co = cos(t);
                    cA[l] = sn / t; cB[l] = (1 - co) / t2; cC[l] = (t - sn) / (t2 * t);
                    dA[l] = (cC[l] - cB[l]) / 2; dB[l] = (cA[l] - 2 * cB[l]) / (2 * t2);
                    dC[l] = (cB[l] - 3 * cC[l]) / (2 * t2);
                }
            }
#pragma GCC ivdep /* the auto-vectorizer: omp simd made the lane-private arrays scatter stores */
        for (int64_t l = 0; l < nl; ++l) {
            const int64_t b = b0 + l;
            const REAL *Pj = PL + j * NPL * BLK + l; /* component c at [c * BLK] */
            const REAL hb = HB[l], w = hb / 6, c = hb * hb / 12;
            REAL Ab[9], bb[3], G[9], g[3], R[9], gRb[9], gpb[3];
            for (int q = 0; q < 9; ++q) {
                G[q] = Gs[q][l]; R[q] = Pj[q * BLK]; gRb[q] = Pj[(9 + q) * BLK];
            }
            for (int q = 0; q < 3; ++q) {
                g[q] = gs[q][l]; gpb[q] = Pj[(18 + q) * BLK];
            }
            REAL A[9], bt[3]; /* the segment transform exp(Omega), as chain_range computes it */
            se3_exp(PH[0][l], PH[1][l], PH[2][l], RH[0][l], RH[1][l], RH[2][l], cA[l], cB[l], cC[l], A, bt);
            for (int i = 0; i < 3; ++i) {
                bb[i] = R[i] * g[0] + R[3 + i] * g[1] + R[6 + i] * g[2]; /* gb = R^T Gp */
                for (int k = 0; k < 3; ++k)
                    Ab[3 * i + k] = R[i] * G[k] + R[3 + i] * G[3 + k] + R[6 + i] * G[6 + k]; /* gA = R^T GR */
            }
            for (int i = 0; i < 3; ++i)
                for (int k = 0; k < 3; ++k)
                    Gs[3 * i + k][l] = gRb[3 * i + k] + G[3 * i] * A[3 * k] +
                                       G[3 * i + 1] * A[3 * k + 1] + G[3 * i + 2] * A[3 * k + 2] + g[i] * bt[k];
            for (int q = 0; q < 3; ++q) gs[q][l] = g[q] + gpb[q];
            /* the segment's twist */
            REAL v0[3], u0[3], v1[3], u1[3], vm[3], um[3];
            for (int i = 0; i < 3; ++i) {
                v0[i] = nodes[i * ncs + j * njs + b]; u0[i] = nodes[(3 + i) * ncs + j * njs + b];
                v1[i] = nodes[i * ncs + (j + 1) * njs + b]; u1[i] = nodes[(3 + i) * ncs + (j + 1) * njs + b];
                vm[i] = mids[i * mcs + j * mjs + b]; um[i] = mids[(3 + i) * mcs + j * mjs + b];
            }
            REAL c1[3], c2[3], bu[3], bv[3], sv[3], su[3], rho[3], phi[3];
            cross3(u0, v1, c1); cross3(u1, v0, c2); cross3(u0, u1, bu);
            for (int i = 0; i < 3; ++i) {
                bv[i] = c1[i] - c2[i];
                sv[i] = v0[i] + 4 * vm[i] + v1[i]; su[i] = u0[i] + 4 * um[i] + u1[i];
                rho[i] = RH[i][l]; phi[i] = PH[i][l];
            }
            const REAL t2 = dot3(phi, phi);
            const REAL ca = cA[l], cb = cB[l], cc = cC[l], da = dA[l], db = dB[l], dc = dC[l];
            /* rotation part: A phi.s + B (phi^T Ab phi - th^2 tr Ab), s = vee(Ab - Ab^T) */
            const REAL sx[3] = {Ab[7] - Ab[5], Ab[2] - Ab[6], Ab[3] - Ab[1]};
            const REAL tr = Ab[0] + Ab[4] + Ab[8];
            REAL Gp[3], GTp[3];
            for (int i = 0; i < 3; ++i) {
                Gp[i] = Ab[3 * i] * phi[0] + Ab[3 * i + 1] * phi[1] + Ab[3 * i + 2] * phi[2];
                GTp[i] = Ab[i] * phi[0] + Ab[3 + i] * phi[1] + Ab[6 + i] * phi[2];
            }
            const REAL ps_ = dot3(phi, sx), pGp = dot3(phi, Gp);
            /* translation part */
            REAL rxg[3], gxp[3];
            cross3(rho, bb, rxg); cross3(bb, phi, gxp);
            const REAL gph = dot3(bb, phi), pr = dot3(phi, rho), gr = dot3(bb, rho);
            const REAL kphi = 2 * (da * ps_ + db * (pGp - t2 * tr)) + 2 * (db * dot3(phi, rxg) + dc * (gph * pr - t2 * gr));
            REAL phib[3], rhob[3];
            for (int i = 0; i < 3; ++i) {
                phib[i] = ca * sx[i] + cb * (Gp[i] + GTp[i] - 2 * tr * phi[i]) + cb * rxg[i] +
                          cc * (bb[i] * pr + rho[i] * gph - 2 * phi[i] * gr) + kphi * phi[i];
                rhob[i] = bb[i] + cb * gxp[i] + cc * (gph * phi[i] - t2 * bb[i]);
            }
            /* Magnus step */
            REAL x1[3], x2[3], x3[3], x4[3];
            REAL gv0[3], gu0[3], gv1[3], gu1[3];
            cross3(u1, rhob, x1); cross3(rhob, u0, x2);
            for (int i = 0; i < 3; ++i) { gv0[i] = w * rhob[i] + c * x1[i]; gv1[i] = w * rhob[i] + c * x2[i]; }
            cross3(v1, rhob, x1); cross3(u1, phib, x2); cross3(rhob, v0, x3); cross3(phib, u0, x4);
            for (int i = 0; i < 3; ++i) {
                gu0[i] = w * phib[i] + c * (x1[i] + x2[i]);
                gu1[i] = w * phib[i] + c * (x3[i] + x4[i]);
            }
            for (int i = 0; i < 3; ++i) { /* node j+1: this segment's end, plus the next segment's start (carry) */
                g_nodes[i * S * gB + (j + 1) * gB + b] = carry[i][l] + gv1[i];
                g_nodes[(3 + i) * S * gB + (j + 1) * gB + b] = carry[3 + i][l] + gu1[i];
                g_mids[i * K * gB + j * gB + b] = 4 * w * rhob[i];
                g_mids[(3 + i) * K * gB + j * gB + b] = 4 * w * phib[i];
            }
            for (int i = 0; i < 3; ++i) { carry[i][l] = gv0[i]; carry[3 + i][l] = gu0[i]; }
            ghs[l] += dot3(rhob, sv) / 6 + hb / 6 * dot3(rhob, bv) + dot3(phib, su) / 6 + hb / 6 * dot3(phib, bu);
        }
    }
    for (int64_t l = 0; l < nl; ++l) {
        const int64_t b = b0 + l;
        for (int i = 0; i < 6; ++i) g_nodes[i * S * gB + b] = carry[i][l];
        gh[b] = ghs[l];
        for (int q = 0; q < 9; ++q) gR0[b * 9 + q] = Gs[q][l];
        if (gp0)
            for (int q = 0; q < 3; ++q) gp0[b * 3 + q] = gs[q][l];
    }
    if (!work) free(PL);
}

void tdcr_pose_chain_backward(int64_t B, int64_t K, const REAL *nodes, int64_t ncs, int64_t njs, const REAL *mids,
                              int64_t mcs, int64_t mjs, const REAL *h, int64_t hs, const REAL *restrict Rs,
                              const REAL *restrict ps, const REAL *restrict gR, const REAL *restrict gp,
                              REAL *restrict g_nodes, REAL *restrict g_mids, REAL *restrict gh,
                              REAL *restrict gR0, int nthreads)
{
    const int64_t nblk = (B + BLK - 1) / BLK;
    (void)ps;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 4)
    for (int64_t blk = 0; blk < nblk; ++blk) {
        const int64_t b0 = blk * BLK, nl = B - b0 < BLK ? B - b0 : BLK;
        chain_backward_block(b0, nl, K, nodes, ncs, njs, mids, mcs, mjs, h, hs, Rs, K + 1, gR, gp, K + 1, NULL,
                             NULL, 0, g_nodes, B, g_mids, gh, gR0, NULL, NULL);
    }
}
