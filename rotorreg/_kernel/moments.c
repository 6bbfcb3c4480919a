/* rotorreg._ckernel, part 1: the moments of the data in one pass (see kernel.c for the whole).
 *
 * Compiled with contraction into fused multiply-add allowed (meson.build): the sums need not match the numpy
 * reference bit for bit, only to rounding (tests/test_kernel.py). On x86-64 this file is built twice, for the
 * baseline (problem_moments_base) and with AVX2 and FMA (problem_moments_avx2); kernel.c picks the one the
 * processor runs.
 */
#define _POSIX_C_SOURCE 200809L
#include <math.h>
#include <string.h>

#include "kernel.h"

#ifndef MOMENTS_VARIANT
#define MOMENTS_VARIANT base
#endif
#define MOMENTS_CAT(a, b) a##_##b
#define MOMENTS_NAME(a, b) MOMENTS_CAT(a, b)
#define problem_moments MOMENTS_NAME(problem_moments, MOMENTS_VARIANT)

static inline const double *block_rows(const char *base, kidx_t s0, kidx_t s1, int f32, kidx_t start,
                                       kidx_t k, double *buf)
{
    const char *a = base + start * s0;
    if (!f32 && s0 == 3 * (kidx_t)sizeof(double) && s1 == (kidx_t)sizeof(double)) return (const double *)a;
    for (kidx_t i = 0; i < k; i++, a += s0) {
        if (f32) {
            buf[3 * i] = *(const float *)a; buf[3 * i + 1] = *(const float *)(a + s1); buf[3 * i + 2] = *(const float *)(a + 2 * s1);
        } else {
            buf[3 * i] = *(const double *)a; buf[3 * i + 1] = *(const double *)(a + s1); buf[3 * i + 2] = *(const double *)(a + 2 * s1);
        }
    }
    return buf;
}

static inline const double *block_weights(const problem_t *pr, kidx_t start, kidx_t k, double *buf)
{
    const char *a = pr->w + start * pr->sw;
    if (!pr->w32 && pr->sw == (kidx_t)sizeof(double)) return (const double *)a;
    if (pr->w32) {
        for (kidx_t i = 0; i < k; i++, a += pr->sw) buf[i] = *(const float *)a;
    } else {
        for (kidx_t i = 0; i < k; i++, a += pr->sw) buf[i] = *(const double *)a;
    }
    return buf;
}

#if !(defined(__AVX2__) && defined(__FMA__))      /* the baseline build's; the AVX2+FMA build has its own below */
/* Sums of one block of k points (columns x, y; weights w or NULL) shifted by a provisional centre (c, d):
 * out = [W, Σw(x−c) (3), Σw(y−d) (3), Σw(x−c)(y−d)ᵀ (9), Σw|x−c|², Σw|y−d|²]. */
