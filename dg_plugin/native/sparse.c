/* Attention over a sparse graph in CSR form: DynamicGlue-LG's self and cross blocks at inference.
 *
 * For every target i (rows [0, n)), head h, with C channels per head, width W = H C, and its
 * sources s(e), e in [rowptr[i], rowptr[i + 1]):
 *
 *   logit_eh = scale q_ih . k_{s(e)}h + w_h . a_e                        (w: (H, F), optional)
 *   alpha_eh = softmax_e(logit_eh)
 *   out_ih   = sum_e alpha_eh v_{s(e)}h + U_h (sum_e alpha_eh a_e)        (U: (W, F), optional)
 *
 * q: (n, W) rows of the targets; k, v: (m, W) rows of the sources (the rotary encoding, where
 * there is one, already applied to q and k); cols: (E,) int64 source of each edge, edges grouped
 * by target; edge_attr: (E, F) or NULL; out: (n, W). A target without edges gets 0.
 * lse: (n, H) or NULL: log sum_e exp(logit_eh) per target and head (-inf without edges), so
 * that the caller can merge this softmax with one over other sources (a dense block).
 * The softmax is computed online (running maximum, rescaled sums), so each edge's k and v rows
 * are read once and nothing of size (E, W) is ever written: the gathers, products and the
 * scatter of the PyTorch reference (dynamicglue_lg.py) are one pass here. */

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "parallel.h"

#define MAX_HEADS 16
#define MAX_CHANNELS 256
#define MAX_EDGE 16

static int csr_rows(const float *q, const float *k, const float *v, const int64_t *rowptr,
                    const int64_t *cols, const float *edge_attr, const float *logit_weight,
                    const float *value_weight, float *out, float *lse, int64_t m,
                    int64_t heads, int64_t channels, int64_t edge_dim, float scale,
                    int64_t begin, int64_t end) {
    const int64_t width = heads * channels;
    float acc[MAX_HEADS * MAX_CHANNELS];
    float attr_acc[MAX_HEADS][MAX_EDGE];
    float maximum[MAX_HEADS], total[MAX_HEADS];
    for (int64_t i = begin; i < end; ++i) {
        float *target = out + i * width;
        const int64_t first = rowptr[i], last = rowptr[i + 1];
        if (last <= first) {
            memset(target, 0, (size_t)width * sizeof(float));
            if (lse)
                for (int64_t h = 0; h < heads; ++h) lse[i * heads + h] = -INFINITY;
            continue;
        }
        for (int64_t h = 0; h < heads; ++h) {
            maximum[h] = -INFINITY;
            total[h] = 0.0f;
            for (int64_t f = 0; f < edge_dim; ++f) attr_acc[h][f] = 0.0f;
        }
        memset(acc, 0, (size_t)width * sizeof(float));
        const float *query = q + i * width;
        for (int64_t e = first; e < last; ++e) {
            const int64_t s = cols[e];
            if (s < 0 || s >= m) return 2;
            const float *key = k + s * width, *value = v + s * width;
            const float *attr = edge_attr ? edge_attr + e * edge_dim : NULL;
            for (int64_t h = 0; h < heads; ++h) {
                const float *qh = query + h * channels, *kh = key + h * channels;
                float logit = 0.0f;
#pragma omp simd reduction(+ : logit)
                for (int64_t c = 0; c < channels; ++c) logit += qh[c] * kh[c];
                logit *= scale;
                if (attr && logit_weight) {
                    const float *wh = logit_weight + h * edge_dim;
                    for (int64_t f = 0; f < edge_dim; ++f) logit += wh[f] * attr[f];
                }
                float *ah = acc + h * channels;
                const float *vh = value + h * channels;
                float weight;
                if (logit > maximum[h]) {
                    /* rescale what was summed under the old maximum (exp(-inf) = 0 at first) */
                    const float factor = expf(maximum[h] - logit);
                    maximum[h] = logit;
                    total[h] *= factor;
#pragma omp simd
                    for (int64_t c = 0; c < channels; ++c) ah[c] *= factor;
                    for (int64_t f = 0; f < edge_dim; ++f) attr_acc[h][f] *= factor;
                    weight = 1.0f;
                } else {
                    weight = expf(logit - maximum[h]);
                }
                total[h] += weight;
#pragma omp simd
                for (int64_t c = 0; c < channels; ++c) ah[c] += weight * vh[c];
                if (attr && value_weight)
                    for (int64_t f = 0; f < edge_dim; ++f) attr_acc[h][f] += weight * attr[f];
            }
        }
        for (int64_t h = 0; h < heads; ++h) {
            if (!(total[h] > 0.0f) || !isfinite(maximum[h])) return 3;  /* NaN / inf logits */
            const float inverse = 1.0f / total[h];
            if (lse) lse[i * heads + h] = maximum[h] + logf(total[h]);
            float *th = target + h * channels;
            const float *ah = acc + h * channels;
            for (int64_t c = 0; c < channels; ++c) {
                float value = ah[c];
                if (edge_attr && value_weight) {
                    const float *row = value_weight + (h * channels + c) * edge_dim;
                    for (int64_t f = 0; f < edge_dim; ++f) value += row[f] * attr_acc[h][f];
                }
                th[c] = value * inverse;
            }
        }
    }
    return 0;
}

/* All rows, over the OpenMP threads (PyTorch's own pool: see native/__init__.py). Returns 0,
 * 1 when heads, channels or edge_dim exceed the fixed limits, 2 for a source outside [0, m),
 * 3 for a row whose logits are not finite (the caller then runs the PyTorch reference). */
int dg_csr_attention(const float *q, const float *k, const float *v, const int64_t *rowptr,
                     const int64_t *cols, const float *edge_attr, const float *logit_weight,
                     const float *value_weight, float *out, float *lse, int64_t n, int64_t m,
                     int64_t heads, int64_t channels, int64_t edge_dim, float scale,
                     int64_t max_threads) {
    if (heads < 1 || heads > MAX_HEADS || channels < 1 || channels > MAX_CHANNELS
        || edge_dim < 0 || edge_dim > MAX_EDGE)
        return 1;
    const int threads = dg_threads(n, 32, max_threads);
    int status = 0;
#pragma omp parallel num_threads(threads) reduction(| : status)
    {
        int64_t begin, end;
        dg_thread_rows(n, &begin, &end);
        status |= csr_rows(q, k, v, rowptr, cols, edge_attr, logit_weight, value_weight, out,
                           lse, m, heads, channels, edge_dim, scale, begin, end);
    }
    return status;
}
