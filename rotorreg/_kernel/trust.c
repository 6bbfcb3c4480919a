/* The optimality certificate and the first-order uncertainty of one registration, in O(1) after the moments.
 *
 * The numpy reference is rotorreg/trust.py (tests/test_trust.py pins the two to each other); the derivation is in
 * docs/uncertainty.md. Both work on Horn's matrix N(B) and the returned unit quaternion q, with the quantities
 *   lambda(q) = q^T N q,  gap = (mu1 - lambda(q)) / (mu1 - mu4),  certified: gap <= 1e-12,
 *   Cov(delta) = (2 sigma^2 / s) sum_k u_k u_k^T / (mu1 - mu_k),  u_k = vec(v_k (x) conj(v1)).
 * Here, without an eigen-decomposition on the usual path: the columns of T = [q, i(x)q, j(x)q, k(x)q] are
 * orthonormal, and in that basis T^T N T = [[lambda, g^T], [g, C]] (C 3x3, g ~ rounding at the optimum). Since
 * vec((e_a (x) q) (x) conj(q)) = e_a, the eigen-gap sum is (mu1 I - C)^-1 in the target frame; and the rotated
 * Horn matrix is Horn's matrix of R(q) B, so C and g cost one 3x3 product. The certificate: where lambda I - C is
 * positive definite (Sylvester's leading minors; its adjugate is the inverse), the top eigenvalue mu1 solves
 * mu - lambda = g^T (mu I - C)^-1 g, so 0 <= mu1 - lambda <= g^T (lambda I - C)^-1 g (an upper bound that
 * trusts neither the estimator's eigenvalue nor its vector); mu4 is C's smallest eigenvalue (to O(|g|^2)). Where
 * the factorisation fails or the bound is not rounding-sized, a cyclic Jacobi eigen-solver of N gives mu, v1
 * exactly as LAPACK would (to rounding), and the same formulas run in the basis of v1.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "kernel.h"
#include "trust.h"

#define CERTIFIED_BELOW 1e-12 /* rotorreg.trust.CERTIFIED_BELOW */
#define CANCELS_BELOW 1e-10   /* rotorreg.trust._CANCELS_BELOW */

typedef struct {
    double lam, gap, sigma2, cov[36];
    int certified, from_moments;
} trust_t;

/* Horn's matrix as a full 4x4 (rotorreg.rotor.horn_matrix), (w, x, y, z) order */
static void horn4(const double *b, double N[4][4])
{
    double bxx = b[0], bxy = b[1], bxz = b[2], byx = b[3], byy = b[4], byz = b[5], bzx = b[6], bzy = b[7],
           bzz = b[8];
    double n[10] = {bxx + byy + bzz, byz - bzy, bzx - bxz, bxy - byx, bxx - byy - bzz, bxy + byx, bzx + bxz,
                    -bxx + byy - bzz, byz + bzy, -bxx - byy + bzz};
    static const int idx[4][4] = {{0, 1, 2, 3}, {1, 4, 5, 6}, {2, 5, 7, 8}, {3, 6, 8, 9}};
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) N[i][j] = n[idx[i][j]];
}

/* adjugate of a symmetric 3x3 (adj M = det(M) M^-1) and det M; 0 where M is not positive definite (Sylvester) */
static int adj3(const double M[3][3], double X[3][3], double *det)
{
    X[0][0] = M[1][1] * M[2][2] - M[1][2] * M[1][2];
    X[0][1] = X[1][0] = M[0][2] * M[1][2] - M[0][1] * M[2][2];
    X[0][2] = X[2][0] = M[0][1] * M[1][2] - M[0][2] * M[1][1];
    X[1][1] = M[0][0] * M[2][2] - M[0][2] * M[0][2];
    X[1][2] = X[2][1] = M[0][1] * M[0][2] - M[0][0] * M[1][2];
    X[2][2] = M[0][0] * M[1][1] - M[0][1] * M[0][1];
    *det = M[0][0] * X[0][0] + M[0][1] * X[0][1] + M[0][2] * X[0][2];
    return M[0][0] > 0 && X[2][2] > 0 && *det > 0;
}

/* a lower bound of the largest eigenvalue of a symmetric positive definite 3x3: its largest diagonal entry and
 * |M|_F / sqrt(3) */
static double max_eig3_below(const double M[3][3])
{
    double d = M[0][0] > M[1][1] ? M[0][0] : M[1][1];
    d = d > M[2][2] ? d : M[2][2];
    double f2 = M[0][0] * M[0][0] + M[1][1] * M[1][1] + M[2][2] * M[2][2]
                + 2.0 * (M[0][1] * M[0][1] + M[0][2] * M[0][2] + M[1][2] * M[1][2]);
    double f = sqrt(f2 / 3.0);
    return d > f ? d : f;
}

