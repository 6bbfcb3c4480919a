/* rotorreg._ckernel: the compiled core of the rotor estimator.
 *
 * The same algorithm as the numpy reference (rotorreg/rotor.py, rotorreg/registration.py), written once in C:
 *   - moments (moments.c): weighted sums, centroids, cross-covariance B = sum w p q^T, sums of squares, in one
 *     read of the data, over blocks of 256 points used in place (or converted from float32 / gathered from other
 *     strides into a buffer): the first block centred at its mean, every later one at the running mean, each
 *     corrected by its residual mean, merged by Welford/Chan updates of the block means as offsets from the
 *     first; so no centre has to be guessed and no offset or far subset costs digits;
 *   - the singularity-free rotor estimate (rotor_from_covariance), operation for operation as in rotor.py, so
 *     that on the same B both give the same bits (contraction into FMA is off here: see meson.build);
 *   - the degeneracy g_H, rechecked with a Jacobi eigen-solver where polynomial roots lose accuracy;
 *   - near-multiple top eigenvalues: Jacobi's eigenvector where its residual is smaller; g_H < 1e-10:
 *     SVD-Kabsch of B (one-sided Jacobi);
 *   - the loop over a batch and large problems, without the GIL, shared between the cores (pthreads).
 * Equations: docs/method.md, paper eqs. 3.5, 5.3, 7.1, Algorithm 1.
 */
#define _POSIX_C_SOURCE 200809L
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>

#include <float.h>
#include <math.h>
#include <string.h>
#include <unistd.h>

#include "kernel.h"
#include "trust.h"

#define NEWTON_CAP 60
#define EPS (DBL_EPSILON)
#define SHIFT0 5.684341886080802e-14 /* 2^-44 */
#define SHIFT_GROWTH 16.0
#define SHIFT_TRIES 14
#define INV_SQRT3 0.5773502691896258
#define SQRT3 1.7320508075688772
#define GAP_RECHECK 1e-4
#define SVD_BELOW 1e-10
#define DEGENERATE_BELOW 1e-10 /* registration.DEGENERATE_BELOW */

/* ---------------------------------------------------------------------------------------------------------- */
/* threads and the moments variant                                                                             */

/* points per thread at least (threads(): tests, benchmarks). Starting a thread costs tens of microseconds on a
 * virtual machine (measured: 2 threads at 20,000 points took 107 us against 42 us on one; at 1e5, 166 against 265) */
static kidx_t per_thread = 32768;
static long cores = 1;         /* set at import */

int thread_count(kidx_t work)
{
    if (work < 2 * per_thread) return 1;
    kidx_t t = work / per_thread;
    if (t > cores) t = cores;
    if (t > MAX_THREADS) t = MAX_THREADS;
    return t < 1 ? 1 : (int)t;
}

static void (*problem_moments)(const problem_t *, int, moments_t *) = problem_moments_base;
static int lanes_avx2 = 0;      /* the estimator's four lanes in AVX vectors (rotor_estimate_lanes) */

static const char *choose_moments(void)
{
#if defined(HAVE_MOMENTS_AVX2) && defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) {
        problem_moments = problem_moments_avx2;
        lanes_avx2 = 1;
        return "avx2";
    }
#endif
    return "baseline";
}

/* ---------------------------------------------------------------------------------------------------------- */
/* the rotor estimator (rotorreg/rotor.py, scalar path, operation for operation)                              */

typedef struct {
    double q[4], mu1, gap;
    int iterations, ok;
} estimate_t;

static void horn_matrix(const double *b, double *n)
{
    double bxx = b[0], bxy = b[1], bxz = b[2], byx = b[3], byy = b[4], byz = b[5], bzx = b[6], bzy = b[7], bzz = b[8];
    n[0] = bxx + byy + bzz; n[1] = byz - bzy; n[2] = bzx - bxz; n[3] = bxy - byx;
    n[4] = bxx - byy - bzz; n[5] = bxy + byx; n[6] = bzx + bxz;
    n[7] = -bxx + byy - bzz; n[8] = byz + bzy;
    n[9] = -bxx - byy + bzz;
}

static double det4_sym(const double *n)
{
    double n00 = n[0], n01 = n[1], n02 = n[2], n03 = n[3], n11 = n[4], n12 = n[5], n13 = n[6], n22 = n[7],
           n23 = n[8], n33 = n[9];
    double s0 = n00 * n11 - n01 * n01, s1 = n00 * n12 - n01 * n02, s2 = n00 * n13 - n01 * n03;
    double s3 = n01 * n12 - n11 * n02, s4 = n01 * n13 - n11 * n03, s5 = n02 * n13 - n12 * n03;
    double c5 = n22 * n33 - n23 * n23, c4 = n12 * n33 - n13 * n23, c3 = n12 * n23 - n13 * n22;
    double c2 = n02 * n33 - n03 * n23, c1 = n02 * n23 - n03 * n22, c0 = n02 * n13 - n03 * n12;
    return s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0;
}

/* Largest root of x^3 + a x^2 + b x + c (cubic) or x^4 + b x^2 + c x + d (quartic, a = 0), Newton from above. */
static double newton_down(int quartic, double a, double b, double c, double d, double x, double tol, double lo,
                          double *dp_out, int *its_out)
{
    int its = 0;
    double dp = 0.0;
    for (int t = 0; t < NEWTON_CAP; t++) {
        double p;
        if (quartic) {
            p = (((x + a) * x + b) * x + c) * x + d;
            dp = ((4.0 * x + 3.0 * a) * x + 2.0 * b) * x + c;
        } else {
            p = ((x + a) * x + b) * x + c;
            dp = (3.0 * x + 2.0 * a) * x + b;
        }
        if (!(dp > 0)) break;
        double step = p / dp;
        if (!(step > tol)) break;
        x = x - step;
        if (x < lo) x = lo;
        its++;
    }
    if (dp_out) *dp_out = dp;
    if (its_out) *its_out = its;
    return x;
}

static int cholesky_inverse(const double *n, double mu, double shift, double *g)
{
    double n00 = n[0], n01 = n[1], n02 = n[2], n03 = n[3], n11 = n[4], n12 = n[5], n13 = n[6], n22 = n[7],
           n23 = n[8], n33 = n[9];
    double m = mu + shift;
    double d0 = m - n00;
    int ok = d0 > 0;
    double l00 = sqrt(ok ? d0 : 1.0);
    double l10 = -n01 / l00, l20 = -n02 / l00, l30 = -n03 / l00;
    double d1 = m - n11 - l10 * l10;
    ok = ok && (d1 > 0);
    double l11 = sqrt(ok ? d1 : 1.0);
    double l21 = (-n12 - l20 * l10) / l11;
    double l31 = (-n13 - l30 * l10) / l11;
    double d2 = m - n22 - l20 * l20 - l21 * l21;
    ok = ok && (d2 > 0);
    double l22 = sqrt(ok ? d2 : 1.0);
    double l32 = (-n23 - l30 * l20 - l31 * l21) / l22;
    double d3 = m - n33 - l30 * l30 - l31 * l31 - l32 * l32;
    ok = ok && (d3 > 0);
    double l33 = sqrt(ok ? d3 : 1.0);
    double x00 = 1.0 / l00, x11 = 1.0 / l11, x22 = 1.0 / l22, x33 = 1.0 / l33;
    double x10 = -l10 * x00 * x11;
    double x21 = -l21 * x11 * x22;
    double x32 = -l32 * x22 * x33;
    double x20 = -(l20 * x00 + l21 * x10) * x22;
    double x31 = -(l31 * x11 + l32 * x21) * x33;
    double x30 = -(l30 * x00 + l31 * x10 + l32 * x20) * x33;
    g[0] = x00 * x00 + x10 * x10 + x20 * x20 + x30 * x30;
    g[1] = x10 * x11 + x20 * x21 + x30 * x31;
    g[2] = x20 * x22 + x30 * x32;
    g[3] = x30 * x33;
    g[4] = x11 * x11 + x21 * x21 + x31 * x31;
    g[5] = x21 * x22 + x31 * x32;
    g[6] = x31 * x33;
    g[7] = x22 * x22 + x32 * x32;
    g[8] = x32 * x33;
    g[9] = x33 * x33;
    return ok;
}

