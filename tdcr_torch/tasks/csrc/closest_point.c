/* Closest point on a triangle mesh, brute force over the triangles (Ericson, Real-Time Collision
 * Detection 5.1.5), the same arithmetic and region priority as
 * tdcr_torch.tasks.geometry._closest_on_triangles, fused: per query point one pass over the
 * triangles (vectorized: every region's candidate is computed and selected without branches),
 * then the first triangle at the smallest distance. OpenMP threads split the query points.
 *
 * Compiled at run time by tdcr_torch/utils/cbuild.py; called through ctypes. Float64.
 *
 *   p (P, 3) query points; a, b, c (3, F) triangle corners (component-major);
 *   out q (P, 3) closest points, idx (P) triangle index.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define EPS 1e-300

/* candidate closest point on triangle f for x, written to (q0, q1, q2) */
#define CANDIDATE(f)                                                                               \
    const double ax_ = a[f], ay_ = a[F + f], az_ = a[2 * F + f];                                   \
    const double bx_ = b[f], by_ = b[F + f], bz_ = b[2 * F + f];                                   \
    const double cx_ = c[f], cy_ = c[F + f], cz_ = c[2 * F + f];                                   \
    const double abx = bx_ - ax_, aby = by_ - ay_, abz = bz_ - az_;                                \
    const double acx = cx_ - ax_, acy = cy_ - ay_, acz = cz_ - az_;                                \
    const double d1 = abx * (x0 - ax_) + aby * (x1 - ay_) + abz * (x2 - az_);                     \
    const double d2 = acx * (x0 - ax_) + acy * (x1 - ay_) + acz * (x2 - az_);                     \
    const double d3 = abx * (x0 - bx_) + aby * (x1 - by_) + abz * (x2 - bz_);                     \
    const double d4 = acx * (x0 - bx_) + acy * (x1 - by_) + acz * (x2 - bz_);                     \
    const double d5 = abx * (x0 - cx_) + aby * (x1 - cy_) + abz * (x2 - cz_);                     \
    const double d6 = acx * (x0 - cx_) + acy * (x1 - cy_) + acz * (x2 - cz_);                     \
    const double va = d3 * d6 - d5 * d4, vb = d5 * d2 - d1 * d6, vc = d1 * d4 - d3 * d2;           \
    double den = va + vb + vc;                                                                     \
    den = fabs(den) < EPS ? EPS : den;                                                             \
    const double v = vb / den, w = vc / den;                                                       \
    double q0 = ax_ + abx * v + acx * w, q1 = ay_ + aby * v + acy * w, q2 = az_ + abz * v + acz * w; \
    {                                                                                              \
        const double e43 = d4 - d3, e56 = d5 - d6, s = e43 + e56;                                  \
        const double t = e43 / (s > EPS ? s : EPS);                                                \
        const int m = (va <= 0) & (e43 >= 0) & (e56 >= 0);                                         \
        q0 = m ? bx_ + (cx_ - bx_) * t : q0; q1 = m ? by_ + (cy_ - by_) * t : q1;                  \
        q2 = m ? bz_ + (cz_ - bz_) * t : q2;                                                       \
    }                                                                                              \
    {                                                                                              \
        const double s = d2 - d6, t = d2 / (s > EPS ? s : EPS);                                    \
        const int m = (vb <= 0) & (d2 >= 0) & (d6 <= 0);                                           \
        q0 = m ? ax_ + acx * t : q0; q1 = m ? ay_ + acy * t : q1; q2 = m ? az_ + acz * t : q2;     \
    }                                                                                              \
    {                                                                                              \
        const double s = d1 - d3, t = d1 / (s > EPS ? s : EPS);                                    \
        const int m = (vc <= 0) & (d1 >= 0) & (d3 <= 0);                                           \
        q0 = m ? ax_ + abx * t : q0; q1 = m ? ay_ + aby * t : q1; q2 = m ? az_ + abz * t : q2;     \
    }                                                                                              \
    {                                                                                              \
        const int mc = (d6 >= 0) & (d5 <= d6), mb = (d3 >= 0) & (d4 <= d3), ma = (d1 <= 0) & (d2 <= 0); \
        q0 = mc ? cx_ : q0; q1 = mc ? cy_ : q1; q2 = mc ? cz_ : q2;                                \
        q0 = mb ? bx_ : q0; q1 = mb ? by_ : q1; q2 = mb ? bz_ : q2;                                \
        q0 = ma ? ax_ : q0; q1 = ma ? ay_ : q1; q2 = ma ? az_ : q2;                                \
    }

