/* The population's bfloat16 kernels (rl/fused.py): the MLP's first layer, and its output
 * layer fused with the ReLU before it, forward and backward, and Adam with the target
 * update, for S independent slots. The 256x256 matmul between the layers stays torch's
 * (AMX).
 *
 * Shapes (all contiguous, slot-major): x (S,B,I) f32, w1 (S,I,H) f32, b1 (S,H) f32,
 * h1 (S,B,H) bf16, z2 (S,B,H) bf16 (the second layer's matmul, before its bias), b2 (S,H)
 * f32, w3t (S,N,H) f32 (the output weight transposed), b3 (S,N) f32, q (S,B,N) f32.
 *
 * Every sum runs in float32 in a fixed order that depends only on the slot's own data
 * and the shapes: a slot's numbers do not depend on S or on the other slots. Blocks of
 * UB hidden units (and RB rows) are computed in vector registers (GCC/clang vector
 * extensions); the units past the last whole block take scalar loops that sum in the
 * same order. bfloat16 is stored as its 16 bits and rounded to nearest even, as torch
 * rounds it.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define LANES 16 /* floats per vector */
#define UB 32    /* hidden units per block: two vectors */
#define RB 4     /* rows per block of the first layer's forward */
#define IMAX 8   /* inputs the first layer's backward keeps in registers */

typedef float vf __attribute__((vector_size(64)));
typedef uint32_t vu __attribute__((vector_size(64)));
typedef uint16_t vh __attribute__((vector_size(32)));

static inline float bf16_to_f32(uint16_t h) {
    uint32_t u = (uint32_t)h << 16;
    float f;
    memcpy(&f, &u, 4);
    return f;
}

static inline uint16_t f32_to_bf16(float f) { /* branch-free, so that loops vectorise */
    uint32_t u;
    memcpy(&u, &f, 4);
    const uint32_t rounded = (u + 0x7fffu + ((u >> 16) & 1u)) >> 16, quiet = (u >> 16) | 0x40u;
    return (uint16_t)((u & 0x7fffffffu) > 0x7f800000u ? quiet : rounded); /* NaN stays NaN */
}

static inline vf vload(const float *p) {
    vf v;
    memcpy(&v, p, sizeof v);
    return v;
}

static inline void vstore(float *p, vf v) { memcpy(p, &v, sizeof v); }

static inline vf vload_bf16(const uint16_t *p) {
    vh h;
    memcpy(&h, p, sizeof h);
    return (vf)(__builtin_convertvector(h, vu) << 16);
}

static inline vu vbits_bf16(vf f) { /* f32_to_bf16 of every lane, in the low 16 bits */
    const vu u = (vu)f;
    const vu rounded = (u + 0x7fffu + ((u >> 16) & 1u)) >> 16, quiet = (u >> 16) | 0x40u;
    const vu nan = (vu)((u & 0x7fffffffu) > 0x7f800000u);
    return (nan & quiet) | (~nan & rounded);
}

static inline void vstore_bf16(uint16_t *p, vf f) {
    const vh h = __builtin_convertvector(vbits_bf16(f), vh);
    memcpy(p, &h, sizeof h);
}

static inline vf vround_bf16(vf f) { return (vf)(vbits_bf16(f) << 16); }

static inline vf vrelu(vf a) {
    const vf zero = {0};
    return (vf)((vu)a & (vu)(a > zero));
}

static inline vf vmask(vf g, vf h) { /* g where h > 0, else 0 */
    const vf zero = {0};
    return (vf)((vu)g & (vu)(h > zero));
}

/* sum_k a[k] * b[k]: LANES partial sums, added pairwise, then the tail in order */
static inline float dot(const float *restrict a, const float *restrict b, int n) {
    float acc[LANES] = {0};
    const int whole = n - n % LANES;
    for (int k = 0; k < whole; k += LANES)
        for (int j = 0; j < LANES; ++j) acc[j] += a[k + j] * b[k + j];
    for (int w = LANES / 2; w > 0; w /= 2)
        for (int j = 0; j < w; ++j) acc[j] += acc[j + w];
    float s = acc[0];
    for (int k = whole; k < n; ++k) s += a[k] * b[k];
    return s;
}