static int top_eigenvector(const double *n, double mu, double fro, double *v)
{
    double delta = SHIFT0 * fro, shift = delta, g[10];
    int ok = 0;
    for (int t = 0; t < SHIFT_TRIES; t++) {
        ok = cholesky_inverse(n, mu, shift, g);
        if (ok) break;
        shift = shift * SHIFT_GROWTH;
    }
    double m = mu + shift;
    int done = !ok;
    for (int t = 0; t < NEWTON_CAP; t++) {
        double tr = g[0] + g[4] + g[7] + g[9];
        double step = tr != 0 ? 1.0 / tr : 0.0;
        if (!((step > 2.0 * delta) && !done)) break;
        double m_new = m - step, g_new[10];
        int ok_new = cholesky_inverse(n, m_new, 0.0, g_new);
        if (!ok_new) {
            done = 1;
            continue;
        }
        m = m_new;
        memcpy(g, g_new, sizeof g);
    }
    (void)m;
    double dg[4] = {g[0], g[4], g[7], g[9]};
    int k = 0;
    for (int i = 1; i < 4; i++)
        if (dg[i] > dg[k]) k = i;
    static const int col[4][4] = {{0, 1, 2, 3}, {1, 4, 5, 6}, {2, 5, 7, 8}, {3, 6, 8, 9}};
    double a = g[col[k][0]], b = g[col[k][1]], c = g[col[k][2]], d = g[col[k][3]];
    double w = g[0] * a + g[1] * b + g[2] * c + g[3] * d;
    double x = g[1] * a + g[4] * b + g[5] * c + g[6] * d;
    double y = g[2] * a + g[5] * b + g[7] * c + g[8] * d;
    double z = g[3] * a + g[6] * b + g[8] * c + g[9] * d;
    double norm = sqrt(w * w + x * x + y * y + z * z);
    double sign = w < 0 ? -1.0 : 1.0;
    double s = sign / norm;
    v[0] = w * s; v[1] = x * s; v[2] = y * s; v[3] = z * s;
    return ok;
}

static double rayleigh(const double *n, const double *v)
{
    double w = v[0], x = v[1], y = v[2], z = v[3];
    return (n[0] * w * w + n[4] * x * x + n[7] * y * y + n[9] * z * z
            + 2.0 * (n[1] * w * x + n[2] * w * y + n[3] * w * z + n[5] * x * y + n[6] * x * z + n[8] * y * z));
}

/* |N v - rho v|^2, rho the Rayleigh quotient (rotor.py _residual) */
static double residual2(const double *n, const double *v)
{
    double rho = rayleigh(n, v);
    double r0 = n[0] * v[0] + n[1] * v[1] + n[2] * v[2] + n[3] * v[3] - rho * v[0];
    double r1 = n[1] * v[0] + n[4] * v[1] + n[5] * v[2] + n[6] * v[3] - rho * v[1];
    double r2 = n[2] * v[0] + n[5] * v[1] + n[7] * v[2] + n[8] * v[3] - rho * v[2];
    double r3 = n[3] * v[0] + n[6] * v[1] + n[8] * v[2] + n[9] * v[3] - rho * v[3];
    return r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3;
}

/* Jacobi eigen-solver of a symmetric 4x4 matrix (10 upper entries): eigenvalues ascending, vectors as columns.
 * Backward stable: exact to rounding even where eigenvalues are multiple. */
void jacobi4(const double *n, double lam[4], double V[4][4])
{
    double A[4][4];
    static const int idx[4][4] = {{0, 1, 2, 3}, {1, 4, 5, 6}, {2, 5, 7, 8}, {3, 6, 8, 9}};
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) {
            A[i][j] = n[idx[i][j]];
            V[i][j] = i == j;
        }
    for (int sweep = 0; sweep < 50; sweep++) {
        double off = 0, diag = 0;
        for (int i = 0; i < 4; i++) {
            diag += A[i][i] * A[i][i];
            for (int j = i + 1; j < 4; j++) off += A[i][j] * A[i][j];
        }
        if (off == 0 || off <= 1e-40 * diag) break;
        for (int p = 0; p < 3; p++)
            for (int q = p + 1; q < 4; q++) {
                double apq = A[p][q];
                if (apq == 0) continue;
                double theta = (A[q][q] - A[p][p]) / (2.0 * apq);
                double t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
                if (!isfinite(theta)) t = 0.5 / theta;     /* |theta| huge: t ~ 1/(2 theta) */
                double c = 1.0 / sqrt(t * t + 1.0), s = t * c;
                for (int k = 0; k < 4; k++) {          /* A <- J^T A J */
                    double akp = A[k][p], akq = A[k][q];
                    A[k][p] = c * akp - s * akq;
                    A[k][q] = s * akp + c * akq;
                }
                for (int k = 0; k < 4; k++) {
                    double apk = A[p][k], aqk = A[q][k];
                    A[p][k] = c * apk - s * aqk;
                    A[q][k] = s * apk + c * aqk;
                }
                A[p][q] = A[q][p] = 0.0;
                for (int k = 0; k < 4; k++) {
                    double vkp = V[k][p], vkq = V[k][q];
                    V[k][p] = c * vkp - s * vkq;
                    V[k][q] = s * vkp + c * vkq;
                }
            }
    }
    int order[4] = {0, 1, 2, 3};
    for (int i = 1; i < 4; i++)
        for (int j = i; j > 0 && A[order[j]][order[j]] < A[order[j - 1]][order[j - 1]]; j--) {
            int t = order[j]; order[j] = order[j - 1]; order[j - 1] = t;
        }
    double W[4][4];
    for (int i = 0; i < 4; i++) {
        lam[i] = A[order[i]][order[i]];
        for (int k = 0; k < 4; k++) W[k][i] = V[k][order[i]];
    }
    memcpy(V, W, sizeof W);
}

static double gap_of(double mu1, double mu2)
{
    double g = mu1 > 0 ? (mu1 - mu2) / mu1 : 0.0;
    if (!(g > 0)) g = 0.0;
    if (g > 4.0 / 3.0) g = 4.0 / 3.0;
    return g;
}

static void matrix_to_quaternion(const double *R, double *q)
{
    /* Shepperd's method: the largest of the four squared components first */
    double t = R[0] + R[4] + R[8];
    double d[4] = {t, R[0], R[4], R[8]};
    int k = 0;
    for (int i = 1; i < 4; i++)
        if (d[i] > d[k]) k = i;
    double w, x, y, z;
    if (k == 0) {
        double r = sqrt(1.0 + t), s = 0.5 / r;
        w = 0.5 * r; x = (R[7] - R[5]) * s; y = (R[2] - R[6]) * s; z = (R[3] - R[1]) * s;
    } else if (k == 1) {
        double r = sqrt(1.0 + R[0] - R[4] - R[8]), s = 0.5 / r;
        x = 0.5 * r; w = (R[7] - R[5]) * s; y = (R[1] + R[3]) * s; z = (R[2] + R[6]) * s;
    } else if (k == 2) {
        double r = sqrt(1.0 - R[0] + R[4] - R[8]), s = 0.5 / r;
        y = 0.5 * r; w = (R[2] - R[6]) * s; x = (R[1] + R[3]) * s; z = (R[5] + R[7]) * s;
    } else {
        double r = sqrt(1.0 - R[0] - R[4] + R[8]), s = 0.5 / r;
        z = 0.5 * r; w = (R[3] - R[1]) * s; x = (R[2] + R[6]) * s; y = (R[5] + R[7]) * s;
    }
    double norm = sqrt(w * w + x * x + y * y + z * z), sg = (w < 0 ? -1.0 : 1.0) / norm;
    q[0] = w * sg; q[1] = x * sg; q[2] = y * sg; q[3] = z * sg;
}

/* Kabsch by a one-sided Jacobi SVD of B (3x3, row-major): R = V diag(1, 1, d) U^T maximises tr(R B). */
static void svd_rotation(const double *b, double *R)
{
    double A[3][3], V[3][3];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            A[i][j] = b[3 * i + j];
            V[i][j] = i == j;
        }
    for (int sweep = 0; sweep < 60; sweep++) {   /* orthogonalise the columns of A = B V */
        int rotated = 0;
        for (int p = 0; p < 2; p++)
            for (int q = p + 1; q < 3; q++) {
                double alpha = 0, beta = 0, gamma = 0;
                for (int k = 0; k < 3; k++) {
                    alpha += A[k][p] * A[k][p];
                    beta += A[k][q] * A[k][q];
                    gamma += A[k][p] * A[k][q];
                }
                if (gamma == 0 || fabs(gamma) <= 1e-17 * sqrt(alpha * beta)) continue;
                rotated = 1;
                double zeta = (beta - alpha) / (2.0 * gamma);
                double t = (zeta >= 0 ? 1.0 : -1.0) / (fabs(zeta) + sqrt(1.0 + zeta * zeta));
                if (!isfinite(zeta)) t = 0.5 / zeta;
                double c = 1.0 / sqrt(1.0 + t * t), s = c * t;
                for (int k = 0; k < 3; k++) {
                    double ap = A[k][p], aq = A[k][q];
                    A[k][p] = c * ap - s * aq;
                    A[k][q] = s * ap + c * aq;
                    double vp = V[k][p], vq = V[k][q];
                    V[k][p] = c * vp - s * vq;
                    V[k][q] = s * vp + c * vq;
                }
            }
        if (!rotated) break;
    }
    double sv[3];
    int order[3] = {0, 1, 2};
    for (int j = 0; j < 3; j++) sv[j] = sqrt(A[0][j] * A[0][j] + A[1][j] * A[1][j] + A[2][j] * A[2][j]);
    for (int i = 1; i < 3; i++)
        for (int j = i; j > 0 && sv[order[j]] > sv[order[j - 1]]; j--) {
            int t = order[j]; order[j] = order[j - 1]; order[j - 1] = t;
        }
    double U[3][3], Vs[3][3];   /* columns in descending singular value order */
    for (int j = 0; j < 3; j++) {
        int o = order[j];
        for (int k = 0; k < 3; k++) {
            Vs[k][j] = V[k][o];
            U[k][j] = sv[o] > 0 ? A[k][o] / sv[o] : 0.0;
        }
    }
    /* U = [u1, u2, u1 x u2] orthonormal by construction: u2 is the second column made orthogonal to u1, or
     * any unit vector orthogonal to u1 where it vanishes (rank-deficient B: collinear or coincident points) */
    if (!(sv[order[0]] > 0)) {
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) U[i][j] = i == j;
    } else {
        double dot = U[0][0] * U[0][1] + U[1][0] * U[1][1] + U[2][0] * U[2][1], u[3];
        for (int k = 0; k < 3; k++) u[k] = U[k][1] - dot * U[k][0];
        double nu = sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]);
        if (!(nu > 0.5)) {   /* u2 is rounding noise: take the axis least aligned with u1, crossed with u1 */
            int m = fabs(U[0][0]) <= fabs(U[1][0]) ? (fabs(U[0][0]) <= fabs(U[2][0]) ? 0 : 2)
                                                   : (fabs(U[1][0]) <= fabs(U[2][0]) ? 1 : 2);
            double e[3] = {0, 0, 0};
            e[m] = 1.0;
            u[0] = U[1][0] * e[2] - U[2][0] * e[1];
            u[1] = U[2][0] * e[0] - U[0][0] * e[2];
            u[2] = U[0][0] * e[1] - U[1][0] * e[0];
            nu = sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]);
        }
        for (int k = 0; k < 3; k++) U[k][1] = u[k] / nu;
        U[0][2] = U[1][0] * U[2][1] - U[2][0] * U[1][1];
        U[1][2] = U[2][0] * U[0][1] - U[0][0] * U[2][1];
        U[2][2] = U[0][0] * U[1][1] - U[1][0] * U[0][1];
    }
    double detV = Vs[0][0] * (Vs[1][1] * Vs[2][2] - Vs[1][2] * Vs[2][1])
                  - Vs[0][1] * (Vs[1][0] * Vs[2][2] - Vs[1][2] * Vs[2][0])
                  + Vs[0][2] * (Vs[1][0] * Vs[2][1] - Vs[1][1] * Vs[2][0]);
    double d = detV < 0 ? -1.0 : 1.0;   /* det U = +1 */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            R[3 * i + j] = Vs[i][0] * U[j][0] + Vs[i][1] * U[j][1] + d * Vs[i][2] * U[j][2];
}

