/* Fused fixed-degree graph attention: TransformerConv's inference forward on a regular graph.
 *
 * For every target i (rows [begin, end)) and head h, with C channels per head and width W = H C:
 *
 *   logit_jh = q_ih . k_{s(i,j)}h + (W_e,h^T q_ih) . a_ij          (q already scaled by 1/sqrt C)
 *   alpha_jh = softmax_j(logit_jh)
 *   out_ih   = sum_j alpha_jh v_{s(i,j)}h + W_e,h (sum_j alpha_jh a_ij) + skip_ih
 *
 * projected: (N, 4W) rows [q | k | v | skip] without biases; bias: (4W,) [b_q | b_k | b_v | b_s]
 * (b_q scaled like q) or NULL. The biases are added here rather than by the GEMM (addmm first
 * copies the broadcast bias into its whole (N, 4W) output): q gets b_q, b_k cancels in the
 * softmax (q . b_k is the same for every j), and b_v + b_s is added once per target since the
 * alpha sum to one. sources: (N, k) int64; edges: (N, k, E) or NULL;
 * edge_weight: (H, E, C) (lin_edge.weight viewed (H, C, E), transposed) or NULL; out: (N, W).
 * statistics: NULL, or (W + 1) doubles that receive the column sums of the rows written and the
 * sum of their squared norms (PairNorm's mean and scale, without another pass over out).
 * The k + 1 rows a target reads (its own and its k sources') stay in L1 for both passes, so
 * nothing of size (N k, .) is ever written. */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "parallel.h"

#define MAX_K 64
#define MAX_HEADS 16
#define MAX_EDGE 16
#define MAX_CHANNELS 128

static inline float dot(const float *a, const float *b, int64_t n) {
    float acc = 0.0f;
#pragma omp simd reduction(+ : acc)
    for (int64_t c = 0; c < n; ++c) acc += a[c] * b[c];
    return acc;
}

static int attention_rows(const float *projected, const float *bias, const int64_t *sources,
                          const float *edges,
                          const float *edge_weight, float *out, double *statistics,
                          int64_t num_nodes, int64_t k, int64_t heads, int64_t channels,
                          int64_t edge_dim, int64_t begin, int64_t end) {
    const int64_t width = heads * channels, stride = 4 * width;
    float logits[MAX_HEADS][MAX_K];
    float query_buffer[MAX_HEADS * MAX_CHANNELS];
    float query_edge[MAX_HEADS][MAX_EDGE];
    float edge_sum[MAX_HEADS][MAX_EDGE];
    for (int64_t i = begin; i < end; ++i) {
        const float *query = projected + i * stride;
        if (bias) {
#pragma omp simd
            for (int64_t c = 0; c < width; ++c) query_buffer[c] = query[c] + bias[c];
            query = query_buffer;
        }
        const float *skip = projected + i * stride + 3 * width;
        const int64_t *row_sources = sources + i * k;
        const float *row_edges = edges ? edges + i * k * edge_dim : NULL;
        for (int64_t j = 0; j < k; ++j) {
            if (row_sources[j] < 0 || row_sources[j] >= num_nodes) return 2;
        }
        if (row_edges) {
            for (int64_t h = 0; h < heads; ++h) {
                const float *w = edge_weight + h * edge_dim * channels;
                for (int64_t e = 0; e < edge_dim; ++e)
                    query_edge[h][e] = dot(query + h * channels, w + e * channels, channels);
            }
        }
        for (int64_t j = 0; j < k; ++j) {
            const float *key = projected + row_sources[j] * stride + width;
            for (int64_t h = 0; h < heads; ++h) {
                float logit = dot(query + h * channels, key + h * channels, channels);
                if (row_edges) {
                    for (int64_t e = 0; e < edge_dim; ++e)
                        logit += query_edge[h][e] * row_edges[j * edge_dim + e];
                }
                logits[h][j] = logit;
            }
        }
        for (int64_t h = 0; h < heads; ++h) {
            float peak = logits[h][0];
            for (int64_t j = 1; j < k; ++j) peak = logits[h][j] > peak ? logits[h][j] : peak;
            float total = 0.0f;
            for (int64_t j = 0; j < k; ++j) {
                logits[h][j] = expf(logits[h][j] - peak);
                total += logits[h][j];
            }
            const float inverse = 1.0f / total;
            for (int64_t j = 0; j < k; ++j) logits[h][j] *= inverse;
        }
        float *target = out + i * width;
        if (bias) {
            const float *value_bias = bias + 2 * width, *skip_bias = bias + 3 * width;
#pragma omp simd
            for (int64_t c = 0; c < width; ++c) target[c] = skip[c] + (value_bias[c] + skip_bias[c]);
        } else {
            memcpy(target, skip, (size_t)width * sizeof(float));
        }
        for (int64_t j = 0; j < k; ++j) {
            const float *value = projected + row_sources[j] * stride + 2 * width;
            for (int64_t h = 0; h < heads; ++h) {
                const float alpha = logits[h][j];
                float *t = target + h * channels;
                const float *v = value + h * channels;
#pragma omp simd
                for (int64_t c = 0; c < channels; ++c) t[c] += alpha * v[c];
            }
        }
        if (row_edges) {
            for (int64_t h = 0; h < heads; ++h) {
                for (int64_t e = 0; e < edge_dim; ++e) {
                    float acc = 0.0f;
                    for (int64_t j = 0; j < k; ++j) acc += logits[h][j] * row_edges[j * edge_dim + e];
                    edge_sum[h][e] = acc;
                }
                const float *w = edge_weight + h * edge_dim * channels;
                float *t = target + h * channels;
                for (int64_t e = 0; e < edge_dim; ++e) {
                    const float weight = edge_sum[h][e];
                    const float *row = w + e * channels;
#pragma omp simd
                    for (int64_t c = 0; c < channels; ++c) t[c] += weight * row[c];
                }
            }
        }
        if (statistics) {
            double squares = 0.0;
            for (int64_t c = 0; c < width; ++c) {
                statistics[c] += target[c];
                squares += (double)target[c] * target[c];
            }
            statistics[width] += squares;
        }
    }
    return 0;
}