/* eigen-decomposition of a symmetric 4x4: ascending mu, V[:, k] the eigenvector of mu[k] (kernel.c's Jacobi) */
static void jacobi_eigen4(const double N[4][4], double mu[4], double V[4][4])
{
    const double n[10] = {N[0][0], N[0][1], N[0][2], N[0][3], N[1][1], N[1][2], N[1][3], N[2][2], N[2][3], N[3][3]};
    jacobi4(n, mu, V);
}

/* Horn's matrix in the basis T = [v, i(x)v, j(x)v, k(x)v] of the unit quaternion v: T^T N(B) T = N(R(v) B), so
 * C = its lower 3x3 and g = its first column below lambda; returns lambda = v^T N v = tr(R(v) B) */
static double project(const double *b, const double *v, double C[3][3], double g[3])
{
    double w = v[0], x = v[1], y = v[2], z = v[3];
    double xx = x * x, yy = y * y, zz = z * z, xy = x * y, xz = x * z, yz = y * z, wx = w * x, wy = w * y,
           wz = w * z;
    double R[9] = {1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy), 2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz),
                   2.0 * (yz - wx), 2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)};
    double bp[9];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) bp[3 * i + j] = R[3 * i] * b[j] + R[3 * i + 1] * b[3 + j] + R[3 * i + 2] * b[6 + j];
    /* Horn's matrix of bp (horn4), its first column below lambda and its lower 3x3, entry by entry */
    double bxx = bp[0], bxy = bp[1], bxz = bp[2], byx = bp[3], byy = bp[4], byz = bp[5], bzx = bp[6], bzy = bp[7],
           bzz = bp[8];
    g[0] = byz - bzy;
    g[1] = bzx - bxz;
    g[2] = bxy - byx;
    C[0][0] = bxx - byy - bzz;
    C[0][1] = C[1][0] = bxy + byx;
    C[0][2] = C[2][0] = bzx + bxz;
    C[1][1] = -bxx + byy - bzz;
    C[1][2] = C[2][1] = byz + bzy;
    C[2][2] = -bxx - byy + bzz;
    return bxx + byy + bzz;
}

static double times2(double x, int k)
{
    return k ? kldexp(x, k) : x;
}

