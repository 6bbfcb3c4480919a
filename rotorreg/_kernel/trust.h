/* The optimality certificate and the first-order uncertainty of one registration, from its moments (trust.c; the
 * numpy reference is rotorreg/trust.py, docs/uncertainty.md). */
#ifndef ROTORREG_TRUST_H
#define ROTORREG_TRUST_H

#include <Python.h>

#include "kernel.h"

/* The Python tuple (lambda_q, gap, certified, sigma2, covariance (6, 6) ndarray, rss_from_moments) of the fit
 * s R p + t of one float64 problem `pr` (n pairs, no weights) with centred moments b (9), spp, sqq, total, unit
 * quaternion q (4), R (9, row-major) and source centroid cp (3); NULL with a Python error set. Where the moments
 * cannot give the residual sum of squares (near noise-free data) it is summed over `pr` (one more pass). */
PyObject *trust_of_fit(const problem_t *pr, const double *b, double spp, double sqq, double total, const double *q,
                       const double *R, double s, const double *t, const double *cp, int has_scale);

/* trust_assess(b, spp, sqq, total, n_used, exp_p, exp_q, q, R, s, cp, has_scale, rss) -> the tuple above
 * (rotorreg.trust.assess for one problem; rss None or sum w (r / 2**exp_q)^2). */
PyObject *py_trust_assess(PyObject *self, PyObject *args);
extern const char trust_assess_doc[];

#endif