/* rotor_from_covariance (rotor.py). bound < 0: none. */
static void rotor_estimate(const double *b_in, double bound, estimate_t *out)
{
    double m = 0.0;
    int finite = 1;
    for (int i = 0; i < 9; i++) {
        double a = fabs(b_in[i]);
        if (a > m) m = a;
        finite &= isfinite(b_in[i]) != 0;
    }
    out->iterations = 0;
    if (m == 0 && finite) {
        out->q[0] = 1.0; out->q[1] = out->q[2] = out->q[3] = 0.0;
        out->mu1 = 0.0; out->gap = 0.0; out->ok = 1;
        return;
    }
    int e = kfrexp_exp(m);
    double scale = kpow2(-e), b[9], n[10];
    for (int i = 0; i < 9; i++) b[i] = b_in[i] * scale;
    horn_matrix(b, n);
    double fro2 = (b[0] * b[0] + b[1] * b[1] + b[2] * b[2] + b[3] * b[3] + b[4] * b[4] + b[5] * b[5]
                   + b[6] * b[6] + b[7] * b[7] + b[8] * b[8]);
    double det_b = (b[0] * (b[4] * b[8] - b[5] * b[7]) - b[1] * (b[3] * b[8] - b[5] * b[6])
                    + b[2] * (b[3] * b[7] - b[4] * b[6]));
    double c2 = -2.0 * fro2, c1 = -8.0 * det_b, c0 = det4_sym(n);
    double fro = sqrt(fro2);
    double mu = SQRT3 * fro;
    if (bound >= 0) {
        double hs = kldexp(bound, -e);
        if (hs < mu) mu = hs;
    }
    double tol = 4.0 * EPS * fro;
    int its;
    mu = newton_down(1, 0.0, c2, c1, c0, mu, tol, INV_SQRT3 * fro, NULL, &its);
    double v[4];
    int ok = top_eigenvector(n, mu, fro, v);
    double mu1 = rayleigh(n, v);
    /* mu2 from the deflated cubic (rotor.py _second_root) */
    double a1 = c2 + mu1 * mu1;
    double spread = (2.0 / 3.0) * (-2.0 * c2 - mu1 * mu1 - mu1 * mu1 / 3.0);
    double start = -mu1 / 3.0 + sqrt(spread < 0.0 ? 0.0 : spread);
    if (!(start < mu1)) start = mu1;
    double dq2;
    double nu = newton_down(0, mu1, a1, c1 + mu1 * a1, 0.0, start, tol, -mu1 / 3.0, &dq2, NULL);
    double mu2 = (-mu1 / 3.0 > nu) ? -mu1 / 3.0 : nu;
    double dp1 = (4.0 * mu1 * mu1 + 2.0 * c2) * mu1 + c1;
    double mu1_2 = mu1 * mu1;
    double gap = mu1 > 0 ? (mu1 - mu2) / mu1 : 0.0;
    if (finite && (gap < GAP_RECHECK || dp1 < GAP_RECHECK * GAP_RECHECK * mu1_2 * mu1 || dq2 < GAP_RECHECK * mu1_2
                   || !ok)) {
        double lam[4], V[4][4];
        jacobi4(n, lam, V);
        gap = gap_of(lam[3], lam[2]);
        if (gap < GAP_RECHECK || !ok) {
            /* near-multiple top eigenvalues: the inverse iteration above may stop short of separating v1
             * from v2; take the backward-stable eigenvector instead (or SVD-Kabsch where g_H says the data
             * determine no rotation, whose B may carry what N(B)'s sums have rounded away) */
            double ve[4];
            if (gap < SVD_BELOW) {
                double R[9];
                svd_rotation(b, R);
                matrix_to_quaternion(R, ve);
            } else {
                double sg = V[0][3] < 0 ? -1.0 : 1.0;
                double nv = sqrt(V[0][3] * V[0][3] + V[1][3] * V[1][3] + V[2][3] * V[2][3] + V[3][3] * V[3][3]);
                for (int i = 0; i < 4; i++) ve[i] = V[i][3] * sg / nv;
            }
            /* keep the vector with the smaller residual |N v - rho v| (its error is that over the gap) */
            if (!ok || gap < SVD_BELOW || residual2(n, ve) < residual2(n, v)) {
                memcpy(v, ve, sizeof ve);
                mu1 = rayleigh(n, v);
                ok = 1;
            }
        }
    }
    memcpy(out->q, v, sizeof v);
    out->mu1 = kldexp(mu1, e);
    out->gap = gap;
    out->iterations = its;
    out->ok = ok;
}

/* rotor_estimate on LANES problems at once, operation for operation as above in every lane (so the same bits):
 * the scalar code is a chain of dependent divisions and square roots; four independent chains in one loop body
 * keep the processor busy. Loops run while any lane is active and change only the active lanes. A lane that
 * needs the rechecks (small gap, nearly multiple roots, no shift found, B = 0, NaN) is redone by the scalar
 * rotor_estimate, which takes the same steps up to there. */
#define LANES 4

static void newton_down_lanes(int quartic, const double *b, const double *c, const double *d, double *x,
                              const double *tol, const double *lo, double *dp_out, int *its_out)
{
    int act[LANES];
    for (int l = 0; l < LANES; l++) {
        act[l] = 1;
        its_out[l] = 0;
        dp_out[l] = 0.0;
    }
    for (int t = 0; t < NEWTON_CAP; t++) {
        int any = 0;
        for (int l = 0; l < LANES; l++) {       /* every lane computes, the active ones keep it (no branches) */
            double xl = x[l], p, dp;
            if (quartic) {
                p = (((xl + 0.0) * xl + b[l]) * xl + c[l]) * xl + d[l];
                dp = ((4.0 * xl + 3.0 * 0.0) * xl + 2.0 * b[l]) * xl + c[l];
            } else {     /* the deflated cubic: a = mu1 in b's slot order (a, b, c) = (b, c, d) */
                p = ((xl + b[l]) * xl + c[l]) * xl + d[l];
                dp = (3.0 * xl + 2.0 * b[l]) * xl + c[l];
            }
            dp_out[l] = act[l] ? dp : dp_out[l];
            double step = p / dp;
            int go = act[l] & (dp > 0) & (step > tol[l]);
            double xn = xl - step;
            xn = xn < lo[l] ? lo[l] : xn;
            x[l] = go ? xn : xl;
            its_out[l] += go;
            act[l] = go;
            any |= go;
        }
        if (!any) break;
    }
}

#if defined(HAVE_MOMENTS_AVX2) && defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
/* The lanes' loops with the four lanes in one AVX vector: the same IEEE operations in the same order as the scalar
 * loops above (no fused multiply-add: -ffp-contract=off, and intrinsics only), so the same bits, with fewer
 * instructions (1,883 -> 1,495 per N = 10 problem, the moments included). Chosen at import where the processor has AVX2 (choose_moments), as the AVX2 moments are. */
