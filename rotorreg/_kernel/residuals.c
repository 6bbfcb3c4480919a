/* The residual pass of the report: |Q_j + P_j·A − t| for every pair of a single (N, 3) float64 problem, in one
 * pass without temporaries (the numpy reference: rotorreg.registration._squared_distances and a square root).
 * Plain Python C API (buffer protocol): no numpy headers, so this file needs no import_array of its own. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#include "kernel.h"

static int get_buffer(PyObject *o, Py_buffer *view, int writable, Py_ssize_t items, const char *what)
{
    if (PyObject_GetBuffer(o, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return -1;
    if (view->itemsize != sizeof(double) || !view->format || strcmp(view->format, "d") != 0
        || view->len != items * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "distances: %s must be %zd contiguous float64 values", what, items);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

const char distances_doc[] =
    "distances(P, Q, A, t, out) -> max of the squared distances (NaN if any is NaN)\n"
    "out[j] = |Q[j] + P[j] @ A - t|, P and Q C-contiguous (N, 3) float64, A (3, 3), t (3,), out (N,)";

PyObject *py_distances(PyObject *self, PyObject *args)
{
    PyObject *po, *qo, *ao, *to, *oo;
    if (!PyArg_ParseTuple(args, "OOOOO", &po, &qo, &ao, &to, &oo)) return NULL;
    Py_buffer vo, vp, vq, va, vt;
    if (PyObject_GetBuffer(oo, &vo, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) return NULL;
    Py_ssize_t n = vo.len / (Py_ssize_t)sizeof(double);
    if (vo.itemsize != sizeof(double) || !vo.format || strcmp(vo.format, "d") != 0) {
        PyBuffer_Release(&vo);
        PyErr_SetString(PyExc_ValueError, "distances: out must be contiguous float64");
        return NULL;
    }
    if (get_buffer(po, &vp, 0, 3 * n, "P") < 0) { PyBuffer_Release(&vo); return NULL; }
    if (get_buffer(qo, &vq, 0, 3 * n, "Q") < 0) { PyBuffer_Release(&vo); PyBuffer_Release(&vp); return NULL; }
    if (get_buffer(ao, &va, 0, 9, "A") < 0) {
        PyBuffer_Release(&vo); PyBuffer_Release(&vp); PyBuffer_Release(&vq);
        return NULL;
    }
    if (get_buffer(to, &vt, 0, 3, "t") < 0) {
        PyBuffer_Release(&vo); PyBuffer_Release(&vp); PyBuffer_Release(&vq); PyBuffer_Release(&va);
        return NULL;
    }
    const double *P = vp.buf, *Q = vq.buf, *A = va.buf, *t = vt.buf;
    double *out = vo.buf, top = 0.0;
    int nan = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t j = 0; j < n; j++) {
        const double *p = P + 3 * j, *q = Q + 3 * j;
        double d0 = p[0] * A[0] + p[1] * A[3] + p[2] * A[6];
        double d1 = p[0] * A[1] + p[1] * A[4] + p[2] * A[7];
        double d2 = p[0] * A[2] + p[1] * A[5] + p[2] * A[8];
        d0 = (d0 + q[0]) - t[0];
        d1 = (d1 + q[1]) - t[1];
        d2 = (d2 + q[2]) - t[2];
        double s = d0 * d0 + d1 * d1 + d2 * d2;
        nan |= s != s;
        top = s > top ? s : top;
        out[j] = sqrt(s);
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&vo); PyBuffer_Release(&vp); PyBuffer_Release(&vq); PyBuffer_Release(&va);
    PyBuffer_Release(&vt);
    return PyFloat_FromDouble(nan ? NAN : top);
}
