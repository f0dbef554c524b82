/* Graph formation in one pass over the candidates: no (N, M) matrix written, nothing sorted.
 *
 * dg_self_knn: for each target i, the k nearest of n points by the squared
 * pixel distance (x_i - x_j)^2 + (y_i - y_j)^2, the target itself counting as +inf (as the
 * reference's infinite diagonal), ordered by (distance, index).
 *
 * dg_cross_topk: over a similarity S (n, m), each row's k_row largest (column indices) and each
 * column's k_col largest (row indices), both ordered by (value descending, index ascending), in
 * one pass over S: threads take ranges of columns, each row's lists of the ranges are joined at
 * the end.
 *
 * Order rule, both kernels: candidates arrive by increasing index, so a candidate enters a full
 * list only when strictly better than its last entry, and goes after the entries equal to it;
 * this gives exactly the first k of a stable sort (= dg_plugin.graph.topk_indices). */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#include "parallel.h"

/* The distance must round as torch's and ONNX Runtime's separate Sub, Mul, Add do: a fused
 * multiply-add (AVX-512/FMA under -march=native) would round dx*dx + dy*dy once, not twice,
 * and change the order of near ties. */
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

#define CHUNK 32    /* candidates tested at once (bits of a mask) */
#define GROUPS 64   /* groups of the k-th bound (kth_smallest_bound); k <= GROUPS uses it */

/* Insert (value, index) into a list sorted ascending, ``count`` entries of ``capacity``; called
 * only when the list is not full or value beats the last entry. */
static inline void insert_ascending(float *values, int64_t *indices, int64_t count,
                                    int64_t capacity, float value, int64_t index) {
    int64_t p = count < capacity ? count : capacity - 1;
    while (p > 0 && values[p - 1] > value) {
        values[p] = values[p - 1];
        indices[p] = indices[p - 1];
        --p;
    }
    values[p] = value;
    indices[p] = index;
}

/* As insert_ascending for a list sorted descending. */
static inline void insert_descending(float *values, int64_t *indices, int64_t count,
                                     int64_t capacity, float value, int64_t index) {
    int64_t p = count < capacity ? count : capacity - 1;
    while (p > 0 && values[p - 1] < value) {
        values[p] = values[p - 1];
        indices[p] = indices[p - 1];
        --p;
    }
    values[p] = value;
    indices[p] = index;
}

/* A bound on the k-th smallest of values[0, n): cut them into segments of GROUPS values and take
 * the elementwise minimum across the segments, the minima of GROUPS disjoint groups (the tail
 * past the last whole segment is in none); the k-th smallest of these minima is at least the
 * k-th smallest value (k distinct values lie at or below it), and typically barely above it, so
 * the scan that follows inserts few more than k candidates. Picking it from GROUPS minima, not
 * n values, is what saves the time. +inf when GROUPS < k or n < GROUPS.
 * minima: (GROUPS) floats, list: (k) floats. */
static float kth_smallest_bound(const float *values, int64_t n, int64_t k, float *minima,
                                float *list) {
    if (k > GROUPS || n < GROUPS) return INFINITY;
    for (int64_t t = 0; t < GROUPS; ++t) minima[t] = values[t];
    for (int64_t start = GROUPS; start + GROUPS <= n; start += GROUPS) {
#pragma omp simd
        for (int64_t t = 0; t < GROUPS; ++t)
            minima[t] = values[start + t] < minima[t] ? values[start + t] : minima[t];
    }
    for (int64_t t = 0; t < GROUPS; ++t) {
        if (t >= k && !(minima[t] < list[k - 1])) continue;
        int64_t p = t < k ? t : k - 1;
        while (p > 0 && list[p - 1] > minima[t]) {
            list[p] = list[p - 1];
            --p;
        }
        list[p] = minima[t];
    }
    return list[k - 1];
}

/* The k smallest of values[0, n) (NaN-free), ordered by (value, index): indices (k) and list
 * (k) their values; work: (GROUPS + k) floats. */
static void smallest_k(const float *values, int64_t n, int64_t k, int64_t *indices, float *list,
                       float *work) {
    const float bound = kth_smallest_bound(values, n, k, work, work + GROUPS);
    int64_t count = 0;
    for (int64_t start = 0; start < n; start += CHUNK) {
        uint32_t mask = 0;
        if (start + CHUNK <= n) {
#pragma omp simd reduction(| : mask)
            for (int u = 0; u < CHUNK; ++u) mask |= (uint32_t)(values[start + u] <= bound) << u;
        } else {
            for (int u = 0; start + u < n; ++u)
                mask |= (uint32_t)(values[start + u] <= bound) << u;
        }
        while (mask) {
            const int64_t j = start + __builtin_ctz(mask);
            mask &= mask - 1;
            if (count < k || values[j] < list[k - 1]) {
                insert_ascending(list, indices, count, k, values[j], j);
                count += count < k;
            }
        }
    }
}

