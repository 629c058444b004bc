/* The portable population's float32 kernels (rl/portable.py): every layer of the stacked
 * two-hidden-layer ReLU MLP, forward and backward, Adam with the target update, the TD
 * target, tanh and the target-smoothing noise, for S independent slots.
 *
 * The same bits on every x86-64 CPU, at every instruction-set level this file is built
 * for (x86-64-v2 without FMA, AVX2, AVX-512):
 * - every multiply-add is one explicit fused multiply-add (vfma, fmaf), rounded once,
 *   and the build contracts nothing else (-ffp-contract=off); where the CPU has no FMA,
 *   fmaf computes the same correctly rounded result in software;
 * - every sum runs in one order that depends only on the shapes: an output of a matmul
 *   is one chain over its inner index in ascending order; a dot product is LANES partial
 *   chains added pairwise; the vector width only decides how many chains run at once;
 * - tanh, log, cos and the normal draws are computed here from +, -, *, / and sqrt,
 *   never by a library whose bits depend on the CPU.
 *
 * Shapes (contiguous, slot-major): x (S,B,I), w1 (S,I,H), b1 (S,H), w2 (S,H,H), b2 (S,H),
 * w3 (S,H,N), w3t (S,N,H) (w3 transposed), b3 (S,N); activations (S,B,H), Q (S,B,N).
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#if defined(__AVX512F__) || defined(__FMA__)
#include <immintrin.h>
#endif

#define LANES 16 /* the chains of a dot product, whatever the vector width */
#define MR 6     /* rows of a matmul's output block */
#define CHUNK 48 /* rows a forward pass takes through its three layers at a time (MR's multiple) */

/* vn: the widest vector this build has (W floats); vfma(a, b, c) = a * b + c in every
 * lane, rounded once */
#if defined(__AVX512F__)
#define W 16
typedef __m512 vn;
static inline vn vfma(vn a, vn b, vn c) { return _mm512_fmadd_ps(a, b, c); }
static inline vn vsplat(float a) { return _mm512_set1_ps(a); }
#elif defined(__FMA__)
#define W 8
typedef __m256 vn;
static inline vn vfma(vn a, vn b, vn c) { return _mm256_fmadd_ps(a, b, c); }
static inline vn vsplat(float a) { return _mm256_set1_ps(a); }
#else
#define W 4
typedef float vn __attribute__((vector_size(16)));
static inline vn vfma(vn a, vn b, vn c) {
    vn r;
    for (int j = 0; j < W; ++j) r[j] = fmaf(a[j], b[j], c[j]);
    return r;
}
static inline vn vsplat(float a) { return (vn){a, a, a, a}; }
#endif
#define NR (2 * W) /* columns of a matmul's output block: two vectors */
#ifndef NC
#define NC 256 /* columns whose panels a row block is multiplied with in turn */
#endif
typedef int32_t vi __attribute__((vector_size(sizeof(vn))));

static inline vn vload(const float *p) {
    vn v;
    memcpy(&v, p, sizeof v);
    return v;
}

static inline void vstore(float *p, vn v) { memcpy(p, &v, sizeof v); }

static inline vn vrelu(vn a) { return (vn)((vi)a & (vi)(a > (vn){0})); }

static inline vn vmask(vn g, vn h) { return (vn)((vi)g & (vi)(h > (vn){0})); }

const char *portable_level(void) { /* what this build multiplies with */
#if defined(__AVX512F__)
    return "avx512f+fma";
#elif defined(__FMA__)
    return "avx2+fma";
#else
    return "fmaf";
#endif
}

/* a dot's LANES chains added pairwise (t[j] += t[j + w], w = 8, 4, 2, 1), then its tail
 * k = whole.. n - 1 in order */
static float dot_sum(const vn *acc, const float *a, const float *b, int whole, int n) {
    float s;
#if W == 8 || W == 16
#if W == 16
    const __m256 high = _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(acc[0]), 1));
    const __m256 v = _mm256_add_ps(_mm512_castps512_ps256(acc[0]), high);
#else
    const __m256 v = _mm256_add_ps(acc[0], acc[1]);
#endif
    __m128 h = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    h = _mm_add_ps(h, _mm_movehl_ps(h, h));
    s = _mm_cvtss_f32(_mm_add_ss(h, _mm_shuffle_ps(h, h, 1)));
#else
    float t[LANES];
    for (int v = 0; v < LANES / W; ++v) vstore(t + v * W, acc[v]);
    for (int w = LANES / 2; w > 0; w /= 2)
        for (int j = 0; j < w; ++j) t[j] += t[j + w];
    s = t[0];
#endif
    for (int k = whole; k < n; ++k) s = fmaf(a[k], b[k], s);
    return s;
}

/* sum_k a[k] * b[k]: LANES chains over k = j, j + LANES, ..., added pairwise, then the
 * tail in order: the same bits whatever the vector width */
static float dot(const float *restrict a, const float *restrict b, int n) {
    vn acc[LANES / W];
    for (int v = 0; v < LANES / W; ++v) acc[v] = (vn){0};
    const int whole = n - n % LANES;
    for (int k = 0; k < whole; k += LANES)
        for (int v = 0; v < LANES / W; ++v)
            acc[v] = vfma(vload(a + k + v * W), vload(b + k + v * W), acc[v]);
    return dot_sum(acc, a, b, whole, n);
}

/* four dots with one shared operand at once, out[q] = dot(a[q], b, n) with the same
 * chains and sums (a product's two factors commute, so dot(b, a[q], n) too): enough
 * independent chains to keep both FMA units busy (one dot alone waits on its latency),
 * b loaded once for the four */
static void dot4(const float *const a[4], const float *b, int n, float out[4]) {
    vn acc[4][LANES / W];
    for (int q = 0; q < 4; ++q)
        for (int v = 0; v < LANES / W; ++v) acc[q][v] = (vn){0};
    const int whole = n - n % LANES;
    for (int k = 0; k < whole; k += LANES)
#pragma GCC unroll 4
        for (int v = 0; v < LANES / W; ++v) {
            const vn bv = vload(b + k + v * W);
#pragma GCC unroll 4
            for (int q = 0; q < 4; ++q) acc[q][v] = vfma(vload(a[q] + k + v * W), bv, acc[q][v]);
        }
    for (int q = 0; q < 4; ++q) out[q] = dot_sum(acc[q], a[q], b, whole, n);
}

