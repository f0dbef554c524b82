/* Row ranges over OpenMP threads. The libraries link libgomp.so.1, which the loader resolves to
 * the copy PyTorch has already loaded, so these regions run on PyTorch's own thread pool (the
 * same threads that just ran a GEMM, still spinning for work) with its thread count
 * (torch.set_num_threads). A separate pool would fight those spinning threads for the cores. */
#ifndef DG_PARALLEL_H
#define DG_PARALLEL_H

#include <omp.h>
#include <stdint.h>

/* Threads for rows: at most max_threads (the caller passes torch.get_num_threads(); <= 0 means
 * OpenMP's default), fewer so that each thread gets at least min_rows. */
static inline int dg_threads(int64_t rows, int64_t min_rows, int64_t max_threads) {
    int64_t threads = rows / (min_rows > 0 ? min_rows : 1);
    int64_t available = max_threads > 0 ? max_threads : omp_get_max_threads();
    if (threads > available) threads = available;
    return threads < 1 ? 1 : (int)threads;
}

static inline int dg_thread(void) { return omp_get_thread_num(); }

/* This thread's consecutive share [begin, end) of rows [0, rows); threads in increasing order. */
static inline void dg_thread_rows(int64_t rows, int64_t *begin, int64_t *end) {
    const int64_t t = omp_get_thread_num(), n = omp_get_num_threads();
    *begin = rows * t / n;
    *end = rows * (t + 1) / n;
}

#endif