void tdcr_closest_point(int64_t P, int64_t F, const double *restrict p, const double *restrict a,
                        const double *restrict b, const double *restrict c, double *restrict q,
                        int64_t *restrict idx, int nthreads)
{
#pragma omp parallel num_threads(nthreads)
    {
        double *dist = malloc((size_t)F * sizeof(double));
#pragma omp for schedule(static)
        for (int64_t i = 0; i < P; ++i) {
            const double x0 = p[3 * i], x1 = p[3 * i + 1], x2 = p[3 * i + 2];
            int64_t best = 0;
            if (dist) {
#pragma omp simd
                for (int64_t f = 0; f < F; ++f) {
                    CANDIDATE(f)
                    const double e0 = q0 - x0, e1 = q1 - x1, e2 = q2 - x2;
                    dist[f] = sqrt(e0 * e0 + e1 * e1 + e2 * e2);
                }
                for (int64_t f = 1; f < F; ++f) /* first minimum, as torch.argmin */
                    if (dist[f] < dist[best]) best = f;
            } else { /* no scratch memory: one pass, scalar */
                double bd = INFINITY;
                for (int64_t f = 0; f < F; ++f) {
                    CANDIDATE(f)
                    const double e0 = q0 - x0, e1 = q1 - x1, e2 = q2 - x2;
                    const double d = sqrt(e0 * e0 + e1 * e1 + e2 * e2);
                    if (d < bd) { bd = d; best = f; }
                }
            }
            {
                CANDIDATE(best)
                q[3 * i] = q0; q[3 * i + 1] = q1; q[3 * i + 2] = q2;
            }
            idx[i] = best;
        }
        free(dist);
    }
}

/* The same query restricted to the triangles near a seed point per query: triangle f is a
 * candidate for query i only if its bounding sphere (centre fc, radius fr) comes within r[i] of
 * seed[i]. A continuous surface walk passes the previous foot point as the seed, so a point never
 * jumps to a far part of the surface that happens to be about as close (a fold, the other wall of
 * a thin cavity). Where no triangle is a candidate the query falls back to all triangles.
 *
 *   seed (P, 3); r (P); fc (3, F) component-major; fr (F).
 */
static int64_t near_one(int64_t F, double x0, double x1, double x2, double s0, double s1, double s2, double ri,
                        const double *restrict a, const double *restrict b, const double *restrict c,
                        const double *restrict fc, const double *restrict fr, double *restrict out)
{
    int64_t best = -1;
    double bd = INFINITY;
    for (int pass = 0; pass < 2 && best < 0; ++pass) {
        for (int64_t f = 0; f < F; ++f) {
            if (pass == 0) {
                const double g0 = fc[f] - s0, g1 = fc[F + f] - s1, g2 = fc[2 * F + f] - s2;
                if (sqrt(g0 * g0 + g1 * g1 + g2 * g2) - fr[f] > ri) continue;
            }
            CANDIDATE(f)
            const double e0 = q0 - x0, e1 = q1 - x1, e2 = q2 - x2;
            const double d = sqrt(e0 * e0 + e1 * e1 + e2 * e2);
            if (d < bd) { bd = d; best = f; } /* first minimum, as torch.argmin */
        }
    }
    {
        CANDIDATE(best)
        out[0] = q0; out[1] = q1; out[2] = q2;
    }
    return best;
}