static void block_sums_plain(kidx_t k, const double *x, const double *y, const double *w, const double *c,
                                const double *d, double *out, int prefetch)
{
    (void)prefetch;
    const double c0 = c[0], c1 = c[1], c2 = c[2], d0 = d[0], d1 = d[1], d2 = d[2];
    double W = 0, r0 = 0, r1 = 0, r2 = 0, u0 = 0, u1 = 0, u2 = 0;
    double b00 = 0, b01 = 0, b02 = 0, b10 = 0, b11 = 0, b12 = 0, b20 = 0, b21 = 0, b22 = 0, pp = 0, qq = 0;
    if (w) {
#pragma omp simd reduction(+ : W, r0, r1, r2, u0, u1, u2, b00, b01, b02, b10, b11, b12, b20, b21, b22, pp, qq)
        for (kidx_t i = 0; i < k; i++) {
            const double wi = w[i];
            const double p0 = x[3 * i] - c0, p1 = x[3 * i + 1] - c1, p2 = x[3 * i + 2] - c2;
            const double q0 = y[3 * i] - d0, q1 = y[3 * i + 1] - d1, q2 = y[3 * i + 2] - d2;
            const double v0 = wi * p0, v1 = wi * p1, v2 = wi * p2;
            W += wi;
            r0 += v0; r1 += v1; r2 += v2;
            u0 += wi * q0; u1 += wi * q1; u2 += wi * q2;
            b00 += v0 * q0; b01 += v0 * q1; b02 += v0 * q2;
            b10 += v1 * q0; b11 += v1 * q1; b12 += v1 * q2;
            b20 += v2 * q0; b21 += v2 * q1; b22 += v2 * q2;
            pp += v0 * p0 + v1 * p1 + v2 * p2;
            qq += wi * (q0 * q0 + q1 * q1 + q2 * q2);
        }
    } else {
        W = (double)k;
#pragma omp simd reduction(+ : r0, r1, r2, u0, u1, u2, b00, b01, b02, b10, b11, b12, b20, b21, b22, pp, qq)
        for (kidx_t i = 0; i < k; i++) {
            const double p0 = x[3 * i] - c0, p1 = x[3 * i + 1] - c1, p2 = x[3 * i + 2] - c2;
            const double q0 = y[3 * i] - d0, q1 = y[3 * i + 1] - d1, q2 = y[3 * i + 2] - d2;
            r0 += p0; r1 += p1; r2 += p2;
            u0 += q0; u1 += q1; u2 += q2;
            b00 += p0 * q0; b01 += p0 * q1; b02 += p0 * q2;
            b10 += p1 * q0; b11 += p1 * q1; b12 += p1 * q2;
            b20 += p2 * q0; b21 += p2 * q1; b22 += p2 * q2;
            pp += p0 * p0 + p1 * p1 + p2 * p2;
            qq += q0 * q0 + q1 * q1 + q2 * q2;
        }
    }
    out[0] = W;
    out[1] = r0; out[2] = r1; out[3] = r2; out[4] = u0; out[5] = u1; out[6] = u2;
    out[7] = b00; out[8] = b01; out[9] = b02; out[10] = b10; out[11] = b11; out[12] = b12;
    out[13] = b20; out[14] = b21; out[15] = b22; out[16] = pp; out[17] = qq;
}
#endif

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>

/* block_sums for AVX2+FMA. Four points (x y z x y z ...) are transposed into three vectors of x, y and z in
 * registers (three 128-bit loads, three inserts, three shuffles per array); pass 1 shifts (and weights) them,
 * sums them and their squares and stores them; pass 2 forms the nine entries of B with every accumulator in a
 * register. The block stays in L1 between the passes. */
static inline double hsum4(__m256d v)
{
    __m128d a = _mm_add_pd(_mm256_castpd256_pd128(v), _mm256_extractf128_pd(v, 1));
    return _mm_cvtsd_f64(_mm_add_sd(a, _mm_unpackhi_pd(a, a)));
}

/* x, y, z of points 4g..4g+3 of the rows a (3 doubles each) */
static inline void load_soa(const double *a, __m256d *X, __m256d *Y, __m256d *Z)
{
    __m256d m0 = _mm256_insertf128_pd(_mm256_castpd128_pd256(_mm_loadu_pd(a)), _mm_loadu_pd(a + 6), 1);
    __m256d m1 = _mm256_insertf128_pd(_mm256_castpd128_pd256(_mm_loadu_pd(a + 2)), _mm_loadu_pd(a + 8), 1);
    __m256d m2 = _mm256_insertf128_pd(_mm256_castpd128_pd256(_mm_loadu_pd(a + 4)), _mm_loadu_pd(a + 10), 1);
    *X = _mm256_shuffle_pd(m0, m1, 0xA);
    *Y = _mm256_shuffle_pd(m0, m2, 0x5);
    *Z = _mm256_shuffle_pd(m1, m2, 0xA);
}

/* pass 1 for one array over `full` groups of four points: buf (x4 y4 z4 per group) = wm (a − cen), where wm
 * is w for the source (weighted) and 1 for the target; S = Σ w (a − cen) per coordinate; returns Σ w |a − cen|² */