#include <immintrin.h>
#define HAVE_LANES_AVX2 1
#define AVX2_FN __attribute__((target("avx2")))

AVX2_FN static inline __m256d sel(__m256d mask, __m256d yes, __m256d no)
{
    return _mm256_blendv_pd(no, yes, mask);
}

/* newton_down_lanes, vectorised */
AVX2_FN static void newton_down_avx2(int quartic, const double *b, const double *c, const double *d, double *x,
                                     const double *tol, const double *lo, double *dp_out, int *its_out)
{
    const __m256d zero = _mm256_setzero_pd(), two = _mm256_set1_pd(2.0), three = _mm256_set1_pd(3.0),
                  four = _mm256_set1_pd(4.0), one = _mm256_set1_pd(1.0);
    const __m256d B = _mm256_loadu_pd(b), C = _mm256_loadu_pd(c), D = _mm256_loadu_pd(d), TOL = _mm256_loadu_pd(tol),
                  LO = _mm256_loadu_pd(lo);
    __m256d X = _mm256_loadu_pd(x), DP = zero, ITS = zero, ACT = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
    for (int t = 0; t < NEWTON_CAP; t++) {
        __m256d P, DPn;
        if (quartic) {
            P = _mm256_add_pd(_mm256_mul_pd(_mm256_add_pd(_mm256_mul_pd(_mm256_add_pd(_mm256_mul_pd(
                    _mm256_add_pd(X, zero), X), B), X), C), X), D);
            DPn = _mm256_add_pd(_mm256_mul_pd(_mm256_add_pd(_mm256_mul_pd(_mm256_add_pd(_mm256_mul_pd(four, X), zero),
                                                                         X), _mm256_mul_pd(two, B)), X), C);
        } else {
            P = _mm256_add_pd(_mm256_mul_pd(_mm256_add_pd(_mm256_mul_pd(_mm256_add_pd(X, B), X), C), X), D);
            DPn = _mm256_add_pd(_mm256_mul_pd(_mm256_add_pd(_mm256_mul_pd(three, X), _mm256_mul_pd(two, B)), X), C);
        }
        DP = sel(ACT, DPn, DP);
        __m256d STEP = _mm256_div_pd(P, DPn);
        __m256d GO = _mm256_and_pd(ACT, _mm256_and_pd(_mm256_cmp_pd(DPn, zero, _CMP_GT_OQ),
                                                      _mm256_cmp_pd(STEP, TOL, _CMP_GT_OQ)));
        __m256d XN = _mm256_sub_pd(X, STEP);
        XN = sel(_mm256_cmp_pd(XN, LO, _CMP_LT_OQ), LO, XN);
        X = sel(GO, XN, X);
        ITS = _mm256_add_pd(ITS, _mm256_and_pd(GO, one));
        ACT = GO;
        if (!_mm256_movemask_pd(GO)) break;
    }
    double its[LANES];
    _mm256_storeu_pd(x, X);
    _mm256_storeu_pd(dp_out, DP);
    _mm256_storeu_pd(its, ITS);
    for (int l = 0; l < LANES; l++) its_out[l] = (int)its[l];
}

/* cholesky_inverse in four lanes: n as 10 vectors (entry by entry), m = mu + shift already added; returns the
 * lanes' ok as a mask */
AVX2_FN static __m256d cholesky_inverse_avx2(const __m256d *n, __m256d m, __m256d *g)
{
    const __m256d zero = _mm256_setzero_pd(), one = _mm256_set1_pd(1.0),
                  neg = _mm256_castsi256_pd(_mm256_set1_epi64x((long long)0x8000000000000000ULL));
#define NEG(a) _mm256_xor_pd(a, neg)
#define MUL _mm256_mul_pd
#define ADD _mm256_add_pd
#define SUB _mm256_sub_pd
#define DIV _mm256_div_pd
    __m256d d0 = SUB(m, n[0]);
    __m256d ok = _mm256_cmp_pd(d0, zero, _CMP_GT_OQ);
    __m256d l00 = _mm256_sqrt_pd(sel(ok, d0, one));
    __m256d l10 = DIV(NEG(n[1]), l00), l20 = DIV(NEG(n[2]), l00), l30 = DIV(NEG(n[3]), l00);
    __m256d d1 = SUB(SUB(m, n[4]), MUL(l10, l10));
    ok = _mm256_and_pd(ok, _mm256_cmp_pd(d1, zero, _CMP_GT_OQ));
    __m256d l11 = _mm256_sqrt_pd(sel(ok, d1, one));
    __m256d l21 = DIV(SUB(NEG(n[5]), MUL(l20, l10)), l11);
    __m256d l31 = DIV(SUB(NEG(n[6]), MUL(l30, l10)), l11);
    __m256d d2 = SUB(SUB(SUB(m, n[7]), MUL(l20, l20)), MUL(l21, l21));
    ok = _mm256_and_pd(ok, _mm256_cmp_pd(d2, zero, _CMP_GT_OQ));
    __m256d l22 = _mm256_sqrt_pd(sel(ok, d2, one));
    __m256d l32 = DIV(SUB(SUB(NEG(n[8]), MUL(l30, l20)), MUL(l31, l21)), l22);
    __m256d d3 = SUB(SUB(SUB(SUB(m, n[9]), MUL(l30, l30)), MUL(l31, l31)), MUL(l32, l32));
    ok = _mm256_and_pd(ok, _mm256_cmp_pd(d3, zero, _CMP_GT_OQ));
    __m256d l33 = _mm256_sqrt_pd(sel(ok, d3, one));
    __m256d x00 = DIV(one, l00), x11 = DIV(one, l11), x22 = DIV(one, l22), x33 = DIV(one, l33);
    __m256d x10 = MUL(MUL(NEG(l10), x00), x11);
    __m256d x21 = MUL(MUL(NEG(l21), x11), x22);
    __m256d x32 = MUL(MUL(NEG(l32), x22), x33);
    __m256d x20 = MUL(NEG(ADD(MUL(l20, x00), MUL(l21, x10))), x22);
    __m256d x31 = MUL(NEG(ADD(MUL(l31, x11), MUL(l32, x21))), x33);
    __m256d x30 = MUL(NEG(ADD(ADD(MUL(l30, x00), MUL(l31, x10)), MUL(l32, x20))), x33);
    g[0] = ADD(ADD(ADD(MUL(x00, x00), MUL(x10, x10)), MUL(x20, x20)), MUL(x30, x30));
    g[1] = ADD(ADD(MUL(x10, x11), MUL(x20, x21)), MUL(x30, x31));
    g[2] = ADD(MUL(x20, x22), MUL(x30, x32));
    g[3] = MUL(x30, x33);
    g[4] = ADD(ADD(MUL(x11, x11), MUL(x21, x21)), MUL(x31, x31));
    g[5] = ADD(MUL(x21, x22), MUL(x31, x32));
    g[6] = MUL(x31, x33);
    g[7] = ADD(MUL(x22, x22), MUL(x32, x32));
    g[8] = MUL(x32, x33);
    g[9] = MUL(x33, x33);
#undef NEG
#undef MUL
#undef ADD
#undef SUB
#undef DIV
    return ok;
}

/* the shift search and the inverse iteration of top_eigenvector in four lanes (rotor_estimate_lanes' loops):
 * g[l] the lanes' last factor inverses, ok[l] whether a shift was found; m (mu + shift) is not needed after */
AVX2_FN static void top_eigen_avx2(const double n[LANES][10], const double *mu, const double *delta,
                                   double g[LANES][10], int *ok)
{
    __m256d N[10], G[10], Gn[10];
    for (int i = 0; i < 10; i++) {
        N[i] = _mm256_set_pd(n[3][i], n[2][i], n[1][i], n[0][i]);
        G[i] = _mm256_setzero_pd();
    }
    const __m256d MU = _mm256_loadu_pd(mu), DELTA = _mm256_loadu_pd(delta), zero = _mm256_setzero_pd(),
                  one = _mm256_set1_pd(1.0), two = _mm256_set1_pd(2.0), growth = _mm256_set1_pd(SHIFT_GROWTH);
    __m256d SHIFT = DELTA, ACT = _mm256_castsi256_pd(_mm256_set1_epi64x(-1)), OK = zero;
    for (int t = 0; t < SHIFT_TRIES; t++) {
        __m256d OKn = cholesky_inverse_avx2(N, _mm256_add_pd(MU, SHIFT), Gn);
        OK = sel(ACT, OKn, OK);
        for (int i = 0; i < 10; i++) G[i] = sel(ACT, Gn[i], G[i]);
        __m256d GROW = _mm256_andnot_pd(OKn, ACT);
        SHIFT = sel(GROW, _mm256_mul_pd(SHIFT, growth), SHIFT);
        ACT = GROW;
        if (!_mm256_movemask_pd(GROW)) break;
    }
    __m256d M = _mm256_add_pd(MU, SHIFT), DONE = _mm256_xor_pd(OK, _mm256_castsi256_pd(_mm256_set1_epi64x(-1)));
    ACT = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
    for (int t = 0; t < NEWTON_CAP; t++) {
        __m256d TR = _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(G[0], G[4]), G[7]), G[9]);
        __m256d STEP = sel(_mm256_cmp_pd(TR, zero, _CMP_NEQ_UQ), _mm256_div_pd(one, TR), zero);
        __m256d CONT = _mm256_andnot_pd(DONE, _mm256_and_pd(ACT, _mm256_cmp_pd(STEP, _mm256_mul_pd(two, DELTA),
                                                                                 _CMP_GT_OQ)));
        ACT = CONT;
        if (!_mm256_movemask_pd(CONT)) break;
        __m256d MNEW = _mm256_sub_pd(M, STEP);
        __m256d OKn = cholesky_inverse_avx2(N, _mm256_add_pd(MNEW, zero), Gn);
        DONE = _mm256_or_pd(DONE, _mm256_andnot_pd(OKn, CONT));
        __m256d UPD = _mm256_and_pd(CONT, OKn);
        M = sel(UPD, MNEW, M);
        for (int i = 0; i < 10; i++) G[i] = sel(UPD, Gn[i], G[i]);
    }
    double gs[10][LANES], oks[LANES];
    for (int i = 0; i < 10; i++) _mm256_storeu_pd(gs[i], G[i]);
    _mm256_storeu_pd(oks, OK);
    for (int l = 0; l < LANES; l++) {
        for (int i = 0; i < 10; i++) g[l][i] = gs[i][l];
        ok[l] = oks[l] != 0.0;      /* an all-ones mask is a NaN: != 0 */
    }
}
#endif