void tdcr_closest_point_near(int64_t P, int64_t F, const double *restrict p, const double *restrict seed,
                             const double *restrict r, const double *restrict a, const double *restrict b,
                             const double *restrict c, const double *restrict fc, const double *restrict fr,
                             double *restrict q, int64_t *restrict idx, int nthreads)
{
#pragma omp parallel for schedule(static) num_threads(nthreads)
    for (int64_t i = 0; i < P; ++i)
        idx[i] = near_one(F, p[3 * i], p[3 * i + 1], p[3 * i + 2], seed[3 * i], seed[3 * i + 1], seed[3 * i + 2],
                          r[i], a, b, c, fc, fr, q + 3 * i);
}

/* Follow a polyline along the surface: point i is projected near the foot point of point i - 1
 * (within twice its distance from it, plus 1e-4 m), point 0 near seed0 within r0. Sequential. */
/* The seed of the walk's point i (the previous foot point, seed0 for the first) and its search
 * radius (twice the point's distance from it plus 1e-4 m; r0 for the first). */
static inline const double *walk_seed(int64_t i, const double *restrict p, const double *restrict q,
                                      const double *restrict seed0, double r0, double *restrict ri)
{
    if (!i) {
        *ri = r0;
        return seed0;
    }
    const double *s = q + 3 * (i - 1);
    const double e0 = p[3 * i] - s[0], e1 = p[3 * i + 1] - s[1], e2 = p[3 * i + 2] - s[2];
    *ri = 2 * sqrt(e0 * e0 + e1 * e1 + e2 * e2) + 1e-4;
    return s;
}

void tdcr_follow(int64_t P, int64_t F, const double *restrict p, const double *restrict seed0, double r0,
                 const double *restrict a, const double *restrict b, const double *restrict c,
                 const double *restrict fc, const double *restrict fr, double *restrict q, int64_t *restrict idx)
{
    for (int64_t i = 0; i < P; ++i) {
        double ri;
        const double *s = walk_seed(i, p, q, seed0, r0, &ri);
        idx[i] = near_one(F, p[3 * i], p[3 * i + 1], p[3 * i + 2], s[0], s[1], s[2], ri, a, b, c, fc, fr, q + 3 * i);
    }
}

/* tdcr_follow on a mesh whose triangles are grouped into leaves (tdcr_closest_point_clustered's
 * layout): a, b, c (3, F), fc (3, F), fr (F) in the clustered order, order (F) the original index
 * of each; leaf l holds start[l] .. start[l + 1] - 1, and its sphere (lc (3, L), lr (L)) holds the
 * bounding spheres of its triangles, so a leaf farther than r from the seed holds no candidate.
 * The same candidates, the same arithmetic per triangle and the same tie-break (the first
 * triangle in the original order) as tdcr_follow: the same foot points and triangles (original
 * indices), without visiting every triangle's sphere. */
static int64_t near_one_clustered(int64_t F, double x0, double x1, double x2, double s0, double s1, double s2,
                                  double ri, const double *restrict a, const double *restrict b,
                                  const double *restrict c, int64_t L, const int64_t *restrict start,
                                  const double *restrict lc, const double *restrict lr, const double *restrict fc,
                                  const double *restrict fr, const int64_t *restrict order, double *restrict out)
{
    int64_t best = -1;
    double bd = INFINITY;
    for (int64_t l = 0; l < L; ++l) {
        const double h0 = lc[l] - s0, h1 = lc[L + l] - s1, h2 = lc[2 * L + l] - s2;
        if (sqrt(h0 * h0 + h1 * h1 + h2 * h2) - lr[l] > ri) continue;
        for (int64_t f = start[l]; f < start[l + 1]; ++f) {
            const double g0 = fc[f] - s0, g1 = fc[F + f] - s1, g2 = fc[2 * F + f] - s2;
            if (sqrt(g0 * g0 + g1 * g1 + g2 * g2) - fr[f] > ri) continue;
            CANDIDATE(f)
            const double e0 = q0 - x0, e1 = q1 - x1, e2 = q2 - x2;
            const double d = sqrt(e0 * e0 + e1 * e1 + e2 * e2);
            if (d < bd || (d == bd && order[f] < order[best])) { bd = d; best = f; }
        }
    }
    if (best < 0) { /* no candidate: every triangle */
        for (int64_t f = 0; f < F; ++f) {
            CANDIDATE(f)
            const double e0 = q0 - x0, e1 = q1 - x1, e2 = q2 - x2;
            const double d = sqrt(e0 * e0 + e1 * e1 + e2 * e2);
            if (d < bd || (d == bd && order[f] < order[best])) { bd = d; best = f; }
        }
    }
    {
        CANDIDATE(best)
        out[0] = q0; out[1] = q1; out[2] = q2;
    }
    return order[best];
}