/* All rows, over the OpenMP threads (PyTorch's own pool: see native/__init__.py). Returns 0,
 * 1 when k, heads or edge_dim exceed the fixed limits, 2 for a source outside [0, num_nodes),
 * 3 when out of memory. statistics (if not NULL) is overwritten. */
int dg_attention_forward(const float *projected, const float *bias, const int64_t *sources,
                         const float *edges,
                         const float *edge_weight, float *out, double *statistics,
                         int64_t num_nodes, int64_t k, int64_t heads, int64_t channels,
                         int64_t edge_dim, int64_t max_threads) {
    if (k > MAX_K || heads > MAX_HEADS || edge_dim > MAX_EDGE || k < 1 || channels > MAX_CHANNELS)
        return 1;
    const int64_t slots = heads * channels + 1;
    const int threads = dg_threads(num_nodes, 64, max_threads);
    double *partial = NULL;
    if (statistics) {
        partial = calloc((size_t)(threads * slots), sizeof(double));
        if (!partial) return 3;
    }
    int status = 0;
#pragma omp parallel num_threads(threads) reduction(| : status)
    {
        int64_t begin, end;
        dg_thread_rows(num_nodes, &begin, &end);
        status |= attention_rows(projected, bias, sources, edges, edge_weight, out,
                                 partial ? partial + dg_thread() * slots : NULL, num_nodes, k,
                                 heads, channels, edge_dim, begin, end);
    }
    if (statistics) {
        for (int64_t c = 0; c < slots; ++c) {
            statistics[c] = 0.0;
            for (int t = 0; t < threads; ++t) statistics[c] += partial[t * slots + c];
        }
        free(partial);
    }
    return status;
}

/* x[i] += alpha (message[i] - mean) for all rows: the residual update with PairNorm of one
 * graph (scale_individually=False). sums: (width + 1) doubles from dg_attention_forward, the
 * column sums and the sum of squared row norms; mean = sums / N and alpha = scale /
 * sqrt(eps + sum_i |m_i|^2 / N - |mean|^2) (the centred mean square, in double). Returns 3
 * when out of memory. */
int dg_pair_norm_update(float *x, const float *message, const double *sums, double scale,
                        double eps, int64_t num_nodes, int64_t width, int64_t max_threads) {
    if (num_nodes < 1) return 0;
    float *mean = malloc((size_t)width * sizeof(float));
    if (!mean) return 3;
    double squares = 0.0;
    for (int64_t c = 0; c < width; ++c) {
        const double value = sums[c] / (double)num_nodes;
        mean[c] = (float)value;
        squares += value * value;
    }
    double centred = sums[width] / (double)num_nodes - squares;
    centred = centred > 0.0 ? centred : 0.0;
    const float alpha = (float)(scale / sqrt(eps + centred));
#pragma omp parallel num_threads(dg_threads(num_nodes, 64, max_threads))
    {
        int64_t begin, end;
        dg_thread_rows(num_nodes, &begin, &end);
        for (int64_t i = begin; i < end; ++i) {
            float *row = x + i * width;
            const float *m = message + i * width;
#pragma omp simd
            for (int64_t c = 0; c < width; ++c) row[c] += alpha * (m[c] - mean[c]);
        }
    }
    free(mean);
    return 0;
}