static void rotor_estimate_lanes(const double *const b_in[LANES], const double *bound, estimate_t *out)
{
    double b[LANES][9], n[LANES][10], c2[LANES], c1[LANES], c0[LANES], fro[LANES], mu[LANES], tol[LANES],
        lo[LANES], dp[LANES];
    int e[LANES], its[LANES], redo[LANES];
    for (int l = 0; l < LANES; l++) {
        double m = 0.0;
        int finite = 1;
        for (int i = 0; i < 9; i++) {
            double a = fabs(b_in[l][i]);
            if (a > m) m = a;
            finite &= isfinite(b_in[l][i]) != 0;
        }
        redo[l] = !finite || m == 0;
        e[l] = kfrexp_exp(redo[l] ? 1.0 : m);
        double scale = kpow2(-e[l]);
        for (int i = 0; i < 9; i++) b[l][i] = b_in[l][i] * scale;
        if (redo[l])
            for (int i = 0; i < 9; i++) b[l][i] = i % 4 == 0 ? 0.5 : 0.0;     /* a harmless stand-in */
        const double *bl = b[l];
        horn_matrix(bl, n[l]);
        double fro2 = (bl[0] * bl[0] + bl[1] * bl[1] + bl[2] * bl[2] + bl[3] * bl[3] + bl[4] * bl[4] + bl[5] * bl[5]
                       + bl[6] * bl[6] + bl[7] * bl[7] + bl[8] * bl[8]);
        double det_b = (bl[0] * (bl[4] * bl[8] - bl[5] * bl[7]) - bl[1] * (bl[3] * bl[8] - bl[5] * bl[6])
                        + bl[2] * (bl[3] * bl[7] - bl[4] * bl[6]));
        c2[l] = -2.0 * fro2;
        c1[l] = -8.0 * det_b;
        c0[l] = det4_sym(n[l]);
        fro[l] = sqrt(fro2);
        mu[l] = SQRT3 * fro[l];
        if (bound[l] >= 0) {
            double hs = kldexp(bound[l], -e[l]);
            if (hs < mu[l]) mu[l] = hs;
        }
        tol[l] = 4.0 * EPS * fro[l];
        lo[l] = INV_SQRT3 * fro[l];
    }
    double g[LANES][10], m[LANES], delta[LANES], shift[LANES], v[LANES][4];
    int ok[LANES], act[LANES], done[LANES];
    for (int l = 0; l < LANES; l++) {
        delta[l] = SHIFT0 * fro[l];
        shift[l] = delta[l];
        act[l] = 1;
        ok[l] = 0;
    }
#ifdef HAVE_LANES_AVX2
    if (lanes_avx2) {
        newton_down_avx2(1, c2, c1, c0, mu, tol, lo, dp, its);
        top_eigen_avx2((const double(*)[10])n, mu, delta, g, ok);
        goto vectors;
    }
#endif
    newton_down_lanes(1, c2, c1, c0, mu, tol, lo, dp, its);
    /* top_eigenvector in every lane */
    for (int t = 0; t < SHIFT_TRIES; t++) {
        int any = 0;
        for (int l = 0; l < LANES; l++) {
            if (!act[l]) continue;
            ok[l] = cholesky_inverse(n[l], mu[l], shift[l], g[l]);
            if (ok[l]) {
                act[l] = 0;
                continue;
            }
            shift[l] = shift[l] * SHIFT_GROWTH;
            any = 1;
        }
        if (!any) break;
    }
    for (int l = 0; l < LANES; l++) {
        m[l] = mu[l] + shift[l];
        done[l] = !ok[l];
        act[l] = 1;
    }
    for (int t = 0; t < NEWTON_CAP; t++) {
        int any = 0;
        for (int l = 0; l < LANES; l++) {
            if (!act[l]) continue;
            double tr = g[l][0] + g[l][4] + g[l][7] + g[l][9];
            double step = tr != 0 ? 1.0 / tr : 0.0;
            if (!((step > 2.0 * delta[l]) && !done[l])) {
                act[l] = 0;
                continue;
            }
            double m_new = m[l] - step, g_new[10];
            if (!cholesky_inverse(n[l], m_new, 0.0, g_new)) {
                done[l] = 1;
                any = 1;
                continue;
            }
            m[l] = m_new;
            memcpy(g[l], g_new, sizeof g_new);
            any = 1;
        }
        if (!any) break;
    }
#ifdef HAVE_LANES_AVX2
vectors:;
#endif
    static const int col[4][4] = {{0, 1, 2, 3}, {1, 4, 5, 6}, {2, 5, 7, 8}, {3, 6, 8, 9}};
    double mu1[LANES], a1[LANES], cq[LANES], dq[LANES], nu[LANES], tolc[LANES], loc[LANES], dq2[LANES];
    int itc[LANES];
    for (int l = 0; l < LANES; l++) {
        const double *gl = g[l];
        double dg[4] = {gl[0], gl[4], gl[7], gl[9]};
        int k = 0;
        for (int i = 1; i < 4; i++)
            if (dg[i] > dg[k]) k = i;
        double a = gl[col[k][0]], bb = gl[col[k][1]], c = gl[col[k][2]], d = gl[col[k][3]];
        double w = gl[0] * a + gl[1] * bb + gl[2] * c + gl[3] * d;
        double x = gl[1] * a + gl[4] * bb + gl[5] * c + gl[6] * d;
        double y = gl[2] * a + gl[5] * bb + gl[7] * c + gl[8] * d;
        double z = gl[3] * a + gl[6] * bb + gl[8] * c + gl[9] * d;
        double norm = sqrt(w * w + x * x + y * y + z * z);
        double sign = w < 0 ? -1.0 : 1.0;
        double sc = sign / norm;
        v[l][0] = w * sc; v[l][1] = x * sc; v[l][2] = y * sc; v[l][3] = z * sc;
        mu1[l] = rayleigh(n[l], v[l]);
        a1[l] = c2[l] + mu1[l] * mu1[l];
        double spread = (2.0 / 3.0) * (-2.0 * c2[l] - mu1[l] * mu1[l] - mu1[l] * mu1[l] / 3.0);
        double start = -mu1[l] / 3.0 + sqrt(spread < 0.0 ? 0.0 : spread);
        if (!(start < mu1[l])) start = mu1[l];
        nu[l] = start;
        cq[l] = a1[l];
        dq[l] = c1[l] + mu1[l] * a1[l];
        tolc[l] = tol[l];
        loc[l] = -mu1[l] / 3.0;
    }
#ifdef HAVE_LANES_AVX2
    if (lanes_avx2)
        newton_down_avx2(0, mu1, cq, dq, nu, tolc, loc, dq2, itc);
    else
#endif
        newton_down_lanes(0, mu1, cq, dq, nu, tolc, loc, dq2, itc);
    for (int l = 0; l < LANES; l++) {
        double mu2 = (-mu1[l] / 3.0 > nu[l]) ? -mu1[l] / 3.0 : nu[l];
        double dp1 = (4.0 * mu1[l] * mu1[l] + 2.0 * c2[l]) * mu1[l] + c1[l];
        double mu1_2 = mu1[l] * mu1[l];
        double gap = mu1[l] > 0 ? (mu1[l] - mu2) / mu1[l] : 0.0;
        if (redo[l] || gap < GAP_RECHECK || dp1 < GAP_RECHECK * GAP_RECHECK * mu1_2 * mu1[l]
            || dq2[l] < GAP_RECHECK * mu1_2 || !ok[l]) {
            rotor_estimate(b_in[l], bound[l], &out[l]);
            continue;
        }
        memcpy(out[l].q, v[l], sizeof v[l]);
        out[l].mu1 = kldexp(mu1[l], e[l]);
        out[l].gap = gap;
        out[l].iterations = its[l];
        out[l].ok = ok[l];
    }
}

