/* RNDF values and derivatives on the CPU: float32, every layer of a block of rows in cache.
 *
 * Built and loaded by rndf/native.py (C11 with GCC/Clang vector extensions, no Python or torch headers; compiled
 * with the machine's C compiler for the machine's own vector units). The Python side
 * lays the weights out as described at struct rndf_net and checks every shape.
 *
 * Network (rndf/networks.py, RNDF): x = [q, p] (n = m + 3 values), enc = [x, sin x, cos x];
 * backbone: dense + GELU layers, its output concatenated with enc gives the feature f (K);
 * head l: a = gelu(f W1 + b1); r = gelu(a W2 + b2 + f); h_l = gelu(r Win + bin);
 * H_l = h_0 + ... + h_l (feature passing); then dense + GELU layers to one output, the
 * last without GELU.
 *
 * Every dense layer here computes a padded number of output columns (a multiple of 16,
 * the weights and biases of the padding are zero), so that the inner loop is whole
 * vector registers; GELU(0) = 0 keeps padded columns at zero. Rows go through the whole
 * network in blocks of BLOCK_ROWS, so that activations never leave the L1/L2 caches.
 *
 * Derivatives (rndf_jacobian): the forward pass keeps every GELU's derivative, then one
 * reverse pass per block gives dd_l/dq and dd_l/dp for all L links: each head's tail
 * takes its own output's cotangent; head j's residual block and first layer take the
 * cotangents of the outputs j..L-1 its feature feeds (feature passing); the backbone and
 * the encoding [x, sin x, cos x] take all L. Transposed copies of the weights (wt) make
 * every reverse product the same row-times-matrix kernel as the forward's.
 */
#include <math.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stddef.h>
#include <stdlib.h>
#include <stdint.h>
#include <string.h>
#ifdef __AVX512F__
#include <immintrin.h>
#endif

#define VW 16          /* floats per vector tile (one AVX-512 register, two AVX2) */
#define TILE_ROWS 8    /* rows that share one load of a weight row */
#define BLOCK_ROWS 64  /* rows that go through the whole network together (values) */
#define JAC_BLOCK_ROWS 32 /* the same with derivatives: about 80 saved arrays per block */
#define MAX_LAYERS 8
#define MAX_WIDTH 1024 /* widest activation */

#define RNDF_ABI_VERSION 4

struct rndf_dense {
    int n_in;           /* true input width */
    int n_out;          /* true output width */
    int n_pad;          /* n_out rounded up to a multiple of VW */
    int n_in_pad;       /* n_in rounded up to a multiple of VW */
    const float *w;     /* (n_in, n_pad) row-major; for heads: L such matrices back to back */
    const float *b;     /* (n_pad); for heads: (L, n_pad) */
    const float *wt;    /* W transposed, (n_out, n_in_pad); for heads: L back to back */
};

struct rndf_net {
    int n_joints;       /* m */
    int k;              /* feature size K; the backbone's last width is K - 3 (m + 3) */
    int n_links;        /* L */
    int n_backbone;
    struct rndf_dense backbone[MAX_LAYERS];
    struct rndf_dense res1, res2, fc_in;   /* per head: K -> K/2 -> K, K -> H */
    int n_tail;
    struct rndf_dense tail[MAX_LAYERS];    /* per head: H -> ... -> 1, last without GELU */
};

int rndf_abi_version(void) { return RNDF_ABI_VERSION; }

/* One vector of VW floats (GCC and Clang vector extensions: AVX-512 registers where the
   CPU has them, pairs of AVX2 registers or other SIMD otherwise). */
typedef float vf __attribute__((vector_size(VW * sizeof(float))));
typedef int32_t vi __attribute__((vector_size(VW * sizeof(int32_t))));
typedef float vf_unaligned __attribute__((vector_size(VW * sizeof(float)), aligned(4), may_alias));

/* a * b + c with one rounding where the CPU has FMA; explicit, so that every row of a tile
   rounds alike (left to -ffp-contract, the compiler fuses some rows' products and not
   others', and a row's value would depend on its neighbours in the batch) */
static inline vf fmadd(vf a, vf b, vf c) {
#if defined(__AVX512F__) && VW == 16
    return (vf)_mm512_fmadd_ps((__m512)a, (__m512)b, (__m512)c);
#else
    return a * b + c; /* compiled with -ffp-contract=off: never fused */
#endif
}

static inline vf fmadd_scalar(vf a, float b, vf c) { /* a * b + c, b broadcast */
#if defined(__AVX512F__) && VW == 16
    return (vf)_mm512_fmadd_ps((__m512)a, _mm512_set1_ps(b), (__m512)c);
#else
    return a * b + c;
#endif
}

static inline vf splat(float x) { return (vf){0} + x; } /* constants only: not in loops */
static inline vf load(const float *p) { return *(const vf_unaligned *)p; }
static inline void store(float *p, vf v) { *(vf_unaligned *)p = v; }

/* ---------------------------------------------------------------- GELU, exactly enough
 * gelu(x) = x Phi(x), as exact as torch's float32 GELU. With AVX-512 (the fast path):
 * gelu(x) = max(x, 0) + h(|x|) with h(s) = gelu(-s), and gelu'(x) = 1 + h'(x) for x > 0,
 * -h'(-x) otherwise; h and h' are tables of degree-4 polynomials over 32 intervals of
 * [0, 8) (gelu_table.h, made by scripts/gelu_table.py), one two-register permute per
 * coefficient: 17 operations a vector, 36 % less time than the rational erf below (GELU
 * was 27 % of the values pass). Elsewhere: erf as a rational function (values) and from
 * Abramowitz & Stegun 7.1.26 (absolute error below 1.5e-7) with a polynomial exp
 * (derivatives), branch-free on whole vectors.
 */