/* h1 = bf16(relu(x @ w1 + b1)): per unit, the bias plus the inputs' products in order */
void l1_forward(int S, int B, int I, int H, const float *restrict x, const float *restrict w1,
                const float *restrict b1, uint16_t *restrict h1) {
    for (int s = 0; s < S; ++s) {
        const float *w = w1 + (int64_t)s * I * H, *bias = b1 + (int64_t)s * H;
        const float *xs = x + (int64_t)s * B * I;
        uint16_t *hs = h1 + (int64_t)s * B * H;
        int k0 = 0;
        for (; k0 + UB <= H; k0 += UB) {
            const vf c0 = vload(bias + k0), c1 = vload(bias + k0 + LANES);
            int b = 0;
            for (; b + RB <= B; b += RB) {
                vf a[RB][2];
                for (int r = 0; r < RB; ++r) a[r][0] = c0, a[r][1] = c1;
                for (int i = 0; i < I; ++i) {
                    const float *wi = w + (int64_t)i * H + k0;
                    const vf w0 = vload(wi), w1v = vload(wi + LANES);
                    for (int r = 0; r < RB; ++r) {
                        const float xr = xs[(int64_t)(b + r) * I + i];
                        a[r][0] += xr * w0;
                        a[r][1] += xr * w1v;
                    }
                }
                for (int r = 0; r < RB; ++r) {
                    uint16_t *out = hs + (int64_t)(b + r) * H + k0;
                    vstore_bf16(out, vrelu(a[r][0]));
                    vstore_bf16(out + LANES, vrelu(a[r][1]));
                }
            }
            for (; b < B; ++b) {
                vf a0 = c0, a1 = c1;
                for (int i = 0; i < I; ++i) {
                    const float xr = xs[(int64_t)b * I + i], *wi = w + (int64_t)i * H + k0;
                    a0 += xr * vload(wi);
                    a1 += xr * vload(wi + LANES);
                }
                vstore_bf16(hs + (int64_t)b * H + k0, vrelu(a0));
                vstore_bf16(hs + (int64_t)b * H + k0 + LANES, vrelu(a1));
            }
        }
        for (int k = k0; k < H; ++k)
            for (int b = 0; b < B; ++b) {
                float a = bias[k];
                for (int i = 0; i < I; ++i) a += xs[(int64_t)b * I + i] * w[(int64_t)i * H + k];
                hs[(int64_t)b * H + k] = f32_to_bf16(a > 0.0f ? a : 0.0f);
            }
    }
}

/* gz1 = relu'(h1) * gh1 (never stored); when gw1 is not NULL, gw1 = x^T gz1 and gb1 =
 * sum_b gz1 (every sum over the rows in order); when gx is not NULL, gx = gz1 w1^T. */