static void rotation_entries(const double *q, double *R)
{
    /* transform.rotation_entries: the rotation matrix of a unit quaternion (w, x, y, z) */
    double w = q[0], x = q[1], y = q[2], z = q[3];
    double xx = x * x, yy = y * y, zz = z * z, xy = x * y, xz = x * z, yz = y * z, wx = w * x, wy = w * y,
           wz = w * z;
    R[0] = 1.0 - 2.0 * (yy + zz); R[1] = 2.0 * (xy - wz); R[2] = 2.0 * (xz + wy);
    R[3] = 2.0 * (xy + wz); R[4] = 1.0 - 2.0 * (xx + zz); R[5] = 2.0 * (yz - wx);
    R[6] = 2.0 * (xz - wy); R[7] = 2.0 * (yz + wx); R[8] = 1.0 - 2.0 * (xx + yy);
}

/* ---------------------------------------------------------------------------------------------------------- */
/* Python bindings                                                                                            */

/* Layout of one problem's output row (the Python side reads it by these offsets, rotorreg/kernel.py). */
enum { O_B = 0, O_SPP = 9, O_SQQ = 10, O_CP = 11, O_CQ = 14, O_TOTAL = 17, O_Q = 18, O_MU1 = 22, O_GAP = 23,
       O_ITS = 24, O_OK = 25, O_R = 26, O_WIDTH = 35 };

static int is_real(PyArrayObject *a)
{
    int t = PyArray_TYPE(a);
    return t == NPY_DOUBLE || t == NPY_FLOAT;
}

/* a float64 or float32 array as it is (any strides), else a float64 copy */
static PyArrayObject *as_real(PyObject *o)
{
    if (PyArray_Check(o) && is_real((PyArrayObject *)o) && PyArray_ISNOTSWAPPED((PyArrayObject *)o)
        && PyArray_ISALIGNED((PyArrayObject *)o)) {
        Py_INCREF(o);
        return (PyArrayObject *)o;
    }
    return (PyArrayObject *)PyArray_FROMANY(o, NPY_DOUBLE, 0, 0, NPY_ARRAY_ALIGNED);
}

/* Iterate problems of a (..., N, 3) pair with optional (..., N) weights: offsets of problem `i` (C order of the
 * batch shape). */
static void problem_at(PyArrayObject *P, PyArrayObject *Q, PyArrayObject *W, int nb, npy_intp i, problem_t *pr)
{
    const npy_intp *shape = PyArray_DIMS(P);
    const char *p = PyArray_BYTES(P), *q = PyArray_BYTES(Q), *w = W ? PyArray_BYTES(W) : NULL;
    int wnd = W ? PyArray_NDIM(W) : 0;
    if (nb == 1) {          /* one batch axis (the usual case): no index arithmetic */
        p += i * PyArray_STRIDE(P, 0);
        q += i * PyArray_STRIDE(Q, 0);
        if (W && wnd > 1) w += i * PyArray_STRIDE(W, 0);
    }
    for (int d = nb == 1 ? -1 : nb - 1; d >= 0; d--) {
        npy_intp k = i % shape[d];
        i /= shape[d];
        p += k * PyArray_STRIDE(P, d);
        q += k * PyArray_STRIDE(Q, d);
        if (W && wnd > 1) w += k * PyArray_STRIDE(W, d - (nb - (wnd - 1)));
    }
    pr->p = p; pr->q = q; pr->w = w;
    pr->sp0 = PyArray_STRIDE(P, nb); pr->sp1 = PyArray_STRIDE(P, nb + 1);
    pr->sq0 = PyArray_STRIDE(Q, nb); pr->sq1 = PyArray_STRIDE(Q, nb + 1);
    pr->sw = W ? PyArray_STRIDE(W, wnd - 1) : 0;
    pr->p32 = PyArray_TYPE(P) == NPY_FLOAT;
    pr->q32 = PyArray_TYPE(Q) == NPY_FLOAT;
    pr->w32 = W ? PyArray_TYPE(W) == NPY_FLOAT : 0;
    pr->n = shape[nb];
}

static void solve_one(const problem_t *pr, int centre, int estimate, double *row)
{
    moments_t m;
    problem_moments(pr, centre, &m);
    memcpy(row + O_B, m.b, sizeof m.b);
    row[O_SPP] = m.spp;
    row[O_SQQ] = m.sqq;
    memcpy(row + O_CP, m.cp, sizeof m.cp);
    memcpy(row + O_CQ, m.cq, sizeof m.cq);
    row[O_TOTAL] = m.total;
    if (!estimate) return;
    estimate_t e;
    /* Cauchy-Schwarz: mu1 <= sqrt(Spp Sqq) (estimators._rotor) */
    rotor_estimate(m.b, sqrt(m.spp) * sqrt(m.sqq), &e);
    memcpy(row + O_Q, e.q, sizeof e.q);
    row[O_MU1] = e.mu1;
    row[O_GAP] = e.gap;
    row[O_ITS] = e.iterations;
    row[O_OK] = e.ok;
    rotation_entries(e.q, row + O_R);
}

/* True where the sums of squares or B over- or underflowed, or NaN/Inf came in (registration._needs_rescale) */
static int needs_rescale(const double *row)
{
    static const double HUGE_ = 8.452712498170644e+270, TINY_ = 1.1830521861667747e-271;   /* 2^900, 2^-900 */
    double chk = row[O_SPP] + row[O_SQQ];
    for (int i = 0; i < 9; i++) chk += row[O_B + i];
    return !isfinite(chk) || row[O_SPP] < TINY_ || row[O_SPP] > HUGE_ || row[O_SQQ] < TINY_ || row[O_SQQ] > HUGE_;
}

typedef struct {
    PyArrayObject *P, *Q, *W;
    int nb;
    npy_intp count, *next;     /* problems, and the first not yet taken (shared between the threads) */
    int centre, estimate;
    double *rows;
    int rescale, ok;
} batch_job_t;

/* Threads take the problems of a batch in chunks from a shared counter: a thread the machine delays holds
 * up no fixed half. Each problem's result does not depend on the thread that computes it. */
#define BATCH_CHUNK 256

static int next_chunk(npy_intp *next, npy_intp count, npy_intp *begin, npy_intp *end)
{
    npy_intp b = __atomic_fetch_add(next, (npy_intp)BATCH_CHUNK, __ATOMIC_RELAXED);
    if (b >= count) return 0;
    *begin = b;
    *end = b + BATCH_CHUNK < count ? b + BATCH_CHUNK : count;
    return 1;
}

static void write_estimate(const estimate_t *e, double *row)
{
    memcpy(row + O_Q, e->q, sizeof e->q);
    row[O_MU1] = e->mu1;
    row[O_GAP] = e->gap;
    row[O_ITS] = e->iterations;
    row[O_OK] = e->ok;
    rotation_entries(e->q, row + O_R);
}

/* The jobs of one call lie side by side (one cache line may hold two): each works on a copy and writes its
 * flags back once, so no thread writes a line another reads (false sharing stopped the threads scaling). */
static void *batch_job(void *arg)
{
    batch_job_t job = *(batch_job_t *)arg, *j = &job;
    npy_intp begin, end;
    while (next_chunk(j->next, j->count, &begin, &end)) {
        for (npy_intp i = begin; i < end; i += LANES) {        /* moments, then LANES estimates at a time */
            int nl = end - i < LANES ? (int)(end - i) : LANES;
            const double *b[LANES];
            double bound[LANES];
            estimate_t e[LANES];
            for (int l = 0; l < nl; l++) {
                problem_t pr;
                double *row = j->rows + (i + l) * O_WIDTH;
                problem_at(j->P, j->Q, j->W, j->nb, i + l, &pr);
                solve_one(&pr, j->centre, 0, row);
                j->rescale |= needs_rescale(row);
                b[l] = row + O_B;
                bound[l] = sqrt(row[O_SPP]) * sqrt(row[O_SQQ]);
            }
            if (!j->estimate) continue;
            if (nl < LANES) {
                for (int l = 0; l < nl; l++) rotor_estimate(b[l], bound[l], &e[l]);
            } else {
                rotor_estimate_lanes(b, bound, e);
            }
            for (int l = 0; l < nl; l++) {
                write_estimate(&e[l], j->rows + (i + l) * O_WIDTH);
                j->ok &= e[l].ok != 0;
            }
        }
    }
    ((batch_job_t *)arg)->rescale = job.rescale;
    ((batch_job_t *)arg)->ok = job.ok;
    return NULL;
}

static const char solve_doc[] =
    "solve(P, Q, W, centre, estimate) -> (rows, rescale, ok)\n\n"
    "Moments (and, if `estimate`, the rotor estimate) of every problem of (..., N, 3) arrays P, Q (float32 or\n"
    "float64, any strides) with optional (N,) or (..., N) weights W (or None). Shapes must already be valid.\n"
    "Each row: B (9), Spp, Sqq, centroid of P (3), of Q (3), total weight, quaternion (4), mu1, g_H,\n"
    "iterations, ok, R (9 row-major). `rescale`: some sums over- or underflowed (or NaN/Inf came in);\n"
    "`ok`: every estimate found a positive-definite shift.";

