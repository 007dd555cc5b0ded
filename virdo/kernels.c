/* Fused CPU kernels for the particle filter's Refine (virdo/filter.py), loaded by virdo/native.py.

   Each replaces a chain of PyTorch ops that are each one pass over a (rows x points) bfloat16 tensor of a
   few MB: a product with 3 or 4 terms per output (a GEMM library is slow at such a short inner dimension),
   its bias, and its ReLU or ReLU mask. Here they are one pass: float32 arithmetic, one rounding to
   bfloat16 (round to nearest even, as PyTorch's float -> bfloat16 cast). bfloat16 is passed as its bit
   pattern (uint16); a bfloat16 is > 0 exactly when its bits, read as int16, are > 0.

   Plain C for the compiler's vectorizer (-O3 -march=native); no state, safe to call from several threads
   on disjoint outputs. */

#include <stdint.h>
#include <string.h>

#define BLOCK 512

static inline uint16_t to_bf16(float f) {
    uint32_t x;
    memcpy(&x, &f, sizeof x);
    if ((x & 0x7FFFFFFFu) > 0x7F800000u) return (uint16_t)((x >> 16) | 0x40u); /* NaN stays a (quiet) NaN */
    x += 0x7FFFu + ((x >> 16) & 1u);
    return (uint16_t)(x >> 16);
}

static inline float from_bf16(uint16_t h) {
    uint32_t x = (uint32_t)h << 16;
    float f;
    memcpy(&f, &x, sizeof f);
    return f;
}

/* out[b, r, p] = post(bias[b, r] + sum_k w[b, r, k] * u[b, k, p]), b < B, r < R, p < P, k < K (K <= 8).

   w: float32 (B, R, K) contiguous; u: float32, rows of P with u[b, k, :] at u + b * u_bstride + k * P
   (u_bstride = 0: one u for every b); bias: float32 (B, R) or NULL; out: bfloat16 (B, R, P) contiguous.
   post: mask != NULL -> keep where mask[b, r, p] > 0 (bfloat16 bits, (B, R, P) contiguous), else 0;
   mask == NULL and relu -> max(0, .); else identity. Returns 0, or -1 when K is out of range. */
int rig_small_k(int64_t B, int64_t R, int64_t K, int64_t P, const float *restrict w,
                const float *restrict u, int64_t u_bstride, const float *restrict bias,
                const int16_t *restrict mask, int relu, uint16_t *restrict out) {
    if (K < 1 || K > 8) return -1;
    for (int64_t b = 0; b < B; ++b) {
        const float *ub = u + b * u_bstride;
        for (int64_t r = 0; r < R; ++r) {
            const int64_t row = b * R + r;
            const float *wr = w + row * K;
            const float c = bias ? bias[row] : 0.0f;
            uint16_t *o = out + row * P;
            if (K == 3) {
                const float w0 = wr[0], w1 = wr[1], w2 = wr[2];
                const float *u0 = ub, *u1 = ub + P, *u2 = ub + 2 * P;
                if (mask) {
                    const int16_t *m = mask + row * P;
                    for (int64_t p = 0; p < P; ++p) {
                        const uint16_t v = to_bf16(c + w0 * u0[p] + w1 * u1[p] + w2 * u2[p]);
                        o[p] = m[p] > 0 ? v : 0;
                    }
                } else if (relu) {
                    for (int64_t p = 0; p < P; ++p) {
                        const float a = c + w0 * u0[p] + w1 * u1[p] + w2 * u2[p];
                        o[p] = to_bf16(a > 0.0f ? a : 0.0f);
                    }
                } else {
                    for (int64_t p = 0; p < P; ++p) o[p] = to_bf16(c + w0 * u0[p] + w1 * u1[p] + w2 * u2[p]);
                }
                continue;
            }
            /* any K: float32 accumulators over blocks of points, one term at a time (vectorizes) */
            const int16_t *m = mask ? mask + row * P : 0;
            float acc[BLOCK];
            for (int64_t p0 = 0; p0 < P; p0 += BLOCK) {
                const int64_t np = P - p0 < BLOCK ? P - p0 : BLOCK;
                for (int64_t p = 0; p < np; ++p) acc[p] = c;
                for (int64_t k = 0; k < K; ++k) {
                    const float wk = wr[k];
                    const float *uk = ub + k * P + p0;
                    for (int64_t p = 0; p < np; ++p) acc[p] += wk * uk[p];
                }
                uint16_t *op = o + p0;
                if (m) {
                    for (int64_t p = 0; p < np; ++p) op[p] = m[p0 + p] > 0 ? to_bf16(acc[p]) : 0;
                } else if (relu) {
                    for (int64_t p = 0; p < np; ++p) op[p] = to_bf16(acc[p] > 0.0f ? acc[p] : 0.0f);
                } else {
                    for (int64_t p = 0; p < np; ++p) op[p] = to_bf16(acc[p]);
                }
            }
        }
    }
    return 0;
}

