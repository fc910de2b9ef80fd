/* The whole FK forward in one call (tdcr_fk_forward): per block of configurations the tensions
 * and base frame from q, then segment by segment the exposed extent (with insertion), the routing
 * at the solve points, the linear guess, the Newton solve of the local equilibrium, the
 * interpolation to the node and midpoint grid, the pose chain (continued from the previous
 * segment's last frame), the length integrands and their quadrature. The stages are the kernels
 * of strain_local.c, routing.c and pose_chain.c (included here: one translation unit), run on the
 * block's own work arrays; nothing goes back to torch between them.
 *
 * It computes what tdcr_torch.robot.robot.TendonRobot._fk_flat computes from the per-stage
 * operators (tests compare every output field). Scheduling: one parallel region, blocks of BC
 * configurations taken by the threads as they free up (schedule(dynamic, 1)), so a thread that
 * the OS deschedules holds back one block, not a share of every stage; with one thread no
 * parallel region is opened at all.
 *
 * Compiled at run time by tdcr_torch/robot/_fused/native.py with -DREAL=double|float and
 * -DNT=<number of tendons>; called through ctypes.
 *
 * Arguments (row-major, element strides):
 *   q (B, NQ)        configurations [tau_1..tau_N, ell?, beta?]
 *   lay (int64)      the plan (tdcr_torch.robot.robot.TendonRobot._fused_plan): a header of
 *                    L_HEAD entries, then G_REC entries per segment (offsets index cst; -1: none)
 *   cst (REAL)       kse (3), kbt (3), L, then the pools the offsets point into
 *   out Rs (B, S, 3, 3), ps (B, S, 3), xo (B, S, 6) strains at the nodes (v, u; at a termination
 *       the proximal limit), len (B, N), bb (B), step (B) the largest last Newton correction over
 *       the segments (NaN if any is), conv (B) whether it is at most 10 tol (bool bytes), s_out, sig_out (B, S) the nodes' exposed and material arc lengths (only with insertion;
 *       NULL otherwise: the caller has them).
 */
#include <stdlib.h>
#include <string.h>

#include "strain_local.c"
#include "routing.c"
#include "pose_chain.c"

#define BC 16 /* configurations per block (tdcr_torch.robot.backends.FK_BLOCK) */

/* layout header; L_PMAX: the most solve points or nodes of a segment, L_GMAX: the most grid
 * points, L_SJ: the segments' nodes counted with their shared ends (sum S_k), L_SP: the rows
 * the forward saves for the backward per configuration (each segment's strains at its solve
 * points; the backward interpolates them to the grid again, which costs less than writing and
 * reading the grid) */
enum { L_N, L_KC, L_NSEG, L_S, L_INS, L_ROT, L_NQ, L_ENDS, L_THETA, L_DIST, L_PMAX, L_GMAX, L_SJ, L_SP, L_HEAD };
/* per segment: solve points, grid points, nodes, first output node, offsets of the interpolation
 * matrix (G, P), quadrature weights (P), solve-point fractions (P), node fractions (S_k), shared
 * routing at the solve points (4, N, P), loaded tendons (N), a, b, h (fixed), the shared
 * routing at the nodes (4, N, S_k), the segment's first row among the saved ones, and the
 * interpolation matrix transposed (P, G) for the backward */
enum { G_P, G_G, G_SK, G_O0, G_M, G_W, G_FRAC, G_LIN, G_PARTS, G_MASK, G_A, G_B, G_H, G_NPARTS, G_POFF, G_MT, G_REC };

typedef struct {
    REAL *x, *xt, *tau, *parts, *sp, *nd, *na, *nv, *h, *R0, *start, *len, *base, *mask, *st;
    REAL *xj, *sgj, *hs, *masks, *tg, *jacc; /* kept for the tip Jacobian: node strains, node sigma, h, masks per segment */
    int64_t *it;
    void *mem;
} Work;

static int work_alloc(Work *w, const int64_t *lay)
{
    const int64_t N = lay[L_N], P = lay[L_PMAX], G = lay[L_GMAX], SJ = lay[L_SJ], K = lay[L_NSEG];
    const int64_t n = 12 * BC * P + N * BC + 4 * N * BC * P + BC * P + 6 * G * BC + N * BC * P + BC * P + BC +
                      9 * BC + 3 * BC + N * BC + BC + 6 * BC * SJ + BC * SJ + K * BC + K * BC * N + 6 * N * BC * P + 3 * N * BC;
    w->mem = malloc(n * sizeof(REAL) + BC * sizeof(int64_t));
    if (!w->mem) return 0;
    REAL *o = (REAL *)w->mem;
    w->x = o; o += 6 * BC * P;
    w->xt = o; o += 6 * BC * P;
    w->tau = o; o += N * BC;
    w->parts = o; o += 4 * N * BC * P;
    w->sp = o; o += BC * P;
    w->nd = o; o += 6 * G * BC;
    w->na = o; o += N * BC * P;
    w->nv = o; o += BC * P;
    w->h = o; o += BC;
    w->R0 = o; o += 9 * BC;
    w->start = o; o += BC;
    w->len = o; o += BC;
    w->base = o; o += BC;
    w->mask = o; o += N * BC;
    w->st = o; o += BC;
    w->xj = o; o += 6 * BC * SJ;
    w->sgj = o; o += BC * SJ;
    w->hs = o; o += K * BC;
    w->masks = o; o += K * BC * N;
    w->tg = o; o += 6 * N * BC * P;
    w->jacc = o; o += 3 * N * BC;
    w->it = (int64_t *)o;
    return 1;
}

/* Composite Simpson weights on n equally spaced nodes of unit spacing, the trapezoid on the last
 * interval when n - 1 is odd (tdcr_torch.robot.sensitivity._simpson_weights). */