/* ---- the matmul: C (M x N) = init + sum_p A(m, p) B(p, n), p ascending ----------------
 * A(m, p) = a[m * ars + p * acs]; B(p, n) = b[p * brs + n * bcs]; init: bias[n] (or 0);
 * then relu (mode RELU) or the mask of another matrix (mode MASK: C = 0 where mask(m, n)
 * <= 0, mask row-major with N columns). B's columns are packed NR at a time into panel
 * (K * NR floats); a block of MR x NR outputs is held in registers over the whole chain. */
enum { PLAIN = 0, RELU = 1, MASK = 2 };

static inline vn finish(vn acc, int mode, const float *mask_at) {
    if (mode == RELU) return vrelu(acc);
    if (mode == MASK) return vmask(acc, vload(mask_at));
    return acc;
}

static float finish1(float acc, int mode, const float *mask_at) {
    if (mode == RELU) return acc > 0.0f ? acc : 0.0f;
    if (mode == MASK && !(*mask_at > 0.0f)) return 0.0f;
    return acc;
}

#define ROW(r)                                      \
    do {                                            \
        const vn ar = vsplat(ap[(r) * ra]);         \
        x##r = vfma(ar, b0, x##r);                  \
        y##r = vfma(ar, b1, y##r);                  \
    } while (0)

/* the MR x NR block at (m0, n0) from A's rows (A(m0 + r, p) = apk[r * ra + p * pa]) and
 * B's columns n0.. (B(p, n0 + j) = bp[p * bps + j]: a packed panel, bps = NR, or B's rows
 * in place), rows past M not stored */
static inline void block(int M, int N, int K, int m0, int n0, const float *restrict apk,
                         int64_t ra, int64_t pa, const float *restrict bp, int64_t bps,
                         const float *bias, int mode, const float *mask, float *c) {
    const vn i0 = bias ? vload(bias + n0) : (vn){0}, i1 = bias ? vload(bias + n0 + W) : (vn){0};
    vn x0 = i0, x1 = i0, x2 = i0, x3 = i0, x4 = i0, x5 = i0;
    vn y0 = i1, y1 = i1, y2 = i1, y3 = i1, y4 = i1, y5 = i1;
#pragma GCC unroll 4
    for (int p = 0; p < K; ++p) {
        const vn b0 = vload(bp + p * bps), b1 = vload(bp + p * bps + W);
        const float *ap = apk + p * pa;
        ROW(0);
        ROW(1);
        ROW(2);
        ROW(3);
        ROW(4);
        ROW(5);
    }
    const vn xs[MR] = {x0, x1, x2, x3, x4, x5}, ys[MR] = {y0, y1, y2, y3, y4, y5};
    for (int r = 0; r < MR && m0 + r < M; ++r) {
        const int64_t at = (int64_t)(m0 + r) * N + n0;
        vstore(c + at, finish(xs[r], mode, mask ? mask + at : 0));
        vstore(c + at + W, finish(ys[r], mode, mask ? mask + at + W : 0));
    }
}

#if defined(__AVX2__)
/* the 8 x 8 block at src (rows ss floats apart) transposed into dst (rows ds apart) */
static inline void transpose8(const float *src, int64_t ss, float *dst, int64_t ds) {
    __m256 r[8], t[8];
    for (int i = 0; i < 8; ++i) r[i] = _mm256_loadu_ps(src + i * ss);
    for (int i = 0; i < 8; i += 2) {
        t[i] = _mm256_unpacklo_ps(r[i], r[i + 1]);
        t[i + 1] = _mm256_unpackhi_ps(r[i], r[i + 1]);
    }
    for (int i = 0; i < 8; i += 4) {
        r[i] = _mm256_shuffle_ps(t[i], t[i + 2], 0x44);
        r[i + 1] = _mm256_shuffle_ps(t[i], t[i + 2], 0xee);
        r[i + 2] = _mm256_shuffle_ps(t[i + 1], t[i + 3], 0x44);
        r[i + 3] = _mm256_shuffle_ps(t[i + 1], t[i + 3], 0xee);
    }
    for (int i = 0; i < 4; ++i) {
        _mm256_storeu_ps(dst + i * ds, _mm256_permute2f128_ps(r[i], r[i + 4], 0x20));
        _mm256_storeu_ps(dst + (i + 4) * ds, _mm256_permute2f128_ps(r[i], r[i + 4], 0x31));
    }
}
#endif

/* B's whole column blocks packed NR at a time (copies: no arithmetic): panel n0 / NR at
 * n0 * K. B's rows copied whole where they are contiguous (bcs = 1); a transposed B
 * (brs = 1) 8 x 8 blocks at a time where the build has AVX2 */
static void pack_panels(int N, int K, const float *b, int64_t brs, int64_t bcs,
                        float *restrict panels) {
    const int whole = N - N % NR;
    for (int n0 = 0; n0 < whole; n0 += NR) {
        float *bp = panels + (int64_t)n0 * K;
        if (bcs == 1) {
            for (int p = 0; p < K; ++p) memcpy(bp + p * NR, b + p * brs + n0, sizeof(float) * NR);
            continue;
        }
        int p0 = 0;
#if defined(__AVX2__)
        if (brs == 1)
            for (; p0 + 8 <= K; p0 += 8)
                for (int j = 0; j < NR; j += 8)
                    transpose8(b + (int64_t)(n0 + j) * bcs + p0, bcs, bp + p0 * NR + j, NR);
#endif
        for (int j = 0; j < NR; ++j)
            for (int p = p0; p < K; ++p) bp[p * NR + j] = b[p * brs + (n0 + j) * bcs];
    }
}

/* C = init + A B with B's panels already packed (pack_panels), or B's rows read in place
 * where panels is NULL (bcs = 1); the columns past the last whole block read B itself.
 * apk: K * MR floats */
