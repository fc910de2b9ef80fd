/* Tendon routing in the kernel layout (tdcr_torch.robot.routing.routing, then
 * tdcr_torch.robot._fused.inductor.routing_soa): r_n(s) = D_n(s) [sin th_n(s), cos th_n(s), 0] and
 * r_n' = D_n' [sin, cos, 0] + D_n th_n' [cos, -sin, 0] at material arc lengths s.
 *
 * Compiled at run time by tdcr_torch/robot/native.py with -DREAL=double|float; called through
 * ctypes. Polynomials lowest order first, zero-padded to KC coefficients.
 *
 *   s (B, P) (m); theta_c, dist_c (N, KC); out rx, ry, rdx, rdy (N, B, P).
 */
#include <math.h>
#include <stdint.h>

#ifndef REAL
#define REAL double
#endif

/* sin and cos of x (|x| < SC_LIMIT) in a form the compiler vectorizes along the points (libm's
 * sincos is one call per value): x = j pi/2 + r by Cody-Waite reduction in three parts (the
 * first exact for |j| < 2^20), fdlibm's kernels on |r| <= pi/4, the quadrant by selection. Within
 * 2 ulp of libm, absolute error <= 1.2e-16 (checked on 2e7 values up to |x| = 1e6); the callers
 * use libm where |x| is larger or not finite. */
#define SC_LIMIT 1.0e6
static inline void sincos_lanes(double x, double *sn, double *cs)
{
    const double PIO2_1 = 1.57079632673412561417e+00, PIO2_2 = 6.07710050630396597660e-11,
                 PIO2_3 = 2.02226624871116645580e-21, INVPIO2 = 6.36619772367581382433e-01;
    const double jf = nearbyint(x * INVPIO2);
    const double r = ((x - jf * PIO2_1) - jf * PIO2_2) - jf * PIO2_3, z = r * r;
    const double ps = -1.66666666666666324348e-01 +
                      z * (8.33333333332248946124e-03 +
                           z * (-1.98412698298579493134e-04 +
                                z * (2.75573137070700676789e-06 +
                                     z * (-2.50507602534068634195e-08 + z * 1.58969099521155010221e-10))));
    const double pc = z * (4.16666666666666019037e-02 +
                           z * (-1.38888888888741095749e-03 +
                                z * (2.48015872894767294178e-05 +
                                     z * (-2.75573143513906633035e-07 +
                                          z * (2.08757232129817482790e-09 + z * -1.13596475577881948265e-11)))));
    const double s = r + r * z * ps, hz = 0.5 * z, w = 1.0 - hz, c = w + (((1.0 - w) - hz) + z * pc);
    const int q = (int)jf & 3;
    *sn = q == 0 ? s : q == 1 ? c : q == 2 ? -s : -c;
    *cs = q == 0 ? c : q == 1 ? -s : q == 2 ? -c : s;
}

#define RCH 64 /* points per chunk: the polynomials and the angles' sines staged in arrays */

/* th (and th', th''/2 where t2), D (D', D''/2) at the chunk's points x[0..n) by Horner, the
 * coefficients outermost so each update runs along the points */
static inline void horner_chunk(const REAL *restrict x, int64_t n, const REAL *restrict tc, const REAL *restrict dc,
                                int64_t KC, int second, double *restrict th, double *restrict th1, double *restrict th2,
                                double *restrict D, double *restrict D1, double *restrict D2)
{
    for (int64_t p = 0; p < n; ++p) {
        th[p] = tc[KC - 1]; th1[p] = 0; th2[p] = 0;
        D[p] = dc[KC - 1]; D1[p] = 0; D2[p] = 0;
    }
    for (int64_t k = KC - 2; k >= 0; --k) {
        const double a = tc[k], d = dc[k];
        if (second)
#pragma omp simd
            for (int64_t p = 0; p < n; ++p) {
                th2[p] = th2[p] * x[p] + th1[p]; D2[p] = D2[p] * x[p] + D1[p];
            }
#pragma omp simd
        for (int64_t p = 0; p < n; ++p) {
            th1[p] = th1[p] * x[p] + th[p]; th[p] = th[p] * x[p] + a;
            D1[p] = D1[p] * x[p] + D[p]; D[p] = D[p] * x[p] + d;
        }
    }
}

/* sn, cs of th[0..n): sincos_lanes along the points, libm for any beyond its range */
static inline void trig_chunk(const double *restrict th, int64_t n, double *restrict sn, double *restrict cs)
{
    int wide = 0;
#pragma omp simd reduction(| : wide)
    for (int64_t p = 0; p < n; ++p) {
        sincos_lanes(th[p], sn + p, cs + p);
        wide |= !(fabs(th[p]) < SC_LIMIT);
    }
    for (int64_t p = 0; wide && p < n; ++p)
        if (!(fabs(th[p]) < SC_LIMIT)) {
            sn[p] = sin(th[p]);
            cs[p] = cos(th[p]);
        }
}

