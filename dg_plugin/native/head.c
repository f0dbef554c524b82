/* DynamicGlue's assignment head after the similarity GEMM, in two passes over S (N, M).
 *
 *   r_i = logsigmoid(z0_i) - lse_j S_ij       c_j = logsigmoid(z1_j) - lse_i S_ij
 *   out_ij = (r_i + c_j) + 2 S_ij             (N + 1, M + 1), LightGlue layout
 *   out_iM = logsigmoid(-z0_i)   out_Nj = logsigmoid(-z1_j)   out_NM = 0
 *
 * then the mutual row/column argmax of out[:N, :M] (first index on ties) above a threshold.
 *
 * dg_head runs it in one OpenMP region (PyTorch's pool: parallel.h), each thread on its own
 * consecutive row range, with a barrier between the steps:
 *   1. reduce_rows: the row logsumexp, and per thread a running column (max, sum of
 *      exp(S - max)). A block of rows is read twice, once for its column maxima and once for
 *      the exps, the second time from L2, so S leaves memory once for both logsumexps.
 *   2. over columns: merge the threads' column partials into c_j.
 *   3. write_rows: out, the row argmax, and per thread the column max / argmax of log P.
 *   4. over columns: merge the column argmax (a lower thread has lower rows and wins ties);
 *      over rows: keep the mutual matches.
 * Scores must be finite and below FLT_MAX / 4 (so 2 S and r + c cannot overflow) and the logits
 * must not be NaN; otherwise dg_head returns 1 and the caller runs the PyTorch path. */

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "parallel.h"

/* fmaf where the CPU has it (one rounding, one instruction); under -std=c11 GCC does not
 * contract a * b + c by itself. */
#ifdef __FMA__
#define MULADD(a, b, c) fmaf(a, b, c)
#else
#define MULADD(a, b, c) ((a) * (b) + (c))
#endif

/* GCC's default 256-bit vectors on AVX-512 CPUs halve the throughput of the exp-bound step 1
 * (one thread, 4096 x 4096: 26 -> 20 ms); the memory-bound step 3 does not gain. */
#if defined(__AVX512F__) && defined(__GNUC__) && !defined(__clang__)
#define WIDE_VECTORS __attribute__((target("prefer-vector-width=512")))
#else
#define WIDE_VECTORS
#endif

/* exp(x) for x <= 0, relative error below 8.3e-8 (< 1 ulp) on [-87, 0] with or without FMA
 * (tests/test_native_head.py); results below ~1e-38 (x < -87.5) flush to 0.
 * Ours because glibc's expf is a call the compiler cannot vectorise without -ffast-math, and
 * the head evaluates two exps per element of S. Cody-Waite reduction x = k ln2 + r with ln2
 * split as Cephes does (0.693359375 has 9 bits, so k times it is exact, plus a correction),
 * Cephes' expf polynomial 1 + r + r^2 P5(r) on |r| <= ln2 / 2, and 2^k from exponent bits. Every exp here sums into a total that holds exp(0) = 1
 * (the maximum's own term), so flushed terms below 1e-38 cannot change it. */
static inline float exp_nonpositive(float x) {
    const float lowest = -87.5f;
    const int flushed = x < lowest;
    x = flushed ? lowest : x;
    /* Round-to-nearest of x / ln2 by the 1.5 * 2^23 trick, which vectorises without rintf. */
    const float shifter = 12582912.0f;
    float k = x * 1.44269504088896341f + shifter;
    int32_t bits;
    memcpy(&bits, &k, sizeof bits);
    k -= shifter;
    const int32_t exponent = bits - 0x4B400000;
    float r = MULADD(k, -0.693359375f, x);
    r = MULADD(k, 2.12194440e-4f, r);
    float p = 1.9875691500e-4f;
    p = MULADD(p, r, 1.3981999507e-3f);
    p = MULADD(p, r, 8.3334519073e-3f);
    p = MULADD(p, r, 4.1665795894e-2f);
    p = MULADD(p, r, 1.6666665459e-1f);
    p = MULADD(p, r, 5.0000001201e-1f);
    p = MULADD(p, r * r, r) + 1.0f;
    const int32_t scale_bits = (exponent + 127) << 23;
    float scale;
    memcpy(&scale, &scale_bits, sizeof scale);
    return flushed ? 0.0f : p * scale;
}

/* logsigmoid(z) = min(z, 0) - log1p(exp(-|z|)), the form torch uses: no overflow for any |z|,
 * logsigmoid(inf) = 0, logsigmoid(-inf) = -inf. Evaluated in double, rounded once. */
static inline float log_sigmoid(float z) {
    const double x = z;
    return (float)(fmin(x, 0.0) - log1p(exp(-fabs(x))));
}

/* The test hook for exp_nonpositive: y = exp(x) elementwise, x <= 0. */
WIDE_VECTORS void dg_head_exp(const float *x, float *y, int64_t n) {
#pragma omp simd
    for (int64_t i = 0; i < n; ++i) y[i] = exp_nonpositive(x[i]);
}

