/* RNDF values on the CPU in one pass: float32, every layer of a block of rows in cache.
 *
 * Built and loaded by rndf/native.py (plain C99, no Python or torch headers; compiled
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
 */
#include <math.h>
#include <stddef.h>
#include <stdlib.h>
#include <stdint.h>
#include <string.h>
#ifdef __AVX512F__
#include <immintrin.h>
#endif

#define VW 16          /* floats per vector tile (one AVX-512 register, two AVX2) */
#define TILE_ROWS 8    /* rows that share one load of a weight row */
#define BLOCK_ROWS 64  /* rows that go through the whole network together */
#define MAX_LAYERS 8
#define MAX_WIDTH 1024 /* widest activation */
#define N_BUFFERS 6

#define RNDF_ABI_VERSION 1

struct rndf_dense {
    int n_in;           /* true input width */
    int n_out;          /* true output width */
    int n_pad;          /* n_out rounded up to a multiple of VW */
    const float *w;     /* (n_in, n_pad) row-major; for heads: L such matrices back to back */
    const float *b;     /* (n_pad); for heads: (L, n_pad) */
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
 * gelu(x) = x/2 (1 + erf(x / sqrt 2)); erf from Abramowitz & Stegun 7.1.26 (absolute error
 * below 1.5e-7) with a polynomial exp, branch-free on whole vectors.
 */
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

static inline vf reciprocal(vf x) { /* 1 / x for x >= 1 */
#if defined(__AVX512F__) && VW == 16
    vf r = (vf)_mm512_rcp14_ps((__m512)x); /* 14 bits, then one Newton step: about 1 ulp */
    return r * fmadd(-x, r, splat(2.0f));
#else
    return 1.0f / x;
#endif
}

static inline vf gelu(vf x) {
    const vi sign_bit = (vi){0} + (int32_t)0x80000000;
    vi xi = (vi)x;
    vf z = (vf)(xi & ~sign_bit) * 0.70710678118654752f; /* |x| / sqrt 2 */
    vf t = reciprocal(fmadd(z, splat(0.3275911f), splat(1.0f)));
    vf poly = fmadd(t, splat(1.061405429f), splat(-1.453152027f));
    poly = fmadd(poly, t, splat(1.421413741f));
    poly = fmadd(poly, t, splat(-0.284496736f));
    poly = fmadd(poly, t, splat(0.254829592f));
    poly = poly * t;
    vf erf_abs = fmadd(-poly, exp_neg(-z * z), splat(1.0f));
    vf erf_x = (vf)((vi)erf_abs | (xi & sign_bit)); /* erf is odd */
    return fmadd(x, erf_x, x) * 0.5f; /* x/2 (1 + erf) */
}

static int pad(int n) { return (n + VW - 1) / VW * VW; }

/* ---------------------------------------------------------------- dense layers
 * out[r, :n_pad] = in[r, :n_in] W + b (+ add[r, :n_pad]) for r < rows, then GELU if asked.
 * in, add, out: row strides ld_in, ld_add, ld_out (floats). A tile is TILE_ROWS rows x
 * two vectors of columns (16 accumulators), or one vector where n_pad is odd in vectors.
 */
#define DENSE_TILE(NV)                                                                        \
    do {                                                                                      \
        vf acc[TILE_ROWS][NV];                                                                \
        _Pragma("GCC unroll 8") for (int r = 0; r < TILE_ROWS; r++)                           \
            _Pragma("GCC unroll 2") for (int v = 0; v < NV; v++) acc[r][v] = (vf){0};         \
        for (int i = 0; i < n_in; i++) {                                                      \
            const float *wr = w + (size_t)i * n_pad + c0;                                     \
            vf wv[NV];                                                                        \
            _Pragma("GCC unroll 2") for (int v = 0; v < NV; v++) wv[v] = load(wr + v * VW);   \
            _Pragma("GCC unroll 8") for (int r = 0; r < TILE_ROWS; r++) {                     \
                float a = in[(size_t)(r0 + (r < tr ? r : 0)) * ld_in + i];                    \
                _Pragma("GCC unroll 2") for (int v = 0; v < NV; v++) acc[r][v] = fmadd_scalar(wv[v], a, acc[r][v]); \
            }                                                                                 \
        }                                                                                     \
        _Pragma("GCC unroll 8") for (int r = 0; r < TILE_ROWS; r++) {                         \
            if (r >= tr) break;                                                               \
            float *o = out + (size_t)(r0 + r) * ld_out + c0;                                  \
            const float *ad = add ? add + (size_t)(r0 + r) * ld_add + c0 : NULL;              \
            _Pragma("GCC unroll 2") for (int v = 0; v < NV; v++) {                            \
                vf y = acc[r][v] + load(b + c0 + v * VW);                                     \
                if (ad) y += load(ad + v * VW);                                               \
                store(o + v * VW, apply_gelu ? gelu(y) : y);                                  \
            }                                                                                 \
        }                                                                                     \
    } while (0)

static void dense(const float *in, int ld_in, int rows, const float *w, const float *b,
                  int n_in, int n_pad, const float *add, int ld_add, float *out, int ld_out,
                  int apply_gelu) {
    for (int r0 = 0; r0 < rows; r0 += TILE_ROWS) {
        int tr = rows - r0 < TILE_ROWS ? rows - r0 : TILE_ROWS;
        int c0 = 0;
        for (; c0 + 2 * VW <= n_pad; c0 += 2 * VW) DENSE_TILE(2);
        for (; c0 < n_pad; c0 += VW) DENSE_TILE(1);
    }
}

/* Row stride of the activation buffers: the widest padded activation plus one vector, so
   that successive rows do not fall on the same cache sets (a power-of-two stride would). */
static int row_stride(const struct rndf_net *net) {
    int widest = net->k;
    for (int i = 0; i < net->n_backbone; i++) widest = widest > net->backbone[i].n_pad ? widest : net->backbone[i].n_pad;
    const struct rndf_dense *heads[3] = {&net->res1, &net->res2, &net->fc_in};
    for (int i = 0; i < 3; i++) widest = widest > heads[i]->n_pad ? widest : heads[i]->n_pad;
    for (int i = 0; i < net->n_tail; i++) widest = widest > net->tail[i].n_pad ? widest : net->tail[i].n_pad;
    return pad(widest) + VW;
}

/* One block of rows (rows <= BLOCK_ROWS) through the whole network; work holds
   N_BUFFERS buffers of BLOCK_ROWS x ld floats. */
static void forward_block(const struct rndf_net *net, const float *q, const float *p, int rows,
                          float *out, float *work, int ld) {
    const size_t size = (size_t)BLOCK_ROWS * ld;
    float *buf_a = work, *buf_b = work + size, *feat = work + 2 * size, *h_sum = work + 3 * size;
    float *res_a = work + 4 * size, *res_r = work + 5 * size;
    const int m = net->n_joints, n = m + 3, k = net->k, n_links = net->n_links;
    const int n_enc = 3 * n, k_bb = k - n_enc;

    /* f = [backbone(enc), enc]; the encoding goes in at column k_bb and is read there */
    float *enc = feat + k_bb;
    for (int r = 0; r < rows; r++) {
        float *e = enc + (size_t)r * ld;
        for (int j = 0; j < m; j++) e[j] = q[(size_t)r * m + j];
        for (int j = 0; j < 3; j++) e[m + j] = p[(size_t)r * 3 + j];
        for (int j = 0; j < n; j++) {
            e[n + j] = sinf(e[j]); /* scalar: 20 values a row */
            e[2 * n + j] = cosf(e[j]);
        }
    }
    const float *src = enc;
    float *dst = buf_a;
    for (int layer = 0; layer < net->n_backbone; layer++) {
        const struct rndf_dense *d = &net->backbone[layer];
        dense(src, ld, rows, d->w, d->b, d->n_in, d->n_pad, NULL, 0, dst, ld, 1);
        src = dst;
        dst = dst == buf_a ? buf_b : buf_a;
    }
    for (int r = 0; r < rows; r++) memcpy(feat + (size_t)r * ld, src + (size_t)r * ld, k_bb * sizeof(float));

    const int h = net->fc_in.n_out;
    for (int l = 0; l < n_links; l++) {
        const struct rndf_dense *d1 = &net->res1, *d2 = &net->res2, *di = &net->fc_in;
        dense(feat, ld, rows, d1->w + (size_t)l * d1->n_in * d1->n_pad, d1->b + (size_t)l * d1->n_pad,
              d1->n_in, d1->n_pad, NULL, 0, res_a, ld, 1);
        dense(res_a, ld, rows, d2->w + (size_t)l * d2->n_in * d2->n_pad, d2->b + (size_t)l * d2->n_pad,
              d2->n_in, d2->n_pad, feat, ld, res_r, ld, 1);
        float *hl = l == 0 ? h_sum : buf_a;
        dense(res_r, ld, rows, di->w + (size_t)l * di->n_in * di->n_pad, di->b + (size_t)l * di->n_pad,
              di->n_in, di->n_pad, NULL, 0, hl, ld, 1);
        if (l > 0)
            for (int r = 0; r < rows; r++) {
                float *s = h_sum + (size_t)r * ld;
                const float *x = buf_a + (size_t)r * ld;
#pragma omp simd
                for (int c = 0; c < h; c++) s[c] += x[c];
            }
        src = h_sum;
        dst = buf_b;
        for (int layer = 0; layer < net->n_tail; layer++) {
            const struct rndf_dense *d = &net->tail[layer];
            int last = layer == net->n_tail - 1;
            dense(src, ld, rows, d->w + (size_t)l * d->n_in * d->n_pad, d->b + (size_t)l * d->n_pad,
                  d->n_in, d->n_pad, NULL, 0, dst, ld, !last);
            src = dst;
            dst = dst == buf_b ? res_a : buf_b;
        }
        for (int r = 0; r < rows; r++) out[(size_t)r * n_links + l] = src[(size_t)r * ld];
    }
}

/* d (rows, L) for q (rows, m) and p (rows, 3), all float32 row-major. Returns 0, or -1
   if the network does not fit the fixed buffers (checked on the Python side too). */
/* gelu over n floats (n a multiple of VW); for the tests */
void rndf_gelu(const float *x, float *y, long n) {
    for (long i = 0; i + VW <= n; i += VW) store(y + i, gelu(load(x + i)));
}

int rndf_forward(const struct rndf_net *net, const float *q, const float *p, long rows, float *out) {
    if (net->n_backbone > MAX_LAYERS || net->n_tail > MAX_LAYERS || net->k > MAX_WIDTH) return -1;
    const int ld = row_stride(net);
    float *work = aligned_alloc(64, (size_t)N_BUFFERS * BLOCK_ROWS * ld * sizeof(float));
    if (!work) return -2;
    for (long r0 = 0; r0 < rows; r0 += BLOCK_ROWS) {
        int br = rows - r0 < BLOCK_ROWS ? (int)(rows - r0) : BLOCK_ROWS;
        forward_block(net, q + r0 * net->n_joints, p + r0 * 3, br, out + r0 * net->n_links, work, ld);
    }
    free(work);
    return 0;
}
