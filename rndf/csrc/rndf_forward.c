/* RNDF values, derivatives and training gradients on the CPU: float32, every layer of a
 * block of rows in cache.
 *
 * Built and loaded by rndf/native.py (C11 with GCC/Clang vector extensions, no Python or torch headers; compiled
 * with the machine's C compiler for the machine's own vector units). The Python side
 * lays the weights out as described at struct rndf_net, packed layer by layer from the
 * network's layout (rndf/layout.py), and checks every shape; at load it compares what this
 * build reports (rndf_layout_name / rndf_layout_value, rndf_topology) with its own mirror.
 * Every width comes from the struct: a change of widths in rndf/layout.py needs no change here.
 *
 * Network (rndf/layout.py, RNDFLayout): x = [q, p] (n = m + 3 values), enc = [x, sin x, cos x];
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
 *
 * One link's derivatives per row (rndf_closest_gradient): the same forward pass, then the
 * closest link of each row (or one given per row) and one reverse pass with a single
 * cotangent per row, seeded at that link only: a row goes back through its link's tail,
 * heads 0 .. its link (the rows taken in the order of their links, so that each head
 * reverses the rows that reach it and no others), and the backbone once (see
 * closest_reverse_block).
 *
 * Training (rndf_train_gradients): the forward pass also keeps every layer's input, then
 * one reverse pass with the single cotangent d - y gives every weight's and bias's
 * gradient (see "training gradients" below).
 */
#include <math.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stddef.h>
#include <stdlib.h>
#include <stdint.h>
#include <string.h>
#if defined(__AVX512F__) || defined(__AVX__)
#include <immintrin.h>
#endif

/* Floats per vector: one register of the widest vector unit the build targets. A generic
   vector wider than the machine's registers is legal C, but GCC 12 moves such values
   through the stack piece by piece: with 16-float vectors on an AVX2 EPYC the bundled
   K=64's values took 99 us a sample (eager PyTorch: 8.3) and a training step at batch
   1,024 406 ms (autograd: 28); with 8 and 6-row tiles, 4.2 us and 12.6 ms. */
#if defined(__AVX512F__)
#define VW 16
#elif defined(__AVX__)
#define VW 8
#else
#define VW 4           /* SSE, NEON and other 128-bit units */
#endif
#define PAD 16         /* widths are padded to a multiple of this (native.py's _PAD), VW divides it */
/* TILE_ROWS: rows that share one load of a weight row. A tile's 2 x TILE_ROWS accumulators,
   two weight vectors and a broadcast fit the registers: 32 with AVX-512, 16 with AVX2 (6
   rows there, 4.2 against 5.3 us a sample for the bundled K=64's values on an AVX2 EPYC).
   BLOCK_ROWS: rows that go through the whole network together (values); JAC_BLOCK_ROWS: the
   same with derivatives (about 80 saved arrays per block). Both multiples of TILE_ROWS.
   Each may be set with -D (experiments). */
#if VW == 16
#define DEFAULT_TILE_ROWS 8
#define DEFAULT_BLOCK_ROWS 64
#else
#define DEFAULT_TILE_ROWS 6
#define DEFAULT_BLOCK_ROWS 60
#endif
#ifndef TILE_ROWS
#define TILE_ROWS DEFAULT_TILE_ROWS
#endif
#ifndef BLOCK_ROWS
#define BLOCK_ROWS DEFAULT_BLOCK_ROWS
#endif
#ifndef JAC_BLOCK_ROWS
#define JAC_BLOCK_ROWS (BLOCK_ROWS / 2)
#endif
#define MAX_LAYERS 8    /* dense layers per repeated part (backbone, tail); native.py's _MAX_LAYERS */
#define MAX_WIDTH 1024  /* widest padded activation; native.py's _MAX_WIDTH */

#define RNDF_ABI_VERSION 11 /* native.py's _ABI_VERSION: change both with the structs or entry points */
/* What this file computes, as rndf/layout.py's RNDFLayout.topology() writes it (its
   KERNEL_TOPOLOGY): the encoding; each part's activations and additions ("gelu*": any number
   of GELU layers); the head's feature, tapped after fc_in's GELU and summed over the heads so
   far ("+passed"); one output per head. */
#define RNDF_TOPOLOGY                                                                             \
    "encoding=x|sin x|cos x; backbone=gelu*,gelu; feature=backbone|encoding; res1=gelu; "         \
    "res2=+input,gelu; fc_in=gelu,+passed; tail=gelu*,linear; outputs=1"
#define ENCODING_TERMS 3 /* [x, sin x, cos x] */

struct rndf_dense {
    int n_in;           /* true input width */
    int n_out;          /* true output width */
    int n_pad;          /* n_out rounded up to a multiple of PAD */
    int n_in_pad;       /* n_in rounded up to a multiple of PAD */
    const float *w;     /* (n_in, n_pad) row-major; for heads: L such matrices back to back */
    const float *b;     /* (n_pad); for heads: (L, n_pad) */
    const float *wt;    /* W transposed, (n_out, n_in_pad); for heads: L back to back */
    const uint16_t *wb; /* NULL, or W as three bfloat16 parts in AMX tiles (see dense_amx);
                           for heads: L such sets back to back */
    const uint16_t *wtb; /* NULL, or W^T (wt) likewise, for the reverse pass */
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
    int amx;            /* values through AMX for the layers with wb (rndf_amx_enable said yes) */
};

int rndf_vector_width(void) { return VW; } /* floats per vector in this build */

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
#elif defined(__FMA__) && VW == 8
    return (vf)_mm256_fmadd_ps((__m256)a, (__m256)b, (__m256)c);
#else
    return a * b + c; /* compiled with -ffp-contract=off: never fused */
#endif
}

