/* rotorreg._ckernel: the threads that share a large problem or a batch (see kernel.c for the whole).
 *
 * Fresh threads per call. Kept helper threads were tried (spinning for 0.2 ms after a job, then sleeping on a
 * condition variable): on a two-core virtual machine the spinning helpers competed with OpenBLAS's own and every
 * call got slower, and waking a sleeping one cost as much as starting a thread.
 */
#define _POSIX_C_SOURCE 200809L
#include <pthread.h>
#include <stddef.h>

#include "kernel.h"

void run_jobs(void *(*fn)(void *), void *jobs, size_t size, int nt)
{
    char *j = (char *)jobs;
    pthread_t tid[MAX_THREADS];
    int started[MAX_THREADS] = {0};
    if (nt > MAX_THREADS) nt = MAX_THREADS;
    for (int t = 1; t < nt; t++) started[t] = pthread_create(&tid[t], NULL, fn, j + t * size) == 0;
    fn(j);
    for (int t = 1; t < nt; t++) {
        if (started[t]) pthread_join(tid[t], NULL);
        else fn(j + t * size);
    }
}
