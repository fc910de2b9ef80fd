/* Local equilibrium of a tendon-loaded Cosserat rod at every point: Newton iterations
 * (tdcr_newton_solve), the strain sensitivities at a solution (tdcr_strain_tangents) and the
 * integrands of the tendon lengths (tdcr_tendon_speeds).
 *
 * Same equations and layout as tdcr_torch.robot._fused.inductor (structure of arrays, contiguous along
 * the points):
 *     F = [K_se (v - e3); K_bt u] + sum_n tau_n y_n,   y_n = [t_n; r_n x t_n],
 *     t_n = a_n / |a_n|,  a_n = u x r_n + r'_n + v,   r_n = (Rx, Ry, 0),
 *     J = dF/dx = K + sum_n tau_n / |a_n| (G_n G_n^T - y_n y_n^T),  G_n = [I; r_n^]
 * (symmetric positive definite: 21 upper entries), factored by an unrolled LDL^T. Every
 * intermediate stays in registers: one pass over memory, vectorized along the points, OpenMP
 * threads across the batch. (The point computation is a macro, not a function: inlined
 * functions with array arguments stopped gcc from vectorizing the point loop.)
 *
 * Compiled at run time by tdcr_torch/robot/native.py with -DREAL=double|float and -DNT=<number
 * of tendons> (the tendon loop is unrolled); called through ctypes.
 *
 * Layouts (row-major, element strides):
 *   x     (6, B, P)     strains (v, u)
 *   tau   (NT, B)       tensions
 *   rx, ry, rdx, rdy    (NT, B|1, P) in-plane routing and its arc-length derivative;
 *                       batch stride rb = P (per configuration) or 0 (shared)
 *   kse, kbt (3)        stiffness diagonals
 */
#include <math.h>
#include <stdint.h>

#ifndef REAL
#define REAL double
#endif
#ifndef NT
#define NT 3
#endif

#define U(i, j) ((i) * 6 - ((i) * ((i) - 1)) / 2 + (j) - (i)) /* packed upper entry (i <= j) */

