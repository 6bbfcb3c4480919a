/* rotorreg._ckernel, part 3: the two passes of a streamed alignment over one chunk of a pair of files
 * (rotorreg/stream.py holds the numpy reference of both and the loop over the chunks).
 *
 * A chunk is a (k, 3) buffer of int32 (a LAS file's stored X, Y, Z, with its scales and offsets), float32 or
 * float64, of any strides and alignment (a view into the file's point records). Its coordinates are
 * x = X·scale + offset in double, each operation rounded as numpy rounds it (this file is built with
 * kernel.c's flags: no contraction into FMA), so they are laspy's coordinates bit for bit.
 *   - stream_moments adds a chunk pair to running moments kept in a state buffer, by the algorithm of
 *     moments.c (blocks of 256 points: the first centred at its mean, every later one at the running mean and
 *     corrected by its residual mean, block means merged by Welford/Chan updates as offsets from the first,
 *     the within-block sums added with Neumaier's compensation), so no offset of ~1e6 costs digits;
 *   - stream_residuals computes |(q − c_q) − (p − c_p)·A|² per pair (the residual of q ≈ p·A + t with
 *     t = c_q − c_p·A, centred so that no offset of the data rounds the product) (stored as float32 or float64 for the median, and
 *     counted in a histogram of the top 16 bits of the stored value, which orders positive floats: the median
 *     is then selected from one bin), the sums of it and of |q − p|² (weighted where weights are given)
 *     and its largest value.
 * The sums run in 4 interleaved partial sums per block (vector registers; AVX2 where the processor has it).
 * Both release the GIL while they run.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "kernel.h"

#define SBLOCK 256
#define STATE_LEN 47 /* W, ref_p, ref_q, ep, eq, sum[11], comp[11], between[11], started */

typedef struct {
    Py_buffer view;
    const char *base;
    Py_ssize_t k, s0, s1;
    char kind; /* 'i' int32, 'f' float32, 'd' float64 */
    double scale[3], offset[3];
} coords_t;

static char buffer_kind(const Py_buffer *v)
{
    const char *f = v->format ? v->format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    if (f[0] && !f[1]) {
        if (f[0] == 'i' && v->itemsize == 4) return 'i';
        if (f[0] == 'l' && v->itemsize == 4) return 'i';
        if (f[0] == 'f' && v->itemsize == 4) return 'f';
        if (f[0] == 'd' && v->itemsize == 8) return 'd';
    }
    return 0;
}

static int read_doubles(PyObject *obj, double *out, Py_ssize_t n, const char *what)
{
    Py_buffer v;
    if (PyObject_GetBuffer(obj, &v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    int ok = buffer_kind(&v) == 'd' && v.len == n * (Py_ssize_t)sizeof(double);
    if (ok) memcpy(out, v.buf, n * sizeof(double));
    PyBuffer_Release(&v);
    if (!ok) PyErr_Format(PyExc_ValueError, "%s: expected %zd contiguous float64 values", what, n);
    return ok ? 0 : -1;
}

/* A (k, 3) chunk; `so` is None, or for int32 six float64 values: the scales, then the offsets. */
static int get_coords(PyObject *obj, PyObject *so, coords_t *c)
{
    memset(c, 0, sizeof *c);
    if (PyObject_GetBuffer(obj, &c->view, PyBUF_STRIDES | PyBUF_FORMAT) < 0) return -1;
    Py_buffer *v = &c->view;
    c->kind = buffer_kind(v);
    if (!c->kind || v->ndim != 2 || v->shape[1] != 3) {
        PyBuffer_Release(v);
        PyErr_SetString(PyExc_ValueError, "expected a (k, 3) array of int32, float32 or float64");
        return -1;
    }
    c->base = (const char *)v->buf;
    c->k = v->shape[0];
    c->s0 = v->strides[0];
    c->s1 = v->strides[1];
    for (int j = 0; j < 3; j++) c->scale[j] = 1.0;
    if (c->kind == 'i') {
        double so6[6];
        if (so == Py_None || read_doubles(so, so6, 6, "scale_offset") < 0) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "int32 coordinates need their scales and offsets");
            PyBuffer_Release(v);
            return -1;
        }
        memcpy(c->scale, so6, 3 * sizeof(double));
        memcpy(c->offset, so6 + 3, 3 * sizeof(double));
    } else if (so != Py_None) {
        PyBuffer_Release(v);
        PyErr_SetString(PyExc_ValueError, "scales and offsets apply to int32 coordinates only");
        return -1;
    }
    return 0;
}