/* x[b, r, p] = max(0, x[b, r, p] + bias[b, r]) in place: x bfloat16 (B, R, P) contiguous, bias float32
   (B, R). The bias and ReLU of a product computed without them (one pass instead of a bias copy before
   the product and a ReLU pass after it). */
void rig_bias_relu(int64_t B, int64_t R, int64_t P, uint16_t *restrict x, const float *restrict bias) {
    for (int64_t row = 0; row < B * R; ++row) {
        uint16_t *xr = x + row * P;
        const float c = bias[row];
        for (int64_t p = 0; p < P; ++p) {
            const float a = from_bf16(xr[p]) + c;
            xr[p] = to_bf16(a > 0.0f ? a : 0.0f);
        }
    }
}

/* rig_small_k in float32 throughout (the float32 path of Refine): out float32 (B, R, P) contiguous; mask
   float32 (B, R, P), keep where > 0; otherwise as rig_small_k. */
int rig_small_k_f32(int64_t B, int64_t R, int64_t K, int64_t P, const float *restrict w,
                    const float *restrict u, int64_t u_bstride, const float *restrict bias,
                    const float *restrict mask, int relu, float *restrict out) {
    if (K < 1 || K > 8) return -1;
    for (int64_t b = 0; b < B; ++b) {
        const float *ub = u + b * u_bstride;
        for (int64_t r = 0; r < R; ++r) {
            const int64_t row = b * R + r;
            const float *wr = w + row * K;
            const float c = bias ? bias[row] : 0.0f;
            float *o = out + row * P;
            if (K == 3) {
                const float w0 = wr[0], w1 = wr[1], w2 = wr[2];
                const float *u0 = ub, *u1 = ub + P, *u2 = ub + 2 * P;
                if (mask) {
                    const float *m = mask + row * P;
                    for (int64_t p = 0; p < P; ++p) {
                        const float v = c + w0 * u0[p] + w1 * u1[p] + w2 * u2[p];
                        o[p] = m[p] > 0.0f ? v : 0.0f;
                    }
                } else if (relu) {
                    for (int64_t p = 0; p < P; ++p) {
                        const float a = c + w0 * u0[p] + w1 * u1[p] + w2 * u2[p];
                        o[p] = a > 0.0f ? a : 0.0f;
                    }
                } else {
                    for (int64_t p = 0; p < P; ++p) o[p] = c + w0 * u0[p] + w1 * u1[p] + w2 * u2[p];
                }
                continue;
            }
            const float *m = mask ? mask + row * P : 0;
            for (int64_t p = 0; p < P; ++p) o[p] = c;
            for (int64_t k = 0; k < K; ++k) {
                const float wk = wr[k];
                const float *uk = ub + k * P;
                for (int64_t p = 0; p < P; ++p) o[p] += wk * uk[p];
            }
            if (m) {
                for (int64_t p = 0; p < P; ++p) o[p] = m[p] > 0.0f ? o[p] : 0.0f;
            } else if (relu) {
                for (int64_t p = 0; p < P; ++p) o[p] = o[p] > 0.0f ? o[p] : 0.0f;
            }
        }
    }
    return 0;
}

/* rig_bias_relu for float32 x. */
void rig_bias_relu_f32(int64_t B, int64_t R, int64_t P, float *restrict x, const float *restrict bias) {
    for (int64_t row = 0; row < B * R; ++row) {
        float *xr = x + row * P;
        const float c = bias[row];
        for (int64_t p = 0; p < P; ++p) {
            const float a = xr[p] + c;
            xr[p] = a > 0.0f ? a : 0.0f;
        }
    }
}