static inline __attribute__((always_inline)) double shift_soa_body(kidx_t full, const double *a, const double *w,
                                                                    int weigh, const double *cen, double *buf,
                                                                    double *S, int prefetch)
{
    const __m256d C0 = _mm256_set1_pd(cen[0]), C1 = _mm256_set1_pd(cen[1]), C2 = _mm256_set1_pd(cen[2]);
    __m256d S0 = _mm256_setzero_pd(), S1 = S0, S2 = S0, SQ = S0;
    for (kidx_t g = 0; g < full; g++) {
        __m256d X, Y, Z;
        /* the next block's rows, 1.5 cache lines per group, while this one is computed: from memory the pass
         * otherwise waits on each block (a prefetch never faults, past the end included) */
        if (prefetch) {
            __builtin_prefetch(a + 12 * g + 3 * KERNEL_BLOCK, 0, 3);
            __builtin_prefetch(a + 12 * g + 3 * KERNEL_BLOCK + 8, 0, 3);
        }
        load_soa(a + 12 * g, &X, &Y, &Z);
        X = _mm256_sub_pd(X, C0);
        Y = _mm256_sub_pd(Y, C1);
        Z = _mm256_sub_pd(Z, C2);
        if (w) {
            __m256d wg = _mm256_loadu_pd(w + 4 * g);
            __m256d VX = _mm256_mul_pd(wg, X), VY = _mm256_mul_pd(wg, Y), VZ = _mm256_mul_pd(wg, Z);
            SQ = _mm256_add_pd(SQ, _mm256_fmadd_pd(VZ, Z, _mm256_fmadd_pd(VY, Y, _mm256_mul_pd(VX, X))));
            S0 = _mm256_add_pd(S0, VX);
            S1 = _mm256_add_pd(S1, VY);
            S2 = _mm256_add_pd(S2, VZ);
            if (weigh) {
                X = VX;
                Y = VY;
                Z = VZ;
            }
        } else {
            SQ = _mm256_add_pd(SQ, _mm256_fmadd_pd(Z, Z, _mm256_fmadd_pd(Y, Y, _mm256_mul_pd(X, X))));
            S0 = _mm256_add_pd(S0, X);
            S1 = _mm256_add_pd(S1, Y);
            S2 = _mm256_add_pd(S2, Z);
        }
        _mm256_store_pd(buf + 12 * g, X);
        _mm256_store_pd(buf + 12 * g + 4, Y);
        _mm256_store_pd(buf + 12 * g + 8, Z);
    }
    S[0] = hsum4(S0);
    S[1] = hsum4(S1);
    S[2] = hsum4(S2);
    return hsum4(SQ);
}

/* shift_soa_body with the weights and the prefetch decided once, outside the loop (the compiler keeps both tests
 * inside it otherwise: 4 of ~30 instructions per group) */
static double shift_soa(kidx_t full, const double *a, const double *w, int weigh, const double *cen, double *buf,
                        double *S, int prefetch)
{
    if (w) return prefetch ? shift_soa_body(full, a, w, weigh, cen, buf, S, 1)
                           : shift_soa_body(full, a, w, weigh, cen, buf, S, 0);
    return prefetch ? shift_soa_body(full, a, NULL, 0, cen, buf, S, 1) : shift_soa_body(full, a, NULL, 0, cen, buf, S, 0);
}