#define LANES 4
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define CLONES __attribute__((target_clones("avx2", "default")))
#else
#define CLONES
#endif

/* Rows [start, start + k) as doubles, one array per coordinate: v[j][i]. */
static inline void load_block(const coords_t *c, Py_ssize_t start, Py_ssize_t k, double v[3][SBLOCK])
{
    const char *a = c->base + start * c->s0;
    const Py_ssize_t s0 = c->s0, s1 = c->s1;
    if (c->kind == 'i') {
        const double a0 = c->scale[0], a1 = c->scale[1], a2 = c->scale[2];
        const double b0 = c->offset[0], b1 = c->offset[1], b2 = c->offset[2];
        for (Py_ssize_t i = 0; i < k; i++, a += s0) {
            int32_t x, y, z;
            memcpy(&x, a, 4);
            memcpy(&y, a + s1, 4);
            memcpy(&z, a + 2 * s1, 4);
            v[0][i] = (double)x * a0 + b0;
            v[1][i] = (double)y * a1 + b1;
            v[2][i] = (double)z * a2 + b2;
        }
    } else if (c->kind == 'f') {
        for (Py_ssize_t i = 0; i < k; i++, a += s0) {
            float x, y, z;
            memcpy(&x, a, 4);
            memcpy(&y, a + s1, 4);
            memcpy(&z, a + 2 * s1, 4);
            v[0][i] = x;
            v[1][i] = y;
            v[2][i] = z;
        }
    } else {
        for (Py_ssize_t i = 0; i < k; i++, a += s0) {
            memcpy(&v[0][i], a, 8);
            memcpy(&v[1][i], a + s1, 8);
            memcpy(&v[2][i], a + 2 * s1, 8);
        }
    }
}

/* o = [W, Σw(x−c) (3), Σw(y−d) (3), Σw(x−c)(y−d)ᵀ (9), Σw|x−c|², Σw|y−d|²] of one block (k ≤ SBLOCK), summed
 * in LANES interleaved partial sums (so that the loop runs in vector registers) added at the end. */
#define NSUMS 17
static inline void lane_sums(double acc[NSUMS][LANES], int l, double wi, double p0, double p1, double p2, double q0,
                             double q1, double q2)
{
    const double v0 = wi * p0, v1 = wi * p1, v2 = wi * p2;
    acc[0][l] += v0; acc[1][l] += v1; acc[2][l] += v2;
    acc[3][l] += wi * q0; acc[4][l] += wi * q1; acc[5][l] += wi * q2;
    acc[6][l] += v0 * q0; acc[7][l] += v0 * q1; acc[8][l] += v0 * q2;
    acc[9][l] += v1 * q0; acc[10][l] += v1 * q1; acc[11][l] += v1 * q2;
    acc[12][l] += v2 * q0; acc[13][l] += v2 * q1; acc[14][l] += v2 * q2;
    acc[15][l] += v0 * p0 + v1 * p1 + v2 * p2;
    acc[16][l] += wi * (q0 * q0 + q1 * q1 + q2 * q2);
}

