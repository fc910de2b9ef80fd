/* One target's damped least-squares solve in one call (tdcr_lm_one): the loop of
 * tdcr_torch.robot.ik._lm_one with its step tdcr_torch.robot.ik._lm_step_host, on the FK and tip
 * Jacobian of fk.c's tdcr_fk_forward, with no return to Python between the trials. The same
 * operations in the same order as those host-float functions (IEEE double, no contraction into
 * fused multiply-adds: the pragma below for clang, -std=c11 for GCC), so the solution is theirs
 * to the last bit (tests/test_ik.py).
 *
 * Included at the end of fk.c (one translation unit, one library); called for REAL = double only
 * (the host step is float64).
 *
 * Arguments:
 *   lay, cst, fk_tol, fk_max_iter   the FK plan and its Newton settings (as tdcr_fk_forward)
 *   x (3)          the target (m)
 *   q (NQ)         in: the start; out: the solution
 *   tip (3), J (3, NQ)  in: at the start when have_start (else computed); out: at the solution
 *   lo, hi (NQ)    the bounds; rot: beta (the last variable) is wrapped, never frozen
 *   tol, max_iter, lam0   the solve's tolerance (m), trial limit and initial damping
 *   set0, set1     two sets of FK outputs, each Rs (S, 3, 3), ps (S, 3), xo (S, 6), len (N),
 *                  bb, step, s, sig (S; with insertion) in one REAL array of 20 S + N + 2
 *                  entries, and conv0, conv1 (1 byte each), iters0, iters1 (int64)
 *   err (1), iters (1)  out: the error at the solution (m) and the trials taken
 * Returns the set (0 or 1) holding the FK at the solution, 2 when no FK at it was evaluated
 * (a start was given and no trial accepted), -1 when a step's system was exactly singular (the
 * caller runs its own loop, whose tensor step reports it; nothing was written), -2 when a work
 * array could not be allocated, -3 when NQ exceeds LM_MAXQ. */
#ifdef __clang__
#pragma STDC FP_CONTRACT OFF
#endif
#include <math.h>

#define LM_MAXQ 16
#define LM_PI 3.141592653589793238462643383279502884 /* math.pi once rounded */

/* Python's float modulo (floored, the sign of the divisor) */
static REAL py_mod(REAL x, REAL y)
{
    REAL m = fmod(x, y);
    if (m != 0.0) {
        if ((y < 0) != (m < 0)) m += y;
    } else {
        m = copysign(0.0, y);
    }
    return m;
}

/* _lm_step_host: 0 with out written, 1 for an exactly singular system */
static int lm_step(int64_t n, const REAL *q, const REAL *J, const REAL *e, REAL lam, const REAL *lo,
                   const REAL *hi, int rot, REAL *out)
{
    REAL g[LM_MAXQ], Jf[3][LM_MAXQ], A[LM_MAXQ][LM_MAXQ], b[LM_MAXQ], dq[LM_MAXQ];
    for (int64_t i = 0; i < n; ++i) g[i] = J[i] * e[0] + J[n + i] * e[1] + J[2 * n + i] * e[2];
    for (int64_t i = 0; i < n; ++i) {
        const int live = !((q[i] <= lo[i] && g[i] < 0) || (q[i] >= hi[i] && g[i] > 0)) || (rot && i == n - 1);
        for (int r = 0; r < 3; ++r) Jf[r][i] = live ? J[r * n + i] : 0.0;
    }
    for (int64_t i = 0; i < n; ++i)
        for (int64_t j = 0; j < n; ++j) A[i][j] = Jf[0][i] * Jf[0][j] + Jf[1][i] * Jf[1][j] + Jf[2][i] * Jf[2][j];
    REAL mx = A[0][0];
    for (int64_t i = 1; i < n; ++i)
        if (A[i][i] > mx) mx = A[i][i];
    const REAL floor_ = 1e-12 * ((1e-30 > mx) ? 1e-30 : mx);
    for (int64_t i = 0; i < n; ++i) A[i][i] += lam * ((floor_ > A[i][i]) ? floor_ : A[i][i]);
    for (int64_t i = 0; i < n; ++i) b[i] = Jf[0][i] * e[0] + Jf[1][i] * e[1] + Jf[2][i] * e[2];
    for (int64_t j = 0; j < n; ++j) { /* Gaussian elimination with partial pivoting, the first largest pivot */
        int64_t p = j;
        REAL best = fabs(A[j][j]);
        for (int64_t r = j + 1; r < n; ++r)
            if (fabs(A[r][j]) > best) {
                best = fabs(A[r][j]);
                p = r;
            }
        if (A[p][j] == 0) return 1;
        if (p != j) {
            for (int64_t c = 0; c < n; ++c) {
                const REAL t = A[j][c];
                A[j][c] = A[p][c];
                A[p][c] = t;
            }
            const REAL t = b[j];
            b[j] = b[p];
            b[p] = t;
        }
        for (int64_t r = j + 1; r < n; ++r) {
            const REAL f = A[r][j] / A[j][j];
            if (f != 0) {
                for (int64_t c = j; c < n; ++c) A[r][c] -= f * A[j][c];
                b[r] -= f * b[j];
            }
        }
    }
    for (int64_t i = n - 1; i >= 0; --i) {
        REAL s = 0.0;
        for (int64_t k = i + 1; k < n; ++k) s += A[i][k] * dq[k];
        dq[i] = (b[i] - s) / A[i][i];
    }
    for (int64_t i = 0; i < n; ++i) {
        REAL v = q[i] + dq[i];
        if (lo[i] > v) v = lo[i];
        if (hi[i] < v) v = hi[i];
        out[i] = v;
    }
    if (rot) out[n - 1] = py_mod(q[n - 1] + dq[n - 1] + LM_PI, 2 * LM_PI) - LM_PI;
    return 0;
}

