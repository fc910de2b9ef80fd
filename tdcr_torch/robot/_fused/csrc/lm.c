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

/* A batch of targets' damped least-squares solves in one call (tdcr_lm_batch): the loop of
 * tdcr_torch.robot.ik._lm in lockstep, each row's step the host step above (lm_step) with its own
 * damping, and every iteration's trials, the rows still active in their batch order, one
 * tdcr_fk_forward call with the tip Jacobian (the same call, on the same configurations in the
 * same order, that the loop in Python makes). A row is active while its error exceeds tol and its
 * damping is below 1e8; an accepted trial's Jacobian is always kept, so J is the one at every
 * returned q.
 *
 * Arguments (row-major):
 *   lay, cst, fk_tol, fk_max_iter   the FK plan and its Newton settings (as tdcr_fk_forward)
 *   B              the targets
 *   x (B, 3)       the targets (m)
 *   q (B, NQ)      in: the starts; out: the solutions
 *   tip (B, 3), J (B, 3, NQ)  in: at the starts when have_start (else computed); out: at the solutions
 *   lo, hi, rot, tol, max_iter, lam0   as tdcr_lm_one
 *   keep           write the FK at the solutions: Rs (B, S, 3, 3), ps (B, S, 3), xo (B, S, 6),
 *                  len (B, N), bb, step (B), conv (B bytes), s, sig (B, S; with insertion);
 *                  NULL all when not keep
 *   err (B), iters (B)   out: the errors at the solutions (m) and the trials each row took
 *   nthreads       the most threads a trial batch runs on (one per block of BC rows at most,
 *                  as tdcr_torch.robot.backends.CBackend.fk_threads)
 * Returns the most Newton iterations of the FK results written (0 without keep), -1 when a step's
 * system was exactly singular (nothing written: the caller runs its own loop), -2 when a work
 * array could not be allocated, -3 when NQ exceeds LM_MAXQ. */
static int lm_threads(int64_t rows, int nthreads)
{
    const int64_t blocks = (rows + BC - 1) / BC;
    return (int)(blocks < nthreads ? (blocks < 1 ? 1 : blocks) : (nthreads < 1 ? 1 : nthreads));
}

/* row k of a set of FK outputs (trial layout: Bt rows) to row b of the output set */
static void lm_copy_fk(int64_t S, int64_t N, int ins, int64_t k, int64_t b, const REAL *tRs, const REAL *tps,
                       const REAL *txo, const REAL *tlen, const REAL *tbb, const REAL *tstep, const unsigned char *tconv,
                       const REAL *ts, const REAL *tsig, REAL *Rs, REAL *ps, REAL *xo, REAL *len, REAL *bb, REAL *step,
                       unsigned char *conv, REAL *s, REAL *sig)
{
    memcpy(Rs + b * 9 * S, tRs + k * 9 * S, sizeof(REAL) * 9 * S);
    memcpy(ps + b * 3 * S, tps + k * 3 * S, sizeof(REAL) * 3 * S);
    memcpy(xo + b * 6 * S, txo + k * 6 * S, sizeof(REAL) * 6 * S);
    memcpy(len + b * N, tlen + k * N, sizeof(REAL) * N);
    bb[b] = tbb[k];
    step[b] = tstep[k];
    conv[b] = tconv[k];
    if (ins) {
        memcpy(s + b * S, ts + k * S, sizeof(REAL) * S);
        memcpy(sig + b * S, tsig + k * S, sizeof(REAL) * S);
    }
}

