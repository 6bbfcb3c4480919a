/* The compiled kernel's two translation units: moments.c (the pass over the data) and kernel.c (the rotor
 * estimate and the Python bindings). */
#ifndef ROTORREG_KERNEL_H
#define ROTORREG_KERNEL_H

#include <stddef.h>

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

/* The report's residual pass (residuals.c): a method of the module, declared here for kernel.c's table. */
#ifdef Py_PYTHON_H
extern const char distances_doc[];
PyObject *py_distances(PyObject *self, PyObject *args);
#endif

#ifndef KERNEL_BLOCK
#define KERNEL_BLOCK 256
#endif
#define MAX_THREADS 8

#endif
