/* The proposals' ego-motion residuals (drisf_ros/cues/proposals.py, _ego_residuals) in one pass
 * over the pixels (CPU, float32); and, at the end, two integer passes over a label map: the
 * components' statistics (the proposals' segments, the solve's object boxes) and the pixels per id
 * (the solve's pixel counts).
 *
 * The eager version streams ~30 full-size intermediates (~40 ms a pair at 1226 x 370 on one
 * core); here each pixel's prediction and both residuals stay in registers. Compiled without
 * -ffast-math (below), which would assume the NaN and infinite projections away; with
 * fused_energies.c by fused.py.
 */

#pragma GCC optimize("no-fast-math")

#include <float.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#if defined(__AVX512F__)
#include <immintrin.h>
#endif

/* Nearest pixel index of a coordinate as torch's round().clamp(0, n - 1).long() (half to even). */
static int64_t nearest(float x, int64_t n) {
    float r = rintf(x);
    if (!(r >= 0.0f)) r = 0.0f; /* NaN too */
    if (r > (float)(n - 1)) r = (float)(n - 1);
    return (int64_t)r;
}

/* For every pixel (u, v) with t0 point X0 (h, w, 3) and measured flow (h, w, 2), the static world
 * moved by ego = [R | t] (12, row-major) predicts X' = R X0 + t, z' = max(z, 0.1), and the pixel
 * pi(X'). flow_res = |pi(X') - p - flow|; disp_res = |fxb / z' - D1(q)| at the nearest pixel q of
 * p + flow where V1(q), else 0. Where X' lands (nearest pixel e of pi(X'), inside the image) on a t1
 * disparity more than hidden_px nearer than fxb / z', the point is hidden at t1 and both are 0.
 * NaN residuals are 0 and infinite ones the largest float. d1 (h, w); v1 (h, w) 0/1. */
typedef struct {
    int64_t h, w;
    const float *x0, *flow, *d1;
    const uint8_t *v1;
    const float *ego;
    float fx, fy, cx, cy, fxb, hidden_px;
    float *flow_res, *disp_res;
} Residuals;

/* Pixel (x, y)'s two residuals. (The multiply-adds: gcc contracts these sums as
 * fma(e2, X2, fma(e0, X0, e1 X1)) + e3; the vector code below writes that out.) */
static void residual_at(const Residuals *r, int64_t x, int64_t y) {
    const int64_t h = r->h, w = r->w;
    const float *ego = r->ego;
    const int64_t p = y * w + x;
    const float *X = r->x0 + 3 * p;
    const float xp = ego[0] * X[0] + ego[1] * X[1] + ego[2] * X[2] + ego[3];
    const float yp = ego[4] * X[0] + ego[5] * X[1] + ego[6] * X[2] + ego[7];
    const float zp = ego[8] * X[0] + ego[9] * X[1] + ego[10] * X[2] + ego[11];
    const float z = zp > 0.1f ? zp : 0.1f;
    const float pu = r->fx * xp / z + r->cx, pv = r->fy * yp / z + r->cy;
    const float fu = r->flow[2 * p], fv = r->flow[2 * p + 1];
    float fr = hypotf(pu - (float)x - fu, pv - (float)y - fv);
    const int64_t q = nearest((float)y + fv, h) * w + nearest((float)x + fu, w);
    float dr = r->v1[q] ? fabsf(r->fxb / z - r->d1[q]) : 0.0f;
    /* torch: nan_to_num(pu, -1).round().long(), in the image or not */
    const float eu = isnan(pu) ? -1.0f : rintf(pu), ev = isnan(pv) ? -1.0f : rintf(pv);
    if (eu >= 0.0f && eu < (float)w && ev >= 0.0f && ev < (float)h) {
        const int64_t e = (int64_t)ev * w + (int64_t)eu;
        if (r->v1[e] && r->d1[e] - r->fxb / z > r->hidden_px) fr = dr = 0.0f;
    }
    /* torch's nan_to_num(0): NaN -> 0, inf -> the largest float */
    r->flow_res[p] = isnan(fr) ? 0.0f : (isinf(fr) ? FLT_MAX : fr);
    r->disp_res[p] = isnan(dr) ? 0.0f : (isinf(dr) ? FLT_MAX : dr);
}

#if defined(__AVX512F__)
/* nearest() on sixteen lanes: rint, NaN and below 0 -> 0, above n - 1 -> n - 1. */
static __m512i nearest16(__m512 x, float top) {
    __m512 r = _mm512_roundscale_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    r = _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(r, _mm512_setzero_ps(), _CMP_GE_OQ), r);
    r = _mm512_mask_mov_ps(r, _mm512_cmp_ps_mask(r, _mm512_set1_ps(top), _CMP_GT_OQ), _mm512_set1_ps(top));
    return _mm512_cvttps_epi32(r);
}