CLONES
static void block_sums(Py_ssize_t k, double x[3][SBLOCK], double y[3][SBLOCK], const double *w, const double *c,
                       const double *d, double *o)
{
    double acc[NSUMS][LANES] = {{0}};
    double W = 0;
    Py_ssize_t i = 0;
    if (w) {
        for (; i + LANES <= k; i += LANES)
            for (int l = 0; l < LANES; l++)
                lane_sums(acc, l, w[i + l], x[0][i + l] - c[0], x[1][i + l] - c[1], x[2][i + l] - c[2],
                          y[0][i + l] - d[0], y[1][i + l] - d[1], y[2][i + l] - d[2]);
        for (; i < k; i++)
            lane_sums(acc, 0, w[i], x[0][i] - c[0], x[1][i] - c[1], x[2][i] - c[2], y[0][i] - d[0],
                      y[1][i] - d[1], y[2][i] - d[2]);
        for (i = 0; i < k; i++) W += w[i];
    } else {
        for (; i + LANES <= k; i += LANES)
            for (int l = 0; l < LANES; l++)
                lane_sums(acc, l, 1.0, x[0][i + l] - c[0], x[1][i + l] - c[1], x[2][i + l] - c[2],
                          y[0][i + l] - d[0], y[1][i + l] - d[1], y[2][i + l] - d[2]);
        for (; i < k; i++)
            lane_sums(acc, 0, 1.0, x[0][i] - c[0], x[1][i] - c[1], x[2][i] - c[2], y[0][i] - d[0],
                      y[1][i] - d[1], y[2][i] - d[2]);
        W = (double)k;
    }
    o[0] = W;
    for (int j = 0; j < NSUMS; j++) o[1 + j] = (acc[j][0] + acc[j][1]) + (acc[j][2] + acc[j][3]);
}

static void chunk_moments(const coords_t *P, const coords_t *Q, const double *w, double *st)
{
    double *W = &st[0], *ref_p = &st[1], *ref_q = &st[4], *ep = &st[7], *eq = &st[10];
    double *sum = &st[13], *comp = &st[24], *between = &st[35];
    double bx[3][SBLOCK], by[3][SBLOCK];
    for (Py_ssize_t s = 0; s < P->k; s += SBLOCK) {
        const Py_ssize_t k = P->k - s < SBLOCK ? P->k - s : SBLOCK;
        load_block(P, s, k, bx);
        load_block(Q, s, k, by);
        const double *wb = w ? w + s : NULL;
        const int first = st[46] == 0.0;
        double c[3] = {0, 0, 0}, d[3] = {0, 0, 0}, o[18];
        if (!first) {
            for (int i = 0; i < 3; i++) {
                c[i] = ref_p[i] + ep[i];
                d[i] = ref_q[i] + eq[i];
            }
        } else {                       /* the first block: its plain mean as the provisional centre */
            double t = 0;
            for (Py_ssize_t i = 0; i < k; i++) {
                const double wi = wb ? wb[i] : 1.0;
                t += wi;
                for (int j = 0; j < 3; j++) {
                    c[j] += wi * bx[j][i];
                    d[j] += wi * by[j][i];
                }
            }
            for (int j = 0; j < 3; j++) {
                c[j] = t > 0 ? c[j] / t : 0.0;
                d[j] = t > 0 ? d[j] / t : 0.0;
            }
        }
        block_sums(k, bx, by, wb, c, d, o);
        if (!(o[0] > 0)) continue;
        int start = st[46] == 0.0;
        merge_block(o, c, d, sum, comp, between, ref_p, ref_q, ep, eq, W, &start);
        st[46] = 1.0;
    }
}

/* Squared residuals of one block: out2[i] = |(y − cq) − (x − cp)·A|² (centred: no offset of the data rounds the
 * product), sums (weighted) of it and of |y − x|², the largest. */