static void simpson_weights(int64_t n, REAL *w)
{
    const int64_t m = (n - 1) / 2 * 2;
    for (int64_t i = 0; i < n; ++i) w[i] = 0;
    if (m) {
        for (int64_t i = 0; i <= m; i += 2) w[i] += (REAL)2 / 3;
        for (int64_t i = 1; i < m; i += 2) w[i] += (REAL)4 / 3;
        w[0] -= (REAL)1 / 3;
        w[m] -= (REAL)1 / 3;
    }
    if (m < n - 1) {
        w[m] += (REAL)0.5;
        w[m + 1] += (REAL)0.5;
    }
}


/* Y (rows, BC) = A (rows, inner) X (inner, BC), all row-major, the BC configurations of a full
 * block in the vector lanes: two rows of Y accumulate in registers while X streams past once
 * (to_grid: A the interpolation matrix M (G, P); the backward: its transpose (P, G)). GCC/clang
 * vector types of 32 bytes; the compiler maps them onto the ISA it was built for. */
#define VLEN (32 / (int)sizeof(REAL))
#define NVEC (BC / VLEN)
typedef REAL vreal __attribute__((vector_size(32), aligned(sizeof(REAL))));
static void lanes_gemm(const REAL *restrict A, const REAL *restrict X, REAL *restrict Y, int64_t rows, int64_t inner)
{
    int64_t r = 0;
    for (; r + 2 <= rows; r += 2) {
        vreal a0[NVEC] = {0}, a1[NVEC] = {0};
        const REAL *A0 = A + r * inner, *A1 = A0 + inner;
        for (int64_t i = 0; i < inner; ++i) {
            const REAL m0 = A0[i], m1 = A1[i];
            const vreal *x = (const vreal *)(X + i * BC);
            for (int v = 0; v < NVEC; ++v) {
                const vreal xv = x[v];
                a0[v] += m0 * xv;
                a1[v] += m1 * xv;
            }
        }
        vreal *y0 = (vreal *)(Y + r * BC), *y1 = (vreal *)(Y + (r + 1) * BC);
        for (int v = 0; v < NVEC; ++v) { y0[v] = a0[v]; y1[v] = a1[v]; }
    }
    if (r < rows) {
        vreal a0[NVEC] = {0};
        const REAL *A0 = A + r * inner;
        for (int64_t i = 0; i < inner; ++i) {
            const REAL m0 = A0[i];
            const vreal *x = (const vreal *)(X + i * BC);
            for (int v = 0; v < NVEC; ++v) a0[v] += m0 * x[v];
        }
        vreal *y0 = (vreal *)(Y + r * BC);
        for (int v = 0; v < NVEC; ++v) y0[v] = a0[v];
    }
}

/* Strains on the half-step grid nd (6, G, Bc), batch index contiguous for the pose chain, from
 * those at the solve points x (6, Bc, P): nd[c, j, :] = sum_p M[j, p] x[c, :, p] (xt: work of
 * 6 P BC), or x itself on the grid (M NULL, G = P). */
static void to_grid(const REAL *restrict x, REAL *restrict xt, REAL *restrict nd, const REAL *restrict M, int64_t P,
                    int64_t G, int64_t Bc)
{
    const int64_t BcP = Bc * P;
    if (M && Bc < BC) { /* a partial block: one dot product per node and configuration */
        for (int64_t c = 0; c < 6; ++c)
            for (int64_t b = 0; b < Bc; ++b) {
                const REAL *xc = x + c * BcP + b * P;
                for (int64_t j = 0; j < G; ++j) {
                    const REAL *m = M + j * P;
                    REAL s = 0;
#pragma omp simd reduction(+ : s)
                    for (int64_t p = 0; p < P; ++p) s += m[p] * xc[p];
                    nd[(c * G + j) * Bc + b] = s;
                }
            }
    } else if (M) { /* a full block: BC configurations in the vector lanes, from x transposed to (6, P, BC) */
        for (int64_t c = 0; c < 6; ++c)
            for (int64_t b = 0; b < Bc; ++b)
                for (int64_t p = 0; p < P; ++p) xt[(c * P + p) * BC + b] = x[c * BcP + b * P + p];
        for (int64_t c = 0; c < 6; ++c) lanes_gemm(M, xt + c * P * BC, nd + c * G * BC, G, P);
    } else {
        for (int64_t c = 0; c < 6; ++c)
            for (int64_t b = 0; b < Bc; ++b)
                for (int64_t j = 0; j < G; ++j) nd[(c * G + j) * Bc + b] = x[c * BcP + b * P + j];
    }
}

/* The tip Jacobian (B, 3, NQ) by forward sensitivities, tdcr_torch.robot.sensitivity.tip_jacobian_sensitivity:
 *     dp_tip/dtau_n = sum_k int_k R (dv_n + du_n x d) ds,  d = R^T (p_tip - p),  dx_n = -J^-1 y_n
 * (the strain tangents of strain_local.c at each segment's node strains, Simpson on its nodes,
 * zero for the tendons ended before it), dp_tip/dell = R0 v(0) + (R0 u(0)) x p_tip and
 * dp_tip/dbeta = e_z x p_tip, from the block's pose chain (Rs, ps, xo) and the kept node strains. */