static void gemm_packed(int M, int N, int K, const float *a, int64_t ars, int64_t acs,
                        const float *panels, const float *b, int64_t brs, int64_t bcs,
                        const float *bias, int mode, const float *mask, float *c,
                        float *restrict apk) {
    const int whole = N - N % NR;
    for (int c0 = 0; c0 < whole; c0 += NC) /* NC columns at a time: their panels in L2 */
        for (int m0 = 0; m0 < M; m0 += MR) {
            const float *rows = a + m0 * ars;
            int64_t ra = ars, pa = acs;
            if (acs != 1 || m0 + MR > M) { /* A's MR rows packed, zeros past M */
                if (ars == 1 && m0 + MR <= M) /* a transposed A: each p's MR rows adjacent */
                    for (int p = 0; p < K; ++p)
                        memcpy(apk + p * MR, a + m0 + p * acs, sizeof(float) * MR);
                else
                    for (int p = 0; p < K; ++p)
                        for (int r = 0; r < MR; ++r)
                            apk[p * MR + r] = m0 + r < M ? a[(m0 + r) * ars + p * acs] : 0.0f;
                rows = apk, ra = 1, pa = MR;
            }
            for (int n0 = c0; n0 < whole && n0 < c0 + NC; n0 += NR)
                block(M, N, K, m0, n0, rows, ra, pa, panels ? panels + (int64_t)n0 * K : b + n0,
                      panels ? NR : brs, bias, mode, mask, c);
        }
    for (int n = whole; n < N; ++n) /* columns past the last whole block: the same chains */
        for (int m = 0; m < M; ++m) {
            float acc = bias ? bias[n] : 0.0f;
            for (int p = 0; p < K; ++p) acc = fmaf(a[m * ars + p * acs], b[p * brs + n * bcs], acc);
            const int64_t at = (int64_t)m * N + n;
            c[at] = finish1(acc, mode, mask ? mask + at : 0);
        }
}

/* work: K * N + K * MR floats */
static void gemm(int M, int N, int K, const float *a, int64_t ars, int64_t acs,
                 const float *b, int64_t brs, int64_t bcs, const float *bias, int mode,
                 const float *mask, float *c, float *restrict work) {
    const int whole = N - N % NR;
    if (M == 1 && bcs == 1) { /* one row (acting): B read in place, the same chains */
        int n0 = 0;
        for (; n0 + 2 * NR <= whole; n0 += 2 * NR) { /* four chains at once */
            vn acc[4];
            for (int q = 0; q < 4; ++q) acc[q] = bias ? vload(bias + n0 + q * W) : (vn){0};
            for (int p = 0; p < K; ++p) {
                const vn ap = vsplat(a[p * acs]);
                const float *row = b + p * brs + n0;
                acc[0] = vfma(ap, vload(row), acc[0]);
                acc[1] = vfma(ap, vload(row + W), acc[1]);
                acc[2] = vfma(ap, vload(row + 2 * W), acc[2]);
                acc[3] = vfma(ap, vload(row + 3 * W), acc[3]);
            }
            for (int q = 0; q < 4; ++q)
                vstore(c + n0 + q * W, finish(acc[q], mode, mask ? mask + n0 + q * W : 0));
        }
        for (; n0 < whole; n0 += NR) { /* two chains: NR columns */
            vn acc0 = bias ? vload(bias + n0) : (vn){0};
            vn acc1 = bias ? vload(bias + n0 + W) : (vn){0};
            for (int p = 0; p < K; ++p) {
                const vn ap = vsplat(a[p * acs]);
                acc0 = vfma(ap, vload(b + p * brs + n0), acc0);
                acc1 = vfma(ap, vload(b + p * brs + n0 + W), acc1);
            }
            vstore(c + n0, finish(acc0, mode, mask ? mask + n0 : 0));
            vstore(c + n0 + W, finish(acc1, mode, mask ? mask + n0 + W : 0));
        }
        for (int n = whole; n < N; ++n) {
            float acc = bias ? bias[n] : 0.0f;
            for (int p = 0; p < K; ++p) acc = fmaf(a[p * acs], b[p * brs + n], acc);
            c[n] = finish1(acc, mode, mask ? mask + n : 0);
        }
        return;
    }
    if (M < 2 * MR && bcs == 1) { /* few rows: B read in place costs less than packing it */
        gemm_packed(M, N, K, a, ars, acs, 0, b, brs, bcs, bias, mode, mask, c, work);
        return;
    }
    pack_panels(N, K, b, brs, bcs, work);
    gemm_packed(M, N, K, a, ars, acs, work, b, brs, bcs, bias, mode, mask, c,
                work + (int64_t)K * whole);
}

/* h2 = relu(h1 @ w2 + b2), per slot; panel: scratch of H * (N + MR) floats */
void pf_hidden(int S, int B, int H, int N, const float *h1, const float *w2, const float *b2,
               float *h2, float *panel) {
    for (int s = 0; s < S; ++s)
        gemm(B, N, H, h1 + (int64_t)s * B * H, H, 1, w2 + (int64_t)s * H * N, N, 1,
             b2 + (int64_t)s * N, RELU, 0, h2 + (int64_t)s * B * N, panel);
}

/* gz1 = (h1 > 0) * (gz2 @ w2^T): the hidden layer's gradient to its input, masked by
 * the first layer's ReLU */
void pf_hidden_back_input(int S, int B, int H, int N, const float *gz2, const float *w2,
                          const float *h1, float *gz1, float *panel) {
    for (int s = 0; s < S; ++s)
        gemm(B, H, N, gz2 + (int64_t)s * B * N, N, 1, w2 + (int64_t)s * H * N, 1, N, 0, MASK,
             h1 + (int64_t)s * B * H, gz1 + (int64_t)s * B * H, panel);
}

/* gw = a^T @ g (a (B, M), g (B, N)): a weight's gradient, each a chain over the rows */
void pf_weight_grad(int S, int B, int M, int N, const float *a, const float *g, float *gw,
                    float *panel) {
    for (int s = 0; s < S; ++s)
        gemm(M, N, B, a + (int64_t)s * B * M, 1, M, g + (int64_t)s * B * N, N, 1, 0, PLAIN, 0,
             gw + (int64_t)s * M * N, panel);
}