/* distance (n): the squared distances of point i to all n points, the kernel's own (exported
 * so that tests compare its bits with torch's and ONNX Runtime's). */
void dg_squared_distance_row(const float *xs, const float *ys, int64_t n, int64_t i,
                             float *distance) {
    const float x = xs[i], y = ys[i];
#pragma omp simd
    for (int64_t j = 0; j < n; ++j) {
        const float dx = x - xs[j], dy = y - ys[j];
        const float squared_x = dx * dx, squared_y = dy * dy;
        distance[j] = squared_x + squared_y;
    }
}

static int self_knn_rows(const float *xs, const float *ys, int64_t n, int64_t k, int64_t *out,
                         int64_t begin, int64_t end) {
    float *distance = malloc((size_t)(n + GROUPS + 2 * k) * sizeof(float));
    if (!distance) return 2;
    for (int64_t i = begin; i < end; ++i) {
        dg_squared_distance_row(xs, ys, n, i, distance);
        distance[i] = INFINITY;
        smallest_k(distance, n, k, out + i * k, distance + n, distance + n + k);
    }
    free(distance);
    return 0;
}

/* xs, ys: (n,) coordinates (finite); out: (n, k) int64; rows over at most max_threads OpenMP
 * threads (PyTorch's pool: see native/__init__.py). Returns 1 unless 1 <= k <= n, 2 when out of
 * memory. */
int dg_self_knn(const float *xs, const float *ys, int64_t n, int64_t k, int64_t *out,
                int64_t max_threads) {
    if (k < 1 || k > n) return 1;
    int status = 0;
#pragma omp parallel num_threads(dg_threads(n, 64, max_threads)) reduction(| : status)
    {
        int64_t begin, end;
        dg_thread_rows(n, &begin, &end);
        status |= self_knn_rows(xs, ys, n, k, out, begin, end);
    }
    return status;
}

/* The columns start + u of row[start, stop) (stop - start <= CHUNK = 32) that may enter their
 * column's list (above its k_col-th so far) or are NaN, as bits u. */
static inline uint32_t column_candidates(const float *row, const float *column_worst,
                                         int64_t start, int64_t stop) {
    const float *values = row + start, *worst = column_worst + start;
    uint32_t mask = 0;
    if (stop - start == CHUNK) {
#pragma omp simd reduction(| : mask)
        for (int u = 0; u < CHUNK; ++u)
            mask |= (uint32_t)((values[u] > worst[u]) | (values[u] != values[u])) << u;
    } else {
        for (int u = 0; u < stop - start; ++u)
            mask |= (uint32_t)((values[u] > worst[u]) | (values[u] != values[u])) << u;
    }
    return mask;
}

/* Columns [begin, end) of similarity (n, m) over all rows: their column lists, written to
 * column_out (m, k_col), and for each row the best min(k_row, end - begin) of its segment into
 * row_values / row_indices (n, k_row) of this range. Returns 2 when out of memory, 3 when a NaN
 * is seen. */
static int cross_topk_columns(const float *similarity, int64_t ld, int64_t n, int64_t m,
                              int64_t k_row,
                              int64_t k_col, int64_t *column_out, float *row_values,
                              int64_t *row_indices, int64_t begin, int64_t end) {
    const int64_t width = end - begin, k_segment = k_row < width ? k_row : width;
    /* column_values (width, k_col) with column_worst (width) each column's k_col-th so far;
     * negated (width): the row segment as distances, so its top-k is smallest_k's
     * (-v ascending, index = v descending, index). */
    float *column_values = malloc((size_t)(width * (k_col + 2) + GROUPS + 2 * k_segment)
                                  * sizeof(float));
    if (!column_values) return 2;
    float *column_worst = column_values + width * k_col, *negated = column_worst + width;
    float *list = negated + width, *work = list + k_segment;
    int64_t *column_indices = column_out + begin * k_col;
    int status = 0;
    for (int64_t i = 0; i < n && !status; ++i) {
        const float *row = similarity + i * ld + begin;
        if (i < k_col) {
            /* Every row enters the lists until they are full. */
            for (int64_t j = 0; j < width; ++j) {
                float *values = column_values + j * k_col;
                if (row[j] != row[j]) status = 3;
                insert_descending(values, column_indices + j * k_col, i, k_col, row[j], i);
                if (i + 1 == k_col) column_worst[j] = values[k_col - 1];
            }
        } else {
            for (int64_t start = 0; start < width && !status; start += CHUNK) {
                const int64_t stop = start + CHUNK < width ? start + CHUNK : width;
                uint32_t mask = column_candidates(row, column_worst, start, stop);
                while (mask) {
                    const int64_t j = start + __builtin_ctz(mask);
                    mask &= mask - 1;
                    if (row[j] != row[j]) {
                        status = 3;
                        break;
                    }
                    float *values = column_values + j * k_col;
                    insert_descending(values, column_indices + j * k_col, k_col, k_col, row[j],
                                      i);
                    column_worst[j] = values[k_col - 1];
                }
            }
        }
        if (status) break;
#pragma omp simd
        for (int64_t j = 0; j < width; ++j) negated[j] = -row[j];
        int64_t *indices = row_indices + i * k_row;
        smallest_k(negated, width, k_segment, indices, list, work);
        for (int64_t slot = 0; slot < k_segment; ++slot) {
            indices[slot] += begin;
            row_values[i * k_row + slot] = -list[slot];
        }
    }
    free(column_values);
    return status;
}

