/* DynamicGlue's assignment head after the similarity GEMM, in two passes over S (N, M).
 *
 *   r_i = logsigmoid(z0_i) - lse_j S_ij       c_j = logsigmoid(z1_j) - lse_i S_ij
 *   out_ij = (r_i + c_j) + 2 S_ij             (N + 1, M + 1), LightGlue layout
 *   out_iM = logsigmoid(-z0_i)   out_Nj = logsigmoid(-z1_j)   out_NM = 0
 *
 * then the mutual row/column argmax of out[:N, :M] (first index on ties) above a threshold.
 *
 * Pass 1 (dg_head_reduce, over row ranges): the row logsumexp, and per range a running column
 * (max, sum of exp(S - max)). A block of rows is read twice: once for its column maxima, once
 * for the exps, the second time from L2, so S leaves memory once for both logsumexps.
 * dg_head_columns merges the ranges' column partials. Pass 2 (dg_head_write, over row ranges)
 * writes out, the row argmax, and per range the column max / argmax; dg_head_finish merges the
 * ranges (lower range = lower rows wins ties) and keeps the mutual matches.
 *
 * Ranges must cover the rows in increasing order; the callers' buffers hold one partial per
 * range. Scores must be finite and below FLT_MAX / 4 (so 2 S and r + c cannot overflow) and the
 * logits must not be NaN; otherwise dg_head_reduce / dg_head_columns return 1 and the caller
 * runs the PyTorch path instead. */

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* exp(x) for x <= 0, ~1-2 ulp on [-87.3, 0]; results below ~1e-38 (x < -87.5) flush to 0.
 * Ours because glibc's expf is a call the compiler cannot vectorise without -ffast-math, and
 * the head evaluates two exps per element of S. Cody-Waite reduction x = k ln2 + r with ln2
 * split so k * LN2_HI is exact, Cephes' degree-6 polynomial for exp(r) on |r| <= ln2 / 2, and
 * 2^k assembled from its exponent bits. Every exp here sums into a total that holds exp(0) = 1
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
    float r = x - k * 0.693359375f;
    r = r - k * -2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * (r * r) + r + 1.0f;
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
void dg_head_exp(const float *x, float *y, int64_t n) {
#pragma omp simd
    for (int64_t i = 0; i < n; ++i) y[i] = exp_nonpositive(x[i]);
}

/* Pass 1 over rows [begin, end): row_terms[i] = r_i; partial = this range's column running max
 * (m floats), column sum of exp(S - max) (m floats) and a block-max scratch (m floats).
 * Returns 1 when S holds a non-finite value or |S| > FLT_MAX / 4, or logits0 a NaN. */
int dg_head_reduce(const float *scores, const float *logits0, float *row_terms, float *partial,
                   int64_t m, int64_t begin, int64_t end) {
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
            const float *row = scores + i * m;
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
        if (last > first) {
#pragma omp simd
            for (int64_t j = 0; j < m; ++j) {
                const float raised = block_max[j] > col_max[j] ? block_max[j] : col_max[j];
                col_sum[j] *= exp_nonpositive(col_max[j] - raised);
                col_max[j] = raised;
            }
        }
        for (int64_t i = first; i < last; ++i) {
            const float *row = scores + i * m;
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

/* Merge the ranges' column partials (ranges x 3m floats) into col_terms[j] = c_j. Returns 1
 * when logits1 holds a NaN. With no rows (n = 0) the sums are empty and c_j = +inf, as in
 * torch; nothing reads them then. */
int dg_head_columns(const float *partials, int64_t ranges, const float *logits1,
                    float *col_terms, int64_t m) {
    for (int64_t j = 0; j < m; ++j) {
        if (logits1[j] != logits1[j]) return 1;
        float peak = -INFINITY;
        for (int64_t t = 0; t < ranges; ++t) {
            const float value = partials[t * 3 * m + j];
            peak = value > peak ? value : peak;
        }
        float total = 0.0f;
        for (int64_t t = 0; t < ranges; ++t) {
            const float *partial = partials + t * 3 * m;
            total += partial[j] == -INFINITY ? 0.0f : partial[m + j] * exp_nonpositive(partial[j] - peak);
        }
        col_terms[j] = log_sigmoid(logits1[j]) - (logf(total) + peak);
    }
    return 0;
}

/* Pass 2 over rows [begin, end): out rows, out[i, m], best1[i] = argmax_j out_ij (first on
 * ties), and this range's column max (col_best, m floats) and argmax (col_arg, m int32s; the
 * lowest row on ties). */
void dg_head_write(const float *scores, const float *logits0, const float *row_terms,
                   const float *col_terms, float *out, int64_t *best1, float *col_best,
                   int32_t *col_arg, int64_t m, int64_t begin, int64_t end) {
    for (int64_t j = 0; j < m; ++j) {
        col_best[j] = -INFINITY;
        col_arg[j] = (int32_t)begin;
    }
    for (int64_t i = begin; i < end; ++i) {
        const float *row = scores + i * m;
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

/* Merge the ranges' column argmax (ranges x m each, in row order), write the last row and the
 * corner of out, and the mutual matches with exp(out_ij) > threshold (float, as torch compares
 * a float32 tensor with a Python float). */
void dg_head_finish(const float *logits1, float *col_best, int32_t *col_arg, int64_t ranges,
                    float *out, const int64_t *best1, int64_t *matches0, int64_t *matches1,
                    float *scores0, float *scores1, int64_t n, int64_t m, float threshold) {
    for (int64_t t = 1; t < ranges; ++t) {
        const float *best = col_best + t * m;
        const int32_t *arg = col_arg + t * m;
        for (int64_t j = 0; j < m; ++j) {
            if (best[j] > col_best[j]) {
                col_best[j] = best[j];
                col_arg[j] = arg[j];
            }
        }
    }
    float *last_row = out + n * (m + 1);
    for (int64_t j = 0; j < m; ++j) last_row[j] = log_sigmoid(-logits1[j]);
    last_row[m] = 0.0f;
    for (int64_t i = 0; i < n; ++i) {
        matches0[i] = -1;
        scores0[i] = 0.0f;
    }
    for (int64_t j = 0; j < m; ++j) {
        matches1[j] = -1;
        scores1[j] = 0.0f;
    }
    if (m == 0) return;
    for (int64_t i = 0; i < n; ++i) {
        const int64_t j = best1[i];
        if (col_arg[j] != i) continue;
        const float probability = expf(out[i * (m + 1) + j]);
        if (probability > threshold) {
            matches0[i] = j;
            matches1[j] = i;
            scores0[i] = scores1[j] = probability;
        }
    }
}
