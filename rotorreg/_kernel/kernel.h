/* The compiled kernel's two translation units: moments.c (the pass over the data) and kernel.c (the rotor
 * estimate and the Python bindings). */
#ifndef ROTORREG_KERNEL_H
#define ROTORREG_KERNEL_H

#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

typedef ptrdiff_t kidx_t;

typedef struct {
    double b[9], spp, sqq, cp[3], cq[3], total;
} moments_t;

/* One problem's data: base pointers, strides in bytes (point, coordinate), element type. */
typedef struct {
    const char *p, *q, *w;
    kidx_t sp0, sp1, sq0, sq1, sw;
    int p32, q32, w32;
    kidx_t n;
} problem_t;


/* Moments of one problem: one pass over blocks of KERNEL_BLOCK points, shared between threads when large
 * (moments.c, built for the baseline and, on x86-64, for AVX2+FMA). */
void problem_moments_base(const problem_t *pr, int centre, moments_t *m);
void problem_moments_avx2(const problem_t *pr, int centre, moments_t *m);

/* Threads for `work` points: 1 below a size worth sharing, else up to the cores (kernel.c). */
int thread_count(kidx_t work);

/* fn on each of nt jobs (an array of `size`-byte records): the first on the calling thread, the others on threads
 * of their own; all finished on return (threads.c) */
void run_jobs(void *(*fn)(void *), void *jobs, size_t size, int nt);

/* The report's residual pass (residuals.c): a method of the module, declared here for kernel.c's table. */
#ifdef Py_PYTHON_H
extern const char distances_doc[];
PyObject *py_distances(PyObject *self, PyObject *args);
#endif

/* Jacobi eigen-solver of a symmetric 4x4 matrix given by its 10 upper entries, row by row: eigenvalues ascending,
 * eigenvectors as the columns of V (kernel.c; trust.c uses it too). */
void jacobi4(const double *n, double lam[4], double V[4][4]);

/* 2^k exactly: ldexp(1, k) without a library call in the normal range */
static inline double kpow2(int k)
{
    if (k < -1022 || k > 1023) return ldexp(1.0, k);
    uint64_t u = (uint64_t)(k + 1023) << 52;
    double d;
    memcpy(&d, &u, sizeof d);
    return d;
}

/* ldexp(x, k): one multiplication where 2^k is a normal double (exact, or rounded once, as ldexp rounds) */
static inline double kldexp(double x, int k)
{
    return k >= -1022 && k <= 1023 ? x * kpow2(k) : ldexp(x, k);
}

/* frexp(m, &e)'s e, from the bits where m is a normal double */
static inline int kfrexp_exp(double m)
{
    uint64_t u;
    memcpy(&u, &m, sizeof u);
    int b = (int)((u >> 52) & 0x7ff), e;
    if (b == 0 || b == 0x7ff) {
        frexp(m, &e);
        return e;
    }
    return b - 1022;
}

/* Compensated (Neumaier) addition: *s + x with the rounding error kept in *c. */
static inline void kadd(double *s, double *c, double x)
{
    double t = *s + x;
    if (fabs(*s) >= fabs(x)) *c += (*s - t) + x;
    else *c += (x - t) + *s;
    *s = t;
}

/* Add one block to the running moments of a pass (moments.c, stream.c). o = [W, Σw(x−c) (3), Σw(y−d) (3),
 * Σw(x−c)(y−d)ᵀ (9), Σw|x−c|², Σw|y−d|²] of the block about its provisional centre (c, d). The block's moments
 * about its exact mean c + r add up with compensation in sum/comp; its mean, as an offset from the first block's
 * centre ref, is merged into the running mean e by Welford/Chan, the between-block term in `between`. The first
 * block (*first set) starts the reference and the mean. */
static inline void merge_block(const double *o, const double *c, const double *d, double *sum, double *comp,
                               double *between, double *ref_p, double *ref_q, double *ep, double *eq, double *W,
                               int *first)
{
    const double Wb = o[0];
    double r[3], u[3];
    for (int i = 0; i < 3; i++) {
        r[i] = o[1 + i] / Wb;
        u[i] = o[4 + i] / Wb;
    }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) kadd(&sum[3 * i + j], &comp[3 * i + j], o[7 + 3 * i + j] - Wb * r[i] * u[j]);
    kadd(&sum[9], &comp[9], o[16] - Wb * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]));
    kadd(&sum[10], &comp[10], o[17] - Wb * (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]));
    if (*first) {
        for (int i = 0; i < 3; i++) {
            ref_p[i] = c[i];
            ref_q[i] = d[i];
            ep[i] = r[i];
            eq[i] = u[i];
        }
        *W = Wb;
        *first = 0;
        return;
    }
    const double Wn = *W + Wb, f = Wb / Wn, g = *W * Wb / Wn;
    double dp[3], dq[3];
    for (int i = 0; i < 3; i++) {
        dp[i] = ((c[i] - ref_p[i]) + r[i]) - ep[i];
        dq[i] = ((d[i] - ref_q[i]) + u[i]) - eq[i];
    }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) between[3 * i + j] += g * dp[i] * dq[j];
    between[9] += g * (dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]);
    between[10] += g * (dq[0] * dq[0] + dq[1] * dq[1] + dq[2] * dq[2]);
    for (int i = 0; i < 3; i++) {
        ep[i] += f * dp[i];
        eq[i] += f * dq[i];
    }
    *W = Wn;
}

#ifndef KERNEL_BLOCK
#define KERNEL_BLOCK 256
#endif
#define MAX_THREADS 8

#endif