#if defined(__AVX512F__) && VW == 16
#define GELU_TABLES 1
#include "gelu_table.h"
#endif

#ifdef GELU_TABLES
/* interval i = floor(4 |x|) (at most 31: |x| >= 8 lands in the last, all-zero interval) and
   t = 4 |x| - i in [0, 1), both exact in float32; NaN stays NaN through t */
static inline __m512 gelu_interval(__m512 x, __m512i *index) {
    __m512 u = _mm512_min_ps(_mm512_set1_ps(31.99998f),
                             _mm512_mul_ps(_mm512_abs_ps(x), _mm512_set1_ps(GELU_TABLE_SCALE)));
    *index = _mm512_cvttps_epi32(u);
    return _mm512_sub_ps(u, _mm512_cvtepi32_ps(*index));
}

/* table[.][i](t) by Horner, each coefficient picked from its 32 entries by one permute */
static inline __m512 gelu_poly(const float table[5][32], __m512i i, __m512 t) {
#define COEFFICIENT(j) _mm512_permutex2var_ps(_mm512_load_ps(table[j]), i, _mm512_load_ps(table[j] + 16))
    __m512 p = COEFFICIENT(4);
    p = _mm512_fmadd_ps(p, t, COEFFICIENT(3));
    p = _mm512_fmadd_ps(p, t, COEFFICIENT(2));
    p = _mm512_fmadd_ps(p, t, COEFFICIENT(1));
    return _mm512_fmadd_ps(p, t, COEFFICIENT(0));
#undef COEFFICIENT
}

static inline vf gelu(vf x) { /* the values path: max(x, 0) + h(|x|) */
    __m512i i;
    __m512 t = gelu_interval((__m512)x, &i);
    /* max(0, x), not max(x, 0): _mm512_max_ps returns its second operand for NaN */
    return (vf)_mm512_add_ps(_mm512_max_ps(_mm512_setzero_ps(), (__m512)x), gelu_poly(gelu_h, i, t));
}

static inline vf gelu_d(vf x, vf *deriv) { /* gelu(x) as gelu(x) above, and gelu'(x) */
    __m512i i;
    __m512 t = gelu_interval((__m512)x, &i);
    __m512 slope = gelu_poly(gelu_h_prime, i, t);
    __mmask16 positive = _mm512_cmp_ps_mask((__m512)x, _mm512_setzero_ps(), _CMP_GT_OQ);
    *deriv = (vf)_mm512_mask_add_ps(_mm512_sub_ps(_mm512_setzero_ps(), slope), positive,
                                    slope, _mm512_set1_ps(1.0f));
    return (vf)_mm512_add_ps(_mm512_max_ps(_mm512_setzero_ps(), (__m512)x), gelu_poly(gelu_h, i, t));
}
#else /* generic vectors: erf by formulas */
static inline vf max_vf(vf x, vf y) {
    vi take_y = x < y; /* lanes: -1 where true, 0 where false */
    return (vf)(((vi)x & ~take_y) | ((vi)y & take_y));
}

static inline vf exp_neg(vf x) { /* exp(x) for x <= 0 */
    x = max_vf(x, splat(-87.0f));
    const vf round = splat(12582912.0f); /* 1.5 * 2^23: adding it rounds to an integer */
    vf kf = fmadd(x, splat(1.44269504088896341f), round) - round;
    vf r = fmadd(kf, splat(-0.693145751953125f), x);
    r = fmadd(kf, splat(-1.428606765330187e-06f), r);
    vf p = splat(1.9875691500e-4f);
    p = fmadd(p, r, splat(1.3981999507e-3f));
    p = fmadd(p, r, splat(8.3334519073e-3f));
    p = fmadd(p, r, splat(4.1665795894e-2f));
    p = fmadd(p, r, splat(1.6666665459e-1f));
    p = fmadd(p, r, splat(5.0000001201e-1f));
    p = fmadd(p * r, r, r) + 1.0f;
    vi bits = (__builtin_convertvector(kf, vi) + 127) << 23;
    return p * (vf)bits; /* 2^k */
}

static inline vf reciprocal(vf x) { return 1.0f / x; }

/* gelu(x) (A&S erf), and gelu'(x) = Phi(x) + x phi(x) into *deriv: the exp(-x^2 / 2) of
   erf's approximation is phi's too */
static inline vf gelu_d(vf x, vf *deriv) {
    const vi sign_bit = (vi){0} + (int32_t)0x80000000;
    vi xi = (vi)x;
    vf z = (vf)(xi & ~sign_bit) * 0.70710678118654752f; /* |x| / sqrt 2 */
    vf t = reciprocal(fmadd(z, splat(0.3275911f), splat(1.0f)));
    vf poly = fmadd(t, splat(1.061405429f), splat(-1.453152027f));
    poly = fmadd(poly, t, splat(1.421413741f));
    poly = fmadd(poly, t, splat(-0.284496736f));
    poly = fmadd(poly, t, splat(0.254829592f));
    poly = poly * t;
    vf e = exp_neg(-z * z);
    vf erf_abs = fmadd(-poly, e, splat(1.0f));
    vf erf_x = (vf)((vi)erf_abs | (xi & sign_bit)); /* erf is odd */
    *deriv = fmadd(x * e, splat(0.39894228040143268f), fmadd(erf_x, splat(0.5f), splat(0.5f)));
    return fmadd(x, erf_x, x) * 0.5f; /* x/2 (1 + erf) */
}