static void block_sums_avx2(kidx_t k, const double *x, const double *y, const double *w, const double *c,
                            const double *d, double *out, int prefetch)
{
    double xb[3 * KERNEL_BLOCK + 12] __attribute__((aligned(32))), yb[3 * KERNEL_BLOCK + 12] __attribute__((aligned(32)));
    const kidx_t full = k / 4, groups = (k + 3) / 4;
    double r[3], u[3];
    double pp = shift_soa(full, x, w, 1, c, xb, r, prefetch);
    double qq = shift_soa(full, y, w, 0, d, yb, u, prefetch);
    double W = (double)k;
    if (w) {
        __m256d WS = _mm256_setzero_pd();
        for (kidx_t g = 0; g < full; g++) WS = _mm256_add_pd(WS, _mm256_loadu_pd(w + 4 * g));
        W = hsum4(WS);
    }
    if (groups > full) {          /* the last 1-3 points, zero-padded to a group */
        const __m256d zero = _mm256_setzero_pd();   /* three stores each: gcc's memset (rep stos) costs more */
        _mm256_store_pd(xb + 12 * full, zero);
        _mm256_store_pd(xb + 12 * full + 4, zero);
        _mm256_store_pd(xb + 12 * full + 8, zero);
        _mm256_store_pd(yb + 12 * full, zero);
        _mm256_store_pd(yb + 12 * full + 4, zero);
        _mm256_store_pd(yb + 12 * full + 8, zero);
        for (kidx_t i = 4 * full; i < k; i++) {
            double wi = w ? w[i] : 1.0;
            if (w) W += wi;
            for (int a = 0; a < 3; a++) {
                double p = x[3 * i + a] - c[a], q = y[3 * i + a] - d[a];
                xb[12 * full + 4 * a + (i - 4 * full)] = wi * p;
                yb[12 * full + 4 * a + (i - 4 * full)] = q;
                r[a] += wi * p;
                u[a] += wi * q;
                pp += wi * p * p;
                qq += wi * q * q;
            }
        }
    }
    /* pass 2: B, every accumulator in a register */
    __m256d B00 = _mm256_setzero_pd(), B01 = B00, B02 = B00, B10 = B00, B11 = B00, B12 = B00, B20 = B00, B21 = B00,
            B22 = B00;
    for (kidx_t g = 0; g < groups; g++) {
        const double *xg = xb + 12 * g, *yg = yb + 12 * g;
        __m256d X0 = _mm256_load_pd(xg), X1 = _mm256_load_pd(xg + 4), X2 = _mm256_load_pd(xg + 8);
        __m256d Y0 = _mm256_load_pd(yg), Y1 = _mm256_load_pd(yg + 4), Y2 = _mm256_load_pd(yg + 8);
        B00 = _mm256_fmadd_pd(X0, Y0, B00); B01 = _mm256_fmadd_pd(X0, Y1, B01); B02 = _mm256_fmadd_pd(X0, Y2, B02);
        B10 = _mm256_fmadd_pd(X1, Y0, B10); B11 = _mm256_fmadd_pd(X1, Y1, B11); B12 = _mm256_fmadd_pd(X1, Y2, B12);
        B20 = _mm256_fmadd_pd(X2, Y0, B20); B21 = _mm256_fmadd_pd(X2, Y1, B21); B22 = _mm256_fmadd_pd(X2, Y2, B22);
    }
    out[0] = W;
    for (int a = 0; a < 3; a++) {
        out[1 + a] = r[a];
        out[4 + a] = u[a];
    }
    out[7] = hsum4(B00); out[8] = hsum4(B01); out[9] = hsum4(B02);
    out[10] = hsum4(B10); out[11] = hsum4(B11); out[12] = hsum4(B12);
    out[13] = hsum4(B20); out[14] = hsum4(B21); out[15] = hsum4(B22);
    out[16] = pp;
    out[17] = qq;
}
#define block_sums block_sums_avx2

/* the four sums of the lanes of a, b, c, d: [Σa, Σb, Σc, Σd] */
static inline __m256d hsum4x4(__m256d a, __m256d b, __m256d c, __m256d d)
{
    __m256d ab = _mm256_hadd_pd(a, b), cd = _mm256_hadd_pd(c, d);      /* [a01, b01, a23, b23], [c01, d01, ...] */
    return _mm256_add_pd(_mm256_permute2f128_pd(ab, cd, 0x20), _mm256_permute2f128_pd(ab, cd, 0x31));
}

/* Uncentred sums of a few points (a batch member of estimate_rotation): out = [B (9), Σ|x|², Σ|y|²] in one loop
 * with every accumulator in a register (no shift, so no buffer and no second pass). The last 1-3 points: the last
 * four points loaded again with the lanes already summed zeroed (a zero adds nothing), or, below four points, a
 * zero-padded copy. */