CLONES
static void block_residuals(Py_ssize_t k, double x[3][SBLOCK], double y[3][SBLOCK], const double *w, const double *A,
                            const double *cp, const double *cq, double *out2, double *sums)
{
    double sa[LANES] = {0}, sb[LANES] = {0}, top[LANES] = {0};
    Py_ssize_t i = 0;
#define RESIDUAL(l, i, wi)                                                                                     \
    do {                                                                                                       \
        const double x0 = x[0][i], x1 = x[1][i], x2 = x[2][i], y0 = y[0][i], y1 = y[1][i], y2 = y[2][i];       \
        const double u0 = x0 - cp[0], u1 = x1 - cp[1], u2 = x2 - cp[2];                                       \
        const double d0 = (y0 - cq[0]) - (u0 * A[0] + u1 * A[3] + u2 * A[6]);                                  \
        const double d1 = (y1 - cq[1]) - (u0 * A[1] + u1 * A[4] + u2 * A[7]);                                  \
        const double d2 = (y2 - cq[2]) - (u0 * A[2] + u1 * A[5] + u2 * A[8]);                                  \
        const double e0 = y0 - x0, e1 = y1 - x1, e2 = y2 - x2;                                                 \
        const double ra = d0 * d0 + d1 * d1 + d2 * d2, rb = e0 * e0 + e1 * e1 + e2 * e2;                       \
        sa[l] += (wi) * ra;                                                                                    \
        sb[l] += (wi) * rb;                                                                                    \
        top[l] = ra > top[l] ? ra : top[l];                                                                    \
        out2[i] = ra;                                                                                          \
    } while (0)
    if (w) {
        for (; i + LANES <= k; i += LANES)
            for (int l = 0; l < LANES; l++) RESIDUAL(l, i + l, w[i + l]);
        for (; i < k; i++) RESIDUAL(0, i, w[i]);
    } else {
        for (; i + LANES <= k; i += LANES)
            for (int l = 0; l < LANES; l++) RESIDUAL(l, i + l, 1.0);
        for (; i < k; i++) RESIDUAL(0, i, 1.0);
    }
#undef RESIDUAL
    sums[0] = (sa[0] + sa[1]) + (sa[2] + sa[3]);
    sums[1] = (sb[0] + sb[1]) + (sb[2] + sb[3]);
    double m = top[0] > top[1] ? top[0] : top[1], m2 = top[2] > top[3] ? top[2] : top[3];
    sums[2] = m > m2 ? m : m2;
}