static inline vf min_vf(vf x, vf y) { return -max_vf(-x, -y); }

/* erf(z) = z P(z^2) / Q(z^2) for |z| <= 3.925 (a rational fit: absolute error 2e-8 before
   float32 rounding, 4e-7 after), +-1 beyond (1 - erf(3.925) = 2.8e-8). About 20 vector
   operations against A&S's 30: the values path uses it, the derivatives' the A&S form,
   whose exp(-z^2) is also phi's. The two agree within 1e-6 per GELU. */
static inline vf erf_rational(vf z) {
    z = max_vf(min_vf(z, splat(3.925f)), splat(-3.925f));
    vf t = z * z;
    vf p = fmadd(t, splat(2.028983933e-06f), splat(2.876662543e-04f));
    p = fmadd(p, t, splat(3.885067842e-03f));
    p = fmadd(p, t, splat(5.311120705e-02f));
    p = fmadd(p, t, splat(1.931794520e-01f));
    p = fmadd(p, t, splat(1.128379014e+00f));
    vf q = fmadd(t, splat(3.802101492e-05f), splat(1.191828536e-03f));
    q = fmadd(q, t, splat(1.520585760e-02f));
    q = fmadd(q, t, splat(1.152525442e-01f));
    q = fmadd(q, t, splat(5.045324121e-01f));
    q = fmadd(q, t, splat(1.0f));
    return z * p * reciprocal(q);
}

static inline vf gelu(vf x) { /* the values path */
    vf erf_x = erf_rational(x * 0.70710678118654752f);
    return fmadd(x, erf_x, x) * 0.5f; /* x/2 (1 + erf) */
}
#endif

/* ---------------------------------------------------------------- the encoding's sin, cos
 * With AVX-512: both at once on a vector, x = k pi/2 + r (k nearest; pi/2 in three float
 * parts, each product exact by FMA), Cephes' float polynomials for sin r and cos r on
 * [-pi/4, pi/4] (about 1 ulp), swapped and signed by k mod 4. Lanes with |x| > 8192 (where
 * the reduction would lose bits), infinite or NaN take libm's sinf and cosf, as do
 * CPUs without AVX-512.
 */