static void small_uncentred(kidx_t k, const double *x, const double *y, double *out)
{
    __m256d B00 = _mm256_setzero_pd(), B01 = B00, B02 = B00, B10 = B00, B11 = B00, B12 = B00, B20 = B00, B21 = B00,
            B22 = B00, SP = B00, SQ = B00;
    const kidx_t full = k / 4, rest = k - 4 * full;
    double px[12], py[12];
    __m256d keep = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
    for (kidx_t g = 0; g <= full; g++) {
        const double *a = x + 12 * g, *b = y + 12 * g;
        if (g == full) {
            if (!rest) break;
            if (full) {            /* points k-4 .. k-1: the first 4 - rest of them are summed already */
                a = x + 3 * (k - 4);
                b = y + 3 * (k - 4);
                keep = _mm256_castsi256_pd(_mm256_set_epi64x(-1, rest > 1 ? -1 : 0, rest > 2 ? -1 : 0, 0));
            } else {
                for (int i = 0; i < 12; i++) {
                    px[i] = i < 3 * rest ? a[i] : 0.0;
                    py[i] = i < 3 * rest ? b[i] : 0.0;
                }
                a = px;
                b = py;
            }
        }
        __m256d X0, X1, X2, Y0, Y1, Y2;
        load_soa(a, &X0, &X1, &X2);
        load_soa(b, &Y0, &Y1, &Y2);
        if (g == full) {
            X0 = _mm256_and_pd(X0, keep); X1 = _mm256_and_pd(X1, keep); X2 = _mm256_and_pd(X2, keep);
            Y0 = _mm256_and_pd(Y0, keep); Y1 = _mm256_and_pd(Y1, keep); Y2 = _mm256_and_pd(Y2, keep);
        }
        B00 = _mm256_fmadd_pd(X0, Y0, B00); B01 = _mm256_fmadd_pd(X0, Y1, B01); B02 = _mm256_fmadd_pd(X0, Y2, B02);
        B10 = _mm256_fmadd_pd(X1, Y0, B10); B11 = _mm256_fmadd_pd(X1, Y1, B11); B12 = _mm256_fmadd_pd(X1, Y2, B12);
        B20 = _mm256_fmadd_pd(X2, Y0, B20); B21 = _mm256_fmadd_pd(X2, Y1, B21); B22 = _mm256_fmadd_pd(X2, Y2, B22);
        SP = _mm256_fmadd_pd(X2, X2, _mm256_fmadd_pd(X1, X1, _mm256_fmadd_pd(X0, X0, SP)));
        SQ = _mm256_fmadd_pd(Y2, Y2, _mm256_fmadd_pd(Y1, Y1, _mm256_fmadd_pd(Y0, Y0, SQ)));
    }
    _mm256_storeu_pd(out, hsum4x4(B00, B01, B02, B10));
    _mm256_storeu_pd(out + 4, hsum4x4(B11, B12, B20, B21));
    out[8] = hsum4(B22);
    out[9] = hsum4(SP);
    out[10] = hsum4(SQ);
}
#else
#define block_sums block_sums_plain

static void small_uncentred(kidx_t k, const double *x, const double *y, double *out)
{
    double o[18];
    const double zero[3] = {0, 0, 0};
    block_sums_plain(k, x, y, NULL, zero, zero, o, 0);
    memcpy(out, o + 7, 11 * sizeof(double));
}
#endif

/* Neumaier's compensated sum: the blocks' moments add up without a growing error. */
/* Moments of one problem in one pass over blocks of KERNEL_BLOCK points (the corrected two-pass algorithm per block,
 * without a second read of the data):
 *  - the first block is centred at its own mean (the only block read twice, from cache): that is the
 *    reference `ref`; every later block is shifted by the running mean so far (ref + e, a double: x − c is
 *    exact at large offsets), and its residual mean r = Σw(x − c)/W corrects the shift exactly;
 *  - blocks merge by Welford/Chan updates of their means as offsets from ref, so no subset far from the
 *    first points and no offset costs digits; the within-block moments add up with compensation. */
/* The moments of points [start, end) of a problem: centred moments (sum + compensation + between-block
 * part) about the mean ref + e. */
typedef struct {
    double W, ref_p[3], ref_q[3], ep[3], eq[3], M[11];
} partial_t;

/* Problems of this many points and more are read from memory, not cache: their blocks are prefetched (measured:
 * 20% faster at 1e6 points, 5% slower at 1e5, which stay in cache) */
#ifndef PREFETCH_FROM
#define PREFETCH_FROM 200000
#endif