void l1_backward(int S, int B, int I, int H, const float *restrict x, const float *restrict w1,
                 const uint16_t *restrict h1, const uint16_t *restrict gh1,
                 float *restrict gw1, float *restrict gb1, float *restrict gx) {
    float gz[H];
    for (int s = 0; s < S; ++s) {
        const float *w = w1 + (int64_t)s * I * H, *xs = x + (int64_t)s * B * I;
        const uint16_t *hs = h1 + (int64_t)s * B * H, *gs = gh1 + (int64_t)s * B * H;
        if (gw1) {
            float *gw = gw1 + (int64_t)s * I * H, *gb = gb1 + (int64_t)s * H;
            int k0 = 0;
            for (; I <= IMAX && k0 + UB <= H; k0 += UB) {
                vf aw[IMAX][2], ab0 = {0}, ab1 = {0};
                for (int i = 0; i < IMAX; ++i) aw[i][0] = ab0, aw[i][1] = ab0;
                for (int b = 0; b < B; ++b) {
                    const int64_t at = (int64_t)b * H + k0;
                    const vf g0 = vmask(vload_bf16(gs + at), vload_bf16(hs + at));
                    const vf g1 = vmask(vload_bf16(gs + at + LANES), vload_bf16(hs + at + LANES));
                    ab0 += g0;
                    ab1 += g1;
                    for (int i = 0; i < IMAX; ++i)
                        if (i < I) {
                            const float xi = xs[(int64_t)b * I + i];
                            aw[i][0] += xi * g0;
                            aw[i][1] += xi * g1;
                        }
                }
                vstore(gb + k0, ab0);
                vstore(gb + k0 + LANES, ab1);
                for (int i = 0; i < I; ++i) {
                    vstore(gw + (int64_t)i * H + k0, aw[i][0]);
                    vstore(gw + (int64_t)i * H + k0 + LANES, aw[i][1]);
                }
            }
            for (int k = k0; k < H; ++k) {
                float ab = 0.0f;
                for (int i = 0; i < I; ++i) gw[(int64_t)i * H + k] = 0.0f;
                for (int b = 0; b < B; ++b) {
                    const int64_t at = (int64_t)b * H + k;
                    const float g = bf16_to_f32(hs[at]) > 0.0f ? bf16_to_f32(gs[at]) : 0.0f;
                    ab += g;
                    for (int i = 0; i < I; ++i) gw[(int64_t)i * H + k] += xs[(int64_t)b * I + i] * g;
                }
                gb[k] = ab;
            }
        }
        if (gx)
            for (int b = 0; b < B; ++b) {
                const int64_t at = (int64_t)b * H;
                for (int k = 0; k < H; ++k)
                    gz[k] = bf16_to_f32(hs[at + k]) > 0.0f ? bf16_to_f32(gs[at + k]) : 0.0f;
                for (int i = 0; i < I; ++i)
                    gx[((int64_t)s * B + b) * I + i] = dot(gz, w + (int64_t)i * H, H);
            }
    }
}

/* q = relu(z2 + b2) @ w3 + b3: z2 in bf16, every product and sum in float32 */
void out_forward(int S, int B, int H, int N, const uint16_t *restrict z2,
                 const float *restrict b2, const float *restrict w3t, const float *restrict b3,
                 float *restrict q) {
    float h[H];
    for (int s = 0; s < S; ++s) {
        const float *w = w3t + (int64_t)s * N * H, *bias = b2 + (int64_t)s * H;
        for (int b = 0; b < B; ++b) {
            const int64_t row = (int64_t)s * B + b;
            const uint16_t *zb = z2 + row * H;
            for (int k = 0; k < H; ++k) {
                const float v = bf16_to_f32(zb[k]) + bias[k];
                h[k] = v > 0.0f ? v : 0.0f;
            }
            for (int n = 0; n < N; ++n) q[row * N + n] = b3[s * N + n] + dot(h, w + n * H, H);
        }
    }
}

/* gz2 = bf16(relu'(z2 + b2) * (g @ w3^T)); when gw3t is not NULL also gw3t = g^T relu(z2 +
 * b2) and gb2 = sum_b gz2 (of the rounded gz2, the gradient the second layer's weight
 * sees), every sum over the rows in order. Row by row: the loops over the units vectorise,
 * and the sums (N + 1 rows of H floats) stay in the L1 cache. */