static int get_pair(PyObject *p, PyObject *pso, PyObject *q, PyObject *qso, PyObject *wobj, coords_t *P,
                    coords_t *Q, Py_buffer *wv)
{
    if (get_coords(p, pso, P) < 0) return -1;
    if (get_coords(q, qso, Q) < 0) {
        PyBuffer_Release(&P->view);
        return -1;
    }
    wv->obj = NULL;
    const char *err = P->k != Q->k ? "the two chunks differ in length" : NULL;
    if (!err && wobj != Py_None) {
        if (PyObject_GetBuffer(wobj, wv, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
            PyBuffer_Release(&P->view);
            PyBuffer_Release(&Q->view);
            return -1;
        }
        if (buffer_kind(wv) != 'd' || wv->len != P->k * (Py_ssize_t)sizeof(double))
            err = "weights: expected one contiguous float64 per pair";
    }
    if (err) {
        PyBuffer_Release(&P->view);
        PyBuffer_Release(&Q->view);
        if (wv->obj) PyBuffer_Release(wv);
        wv->obj = NULL;
        PyErr_SetString(PyExc_ValueError, err);
        return -1;
    }
    return 0;
}

static void release_pair(coords_t *P, coords_t *Q, Py_buffer *wv)
{
    PyBuffer_Release(&P->view);
    PyBuffer_Release(&Q->view);
    if (wv->obj) PyBuffer_Release(wv);
}

PyObject *py_stream_moments(PyObject *self, PyObject *args)
{
    PyObject *state, *p, *pso, *q, *qso, *wobj;
    if (!PyArg_ParseTuple(args, "OOOOOO", &state, &p, &pso, &q, &qso, &wobj)) return NULL;
    Py_buffer sv;
    if (PyObject_GetBuffer(state, &sv, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE | PyBUF_FORMAT) < 0) return NULL;
    if (buffer_kind(&sv) != 'd' || sv.len != STATE_LEN * (Py_ssize_t)sizeof(double)) {
        PyBuffer_Release(&sv);
        PyErr_Format(PyExc_ValueError, "state: expected %d contiguous float64 values", STATE_LEN);
        return NULL;
    }
    coords_t P, Q;
    Py_buffer wv;
    if (get_pair(p, pso, q, qso, wobj, &P, &Q, &wv) < 0) {
        PyBuffer_Release(&sv);
        return NULL;
    }
    Py_BEGIN_ALLOW_THREADS
    chunk_moments(&P, &Q, wv.obj ? (const double *)wv.buf : NULL, (double *)sv.buf);
    Py_END_ALLOW_THREADS
    release_pair(&P, &Q, &wv);
    PyBuffer_Release(&sv);
    Py_RETURN_NONE;
}

PyObject *py_stream_residuals(PyObject *self, PyObject *args)
{
    PyObject *p, *pso, *q, *qso, *wobj, *aobj, *cpobj, *cqobj, *outobj, *histobj;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOO", &p, &pso, &q, &qso, &wobj, &aobj, &cpobj, &cqobj, &outobj, &histobj))
        return NULL;
    double A[9], cp[3], cq[3];
    if (read_doubles(aobj, A, 9, "A") < 0 || read_doubles(cpobj, cp, 3, "cp") < 0 || read_doubles(cqobj, cq, 3, "cq") < 0)
        return NULL;
    coords_t P, Q;
    Py_buffer wv, ov;
    if (get_pair(p, pso, q, qso, wobj, &P, &Q, &wv) < 0) return NULL;
    if (PyObject_GetBuffer(outobj, &ov, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE | PyBUF_FORMAT) < 0) {
        release_pair(&P, &Q, &wv);
        return NULL;
    }
    const char ok = buffer_kind(&ov);
    if ((ok != 'f' && ok != 'd') || ov.len != P.k * ov.itemsize) {
        release_pair(&P, &Q, &wv);
        PyBuffer_Release(&ov);
        PyErr_SetString(PyExc_ValueError, "out: expected one contiguous float32 or float64 per pair");
        return NULL;
    }
    Py_buffer hv;
    hv.obj = NULL;
    if (histobj != Py_None) {
        if (PyObject_GetBuffer(histobj, &hv, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
            release_pair(&P, &Q, &wv);
            PyBuffer_Release(&ov);
            return NULL;
        }
        if (hv.len != 65536 * (Py_ssize_t)sizeof(uint64_t)) {
            release_pair(&P, &Q, &wv);
            PyBuffer_Release(&ov);
            PyBuffer_Release(&hv);
            PyErr_SetString(PyExc_ValueError, "hist: expected 65536 uint64 counts");
            return NULL;
        }
    }
    const double *w = wv.obj ? (const double *)wv.buf : NULL;
    uint64_t *hist = hv.obj ? (uint64_t *)hv.buf : NULL;
    double sa = 0, ca = 0, sb = 0, cb = 0, top = 0;
    Py_BEGIN_ALLOW_THREADS
    double bx[3][SBLOCK], by[3][SBLOCK], r2[SBLOCK], sums[3];
    for (Py_ssize_t s = 0; s < P.k; s += SBLOCK) {
        const Py_ssize_t k = P.k - s < SBLOCK ? P.k - s : SBLOCK;
        load_block(&P, s, k, bx);
        load_block(&Q, s, k, by);
        block_residuals(k, bx, by, w ? w + s : NULL, A, cp, cq, r2, sums);
        kadd(&sa, &ca, sums[0]);
        kadd(&sb, &cb, sums[1]);
        top = sums[2] > top ? sums[2] : top;
        if (ok == 'f') {
            float *o = (float *)ov.buf + s;
            for (Py_ssize_t i = 0; i < k; i++) o[i] = (float)r2[i];
            if (hist) {
                for (Py_ssize_t i = 0; i < k; i++) {
                    uint32_t bits;
                    memcpy(&bits, &o[i], 4);
                    hist[bits >> 16]++;
                }
            }
        } else {
            double *o = (double *)ov.buf + s;
            memcpy(o, r2, k * sizeof(double));
            if (hist) {
                for (Py_ssize_t i = 0; i < k; i++) {
                    uint64_t bits;
                    memcpy(&bits, &o[i], 8);
                    hist[bits >> 48]++;
                }
            }
        }
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&hv);
    release_pair(&P, &Q, &wv);
    PyBuffer_Release(&ov);
    return Py_BuildValue("ddd", sa + ca, sb + cb, top);
}