/* Step 1 over rows [begin, end): row_terms[i] = r_i; partial = this thread's column running max
 * (m floats), column sum of exp(S - max) (m floats) and a block-max scratch (m floats).
 * Returns 1 when S holds a non-finite value or |S| > FLT_MAX / 4, or logits0 a NaN. */
WIDE_VECTORS static int reduce_rows(const float *scores, int64_t ld, const float *logits0,
                                    float *row_terms, float *partial, int64_t m, int64_t begin,
                                    int64_t end) {
    float *col_max = partial, *col_sum = partial + m, *block_max = partial + 2 * m;
    for (int64_t j = 0; j < m; ++j) {
        col_max[j] = -INFINITY;
        col_sum[j] = 0.0f;
    }
    /* Rows per block: its (block, m) floats stay in L2 between the two reads. */
    int64_t block = m > 0 ? (256 * 1024 / 4) / m : 64;
    block = block < 4 ? 4 : block > 64 ? 64 : block;
    /* x * 4 * 0 is 0 for finite |x| <= FLT_MAX / 4 and NaN otherwise: one vector add per element
     * checks the input while it is read anyway. */
    float check = 0.0f;
    for (int64_t first = begin; first < end; first += block) {
        const int64_t last = first + block < end ? first + block : end;
        for (int64_t i = first; i < last; ++i) {
            const float *row = scores + i * ld;
            float peak = -INFINITY;
            if (i == first) {
#pragma omp simd reduction(max : peak) reduction(+ : check)
                for (int64_t j = 0; j < m; ++j) {
                    const float x = row[j];
                    block_max[j] = x;
                    peak = x > peak ? x : peak;
                    check += x * 4.0f * 0.0f;
                }
            } else {
#pragma omp simd reduction(max : peak) reduction(+ : check)
                for (int64_t j = 0; j < m; ++j) {
                    const float x = row[j];
                    block_max[j] = x > block_max[j] ? x : block_max[j];
                    peak = x > peak ? x : peak;
                    check += x * 4.0f * 0.0f;
                }
            }
            row_terms[i] = peak;  /* the row max until the sums below */
        }
        if (check != 0.0f) return 1;
#pragma omp simd
        for (int64_t j = 0; j < m; ++j) {
            const float raised = block_max[j] > col_max[j] ? block_max[j] : col_max[j];
            col_sum[j] *= exp_nonpositive(col_max[j] - raised);
            col_max[j] = raised;
        }
        for (int64_t i = first; i < last; ++i) {
            const float *row = scores + i * ld;
            const float peak = row_terms[i];
            float total = 0.0f;
#pragma omp simd reduction(+ : total)
            for (int64_t j = 0; j < m; ++j) {
                total += exp_nonpositive(row[j] - peak);
                col_sum[j] += exp_nonpositive(row[j] - col_max[j]);
            }
            if (logits0[i] != logits0[i]) return 1;
            /* torch.logsumexp's order: log(sum exp(S - max)) + max. */
            row_terms[i] = log_sigmoid(logits0[i]) - (logf(total) + peak);
        }
    }
    return 0;
}

/* Step 2 for column j: c_j from the threads' partials (threads x 3m floats). With no rows
 * (n = 0) the sums are empty and c_j = +inf, as in torch; nothing reads it then. */
static float column_term(const float *partials, int threads, float logit, int64_t m, int64_t j) {
    float peak = -INFINITY;
    for (int t = 0; t < threads; ++t) {
        const float value = partials[t * 3 * m + j];
        peak = value > peak ? value : peak;
    }
    float total = 0.0f;
    for (int t = 0; t < threads; ++t) {
        const float *partial = partials + t * 3 * m;
        if (partial[j] != -INFINITY)  /* a thread without rows */
            total += partial[m + j] * exp_nonpositive(partial[j] - peak);
    }
    return log_sigmoid(logit) - (logf(total) + peak);
}

/* Step 3 over rows [begin, end): out rows, out[i, m], best1[i] = argmax_j out_ij (first on
 * ties), and this thread's column max (col_best, m floats) and argmax (col_arg, m int32s; the
 * lowest row on ties). */
static void write_rows(const float *scores, int64_t ld, const float *logits0,
                       const float *row_terms,
                       const float *col_terms, float *out, int64_t *best1, float *col_best,
                       int32_t *col_arg, int64_t m, int64_t begin, int64_t end) {
    for (int64_t j = 0; j < m; ++j) {
        col_best[j] = -INFINITY;
        col_arg[j] = (int32_t)begin;
    }
    for (int64_t i = begin; i < end; ++i) {
        const float *row = scores + i * ld;
        float *target = out + i * (m + 1);
        const float r = row_terms[i];
        const int32_t index = (int32_t)i;
        float peak = -INFINITY;
        /* (r + c) + 2 S as torch adds it; 2 S is exact, so a fused multiply-add there rounds
         * the same. Strict > keeps the lower row on column ties. */
#pragma omp simd reduction(max : peak)
        for (int64_t j = 0; j < m; ++j) {
            const float value = (r + col_terms[j]) + 2.0f * row[j];
            target[j] = value;
            peak = value > peak ? value : peak;
            const int raised = value > col_best[j];
            col_best[j] = raised ? value : col_best[j];
            col_arg[j] = raised ? index : col_arg[j];
        }
        target[m] = log_sigmoid(-logits0[i]);
        /* First index of the peak: a vector test per chunk, a scalar scan of the chunk that has
         * it. A row of -inf may leave peak at the reduction's identity and no equal element;
         * index 0 is then torch's answer. */
        int64_t found = 0;
        const int64_t chunk = 64;
        for (int64_t start = 0; start < m; start += chunk) {
            const int64_t stop = start + chunk < m ? start + chunk : m;
            int hit = 0;
#pragma omp simd reduction(| : hit)
            for (int64_t j = start; j < stop; ++j) hit |= target[j] == peak;
            if (hit) {
                int64_t j = start;
                while (target[j] != peak) ++j;
                found = j;
                break;
            }
        }
        best1[i] = found;
    }
}