static void tip_jacobian(int64_t b0, int64_t Bc, const REAL *restrict q, const int64_t *restrict lay,
                         const REAL *restrict cst, const REAL *Rs, const REAL *ps, const REAL *restrict xo,
                         REAL *restrict J_out, Work *w)
{
    const int64_t N = lay[L_N], KC = lay[L_KC], nseg = lay[L_NSEG], S = lay[L_S], NQ = lay[L_NQ];
    const int ins = (int)lay[L_INS], rot = (int)lay[L_ROT];
    const REAL *kse = cst, *kbt = cst + 3;
    REAL *acc = w->jacc; /* (Bc, 3, N) */
    for (int64_t i = 0; i < Bc * 3 * N; ++i) acc[i] = 0;
    for (int64_t k = 0; k < nseg; ++k) {
        const int64_t *rec = lay + L_HEAD + k * G_REC;
        const int64_t Sk = rec[G_SK], o0 = rec[G_O0], oj = o0 + k;
        const REAL *rx, *ry, *rdx, *rdy;
        int64_t rb;
        for (int64_t b = 0; b < Bc; ++b)
            for (int64_t n = 0; n < N; ++n) w->tau[n * Bc + b] = q[(b0 + b) * NQ + n] * w->masks[(k * Bc + b) * N + n];
        if (ins) {
            const int64_t NBS = N * Bc * Sk;
            tdcr_routing(Bc, Sk, N, KC, w->sgj + Bc * oj, cst + lay[L_THETA], cst + lay[L_DIST], w->parts,
                         w->parts + NBS, w->parts + 2 * NBS, w->parts + 3 * NBS, 1);
            rx = w->parts; ry = rx + NBS; rdx = ry + NBS; rdy = rdx + NBS;
            rb = Sk;
        } else {
            const int64_t NS = N * Sk;
            rx = cst + rec[G_NPARTS]; ry = rx + NS; rdx = ry + NS; rdy = rdx + NS;
            rb = 0;
        }
        tdcr_strain_tangents(Bc, Sk, w->xj + 6 * Bc * oj, w->tau, rx, ry, rdx, rdy, rb, kse, kbt, w->tg, 1);
        REAL ws[Sk];
        simpson_weights(Sk, ws);
        const int64_t BS = Bc * Sk;
        for (int64_t b = 0; b < Bc; ++b) {
            const int64_t g = b0 + b;
            const REAL *tip = ps + (g * S + S - 1) * 3, hb = w->hs[k * Bc + b];
            REAL *ab = acc + b * 3 * N;
            for (int64_t j = 0; j < Sk; ++j) {
                const REAL *R = Rs + (g * S + o0 + j) * 9, *p = ps + (g * S + o0 + j) * 3;
                const REAL e0 = tip[0] - p[0], e1 = tip[1] - p[1], e2 = tip[2] - p[2];
                const REAL d0 = R[0] * e0 + R[3] * e1 + R[6] * e2, d1 = R[1] * e0 + R[4] * e1 + R[7] * e2,
                           d2 = R[2] * e0 + R[5] * e1 + R[8] * e2; /* R^T (p_tip - p) */
                const REAL wt = ws[j] * hb;
                for (int64_t n = 0; n < N; ++n) {
                    if (w->masks[(k * Bc + b) * N + n] == 0) continue;
                    const REAL *t = w->tg + n * 6 * BS + b * Sk + j; /* component i at t[i BS] */
                    const REAL c0 = t[0] + t[4 * BS] * d2 - t[5 * BS] * d1;
                    const REAL c1 = t[BS] + t[5 * BS] * d0 - t[3 * BS] * d2;
                    const REAL c2 = t[2 * BS] + t[3 * BS] * d1 - t[4 * BS] * d0;
                    for (int i = 0; i < 3; ++i) ab[i * N + n] += wt * (R[3 * i] * c0 + R[3 * i + 1] * c1 + R[3 * i + 2] * c2);
                }
            }
        }
    }
    for (int64_t b = 0; b < Bc; ++b) {
        const int64_t g = b0 + b;
        const REAL *tip = ps + (g * S + S - 1) * 3, *ab = acc + b * 3 * N;
        REAL *Jg = J_out + g * 3 * NQ;
        for (int i = 0; i < 3; ++i)
            for (int64_t n = 0; n < N; ++n) Jg[i * NQ + n] = ab[i * N + n];
        if (ins) { /* R0 v(0) + (R0 u(0)) x p_tip */
            const REAL *R0 = Rs + g * S * 9, *x0 = xo + g * S * 6;
            REAL Rv[3], Ru[3];
            for (int i = 0; i < 3; ++i) {
                Rv[i] = R0[3 * i] * x0[0] + R0[3 * i + 1] * x0[1] + R0[3 * i + 2] * x0[2];
                Ru[i] = R0[3 * i] * x0[3] + R0[3 * i + 1] * x0[4] + R0[3 * i + 2] * x0[5];
            }
            Jg[N] = Rv[0] + Ru[1] * tip[2] - Ru[2] * tip[1];
            Jg[NQ + N] = Rv[1] + Ru[2] * tip[0] - Ru[0] * tip[2];
            Jg[2 * NQ + N] = Rv[2] + Ru[0] * tip[1] - Ru[1] * tip[0];
        }
        if (rot) { /* e_z x p_tip */
            Jg[NQ - 1] = -tip[1];
            Jg[NQ + NQ - 1] = tip[0];
            Jg[2 * NQ + NQ - 1] = 0;
        }
    }
}

/* Segment k of the block's configurations b0..b0+Bc-1 (TendonRobot.exposed_segments): per
 * configuration the node spacing h, the loaded tendons mask (N), the tensions tau (N, Bc) and,
 * with insertion, base = L - ell, the exposed start and length and their derivatives in ell
 * (dstart, dlen, for the backward); then the routing at the solve points, shared (the plan's) or
 * per configuration (computed into w->parts at sigma w->sp). Returns the routing's batch stride. */