static inline vf fmadd_scalar(vf a, float b, vf c) { /* a * b + c, b broadcast */
#if defined(__AVX512F__) && VW == 16
    return (vf)_mm512_fmadd_ps((__m512)a, _mm512_set1_ps(b), (__m512)c);
#elif defined(__FMA__) && VW == 8
    return (vf)_mm256_fmadd_ps((__m256)a, _mm256_set1_ps(b), (__m256)c);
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

/* enc[r] = [x, sin x, cos x] (3 n values at row stride ld) for x = [q[r], p[r]], r < rows;
   q's rows are q_stride floats apart (m, or 0 for one configuration shared by every row) */
static void encode(const float *q, long q_stride, const float *p, int m, int rows, float *enc, int ld) {
    const int n = m + 3;
    for (int r = 0; r < rows; r++) {
        float *e = enc + (size_t)r * ld;
        for (int j = 0; j < m; j++) e[j] = q[(size_t)r * q_stride + j];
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

static int pad(int n) { return (n + PAD - 1) / PAD * PAD; }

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

/* ---------------------------------------------------------------- AMX products (bf16 x 6)
 * Where the CPU has AMX-BF16 (and the kernel is built for it), the values and derivatives
 * passes can take their wider products from the tile unit: 16 x 16 x 32 multiply-adds an
 * instruction, 16 times the float32 FMA rate. bfloat16 alone (8 bits of mantissa) would be
 * millimetres off, so each operand is split into three bf16 parts, x = x0 + x1 + x2 and
 * W = W0 + W1 + W2 (x's parts by truncation, exact, see amx_split; W's each the rounding
 * of what the parts before it left), and six products are summed in float32: x0 W0 +
 * x1 W0 + x2 W0 + x0 W1 + x1 W1 + x0 W2 (the dropped terms are below 2^-24 relative,
 * float32's own rounding). On the bundled models the values stay within 1.1e-6 m of the
 * eager network (the float32 FMA path: 9.5e-7), against the 1e-5 m asked.
 *
 * Used for products with at least 30 inputs and 32 outputs (rndf/native.py picks them,
 * forward W and reverse W^T apart): a narrower one spends more on splitting its input than
 * the tile unit saves. Training keeps float32 FMAs (its weights change every step). Measured
 * on this 2-core Xeon, K=64, 16,384 rows, side by side with the FMA path in one process
 * (the VM is noisy: 1.25-1.4x between runs): values 0.73 against 0.91 us/sample on 2
 * threads, 1.39 against 1.75 on one; the derivatives' pass gains less (about 1.1x): its
 * time is more in the saved arrays' traffic, the GELU derivatives and the narrow layers.
 * Jacobians stay within 7e-6 of autograd's norm (FMA: 6e-6), against the 1e-4 asked.
 *
 * Layouts. A layer's input, per 16-row tile: three bf16 arrays (16 rows x kp, kp = n_in
 * rounded up to 32, zero beyond n_in). W's parts, per copy (head): [part][kc][ct][16][32]
 * bf16, kc the 32-row chunk of W's inputs and ct the 16-column tile of its outputs; a
 * [16][32] tile is the VNNI pair layout TDPBF16PS reads: element (i, 2 n + t) is
 * W[32 kc + 2 i + t][16 ct + n]. Tiles: 0-3 accumulate up to four output tiles, 4-6 hold
 * the input's parts, 7 the weight part being multiplied (see AMX_PRODUCTS). The bias,
 * residual, GELU (and its derivative) and store then run on the AVX-512 units over the
 * accumulators stored back to memory.
 */
#if defined(GELU_TABLES) && defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512BF16__)
#define HAVE_AMX 1
#include <sys/syscall.h>
#include <unistd.h>

#define AMX_ROWS 16  /* rows of a tile */
#define AMX_K 32     /* bf16 inputs of a tile row */
#define AMX_N 16     /* float32 outputs of a tile row */

/* Ask Linux for the tile data state (once per process, before any tile is used). */
int rndf_amx_enable(void) {
    const long arch_req_xcomp_perm = 0x1023, xfeature_xtiledata = 18;
    return syscall(SYS_arch_prctl, arch_req_xcomp_perm, xfeature_xtiledata) == 0 ? 1 : 0;
}

struct tile_config {
    uint8_t palette, start_row, reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
};

static void amx_begin(void) { /* every tile 16 rows x 64 bytes, in the calling thread */
    struct tile_config config;
    memset(&config, 0, sizeof config);
    config.palette = 1;
    for (int t = 0; t < 8; t++) config.colsb[t] = 64, config.rows[t] = AMX_ROWS;
    _tile_loadconfig(&config);
}

static void amx_end(void) { _tile_release(); }

static int amx_kp(int n_in) { return (n_in + AMX_K - 1) / AMX_K * AMX_K; }

/* The input's parts by truncation, x = x0 + x1 + x2 exactly (for finite normal x): x0 is x
   with the low 16 bits cleared, x1 the same of x - x0, and x2 = x - x0 - x1 has at most 8
   significant bits, so each part is the high half of a float32 and three halves carry all
   24 bits. The high halves of 32 floats (two vectors) become one row of 32 bf16 by one
   two-register word permute. */
static inline __m512i high_halves(__m512 a, __m512 b) {
    const __m512i odd_words = _mm512_set_epi16(63, 61, 59, 57, 55, 53, 51, 49, 47, 45, 43, 41, 39, 37, 35, 33,
                                               31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
    return _mm512_permutex2var_epi16(_mm512_castps_si512(a), odd_words, _mm512_castps_si512(b));
}

static inline __m512 clear_low_halves(__m512 x) {
    return _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(x), _mm512_set1_epi32((int)0xFFFF0000u)));
}

static inline __mmask16 first_lanes(int n) { return n >= VW ? 0xFFFF : n > 0 ? (__mmask16)((1u << n) - 1) : 0; }

/* rows [r0, r0 + 16) of in (row stride ld, n_in columns; rows from `rows` on and columns
   from n_in on as zeros) as three bf16 parts: parts + j * part_stride, row stride kp */
static void amx_split(const float *in, int r0, int rows, int ld, int n_in, int kp, uint16_t *parts,
                      size_t part_stride) {
    for (int r = 0; r < AMX_ROWS; r++) {
        const float *row = in + (size_t)(r0 + r) * ld;
        for (int c = 0; c < kp; c += 2 * VW) {
            int left = r0 + r < rows ? n_in - c : 0;
            __m512 a = _mm512_maskz_loadu_ps(first_lanes(left), row + c);
            __m512 b = _mm512_maskz_loadu_ps(first_lanes(left - VW), row + c + VW);
            uint16_t *at = parts + (size_t)r * kp + c;
            _mm512_storeu_si512(at, high_halves(a, b));
            a = _mm512_sub_ps(a, clear_low_halves(a));
            b = _mm512_sub_ps(b, clear_low_halves(b));
            _mm512_storeu_si512(at + part_stride, high_halves(a, b));
            a = _mm512_sub_ps(a, clear_low_halves(a));
            b = _mm512_sub_ps(b, clear_low_halves(b));
            _mm512_storeu_si512(at + 2 * part_stride, high_halves(a, b));
        }
    }
}

/* accumulator tile T += the six part products of one 32-input chunk kc for output tile
   ct0 + T: x0 W0 + x1 W0 + x2 W0 + x0 W1 + x1 W1 + x0 W2, the input's parts in tiles 4-6
   and each weight part loaded into tile 7 in turn. (Measured: spreading consecutive
   products over the four accumulators, at the price of loading each weight part once per
   product instead of once per part, was 7 % slower; alternating two weight tiles over
   three accumulators made no difference.) */
#define AMX_W(c, j) (w_kc + (size_t)(j) * part_stride_w + (size_t)(c) * AMX_ROWS * AMX_K)
#define AMX_PRODUCTS(T)                                                                       \
    do {                                                                                      \
        _tile_loadd(7, AMX_W(T, 0), 64);                                                      \
        _tile_dpbf16ps(T, 4, 7);                                                              \
        _tile_dpbf16ps(T, 5, 7);                                                              \
        _tile_dpbf16ps(T, 6, 7);                                                              \
        _tile_loadd(7, AMX_W(T, 1), 64);                                                      \
        _tile_dpbf16ps(T, 4, 7);                                                              \
        _tile_dpbf16ps(T, 5, 7);                                                              \
        _tile_loadd(7, AMX_W(T, 2), 64);                                                      \
        _tile_dpbf16ps(T, 4, 7);                                                              \
    } while (0)

/* y[r, :n_pad] = in[r, :n_in] W + b (+ add[r]), then the epilogue into out (and dg), as
   dense(). in_parts: the input already split (part stride parts_stride, rows at kp bf16,
   row r0 of this call at in_parts + r0 * kp), or NULL to split each row tile here into
   scratch (3 x 16 x kp bf16); acc: 16 x n_pad floats. */
static void dense_amx(const float *in, int rows, int ld, const uint16_t *wb, const float *b, int n_in,
                      int n_pad, const float *add, float *out, int ep, float *dg, const uint16_t *in_parts,
                      size_t parts_stride, uint16_t *scratch, float *acc) {
    const int kp = amx_kp(n_in), n_kc = kp / AMX_K, n_ct = n_pad / AMX_N;
    const size_t part_stride_w = (size_t)n_kc * n_ct * AMX_ROWS * AMX_K;
    for (int r0 = 0; r0 < rows; r0 += AMX_ROWS) {
        const uint16_t *parts;
        size_t stride;
        if (in_parts) {
            parts = in_parts + (size_t)r0 * kp, stride = parts_stride;
        } else {
            amx_split(in, r0, rows, ld, n_in, kp, scratch, (size_t)AMX_ROWS * kp);
            parts = scratch, stride = (size_t)AMX_ROWS * kp;
        }
        for (int ct0 = 0; ct0 < n_ct; ct0 += 4) {
            const int group = n_ct - ct0 < 4 ? n_ct - ct0 : 4;
            _tile_zero(0);
            _tile_zero(1);
            _tile_zero(2);
            _tile_zero(3);
            for (int kc = 0; kc < n_kc; kc++) {
                const uint16_t *w_kc = wb + ((size_t)kc * n_ct + ct0) * (AMX_ROWS * AMX_K);
                _tile_loadd(4, parts + kc * AMX_K, kp * 2);
                _tile_loadd(5, parts + stride + kc * AMX_K, kp * 2);
                _tile_loadd(6, parts + 2 * stride + kc * AMX_K, kp * 2);
                AMX_PRODUCTS(0);
                if (group > 1) AMX_PRODUCTS(1);
                if (group > 2) AMX_PRODUCTS(2);
                if (group > 3) AMX_PRODUCTS(3);
            }
            const int row_bytes = n_pad * (int)sizeof(float);
            _tile_stored(0, acc + ct0 * AMX_N, row_bytes);
            if (group > 1) _tile_stored(1, acc + (ct0 + 1) * AMX_N, row_bytes);
            if (group > 2) _tile_stored(2, acc + (ct0 + 2) * AMX_N, row_bytes);
            if (group > 3) _tile_stored(3, acc + (ct0 + 3) * AMX_N, row_bytes);
        }
        const int tr = rows - r0 < AMX_ROWS ? rows - r0 : AMX_ROWS;
        for (int r = 0; r < tr; r++) {
            size_t at = (size_t)(r0 + r) * ld;
            for (int c = 0; c < n_pad; c += VW) {
                vf y = load(acc + (size_t)r * n_pad + c) + load(b + c);
                if (add) y += load(add + at + c);
                if (ep == EP_GELU) y = gelu(y);
                else if (ep == EP_SAVE) {
                    vf d;
                    y = gelu_d(y, &d);
                    store(dg + at + c, d);
                } else if (ep == EP_MUL) y *= load(dg + at + c);
                store(out + at + c, y);
            }
        }
    }
}

/* a thread's AMX buffers, after its activations in the work area */
struct amx_scratch {
    uint16_t *f_parts;    /* the feature f of a block, split once for every head's res1 */
    size_t f_stride;      /* bf16 values between f's parts */
    uint16_t *tile_parts; /* one row tile's input, split */
    float *acc;           /* one row tile's accumulators */
};

static size_t amx_scratch_floats(int ld) {
    const size_t kp = (size_t)amx_kp(ld);
    return (3 * BLOCK_ROWS * kp + 3 * AMX_ROWS * kp) / 2 + (size_t)AMX_ROWS * ld + 64;
}

static struct amx_scratch amx_scratch_at(float *base, int ld) {
    const size_t kp = (size_t)amx_kp(ld);
    struct amx_scratch a;
    a.f_parts = (uint16_t *)base;
    a.f_stride = BLOCK_ROWS * kp;
    a.tile_parts = a.f_parts + 3 * a.f_stride;
    a.acc = (float *)(((uintptr_t)(a.tile_parts + 3 * AMX_ROWS * kp) + 63) & ~(uintptr_t)63);
    return a;
}

static size_t amx_copy(int n_in, int n_pad) { /* bf16 values of one copy's three parts */
    return (size_t)3 * (amx_kp(n_in) / AMX_K) * (n_pad / AMX_N) * AMX_ROWS * AMX_K;
}

/* one layer (head l's copy) forward through AMX; in_parts as dense_amx */
static void layer_amx(const struct rndf_dense *d, int l, const float *in, int rows, int ld, const float *add,
                      float *out, int ep, float *dg, const uint16_t *in_parts, const struct amx_scratch *a) {
    dense_amx(in, rows, ld, d->wb + l * amx_copy(d->n_in, d->n_pad), d->b + (size_t)l * d->n_pad, d->n_in,
              d->n_pad, add, out, ep, dg, in_parts, a->f_stride, a->tile_parts, a->acc);
}

/* the reverse product of layer_rev through AMX */
static void layer_rev_amx(const struct rndf_dense *d, int l, const float *g_out, int rows, int ld,
                          const float *add, float *in_grad, int ep, float *dg, const struct amx_scratch *a) {
    dense_amx(g_out, rows, ld, d->wtb + l * amx_copy(d->n_out, d->n_in_pad), zeros, d->n_out, d->n_in_pad,
              add, in_grad, ep, dg, NULL, 0, a->tile_parts, a->acc);
}
#else
int rndf_amx_enable(void) { return 0; } /* built without AMX: the float32 FMA path only */
struct amx_scratch { int unused; };
#endif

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
   (2 + n_tail: res1, res2, fc_in, the tail's GELU layers), dd_l/dH_l (L), dd_l/df (L)
   (one link per row: g_H in the first of those L, one g_f, then its temporaries);
   then, only for training (the weights' gradients need every layer's input): the
   backbone's activations but the last (n_backbone - 1) and each head's (2 + n_tail: res1,
   res2, H_l, the tail's GELU layers). Without training the activations share the B_
   buffers above. */
enum { MODE_VALUES, MODE_JACOBIAN, MODE_TRAIN, MODE_CLOSEST };
struct layout {
    size_t size; /* floats per buffer */
    int bb_dg, head_dg, per_head, g_h, g_f, temps, count; /* temps: MODE_CLOSEST's, after g_f */
    int train, n_backbone, n_tail, act_bb, act_head; /* act_head: per_head buffers a head */
};

static struct layout make_layout(const struct rndf_net *net, int block, int ld, int mode) {
    struct layout o;
    o.size = (size_t)block * ld;
    o.bb_dg = B_SAVED;
    o.head_dg = o.bb_dg + net->n_backbone;
    o.per_head = 2 + net->n_tail;
    o.g_h = o.head_dg + net->n_links * o.per_head;
    o.g_f = o.g_h + net->n_links;
    o.act_bb = o.g_f + net->n_links;
    o.act_head = o.act_bb + net->n_backbone - 1;
    o.train = mode == MODE_TRAIN, o.n_backbone = net->n_backbone, o.n_tail = net->n_tail;
    o.temps = net->n_tail - 1 > 3 ? net->n_tail - 1 : 3; /* a tail's GELU derivatives, or a head's three */
    o.count = mode == MODE_TRAIN ? o.act_head + net->n_links * o.per_head
              : mode == MODE_JACOBIAN ? o.g_f + net->n_links
              : mode == MODE_CLOSEST ? o.g_f + 1 + o.temps /* one g_h, one g_f, the temporaries */
              : B_SAVED;
    return o;
}

/* where the forward pass puts each activation: its own buffer when training, else shared */
static int bb_out(const struct layout *o, int i) {
    return o->train && i < o->n_backbone - 1 ? o->act_bb + i : i % 2 ? B_TMP_B : B_TMP_A;
}
static int res_a(const struct layout *o, int l) { return o->train ? o->act_head + l * o->per_head : B_RES_A; }
static int res_r(const struct layout *o, int l) { return o->train ? o->act_head + l * o->per_head + 1 : B_RES_R; }
static int h_sum(const struct layout *o, int l) { return o->train ? o->act_head + l * o->per_head + 2 : B_HSUM; }
static int tail_out(const struct layout *o, int l, int t) {
    return o->train && t < o->n_tail - 1 ? o->act_head + l * o->per_head + 3 + t : t % 2 ? B_TAIL_B : B_TAIL_A;
}

#define BUF(i) (work + (size_t)(i) * lay->size)

/* One block of rows through the whole network: d (rows, L); with derivatives (save),
   every GELU's derivative is kept in the saved buffers. */
static void forward_block(const struct rndf_net *net, const float *q, long q_stride, const float *p, int rows,
                          float *d_out, float *work, int ld, const struct layout *lay, int save,
                          const struct amx_scratch *amx) {
    const int m = net->n_joints, n = m + 3, k = net->k, n_links = net->n_links;
    const int n_enc = ENCODING_TERMS * n, k_bb = k - n_enc;
    float *feat = BUF(B_FEAT);

    /* f = [backbone(enc), enc]; the encoding goes in at column k_bb and is read there */
    float *enc = feat + k_bb;
    encode(q, q_stride, p, m, rows, enc, ld);
    const float *src = enc;
#ifdef HAVE_AMX
    /* the values pass (amx: not saving derivatives) takes the layers with bf16 parts to AMX */
#define LAYER(d, l, in, add, out, ep, dg, in_parts)                                               \
    do {                                                                                          \
        if (amx && (d)->wb) layer_amx(d, l, in, rows, ld, add, out, ep, dg, in_parts, amx);       \
        else layer_fwd(d, l, in, rows, ld, add, out, ep, dg);                                     \
    } while (0)
#else
#define LAYER(d, l, in, add, out, ep, dg, in_parts) layer_fwd(d, l, in, rows, ld, add, out, ep, dg)
#endif
    for (int i = 0; i < net->n_backbone; i++) {
        float *dst = BUF(bb_out(lay, i));
        LAYER(&net->backbone[i], 0, src, NULL, dst, save ? EP_SAVE : EP_GELU, save ? BUF(lay->bb_dg + i) : NULL,
              NULL);
        src = dst;
    }
    for (int r = 0; r < rows; r++) memcpy(feat + (size_t)r * ld, src + (size_t)r * ld, k_bb * sizeof(float));

    const uint16_t *f_parts = NULL; /* f split once for every head's first layer */
#ifdef HAVE_AMX
    if (amx && net->res1.wb) {
        const int kp = amx_kp(k);
        for (int r0 = 0; r0 < rows; r0 += AMX_ROWS)
            amx_split(feat, r0, rows, ld, k, kp, amx->f_parts + (size_t)r0 * kp, amx->f_stride);
        f_parts = amx->f_parts;
    }
#else
    (void)amx;
    (void)f_parts;
#endif
    const int h = net->fc_in.n_pad;
    for (int l = 0; l < n_links; l++) {
        int saved = lay->head_dg + l * lay->per_head;
        int ep = save ? EP_SAVE : EP_GELU;
        LAYER(&net->res1, l, feat, NULL, BUF(res_a(lay, l)), ep, save ? BUF(saved) : NULL, f_parts);
        LAYER(&net->res2, l, BUF(res_a(lay, l)), feat, BUF(res_r(lay, l)), ep, save ? BUF(saved + 1) : NULL, NULL);
        /* H_l = H_(l-1) + h_l: kept per head when training, else summed in place */
        float *h_l = BUF(l == 0 || lay->train ? h_sum(lay, l) : B_HEAD);
        LAYER(&net->fc_in, l, BUF(res_r(lay, l)), NULL, h_l, ep, save ? BUF(saved + 2) : NULL, NULL);
        if (l > 0) {
            if (lay->train) add_rows(h_l, BUF(h_sum(lay, l - 1)), rows, ld, h);
            else add_rows(BUF(B_HSUM), h_l, rows, ld, h);
        }
        src = BUF(h_sum(lay, l));
        for (int t = 0; t < net->n_tail; t++) {
            int last = t == net->n_tail - 1;
            float *dst = BUF(tail_out(lay, l, t));
            LAYER(&net->tail[t], l, src, NULL, dst, last ? EP_LINEAR : ep, save && !last ? BUF(saved + 3 + t) : NULL,
                  NULL);
            src = dst;
        }
        for (int r = 0; r < rows; r++) d_out[(size_t)r * n_links + l] = src[(size_t)r * ld];
    }
#undef LAYER
}

/* The encoding's reverse for one cotangent per row: dd/dx = g[x] + g[sin x] cos x - g[cos x] sin x,
   g the cotangent at f's encoding columns (skip, from the heads) plus the backbone's (g_enc);
   row r's dd/dq at dq[r * dq_row], dd/dp at dp[r * dp_row] (either may be NULL). */
static void encoding_reverse(const struct rndf_net *net, int rows, const float *g_enc, const float *g_f,
                             const float *feat, int ld, float *dq, long dq_row, float *dp, long dp_row) {
    const int m = net->n_joints, n = m + 3, k_bb = net->k - ENCODING_TERMS * n;
    for (int r = 0; r < rows; r++) {
        const float *ge = g_enc + (size_t)r * ld, *skip = g_f + (size_t)r * ld + k_bb;
        const float *e = feat + (size_t)r * ld + k_bb; /* [x, sin x, cos x] */
        for (int j = 0; j < n; j++) {
            float dx = (ge[j] + skip[j]) + (ge[n + j] + skip[n + j]) * e[2 * n + j]
                       - (ge[2 * n + j] + skip[2 * n + j]) * e[n + j];
            if (j < m) {
                if (dq) dq[(size_t)r * dq_row + j] = dx;
            } else if (dp) {
                dp[(size_t)r * dp_row + (j - m)] = dx;
            }
        }
    }
}

/* The reverse pass of a block after forward_block(save = 1): dq (rows, L, m) and dp
   (rows, L, 3), either may be NULL. */
static void reverse_block(const struct rndf_net *net, int rows, float *dq, float *dp, float *work,
                          int ld, const struct layout *lay, const struct amx_scratch *amx) {
#ifdef HAVE_AMX
#define REV(d, l, g_out, add, in_grad, ep, dg)                                                    \
    do {                                                                                          \
        if (amx && (d)->wtb) layer_rev_amx(d, l, g_out, rows, ld, add, in_grad, ep, dg, amx);     \
        else layer_rev(d, l, g_out, rows, ld, add, in_grad, ep, dg);                              \
    } while (0)
#else
#define REV(d, l, g_out, add, in_grad, ep, dg) layer_rev(d, l, g_out, rows, ld, add, in_grad, ep, dg)
    (void)amx;
#endif
    const int m = net->n_joints, k = net->k, n_links = net->n_links, nt = net->n_tail, nb = net->n_backbone;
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
            REV(&net->tail[t], l, rev[cur], NULL, rev[cur ^ 1], EP_MUL, BUF(saved + 3 + t - 1));
        REV(&net->tail[0], l, rev[cur], NULL, g_h, EP_LINEAR, NULL);
    }

    /* heads' residual blocks and first layers: head j takes outputs j..L-1 to dd_l / df */
    const int kp = pad(k);
    for (int l = 0; l < n_links; l++) memset(BUF(lay->g_f + l), 0, lay->size * sizeof(float));
    for (int j = 0; j < n_links; j++) {
        int saved = lay->head_dg + j * lay->per_head;
        for (int l = j; l < n_links; l++) {
            float *g_f = BUF(lay->g_f + l);
            mul_rows(BUF(lay->g_h + l), 0, BUF(saved + 2), rows, ld, net->fc_in.n_pad, rev[0]);
            REV(&net->fc_in, j, rev[0], NULL, rev[1], EP_MUL, BUF(saved + 1)); /* at z2 */
            add_rows(g_f, rev[1], rows, ld, kp); /* the residual's identity path */
            REV(&net->res2, j, rev[1], NULL, BUF(B_REV_C), EP_MUL, BUF(saved)); /* at z1 */
            REV(&net->res1, j, BUF(B_REV_C), g_f, g_f, EP_LINEAR, NULL);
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
            REV(&net->backbone[i], 0, rev[cur], NULL, rev[cur ^ 1], EP_MUL, BUF(lay->bb_dg + i - 1));
        float *g_enc = BUF(B_REV_C);
        REV(&net->backbone[0], 0, rev[cur], NULL, g_enc, EP_LINEAR, NULL);
        encoding_reverse(net, rows, g_enc, g_f, feat, ld, dq ? dq + (size_t)l * m : NULL, (long)n_links * m,
                         dp ? dp + (size_t)l * 3 : NULL, (long)n_links * 3);
    }
#undef REV
}

/* The first link of the smallest distance of each row of d (rows, L), as torch.min gives it
   (NaN never compares smaller) */
static void closest_links(const float *d, int rows, int n_links, int64_t *link) {
    for (int r = 0; r < rows; r++) {
        const float *row = d + (size_t)r * n_links;
        int best = 0;
        for (int l = 1; l < n_links; l++)
            if (row[l] < row[best]) best = l;
        link[r] = best;
    }
}

/* rows perm[0 .. n) of src (row stride ld) into dst's rows 0 .. n: `width` floats each */
static void gather_rows(const float *src, const int *perm, int n, int ld, int width, float *dst) {
    for (int i = 0; i < n; i++) memcpy(dst + (size_t)i * ld, src + (size_t)perm[i] * ld, width * sizeof(float));
}

/* The reverse pass of a block after forward_block(save = 1), seeded at one link per row:
   dq (rows, m) = dd_link[r] / dq and dp (rows, 3) likewise, either may be NULL; link[r] in
   [0, L). The cotangent at H_j (the summed feature) of a row is dd_link/dH_link for every
   j <= link (feature passing: h_j feeds H_j .. H_(L-1), and only d_link is seeded), zero
   beyond. So the rows are taken in the order of their links, highest first (perm): the
   rows of link j are one run, whose tail alone is reversed, and head j takes the rows of
   links >= j, a prefix, with its saved GELU derivatives gathered into that order. g_H and
   g_f (the cotangents at H and at the feature f) are kept in that order; g_f goes back to
   the rows' own order for the backbone, which takes it once. */
static void closest_reverse_block(const struct rndf_net *net, int rows, const int64_t *link, float *dq, float *dp,
                                  float *work, int ld, const struct layout *lay, const struct amx_scratch *amx) {
#ifdef HAVE_AMX
#define REV_N(n, d, l, g_out, add, in_grad, ep, dg)                                               \
    do {                                                                                          \
        if (amx && (d)->wtb) layer_rev_amx(d, l, g_out, n, ld, add, in_grad, ep, dg, amx);        \
        else layer_rev(d, l, g_out, n, ld, add, in_grad, ep, dg);                                 \
    } while (0)
#else
#define REV_N(n, d, l, g_out, add, in_grad, ep, dg) layer_rev(d, l, g_out, n, ld, add, in_grad, ep, dg)
    (void)amx;
#endif
    const int m = net->n_joints, k = net->k, nt = net->n_tail, nb = net->n_backbone;
    const int h = net->fc_in.n_pad, kp = pad(k);
    float *rev[2] = {BUF(B_REV_A), BUF(B_REV_B)};
    float *g_tail = BUF(B_REV_C), *g_H = BUF(lay->g_h), *g_f = BUF(lay->g_f);
    float *tmp[MAX_LAYERS > 3 ? MAX_LAYERS : 3]; /* gathered GELU derivatives */
    for (int i = 0; i < lay->temps; i++) tmp[i] = BUF(lay->g_f + 1 + i);

    int perm[BLOCK_ROWS]; /* rows by link, highest first, in row order within a link */
    for (int r = 0; r < rows; r++) {
        int i = r;
        for (; i > 0 && link[perm[i - 1]] < link[r]; i--) perm[i] = perm[i - 1];
        perm[i] = r;
    }
    memset(g_f, 0, (size_t)rows * ld * sizeof(float));
    int n = 0; /* the rows perm[0 .. n) have links >= j */
    for (int j = (int)link[perm[0]]; j >= 0; j--) {
        int saved = lay->head_dg + j * lay->per_head, run = n;
        while (n < rows && link[perm[n]] == j) n++;
        if (n > run) { /* link j's tail for its rows perm[run .. n): dd_j / dH_j into g_H */
            const int c = n - run;
            const struct rndf_dense *last = &net->tail[nt - 1];
            const float *w_last = last->wt + (size_t)j * last->n_out * last->n_in_pad; /* (1, n_in_pad) */
            float *g_run = g_H + (size_t)run * ld;
            if (nt == 1) {
                for (int r = 0; r < c; r++) memcpy(g_run + (size_t)r * ld, w_last, last->n_in_pad * sizeof(float));
            } else {
                for (int t = 0; t < nt - 1; t++)
                    gather_rows(BUF(saved + 3 + t), perm + run, c, ld, net->tail[t].n_pad, tmp[t]);
                mul_rows(w_last, 1, tmp[nt - 2], c, ld, last->n_in_pad, rev[0]);
                int cur = 0;
                for (int t = nt - 2; t >= 1; t--, cur ^= 1)
                    REV_N(c, &net->tail[t], j, rev[cur], NULL, rev[cur ^ 1], EP_MUL, tmp[t - 1]);
                REV_N(c, &net->tail[0], j, rev[cur], NULL, g_run, EP_LINEAR, NULL);
            }
        }
        /* head j for the rows of links >= j: fc_in, then the residual block, into g_f */
        gather_rows(BUF(saved + 2), perm, n, ld, net->fc_in.n_pad, tmp[0]);
        gather_rows(BUF(saved + 1), perm, n, ld, net->res2.n_pad, tmp[1]);
        gather_rows(BUF(saved), perm, n, ld, net->res1.n_pad, tmp[2]);
        mul_rows(g_H, 0, tmp[0], n, ld, h, rev[0]);
        REV_N(n, &net->fc_in, j, rev[0], NULL, rev[1], EP_MUL, tmp[1]); /* at z2 */
        add_rows(g_f, rev[1], n, ld, kp);                                /* the residual's identity path */
        REV_N(n, &net->res2, j, rev[1], NULL, g_tail, EP_MUL, tmp[2]);   /* at z1 */
        REV_N(n, &net->res1, j, g_tail, g_f, g_f, EP_LINEAR, NULL);
    }
    /* g_f back in the rows' order; the backbone (its output is f's first k_bb columns), then the encoding */
    float *g_feat = tmp[0];
    for (int i = 0; i < rows; i++)
        memcpy(g_feat + (size_t)perm[i] * ld, g_f + (size_t)i * ld, kp * sizeof(float));
    mul_rows(g_feat, 0, BUF(lay->bb_dg + nb - 1), rows, ld, net->backbone[nb - 1].n_pad, rev[0]);
    int cur = 0;
    for (int i = nb - 1; i >= 1; i--, cur ^= 1)
        REV_N(rows, &net->backbone[i], 0, rev[cur], NULL, rev[cur ^ 1], EP_MUL, BUF(lay->bb_dg + i - 1));
    REV_N(rows, &net->backbone[0], 0, rev[cur], NULL, g_tail, EP_LINEAR, NULL);
    encoding_reverse(net, rows, g_tail, g_feat, BUF(B_FEAT), ld, dq, m, dp, 3);
#undef REV_N
}

/* ---------------------------------------------------------------- training gradients
 * The gradient of sum over rows and links of w (d - y)^2 / 2 with respect to every weight and
 * bias (w: per-output loss weights, 1 where none are given; the caller scales it to its
 * loss: RMSE's is this over sum(w) RMSE). One cotangent, w (d - y), goes back through each
 * head's tail; head j's feature takes the sum of those of
 * the outputs j..L-1 (feature passing), the backbone the sum over heads. Each layer's
 * weights take in^T g (g: the cotangent at its pre-activation) and its bias sum_rows g.
 * The layout of a gradient is its weights' (struct rndf_dense: w (heads, n_in, n_pad),
 * b (heads, n_pad)); padded columns hold values that mean nothing.
 */
struct rndf_grad { float *w, *b; };
struct rndf_grads {
    struct rndf_grad backbone[MAX_LAYERS];
    struct rndf_grad res1, res2, fc_in;
    struct rndf_grad tail[MAX_LAYERS];
};

/* dw[i, c] += sum_r in[r, i] g[r, c] for i < n_in, c < n_pad; db[c] += sum_r g[r, c] */
static void dense_wgrad(const float *in, const float *g, int rows, int ld, int n_in, int n_pad,
                        float *dw, float *db) {
    for (int c = 0; c < n_pad; c += VW) {
        vf sum = {0};
        for (int r = 0; r < rows; r++) sum += load(g + (size_t)r * ld + c);
        store(db + c, load(db + c) + sum);
    }
    int i = 0;
    for (; i + 4 <= n_in; i += 4) { /* four input columns x two vectors: 8 accumulators */
        int c = 0;
        for (; c + 2 * VW <= n_pad; c += 2 * VW) {
            vf a[4][2] = {{{0}}};
            for (int r = 0; r < rows; r++) {
                const float *x = in + (size_t)r * ld + i;
                vf g0 = load(g + (size_t)r * ld + c), g1 = load(g + (size_t)r * ld + c + VW);
                _Pragma("GCC unroll 4") for (int u = 0; u < 4; u++) {
                    a[u][0] = fmadd_scalar(g0, x[u], a[u][0]);
                    a[u][1] = fmadd_scalar(g1, x[u], a[u][1]);
                }
            }
            _Pragma("GCC unroll 4") for (int u = 0; u < 4; u++) {
                float *w = dw + (size_t)(i + u) * n_pad + c;
                store(w, load(w) + a[u][0]);
                store(w + VW, load(w + VW) + a[u][1]);
            }
        }
        for (; c < n_pad; c += VW) { /* four input columns x one vector */
            vf a0 = {0}, a1 = {0}, a2 = {0}, a3 = {0};
            for (int r = 0; r < rows; r++) {
                const float *x = in + (size_t)r * ld + i;
                vf gv = load(g + (size_t)r * ld + c);
                a0 = fmadd_scalar(gv, x[0], a0);
                a1 = fmadd_scalar(gv, x[1], a1);
                a2 = fmadd_scalar(gv, x[2], a2);
                a3 = fmadd_scalar(gv, x[3], a3);
            }
            float *w = dw + (size_t)i * n_pad + c;
            store(w, load(w) + a0);
            store(w + n_pad, load(w + n_pad) + a1);
            store(w + 2 * n_pad, load(w + 2 * n_pad) + a2);
            store(w + 3 * n_pad, load(w + 3 * n_pad) + a3);
        }
    }
    for (; i < n_in; i++)
        for (int c = 0; c < n_pad; c += VW) {
            vf a = {0};
            for (int r = 0; r < rows; r++) a = fmadd_scalar(load(g + (size_t)r * ld + c), in[(size_t)r * ld + i], a);
            float *w = dw + (size_t)i * n_pad + c;
            store(w, load(w) + a);
        }
}

/* layer d of head l (0 for the backbone): its weights' gradients from input x and cotangent g */
static void layer_wgrad(const struct rndf_dense *d, const struct rndf_grad *gr, int l, const float *x,
                        const float *g, int rows, int ld) {
    dense_wgrad(x, g, rows, ld, d->n_in, d->n_pad, gr->w + (size_t)l * d->n_in * d->n_pad,
                gr->b + (size_t)l * d->n_pad);
}

/* After forward_block (MODE_TRAIN layout, save = 1) of a block with outputs d (rows, L) and
   targets y (rows, L) and loss weights w (rows, L; NULL: all 1): accumulate the weights'
   gradients into *gr; returns sum w (d - y)^2. */
static double train_reverse_block(const struct rndf_net *net, int rows, const float *d, const float *y,
                                  const float *w, const struct rndf_grads *gr, float *work, int ld,
                                  const struct layout *lay) {
    const int m = net->n_joints, k = net->k, n_links = net->n_links;
    const int k_bb = k - ENCODING_TERMS * (m + 3), nt = net->n_tail, nb = net->n_backbone, kp = pad(k);
    float *rev[2] = {BUF(B_REV_A), BUF(B_REV_B)};
    double sse = 0.0;

    /* each head's tail, from the cotangent w (d - y) at its output to the one at H_l (g_h) */
    for (int l = 0; l < n_links; l++) {
        int saved = lay->head_dg + l * lay->per_head;
        float *g = rev[0];
        for (int r = 0; r < rows; r++) {
            size_t at = (size_t)r * n_links + l;
            float e = d[at] - y[at], we = w ? w[at] * e : e;
            sse += (double)we * e;
            memset(g + (size_t)r * ld, 0, PAD * sizeof(float));
            g[(size_t)r * ld] = we;
        }
        int cur = 0;
        for (int t = nt - 1; t >= 0; t--, cur ^= 1) {
            const float *x = BUF(t == 0 ? h_sum(lay, l) : tail_out(lay, l, t - 1));
            layer_wgrad(&net->tail[t], &gr->tail[t], l, x, rev[cur], rows, ld);
            if (t > 0)
                layer_rev(&net->tail[t], l, rev[cur], rows, ld, NULL, rev[cur ^ 1], EP_MUL, BUF(saved + 3 + t - 1));
            else
                layer_rev(&net->tail[0], l, rev[cur], rows, ld, NULL, BUF(lay->g_h + l), EP_LINEAR, NULL);
        }
    }
    /* feature passing: h_j feeds H_j .. H_(L-1), so its cotangent is the sum of theirs */
    const int h = net->fc_in.n_pad;
    for (int l = n_links - 2; l >= 0; l--) add_rows(BUF(lay->g_h + l), BUF(lay->g_h + l + 1), rows, ld, h);

    /* heads: fc_in, the residual block; g_f sums the cotangents at the feature f */
    float *g_f = BUF(lay->g_f), *c3 = rev[0], *c2 = rev[1], *c1 = BUF(B_REV_C);
    const float *feat = BUF(B_FEAT);
    memset(g_f, 0, lay->size * sizeof(float));
    for (int j = 0; j < n_links; j++) {
        int saved = lay->head_dg + j * lay->per_head;
        mul_rows(BUF(lay->g_h + j), 0, BUF(saved + 2), rows, ld, h, c3); /* at fc_in's output */
        layer_wgrad(&net->fc_in, &gr->fc_in, j, BUF(res_r(lay, j)), c3, rows, ld);
        layer_rev(&net->fc_in, j, c3, rows, ld, NULL, c2, EP_MUL, BUF(saved + 1)); /* at res2's */
        layer_wgrad(&net->res2, &gr->res2, j, BUF(res_a(lay, j)), c2, rows, ld);
        add_rows(g_f, c2, rows, ld, kp); /* the residual's identity path */
        layer_rev(&net->res2, j, c2, rows, ld, NULL, c1, EP_MUL, BUF(saved)); /* at res1's */
        layer_wgrad(&net->res1, &gr->res1, j, feat, c1, rows, ld);
        layer_rev(&net->res1, j, c1, rows, ld, g_f, g_f, EP_LINEAR, NULL);
    }

    /* the backbone: its output is f's first k_bb columns (the rest is the encoding) */
    mul_rows(g_f, 0, BUF(lay->bb_dg + nb - 1), rows, ld, net->backbone[nb - 1].n_pad, rev[0]);
    int cur = 0;
    for (int i = nb - 1; i >= 0; i--, cur ^= 1) {
        const float *x = i == 0 ? feat + k_bb : BUF(bb_out(lay, i - 1)); /* the encoding sits at k_bb */
        layer_wgrad(&net->backbone[i], &gr->backbone[i], 0, x, rev[cur], rows, ld);
        if (i > 0)
            layer_rev(&net->backbone[i], 0, rev[cur], rows, ld, NULL, rev[cur ^ 1], EP_MUL, BUF(lay->bb_dg + i - 1));
    }
    return sse;
}

/* 0 if d takes n_in inputs, with its padded widths as this file reads them, else -1 */
static int check_dense(const struct rndf_dense *d, int n_in) {
    return d->n_in == n_in && d->n_out >= 1 && d->n_pad == pad(d->n_out) && d->n_in_pad == pad(d->n_in) ? 0 : -1;
}

/* 0 if the layers chain as RNDF_TOPOLOGY has them, within the fixed limits; else -1 */
static int check(const struct rndf_net *net) {
    if (net->n_backbone < 1 || net->n_backbone > MAX_LAYERS || net->n_tail < 1 || net->n_tail > MAX_LAYERS)
        return -1;
    const int k = net->k, n_enc = ENCODING_TERMS * (net->n_joints + 3);
    if (net->n_joints < 0 || net->n_links < 1 || k <= n_enc) return -1; /* m = 0: a chain with no joints */
    int width = n_enc;
    for (int i = 0; i < net->n_backbone; i++) {
        if (check_dense(&net->backbone[i], width)) return -1;
        width = net->backbone[i].n_out;
    }
    if (width != k - n_enc) return -1; /* f = [backbone output, enc]: K values */
    if (check_dense(&net->res1, k) || check_dense(&net->res2, net->res1.n_out) || net->res2.n_out != k ||
        check_dense(&net->fc_in, k))
        return -1;
    width = net->fc_in.n_out;
    for (int t = 0; t < net->n_tail; t++) {
        if (check_dense(&net->tail[t], width)) return -1;
        width = net->tail[t].n_out;
    }
    if (width != 1) return -1; /* one output per head */
    if (row_stride(net) > MAX_WIDTH + VW) return -1;
    return 0;
}

/* ---------------------------------------------------------------- what this build was compiled for
 * Read by rndf/native.py at load (check_build): the constants above and the size and every
 * field offset of the structs it mirrors in ctypes, by name; and RNDF_TOPOLOGY. A build
 * whose account differs from the Python side's is refused there. */
struct layout_entry { const char *name; long value; };
#define SIZE_OF(s) {"sizeof " #s, (long)sizeof(struct s)}
#define OFFSET_OF(s, f) {#s "." #f, (long)offsetof(struct s, f)}
static const struct layout_entry layout_entries[] = {
    {"abi_version", RNDF_ABI_VERSION}, {"pad", PAD}, {"max_layers", MAX_LAYERS}, {"max_width", MAX_WIDTH},
    SIZE_OF(rndf_dense), OFFSET_OF(rndf_dense, n_in), OFFSET_OF(rndf_dense, n_out), OFFSET_OF(rndf_dense, n_pad),
    OFFSET_OF(rndf_dense, n_in_pad), OFFSET_OF(rndf_dense, w), OFFSET_OF(rndf_dense, b), OFFSET_OF(rndf_dense, wt),
    OFFSET_OF(rndf_dense, wb), OFFSET_OF(rndf_dense, wtb),
    SIZE_OF(rndf_net), OFFSET_OF(rndf_net, n_joints), OFFSET_OF(rndf_net, k), OFFSET_OF(rndf_net, n_links),
    OFFSET_OF(rndf_net, n_backbone), OFFSET_OF(rndf_net, backbone), OFFSET_OF(rndf_net, res1),
    OFFSET_OF(rndf_net, res2), OFFSET_OF(rndf_net, fc_in), OFFSET_OF(rndf_net, n_tail), OFFSET_OF(rndf_net, tail),
    OFFSET_OF(rndf_net, amx),
    SIZE_OF(rndf_grad), OFFSET_OF(rndf_grad, w), OFFSET_OF(rndf_grad, b),
    SIZE_OF(rndf_grads), OFFSET_OF(rndf_grads, backbone), OFFSET_OF(rndf_grads, res1), OFFSET_OF(rndf_grads, res2),
    OFFSET_OF(rndf_grads, fc_in), OFFSET_OF(rndf_grads, tail),
};
#undef SIZE_OF
#undef OFFSET_OF

int rndf_layout_count(void) { return (int)(sizeof layout_entries / sizeof layout_entries[0]); }
const char *rndf_layout_name(int i) { return i >= 0 && i < rndf_layout_count() ? layout_entries[i].name : NULL; }
long rndf_layout_value(int i) { return i >= 0 && i < rndf_layout_count() ? layout_entries[i].value : -1; }
const char *rndf_topology(void) { return RNDF_TOPOLOGY; }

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
    encode(q, m, p, m, rows, enc, ENCODING_TERMS * (m + 3));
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
    long q_stride;               /* floats between q's rows: m, or 0 (one row for all) */
    float *d, *dq, *dp;
    int64_t *link;               /* MODE_CLOSEST: each row's link, chosen (choose) or given */
    int choose;
    long rows;
    int mode;                    /* MODE_VALUES, MODE_JACOBIAN, MODE_TRAIN or MODE_CLOSEST */
    int block;                   /* rows per block */
    long n_blocks;
    atomic_long next_block;      /* the next block to take */
    atomic_int status;           /* 0, or the first error */
    /* MODE_TRAIN: targets and loss weights (rows, L; w may be NULL); each thread sums its
       blocks' gradients in its own work area, then adds them and its weighted squared errors
       to these under the lock */
    const float *y, *w;
    const struct rndf_grads *grads;
    double sse;
    pthread_mutex_t lock;
};

/* the dense layers of a network with the number of copies (heads) of each, in one order */
static int dense_layers(const struct rndf_net *net, const struct rndf_dense **layers, int *copies) {
    int n = 0;
    for (int i = 0; i < net->n_backbone; i++) layers[n] = &net->backbone[i], copies[n++] = 1;
    layers[n] = &net->res1, copies[n++] = net->n_links;
    layers[n] = &net->res2, copies[n++] = net->n_links;
    layers[n] = &net->fc_in, copies[n++] = net->n_links;
    for (int i = 0; i < net->n_tail; i++) layers[n] = &net->tail[i], copies[n++] = net->n_links;
    return n;
}

static struct rndf_grad *grad_of(struct rndf_grads *g, const struct rndf_net *net, int index) {
    if (index < net->n_backbone) return &g->backbone[index];
    index -= net->n_backbone;
    if (index < 3) return index == 0 ? &g->res1 : index == 1 ? &g->res2 : &g->fc_in;
    return &g->tail[index - 3];
}

/* Lay gradients out over base (NULL: only count); returns the floats they take. */
static size_t grads_view(const struct rndf_net *net, float *base, struct rndf_grads *g) {
    const struct rndf_dense *layers[2 * MAX_LAYERS + 3];
    int copies[2 * MAX_LAYERS + 3], n = dense_layers(net, layers, copies);
    size_t used = 0;
    for (int i = 0; i < n; i++) {
        size_t w = (size_t)copies[i] * layers[i]->n_in * layers[i]->n_pad, b = (size_t)copies[i] * layers[i]->n_pad;
        if (base) grad_of(g, net, i)->w = base + used, grad_of(g, net, i)->b = base + used + w;
        used += w + b;
    }
    return used;
}

/* out += mine, layer by layer */
static void grads_add(const struct rndf_net *net, const struct rndf_grads *out, struct rndf_grads *mine) {
    const struct rndf_dense *layers[2 * MAX_LAYERS + 3];
    int copies[2 * MAX_LAYERS + 3], n = dense_layers(net, layers, copies);
    for (int i = 0; i < n; i++) {
        const struct rndf_grad *o = grad_of((struct rndf_grads *)out, net, i), *g = grad_of(mine, net, i);
        size_t w = (size_t)copies[i] * layers[i]->n_in * layers[i]->n_pad, b = (size_t)copies[i] * layers[i]->n_pad;
        for (size_t j = 0; j < w; j++) o->w[j] += g->w[j];
        for (size_t j = 0; j < b; j++) o->b[j] += g->b[j];
    }
}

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
    struct layout layout = make_layout(net, block, ld, job->mode);
    size_t activations = (size_t)layout.count * layout.size;
    size_t gradients = job->mode == MODE_TRAIN ? grads_view(net, NULL, NULL) : 0;
#ifdef HAVE_AMX
    const int use_amx = net->amx && job->mode != MODE_TRAIN; /* training: float32 FMAs */
    size_t amx_floats = use_amx ? amx_scratch_floats(ld) : 0;
#else
    size_t amx_floats = 0;
#endif
    float *work = work_area(activations + gradients + amx_floats);
    if (!work) {
        int none = 0;
        atomic_compare_exchange_strong(&job->status, &none, -2);
        return;
    }
    const struct amx_scratch *amx = NULL;
#ifdef HAVE_AMX
    struct amx_scratch scratch;
    if (use_amx) {
        scratch = amx_scratch_at(work + activations + gradients, ld);
        amx = &scratch;
        amx_begin();
    }
#endif
    struct rndf_grads mine;
    if (gradients) {
        grads_view(net, work + activations, &mine);
        memset(work + activations, 0, gradients * sizeof(float));
    }
    double sse = 0.0;
    long b, taken = 0;
    while ((b = atomic_fetch_add(&job->next_block, 1)) < job->n_blocks) {
        long r0 = b * block;
        int br = job->rows - r0 < block ? (int)(job->rows - r0) : block;
        float *d = job->d + r0 * n_links;
        forward_block(net, job->q + r0 * job->q_stride, job->q_stride, job->p + r0 * 3, br, d, work, ld, &layout,
                      job->mode != MODE_VALUES, amx);
        if (job->mode == MODE_JACOBIAN)
            reverse_block(net, br, job->dq ? job->dq + r0 * n_links * m : NULL,
                          job->dp ? job->dp + r0 * n_links * 3 : NULL, work, ld, &layout, amx);
        else if (job->mode == MODE_CLOSEST) {
            int64_t *link = job->link + r0;
            if (job->choose) closest_links(d, br, n_links, link);
            int valid = 1;
            for (int r = 0; r < br; r++) valid &= link[r] >= 0 && link[r] < n_links;
            if (!valid) {
                int none = 0;
                atomic_compare_exchange_strong(&job->status, &none, -1);
                continue;
            }
            closest_reverse_block(net, br, link, job->dq ? job->dq + r0 * m : NULL, job->dp ? job->dp + r0 * 3 : NULL,
                                  work, ld, &layout, amx);
        }
        else if (job->mode == MODE_TRAIN)
            sse += train_reverse_block(net, br, d, job->y + r0 * n_links, job->w ? job->w + r0 * n_links : NULL,
                                       &mine, work, ld, &layout);
        taken++;
    }
#ifdef HAVE_AMX
    if (use_amx) amx_end();
#endif
    if (gradients && taken) {
        pthread_mutex_lock(&job->lock);
        grads_add(net, job->grads, &mine);
        job->sse += sse;
        pthread_mutex_unlock(&job->lock);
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

static int post(struct job *job, int n_threads) {
    if (check(job->net)) return -1;
    if (job->rows <= 0) return 0;
    job->block = job->mode == MODE_VALUES ? BLOCK_ROWS : JAC_BLOCK_ROWS;
    job->n_blocks = (job->rows + job->block - 1) / job->block;
    atomic_init(&job->next_block, 0);
    atomic_init(&job->status, 0);
    return run_job(job, n_threads);
}

/* d (rows, L) for q (rows, m) and p (rows, 3), all float32 row-major, on the calling
   thread and up to n_threads - 1 pool threads. q_stride: floats from one row of q to the
   next, m, or 0 where one configuration q[0] goes with every point (a cloud: no copy of it
   per row). Returns 0; -1 if the network does not fit the fixed limits or q_stride is
   negative, -2 if out of memory. */
int rndf_forward(const struct rndf_net *net, const float *q, long q_stride, const float *p, long rows, float *d,
                 int n_threads) {
    if (q_stride < 0) return -1;
    struct job job = {.net = net, .q = q, .q_stride = q_stride, .p = p, .d = d, .rows = rows, .mode = MODE_VALUES};
    return post(&job, n_threads);
}

/* d (rows, L), dd/dq (rows, L, m) and dd/dp (rows, L, 3); dq or dp may be NULL. q_stride,
   threads and return value as rndf_forward. */
int rndf_jacobian(const struct rndf_net *net, const float *q, long q_stride, const float *p, long rows, float *d,
                  float *dq, float *dp, int n_threads) {
    if (q_stride < 0) return -1;
    struct job job = {.net = net, .q = q, .q_stride = q_stride, .p = p, .d = d, .dq = dq, .dp = dp, .rows = rows,
                      .mode = MODE_JACOBIAN};
    return post(&job, n_threads);
}

/* d (rows, L) and one link's derivatives per row: link (rows,) the first link of each row's
   smallest distance when choose (written), else the links to take (read, each in [0, L));
   dq (rows, m) = dd_link/dq and dp (rows, 3) = dd_link/dp, either may be NULL. q_stride and
   threads as rndf_forward; returns 0, -1 as rndf_forward or for a given link out of range,
   -2 if out of memory. */
int rndf_closest_gradient(const struct rndf_net *net, const float *q, long q_stride, const float *p, long rows,
                          float *d, int64_t *link, int choose, float *dq, float *dp, int n_threads) {
    if (q_stride < 0 || !link) return -1;
    struct job job = {.net = net, .q = q, .q_stride = q_stride, .p = p, .d = d, .dq = dq, .dp = dp, .link = link,
                      .choose = choose, .rows = rows, .mode = MODE_CLOSEST};
    return post(&job, n_threads);
}

/* Training: d (rows, L) as rndf_forward, and the gradient of sum w (d - y)^2 / 2 over rows
   and links (y: targets (rows, L); w: loss weights (rows, L), or NULL for all 1) added into
   *grads (the caller zeroes it; laid out as the weights, see struct rndf_grads); *sse =
   sum w (d - y)^2. Threads and return value as rndf_forward; the sums over threads make
   the last float bits depend on their number. */
int rndf_train_gradients(const struct rndf_net *net, const float *q, const float *p, const float *y,
                         const float *w, long rows, float *d, const struct rndf_grads *grads, double *sse,
                         int n_threads) {
    struct job job = {.net = net, .q = q, .q_stride = net->n_joints, .p = p, .d = d, .rows = rows, .mode = MODE_TRAIN, .y = y,
                      .w = w, .grads = grads, .sse = 0.0};
    pthread_mutex_init(&job.lock, NULL);
    int status = post(&job, n_threads);
    pthread_mutex_destroy(&job.lock);
    *sse = job.sse;
    return status;
}