static void range_moments(const problem_t *pr, int centre, kidx_t start, kidx_t end, partial_t *out)
{
    const int prefetch = pr->n >= PREFETCH_FROM;
    double bx[3 * KERNEL_BLOCK], by[3 * KERNEL_BLOCK], bw[KERNEL_BLOCK];
    double sum[11] = {0}, comp[11] = {0}, between[11] = {0};
    double W = 0.0, ref_p[3] = {0, 0, 0}, ref_q[3] = {0, 0, 0}, ep[3] = {0, 0, 0}, eq[3] = {0, 0, 0};
    int first = 1;
    for (kidx_t s = start; s < end; s += KERNEL_BLOCK) {
        kidx_t k = end - s < KERNEL_BLOCK ? end - s : KERNEL_BLOCK;
        const double *x = block_rows(pr->p, pr->sp0, pr->sp1, pr->p32, s, k, bx);
        const double *y = block_rows(pr->q, pr->sq0, pr->sq1, pr->q32, s, k, by);
        const double *w = pr->w ? block_weights(pr, s, k, bw) : NULL;
        double c[3] = {0, 0, 0}, d[3] = {0, 0, 0}, o[18];
        if (centre && !first) {
            for (int i = 0; i < 3; i++) {
                c[i] = ref_p[i] + ep[i];
                d[i] = ref_q[i] + eq[i];
            }
        } else if (centre) {           /* the first block: its plain mean as the provisional centre */
            double t = 0;
            for (kidx_t i = 0; i < k; i++) {
                double wi = w ? w[i] : 1.0;
                t += wi;
                for (int j = 0; j < 3; j++) {
                    c[j] += wi * x[3 * i + j];
                    d[j] += wi * y[3 * i + j];
                }
            }
            if (t > 0)
                for (int j = 0; j < 3; j++) {
                    c[j] /= t;
                    d[j] /= t;
                }
            else
                for (int j = 0; j < 3; j++) c[j] = d[j] = 0.0;
        }
        block_sums(k, x, y, w, c, d, o, prefetch);
        double Wb = o[0];
        if (!centre || !(Wb > 0)) {
            for (int i = 0; i < 11; i++) kadd(&sum[i], &comp[i], o[7 + i]);
            W += Wb;
            continue;
        }
        merge_block(o, c, d, sum, comp, between, ref_p, ref_q, ep, eq, &W, &first);
    }
    for (int i = 0; i < 11; i++) out->M[i] = (sum[i] + comp[i]) + between[i];
    memcpy(out->ref_p, ref_p, sizeof ref_p);
    memcpy(out->ref_q, ref_q, sizeof ref_q);
    memcpy(out->ep, ep, sizeof ep);
    memcpy(out->eq, eq, sizeof eq);
    out->W = W;
}

/* Chan's merge of the moments of two ranges (a <- a + b), the mean difference taken between references. */
static void merge_partial(partial_t *a, const partial_t *b, int centre)
{
    if (!centre || !(b->W > 0) || !(a->W > 0)) {
        for (int i = 0; i < 11; i++) a->M[i] += b->M[i];
        if (centre && !(a->W > 0)) {
            memcpy(a->ref_p, b->ref_p, sizeof a->ref_p);
            memcpy(a->ref_q, b->ref_q, sizeof a->ref_q);
            memcpy(a->ep, b->ep, sizeof a->ep);
            memcpy(a->eq, b->eq, sizeof a->eq);
        }
        a->W += b->W;
        return;
    }
    double Wn = a->W + b->W, f = b->W / Wn, g = a->W * b->W / Wn, dp[3], dq[3];
    for (int i = 0; i < 3; i++) {
        dp[i] = (b->ref_p[i] - a->ref_p[i]) + (b->ep[i] - a->ep[i]);
        dq[i] = (b->ref_q[i] - a->ref_q[i]) + (b->eq[i] - a->eq[i]);
    }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) a->M[3 * i + j] += b->M[3 * i + j] + g * dp[i] * dq[j];
    a->M[9] += b->M[9] + g * (dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]);
    a->M[10] += b->M[10] + g * (dq[0] * dq[0] + dq[1] * dq[1] + dq[2] * dq[2]);
    for (int i = 0; i < 3; i++) {
        a->ep[i] += f * dp[i];
        a->eq[i] += f * dq[i];
    }
    a->W = Wn;
}