static int64_t segment_setup(int64_t b0, int64_t Bc, int64_t k, const REAL *restrict q, const int64_t *restrict lay,
                             const REAL *restrict cst, Work *w, REAL *dstart, REAL *dlen, const REAL **parts)
{
    const int64_t N = lay[L_N], KC = lay[L_KC], nseg = lay[L_NSEG], NQ = lay[L_NQ];
    const int ins = (int)lay[L_INS];
    const int64_t *rec = lay + L_HEAD + k * G_REC;
    const int64_t P = rec[G_P], Sk = rec[G_SK];
    const REAL L = cst[6], *ends = cst + lay[L_ENDS], *frac = cst + rec[G_FRAC];
    const REAL a = cst[rec[G_A]], bk = cst[rec[G_B]], hfix = cst[rec[G_H]];
    for (int64_t b = 0; b < Bc; ++b) {
        const int64_t g = b0 + b;
        REAL *mk = w->mask + b * N;
        if (ins) {
            const REAL ell = q[g * NQ + N], base = L - ell;
            w->base[b] = base;
            if (nseg == 1) {
                w->start[b] = 0; w->len[b] = ell; w->h[b] = ell / (REAL)(Sk - 1);
                if (dstart) { dstart[b] = 0; dlen[b] = 1; }
            } else {
                const REAL lo = a > base ? a : base, hi = bk > base ? bk : base;
                w->start[b] = lo - base; w->len[b] = hi - lo; w->h[b] = (hi - lo) / (REAL)(Sk - 1);
                if (dstart) { /* d/d ell, base = L - ell: clamp_min passes where base >= its bound */
                    const REAL dlo = base >= a ? -1 : 0, dhi = base >= bk ? -1 : 0;
                    dstart[b] = dlo + 1; dlen[b] = dhi - dlo;
                }
            }
            const REAL lo = a > base ? a : base;
            for (int64_t n = 0; n < N; ++n) mk[n] = (nseg == 1 || ends[n] > lo) ? 1 : 0;
        } else {
            w->h[b] = hfix;
            for (int64_t n = 0; n < N; ++n) mk[n] = rec[G_MASK] >= 0 ? cst[rec[G_MASK] + n] : 1;
        }
        for (int64_t n = 0; n < N; ++n) w->tau[n * Bc + b] = q[g * NQ + n] * mk[n];
    }
    if (ins) {
        for (int64_t b = 0; b < Bc; ++b)
            for (int64_t p = 0; p < P; ++p) w->sp[b * P + p] = w->base[b] + (w->start[b] + w->len[b] * frac[p]);
        const int64_t NBP = N * Bc * P;
        tdcr_routing(Bc, P, N, KC, w->sp, cst + lay[L_THETA], cst + lay[L_DIST], w->parts, w->parts + NBP,
                     w->parts + 2 * NBP, w->parts + 3 * NBP, 1);
        *parts = w->parts;
        return P;
    }
    *parts = cst + rec[G_PARTS];
    return 0;
}

static void fk_block(int64_t b0, int64_t Bc, const REAL *restrict q, const int64_t *restrict lay,
                     const REAL *restrict cst, double tol, int64_t max_iter, REAL *Rs, REAL *ps, REAL *restrict xo,
                     REAL *restrict len_out, REAL *restrict bb_out, REAL *restrict step_out,
                     unsigned char *restrict conv_out, int64_t *restrict iters_out, REAL *restrict s_out,
                     REAL *restrict sig_out, REAL *restrict J_out, REAL *restrict xs_out, Work *w)