void tdcr_follow_clustered(int64_t P, int64_t F, const double *restrict p, const double *restrict seed0, double r0,
                           const double *restrict a, const double *restrict b, const double *restrict c, int64_t L,
                           const int64_t *restrict start, const double *restrict lc, const double *restrict lr,
                           const double *restrict fc, const double *restrict fr, const int64_t *restrict order,
                           double *restrict q, int64_t *restrict idx)
{
    for (int64_t i = 0; i < P; ++i) {
        double ri;
        const double *s = walk_seed(i, p, q, seed0, r0, &ri);
        idx[i] = near_one_clustered(F, p[3 * i], p[3 * i + 1], p[3 * i + 2], s[0], s[1], s[2], ri, a, b, c, L, start,
                                    lc, lr, fc, fr, order, q + 3 * i);
    }
}

/* Half the solid angle of triangle f seen from x (van Oosterom & Strackee 1983). */
static inline double half_solid_angle(int64_t F, int64_t f, const double *restrict a, const double *restrict b,
                                      const double *restrict c, double x0, double x1, double x2)
{
    const double ax = a[f] - x0, ay = a[F + f] - x1, az = a[2 * F + f] - x2;
    const double bx = b[f] - x0, by = b[F + f] - x1, bz = b[2 * F + f] - x2;
    const double cx = c[f] - x0, cy = c[F + f] - x1, cz = c[2 * F + f] - x2;
    const double la = sqrt(ax * ax + ay * ay + az * az), lb = sqrt(bx * bx + by * by + bz * bz);
    const double lc = sqrt(cx * cx + cy * cy + cz * cz);
    const double num = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx);
    const double den = la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (ax * cx + ay * cy + az * cz) * lb
                       + (bx * cx + by * cy + bz * cz) * la;
    return atan2(num, den);
}

/* Generalized winding number (Jacobson et al. 2013) of each query point with respect to the
 * triangles: the solid angles (van Oosterom & Strackee 1983) summed over the triangles, / 4 pi.
 * 1 inside a closed positively-wound mesh, 0 outside, about 1/2 on the surface; an open mesh
 * gives a smooth fraction (> 1/2 counts as inside). The same arithmetic as
 * tdcr_torch.tasks.geometry.TriangleMesh.winding_number(native=False). */
void tdcr_winding_number(int64_t P, int64_t F, const double *restrict p, const double *restrict a,
                         const double *restrict b, const double *restrict c, double *restrict out, int nthreads)
{
#pragma omp parallel for schedule(dynamic, 16) num_threads(nthreads)
    for (int64_t i = 0; i < P; ++i) {
        const double x0 = p[3 * i], x1 = p[3 * i + 1], x2 = p[3 * i + 2];
        double sum = 0.0;
#pragma omp simd reduction(+ : sum)
        for (int64_t f = 0; f < F; ++f) {
            sum += half_solid_angle(F, f, a, b, c, x0, x1, x2);
        }
        out[i] = sum / 6.283185307179586; /* 2 pi: each atan2 is half a solid angle */
    }
}

/* The two queries on a mesh whose triangles are grouped into spatial clusters (leaves of a
 * median split, tdcr_torch.tasks.geometry.TriangleMesh._clusters): leaf l holds the triangles
 * start[l] .. start[l + 1] - 1 (corners a, b, c in that order), inside the sphere of centre lc
 * (3, L, component-major) and radius lr (L); lA (3, L) is the leaf's vector area (half the sum of
 * (b - a) x (c - a)).
 *
 * Closest point, exact: a leaf whose sphere lies farther than the best distance so far cannot hold
 * a closer triangle and is skipped; the search starts at the leaf nearest the point. The same
 * closest distance as tdcr_closest_point (ties between triangles at exactly the same distance may
 * pick another of them); idx is the triangle's position in the clustered order. */