/* glibc's hypotf on sixteen lanes: (float) sqrt((double) a * a + (double) b * b) (a * a is exact
 * in double, so a fused multiply-add gives the same sum), +inf where either is infinite. */
static __m512 hypot16(__m512 a, __m512 b) {
    const __m256 a_lo = _mm512_castps512_ps256(a), b_lo = _mm512_castps512_ps256(b);
    const __m256 a_hi = _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(a), 1));
    const __m256 b_hi = _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(b), 1));
    const __m512d al = _mm512_cvtps_pd(a_lo), bl = _mm512_cvtps_pd(b_lo), ah = _mm512_cvtps_pd(a_hi),
                  bh = _mm512_cvtps_pd(b_hi);
    const __m256 lo = _mm512_cvtpd_ps(_mm512_sqrt_pd(_mm512_add_pd(_mm512_mul_pd(al, al), _mm512_mul_pd(bl, bl))));
    const __m256 hi = _mm512_cvtpd_ps(_mm512_sqrt_pd(_mm512_add_pd(_mm512_mul_pd(ah, ah), _mm512_mul_pd(bh, bh))));
    __m512 out = _mm512_castpd_ps(_mm512_insertf64x4(_mm512_castps_pd(_mm512_castps256_ps512(lo)), _mm256_castps_pd(hi), 1));
    const __m512 inf = _mm512_set1_ps(INFINITY);
    const __mmask16 infinite = _mm512_cmp_ps_mask(_mm512_abs_ps(a), inf, _CMP_EQ_OQ) |
                               _mm512_cmp_ps_mask(_mm512_abs_ps(b), inf, _CMP_EQ_OQ);
    return _mm512_mask_mov_ps(out, infinite, inf);
}

/* Whether the sixteen flags from w are all 0. */
static int none_wanted16(const uint8_t *w) {
    return _mm_testz_si128(_mm_loadu_si128((const __m128i *)w), _mm_set1_epi8(-1));
}

/* NaN -> 0, +inf -> the largest float (the residuals are >= 0 or NaN). */
static __m512 finite16(__m512 v) {
    v = _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(v, v, _CMP_ORD_Q), v);
    return _mm512_mask_mov_ps(v, _mm512_cmp_ps_mask(v, _mm512_set1_ps(INFINITY), _CMP_EQ_OQ), _mm512_set1_ps(FLT_MAX));
}

/* Pixels x .. x + 15 of row y; 0 where one of their t1 lookups falls in the image's last three
 * pixels (a 4-byte read of V1 there could pass its end): residual_at does those. */
static int residuals16(const Residuals *r, int64_t x, int64_t y) {
    const int64_t w = r->w, p = y * w + x;
    const float *ego = r->ego;
    const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const __m512i three = _mm512_mullo_epi32(lane, _mm512_set1_epi32(3));
    const float *X = r->x0 + 3 * p;
    const __m512 X0 = _mm512_i32gather_ps(three, X, 4);
    const __m512 X1 = _mm512_i32gather_ps(_mm512_add_epi32(three, _mm512_set1_epi32(1)), X, 4);
    const __m512 X2 = _mm512_i32gather_ps(_mm512_add_epi32(three, _mm512_set1_epi32(2)), X, 4);
#define ROW(k) _mm512_add_ps(_mm512_fmadd_ps(_mm512_set1_ps(ego[k + 2]), X2, _mm512_fmadd_ps(_mm512_set1_ps(ego[k]), X0, \
                         _mm512_mul_ps(_mm512_set1_ps(ego[k + 1]), X1))), _mm512_set1_ps(ego[k + 3]))
    const __m512 xp = ROW(0), yp = ROW(4), zp = ROW(8);