/* iters_out: the block's most Newton iterations (one number, raised) */
{
    const int64_t N = lay[L_N], nseg = lay[L_NSEG], S = lay[L_S], NQ = lay[L_NQ];
    const int ins = (int)lay[L_INS], rot = (int)lay[L_ROT];
    const REAL *kse = cst, *kbt = cst + 3, L = cst[6];
    for (int64_t b = 0; b < Bc; ++b) {
        const int64_t g = b0 + b;
        step_out[g] = -INFINITY;
        bb_out[g] = 0;
        for (int64_t n = 0; n < N; ++n) len_out[g * N + n] = 0;
        REAL *R0 = w->R0 + 9 * b;
        memset(R0, 0, 9 * sizeof(REAL));
        R0[0] = R0[4] = R0[8] = 1;
        if (rot) { /* rot_z(beta) */
            const REAL be = q[g * NQ + NQ - 1], c = cos(be), s = sin(be);
            R0[0] = c; R0[1] = -s; R0[3] = s; R0[4] = c;
        }
    }
    for (int64_t k = 0; k < nseg; ++k) {
        const int64_t *rec = lay + L_HEAD + k * G_REC;
        const int64_t P = rec[G_P], G = rec[G_G], Sk = rec[G_SK], o0 = rec[G_O0], first = k ? 1 : 0;
        const REAL *M = rec[G_M] >= 0 ? cst + rec[G_M] : NULL, *wq = rec[G_W] >= 0 ? cst + rec[G_W] : NULL;
        const REAL *frac = cst + rec[G_FRAC], *lin = cst + rec[G_LIN];
        const REAL *rx;
        const int64_t rb = segment_setup(b0, Bc, k, q, lay, cst, w, NULL, NULL, &rx);
        const int64_t RS = rb ? N * Bc * P : N * P; /* one routing component's size */
        const REAL *ry = rx + RS, *rdx = ry + RS, *rdy = rdx + RS;
        for (int64_t b = 0; b < Bc; ++b) {
            w->hs[k * Bc + b] = w->h[b];
            for (int64_t n = 0; n < N; ++n) w->masks[(k * Bc + b) * N + n] = w->mask[b * N + n];
        }
        const int64_t ns = rb ? Bc * P : P, BcP = Bc * P;
        /* linear guess (tdcr_torch.robot.statics.linear_strain_guess_soa), then Newton */
        for (int64_t b = 0; b < Bc; ++b) {
            REAL tsum = 0;
            for (int64_t n = 0; n < N; ++n) tsum += w->tau[n * Bc + b];
            for (int64_t p = 0; p < P; ++p) {
                REAL sx = 0, sy = 0;
                for (int64_t n = 0; n < N; ++n) {
                    const REAL t = w->tau[n * Bc + b];
                    sx += t * rx[n * ns + b * rb + p];
                    sy += t * ry[n * ns + b * rb + p];
                }
                REAL *xb = w->x + b * P + p;
                xb[0] = 0; xb[BcP] = 0; xb[2 * BcP] = 1 - tsum / kse[2];
                xb[3 * BcP] = sy / -kbt[0]; xb[4 * BcP] = sx / kbt[1]; xb[5 * BcP] = 0;
            }
        }
        tdcr_newton_solve(Bc, P, w->x, w->tau, rx, ry, rdx, rdy, rb, kse, kbt, tol, max_iter, w->st, w->it, 1);
        /* for the backward, the block's rows of xs_out hold its solve-point strains as the work
         * array does: per segment (6, Bc, P) */
        if (xs_out) memcpy(xs_out + (b0 * lay[L_SP] + rec[G_POFF] * Bc) * 6, w->x, 6 * BcP * sizeof(REAL));
        to_grid(w->x, w->xt, w->nd, M, P, G, Bc);
        /* the pose chain from the previous segment's last frame */
        REAL *Rk = Rs + (b0 * S + o0) * 9, *pk = ps + (b0 * S + o0) * 3;
        const REAL *R0 = k ? Rk : w->R0, *p0 = k ? pk : NULL;
        chain_range(0, Bc, Bc, Sk - 1, w->nd, G * Bc, 2 * Bc, w->nd + Bc, G * Bc, 2 * Bc, w->h, 1, R0,
                    k ? S * 9 : 9, p0, S * 3, S, Rk, pk);
        /* node strains and arc lengths (and, for the Jacobian, the segment's own node strains, its
         * first node's the distal limit: the segment's solution there) */
        const int64_t oj = o0 + k; /* the segment's first node in the kept arrays: sum of the previous S_k */
        for (int64_t b = 0; b < Bc; ++b) {
            const int64_t g = b0 + b;
            for (int64_t j = first; j < Sk; ++j) {
                REAL *xn = xo + (g * S + o0 + j) * 6;
                for (int64_t c = 0; c < 6; ++c) xn[c] = w->nd[(c * G + 2 * j) * Bc + b];
            }
            if (J_out) {
                REAL *xk = w->xj + 6 * Bc * oj; /* (6, Bc, S_k) */
                for (int64_t c = 0; c < 6; ++c)
                    for (int64_t j = 0; j < Sk; ++j) xk[(c * Bc + b) * Sk + j] = w->nd[(c * G + 2 * j) * Bc + b];
                if (ins) {
                    const REAL lb = w->h[b] * (REAL)(Sk - 1);
                    for (int64_t j = 0; j < Sk; ++j)
                        w->sgj[Bc * oj + b * Sk + j] = !M ? w->base[b] + (w->start[b] + w->len[b] * frac[2 * j])
                                                     : nseg == 1 ? (L - lb) + lb * lin[j]
                                                                 : w->base[b] + (w->start[b] + w->len[b] * lin[j]);
                }
            }
            if (ins) {
                const REAL lb = w->h[b] * (REAL)(Sk - 1);
                for (int64_t j = first; j < Sk; ++j) {
                    REAL sn, sg;
                    if (!M) {
                        sn = w->start[b] + w->len[b] * frac[2 * j];
                        sg = w->base[b] + sn;
                    } else if (nseg == 1) {
                        sn = lb * lin[j];
                        sg = (L - lb) + sn;
                    } else {
                        sn = w->start[b] + w->len[b] * lin[j];
                        sg = w->base[b] + sn;
                    }
                    s_out[g * S + o0 + j] = sn;
                    sig_out[g * S + o0 + j] = sg;
                }
            }
        }
        /* lengths: Clenshaw-Curtis on the solve points, or Simpson on the grid */
        tdcr_tendon_speeds(Bc, P, w->x, rx, ry, rdx, rdy, rb, w->na, w->nv, 1);
        for (int64_t b = 0; b < Bc; ++b) {
            const int64_t g = b0 + b;
            const REAL hb = w->h[b], lb = hb * (REAL)(Sk - 1);
            for (int64_t n = -1; n < N; ++n) {
                const REAL *f = n < 0 ? w->nv + b * P : w->na + n * BcP + b * P;
                REAL v;
                if (wq) {
                    REAL s = 0;
                    for (int64_t p = 0; p < P; ++p) s += f[p] * wq[p];
                    v = s * lb;
                } else {
                    REAL s = 0;
                    for (int64_t p = 0; p + 2 < P; p += 2) s += f[p] + 4 * f[p + 1] + f[p + 2];
                    v = s * (hb / 6);
                }
                if (n < 0) bb_out[g] += v;
                else len_out[g * N + n] += v * w->mask[b * N + n];
            }
            const REAL st = w->st[b];
            if (isnan(st) || st > step_out[g]) step_out[g] = st;
            if (w->it[b] > *iters_out) *iters_out = w->it[b];
            if (k == nseg - 1) conv_out[g] = step_out[g] <= (REAL)(10 * tol); /* NaN: not converged */
        }
    }
    if (J_out) tip_jacobian(b0, Bc, q, lay, cst, Rs, ps, xo, J_out, w);
}

/* Returns the most Newton iterations any configuration took in any segment, or -1 when a work
 * array could not be allocated (then some outputs are not written). */