/* rotorreg.trust.assess for one problem; rss NaN: not given */
static void assess(const double *b_in, double spp, double sqq, double total, double n_used, int exp_p, int exp_q,
                   const double *q_in, const double *R, double s, const double *cp, int has_scale, double rss,
                   trust_t *out)
{
    /* B scaled by a power of two (exact) so that no product below over- or underflows */
    double m = 0.0;
    for (int i = 0; i < 9; i++) m = fabs(b_in[i]) > m ? fabs(b_in[i]) : m;
    int e = 0;
    if (m > 0 && isfinite(m)) e = kfrexp_exp(m);
    int plain = e > -1000 && e < 1000;     /* 2^±e normal: scale by multiplying */
    double b[9], down = kpow2(-e), up = kpow2(e);
    for (int i = 0; i < 9; i++) b[i] = plain ? b_in[i] * down : ldexp(b_in[i], -e);
    double nq = 1.0 / sqrt(q_in[0] * q_in[0] + q_in[1] * q_in[1] + q_in[2] * q_in[2] + q_in[3] * q_in[3]);
    double q[4] = {q_in[0] * nq, q_in[1] * nq, q_in[2] * nq, q_in[3] * nq};

    double C[3][3], g[3], M[3][3], X[3][3], det;
    double lam = project(b, q, C, g), mu1, gap = 1.0;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) M[i][j] = (i == j ? lam : 0.0) - C[i][j];
    int fast = adj3(M, X, &det), finite_cov = 1;
    if (fast) {
        /* mu1 - lambda <= g^T (lambda I - C)^-1 g =: bound; mu1 - mu4 = the largest eigenvalue of mu1 I - C, of
         * which max_eig3_below is a lower bound: the gap reported here is an upper bound of the true one */
        double bound = (g[0] * (X[0][0] * g[0] + 2.0 * (X[0][1] * g[1] + X[0][2] * g[2]))
                        + g[1] * (X[1][1] * g[1] + 2.0 * X[1][2] * g[2]) + X[2][2] * g[2] * g[2]) / det;
        double spread = max_eig3_below(M);
        double tr = M[0][0] + M[1][1] + M[2][2];
        if (!(bound <= 1e-17 * det / (tr * tr))) {   /* else below rounding of (lambda I - C)^-1 (lambda_min >= det/tr^2) */
            for (int i = 0; i < 3; i++) M[i][i] += bound;   /* mu1 I - C */
            fast = adj3(M, X, &det);
        }
        gap = spread > 0 ? bound / spread : 0.0;
        fast = fast && gap <= CERTIFIED_BELOW;
    }
    if (!fast) {
        /* the eigenvalues and top eigenvector of N itself; the covariance in the basis of v1 */
        double N[4][4], mu[4], V[4][4];
        horn4(b, N);
        jacobi_eigen4(N, mu, V);
        mu1 = mu[3];
        double spread = mu1 - mu[0], v1[4] = {V[0][3], V[1][3], V[2][3], V[3][3]};
        gap = spread > 0 ? (mu1 - lam > 0 ? mu1 - lam : 0.0) / spread : 0.0;
        project(b, v1, C, g);
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) M[i][j] = (i == j ? mu1 : 0.0) - C[i][j];
        finite_cov = adj3(M, X, &det);
    }
    lam = plain ? lam * up : ldexp(lam, e);

    /* the noise: sum w r^2 = Sqq - 2 s lambda(q) + s^2 Spp in the moments' units */
    double s_sc = times2(s, exp_p - exp_q);
    double big = sqq + s_sc * s_sc * spp;
    double rss_sc = sqq - 2.0 * s_sc * lam + s_sc * s_sc * spp;
    int from_moments = rss_sc > CANCELS_BELOW * big;
    if (!from_moments && !isnan(rss)) rss_sc = rss;
    if (rss_sc < 0) rss_sc = 0.0;
    double dof = 3.0 * n_used - (has_scale ? 7.0 : 6.0);
    double sigma2_sc = dof > 0 ? rss_sc / dof : NAN;
    double sigma2 = times2(sigma2_sc, 2 * exp_q);

    /* rotation: (2 sigma^2 / s) (mu1 I - C)^-1 = f adj, symmetric */
    double f = finite_cov ? 2.0 * sigma2_sc / s_sc / det : NAN;
    f = plain ? f * down : ldexp(f, -e);
    double c00 = f * X[0][0], c01 = f * X[0][1], c02 = f * X[0][2], c11 = f * X[1][1], c12 = f * X[1][2],
           c22 = f * X[2][2];
    /* translation t = q_bar - s R p_bar: dt = eps_bar + [a]x delta - ds a / s, a = s R p_bar; with A = [a]x:
     * cross = A cov_r, cov_t = cross A^T + sigma^2 / total I (+ var(s) (a/s)(a/s)^T) */
    double a0 = s * (R[0] * cp[0] + R[1] * cp[1] + R[2] * cp[2]), a1 = s * (R[3] * cp[0] + R[4] * cp[1] + R[5] * cp[2]),
           a2 = s * (R[6] * cp[0] + R[7] * cp[1] + R[8] * cp[2]);
    double x00 = a1 * c02 - a2 * c01, x01 = a1 * c12 - a2 * c11, x02 = a1 * c22 - a2 * c12;
    double x10 = a2 * c00 - a0 * c02, x11 = a2 * c01 - a0 * c12, x12 = a2 * c02 - a0 * c22;
    double x20 = a0 * c01 - a1 * c00, x21 = a0 * c11 - a1 * c01, x22 = a0 * c12 - a1 * c02;
    double var = sigma2 / total;
    double y00 = a1 * x02 - a2 * x01 + var, y01 = a2 * x00 - a0 * x02, y02 = a0 * x01 - a1 * x00;
    double y11 = a2 * x10 - a0 * x12 + var, y12 = a0 * x11 - a1 * x10, y22 = a0 * x21 - a1 * x20 + var;
    if (has_scale) {
        double spp_real = spp > 0 ? times2(spp, 2 * exp_p) : 0.0;
        double v = spp_real > 0 ? sigma2 / spp_real : 0.0, u0 = a0 / s, u1 = a1 / s, u2 = a2 / s;
        y00 += v * u0 * u0; y01 += v * u0 * u1; y02 += v * u0 * u2;
        y11 += v * u1 * u1; y12 += v * u1 * u2; y22 += v * u2 * u2;
    }
    double cov[36] = {c00, c01, c02, x00, x10, x20,
                      c01, c11, c12, x01, x11, x21,
                      c02, c12, c22, x02, x12, x22,
                      x00, x01, x02, y00, y01, y02,
                      x10, x11, x12, y01, y11, y12,
                      x20, x21, x22, y02, y12, y22};
    memcpy(out->cov, cov, sizeof cov);
    out->lam = lam;
    out->gap = gap;
    out->certified = gap <= CERTIFIED_BELOW;
    out->sigma2 = sigma2;
    out->from_moments = from_moments;
}

