/* Discrete Frechet distance (Eiter & Mannila 1994) of a batch of polyline pairs, the same
 * dynamic programme as tdcr_torch.evaluation.frechet's torch form:
 *
 *   C[i, j] = max(|P_i - Q_j|, min(C[i-1, j], C[i-1, j-1], C[i, j-1]))
 *
 * one row of C at a time (O(m) memory per pair), distances computed on the fly. Pairs may have
 * different lengths: pair b uses the first np[b] points of P[b] and nq[b] of Q[b] (padded
 * arrays). OpenMP threads split the pairs. Float64.
 *
 *   P (B, N, d), Q (B, M, d) row-major; np, nq (B); out (B).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

static double pair(const double *restrict P, int64_t n, const double *restrict Q, int64_t m, int64_t d,
                   double *restrict row)
{
    for (int64_t i = 0; i < n; ++i) {
        const double *p = P + i * d;
        double diag = 0.0; /* C[i-1, j-1] */
        for (int64_t j = 0; j < m; ++j) {
            const double *q = Q + j * d;
            double s = 0.0;
            for (int64_t k = 0; k < d; ++k) {
                const double e = p[k] - q[k];
                s += e * e;
            }
            const double dist = sqrt(s);
            double c;
            if (i == 0 && j == 0) c = dist;
            else if (i == 0) c = fmax(dist, row[j - 1]);
            else if (j == 0) c = fmax(dist, row[0]);
            else c = fmax(dist, fmin(fmin(row[j], diag), row[j - 1]));
            diag = row[j];
            row[j] = c;
        }
    }
    return row[m - 1];
}

void tdcr_frechet(int64_t B, int64_t N, int64_t M, int64_t d, const double *restrict P, const int64_t *restrict np,
                  const double *restrict Q, const int64_t *restrict nq, double *restrict out, int nthreads)
{
#pragma omp parallel num_threads(nthreads)
    {
        double *row = malloc((size_t)(M > 0 ? M : 1) * sizeof(double));
#pragma omp for schedule(dynamic, 8)
        for (int64_t b = 0; b < B; ++b)
            out[b] = row ? pair(P + b * N * d, np[b], Q + b * M * d, nq[b], d, row) : NAN;
        free(row);
    }
}