int64_t tdcr_fk_forward(int64_t B, const REAL *q, const int64_t *lay, const REAL *cst, double tol, int64_t max_iter,
                        REAL *Rs, REAL *ps, REAL *xo, REAL *len_out, REAL *bb_out, REAL *step_out,
                        unsigned char *conv_out, REAL *s_out, REAL *sig_out, REAL *J_out, REAL *xs_out,
                        int nthreads)
{
    const int64_t blocks = (B + BC - 1) / BC;
    int64_t iters = 0;
    int failed = 0;
    if (nthreads <= 1 || blocks == 1) {
        Work w;
        if (!work_alloc(&w, lay)) return -1;
        for (int64_t i = 0; i < blocks; ++i) {
            const int64_t b0 = i * BC, n = B - b0 < BC ? B - b0 : BC;
            fk_block(b0, n, q, lay, cst, tol, max_iter, Rs, ps, xo, len_out, bb_out, step_out, conv_out, &iters, s_out,
                     sig_out, J_out, xs_out, &w);
        }
        free(w.mem);
        return iters;
    }
#pragma omp parallel num_threads(nthreads) reduction(| : failed) reduction(max : iters)
    {
        Work w;
        const int ok = work_alloc(&w, lay);
#pragma omp for schedule(dynamic, 1)
        for (int64_t i = 0; i < blocks; ++i) { /* every thread takes part in the loop, with or without its work arrays */
            const int64_t b0 = i * BC, n = B - b0 < BC ? B - b0 : BC;
            if (ok)
                fk_block(b0, n, q, lay, cst, tol, max_iter, Rs, ps, xo, len_out, bb_out, step_out, conv_out, &iters, s_out,
                         sig_out, J_out, xs_out, &w);
            else
                failed = 1;
        }
        if (ok) free(w.mem);
    }
    return failed ? -1 : iters;
}

/* ---------------------------------------------------------------------------------------------
 * Backward of tdcr_fk_forward: from the cotangents of the node
 * rotations gR (B, S, 3, 3), positions gp (B, S, 3), node strains gx (B, S, 6), tendon lengths
 * glen (B, N) and backbone length gbb (B) (each may be NULL: zero), the cotangent of q, gq
 * (B, NQ). Per block, segment by segment from the tip: the pose chain's reverse sweep
 * (pose_chain.c; a segment's starting frame passes its cotangent to the previous segment's last
 * node), the node and midpoint cotangents back to the solve points (the interpolation's
 * transpose), the length integrands' backward, and the strain solve's adjoint (the implicit
 * function theorem, strain_local.c), whose tension cotangents are summed over the points; the
 * base rotation's from the first frame; with insertion, ell's through the routing at the solve
 * points, the node spacing, the lengths' quadrature and the nodes' arc lengths. Reads the forward's outputs and its solve-point
 * strains xs (B, L_SP, 6, in the block layout fk_block writes); recomputes the rest. */
typedef struct {
    REAL *pl, *tp, *gn, *gm, *gh, *cR, *cp, *nR, *np, *gg, *gxs, *gx2, *gna, *gnv, *gtau;
    REAL *grt, *grt2, *gsp, *dstart, *dlen; /* insertion: routing cotangents (4, N, Bc, P), sigma's, d/d ell */
    void *mem;
} BWork;

/* T (P, n) = M^T gg for a partial block: M (G, P) the interpolation matrix, gg (G, n) one strain
 * component's grid cotangents (rows n apart); a full block uses lanes_gemm with M^T. */
static inline void interp_transpose(const REAL *restrict M, const REAL *restrict gg, REAL *restrict T, int64_t P,
                                    int64_t G, int64_t n)
{
    for (int64_t p = 0; p < P; ++p) {
        const REAL m = M[p];
        for (int64_t b = 0; b < n; ++b) T[p * n + b] = m * gg[b];
    }
    for (int64_t j = 1; j < G; ++j) {
        const REAL *gj = gg + j * n, *mj = M + j * P;
        for (int64_t p = 0; p < P; ++p) {
            const REAL m = mj[p];
            for (int64_t b = 0; b < n; ++b) T[p * n + b] += m * gj[b];
        }
    }
}

static int bwork_alloc(BWork *v, const int64_t *lay)
{
    const int64_t N = lay[L_N], P = lay[L_PMAX], G = lay[L_GMAX];
    const int64_t n = P * NPL * BLK + P * BC + 6 * P * BC * 2 + BC + 9 * BC * 2 + 3 * BC * 2 + 6 * G * BC +
                      6 * BC * P * 2 + N * BC * P * 2 + BC * P + 8 * N * BC * P + BC * P + 2 * BC;
    v->mem = malloc(n * sizeof(REAL));
    if (!v->mem) return 0;
    REAL *o = (REAL *)v->mem;
    v->pl = o; o += P * NPL * BLK; /* chain_backward_block's lane copies, S_k <= PMAX */
    v->tp = o; o += P * BC; /* the interpolation's transpose, (P, Bc) */
    v->gn = o; o += 6 * P * BC;
    v->gm = o; o += 6 * P * BC;
    v->gh = o; o += BC;
    v->cR = o; o += 9 * BC;
    v->nR = o; o += 9 * BC;
    v->cp = o; o += 3 * BC;
    v->np = o; o += 3 * BC;
    v->gg = o; o += 6 * G * BC;
    v->gxs = o; o += 6 * BC * P;
    v->gx2 = o; o += 6 * BC * P;
    v->gna = o; o += N * BC * P;
    v->gtau = o; o += N * BC * P;
    v->gnv = o; o += BC * P;
    v->grt = o; o += 4 * N * BC * P;
    v->grt2 = o; o += 4 * N * BC * P;
    v->gsp = o; o += BC * P;
    v->dstart = o; o += BC;
    v->dlen = o; o += BC;
    (void)o;
    return 1;
}