/* out[k] = sum_b g[b, k], b ascending: a bias's gradient */
void pf_colsum(int S, int B, int N, const float *g, float *out) {
    for (int s = 0; s < S; ++s) {
        const float *gs = g + (int64_t)s * B * N;
        float *o = out + (int64_t)s * N;
        for (int n = 0; n < N; ++n) o[n] = 0.0f;
        for (int b = 0; b < B; ++b)
            for (int n = 0; n < N; ++n) o[n] += gs[(int64_t)b * N + n];
    }
}

/* h1 = relu(b1 + sum_i x_i w1[i, :]), i ascending: a matmul of K = I, w1's rows read in
 * place (the register block's 12 chains keep both FMA units busy; a row at a time waits
 * on the FMA latency) */
void pf_layer1(int S, int B, int I, int H, const float *x, const float *w1, const float *b1,
               float *h1) {
    float apk[I * MR]; /* a last partial row block, packed */
    for (int s = 0; s < S; ++s)
        gemm_packed(B, H, I, x + (int64_t)s * B * I, I, 1, 0, w1 + (int64_t)s * I * H, H, 1,
                    b1 + (int64_t)s * H, RELU, 0, h1 + (int64_t)s * B * H, apk);
}

/* gx[b, i] = dot(gz1[b, :], w1[i, :]): the gradient to the network's input */
void pf_layer1_back_input(int S, int B, int I, int H, const float *gz1, const float *w1,
                          float *gx) {
    for (int s = 0; s < S; ++s)
        for (int b = 0; b < B; ++b) {
            const float *row = gz1 + ((int64_t)s * B + b) * H, *w = w1 + (int64_t)s * I * H;
            float *out = gx + ((int64_t)s * B + b) * I;
            int i = 0;
            for (; i + 4 <= I; i += 4) {
                const float *const ws[4] = {w + i * H, w + (i + 1) * H, w + (i + 2) * H,
                                            w + (i + 3) * H};
                dot4(ws, row, H, out + i);
            }
            for (; i < I; ++i) out[i] = dot(row, w + i * H, H);
        }
}

/* ---- tanh, from the double operations alone ---------------------------------------- */
static double exp_m1(double x) { /* e^x - 1 for |x| <= 20, within a few ulp */
    const double ln2 = 0.6931471805599453094;
    const double n = nearbyint(x / ln2), r = x - n * ln2; /* |r| <= ln2 / 2 */
    double term = r, sum = r; /* expm1(r): its Taylor series to r^17 / 17! */
    for (int k = 2; k <= 17; ++k) {
        term = term * r / k;
        sum += term;
    }
    if (n == 0.0) return sum;
    return ldexp(sum + 1.0, (int)n) - 1.0;
}

static float tanh_f(float x) {
    const double ax = fabs((double)x);
    if (ax > 9.5) return x > 0 ? 1.0f : -1.0f; /* tanh is 1 in float beyond 9.01 */
    const double e = exp_m1(2.0 * ax), t = e / (e + 2.0);
    return (float)(x < 0 ? -t : t);
}

/* tanh_f of eight numbers at once, by the same double operations lane by lane (each one
 * IEEE-rounded, so the same bits): the Taylor series' chain of divisions waits on their
 * latency, and eight chains share it (3.6x faster than one at a time). nearbyint is the
 * round-to-nearest of adding and subtracting 1.5 * 2^52 (exact below 2^51); ldexp by n is
 * a product with 2^n, built from its bits (exact: |n| <= 28) */
typedef double vd8 __attribute__((vector_size(64)));
typedef int64_t vl8 __attribute__((vector_size(64)));
static void tanh8(const float x[8], float out[8]) {
    const double ln2 = 0.6931471805599453094, shift = 6755399441055744.0; /* 1.5 * 2^52 */
    vd8 xd, ax;
    for (int j = 0; j < 8; ++j) {
        xd[j] = x[j];
        ax[j] = fabs(xd[j]) > 9.5 ? 9.5 : fabs(xd[j]); /* lanes past 9.5 are not used */
    }
    const vd8 y = 2.0 * ax, big = y / ln2 + shift, n = big - shift, r = y - n * ln2;
    vd8 term = r, sum = r;
    for (int k = 2; k <= 17; ++k) {
        term = term * r / (double)k;
        sum += term;
    }
    /* vector casts reinterpret the bits: big's low bits are n, plus 1.5 * 2^52's */
    const vd8 pow2 = (vd8)(((vl8)big - 0x4338000000000000LL + 1023) << 52);
    const vl8 at_zero = (vl8)(n == 0.0), scaled = (vl8)((sum + 1.0) * pow2 - 1.0);
    const vd8 e = (vd8)(((vl8)sum & at_zero) | (scaled & ~at_zero));
    const vd8 t = e / (e + 2.0);
    for (int j = 0; j < 8; ++j)
        out[j] = fabs(xd[j]) > 9.5 ? (x[j] > 0 ? 1.0f : -1.0f) : (float)(x[j] < 0 ? -t[j] : t[j]);
}

/* q = b3 + h2 @ w3 (each output a dot over the units), then tanh where squash is set */
void pf_output(int S, int B, int H, int N, const float *h2, const float *w3t, const float *b3,
               int squash, float *q) {
    for (int s = 0; s < S; ++s)
        for (int n = 0; n < N; ++n) {
            const float *w = w3t + ((int64_t)s * N + n) * H, bias = b3[s * N + n];
            const int64_t row0 = (int64_t)s * B;
            int b = 0;
            for (; b + 8 <= B; b += 8) { /* eight rows' dots, four at a time; eight tanh */
                float v[8];
                for (int half = 0; half < 8; half += 4) {
                    const int64_t r = row0 + b + half;
                    const float *const as[4] = {h2 + r * H, h2 + (r + 1) * H, h2 + (r + 2) * H,
                                                h2 + (r + 3) * H};
                    dot4(as, w, H, v + half);
                }
                for (int j = 0; j < 8; ++j) v[j] = bias + v[j];
                if (squash) tanh8(v, v);
                for (int j = 0; j < 8; ++j) q[(row0 + b + j) * N + n] = v[j];
            }
            for (; b < B; ++b) {
                const int64_t r = row0 + b;
                const float v = bias + dot(h2 + r * H, w, H);
                q[r * N + n] = squash ? tanh_f(v) : v;
            }
        }
}