/* In the point loop (b, p): loads xv, builds F, J, Y (y_n) and the factors L, dinv of J. */
#define LOCAL_EQUILIBRIUM                                                                          \
    REAL xv[6], F[6], J[21] = {0}, Y[NT][6], L[6][6], d[6], dinv[6];                               \
    _Pragma("GCC unroll 16")                                                                       \
    for (int i = 0; i < 6; ++i) xv[i] = xb[i * BP + p];                                            \
    {                                                                                              \
        const REAL vx = xv[0], vy = xv[1], vz = xv[2], ux = xv[3], uy = xv[4], uz = xv[5];         \
        F[0] = k[0] * vx; F[1] = k[1] * vy; F[2] = k[2] * (vz - 1);                                \
        F[3] = k[3] * ux; F[4] = k[4] * uy; F[5] = k[5] * uz;                                      \
        _Pragma("GCC unroll 16")                                                                   \
        for (int n = 0; n < NT; ++n) {                                                             \
            const int64_t o = n * ns + ob + p;                                                     \
            const REAL Rx = rx[o], Ry = ry[o];                                                     \
            const REAL ax = vx - uz * Ry + rdx[o];                                                 \
            const REAL ay = vy + uz * Rx + rdy[o];                                                 \
            const REAL az = vz + ux * Ry - uy * Rx;                                                \
            const REAL inv = 1 / sqrt(ax * ax + ay * ay + az * az);                                \
            const REAL tx = ax * inv, ty = ay * inv, tz = az * inv;                                \
            const REAL t = tb[n], c = t * inv;                                                     \
            Y[n][0] = tx; Y[n][1] = ty; Y[n][2] = tz;                                              \
            Y[n][3] = Ry * tz; Y[n][4] = -Rx * tz; Y[n][5] = Rx * ty - Ry * tx;                    \
            _Pragma("GCC unroll 16")                                                               \
            for (int i = 0; i < 6; ++i) F[i] += t * Y[n][i];                                       \
            _Pragma("GCC unroll 16")                                                               \
            for (int i = 0; i < 6; ++i)                                                            \
                _Pragma("GCC unroll 16")                                                           \
                for (int j = i; j < 6; ++j) J[U(i, j)] -= c * Y[n][i] * Y[n][j];                   \
            J[U(0, 0)] += c; J[U(1, 1)] += c; J[U(2, 2)] += c;                                     \
            J[U(0, 5)] -= c * Ry; J[U(1, 5)] += c * Rx; J[U(2, 3)] += c * Ry; J[U(2, 4)] -= c * Rx;\
            J[U(3, 3)] += c * Ry * Ry; J[U(4, 4)] += c * Rx * Rx;                                  \
            J[U(5, 5)] += c * (Rx * Rx + Ry * Ry); J[U(3, 4)] -= c * Rx * Ry;                      \
        }                                                                                          \
        _Pragma("GCC unroll 16")                                                                   \
        for (int i = 0; i < 6; ++i) J[U(i, i)] += k[i];                                            \
        _Pragma("GCC unroll 16")                                                                   \
        for (int j = 0; j < 6; ++j) {                                                              \
            REAL s = J[U(j, j)];                                                                   \
            _Pragma("GCC unroll 16")                                                               \
            for (int q = 0; q < j; ++q) s -= L[j][q] * L[j][q] * d[q];                             \
            d[j] = s;                                                                              \
            dinv[j] = 1 / s;                                                                       \
            _Pragma("GCC unroll 16")                                                               \
            for (int i = j + 1; i < 6; ++i) {                                                      \
                REAL w = J[U(j, i)];                                                               \
                _Pragma("GCC unroll 16")                                                           \
                for (int q = 0; q < j; ++q) w -= L[i][q] * L[j][q] * d[q];                         \
                L[i][j] = w * dinv[j];                                                             \
            }                                                                                      \
        }                                                                                          \
    }

/* out = J^-1 f from the factors L, dinv (f and out: 6-arrays). */
#define LDL_SOLVE(f, out)                                                                          \
    {                                                                                              \
        REAL z[6];                                                                                 \
        _Pragma("GCC unroll 16")                                                                   \
        for (int i = 0; i < 6; ++i) {                                                              \
            REAL s = (f)[i];                                                                       \
            _Pragma("GCC unroll 16")                                                               \
            for (int q = 0; q < i; ++q) s -= L[i][q] * z[q];                                       \
            z[i] = s;                                                                              \
        }                                                                                          \
        _Pragma("GCC unroll 16")                                                                   \
        for (int i = 5; i >= 0; --i) {                                                             \
            REAL s = z[i] * dinv[i];                                                               \
            _Pragma("GCC unroll 16")                                                               \
            for (int q = i + 1; q < 6; ++q) s -= L[q][i] * (out)[q];                               \
            (out)[i] = s;                                                                          \
        }                                                                                          \
    }

/* Per-configuration set-up shared by both kernels. */
#define BATCH_SETUP                                                                                \
    const REAL k[6] = {kse[0], kse[1], kse[2], kbt[0], kbt[1], kbt[2]};                            \
    REAL tb[NT];                                                                                   \
    _Pragma("GCC unroll 16")                                                                       \
    for (int n = 0; n < NT; ++n) tb[n] = tau[n * B + b];                                           \
    const REAL *xb = x + b * P;                                                                    \
    const int64_t ob = b * rb;

/* Newton iterations x <- x - J^-1 F in place, per configuration until its step
 *     max |dx| / max(1, max |x_new|)   (over its points and components)
 * falls below tol, at most max_iter times. The configuration's strains and routing stay in
 * cache between its iterations: memory is read and written once. step (B): the last step (NaN if
 * any new strain or correction is not finite: then the configuration stops); iters (B): the
 * iterations done. With max_iter = 1 this is one Newton step (tdcr_torch.robot._fused.inductor.newton_step). */