/* The whole head (file comment) on up to max_threads threads (<= 0: OpenMP's default).
 * scores: row i at scores + i * ld. It may be out itself (ld = m + 1, S in out[:n, :m]): the
 * first step only reads S, and the write step reads each S_ij just before overwriting it.
 * out (n + 1, m + 1); matches0, scores0 (n); matches1, scores1 (m): -1 and 0 where unmatched.
 * A match needs exp(out_ij) > threshold in float, as torch compares a float32 tensor with a
 * Python float. Returns 0; 1 for scores or logits the kernel does not take (file comment);
 * 2 for N or M beyond int32; 3 when out of memory. */
int dg_head(const float *scores, int64_t ld, const float *logits0, const float *logits1,
            float threshold, float *out, int64_t *matches0, int64_t *matches1, float *scores0,
            float *scores1, int64_t n, int64_t m, int64_t max_threads) {
    if (n >= INT32_MAX || m >= INT32_MAX) return 2;  /* col_arg is int32 */
    const int threads = dg_threads(n, 64, max_threads);
    /* Per thread: column partials (3m floats), column max of log P (m) and its row (m int32);
     * shared: r (n), c (m), the row argmax (n int64). */
    const size_t floats = (size_t)threads * 4 * (size_t)m + (size_t)n + (size_t)m;
    float *work = malloc(floats * sizeof(float) + (size_t)threads * (size_t)m * sizeof(int32_t)
                         + (size_t)n * sizeof(int64_t) + 64);
    if (!work) return 3;
    float *partials = work, *col_best = partials + (size_t)threads * 3 * m;
    float *row_terms = col_best + (size_t)threads * m, *col_terms = row_terms + n;
    int32_t *col_arg = (int32_t *)(col_terms + m);
    int64_t *best1 = (int64_t *)(((uintptr_t)(col_arg + (size_t)threads * m) + 7) & ~(uintptr_t)7);
    int status = 0, team = 1;
#pragma omp parallel num_threads(threads)
    {
        const int t = dg_thread();
        int64_t begin, end;
        dg_thread_rows(n, &begin, &end);
        if (t == 0) team = omp_get_num_threads();
        if (reduce_rows(scores, ld, logits0, row_terms, partials + (size_t)t * 3 * m, m, begin, end)) {
#pragma omp atomic write
            status = 1;
        }
#pragma omp barrier
#pragma omp for schedule(static)
        for (int64_t j = 0; j < m; ++j) {
            if (logits1[j] != logits1[j]) {
#pragma omp atomic write
                status = 1;
            }
            col_terms[j] = column_term(partials, team, logits1[j], m, j);
        }
        int failed;
#pragma omp atomic read
        failed = status;
        if (!failed) {
            write_rows(scores, ld, logits0, row_terms, col_terms, out, best1,
                       col_best + (size_t)t * m, col_arg + (size_t)t * m, m, begin, end);
#pragma omp barrier
            float *last_row = out + n * (m + 1);
#pragma omp for schedule(static)
            for (int64_t j = 0; j < m; ++j) {
                for (int u = 1; u < team; ++u) {
                    if (col_best[(size_t)u * m + j] > col_best[j]) {
                        col_best[j] = col_best[(size_t)u * m + j];
                        col_arg[j] = col_arg[(size_t)u * m + j];
                    }
                }
                last_row[j] = log_sigmoid(-logits1[j]);
                matches1[j] = -1;
                scores1[j] = 0.0f;
            }
#pragma omp for schedule(static)
            for (int64_t i = 0; i < n; ++i) {
                matches0[i] = -1;
                scores0[i] = 0.0f;
                const int64_t j = best1[i];
                if (m == 0 || col_arg[j] != i) continue;
                const float probability = expf(out[i * (m + 1) + j]);
                if (probability > threshold) {
                    /* Mutual pairs are one per column: no two rows write the same j. */
                    matches0[i] = j;
                    matches1[j] = (int64_t)i;
                    scores0[i] = scores1[j] = probability;
                }
            }
        }
    }
    if (!status) out[n * (m + 1) + m] = 0.0f;
    free(work);
    return status;
}