/* gz2 = (h2 > 0) * (g @ w3^T), n ascending; with gw3t: gw3t[n, :] = sum_b g[b, n] h2[b, :]
 * and gb3[n] = sum_b g[b, n], b ascending */
void pf_output_back(int S, int B, int H, int N, const float *h2, const float *w3t,
                    const float *g, float *gz2, float *gw3t, float *gb3) {
    for (int s = 0; s < S; ++s) {
        const float *w = w3t + (int64_t)s * N * H;
        float *gw = gw3t ? gw3t + (int64_t)s * N * H : 0;
        if (gw) {
            memset(gw, 0, sizeof(float) * N * H);
            for (int n = 0; n < N; ++n) gb3[s * N + n] = 0.0f;
        }
        for (int b = 0; b < B; ++b) {
            const int64_t row = (int64_t)s * B + b;
            const float *hb = h2 + row * H, *gr = g + row * N;
            float *out = gz2 + row * H;
            for (int k = 0; k + W <= H; k += W) {
                vn t = {0};
                for (int n = 0; n < N; ++n) t = vfma(vsplat(gr[n]), vload(w + n * H + k), t);
                vstore(out + k, vmask(t, vload(hb + k)));
            }
            for (int k = H - H % W; k < H; ++k) {
                float t = 0.0f;
                for (int n = 0; n < N; ++n) t = fmaf(gr[n], w[n * H + k], t);
                out[k] = hb[k] > 0.0f ? t : 0.0f;
            }
            if (gw)
                for (int n = 0; n < N; ++n) {
                    gb3[s * N + n] += gr[n];
                    float *gwn = gw + n * H;
                    int k = 0;
                    for (; k + W <= H; k += W)
                        vstore(gwn + k, vfma(vsplat(gr[n]), vload(hb + k), vload(gwn + k)));
                    for (; k < H; ++k) gwn[k] = fmaf(gr[n], hb[k], gwn[k]);
                }
        }
    }
}

/* ga = g * (1 - a * a): the gradient through a = tanh(z), a the forward's output */
void pf_tanh_back(int64_t n, const float *a, const float *g, float *out) {
    for (int64_t k = 0; k < n; ++k) out[k] = g[k] * (1.0f - a[k] * a[k]);
}

/* ---- a whole network, slot by slot (each slot's activations stay in the caches) ---- */

/* the scratch pf_forward needs: the hidden weights' panels, and where the activations are
 * not kept, one chunk of each */
int64_t pf_forward_work(int H1, int H2, int keep) {
    return (int64_t)H1 * (H2 + 8) + (keep ? 0 : (int64_t)CHUNK * (H1 + H2));
}

/* out = the MLP on x (tanh of its output where squash), keeping h1 and h2 for the
 * backward, or where h1 is NULL only a chunk of them at a time (a target network's
 * forward: nothing reads them after, and 2 * B * H floats a slot are not written out);
 * work: pf_forward_work floats */
void pf_forward(int S, int B, int I, int H1, int H2, int N, const float *x, const float *w1,
                const float *b1, const float *w2, const float *b2, const float *w3t,
                const float *b3, int squash, float *h1, float *h2, float *out, float *work) {
    const int keep = h1 != 0;
    float *chunk1 = work + pf_forward_work(H1, H2, 1), *chunk2 = chunk1 + (int64_t)CHUNK * H1;
    for (int64_t s = 0; s < S; ++s) {
        float *h1s = keep ? h1 + s * B * H1 : chunk1, *h2s = keep ? h2 + s * B * H2 : chunk2;
        const float *w2s = w2 + s * H1 * H2;
        if (B == 1) { /* acting: one row reads the hidden weights in place */
            pf_layer1(1, B, I, H1, x + s * B * I, w1 + s * I * H1, b1 + s * H1, h1s);
            pf_hidden(1, B, H1, H2, h1s, w2s, b2 + s * H2, h2s, work);
            pf_output(1, B, H2, N, h2s, w3t + s * N * H2, b3 + s * N, squash, out + s * B * N);
            continue;
        }
        /* the rows in chunks, each through all three layers while its activations are in
         * cache; the hidden weights packed once per slot (the same sums, in the same order) */
        pack_panels(H2, H1, w2s, H2, 1, work);
        for (int r0 = 0; r0 < B; r0 += CHUNK) {
            const int rows = B - r0 < CHUNK ? B - r0 : CHUNK;
            float *h1r = keep ? h1s + (int64_t)r0 * H1 : chunk1;
            float *h2r = keep ? h2s + (int64_t)r0 * H2 : chunk2;
            pf_layer1(1, rows, I, H1, x + (s * B + r0) * I, w1 + s * I * H1, b1 + s * H1, h1r);
            gemm_packed(rows, H2, H1, h1r, H1, 1, work, w2s, H2, 1, b2 + s * H2, RELU, 0, h2r,
                        work + (int64_t)H1 * (H2 - H2 % NR));
            pf_output(1, rows, H2, N, h2r, w3t + s * N * H2, b3 + s * N, squash,
                      out + (s * B + r0) * N);
        }
    }
}

/* the gradients from g, the loss's gradient to the output before any tanh: to the
 * parameters where gw1 is not NULL (gw1, gb1, gw2, gb2, gw3t, gb3), to the input where gx
 * is not NULL; work: max(B, H2) * (max(H1, H2) + 8) + B * (H1 + H2) floats */