static REAL lm_error(const REAL *x, const REAL *tip, REAL *e)
{
    e[0] = x[0] - tip[0];
    e[1] = x[1] - tip[1];
    e[2] = x[2] - tip[2];
    return sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
}

/* the FK (and tip Jacobian) of one configuration into a set: tdcr_fk_forward itself, called
 * through a pointer the compiler cannot see through, so that it runs the very code a B = 1 call
 * from Python runs (a copy specialized to one configuration rounds differently in the last bit);
 * returns -1 where its work arrays could not be allocated */
static int64_t (*volatile lm_fk_forward)(int64_t, const REAL *, const int64_t *, const REAL *, double, int64_t, REAL *,
                                         REAL *, REAL *, REAL *, REAL *, REAL *, unsigned char *, REAL *, REAL *, REAL *,
                                         REAL *, int) = tdcr_fk_forward;

static int64_t lm_fk(const REAL *q, const int64_t *lay, const REAL *cst, REAL fk_tol, int64_t fk_max_iter,
                     REAL *set, unsigned char *conv, int64_t *iters, REAL *J)
{
    const int64_t S = lay[L_S], N = lay[L_N];
    const int ins = (int)lay[L_INS];
    REAL *Rs = set, *ps = Rs + 9 * S, *xo = ps + 3 * S, *len = xo + 6 * S, *bb = len + N, *step = bb + 1;
    REAL *s = step + 1, *sig = s + S;
    *iters = lm_fk_forward(1, q, lay, cst, fk_tol, fk_max_iter, Rs, ps, xo, len, bb, step, conv, ins ? s : NULL,
                           ins ? sig : NULL, J, NULL, 1);
    return *iters;
}

int64_t tdcr_lm_one(const int64_t *lay, const REAL *cst, REAL fk_tol, int64_t fk_max_iter, const REAL *x,
                    REAL *q, REAL *tip, REAL *J, int have_start, const REAL *lo, const REAL *hi, int rot,
                    REAL tol, int64_t max_iter, REAL lam0, REAL *set0, REAL *set1, unsigned char *conv0,
                    unsigned char *conv1, int64_t *iters0, int64_t *iters1, REAL *err_out, int64_t *iters_out)
{
    const int64_t n = lay[L_NQ], S = lay[L_S];
    if (n > LM_MAXQ) return -3;
    REAL *sets[2] = {set0, set1};
    unsigned char *convs[2] = {conv0, conv1};
    int64_t *its[2] = {iters0, iters1};
    REAL qc[LM_MAXQ], qt[LM_MAXQ], Jc[3 * LM_MAXQ], Jt[3 * LM_MAXQ], tc[3], e[3], et[3];
    int cur = 2; /* the set holding the FK at qc (2: none) */
    for (int64_t i = 0; i < n; ++i) qc[i] = q[i];
    if (have_start) {
        for (int c = 0; c < 3; ++c) tc[c] = tip[c];
        for (int64_t i = 0; i < 3 * n; ++i) Jc[i] = J[i];
    } else {
        if (lm_fk(qc, lay, cst, fk_tol, fk_max_iter, sets[0], convs[0], its[0], Jc) < 0) return -2;
        cur = 0;
        for (int c = 0; c < 3; ++c) tc[c] = sets[0][9 * S + 3 * (S - 1) + c];
    }
    REAL err = lm_error(x, tc, e), lam = lam0;
    int64_t iters = 0;
    for (int64_t it = 0; it < max_iter; ++it) {
        if (!(err > tol && lam < 1e8)) break;
        if (lm_step(n, qc, Jc, e, lam, lo, hi, rot, qt)) return -1;
        const int tr = cur == 0 ? 1 : 0; /* the trial's set: not the one holding the FK at qc */
        if (lm_fk(qt, lay, cst, fk_tol, fk_max_iter, sets[tr], convs[tr], its[tr], Jt) < 0) return -2;
        const REAL *tt = sets[tr] + 9 * S + 3 * (S - 1);
        const REAL err_try = lm_error(x, tt, et);
        iters += 1;
        if (err_try < err) {
            for (int64_t i = 0; i < n; ++i) qc[i] = qt[i];
            for (int64_t i = 0; i < 3 * n; ++i) Jc[i] = Jt[i];
            for (int c = 0; c < 3; ++c) {
                tc[c] = tt[c];
                e[c] = et[c];
            }
            err = err_try;
            cur = tr;
            lam = (1e-9 > lam / 3) ? 1e-9 : lam / 3;
        } else {
            lam = lam * 4;
        }
    }
    for (int64_t i = 0; i < n; ++i) q[i] = qc[i];
    for (int c = 0; c < 3; ++c) tip[c] = tc[c];
    for (int64_t i = 0; i < 3 * n; ++i) J[i] = Jc[i];
    *err_out = err;
    *iters_out = iters;
    return cur;
}
