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

void tdcr_routing(int64_t B, int64_t P, int64_t N, int64_t KC, const REAL *restrict s, const REAL *restrict theta_c,
                  const REAL *restrict dist_c, REAL *restrict rx, REAL *restrict ry, REAL *restrict rdx,
                  REAL *restrict rdy, int nthreads)
{
    const int64_t BP = B * P;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 16)
    for (int64_t b = 0; b < B; ++b) {
        for (int64_t n = 0; n < N; ++n) {
            const REAL *tc = theta_c + n * KC, *dc = dist_c + n * KC;
            const int64_t o = n * BP + b * P;
            for (int64_t p = 0; p < P; ++p) {
                const REAL x = s[b * P + p];
                REAL th = tc[KC - 1], th1 = 0, D = dc[KC - 1], D1 = 0;
                for (int64_t k = KC - 2; k >= 0; --k) { /* Horner with the derivative */
                    th1 = th1 * x + th;
                    th = th * x + tc[k];
                    D1 = D1 * x + D;
                    D = D * x + dc[k];
                }
                const double sn = sin((double)th), cs = cos((double)th);
                rx[o + p] = D * (REAL)sn;
                ry[o + p] = D * (REAL)cs;
                rdx[o + p] = D1 * (REAL)sn + D * th1 * (REAL)cs;
                rdy[o + p] = D1 * (REAL)cs - D * th1 * (REAL)sn;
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
        for (int64_t p = 0; p < P; ++p) gs[b * P + p] = 0;
        for (int64_t n = 0; n < N; ++n) {
            const REAL *tc = theta_c + n * KC, *dc = dist_c + n * KC;
            const int64_t o = n * BP + b * P;
            for (int64_t p = 0; p < P; ++p) {
                const REAL x = s[b * P + p];
                REAL th = tc[KC - 1], th1 = 0, th2 = 0, D = dc[KC - 1], D1 = 0, D2 = 0;
                for (int64_t k = KC - 2; k >= 0; --k) { /* Horner with two derivatives (th2, D2: half of f'') */
                    th2 = th2 * x + th1; th1 = th1 * x + th; th = th * x + tc[k];
                    D2 = D2 * x + D1; D1 = D1 * x + D; D = D * x + dc[k];
                }
                th2 *= 2; D2 *= 2;
                const double sn = sin((double)th), cs = cos((double)th);
                const REAL rdx = D1 * (REAL)sn + D * th1 * (REAL)cs, rdy = D1 * (REAL)cs - D * th1 * (REAL)sn;
                const REAL k1 = 2 * D1 * th1 + D * th2, k2 = D2 - D * th1 * th1;
                const REAL rddx = k2 * (REAL)sn + k1 * (REAL)cs, rddy = k2 * (REAL)cs - k1 * (REAL)sn;
                gs[b * P + p] += g[o + p] * rdx + g[NBP + o + p] * rdy + g[2 * NBP + o + p] * rddx +
                                 g[3 * NBP + o + p] * rddy;
            }
        }
    }
}