static void fk_backward_block(int64_t b0, int64_t Bc, const REAL *restrict q, const int64_t *restrict lay,
                              const REAL *restrict cst, const REAL *restrict xs, const REAL *Rs,
                              const REAL *gR, const REAL *gp, const REAL *gx, const REAL *glen, const REAL *gbb,
                              const REAL *gs, const REAL *gsig, const REAL *gtip, REAL *restrict gq, Work *w,
                              BWork *v)
{
    const int64_t N = lay[L_N], nseg = lay[L_NSEG], S = lay[L_S], NQ = lay[L_NQ], SP = lay[L_SP], KC = lay[L_KC];
    const int rot = (int)lay[L_ROT], ins = (int)lay[L_INS];
    const REAL *kse = cst, *kbt = cst + 3;
    for (int64_t b = 0; b < Bc; ++b)
        for (int64_t i = 0; i < NQ; ++i) gq[(b0 + b) * NQ + i] = 0;
    for (int64_t i = 0; i < 9 * Bc; ++i) v->cR[i] = 0;
    /* the tip's own cotangent enters as the carry into the last segment's last node */
    for (int64_t i = 0; i < 3 * Bc; ++i) v->cp[i] = gtip ? gtip[b0 * 3 + i] : 0;
    for (int64_t k = nseg - 1; k >= 0; --k) {
        const int64_t *rec = lay + L_HEAD + k * G_REC;
        const int64_t P = rec[G_P], G = rec[G_G], Sk = rec[G_SK], o0 = rec[G_O0], po = rec[G_POFF], first = k ? 1 : 0;
        const REAL *M = rec[G_M] >= 0 ? cst + rec[G_M] : NULL, *wq = rec[G_W] >= 0 ? cst + rec[G_W] : NULL;
        const REAL *Mt = rec[G_MT] >= 0 ? cst + rec[G_MT] : NULL;
        const REAL *frac = cst + rec[G_FRAC], *lin = cst + rec[G_LIN];
        const int64_t BcP = Bc * P;
        const REAL *rx;
        const int64_t rb = segment_setup(b0, Bc, k, q, lay, cst, w, v->dstart, v->dlen, &rx);
        const int64_t RS = rb ? N * Bc * P : N * P;
        const REAL *ry = rx + RS, *rdx = ry + RS, *rdy = rdx + RS;
        /* the forward's solve-point strains, interpolated to the grid again */
        const REAL *X = xs + (b0 * SP + po * Bc) * 6, *ND = w->nd;
        to_grid(X, w->xt, w->nd, M, P, G, Bc);
        /* the node poses' cotangents of this segment: its first node's belongs to the previous segment
         * (k > 0), its last node gets the next segment's starting frame's (the carry, cR and cp) */
        for (int64_t l0 = 0; l0 < Bc; l0 += BLK)
            chain_backward_block(l0, Bc - l0 < BLK ? Bc - l0 : BLK, Sk - 1, ND, G * Bc, 2 * Bc, ND + Bc, G * Bc,
                                 2 * Bc, w->h, 1, Rs + (b0 * S + o0) * 9, S,
                                 gR ? gR + (b0 * S + o0) * 9 : NULL, gp ? gp + (b0 * S + o0) * 3 : NULL, S, v->cR,
                                 v->cp, k > 0, v->gn, Bc, v->gm, v->gh, v->nR, v->np, v->pl);
        for (int64_t i = 0; i < 9 * Bc; ++i) v->cR[i] = v->nR[i];
        for (int64_t i = 0; i < 3 * Bc; ++i) v->cp[i] = v->np[i];
        if (ins) { /* ell through the node spacing h = len / (S_k - 1) and the nodes' s, sigma outputs */
            for (int64_t b = 0; b < Bc; ++b) {
                const int64_t g = b0 + b;
                const REAL ds0 = v->dstart[b], dl = v->dlen[b];
                REAL acc = v->gh[b] * dl / (REAL)(Sk - 1);
                for (int64_t j = first; j < Sk; ++j) {
                    REAL dsj, dsg;
                    if (!M) { dsj = ds0 + frac[2 * j] * dl; dsg = -1 + dsj; }
                    else if (nseg == 1) { dsj = lin[j] * dl; dsg = -dl + dsj; }
                    else { dsj = ds0 + lin[j] * dl; dsg = -1 + dsj; }
                    if (gs) acc += gs[g * S + o0 + j] * dsj;
                    if (gsig) acc += gsig[g * S + o0 + j] * dsg;
                }
                gq[g * NQ + N] += acc;
            }
        }
        /* the grid's cotangent (6, G, Bc): nodes (with the strain outputs') and midpoints */
        for (int64_t c = 0; c < 6; ++c)
            for (int64_t j = 0; j < Sk; ++j)
                for (int64_t b = 0; b < Bc; ++b) {
                    REAL a = v->gn[(c * Sk + j) * Bc + b];
                    if (gx && j >= first) a += gx[((b0 + b) * S + o0 + j) * 6 + c];
                    v->gg[(c * G + 2 * j) * Bc + b] = a;
                    if (j < Sk - 1) v->gg[(c * G + 2 * j + 1) * Bc + b] = v->gm[(c * (Sk - 1) + j) * Bc + b];
                }
        /* back to the solve points: the interpolation's transpose, gxs[c, b, p] = sum_j M[j, p]
         * gg[c, j, b], the block's configurations in the vector lanes */
        for (int64_t c = 0; c < 6; ++c) {
            const REAL *gc = v->gg + c * G * Bc;
            if (M) {
                if (Bc == BC)
                    lanes_gemm(Mt, gc, v->tp, P, G);
                else
                    interp_transpose(M, gc, v->tp, P, G, Bc);
                for (int64_t b = 0; b < Bc; ++b)
                    for (int64_t p = 0; p < P; ++p) v->gxs[c * BcP + b * P + p] = v->tp[p * Bc + b];
            } else {
                for (int64_t b = 0; b < Bc; ++b)
                    for (int64_t p = 0; p < P; ++p) v->gxs[c * BcP + b * P + p] = gc[p * Bc + b];
            }
        }
        /* the lengths: Clenshaw-Curtis or Simpson weights times the cotangents, through the integrands */
        const int64_t NBP = N * BcP;
        for (int64_t i = 0; ins && i < 4 * NBP; ++i) v->grt[i] = 0;
        if (glen || gbb) {
            if (ins) tdcr_tendon_speeds(Bc, P, X, rx, ry, rdx, rdy, rb, w->na, w->nv, 1);
            for (int64_t b = 0; b < Bc; ++b) {
                const int64_t g = b0 + b;
                const REAL hb = w->h[b], *mk = w->mask + b * N;
                REAL dh = 0; /* with insertion: the lengths' derivative in h (they are linear in it) */
                for (int64_t p = 0; p < P; ++p) {
                    const REAL Wc = wq ? wq[p] * (REAL)(Sk - 1) : (REAL)(p == 0 || p == P - 1 ? 1 : (p % 2 ? 4 : 2)) / 6;
                    const REAL W = Wc * hb;
                    v->gnv[b * P + p] = gbb ? gbb[g] * W : 0;
                    if (ins && gbb) dh += gbb[g] * Wc * w->nv[b * P + p];
                    for (int64_t n = 0; n < N; ++n) {
                        const REAL gl = glen ? glen[g * N + n] * mk[n] : 0;
                        v->gna[n * BcP + b * P + p] = gl * W;
                        if (ins) dh += gl * Wc * w->na[n * BcP + b * P + p];
                    }
                }
                if (ins) gq[g * NQ + N] += dh * v->dlen[b] / (REAL)(Sk - 1);
            }
            tdcr_tendon_speeds_backward(Bc, P, X, rx, ry, rdx, rdy, rb, v->gna, v->gnv, v->gx2, v->grt,
                                        v->grt + NBP, v->grt + 2 * NBP, v->grt + 3 * NBP, ins, 1);
            for (int64_t i = 0; i < 6 * BcP; ++i) v->gxs[i] += v->gx2[i];
        }
        /* the strain solve's adjoint: tension cotangents per point, summed */
        tdcr_strain_adjoint(Bc, P, X, w->tau, rx, ry, rdx, rdy, rb, kse, kbt, v->gxs, v->gtau, v->grt2,
                            v->grt2 + NBP, v->grt2 + 2 * NBP, v->grt2 + 3 * NBP, ins, 1);
        for (int64_t b = 0; b < Bc; ++b)
            for (int64_t n = 0; n < N; ++n) {
                if (w->mask[b * N + n] == 0) continue;
                REAL sum = 0;
                for (int64_t p = 0; p < P; ++p) sum += v->gtau[n * BcP + b * P + p];
                gq[(b0 + b) * NQ + n] += sum;
            }
        if (ins) { /* ell through the routing at the solve points, sigma = base + start + len frac */
            for (int64_t i = 0; i < 4 * NBP; ++i) v->grt[i] += v->grt2[i];
            tdcr_routing_backward(Bc, P, N, KC, w->sp, cst + lay[L_THETA], cst + lay[L_DIST], v->grt, v->gsp, 1);
            for (int64_t b = 0; b < Bc; ++b) {
                REAL acc = 0;
                for (int64_t p = 0; p < P; ++p) acc += v->gsp[b * P + p] * (-1 + v->dstart[b] + frac[p] * v->dlen[b]);
                gq[(b0 + b) * NQ + N] += acc;
            }
        }
    }
    if (rot) /* R0 = rot_z(beta): dR0/dbeta = [[-s, -c, 0], [c, -s, 0], [0, 0, 0]] */
        for (int64_t b = 0; b < Bc; ++b) {
            const REAL be = q[(b0 + b) * NQ + NQ - 1], c = cos(be), s = sin(be), *G = v->cR + b * 9;
            gq[(b0 + b) * NQ + NQ - 1] = -s * G[0] - c * G[1] + c * G[3] - s * G[4];
        }
}