void pf_backward(int S, int B, int I, int H1, int H2, int N, const float *x, const float *w1,
                 const float *w2, const float *w3t, const float *h1, const float *h2,
                 const float *g, float *gw1, float *gb1, float *gw2, float *gb2, float *gw3t,
                 float *gb3, float *gx, float *work) {
    const int64_t k = B > H2 ? B : H2, n = H1 > H2 ? H1 : H2;
    float *gz2 = work + k * (n + 8), *gz1 = gz2 + (int64_t)B * H2;
    for (int64_t s = 0; s < S; ++s) {
        const float *h1s = h1 + s * B * H1, *h2s = h2 + s * B * H2, *xs = x + s * B * I;
        const float *w1s = w1 + s * I * H1, *w2s = w2 + s * H1 * H2;
        pf_output_back(1, B, H2, N, h2s, w3t + s * N * H2, g + s * B * N, gz2,
                       gw1 ? gw3t + s * N * H2 : 0, gw1 ? gb3 + s * N : 0);
        pf_hidden_back_input(1, B, H1, H2, gz2, w2s, h1s, gz1, work);
        if (gx) pf_layer1_back_input(1, B, I, H1, gz1, w1s, gx + s * B * I);
        if (!gw1) continue;
        pf_weight_grad(1, B, I, H1, xs, gz1, gw1 + s * I * H1, work);
        pf_colsum(1, B, H1, gz1, gb1 + s * H1);
        pf_weight_grad(1, B, H1, H2, h1s, gz2, gw2 + s * H1 * H2, work);
        pf_colsum(1, B, H2, gz2, gb2 + s * H2);
    }
}

/* ---- the update's elementwise parts -------------------------------------------------- */
static double log_d(double x) { /* log x for x > 0 (normal), within a few ulp */
    int e;
    double m = frexp(x, &e); /* x = m 2^e, m in [0.5, 1) */
    if (m < 0.70710678118654752440) {
        m *= 2.0;
        e -= 1;
    }
    const double s = (m - 1.0) / (m + 1.0), s2 = s * s; /* |s| <= 0.1716 */
    double term = s, sum = s;
    for (int k = 3; k <= 27; k += 2) {
        term *= s2;
        sum += term / k;
    }
    return e * 0.6931471805599453094 + 2.0 * sum;
}

static double cos_turn(uint32_t u) { /* cos(2 pi u / 2^24) for u < 2^24 */
    const uint32_t quarter = u >> 22, rest = u & 0x3fffffu; /* angle = quarter pi/2 + f */
    const double f = rest * (1.5707963267948966192 / 4194304.0);
    double c = 1.0, s = f, tc = 1.0, ts = f; /* Taylor series of cos f and sin f */
    const double f2 = f * f;
    for (int k = 1; k <= 11; ++k) {
        tc = -tc * f2 / ((2 * k - 1) * (2 * k));
        ts = -ts * f2 / ((2 * k) * (2 * k + 1));
        c += tc;
        s += ts;
    }
    switch (quarter) {
        case 0: return c;
        case 1: return -s;
        case 2: return -c;
        default: return s;
    }
}

/* z = sqrt(-2 log u1) cos(2 pi u2) (Box-Muller), u1 = (bits[0] + 0.5) / 2^24 and u2 =
 * bits[1] / 2^24 from 24 random bits each */
static double normal_1(const int32_t *bits) {
    const double u1 = ((double)bits[0] + 0.5) / 16777216.0;
    return sqrt(-2.0 * log_d(u1)) * cos_turn((uint32_t)bits[1]);
}

/* normal_1 of eight pairs at once, by the same double operations lane by lane (each one
 * IEEE-rounded, so the same bits; frexp from the bits of u1, which is normal) */
static void normal_8(const int32_t *bits, double out[8]) {
    const double sqrt_half = 0.70710678118654752440, quarter_turn = 1.5707963267948966192;
    vd8 u1, f;
    vl8 quarter;
    for (int j = 0; j < 8; ++j) {
        u1[j] = ((double)bits[2 * j] + 0.5) / 16777216.0;
        const uint32_t u = (uint32_t)bits[2 * j + 1];
        quarter[j] = u >> 22;
        f[j] = (u & 0x3fffffu) * (quarter_turn / 4194304.0);
    }
    /* log u1: u1 = m 2^e, m in [0.5, 1) */
    const vl8 ub = (vl8)u1; /* vector casts reinterpret the bits */
    vl8 e = ((ub >> 52) & 0x7ff) - 1022;
    vd8 m = (vd8)((ub & 0xfffffffffffffLL) | (0x3feLL << 52));
    const vl8 low = (vl8)(m < sqrt_half);
    m = (vd8)(((vl8)(m * 2.0) & low) | ((vl8)m & ~low));
    e += low; /* low is -1 where m was doubled */
    const vd8 sr = (m - 1.0) / (m + 1.0), s2 = sr * sr;
    vd8 term = sr, sum = sr;
    for (int k = 3; k <= 27; k += 2) {
        term *= s2;
        sum += term / (double)k;
    }
    vd8 ed;
    for (int j = 0; j < 8; ++j) ed[j] = (double)e[j];
    const vd8 logu = ed * 0.6931471805599453094 + 2.0 * sum;
    /* cos and sin of f, then the quarter turn */
    vd8 c = (vd8){0} + 1.0, sn = f, tc = c, ts = f;
    const vd8 f2 = f * f;
    for (int k = 1; k <= 11; ++k) {
        tc = -tc * f2 / (double)((2 * k - 1) * (2 * k));
        ts = -ts * f2 / (double)((2 * k) * (2 * k + 1));
        c += tc;
        sn += ts;
    }
    const vd8 r = -2.0 * logu;
    for (int j = 0; j < 8; ++j) {
        const double turn = quarter[j] == 0 ? c[j] : quarter[j] == 1 ? -sn[j]
                          : quarter[j] == 2 ? -c[j] : sn[j];
        out[j] = sqrt(r[j]) * turn;
    }
}