static PyObject *py_solve(PyObject *self, PyObject *args)
{
    PyObject *po, *qo, *wo;
    int centre, estimate;
    if (!PyArg_ParseTuple(args, "OOOpp", &po, &qo, &wo, &centre, &estimate)) return NULL;
    PyArrayObject *P = as_real(po), *Q = NULL, *W = NULL, *out = NULL;
    if (!P) return NULL;
    Q = as_real(qo);
    if (!Q) goto fail;
    if (wo != Py_None && !(W = as_real(wo))) goto fail;
    int nd = PyArray_NDIM(P);
    if (nd < 2 || PyArray_NDIM(Q) != nd || PyArray_DIM(P, nd - 1) != 3 ||
        !PyArray_CompareLists(PyArray_DIMS(P), PyArray_DIMS(Q), nd)) {
        PyErr_SetString(PyExc_ValueError, "solve: P and Q must have one shape (..., N, 3)");
        goto fail;
    }
    if (W) {
        int wnd = PyArray_NDIM(W);
        if (wnd < 1 || wnd > nd - 1 || !PyArray_CompareLists(PyArray_DIMS(W), PyArray_DIMS(P) + (nd - 1 - wnd), wnd)
            || (wnd > 1 && wnd != nd - 1)) {
            PyErr_SetString(PyExc_ValueError, "solve: W must have shape (N,) or (..., N)");
            goto fail;
        }
    }
    npy_intp dims[NPY_MAXDIMS];
    npy_intp count = 1;
    for (int d = 0; d < nd - 2; d++) {
        dims[d] = PyArray_DIM(P, d);
        count *= dims[d];
    }
    dims[nd - 2] = O_WIDTH;
    out = (PyArrayObject *)PyArray_SimpleNew(nd - 1, dims, NPY_DOUBLE);
    if (!out) goto fail;
    double *rows = (double *)PyArray_DATA(out);
    int nb = nd - 2;
    npy_intp n = PyArray_DIM(P, nd - 2);
    batch_job_t jobs[MAX_THREADS];
    npy_intp next = 0;
    int nt = count > 1 ? thread_count(count * n) : 1;
    if (nt > count) nt = (int)count;
    for (int t = 0; t < nt; t++) {
        batch_job_t j = {P, Q, W, nb, count, &next, centre, estimate, rows, 0, 1};
        jobs[t] = j;
    }
    if (count * n > 4096) {
        Py_BEGIN_ALLOW_THREADS
        run_jobs(batch_job, jobs, sizeof jobs[0], nt);
        Py_END_ALLOW_THREADS
    } else {
        run_jobs(batch_job, jobs, sizeof jobs[0], nt);
    }
    int rescale = 0, ok = 1;
    for (int t = 0; t < nt; t++) {
        rescale |= jobs[t].rescale;
        ok &= jobs[t].ok;
    }
    Py_DECREF(P);
    Py_DECREF(Q);
    Py_XDECREF(W);
    return Py_BuildValue("NOO", out, rescale ? Py_True : Py_False, ok ? Py_True : Py_False);
fail:
    Py_XDECREF(P);
    Py_XDECREF(Q);
    Py_XDECREF(W);
    Py_XDECREF(out);
    return NULL;
}

static const char rotor_doc[] =
    "rotor(b, bound) -> (q0, q1, q2, q3, mu1, gap, iterations, ok)\n\n"
    "rotor_from_covariance on one 9-tuple b (bound < 0: none).";

static PyObject *py_rotor(PyObject *self, PyObject *args)
{
    double b[9], bound;
    if (!PyArg_ParseTuple(args, "(ddddddddd)d", b, b + 1, b + 2, b + 3, b + 4, b + 5, b + 6, b + 7, b + 8, &bound))
        return NULL;
    estimate_t e;
    rotor_estimate(b, bound, &e);
    return Py_BuildValue("ddddddii", e.q[0], e.q[1], e.q[2], e.q[3], e.mu1, e.gap, e.iterations, e.ok);
}

/* The register() fast path for one small float64 problem without weights: validation of what the C side can
 * check, moments, estimate and transform in one call. Returns None when the general path must run (wrong
 * type/shape/dtype, N = 0, NaN/Inf, sums out of range): that path then gives the error or the rescaled answer. */
static const char register_doc[] =
    "register_single(P, Q, scale, trust=True) -> None or (R, t, s, q, gap, iterations, cp, cq, mu1, spp, trust)\n\n"
    "trust: the certificate and uncertainty tuple of trust.c (None with trust=False).";

static PyObject *py_register_single(PyObject *self, PyObject *args)
{
    PyObject *po, *qo;
    int scale, trust = 1;
    if (!PyArg_ParseTuple(args, "OOp|p", &po, &qo, &scale, &trust)) return NULL;
    if (!PyArray_CheckExact(po) || !PyArray_CheckExact(qo)) Py_RETURN_NONE;
    PyArrayObject *P = (PyArrayObject *)po, *Q = (PyArrayObject *)qo;
    if (PyArray_NDIM(P) != 2 || PyArray_NDIM(Q) != 2 || PyArray_TYPE(P) != NPY_DOUBLE
        || PyArray_TYPE(Q) != NPY_DOUBLE || PyArray_DIM(P, 1) != 3 || PyArray_DIM(Q, 1) != 3
        || PyArray_DIM(P, 0) != PyArray_DIM(Q, 0) || PyArray_DIM(P, 0) == 0 || !PyArray_ISNOTSWAPPED(P)
        || !PyArray_ISNOTSWAPPED(Q) || !PyArray_ISALIGNED(P) || !PyArray_ISALIGNED(Q))
        Py_RETURN_NONE;
    problem_t pr;
    problem_at(P, Q, NULL, 0, 0, &pr);
    double row[O_WIDTH];
    if (pr.n > 4096) {
        Py_BEGIN_ALLOW_THREADS
        solve_one(&pr, 1, 1, row);
        Py_END_ALLOW_THREADS
    } else {
        solve_one(&pr, 1, 1, row);
    }
    if (needs_rescale(row) || !isfinite(row[O_CP] + row[O_CP + 1] + row[O_CP + 2] + row[O_CQ] + row[O_CQ + 1]
                                        + row[O_CQ + 2]) || !row[O_OK])
        Py_RETURN_NONE;
    double s = 1.0;
    if (scale) s = row[O_SPP] > 0 ? row[O_MU1] / row[O_SPP] : 1.0;
    npy_intp d33[2] = {3, 3}, d3 = 3, d4 = 4;
    PyArrayObject *R = (PyArrayObject *)PyArray_SimpleNew(2, d33, NPY_DOUBLE);
    PyArrayObject *t = (PyArrayObject *)PyArray_SimpleNew(1, &d3, NPY_DOUBLE);
    PyArrayObject *q = (PyArrayObject *)PyArray_SimpleNew(1, &d4, NPY_DOUBLE);
    PyArrayObject *cp = (PyArrayObject *)PyArray_SimpleNew(1, &d3, NPY_DOUBLE);
    PyArrayObject *cq = (PyArrayObject *)PyArray_SimpleNew(1, &d3, NPY_DOUBLE);
    if (!R || !t || !q || !cp || !cq) {
        Py_XDECREF(R); Py_XDECREF(t); Py_XDECREF(q); Py_XDECREF(cp); Py_XDECREF(cq);
        return NULL;
    }
    double *r = PyArray_DATA(R), *tt = PyArray_DATA(t);
    memcpy(r, row + O_R, 9 * sizeof(double));
    memcpy(PyArray_DATA(q), row + O_Q, 4 * sizeof(double));
    memcpy(PyArray_DATA(cp), row + O_CP, 3 * sizeof(double));
    memcpy(PyArray_DATA(cq), row + O_CQ, 3 * sizeof(double));
    const double *c = row + O_CP, *d = row + O_CQ;
    for (int i = 0; i < 3; i++) tt[i] = d[i] - s * (r[3 * i] * c[0] + r[3 * i + 1] * c[1] + r[3 * i + 2] * c[2]);
    PyObject *tr = Py_None;     /* the certificate and uncertainty (trust.c) */
    if (!trust)
        Py_INCREF(tr);
    else if (!(tr = trust_of_fit(&pr, row + O_B, row[O_SPP], row[O_SQQ], row[O_TOTAL], row + O_Q, r, s, tt, c, scale))) {
        Py_DECREF(R); Py_DECREF(t); Py_DECREF(q); Py_DECREF(cp); Py_DECREF(cq);
        return NULL;
    }
    return Py_BuildValue("NNdNdiNNddN", R, t, s, q, row[O_GAP], (int)row[O_ITS], cp, cq, row[O_MU1], row[O_SPP], tr);
}

/* The estimate_rotation() fast path: one or a batch of float64/float32 problems without weights, uncentred;
 * only what the result needs is written (quaternion, matrix, g_H, iterations; no 35-wide rows). */
typedef struct {
    PyArrayObject *P, *Q;
    int nb;
    npy_intp count, *next;
    double *q, *R, *gap;
    npy_int64 *its;
    int bad, degenerate;
} estimate_job_t;