void tdcr_newton_solve(int64_t B, int64_t P, REAL *restrict x, const REAL *restrict tau,
                       const REAL *restrict rx, const REAL *restrict ry, const REAL *restrict rdx,
                       const REAL *restrict rdy, int64_t rb, const REAL *restrict kse,
                       const REAL *restrict kbt, double tol, int64_t max_iter, REAL *restrict step,
                       int64_t *restrict iters, int nthreads)
{
    const int64_t BP = B * P, ns = rb ? BP : P;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 16)
    for (int64_t b = 0; b < B; ++b) {
        BATCH_SETUP
        REAL *xo = x + b * P;
        REAL st = INFINITY;
        int64_t it = 0;
        while (it < max_iter) {
            REAL mdx = 0, mx = 0, chk = 0; /* chk: a NaN or inf anywhere makes the step NaN */
#pragma omp simd reduction(max : mdx, mx) reduction(+ : chk)
            for (int64_t p = 0; p < P; ++p) {
                LOCAL_EQUILIBRIUM
                REAL dx[6];
                LDL_SOLVE(F, dx)
#pragma GCC unroll 16
                for (int i = 0; i < 6; ++i) {
                    const REAL xn = xv[i] - dx[i];
                    xo[i * BP + p] = xn;
                    const REAL adx = fabs(dx[i]), axn = fabs(xn);
                    mdx = adx > mdx ? adx : mdx;
                    mx = axn > mx ? axn : mx;
                    chk += adx + axn;
                }
            }
            ++it;
            st = isfinite(chk) ? mdx / (mx > 1 ? mx : 1) : NAN;
            if (!(st >= tol)) break; /* converged, or NaN */
        }
        step[b] = st;
        iters[b] = it;
    }
}

/* out (NT, 6, B, P): dx/dtau_n = -J^-1 y_n at a solution x (implicit function theorem). */
void tdcr_strain_tangents(int64_t B, int64_t P, const REAL *restrict x, const REAL *restrict tau,
                          const REAL *restrict rx, const REAL *restrict ry, const REAL *restrict rdx,
                          const REAL *restrict rdy, int64_t rb, const REAL *restrict kse,
                          const REAL *restrict kbt, REAL *restrict out, int nthreads)
{
    const int64_t BP = B * P, ns = rb ? BP : P;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 16)
    for (int64_t b = 0; b < B; ++b) {
        BATCH_SETUP
        REAL *restrict ob_out = out + b * P;
#pragma omp simd
        for (int64_t p = 0; p < P; ++p) {
            LOCAL_EQUILIBRIUM
            (void)F;
            #pragma GCC unroll 16
            for (int n = 0; n < NT; ++n) {
                REAL ny[6], dn[6];
                #pragma GCC unroll 16
                for (int i = 0; i < 6; ++i) ny[i] = -Y[n][i];
                LDL_SOLVE(ny, dn)
                #pragma GCC unroll 16
                for (int i = 0; i < 6; ++i) ob_out[(n * 6 + i) * BP + p] = dn[i];
            }
        }
    }
}

/* Integrands of the tendon and backbone lengths: na (NT, B, P) = |a_n|, nv (B, P) = |v|. */
void tdcr_tendon_speeds(int64_t B, int64_t P, const REAL *restrict x, const REAL *restrict rx,
                        const REAL *restrict ry, const REAL *restrict rdx, const REAL *restrict rdy, int64_t rb,
                        REAL *restrict na, REAL *restrict nv, int nthreads)
{
    const int64_t BP = B * P, ns = rb ? BP : P;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 16)
    for (int64_t b = 0; b < B; ++b) {
        const REAL *xb = x + b * P;
        const int64_t ob = b * rb;
#pragma omp simd
        for (int64_t p = 0; p < P; ++p) {
            const REAL vx = xb[p], vy = xb[BP + p], vz = xb[2 * BP + p];
            const REAL ux = xb[3 * BP + p], uy = xb[4 * BP + p], uz = xb[5 * BP + p];
            nv[b * P + p] = sqrt(vx * vx + vy * vy + vz * vz);
#pragma GCC unroll 16
            for (int n = 0; n < NT; ++n) {
                const int64_t o = n * ns + ob + p;
                const REAL ax = vx - uz * ry[o] + rdx[o];
                const REAL ay = vy + uz * rx[o] + rdy[o];
                const REAL az = vz + ux * ry[o] - uy * rx[o];
                na[n * BP + b * P + p] = sqrt(ax * ax + ay * ay + az * az);
            }
        }
    }
}