int64_t tdcr_lm_batch(const int64_t *lay, const REAL *cst, REAL fk_tol, int64_t fk_max_iter, int64_t B, const REAL *x,
                      REAL *q, REAL *tip, REAL *J, int have_start, const REAL *lo, const REAL *hi, int rot, REAL tol,
                      int64_t max_iter, REAL lam0, int keep, REAL *Rs, REAL *ps, REAL *xo, REAL *len, REAL *bb,
                      REAL *step, unsigned char *conv, REAL *s, REAL *sig, REAL *err, int64_t *iters, int nthreads)
{
    const int64_t n = lay[L_NQ], S = lay[L_S], N = lay[L_N];
    const int ins = (int)lay[L_INS];
    if (n > LM_MAXQ) return -3;
    if (B < 1) return 0;
    /* work: the trial batch's configurations and FK outputs, the rows' damping, state and the
     * copies of q, tip, J the loop updates (the inputs stay as given until the loop succeeds) */
    const int64_t per = n + 9 * S + 3 * S + 6 * S + N + 2 + (ins ? 2 * S : 0) + 3 * n; /* REALs per trial row */
    const int64_t nreal = B * per + B + B * n + 3 * B + 3 * B * n;
    const size_t reals = (sizeof(REAL) * (size_t)nreal + 7) & ~(size_t)7; /* the int64 rows after them, aligned */
    char *mem = malloc(reals + sizeof(int64_t) * B + 3 * B);
    if (!mem) return -2;
    REAL *qt = (REAL *)mem, *tRs = qt + B * n, *tps = tRs + B * 9 * S, *txo = tps + B * 3 * S, *tlen = txo + B * 6 * S;
    REAL *tbb = tlen + B * N, *tstep = tbb + B, *ts = tstep + B, *tsig = ts + (ins ? B * S : 0);
    REAL *tJ = tsig + (ins ? B * S : 0), *lam = tJ + B * 3 * n, *qc = lam + B, *tc = qc + B * n, *Jc = tc + 3 * B;
    int64_t *idx = (int64_t *)(mem + reals);
    unsigned char *tconv = (unsigned char *)(idx + B), *act = tconv + B, *known = act + B;
    memcpy(qc, q, sizeof(REAL) * B * n);
    int64_t fk_iters = 0;
    if (have_start) {
        memcpy(tc, tip, sizeof(REAL) * 3 * B);
        memcpy(Jc, J, sizeof(REAL) * 3 * B * n);
        memset(known, 0, B);
    } else { /* the FK and Jacobian at the starts, one call */
        const int64_t it = lm_fk_forward(B, qc, lay, cst, fk_tol, fk_max_iter, tRs, tps, txo, tlen, tbb, tstep, tconv,
                                         ins ? ts : NULL, ins ? tsig : NULL, Jc, NULL, lm_threads(B, nthreads));
        if (it < 0) {
            free(mem);
            return -2;
        }
        for (int64_t b = 0; b < B; ++b)
            for (int c = 0; c < 3; ++c) tc[3 * b + c] = tps[b * 3 * S + 3 * (S - 1) + c];
        if (keep) {
            for (int64_t b = 0; b < B; ++b)
                lm_copy_fk(S, N, ins, b, b, tRs, tps, txo, tlen, tbb, tstep, tconv, ts, tsig, Rs, ps, xo, len, bb, step,
                           conv, s, sig);
            fk_iters = it;
        }
        memset(known, 1, B);
    }
    for (int64_t b = 0; b < B; ++b) {
        REAL e[3];
        err[b] = lm_error(x + 3 * b, tc + 3 * b, e);
        act[b] = err[b] > tol;
        lam[b] = lam0;
        iters[b] = 0;
    }
    for (int64_t t = 0; t < max_iter; ++t) {
        int64_t na = 0;
        for (int64_t b = 0; b < B; ++b)
            if (act[b]) idx[na++] = b;
        if (na == 0) break;
        for (int64_t k = 0; k < na; ++k) {
            const int64_t b = idx[k];
            REAL e[3];
            lm_error(x + 3 * b, tc + 3 * b, e);
            if (lm_step(n, qc + b * n, Jc + b * 3 * n, e, lam[b], lo, hi, rot, qt + k * n)) {
                free(mem);
                return -1;
            }
        }
        const int64_t it = lm_fk_forward(na, qt, lay, cst, fk_tol, fk_max_iter, tRs, tps, txo, tlen, tbb, tstep, tconv,
                                         ins ? ts : NULL, ins ? tsig : NULL, tJ, NULL, lm_threads(na, nthreads));
        if (it < 0) {
            free(mem);
            return -2;
        }
        int any = 0;
        for (int64_t k = 0; k < na; ++k) {
            const int64_t b = idx[k];
            const REAL *tt = tps + k * 3 * S + 3 * (S - 1);
            REAL et[3];
            const REAL err_try = lm_error(x + 3 * b, tt, et);
            iters[b] += 1;
            if (err_try < err[b]) {
                memcpy(qc + b * n, qt + k * n, sizeof(REAL) * n);
                memcpy(Jc + b * 3 * n, tJ + k * 3 * n, sizeof(REAL) * 3 * n);
                for (int c = 0; c < 3; ++c) tc[3 * b + c] = tt[c];
                err[b] = err_try;
                lam[b] = (1e-9 > lam[b] / 3) ? 1e-9 : lam[b] / 3;
                if (keep) {
                    lm_copy_fk(S, N, ins, k, b, tRs, tps, txo, tlen, tbb, tstep, tconv, ts, tsig, Rs, ps, xo, len, bb,
                               step, conv, s, sig);
                    known[b] = 1;
                }
                any = 1;
            } else {
                lam[b] = lam[b] * 4;
            }
            act[b] = err[b] > tol && lam[b] < 1e8;
        }
        if (keep && any && it > fk_iters) fk_iters = it;
    }
    if (keep) { /* the rows no trial moved from a given start: their FK, one call */
        int64_t na = 0;
        for (int64_t b = 0; b < B; ++b)
            if (!known[b]) {
                memcpy(qt + na * n, qc + b * n, sizeof(REAL) * n);
                idx[na++] = b;
            }
        if (na) {
            const int64_t it = lm_fk_forward(na, qt, lay, cst, fk_tol, fk_max_iter, tRs, tps, txo, tlen, tbb, tstep,
                                             tconv, ins ? ts : NULL, ins ? tsig : NULL, NULL, NULL,
                                             lm_threads(na, nthreads));
            if (it < 0) {
                free(mem);
                return -2;
            }
            for (int64_t k = 0; k < na; ++k)
                lm_copy_fk(S, N, ins, k, idx[k], tRs, tps, txo, tlen, tbb, tstep, tconv, ts, tsig, Rs, ps, xo, len, bb,
                           step, conv, s, sig);
            if (it > fk_iters) fk_iters = it;
        }
    }
    memcpy(q, qc, sizeof(REAL) * B * n);
    memcpy(tip, tc, sizeof(REAL) * 3 * B);
    memcpy(J, Jc, sizeof(REAL) * 3 * B * n);
    free(mem);
    return fk_iters;
}