void tdcr_closest_point_clustered(int64_t P, int64_t F, const double *restrict p, const double *restrict a,
                                  const double *restrict b, const double *restrict c, int64_t L,
                                  const int64_t *restrict start, const double *restrict lc,
                                  const double *restrict lr, double *restrict q, int64_t *restrict idx,
                                  int nthreads)
{
#pragma omp parallel num_threads(nthreads)
    {
        double *lb = malloc((size_t)L * sizeof(double));
#pragma omp for schedule(dynamic, 8)
        for (int64_t i = 0; i < P; ++i) {
            const double x0 = p[3 * i], x1 = p[3 * i + 1], x2 = p[3 * i + 2];
            int64_t first = 0;
            double lbmin = INFINITY;
            for (int64_t l = 0; l < L; ++l) {
                const double e0 = lc[l] - x0, e1 = lc[L + l] - x1, e2 = lc[2 * L + l] - x2;
                double d = sqrt(e0 * e0 + e1 * e1 + e2 * e2) - lr[l];
                d = d > 0 ? d : 0;
                if (lb) lb[l] = d;
                if (d < lbmin) { lbmin = d; first = l; }
            }
            double bd = INFINITY;
            int64_t best = 0;
            for (int64_t k = -1; k < L; ++k) {
                const int64_t l = k < 0 ? first : k;
                if (k == first) continue;
                if (lb && lb[l] > bd) continue;
                for (int64_t f = start[l]; f < start[l + 1]; ++f) {
                    CANDIDATE(f)
                    const double e0 = q0 - x0, e1 = q1 - x1, e2 = q2 - x2;
                    const double d = sqrt(e0 * e0 + e1 * e1 + e2 * e2);
                    if (d < bd || (d == bd && f < best)) { bd = d; best = f; }
                }
            }
            {
                CANDIDATE(best)
                q[3 * i] = q0; q[3 * i + 1] = q1; q[3 * i + 2] = q2;
            }
            idx[i] = best;
        }
        free(lb);
    }
}

/* Generalized winding number with far leaves by their dipole term (Barill et al. 2018, "Fast
 * winding numbers for soups and clouds", first order): a leaf whose centre lies farther than
 * beta times its radius contributes lA . (lc - x) / (4 pi |lc - x|^3); nearer leaves are summed
 * exactly, triangle by triangle, as in tdcr_winding_number. */
void tdcr_winding_number_clustered(int64_t P, int64_t F, const double *restrict p, const double *restrict a,
                                   const double *restrict b, const double *restrict c, int64_t L,
                                   const int64_t *restrict start, const double *restrict lc,
                                   const double *restrict lr, const double *restrict lA, double beta,
                                   double *restrict out, int nthreads)
{
#pragma omp parallel for schedule(dynamic, 8) num_threads(nthreads)
    for (int64_t i = 0; i < P; ++i) {
        const double x0 = p[3 * i], x1 = p[3 * i + 1], x2 = p[3 * i + 2];
        double far = 0.0, sum = 0.0;
        for (int64_t l = 0; l < L; ++l) {
            const double e0 = lc[l] - x0, e1 = lc[L + l] - x1, e2 = lc[2 * L + l] - x2;
            const double d2 = e0 * e0 + e1 * e1 + e2 * e2, d = sqrt(d2);
            if (d > beta * lr[l]) {
                far += (lA[l] * e0 + lA[L + l] * e1 + lA[2 * L + l] * e2) / (d2 * d);
                continue;
            }
            for (int64_t f = start[l]; f < start[l + 1]; ++f) {
                sum += half_solid_angle(F, f, a, b, c, x0, x1, x2);
            }
        }
        out[i] = sum / 6.283185307179586 + far / 12.566370614359172; /* 2 pi per atan2; 4 pi per solid angle */
    }
}