/* noise[k] = clamp(std * z_k, -clip, clip), z_k = normal_1(bits + 2k) */
void pf_normal_noise(int64_t n, const int32_t *bits, float std, float clip, float *noise) {
    int64_t k = 0;
    for (; k + 8 <= n; k += 8) {
        double z[8];
        normal_8(bits + 2 * k, z);
        for (int j = 0; j < 8; ++j) {
            const float v = (float)z[j] * std;
            noise[k + j] = v < -clip ? -clip : v > clip ? clip : v;
        }
    }
    for (; k < n; ++k) {
        const float v = (float)normal_1(bits + 2 * k) * std;
        noise[k] = v < -clip ? -clip : v > clip ? clip : v;
    }
}

/* standard normal draws (for parameter noise): z as above, float */
void pf_normal(int64_t n, const int32_t *bits, float *z) {
    int64_t k = 0;
    for (; k + 8 <= n; k += 8) {
        double d[8];
        normal_8(bits + 2 * k, d);
        for (int j = 0; j < 8; ++j) z[k + j] = (float)d[j];
    }
    for (; k < n; ++k) z[k] = (float)normal_1(bits + 2 * k);
}

/* y = r + discount * go_on * min(q1, q2), go_on = 1 - terminated unless bootstrap_all;
 * q_t (S, 2, B, 1) */
void pf_td_target(int S, int B, const float *r, const float *term, const float *q_t,
                  float discount, int bootstrap_all, float *y) {
    for (int s = 0; s < S; ++s)
        for (int b = 0; b < B; ++b) {
            const int64_t k = (int64_t)s * B + b;
            const float q1 = q_t[(int64_t)s * 2 * B + b], q2 = q_t[((int64_t)s * 2 + 1) * B + b];
            const float go_on = bootstrap_all ? 1.0f : 1.0f - term[k];
            y[k] = r[k] + discount * go_on * (q1 < q2 ? q1 : q2);
        }
}

/* Adam on the rows of the listed slots of one stacked parameter (row_len numbers a
 * slot), each slot with its own bias corrections (step_size = lr / (1 - beta1^t),
 * bc2_sqrt = sqrt(1 - beta2^t)); then target += tau (p - target) for the slots whose
 * lerp flag is set. Every operation rounded on its own. */
void pf_adam(int n, const int *restrict slots, const float *restrict step_size,
             const float *restrict bc2_sqrt, const int *restrict lerp, int64_t row_len,
             float *restrict p, const float *restrict g, float *restrict m, float *restrict v,
             float beta1, float beta2, float eps, float *restrict target, float tau) {
    for (int r = 0; r < n; ++r) {
        const int64_t off = (int64_t)slots[r] * row_len;
        const float a = step_size[r], c = bc2_sqrt[r];
        float *pr = p + off, *mr = m + off, *vr = v + off;
        const float *gr = g + off;
        float *restrict tr = target && lerp[r] ? target + off : 0; /* moved in the same pass */
        for (int64_t k = 0; k < row_len; ++k) {
            mr[k] = mr[k] * beta1 + (1.0f - beta1) * gr[k];
            vr[k] = vr[k] * beta2 + (1.0f - beta2) * gr[k] * gr[k];
            pr[k] -= a * mr[k] / (sqrtf(vr[k]) / c + eps);
            if (tr) tr[k] += tau * (pr[k] - tr[k]);
        }
    }
}

/* ---- a TD3 step, member by member ---------------------------------------------------
 * Each member's forward passes and their backward run one after the other while its
 * activations are in cache (scratch reused by every member), instead of every member's
 * forward, then every member's backward. Networks: six pointers each (w1, b1, w2, b2,
 * w3t, b3), stacked (S, heads, ...) as pf_forward reads them; the critic's two heads. The
 * same kernels, the same sums: the bits of the stacked calls. */
typedef struct {
    const float *w1, *b1, *w2, *b2, *w3t, *b3;
} net_t;

typedef struct { /* one stacked network's sizes */
    int I, H1, H2, N;
} dims_t;

static net_t head_of(const net_t *net, dims_t d, int64_t k) { /* slot-head k's rows */
    return (net_t){net->w1 + k * d.I * d.H1, net->b1 + k * d.H1, net->w2 + k * d.H1 * d.H2,
                   net->b2 + k * d.H2, net->w3t + k * d.N * d.H2, net->b3 + k * d.N};
}

static void forward_one(net_t w, dims_t d, int B, const float *x, int squash, float *h1,
                        float *h2, float *out, float *work) {
    pf_forward(1, B, d.I, d.H1, d.H2, d.N, x, w.w1, w.b1, w.w2, w.b2, w.w3t, w.b3, squash, h1,
               h2, out, work);
}

typedef struct { /* where one slot-head's gradients go (gw3t as the kernels lay it) */
    float *gw1, *gb1, *gw2, *gb2, *gw3t, *gb3;
} grads_t;

static void backward_one(net_t w, dims_t d, int B, const float *x, const float *h1,
                         const float *h2, const float *g, grads_t *gr, int64_t k, float *gx,
                         float *work) {
    float *p[6] = {0};
    if (gr)
        p[0] = gr->gw1 + k * d.I * d.H1, p[1] = gr->gb1 + k * d.H1,
        p[2] = gr->gw2 + k * d.H1 * d.H2, p[3] = gr->gb2 + k * d.H2,
        p[4] = gr->gw3t + k * d.N * d.H2, p[5] = gr->gb3 + k * d.N;
    pf_backward(1, B, d.I, d.H1, d.H2, d.N, x, w.w1, w.w2, w.w3t, h1, h2, g, p[0], p[1], p[2],
                p[3], p[4], p[5], gx, work);
}

/* rows [a_b, c_b]: the critic's input */
static void pairs(int B, int O, int A, const float *a, const float *c, float *out) {
    for (int b = 0; b < B; ++b) {
        memcpy(out + (int64_t)b * (O + A), a + (int64_t)b * O, sizeof(float) * O);
        memcpy(out + (int64_t)b * (O + A) + O, c + (int64_t)b * A, sizeof(float) * A);
    }
}

/* the three steps' scratch: the kernels' (pf_backward's or pf_forward's), then two
 * networks' activations, then the rows between the networks (inputs, outputs, gradients) */