#undef ROW
    const __m512 near = _mm512_set1_ps(0.1f);
    const __m512 z = _mm512_mask_mov_ps(near, _mm512_cmp_ps_mask(zp, near, _CMP_GT_OQ), zp);
    const __m512 pu = _mm512_add_ps(_mm512_div_ps(_mm512_mul_ps(_mm512_set1_ps(r->fx), xp), z), _mm512_set1_ps(r->cx));
    const __m512 pv = _mm512_add_ps(_mm512_div_ps(_mm512_mul_ps(_mm512_set1_ps(r->fy), yp), z), _mm512_set1_ps(r->cy));
    const __m512 a = _mm512_loadu_ps(r->flow + 2 * p), b = _mm512_loadu_ps(r->flow + 2 * p + 16);
    const __m512i even = _mm512_mullo_epi32(lane, _mm512_set1_epi32(2));
    const __m512 fu = _mm512_permutex2var_ps(a, even, b);
    const __m512 fv = _mm512_permutex2var_ps(a, _mm512_add_epi32(even, _mm512_set1_epi32(1)), b);
    const __m512 xs = _mm512_add_ps(_mm512_cvtepi32_ps(lane), _mm512_set1_ps((float)x)); /* exact: x < 2^24 */
    const __m512 ys = _mm512_set1_ps((float)y);
    __m512 fr = hypot16(_mm512_sub_ps(_mm512_sub_ps(pu, xs), fu), _mm512_sub_ps(_mm512_sub_ps(pv, ys), fv));
    const __m512i q = _mm512_add_epi32(_mm512_mullo_epi32(nearest16(_mm512_add_ps(ys, fv), (float)(r->h - 1)),
                                                          _mm512_set1_epi32((int)w)),
                                       nearest16(_mm512_add_ps(xs, fu), (float)(w - 1)));
    /* torch: nan_to_num(pu, -1).round().long(), in the image or not */
    const __m512 minus1 = _mm512_set1_ps(-1.0f), zero = _mm512_setzero_ps();
    const __m512 eu = _mm512_mask_mov_ps(minus1, _mm512_cmp_ps_mask(pu, pu, _CMP_ORD_Q),
                                         _mm512_roundscale_ps(pu, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
    const __m512 ev = _mm512_mask_mov_ps(minus1, _mm512_cmp_ps_mask(pv, pv, _CMP_ORD_Q),
                                         _mm512_roundscale_ps(pv, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
    const __mmask16 inside = _mm512_cmp_ps_mask(eu, zero, _CMP_GE_OQ) & _mm512_cmp_ps_mask(eu, _mm512_set1_ps((float)w), _CMP_LT_OQ) &
                             _mm512_cmp_ps_mask(ev, zero, _CMP_GE_OQ) & _mm512_cmp_ps_mask(ev, _mm512_set1_ps((float)r->h), _CMP_LT_OQ);
    const __m512i e = _mm512_maskz_add_epi32(inside, _mm512_mullo_epi32(_mm512_cvttps_epi32(ev), _mm512_set1_epi32((int)w)),
                                             _mm512_cvttps_epi32(eu));
    const __m512i last = _mm512_set1_epi32((int)(r->h * w - 4));
    if (_mm512_cmp_epi32_mask(q, last, _MM_CMPINT_GT) | _mm512_mask_cmp_epi32_mask(inside, e, last, _MM_CMPINT_GT)) return 0;
    const __m512i byte = _mm512_set1_epi32(0xFF);
    const __mmask16 v1q = _mm512_test_epi32_mask(_mm512_and_si512(_mm512_i32gather_epi32(q, r->v1, 1), byte), byte);
    const __m512 fxb_z = _mm512_div_ps(_mm512_set1_ps(r->fxb), z);
    const __m512 d1q = _mm512_mask_i32gather_ps(zero, v1q, q, r->d1, 4);
    __m512 dr = _mm512_maskz_mov_ps(v1q, _mm512_abs_ps(_mm512_sub_ps(fxb_z, d1q)));
    const __mmask16 v1e = inside & _mm512_mask_test_epi32_mask(inside, _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), inside, e, r->v1, 1), byte);
    const __m512 d1e = _mm512_mask_i32gather_ps(zero, v1e, e, r->d1, 4);
    const __mmask16 hidden = v1e & _mm512_cmp_ps_mask(_mm512_sub_ps(d1e, fxb_z), _mm512_set1_ps(r->hidden_px), _CMP_GT_OQ);
    fr = _mm512_mask_mov_ps(fr, hidden, zero);
    dr = _mm512_mask_mov_ps(dr, hidden, zero);
    _mm512_storeu_ps(r->flow_res + p, finite16(fr));
    _mm512_storeu_ps(r->disp_res + p, finite16(dr));
    return 1;
}
#endif

/* Both residuals 0 at pixels x .. x + n - 1 of row y where wanted is 0. */
static void unwanted_zero(const Residuals *r, const uint8_t *wanted, int64_t x, int64_t y, int64_t n) {
    const int64_t p = y * r->w + x;
    for (int64_t k = 0; k < n; ++k)
        if (!wanted[p + k]) r->flow_res[p + k] = r->disp_res[p + k] = 0.0f;
}

/* wanted (h, w) 0/1 or NULL: the residuals only where it is 1 (0 elsewhere; a run of sixteen
 * unwanted pixels is not computed at all). */
void drisf_ego_residuals(int64_t h, int64_t w, const float *x0, const float *flow, const float *d1, const uint8_t *v1,
                         const uint8_t *wanted, const float *ego, double fx_, double fy_, double cx_, double cy_,
                         double fxb_, double hidden_px_, float *flow_res, float *disp_res, int n_threads) {
    const Residuals r = {h, w, x0, flow, d1, v1, ego, (float)fx_, (float)fy_, (float)cx_, (float)cy_, (float)fxb_,
                         (float)hidden_px_, flow_res, disp_res};
#if defined(__AVX512F__)
    const int wide = h * w < ((int64_t)1 << 30); /* 32-bit pixel indices */
#endif
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t y = 0; y < h; ++y) {
        int64_t x = 0;
#if defined(__AVX512F__)
        if (wide) {
            for (; x + 16 <= w; x += 16) {
                if (wanted != NULL && none_wanted16(wanted + y * w + x)) {
                    for (int64_t k = y * w + x; k < y * w + x + 16; ++k) flow_res[k] = disp_res[k] = 0.0f;
                    continue;
                }
                if (!residuals16(&r, x, y)) {
                    for (int64_t k = x; k < x + 16; ++k) residual_at(&r, k, y);
                }
                if (wanted != NULL) unwanted_zero(&r, wanted, x, y, 16);
            }
        }
#endif
        for (; x < w; ++x) {
            if (wanted != NULL && !wanted[y * w + x]) {
                flow_res[y * w + x] = disp_res[y * w + x] = 0.0f;
                continue;
            }
            residual_at(&r, x, y);
        }
    }
}