#ifdef GELU_TABLES
static void sincos_vector(const float *x, float *s_out, float *c_out) { /* VW values each */
    __m512 v = _mm512_loadu_ps(x);
    __m512 kf = _mm512_roundscale_ps(_mm512_mul_ps(v, _mm512_set1_ps(0.636619746685028076f)),
                                     _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    __m512 r = _mm512_fnmadd_ps(kf, _mm512_set1_ps(1.57079637050628662f), v);
    r = _mm512_fnmadd_ps(kf, _mm512_set1_ps(-4.37113882867379300e-08f), r);
    r = _mm512_fnmadd_ps(kf, _mm512_set1_ps(-1.71512451000588190e-15f), r);
    __m512 z = _mm512_mul_ps(r, r);
    __m512 sp = _mm512_fmadd_ps(z, _mm512_set1_ps(-1.9515295891e-4f), _mm512_set1_ps(8.3321608736e-3f));
    sp = _mm512_fmadd_ps(sp, z, _mm512_set1_ps(-1.6666654611e-1f));
    __m512 sin_r = _mm512_fmadd_ps(_mm512_mul_ps(sp, z), r, r);
    __m512 cp = _mm512_fmadd_ps(z, _mm512_set1_ps(2.443315711809948e-5f), _mm512_set1_ps(-1.388731625493765e-3f));
    cp = _mm512_fmadd_ps(cp, z, _mm512_set1_ps(4.166664568298827e-2f));
    __m512 cos_r = _mm512_fmadd_ps(_mm512_mul_ps(cp, z), z, _mm512_fnmadd_ps(z, _mm512_set1_ps(0.5f), _mm512_set1_ps(1.0f)));
    __m512i k = _mm512_cvtps_epi32(kf);
    __mmask16 odd = _mm512_test_epi32_mask(k, _mm512_set1_epi32(1)); /* sin <-> cos */
    __m512 sin_x = _mm512_mask_blend_ps(odd, sin_r, cos_r), cos_x = _mm512_mask_blend_ps(odd, cos_r, sin_r);
    /* sin x negated for k mod 4 in {2, 3}, cos x for {1, 2} */
    __m512i sin_sign = _mm512_slli_epi32(_mm512_and_si512(k, _mm512_set1_epi32(2)), 30);
    __m512i cos_sign = _mm512_slli_epi32(_mm512_and_si512(_mm512_add_epi32(k, _mm512_set1_epi32(1)),
                                                          _mm512_set1_epi32(2)), 30);
    sin_x = _mm512_castsi512_ps(_mm512_xor_si512(_mm512_castps_si512(sin_x), sin_sign));
    cos_x = _mm512_castsi512_ps(_mm512_xor_si512(_mm512_castps_si512(cos_x), cos_sign));
    _mm512_storeu_ps(s_out, sin_x);
    _mm512_storeu_ps(c_out, cos_x);
    /* not |x| <= 8192: large, infinite or NaN */
    __mmask16 other = _mm512_cmp_ps_mask(_mm512_abs_ps(v), _mm512_set1_ps(8192.0f), _CMP_NLE_UQ);
    for (int j = 0; other; j++, other >>= 1)
        if (other & 1) {
            s_out[j] = sinf(x[j]);
            c_out[j] = cosf(x[j]);
        }
}
#endif

/* enc[r] = [x, sin x, cos x] (3 n values at row stride ld) for x = [q[r], p[r]], r < rows */
static void encode(const float *q, const float *p, int m, int rows, float *enc, int ld) {
    const int n = m + 3;
    for (int r = 0; r < rows; r++) {
        float *e = enc + (size_t)r * ld;
        for (int j = 0; j < m; j++) e[j] = q[(size_t)r * m + j];
        for (int j = 0; j < 3; j++) e[m + j] = p[(size_t)r * 3 + j];
    }
#ifdef GELU_TABLES
    /* the rows' x values side by side, VW at a time (the last vector zero-padded); (r, j):
       the row and column of the next value to take in, (r_out, j_out) to write out */
    float x[VW], s[VW], c[VW];
    int r = 0, j = 0, r_out = 0, j_out = 0;
    while (r < rows) {
        int have = 0;
        for (; have < VW && r < rows; have++) {
            x[have] = enc[(size_t)r * ld + j];
            if (++j == n) j = 0, r++;
        }
        for (int i = have; i < VW; i++) x[i] = 0.0f;
        sincos_vector(x, s, c);
        for (int i = 0; i < have; i++) {
            float *e = enc + (size_t)r_out * ld;
            e[n + j_out] = s[i];
            e[2 * n + j_out] = c[i];
            if (++j_out == n) j_out = 0, r_out++;
        }
    }
#else
    for (int r = 0; r < rows; r++) {
        float *e = enc + (size_t)r * ld;
        for (int j = 0; j < n; j++) {
            e[n + j] = sinf(e[j]);
            e[2 * n + j] = cosf(e[j]);
        }
    }
#endif
}

static int pad(int n) { return (n + VW - 1) / VW * VW; }

static const float zeros[MAX_WIDTH]; /* the bias of the reverse products */

/* ---------------------------------------------------------------- dense layers
 * y[r, :n_pad] = in[r, :n_in] W + b (+ add[r, :n_pad]) for r < rows, then the epilogue:
 *   EP_LINEAR  out = y
 *   EP_GELU    out = gelu(y)
 *   EP_SAVE    out = gelu(y), dg = gelu'(y)      (forward, keeping derivatives)
 *   EP_MUL     out = y * dg                      (reverse: the cotangent at a GELU's input)
 * in, add, out, dg: row strides ld (floats). A tile is TILE_ROWS rows x two vectors of
 * columns (16 accumulators), or one vector where n_pad is odd in vectors.
 */
enum { EP_LINEAR, EP_GELU, EP_SAVE, EP_MUL };

#define DENSE_TILE(NV, TR)                                                                    \
    do {                                                                                      \
        vf acc[TILE_ROWS][NV];                                                                \
        _Pragma("GCC unroll 8") for (int r = 0; r < TILE_ROWS; r++)                           \
            _Pragma("GCC unroll 2") for (int v = 0; v < NV; v++) acc[r][v] = (vf){0};         \
        for (int i = 0; i < n_in; i++) {                                                      \
            const float *wr = w + (size_t)i * n_pad + c0;                                     \
            vf wv[NV];                                                                        \
            _Pragma("GCC unroll 2") for (int v = 0; v < NV; v++) wv[v] = load(wr + v * VW);   \
            _Pragma("GCC unroll 8") for (int r = 0; r < TILE_ROWS; r++) {                     \
                float a = in[(size_t)(r0 + (r < (TR) ? r : 0)) * ld + i];                     \
                _Pragma("GCC unroll 2") for (int v = 0; v < NV; v++)                          \
                    acc[r][v] = fmadd_scalar(wv[v], a, acc[r][v]);                            \
            }                                                                                 \
        }                                                                                     \
        _Pragma("GCC unroll 8") for (int r = 0; r < TILE_ROWS; r++) {                         \
            if (r >= (TR)) break;                                                             \
            size_t at = (size_t)(r0 + r) * ld + c0;                                           \
            _Pragma("GCC unroll 2") for (int v = 0; v < NV; v++) {                            \
                vf y = acc[r][v] + load(b + c0 + v * VW);                                     \
                if (add) y += load(add + at + v * VW);                                        \
                if (ep == EP_GELU) y = gelu(y);                                               \
                else if (ep == EP_SAVE) {                                                     \
                    vf d;                                                                     \
                    y = gelu_d(y, &d);                                                        \
                    store(dg + at + v * VW, d);                                               \
                } else if (ep == EP_MUL) y *= load(dg + at + v * VW);                         \
                store(out + at + v * VW, y);                                                  \
            }                                                                                 \
        }                                                                                     \
    } while (0)

static void dense(const float *in, int rows, int ld, const float *w, const float *b, int n_in,
                  int n_pad, const float *add, float *out, int ep, float *dg) {
    for (int r0 = 0; r0 < rows; r0 += TILE_ROWS) {
        int tr = rows - r0 < TILE_ROWS ? rows - r0 : TILE_ROWS;
        int c0 = 0;
        if (tr == TILE_ROWS) { /* every tile but a block's last: no row tests in the loops */
            for (; c0 + 2 * VW <= n_pad; c0 += 2 * VW) DENSE_TILE(2, TILE_ROWS);
            for (; c0 < n_pad; c0 += VW) DENSE_TILE(1, TILE_ROWS);
        } else {
            for (; c0 + 2 * VW <= n_pad; c0 += 2 * VW) DENSE_TILE(2, tr);
            for (; c0 < n_pad; c0 += VW) DENSE_TILE(1, tr);
        }
    }
}

/* forward: one layer (head l's copy for head layers; l = 0 for the backbone) */
static void layer_fwd(const struct rndf_dense *d, int l, const float *in, int rows, int ld,
                      const float *add, float *out, int ep, float *dg) {
    dense(in, rows, ld, d->w + (size_t)l * d->n_in * d->n_pad, d->b + (size_t)l * d->n_pad,
          d->n_in, d->n_pad, add, out, ep, dg);
}

/* reverse: the cotangent at the layer's input from the one at its output (g_out, n_out
   columns read): in_grad = g_out W^T, then EP_MUL by dg (the previous GELU's derivative)
   or EP_LINEAR; add: accumulate onto it */
static void layer_rev(const struct rndf_dense *d, int l, const float *g_out, int rows, int ld,
                      const float *add, float *in_grad, int ep, float *dg) {
    dense(g_out, rows, ld, d->wt + (size_t)l * d->n_out * d->n_in_pad, zeros, d->n_out,
          d->n_in_pad, add, in_grad, ep, dg);
}

/* out[r, :n] = a[r, :n] * b[r, :n] (n a multiple of VW); a_row: b's row 0 for every row */
static void mul_rows(const float *a, int a_row, const float *b, int rows, int ld, int n, float *out) {
    for (int r = 0; r < rows; r++)
        for (int c = 0; c < n; c += VW) {
            size_t at = (size_t)r * ld + c;
            store(out + at, load(a + (a_row ? (size_t)c : at)) * load(b + at));
        }
}

static void add_rows(float *acc, const float *x, int rows, int ld, int n) { /* acc += x */
    for (int r = 0; r < rows; r++)
        for (int c = 0; c < n; c += VW) {
            size_t at = (size_t)r * ld + c;
            store(acc + at, load(acc + at) + load(x + at));
        }
}

/* Row stride of the activation buffers: the widest padded activation plus one vector, so
   that successive rows do not fall on the same cache sets (a power-of-two stride would). */
static int row_stride(const struct rndf_net *net) {
    int widest = pad(net->k);
    const struct rndf_dense *heads[3] = {&net->res1, &net->res2, &net->fc_in};
    for (int i = 0; i < 3; i++) widest = widest > heads[i]->n_pad ? widest : heads[i]->n_pad;
    for (int i = 0; i < net->n_backbone; i++)
        widest = widest > net->backbone[i].n_pad ? widest : net->backbone[i].n_pad;
    for (int i = 0; i < net->n_tail; i++)
        widest = widest > net->tail[i].n_pad ? widest : net->tail[i].n_pad;
    return widest + VW;
}

/* ---------------------------------------------------------------- buffers of a block
 * The work area holds buffers of block x ld floats, by index: */
enum { B_FEAT, B_TMP_A, B_TMP_B, B_HSUM, B_RES_A, B_RES_R, B_HEAD, B_TAIL_A, B_TAIL_B,
       B_REV_A, B_REV_B, B_REV_C, B_SAVED };
/* then, only with derivatives: the backbone's GELU derivatives (n_backbone), each head's
   (2 + n_tail: res1, res2, fc_in, the tail's GELU layers), dd_l/dH_l (L), dd_l/df (L) */
struct layout {
    size_t size; /* floats per buffer */
    int bb_dg, head_dg, per_head, g_h, g_f, count;
};

static struct layout make_layout(const struct rndf_net *net, int block, int ld, int derivatives) {
    struct layout o;
    o.size = (size_t)block * ld;
    o.bb_dg = B_SAVED;
    o.head_dg = o.bb_dg + net->n_backbone;
    o.per_head = 2 + net->n_tail;
    o.g_h = o.head_dg + net->n_links * o.per_head;
    o.g_f = o.g_h + net->n_links;
    o.count = derivatives ? o.g_f + net->n_links : B_SAVED;
    return o;
}

#define BUF(i) (work + (size_t)(i) * lay->size)

/* One block of rows through the whole network: d (rows, L); with derivatives (save),
   every GELU's derivative is kept in the saved buffers. */
static void forward_block(const struct rndf_net *net, const float *q, const float *p, int rows,
                          float *d_out, float *work, int ld, const struct layout *lay, int save) {
    const int m = net->n_joints, n = m + 3, k = net->k, n_links = net->n_links;
    const int n_enc = 3 * n, k_bb = k - n_enc;
    float *feat = BUF(B_FEAT);

    /* f = [backbone(enc), enc]; the encoding goes in at column k_bb and is read there */
    float *enc = feat + k_bb;
    encode(q, p, m, rows, enc, ld);
    const float *src = enc;
    for (int i = 0; i < net->n_backbone; i++) {
        float *dst = BUF(i % 2 ? B_TMP_B : B_TMP_A);
        layer_fwd(&net->backbone[i], 0, src, rows, ld, NULL, dst, save ? EP_SAVE : EP_GELU,
                  save ? BUF(lay->bb_dg + i) : NULL);
        src = dst;
    }
    for (int r = 0; r < rows; r++) memcpy(feat + (size_t)r * ld, src + (size_t)r * ld, k_bb * sizeof(float));

    const int h = net->fc_in.n_pad;
    for (int l = 0; l < n_links; l++) {
        int saved = lay->head_dg + l * lay->per_head;
        int ep = save ? EP_SAVE : EP_GELU;
        layer_fwd(&net->res1, l, feat, rows, ld, NULL, BUF(B_RES_A), ep, save ? BUF(saved) : NULL);
        layer_fwd(&net->res2, l, BUF(B_RES_A), rows, ld, feat, BUF(B_RES_R), ep, save ? BUF(saved + 1) : NULL);
        float *h_l = BUF(l == 0 ? B_HSUM : B_HEAD);
        layer_fwd(&net->fc_in, l, BUF(B_RES_R), rows, ld, NULL, h_l, ep, save ? BUF(saved + 2) : NULL);
        if (l > 0) add_rows(BUF(B_HSUM), h_l, rows, ld, h);
        src = BUF(B_HSUM);
        for (int t = 0; t < net->n_tail; t++) {
            int last = t == net->n_tail - 1;
            float *dst = BUF(t % 2 ? B_TAIL_B : B_TAIL_A);
            layer_fwd(&net->tail[t], l, src, rows, ld, NULL, dst, last ? EP_LINEAR : ep,
                      save && !last ? BUF(saved + 3 + t) : NULL);
            src = dst;
        }
        for (int r = 0; r < rows; r++) d_out[(size_t)r * n_links + l] = src[(size_t)r * ld];
    }
}

/* The reverse pass of a block after forward_block(save = 1): dq (rows, L, m) and dp
   (rows, L, 3), either may be NULL. */
static void reverse_block(const struct rndf_net *net, int rows, float *dq, float *dp, float *work,
                          int ld, const struct layout *lay) {
    const int m = net->n_joints, n = m + 3, k = net->k, n_links = net->n_links;
    const int n_enc = 3 * n, k_bb = k - n_enc, nt = net->n_tail, nb = net->n_backbone;
    float *rev[2] = {BUF(B_REV_A), BUF(B_REV_B)};

    /* each head's tail: dd_l / dH_l (H_l the summed feature) */
    for (int l = 0; l < n_links; l++) {
        int saved = lay->head_dg + l * lay->per_head;
        const struct rndf_dense *last = &net->tail[nt - 1];
        const float *w_last = last->wt + (size_t)l * last->n_out * last->n_in_pad; /* (1, n_in_pad) */
        float *g_h = BUF(lay->g_h + l);
        if (nt == 1) {
            for (int r = 0; r < rows; r++) memcpy(g_h + (size_t)r * ld, w_last, last->n_in_pad * sizeof(float));
            continue;
        }
        /* the cotangent at the input of the last GELU */
        mul_rows(w_last, 1, BUF(saved + 3 + nt - 2), rows, ld, last->n_in_pad, rev[0]);
        int cur = 0;
        for (int t = nt - 2; t >= 1; t--, cur ^= 1)
            layer_rev(&net->tail[t], l, rev[cur], rows, ld, NULL, rev[cur ^ 1], EP_MUL, BUF(saved + 3 + t - 1));
        layer_rev(&net->tail[0], l, rev[cur], rows, ld, NULL, g_h, EP_LINEAR, NULL);
    }

    /* heads' residual blocks and first layers: head j takes outputs j..L-1 to dd_l / df */
    const int kp = pad(k);
    for (int l = 0; l < n_links; l++) memset(BUF(lay->g_f + l), 0, lay->size * sizeof(float));
    for (int j = 0; j < n_links; j++) {
        int saved = lay->head_dg + j * lay->per_head;
        for (int l = j; l < n_links; l++) {
            float *g_f = BUF(lay->g_f + l);
            mul_rows(BUF(lay->g_h + l), 0, BUF(saved + 2), rows, ld, net->fc_in.n_pad, rev[0]);
            layer_rev(&net->fc_in, j, rev[0], rows, ld, NULL, rev[1], EP_MUL, BUF(saved + 1)); /* at z2 */
            add_rows(g_f, rev[1], rows, ld, kp); /* the residual's identity path */
            layer_rev(&net->res2, j, rev[1], rows, ld, NULL, BUF(B_REV_C), EP_MUL, BUF(saved)); /* at z1 */
            layer_rev(&net->res1, j, BUF(B_REV_C), rows, ld, g_f, g_f, EP_LINEAR, NULL);
        }
    }

    /* the backbone, then the encoding: dd_l/dx = g[x] + g[sin x] cos x - g[cos x] sin x */
    const float *feat = BUF(B_FEAT);
    for (int l = 0; l < n_links; l++) {
        const float *g_f = BUF(lay->g_f + l);
        /* columns k_bb.. of this product are not read: the next layer takes n_out = k_bb */
        mul_rows(g_f, 0, BUF(lay->bb_dg + nb - 1), rows, ld, net->backbone[nb - 1].n_pad, rev[0]);
        int cur = 0;
        for (int i = nb - 1; i >= 1; i--, cur ^= 1)
            layer_rev(&net->backbone[i], 0, rev[cur], rows, ld, NULL, rev[cur ^ 1], EP_MUL, BUF(lay->bb_dg + i - 1));
        float *g_enc = BUF(B_REV_C);
        layer_rev(&net->backbone[0], 0, rev[cur], rows, ld, NULL, g_enc, EP_LINEAR, NULL);
        for (int r = 0; r < rows; r++) {
            const float *ge = g_enc + (size_t)r * ld, *skip = g_f + (size_t)r * ld + k_bb;
            const float *e = feat + (size_t)r * ld + k_bb; /* [x, sin x, cos x] */
            for (int j = 0; j < n; j++) {
                float dx = (ge[j] + skip[j]) + (ge[n + j] + skip[n + j]) * e[2 * n + j]
                           - (ge[2 * n + j] + skip[2 * n + j]) * e[n + j];
                if (j < m) {
                    if (dq) dq[((size_t)r * n_links + l) * m + j] = dx;
                } else if (dp) {
                    dp[((size_t)r * n_links + l) * 3 + (j - m)] = dx;
                }
            }
        }
    }
}

static int check(const struct rndf_net *net) {
    if (net->n_backbone < 1 || net->n_backbone > MAX_LAYERS || net->n_tail < 1 || net->n_tail > MAX_LAYERS)
        return -1;
    if (row_stride(net) > MAX_WIDTH + VW) return -1;
    return 0;
}

/* over n floats (n a multiple of VW), for the tests: y = gelu(x) as the values path computes
   it; y_d and dy: gelu(x) and gelu'(x) as the derivatives' path does */
void rndf_gelu(const float *x, float *y, float *y_d, float *dy, long n) {
    for (long i = 0; i + VW <= n; i += VW) {
        vf d;
        store(y + i, gelu(load(x + i)));
        store(y_d + i, gelu_d(load(x + i), &d));
        store(dy + i, d);
    }
}

/* for the tests: enc (rows, 3 (m + 3)) = [x, sin x, cos x] for x = [q, p], q (rows, m),
   p (rows, 3), as the forward pass encodes a block's rows */
void rndf_encode(const float *q, const float *p, int m, int rows, float *enc) {
    encode(q, p, m, rows, enc, 3 * (m + 3));
}

/* The calling thread's work area, kept between calls (an allocation this size would be a
   fresh mmap and hundreds of page faults per call), grown when a network needs more and
   freed when the thread exits. */
struct work { float *data; size_t floats; };
static pthread_key_t work_key;
static pthread_once_t work_key_once = PTHREAD_ONCE_INIT;

static void free_work(void *p) {
    struct work *w = p;
    free(w->data);
    free(w);
}

static void make_work_key(void) { pthread_key_create(&work_key, free_work); }

static float *work_area(size_t floats) {
    pthread_once(&work_key_once, make_work_key);
    struct work *w = pthread_getspecific(work_key);
    if (!w) {
        w = calloc(1, sizeof *w);
        if (!w || pthread_setspecific(work_key, w) != 0) {
            free(w);
            return NULL;
        }
    }
    if (floats > w->floats) {
        free(w->data);
        size_t bytes = (floats * sizeof(float) + 63) / 64 * 64;
        w->data = aligned_alloc(64, bytes);
        w->floats = w->data ? floats : 0;
        if (w->data) memset(w->data, 0, bytes);
    }
    return w->data;
}

/* ---------------------------------------------------------------- threads
 * A call's rows are cut into blocks that the calling thread and up to n_threads - 1 pool
 * threads take from one shared counter, so a pool thread that wakes late (tens of
 * microseconds) only takes fewer blocks instead of delaying the call. The pool threads
 * are started on first use and sleep on a condition variable between calls. One call
 * holds the pool at a time: a call that finds it held (another model's, say) runs on its
 * calling thread alone. A forked child starts with an empty pool. */
struct job {
    const struct rndf_net *net;
    const float *q, *p;
    float *d, *dq, *dp;
    long rows;
    int derivatives;             /* 0: rndf_forward, 1: rndf_jacobian */
    int block;                   /* rows per block */
    long n_blocks;
    atomic_long next_block;      /* the next block to take */
    atomic_int status;           /* 0, or the first error */
};

#define MAX_POOL_THREADS 255

static struct {
    pthread_mutex_t lock;
    pthread_cond_t wake;         /* a job was posted */
    pthread_cond_t idle;         /* a pool thread left the posted job */
    struct job *job;             /* the posted job, NULL when none takes helpers */
    int wanted;                  /* pool threads the posted job may take */
    int working;                 /* pool threads in the posted job */
    unsigned long posted;        /* counts jobs posted */
    int started;                 /* pool threads that exist */
    atomic_flag held;            /* a call holds the pool */
} pool = {PTHREAD_MUTEX_INITIALIZER, PTHREAD_COND_INITIALIZER, PTHREAD_COND_INITIALIZER,
          NULL, 0, 0, 0, 0, ATOMIC_FLAG_INIT};

static void run_blocks(struct job *job) {
    const struct rndf_net *net = job->net;
    const int ld = row_stride(net), m = net->n_joints, n_links = net->n_links, block = job->block;
    struct layout layout = make_layout(net, block, ld, job->derivatives);
    float *work = work_area((size_t)layout.count * layout.size);
    if (!work) {
        int none = 0;
        atomic_compare_exchange_strong(&job->status, &none, -2);
        return;
    }
    long b;
    while ((b = atomic_fetch_add(&job->next_block, 1)) < job->n_blocks) {
        long r0 = b * block;
        int br = job->rows - r0 < block ? (int)(job->rows - r0) : block;
        forward_block(net, job->q + r0 * m, job->p + r0 * 3, br, job->d + r0 * n_links, work, ld, &layout,
                      job->derivatives);
        if (job->derivatives)
            reverse_block(net, br, job->dq ? job->dq + r0 * n_links * m : NULL,
                          job->dp ? job->dp + r0 * n_links * 3 : NULL, work, ld, &layout);
    }
}

static void *pool_thread(void *arg) {
    const int index = (int)(intptr_t)arg;
    unsigned long seen = 0;
    pthread_mutex_lock(&pool.lock);
    for (;;) {
        while (pool.posted == seen) pthread_cond_wait(&pool.wake, &pool.lock);
        seen = pool.posted;
        struct job *job = pool.job;
        if (!job || index >= pool.wanted) continue; /* threads 0 .. wanted - 1 join, once each */
        pool.working++;
        pthread_mutex_unlock(&pool.lock);
        run_blocks(job);
        pthread_mutex_lock(&pool.lock);
        if (--pool.working == 0) pthread_cond_signal(&pool.idle);
    }
    return NULL;
}

static void pool_forget(void) { /* in a forked child: the pool threads did not come along */
    pthread_mutex_init(&pool.lock, NULL);
    pthread_cond_init(&pool.wake, NULL);
    pthread_cond_init(&pool.idle, NULL);
    pool.job = NULL;
    pool.wanted = pool.working = pool.started = 0;
    pool.posted = 0;
    atomic_flag_clear(&pool.held);
}

static pthread_once_t pool_once = PTHREAD_ONCE_INIT;
static void pool_init(void) { pthread_atfork(NULL, NULL, pool_forget); }

/* Start pool threads up to `helpers` (under pool.lock); returns how many exist. */
static int pool_grow(int helpers) {
    while (pool.started < helpers) {
        pthread_t thread;
        pthread_attr_t attr;
        pthread_attr_init(&attr);
        pthread_attr_setdetachstate(&attr, PTHREAD_CREATE_DETACHED);
        int failed = pthread_create(&thread, &attr, pool_thread, (void *)(intptr_t)pool.started);
        pthread_attr_destroy(&attr);
        if (failed) break; /* fewer threads, same answers */
        pool.started++;
    }
    return pool.started < helpers ? pool.started : helpers;
}

static int run_job(struct job *job, int n_threads) {
    int helpers = n_threads - 1;
    if (helpers > MAX_POOL_THREADS) helpers = MAX_POOL_THREADS;
    if (helpers > job->n_blocks - 1) helpers = (int)(job->n_blocks - 1);
    if (helpers > 0) {
        pthread_once(&pool_once, pool_init);
        if (atomic_flag_test_and_set(&pool.held)) helpers = 0; /* another call has it: run alone */
    }
    if (helpers <= 0) {
        run_blocks(job);
        return atomic_load(&job->status);
    }
    pthread_mutex_lock(&pool.lock);
    pool.job = job;
    pool.wanted = pool_grow(helpers);
    pool.posted++;
    pthread_cond_broadcast(&pool.wake);
    pthread_mutex_unlock(&pool.lock);
    run_blocks(job);
    pthread_mutex_lock(&pool.lock);
    pool.job = NULL; /* threads that wake from now on leave it alone */
    while (pool.working > 0) pthread_cond_wait(&pool.idle, &pool.lock);
    pthread_mutex_unlock(&pool.lock);
    atomic_flag_clear(&pool.held);
    return atomic_load(&job->status);
}

static int post(const struct rndf_net *net, const float *q, const float *p, long rows, float *d, float *dq,
                float *dp, int derivatives, int n_threads) {
    if (check(net)) return -1;
    if (rows <= 0) return 0;
    const int block = derivatives ? JAC_BLOCK_ROWS : BLOCK_ROWS;
    struct job job = {.net = net, .q = q, .p = p, .d = d, .dq = dq, .dp = dp, .rows = rows,
                      .derivatives = derivatives, .block = block, .n_blocks = (rows + block - 1) / block};
    atomic_init(&job.next_block, 0);
    atomic_init(&job.status, 0);
    return run_job(&job, n_threads);
}

/* d (rows, L) for q (rows, m) and p (rows, 3), all float32 row-major, on the calling
   thread and up to n_threads - 1 pool threads. Returns 0; -1 if the network does not fit
   the fixed limits, -2 if out of memory. */
int rndf_forward(const struct rndf_net *net, const float *q, const float *p, long rows, float *d,
                 int n_threads) {
    return post(net, q, p, rows, d, NULL, NULL, 0, n_threads);
}

/* d (rows, L), dd/dq (rows, L, m) and dd/dp (rows, L, 3); dq or dp may be NULL. Threads
   and return value as rndf_forward. */
int rndf_jacobian(const struct rndf_net *net, const float *q, const float *p, long rows, float *d,
                  float *dq, float *dp, int n_threads) {
    return post(net, q, p, rows, d, dq, dp, 1, n_threads);
}