void out_backward(int S, int B, int H, int N, const uint16_t *restrict z2,
                  const float *restrict b2, const float *restrict w3t, const float *restrict g,
                  uint16_t *restrict gz2, float *restrict gw3t, float *restrict gb2) {
    float t[H], h[H];
    for (int s = 0; s < S; ++s) {
        const float *w = w3t + (int64_t)s * N * H, *bias = b2 + (int64_t)s * H;
        float *gw = gw3t ? gw3t + (int64_t)s * N * H : 0, *gb = gb2 ? gb2 + (int64_t)s * H : 0;
        if (gw) {
            memset(gw, 0, sizeof(float) * N * H);
            memset(gb, 0, sizeof(float) * H);
        }
        for (int b = 0; b < B; ++b) {
            const int64_t row = (int64_t)s * B + b;
            const uint16_t *zb = z2 + row * H;
            uint16_t *out = gz2 + row * H;
            const float *gr = g + row * N;
            for (int k = 0; k < H; ++k) {
                const float v = bf16_to_f32(zb[k]) + bias[k];
                h[k] = v > 0.0f ? v : 0.0f;
                t[k] = gr[0] * w[k];
            }
            for (int n = 1; n < N; ++n) {
                const float gn = gr[n], *wn = w + n * H;
                for (int k = 0; k < H; ++k) t[k] += gn * wn[k];
            }
            for (int k = 0; k < H; ++k) out[k] = f32_to_bf16(h[k] > 0.0f ? t[k] : 0.0f);
            if (gw) {
                for (int k = 0; k < H; ++k) gb[k] += bf16_to_f32(out[k]);
                for (int n = 0; n < N; ++n) {
                    const float gn = gr[n];
                    float *gwn = gw + n * H;
                    for (int k = 0; k < H; ++k) gwn[k] += h[k] * gn;
                }
            }
        }
    }
}

/* Adam on the rows of the listed slots of one stacked parameter (each slot's row is
 * row_len numbers), as torch's fused Adam computes it (the step's bias corrections come
 * per slot: step_size = lr / (1 - beta1^t), bc2_sqrt = sqrt(1 - beta2^t); 1 - beta in
 * double, rounded once, as torch has it). The gradient
 * is float32 (g32) or bfloat16 (g16). Then, where not NULL: p16 = bf16(p), and for the
 * slots whose lerp flag is set, target += tau * (p - target) and target16 = bf16(target).
 */
void adam_rows(int n, const int *restrict slots, const float *restrict step_size,
               const float *restrict bc2_sqrt, const int *restrict lerp, int64_t row_len,
               float *restrict p, const float *restrict g32, const uint16_t *restrict g16,
               float *restrict m, float *restrict v, float beta1, float beta2, float eps,
               float one_minus_beta1, float one_minus_beta2,
               uint16_t *restrict p16, float *restrict target, uint16_t *restrict target16,
               float tau) {
    for (int r = 0; r < n; ++r) {
        const int64_t off = (int64_t)slots[r] * row_len;
        const float a = step_size[r], c = bc2_sqrt[r];
        float *pr = p + off, *mr = m + off, *vr = v + off;
        /* separate loops for the cases: a condition inside one would stop it vectorising */
        if (g32)
            for (int64_t k = 0; k < row_len; ++k) {
                const float g = g32[off + k];
                mr[k] += one_minus_beta1 * (g - mr[k]); /* torch's lerp */
                vr[k] = vr[k] * beta2 + one_minus_beta2 * g * g;
                pr[k] -= a * mr[k] / (sqrtf(vr[k]) / c + eps);
            }
        else
            for (int64_t k = 0; k < row_len; ++k) {
                const float g = bf16_to_f32(g16[off + k]);
                mr[k] += one_minus_beta1 * (g - mr[k]);
                vr[k] = vr[k] * beta2 + one_minus_beta2 * g * g;
                pr[k] -= a * mr[k] / (sqrtf(vr[k]) / c + eps);
            }
        if (p16)
            for (int64_t k = 0; k < row_len; ++k) p16[off + k] = f32_to_bf16(pr[k]);
        if (target && lerp[r]) {
            float *tr = target + off;
            for (int64_t k = 0; k < row_len; ++k) tr[k] += tau * (pr[k] - tr[k]);
            if (target16)
                for (int64_t k = 0; k < row_len; ++k) target16[off + k] = f32_to_bf16(tr[k]);
        }
    }
}