/* Returns 0, or -1 when a work array could not be allocated. gs, gsig (B, S): the cotangents of
 * the nodes' exposed and material arc lengths (with insertion; NULL: zero); gtip (B, 3): the
 * tip position's own cotangent (the forward's tip output), added to the last node's (NULL: zero). */
int64_t tdcr_fk_backward(int64_t B, const REAL *q, const int64_t *lay, const REAL *cst, const REAL *xs, const REAL *Rs,
                         const REAL *ps, const REAL *gR, const REAL *gp, const REAL *gx, const REAL *glen,
                         const REAL *gbb, const REAL *gs, const REAL *gsig, const REAL *gtip, REAL *gq, int nthreads)
{
    const int64_t blocks = (B + BC - 1) / BC;
    int failed = 0;
    (void)ps; /* the pose chain's backward recomputes its segment transforms; it reads no positions */
#pragma omp parallel num_threads(nthreads > 1 && blocks > 1 ? nthreads : 1) reduction(| : failed)
    {
        Work w;
        BWork v = {0};
        const int ok = work_alloc(&w, lay), okb = ok && bwork_alloc(&v, lay);
#pragma omp for schedule(dynamic, 1)
        for (int64_t i = 0; i < blocks; ++i) {
            const int64_t b0 = i * BC, n = B - b0 < BC ? B - b0 : BC;
            if (okb)
                fk_backward_block(b0, n, q, lay, cst, xs, Rs, gR, gp, gx, glen, gbb, gs, gsig, gtip, gq, &w, &v);
            else
                failed = 1;
        }
        if (ok) free(w.mem);
        if (okb) free(v.mem);
    }
    return failed ? -1 : 0;
}

#include "lm.c"