static void finish_moments(const partial_t *a, moments_t *m)
{
    memcpy(m->b, a->M, 9 * sizeof(double));
    m->spp = a->M[9];
    m->sqq = a->M[10];
    for (int i = 0; i < 3; i++) {
        m->cp[i] = a->ref_p[i] + a->ep[i];
        m->cq[i] = a->ref_q[i] + a->eq[i];
    }
    m->total = a->W;
}

typedef struct {
    const problem_t *pr;
    int centre;
    kidx_t start, end;
    partial_t part;
} range_job_t;

static void *range_job(void *arg)
{
    range_job_t *j = (range_job_t *)arg;
    range_moments(j->pr, j->centre, j->start, j->end, &j->part);
    return NULL;
}

/* A small contiguous float64 problem without weights (a batch member): the same corrected two-pass sums as
 * one block, with no block machinery. */
#define SMALL 32

static void small_moments(const problem_t *pr, int centre, moments_t *m)
{
    const double *x = (const double *)pr->p, *y = (const double *)pr->q;
    const kidx_t n = pr->n;
    if (!centre) {
        double u[11];
        small_uncentred(n, x, y, u);
        memcpy(m->b, u, 9 * sizeof(double));
        m->spp = u[9];
        m->sqq = u[10];
        for (int i = 0; i < 3; i++) m->cp[i] = m->cq[i] = 0.0;
        m->total = (double)n;
        return;
    }
    double s0 = 0, s1 = 0, s2 = 0, t0 = 0, t1 = 0, t2 = 0, o[18];
    for (kidx_t i = 0; i < n; i++) {
        s0 += x[3 * i]; s1 += x[3 * i + 1]; s2 += x[3 * i + 2];
        t0 += y[3 * i]; t1 += y[3 * i + 1]; t2 += y[3 * i + 2];
    }
    const double c[3] = {s0 / n, s1 / n, s2 / n}, d[3] = {t0 / n, t1 / n, t2 / n};
    block_sums(n, x, y, NULL, c, d, o, 0);
    double W = o[0], r[3], u[3];
    for (int i = 0; i < 3; i++) {
        r[i] = o[1 + i] / W;
        u[i] = o[4 + i] / W;
    }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) m->b[3 * i + j] = o[7 + 3 * i + j] - W * r[i] * u[j];
    m->spp = o[16] - W * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
    m->sqq = o[17] - W * (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]);
    for (int i = 0; i < 3; i++) {
        m->cp[i] = c[i] + r[i];
        m->cq[i] = d[i] + u[i];
    }
    m->total = W;
}

void problem_moments(const problem_t *pr, int centre, moments_t *m)
{
    if (pr->n <= SMALL && !pr->w && !pr->p32 && !pr->q32 && pr->sp0 == 3 * (kidx_t)sizeof(double)
        && pr->sp1 == (kidx_t)sizeof(double) && pr->sq0 == 3 * (kidx_t)sizeof(double)
        && pr->sq1 == (kidx_t)sizeof(double)) {
        small_moments(pr, centre, m);
        return;
    }
    int nt = thread_count(pr->n);
    range_job_t jobs[MAX_THREADS];
    if (nt > 1) {              /* split at block boundaries, merge in order */
        kidx_t blocks = (pr->n + KERNEL_BLOCK - 1) / KERNEL_BLOCK;
        for (int t = 0; t < nt; t++) {
            jobs[t].pr = pr;
            jobs[t].centre = centre;
            jobs[t].start = (blocks * t / nt) * KERNEL_BLOCK;
            jobs[t].end = t == nt - 1 ? pr->n : (blocks * (t + 1) / nt) * KERNEL_BLOCK;
        }
        run_jobs(range_job, jobs, sizeof jobs[0], nt);
        for (int t = 1; t < nt; t++) merge_partial(&jobs[0].part, &jobs[t].part, centre);
    } else {
        range_moments(pr, centre, 0, pr->n, &jobs[0].part);
    }
    finish_moments(&jobs[0].part, m);
}