/* Adjoint of the strain solve (implicit function theorem), for its backward pass: with the
 * cotangent gx (6, B, P) of the solution x, lambda = J^-1 gx per point (J symmetric), and the
 * cotangents of the inputs theta are -(dF/dtheta)^T lambda:
 *     gtau_n = -w_n . t_n,   w_n = lambda_v + lambda_u x r_n          (per point: (NT, B, P))
 * and, with want_routing, those of the routing components (per point, (NT, B, P) each):
 *     g_a = (w_n - (w_n . t_n) t_n) / |a_n|,
 *     grx, gry = -tau_n (t_n x lambda_u + g_a x u)_{x,y},   grdx, grdy = -tau_n (g_a)_{x,y}.
 * Sums over points (and over the batch for a shared routing) are left to the caller. */
/* One point of the adjoint: lambda = J^-1 gx and the tension cotangents; with WANT_ROUTING also
 * the routing components'. (A macro with a compile-time flag: a run-time branch in the point loop
 * kept gcc from vectorizing it.) */
#define ADJOINT_POINT(WANT_ROUTING)                                                                \
    LOCAL_EQUILIBRIUM                                                                              \
    (void)F;                                                                                       \
    REAL gv[6], lam[6];                                                                            \
    _Pragma("GCC unroll 16")                                                                       \
    for (int i = 0; i < 6; ++i) gv[i] = gxb[i * BP + p];                                           \
    LDL_SOLVE(gv, lam)                                                                             \
    const REAL ux = xv[3], uy = xv[4], uz = xv[5];                                                 \
    _Pragma("GCC unroll 16")                                                                       \
    for (int n = 0; n < NT; ++n) {                                                                 \
        const int64_t o = n * ns + ob + p, on = n * BP + b * P + p;                                \
        const REAL Rx = rx[o], Ry = ry[o];                                                         \
        const REAL tx = Y[n][0], ty = Y[n][1], tz = Y[n][2];                                       \
        const REAL wx = lam[0] - lam[5] * Ry, wy = lam[1] + lam[5] * Rx, wz = lam[2] + lam[3] * Ry - lam[4] * Rx; \
        const REAL wt = wx * tx + wy * ty + wz * tz;                                               \
        gtau[on] = -wt;                                                                            \
        if (WANT_ROUTING) {                                                                        \
            const REAL ax = xv[0] - uz * Ry + rdx[o], ay = xv[1] + uz * Rx + rdy[o], az = xv[2] + ux * Ry - uy * Rx; \
            const REAL inv = 1 / sqrt(ax * ax + ay * ay + az * az), t = tb[n];                     \
            const REAL gax = (wx - wt * tx) * inv, gay = (wy - wt * ty) * inv, gaz = (wz - wt * tz) * inv; \
            grx[on] = -t * (ty * lam[5] - tz * lam[4] + gay * uz - gaz * uy);                      \
            gry[on] = -t * (tz * lam[3] - tx * lam[5] + gaz * ux - gax * uz);                      \
            grdx[on] = -t * gax;                                                                   \
            grdy[on] = -t * gay;                                                                   \
        }                                                                                          \
    }