/* The chunk's staged values at its points x[0..n): th, th', th''/2 (where second), D, D', D''/2
 * and the angles' sines and cosines: what both kernels below combine */
typedef struct {
    double th[RCH], th1[RCH], th2[RCH], D[RCH], D1[RCH], D2[RCH], sn[RCH], cs[RCH];
} Chunk;

static inline void chunk_at(const REAL *restrict x, int64_t n, const REAL *restrict tc, const REAL *restrict dc,
                            int64_t KC, int second, Chunk *c)
{
    horner_chunk(x, n, tc, dc, KC, second, c->th, c->th1, c->th2, c->D, c->D1, c->D2);
    trig_chunk(c->th, n, c->sn, c->cs);
}

void tdcr_routing(int64_t B, int64_t P, int64_t N, int64_t KC, const REAL *restrict s, const REAL *restrict theta_c,
                  const REAL *restrict dist_c, REAL *restrict rx, REAL *restrict ry, REAL *restrict rdx,
                  REAL *restrict rdy, int nthreads)
{
    const int64_t BP = B * P;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 16)
    for (int64_t b = 0; b < B; ++b) {
        Chunk c;
        const double *th1 = c.th1, *D = c.D, *D1 = c.D1, *sn = c.sn, *cs = c.cs;
        for (int64_t n = 0; n < N; ++n)
            for (int64_t p0 = 0; p0 < P; p0 += RCH) {
                const int64_t m = P - p0 < RCH ? P - p0 : RCH, o = n * BP + b * P + p0;
                chunk_at(s + b * P + p0, m, theta_c + n * KC, dist_c + n * KC, KC, 0, &c);
#pragma omp simd
                for (int64_t p = 0; p < m; ++p) {
                    rx[o + p] = (REAL)(D[p] * sn[p]);
                    ry[o + p] = (REAL)(D[p] * cs[p]);
                    rdx[o + p] = (REAL)(D1[p] * sn[p] + D[p] * th1[p] * cs[p]);
                    rdy[o + p] = (REAL)(D1[p] * cs[p] - D[p] * th1[p] * sn[p]);
                }
            }
    }
}

/* Backward of tdcr_routing with respect to s: gs (B, P) = sum_n g . d(rx, ry, rdx, rdy)/ds with
 * g (4, N, B, P) the outputs' cotangents; d r/ds = r', d r'/ds = r'' =
 * D'' [sin, cos] + (2 D' th' + D th'') [cos, -sin] - D th'^2 [sin, cos]. */
void tdcr_routing_backward(int64_t B, int64_t P, int64_t N, int64_t KC, const REAL *restrict s,
                           const REAL *restrict theta_c, const REAL *restrict dist_c, const REAL *restrict g,
                           REAL *restrict gs, int nthreads)
{
    const int64_t BP = B * P, NBP = N * BP;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 16)
    for (int64_t b = 0; b < B; ++b) {
        Chunk c;
        const double *th1 = c.th1, *th2 = c.th2, *D = c.D, *D1 = c.D1, *D2 = c.D2, *sn = c.sn, *cs = c.cs;
        for (int64_t p = 0; p < P; ++p) gs[b * P + p] = 0;
        for (int64_t n = 0; n < N; ++n)
            for (int64_t p0 = 0; p0 < P; p0 += RCH) {
                const int64_t m = P - p0 < RCH ? P - p0 : RCH, o = n * BP + b * P + p0;
                chunk_at(s + b * P + p0, m, theta_c + n * KC, dist_c + n * KC, KC, 1, &c);
#pragma omp simd
                for (int64_t p = 0; p < m; ++p) {
                    const double t1 = th1[p], t2 = 2 * th2[p], d0 = D[p], d1 = D1[p], d2 = 2 * D2[p];
                    const double rdx = d1 * sn[p] + d0 * t1 * cs[p], rdy = d1 * cs[p] - d0 * t1 * sn[p];
                    const double k1 = 2 * d1 * t1 + d0 * t2, k2 = d2 - d0 * t1 * t1;
                    const double rddx = k2 * sn[p] + k1 * cs[p], rddy = k2 * cs[p] - k1 * sn[p];
                    gs[b * P + p0 + p] += (REAL)(g[o + p] * rdx + g[NBP + o + p] * rdy + g[2 * NBP + o + p] * rddx +
                                                 g[3 * NBP + o + p] * rddy);
                }
            }
    }
}