/* Row i's best k_row of the lists of ``ranges`` consecutive column ranges (values / indices
 * (ranges, n, k_row), counts[r] entries each, descending) into out (k_row); equal values keep
 * the earlier range's entry first (its columns are lower). position: (ranges) scratch. */
static void merge_row(const float *values, const int64_t *indices, const int64_t *counts,
                      int64_t ranges, int64_t n, int64_t k_row, int64_t i, int64_t *out,
                      int64_t *position) {
    for (int64_t r = 0; r < ranges; ++r) position[r] = 0;
    for (int64_t slot = 0; slot < k_row; ++slot) {
        int64_t best = -1;
        float best_value = 0.0f;
        for (int64_t r = 0; r < ranges; ++r) {
            if (position[r] >= counts[r]) continue;
            const float value = values[(r * n + i) * k_row + position[r]];
            if (best < 0 || value > best_value) {
                best = r;
                best_value = value;
            }
        }
        out[slot] = indices[(best * n + i) * k_row + position[best]];
        ++position[best];
    }
}

/* similarity: (n, m), row i at similarity + i * ld (ld >= m: it may be the (n, m) block of a
 * wider matrix); row_out: (n, k_row) int64, 1 <= k_row <= m; column_out: (m, k_col)
 * int64, 1 <= k_col <= n. Each of at most max_threads OpenMP threads takes a range of columns
 * over all rows: its columns' lists are complete (each sees every row once, in order), and the
 * rows' lists of the ranges are merged afterwards, which is cheap because a row segment's top-k
 * needs few insertions (kth_smallest_bound), unlike a column's, whose bound only rises row by
 * row: split by rows, every range would pay that rise again (1.8x the insertions on 2 threads
 * at 4096 x 4096, 1.2x the time).
 * Returns 1 on bad sizes, 2 when out of memory, 3 when similarity holds a NaN (the caller then
 * runs the reference: NaN order is torch's). */
int dg_cross_topk(const float *similarity, int64_t ld, int64_t n, int64_t m, int64_t k_row,
                  int64_t k_col, int64_t *row_out, int64_t *column_out, int64_t max_threads) {
    if (k_row < 1 || k_row > m || k_col < 1 || k_col > n || ld < m) return 1;
    const int64_t ranges = dg_threads(m, 64, max_threads), size = n * k_row;
    float *values = malloc((size_t)(ranges * size) * sizeof(float));
    int64_t *indices = malloc((size_t)(ranges * size + ranges) * sizeof(int64_t));
    if (!values || !indices) {
        free(values);
        free(indices);
        return 2;
    }
    int64_t *counts = indices + ranges * size;
    int64_t team = 1; /* OpenMP may run fewer threads than asked: the ranges that ran */
    int status = 0;
#pragma omp parallel num_threads((int)ranges) reduction(| : status)
    {
        int64_t begin, end;
        dg_thread_rows(m, &begin, &end);
        const int64_t r = dg_thread();
        if (r == 0) team = omp_get_num_threads();
        counts[r] = end - begin < k_row ? end - begin : k_row;
        status |= cross_topk_columns(similarity, ld, n, m, k_row, k_col, column_out,
                                     values + r * size, indices + r * size, begin, end);
    }
    int64_t *position = status ? NULL : malloc((size_t)(ranges * team) * sizeof(int64_t));
    if (!status && !position) status = 2;
    if (!status && team == 1) {
        for (int64_t i = 0; i < size; ++i) row_out[i] = indices[i];
    } else if (!status) {
#pragma omp parallel num_threads((int)ranges)
        {
            int64_t begin, end;
            dg_thread_rows(n, &begin, &end);
            int64_t *own = position + dg_thread() * team;
            for (int64_t i = begin; i < end; ++i)
                merge_row(values, indices, counts, team, n, k_row, i, row_out + i * k_row, own);
        }
    }
    free(position);
    free(values);
    free(indices);
    return status;
}