static int64_t kernel_work(int B, int H1, int H2) {
    const int64_t k = B > H2 ? B : H2, n = H1 > H2 ? H1 : H2;
    const int64_t back = k * (n + 8) + (int64_t)B * (H1 + H2);
    const int64_t fwd = (int64_t)H1 * (H2 + 8) + (int64_t)CHUNK * (H1 + H2);
    return back > fwd ? back : fwd;
}

int64_t pf_step_work(int B, int O, int A, int H1, int H2) {
    const int64_t rows = (int64_t)B * (2 * (O + A) + 2 * A + 2); /* the actor step's */
    return kernel_work(B, H1, H2) + 2 * (int64_t)B * (H1 + H2) + rows;
}

static float *activations(float *work, int B, int H1, int H2) {
    return work + kernel_work(B, H1, H2);
}

static float *rows_of(float *work, int B, int H1, int H2) {
    return activations(work, B, H1, H2) + 2 * (int64_t)B * (H1 + H2);
}

#define NET(p) (net_t){(p)[0], (p)[1], (p)[2], (p)[3], (p)[4], (p)[5]}

/* y = r + discount * go_on * min(Q1', Q2')(s', clamp(pi'(s') + noise, -1, 1)) for the
 * listed slots (pf_td_target's sum); noise (S, B, A) drawn by the caller */
void pf_targets(int n, const int *slots, int B, int O, int A, int H1, int H2,
                const float *next_obs, const float *noise, const float *reward,
                const float *terminated, float discount, int bootstrap_all,
                const float *const *actor_t, const float *const *critic_t, float *y,
                float *work) {
    const net_t at = NET(actor_t), ct = NET(critic_t);
    const dims_t da = {O, H1, H2, A}, dc = {O + A, H1, H2, 1};
    float *act = rows_of(work, B, H1, H2), *sa = act + (int64_t)B * A;
    float *q = sa + (int64_t)B * (O + A);
    for (int r = 0; r < n; ++r) {
        const int64_t s = slots[r];
        forward_one(head_of(&at, da, s), da, B, next_obs + s * B * O, 1, 0, 0, act, work);
        for (int64_t k = 0; k < (int64_t)B * A; ++k) {
            const float v = act[k] + noise[s * B * A + k];
            act[k] = v < -1.0f ? -1.0f : v > 1.0f ? 1.0f : v;
        }
        pairs(B, O, A, next_obs + s * B * O, act, sa);
        for (int h = 0; h < 2; ++h)
            forward_one(head_of(&ct, dc, 2 * s + h), dc, B, sa, 0, 0, 0, q + h * B, work);
        pf_td_target(1, B, reward + s * B, terminated + s * B, q, discount, bootstrap_all,
                     y + s * B);
    }
}

/* the critic's gradients (both heads) of its mean squared error to y, for the listed
 * slots: g = (Q - y) * scale, scale = 2 / B */
void pf_critic_grads(int n, const int *slots, int B, int O, int A, int H1, int H2,
                     const float *obs, const float *act, const float *y, float scale,
                     const float *const *critic, float *const *grads, float *work) {
    const net_t c = NET(critic);
    const dims_t dc = {O + A, H1, H2, 1};
    grads_t gr = {grads[0], grads[1], grads[2], grads[3], grads[4], grads[5]};
    float *h1 = activations(work, B, H1, H2), *h2 = h1 + (int64_t)B * H1;
    float *sa = rows_of(work, B, H1, H2), *q = sa + (int64_t)B * (O + A), *g = q + B;
    for (int r = 0; r < n; ++r) {
        const int64_t s = slots[r];
        pairs(B, O, A, obs + s * B * O, act + s * B * A, sa);
        for (int h = 0; h < 2; ++h) {
            const net_t w = head_of(&c, dc, 2 * s + h);
            forward_one(w, dc, B, sa, 0, h1, h2, q, work);
            for (int b = 0; b < B; ++b) g[b] = (q[b] - y[s * B + b]) * scale;
            backward_one(w, dc, B, sa, h1, h2, g, &gr, 2 * s + h, 0, work);
        }
    }
}

/* the actor's gradients of -mean Q1(s, pi(s)) through the critic's first head, for the
 * listed slots: the gradient to Q1 is scale = -1 / B */
void pf_actor_grads(int n, const int *slots, int B, int O, int A, int H1, int H2,
                    const float *obs, float scale, const float *const *actor,
                    const float *const *critic, float *const *grads, float *work) {
    const net_t ac = NET(actor), c = NET(critic);
    const dims_t da = {O, H1, H2, A}, dc = {O + A, H1, H2, 1};
    grads_t gr = {grads[0], grads[1], grads[2], grads[3], grads[4], grads[5]};
    float *ah1 = activations(work, B, H1, H2), *ah2 = ah1 + (int64_t)B * H1;
    float *qh1 = ah2 + (int64_t)B * H2, *qh2 = qh1 + (int64_t)B * H1;
    float *sa = rows_of(work, B, H1, H2), *a = sa + (int64_t)B * (O + A);
    float *q = a + (int64_t)B * A, *g = q + B, *gx = g + B, *ga = gx + (int64_t)B * (O + A);
    for (int b = 0; b < B; ++b) g[b] = scale;
    for (int r = 0; r < n; ++r) {
        const int64_t s = slots[r];
        const net_t w = head_of(&ac, da, s), q1 = head_of(&c, dc, 2 * s);
        forward_one(w, da, B, obs + s * B * O, 1, ah1, ah2, a, work);
        pairs(B, O, A, obs + s * B * O, a, sa);
        forward_one(q1, dc, B, sa, 0, qh1, qh2, q, work);
        backward_one(q1, dc, B, sa, qh1, qh2, g, 0, 0, gx, work);
        for (int b = 0; b < B; ++b) /* the gradient to the action, then through tanh */
            memcpy(ga + (int64_t)b * A, gx + (int64_t)b * (O + A) + O, sizeof(float) * A);
        pf_tanh_back((int64_t)B * A, a, ga, ga);
        backward_one(w, da, B, obs + s * B * O, ah1, ah2, ga, &gr, s, 0, work);
    }
}