/* The statistics OpenCV's connectedComponentsWithStats gives labels 1 .. n - 1 of an (h, w) label
 * image (its CC_STAT_* order: left, top, width, height, area), for the proposals' segments and the
 * solve's object boxes. OpenCV's statistics pass costs ~6x its labelling (~3 ms against ~0.5 on a
 * KITTI image here); this one updates a label once per run of it along a row. Other values (0,
 * negative, n or more) are not counted; row 0 is left as it is. */
#define COMPONENT_STATS(NAME, LABEL)                                                                   \
    void NAME(int64_t h, int64_t w, const LABEL *labels, int64_t n, int32_t *stats) {                 \
        for (int64_t l = 1; l < n; ++l) {                                                              \
            int32_t *s = stats + l * 5;                                                                \
            s[0] = s[1] = INT32_MAX; /* left, top */                                                   \
            s[2] = s[3] = -1;        /* right, bottom until the end */                                 \
            s[4] = 0;                                                                                  \
        }                                                                                              \
        for (int64_t y = 0; y < h; ++y) {                                                              \
            const LABEL *row = labels + y * w;                                                         \
            int64_t x = 0;                                                                             \
            while (x < w) {                                                                            \
                const LABEL l = row[x];                                                                \
                const int64_t start = x;                                                               \
                while (x < w && row[x] == l) ++x;                                                      \
                if (l <= 0 || l >= n) continue;                                                        \
                int32_t *s = stats + (int64_t)l * 5;                                                   \
                if (start < s[0]) s[0] = (int32_t)start;                                               \
                if (y < s[1]) s[1] = (int32_t)y;                                                       \
                if (x - 1 > s[2]) s[2] = (int32_t)(x - 1);                                             \
                s[3] = (int32_t)y; /* rows come in order */                                            \
                s[4] += (int32_t)(x - start);                                                          \
            }                                                                                          \
        }                                                                                              \
        for (int64_t l = 1; l < n; ++l) {                                                              \
            int32_t *s = stats + l * 5;                                                                \
            s[2] = s[2] - s[0] + 1;                                                                    \
            s[3] = s[3] - s[1] + 1;                                                                    \
        }                                                                                              \
    }

COMPONENT_STATS(drisf_component_stats, int32_t)
COMPONENT_STATS(drisf_component_stats64, int64_t)

#undef COMPONENT_STATS

/* How many of the n pixels where ``where`` (0/1) hold each id lo .. lo + span - 1 of ``ids``
 * (int64): counts (span + 1), the last a bin for every other id (solver._pixel_counts). */
void drisf_id_counts(int64_t n, const int64_t *ids, const uint8_t *where, int64_t lo, int64_t span, int64_t *counts) {
    for (int64_t s = 0; s <= span; ++s) counts[s] = 0;
    for (int64_t p = 0; p < n; ++p) {
        const uint64_t at = (uint64_t)(ids[p] - lo); /* ids below lo wrap to large values */
        counts[at < (uint64_t)span ? (int64_t)at : span] += where[p] != 0;
    }
}