void tdcr_strain_adjoint(int64_t B, int64_t P, const REAL *restrict x, const REAL *restrict tau,
                         const REAL *restrict rx, const REAL *restrict ry, const REAL *restrict rdx,
                         const REAL *restrict rdy, int64_t rb, const REAL *restrict kse,
                         const REAL *restrict kbt, const REAL *restrict gx, REAL *restrict gtau,
                         REAL *restrict grx, REAL *restrict gry, REAL *restrict grdx, REAL *restrict grdy,
                         int want_routing, int nthreads)
{
    const int64_t BP = B * P, ns = rb ? BP : P;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 16)
    for (int64_t b = 0; b < B; ++b) {
        BATCH_SETUP
        const REAL *gxb = gx + b * P;
        if (want_routing) {
#pragma omp simd
            for (int64_t p = 0; p < P; ++p) {
                ADJOINT_POINT(1)
            }
        } else {
#pragma omp simd
            for (int64_t p = 0; p < P; ++p) {
                ADJOINT_POINT(0)
            }
        }
    }
}

/* Backward of tdcr_tendon_speeds: from the cotangents gna (NT, B, P) of |a_n| and gnv (B, P) of
 * |v|, those of the strains gx (6, B, P) and (with want_routing) of the routing components
 * (NT, B, P) each, per point. d|a| = t . da, a = (vx - uz Ry + Rdx, vy + uz Rx + Rdy, vz + ux Ry - uy Rx). */
void tdcr_tendon_speeds_backward(int64_t B, int64_t P, const REAL *restrict x, const REAL *restrict rx,
                                 const REAL *restrict ry, const REAL *restrict rdx, const REAL *restrict rdy,
                                 int64_t rb, const REAL *restrict gna, const REAL *restrict gnv, REAL *restrict gx,
                                 REAL *restrict grx, REAL *restrict gry, REAL *restrict grdx, REAL *restrict grdy,
                                 int want_routing, int nthreads)
{
    const int64_t BP = B * P, ns = rb ? BP : P;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 16)
    for (int64_t b = 0; b < B; ++b) {
        const REAL *xb = x + b * P;
        REAL *gxb = gx + b * P;
        const int64_t ob = b * rb;
#pragma omp simd
        for (int64_t p = 0; p < P; ++p) {
            const REAL vx = xb[p], vy = xb[BP + p], vz = xb[2 * BP + p];
            const REAL ux = xb[3 * BP + p], uy = xb[4 * BP + p], uz = xb[5 * BP + p];
            const REAL nv = sqrt(vx * vx + vy * vy + vz * vz), cv = gnv[b * P + p] / nv;
            REAL g0 = cv * vx, g1 = cv * vy, g2 = cv * vz, g3 = 0, g4 = 0, g5 = 0;
#pragma GCC unroll 16
            for (int n = 0; n < NT; ++n) {
                const int64_t o = n * ns + ob + p, on = n * BP + b * P + p;
                const REAL Rx = rx[o], Ry = ry[o];
                const REAL ax = vx - uz * Ry + rdx[o], ay = vy + uz * Rx + rdy[o], az = vz + ux * Ry - uy * Rx;
                const REAL c = gna[on] / sqrt(ax * ax + ay * ay + az * az);
                const REAL tx = c * ax, ty = c * ay, tz = c * az; /* gna t */
                g0 += tx; g1 += ty; g2 += tz;
                g3 += tz * Ry; g4 -= tz * Rx; g5 += ty * Rx - tx * Ry;
                if (want_routing) {
                    grx[on] = uz * ty - uy * tz;
                    gry[on] = ux * tz - uz * tx;
                    grdx[on] = tx;
                    grdy[on] = ty;
                }
            }
            gxb[p] = g0; gxb[BP + p] = g1; gxb[2 * BP + p] = g2;
            gxb[3 * BP + p] = g3; gxb[4 * BP + p] = g4; gxb[5 * BP + p] = g5;
        }
    }
}