static void *estimate_job(void *arg)
{
    estimate_job_t job = *(estimate_job_t *)arg, *j = &job;     /* a copy: see batch_job */
    npy_intp begin, end;
    while (next_chunk(j->next, j->count, &begin, &end)) {
        for (npy_intp i = begin; i < end; i += LANES) {        /* LANES problems at a time */
            int nl = end - i < LANES ? (int)(end - i) : LANES;
            moments_t m[LANES];
            estimate_t e[LANES];
            const double *b[LANES];
            double bound[LANES];
            for (int l = 0; l < nl; l++) {
                problem_t pr;
                problem_at(j->P, j->Q, NULL, j->nb, i + l, &pr);
                problem_moments(&pr, 0, &m[l]);
                double chk[O_WIDTH];
                memcpy(chk + O_B, m[l].b, sizeof m[l].b);
                chk[O_SPP] = m[l].spp;
                chk[O_SQQ] = m[l].sqq;
                j->bad |= needs_rescale(chk);
                b[l] = m[l].b;
                bound[l] = sqrt(m[l].spp) * sqrt(m[l].sqq);     /* Cauchy-Schwarz (estimators._rotor) */
            }
            if (nl < LANES) {
                for (int l = 0; l < nl; l++) rotor_estimate(b[l], bound[l], &e[l]);
            } else {
                rotor_estimate_lanes(b, bound, e);
            }
            for (int l = 0; l < nl; l++) {
                npy_intp k = i + l;
                j->bad |= !e[l].ok;
                j->degenerate |= !(e[l].gap >= DEGENERATE_BELOW);
                memcpy(j->q + 4 * k, e[l].q, sizeof e[l].q);
                rotation_entries(e[l].q, j->R + 9 * k);
                j->gap[k] = e[l].gap;
                j->its[k] = e[l].iterations;
            }
        }
    }
    ((estimate_job_t *)arg)->bad = job.bad;
    ((estimate_job_t *)arg)->degenerate = job.degenerate;
    return NULL;
}

static const char estimate_doc[] =
    "estimate(P, Q, allow_degenerate) -> None or (quaternion, matrix, g_H, iterations)\n\n"
    "estimate_rotation(P, Q) (rotor, no weights, no centring) on (..., N, 3) float64 or float32 arrays in one\n"
    "call. None where the general path must run (another input, N = 0, NaN/Inf, sums out of range, no\n"
    "positive-definite shift, or g_H < 1e-10 without allow_degenerate): it then gives the error or answer.";

static PyObject *py_estimate(PyObject *self, PyObject *args)
{
    PyObject *po, *qo;
    int allow;
    if (!PyArg_ParseTuple(args, "OOp", &po, &qo, &allow)) return NULL;
    if (!PyArray_CheckExact(po) || !PyArray_CheckExact(qo)) Py_RETURN_NONE;
    PyArrayObject *P = (PyArrayObject *)po, *Q = (PyArrayObject *)qo;
    int nd = PyArray_NDIM(P);
    if (nd < 2 || PyArray_NDIM(Q) != nd || !is_real(P) || !is_real(Q) || PyArray_DIM(P, nd - 1) != 3
        || !PyArray_CompareLists(PyArray_DIMS(P), PyArray_DIMS(Q), nd) || PyArray_DIM(P, nd - 2) == 0
        || !PyArray_ISNOTSWAPPED(P) || !PyArray_ISNOTSWAPPED(Q) || !PyArray_ISALIGNED(P) || !PyArray_ISALIGNED(Q))
        Py_RETURN_NONE;
    int nb = nd - 2;
    npy_intp dims[NPY_MAXDIMS + 1], count = 1, n = PyArray_DIM(P, nb);
    for (int d = 0; d < nb; d++) {
        dims[d] = PyArray_DIM(P, d);
        count *= dims[d];
    }
    if (count == 0) Py_RETURN_NONE;
    PyArrayObject *qa, *Ra, *ga = NULL, *ia = NULL;
    double gap1;
    npy_int64 its1;
    dims[nb] = 4;
    qa = (PyArrayObject *)PyArray_SimpleNew(nb + 1, dims, NPY_DOUBLE);
    dims[nb] = 3;
    dims[nb + 1] = 3;
    Ra = (PyArrayObject *)PyArray_SimpleNew(nb + 2, dims, NPY_DOUBLE);
    if (nb > 0) {
        ga = (PyArrayObject *)PyArray_SimpleNew(nb, dims, NPY_DOUBLE);
        ia = (PyArrayObject *)PyArray_SimpleNew(nb, dims, NPY_INT64);
    }
    if (!qa || !Ra || (nb > 0 && (!ga || !ia))) goto fail;
    estimate_job_t jobs[MAX_THREADS];
    npy_intp next = 0;
    int nt = count > 1 ? thread_count(count * n) : 1;
    if (nt > count) nt = (int)count;
    for (int t = 0; t < nt; t++) {
        estimate_job_t j = {P, Q, nb, count, &next, PyArray_DATA(qa), PyArray_DATA(Ra),
                            nb > 0 ? PyArray_DATA(ga) : &gap1, nb > 0 ? PyArray_DATA(ia) : &its1, 0, 0};
        jobs[t] = j;
    }
    if (count * n > 4096) {
        Py_BEGIN_ALLOW_THREADS
        run_jobs(estimate_job, jobs, sizeof jobs[0], nt);
        Py_END_ALLOW_THREADS
    } else {
        run_jobs(estimate_job, jobs, sizeof jobs[0], nt);
    }
    int bad = 0, degenerate = 0;
    for (int t = 0; t < nt; t++) {
        bad |= jobs[t].bad;
        degenerate |= jobs[t].degenerate;
    }
    if (bad || (degenerate && !allow)) {
        Py_DECREF(qa); Py_DECREF(Ra); Py_XDECREF(ga); Py_XDECREF(ia);
        Py_RETURN_NONE;
    }
    if (nb == 0) return Py_BuildValue("NNdL", qa, Ra, gap1, (long long)its1);
    return Py_BuildValue("NNNN", qa, Ra, ga, ia);
fail:
    Py_XDECREF(qa); Py_XDECREF(Ra); Py_XDECREF(ga); Py_XDECREF(ia);
    return NULL;
}

static PyObject *py_threads(PyObject *self, PyObject *args)
{
    Py_ssize_t n = -1;
    if (!PyArg_ParseTuple(args, "|n", &n)) return NULL;
    Py_ssize_t old = per_thread;
    if (n > 0) per_thread = n;
    return PyLong_FromSsize_t(old);
}

static PyObject *py_use_moments(PyObject *self, PyObject *args)
{
    const char *name;
    if (!PyArg_ParseTuple(args, "s", &name)) return NULL;
    if (strcmp(name, "baseline") == 0) {
        problem_moments = problem_moments_base;
        lanes_avx2 = 0;
        Py_RETURN_NONE;
    }
    if (strcmp(name, "best") == 0) {
        choose_moments();
        Py_RETURN_NONE;
    }
    PyErr_SetString(PyExc_ValueError, "use_moments: expected 'baseline' or 'best'");
    return NULL;
}

PyObject *py_stream_moments(PyObject *self, PyObject *args);   /* stream.c */
PyObject *py_stream_residuals(PyObject *self, PyObject *args);

static PyMethodDef methods[] = {
    {"use_moments", py_use_moments, METH_VARARGS,
     "use_moments('baseline' | 'best'): the moments loop built for the baseline, or the best the processor runs "
     "(tests)"},
    {"threads", py_threads, METH_VARARGS,
     "threads([per_thread]) -> the previous value: a problem or batch is shared between the cores from "
     "2 * per_thread points (tests, benchmarks)"},
    {"solve", py_solve, METH_VARARGS, solve_doc},
    {"rotor", py_rotor, METH_VARARGS, rotor_doc},
    {"register_single", py_register_single, METH_VARARGS, register_doc},
    {"distances", py_distances, METH_VARARGS, distances_doc},
    {"stream_moments", py_stream_moments, METH_VARARGS,
     "stream_moments(state, P, p_scale_offset, Q, q_scale_offset, w): add a chunk pair to streamed moments (stream.c)"},
    {"stream_residuals", py_stream_residuals, METH_VARARGS,
     "stream_residuals(P, p_so, Q, q_so, w, A, cp, cq, out2, hist) -> (sum w|(q-cq)-(p-cp)A|^2, sum w|q-p|^2, "
     "max |(q-cq)-(p-cp)A|^2) (stream.c)"},
    {"trust_assess", py_trust_assess, METH_VARARGS, trust_assess_doc},
    {"estimate", py_estimate, METH_VARARGS, estimate_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_ckernel",
                                    "The compiled core of rotorreg's rotor estimator (see rotorreg/kernel.py).", -1,
                                    methods};

PyMODINIT_FUNC PyInit__ckernel(void)
{
    import_array();
    cores = sysconf(_SC_NPROCESSORS_ONLN);
    if (cores < 1) cores = 1;
    const char *variant = choose_moments();
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    PyModule_AddIntConstant(m, "WIDTH", O_WIDTH);
    PyModule_AddIntConstant(m, "BLOCK", KERNEL_BLOCK);
    PyModule_AddStringConstant(m, "MOMENTS", variant);
    return m;
}