static PyObject *as_tuple(const trust_t *t)
{
    if (!PyArray_API && _import_array() < 0) return NULL;
    npy_intp d66[2] = {6, 6};
    PyArrayObject *cov = (PyArrayObject *)PyArray_SimpleNew(2, d66, NPY_DOUBLE);
    if (!cov) return NULL;
    memcpy(PyArray_DATA(cov), t->cov, sizeof t->cov);
    PyObject *out = PyTuple_New(6), *lam = PyFloat_FromDouble(t->lam), *gap = PyFloat_FromDouble(t->gap),
             *sigma2 = PyFloat_FromDouble(t->sigma2);
    if (!out || !lam || !gap || !sigma2) {
        Py_XDECREF(out); Py_XDECREF(lam); Py_XDECREF(gap); Py_XDECREF(sigma2); Py_DECREF(cov);
        return NULL;
    }
    PyObject *certified = t->certified ? Py_True : Py_False, *from_moments = t->from_moments ? Py_True : Py_False;
    Py_INCREF(certified);
    Py_INCREF(from_moments);
    PyTuple_SET_ITEM(out, 0, lam);
    PyTuple_SET_ITEM(out, 1, gap);
    PyTuple_SET_ITEM(out, 2, certified);
    PyTuple_SET_ITEM(out, 3, sigma2);
    PyTuple_SET_ITEM(out, 4, (PyObject *)cov);
    PyTuple_SET_ITEM(out, 5, from_moments);
    return out;
}

/* sum |q_j - s R p_j - t|^2 over a float64 problem (any strides) */
static double residual_sum(const problem_t *pr, const double *R, double s, const double *t)
{
    double acc = 0.0;
    for (kidx_t j = 0; j < pr->n; j++) {
        const char *pp = pr->p + j * pr->sp0, *qq = pr->q + j * pr->sq0;
        double p[3], d2 = 0.0;
        for (int i = 0; i < 3; i++) p[i] = *(const double *)(pp + i * pr->sp1);
        for (int i = 0; i < 3; i++) {
            double d = *(const double *)(qq + i * pr->sq1) - s * (R[3 * i] * p[0] + R[3 * i + 1] * p[1]
                                                                  + R[3 * i + 2] * p[2]) - t[i];
            d2 += d * d;
        }
        acc += d2;
    }
    return acc;
}

PyObject *trust_of_fit(const problem_t *pr, const double *b, double spp, double sqq, double total, const double *q,
                       const double *R, double s, const double *t, const double *cp, int has_scale)
{
    trust_t tr;
    double n = (double)pr->n;
    assess(b, spp, sqq, total, n, 0, 0, q, R, s, cp, has_scale, NAN, &tr);
    if (!tr.from_moments)
        assess(b, spp, sqq, total, n, 0, 0, q, R, s, cp, has_scale, residual_sum(pr, R, s, t), &tr);
    return as_tuple(&tr);
}

const char trust_assess_doc[] =
    "trust_assess(b, spp, sqq, total, n_used, exp_p, exp_q, q, R, s, cp, has_scale, rss) -> (lambda_q, gap, "
    "certified, sigma2, covariance, rss_from_moments)\n\n"
    "rotorreg.trust.assess for one problem: b a 9-tuple, q (4,), R (3, 3), cp (3,) float64 arrays or sequences,\n"
    "rss None or the sum of w (r / 2**exp_q)^2.";

static int doubles(PyObject *o, int n, double *out)
{
    PyArrayObject *a = (PyArrayObject *)PyArray_FROMANY(o, NPY_DOUBLE, 0, 0, NPY_ARRAY_CARRAY_RO);
    if (!a) return 0;
    if (PyArray_SIZE(a) != n) {
        Py_DECREF(a);
        PyErr_Format(PyExc_ValueError, "trust_assess: expected %d numbers", n);
        return 0;
    }
    memcpy(out, PyArray_DATA(a), n * sizeof(double));
    Py_DECREF(a);
    return 1;
}

PyObject *py_trust_assess(PyObject *self, PyObject *args)
{
    PyObject *bo, *qo, *ro, *co, *rsso;
    double spp, sqq, total, n_used, s, b[9], q[4], R[9], cp[3];
    int exp_p, exp_q, has_scale;
    if (!PyArg_ParseTuple(args, "OddddiiOOdOpO", &bo, &spp, &sqq, &total, &n_used, &exp_p, &exp_q, &qo, &ro, &s,
                          &co, &has_scale, &rsso))
        return NULL;
    if (!PyArray_API && _import_array() < 0) return NULL;
    if (!doubles(bo, 9, b) || !doubles(qo, 4, q) || !doubles(ro, 9, R) || !doubles(co, 3, cp)) return NULL;
    double rss = NAN;
    if (rsso != Py_None) {
        rss = PyFloat_AsDouble(rsso);
        if (rss == -1.0 && PyErr_Occurred()) return NULL;
    }
    trust_t tr;
    assess(b, spp, sqq, total, n_used, exp_p, exp_q, q, R, s, cp, has_scale, rss, &tr);
    return as_tuple(&tr);
}
