/* OpenCV's semi-global block matching in its three-way mode (StereoSGBM, MODE_SGBM_3WAY), on
 * 512- or 256-bit vectors, for drisf_ros/cues/stereo.py (SGBMStereo).
 *
 * The OpenCV wheels build their stereo module for the baseline SSE3 only, so StereoSGBM runs on
 * 8 int16 lanes (~65 ms for one 1226 x 370 map with 128 disparities on this project's CPU). This
 * is the same algorithm, operation by operation, on 32 lanes (AVX-512BW; ~38 ms) or 16 (AVX2;
 * ~41 ms with AVX-512VL's 32 registers, ~45 without): the Birchfield-Tomasi costs of the
 * clipped horizontal Sobel image and of the raw image, the block sums, the left-to-right,
 * top-to-bottom and right-to-left paths with saturating int16 arithmetic, the uniqueness test,
 * the parabola's sub-pixel step, the one-map left-right check, the four fixed row stripes (each
 * warmed up on rows above it) and the choice of the lowest total cost among ties exactly as the
 * 8-lane code makes it. Its output is OpenCV's to the bit (test/cues/test_sgbm_kernel.py); the
 * median filter that StereoSGBM::compute applies after it stays OpenCV's. The speckle filter it
 * applies then (drisf_filter_speckles) and stereo.py's step to float disparities
 * (drisf_sgbm_disparity) are at the end of this file, plain C, each OpenCV's or numpy's to the bit.
 *
 * Stripes are independent, so they run on up to n_threads OpenMP threads with the same result.
 * Without AVX2 (other CPUs, or a compiler without -march=native support for it), for a number of
 * disparities that is no multiple of the lanes, or P2 past int16, the entry point refuses and
 * stereo.py calls OpenCV.
 *
 * Compiled into one library with fused_energies.c by drisf_ros/core/fused.py.
 */

#include <limits.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__AVX2__)
#include <immintrin.h>

#define SGBM_SHIFT 4
#define SGBM_SCALE (1 << SGBM_SHIFT)
#define STRIPES 4
#define TAB_OFS (256 * 4)

static inline int16_t sat16(int x) { return (int16_t)(x > SHRT_MAX ? SHRT_MAX : x < SHRT_MIN ? SHRT_MIN : x); }

/* The vector layer: int16 lanes (vec) and twice as many bytes (bytes), on AVX-512BW's 512 bits
 * where the compiler targets it, else AVX2's 256. The algorithm below is the same on both. */
#if defined(__AVX512BW__)
#define LANES 32
typedef __m512i vec;
typedef __m512i bytes;
static inline vec ld(const int16_t *p) { return _mm512_loadu_si512((const void *)p); }
static inline void st(int16_t *p, vec v) { _mm512_storeu_si512((void *)p, v); }
static inline vec all(int x) { return _mm512_set1_epi16((short)x); }
static inline vec zero(void) { return _mm512_setzero_si512(); }
static inline vec adds(vec a, vec b) { return _mm512_adds_epi16(a, b); }
static inline vec subs(vec a, vec b) { return _mm512_subs_epi16(a, b); }
static inline vec vmin(vec a, vec b) { return _mm512_min_epi16(a, b); }
static const int16_t LANE_INDEX[2 * LANES] = {
    0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31,
    32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63};
static inline vec iota(void) { return ld(LANE_INDEX); }
/* Lane i of the result is cur[i - 1], with prev's last lane first (the cost one disparity lower). */
static inline vec lower(vec cur, vec prev) {
    return _mm512_permutex2var_epi16(prev, ld(LANE_INDEX + LANES - 1), cur);
}
/* Lane i of the result is cur[i + 1], with next's first lane last (the cost one disparity higher). */
static inline vec higher(vec cur, vec next) { return _mm512_permutex2var_epi16(cur, ld(LANE_INDEX + 1), next); }
static inline __m256i halves_min(vec v) {
    return _mm256_min_epi16(_mm512_castsi512_si256(v), _mm512_extracti64x4_epi64(v, 1));
}
/* The lanes where a == b, one bit each. */
static inline uint32_t eq_lanes(vec a, vec b) { return (uint32_t)_mm512_cmpeq_epi16_mask(a, b); }
static inline int first_lane(uint32_t mask) { return __builtin_ctz(mask); }
static inline int one_lane(uint32_t mask) { return (mask & (mask - 1)) == 0; }
/* keep where a != b, take v where a == b */
static inline vec take_where_eq(vec keep, vec v, vec a, vec b) { return _mm512_mask_mov_epi16(keep, _mm512_cmpeq_epi16_mask(a, b), v); }
/* Whether some lane has x < limit and d outside [below, above]. */
static inline int any_below_outside(vec limit, vec x, vec d, vec below, vec above) {
    return (_mm512_cmpgt_epi16_mask(limit, x) & (_mm512_cmpgt_epi16_mask(below, d) | _mm512_cmpgt_epi16_mask(d, above))) != 0;
}
static inline vec mul_sat(vec v, int k) {
    const __m512i kk = _mm512_set1_epi32(k);
    const __m256i lo = _mm512_cvtsepi32_epi16(_mm512_mullo_epi32(_mm512_cvtepi16_epi32(_mm512_castsi512_si256(v)), kk));
    const __m256i hi = _mm512_cvtsepi32_epi16(_mm512_mullo_epi32(_mm512_cvtepi16_epi32(_mm512_extracti64x4_epi64(v, 1)), kk));
    return _mm512_inserti64x4(_mm512_castsi256_si512(lo), hi, 1);
}
static inline bytes bld(const uint8_t *p) { return _mm512_loadu_si512((const void *)p); }
static inline bytes ball(int x) { return _mm512_set1_epi8((char)x); }
static inline bytes bsubs(bytes a, bytes b) { return _mm512_subs_epu8(a, b); }
static inline bytes bmax(bytes a, bytes b) { return _mm512_max_epu8(a, b); }
static inline bytes bmin(bytes a, bytes b) { return _mm512_min_epu8(a, b); }
static inline vec widen_lo(bytes b) { return _mm512_cvtepu8_epi16(_mm512_castsi512_si256(b)); }
static inline vec widen_hi(bytes b) { return _mm512_cvtepu8_epi16(_mm512_extracti64x4_epi64(b, 1)); }
static inline vec shr2(vec v) { return _mm512_srli_epi16(v, 2); }
#else
#define LANES 16
typedef __m256i vec;
typedef __m256i bytes;
static inline vec ld(const int16_t *p) { return _mm256_loadu_si256((const __m256i *)p); }
static inline void st(int16_t *p, vec v) { _mm256_storeu_si256((__m256i *)p, v); }
static inline vec all(int x) { return _mm256_set1_epi16((short)x); }
static inline vec zero(void) { return _mm256_setzero_si256(); }
static inline vec adds(vec a, vec b) { return _mm256_adds_epi16(a, b); }
static inline vec subs(vec a, vec b) { return _mm256_subs_epi16(a, b); }
static inline vec vmin(vec a, vec b) { return _mm256_min_epi16(a, b); }
static inline vec iota(void) { return _mm256_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15); }
static inline vec lower(vec cur, vec prev) {
    return _mm256_alignr_epi8(cur, _mm256_permute2x128_si256(prev, cur, 0x21), 14);
}
static inline vec higher(vec cur, vec next) {
    return _mm256_alignr_epi8(_mm256_permute2x128_si256(cur, next, 0x21), cur, 2);
}
static inline __m256i halves_min(vec v) { return v; }
/* movemask: two bits per int16 lane */
static inline uint32_t eq_lanes(vec a, vec b) { return (uint32_t)_mm256_movemask_epi8(_mm256_cmpeq_epi16(a, b)); }
static inline int first_lane(uint32_t mask) { return __builtin_ctz(mask) / 2; }
static inline int one_lane(uint32_t mask) { return (mask & ~(0x3u << (2 * first_lane(mask)))) == 0; }
static inline vec take_where_eq(vec keep, vec v, vec a, vec b) { return _mm256_blendv_epi8(keep, v, _mm256_cmpeq_epi16(a, b)); }
static inline int any_below_outside(vec limit, vec x, vec d, vec below, vec above) {
    return !_mm256_testz_si256(_mm256_cmpgt_epi16(limit, x), _mm256_or_si256(_mm256_cmpgt_epi16(below, d), _mm256_cmpgt_epi16(d, above)));
}
/* OpenCV's v_mul on int16: the product saturated to int16. */
static inline vec mul_sat(vec v, int k) {
    const __m256i kk = _mm256_set1_epi32(k);
    __m256i lo = _mm256_mullo_epi32(_mm256_cvtepi16_epi32(_mm256_castsi256_si128(v)), kk);
    __m256i hi = _mm256_mullo_epi32(_mm256_cvtepi16_epi32(_mm256_extracti128_si256(v, 1)), kk);
    return _mm256_permute4x64_epi64(_mm256_packs_epi32(lo, hi), 0xD8);
}
static inline bytes bld(const uint8_t *p) { return _mm256_loadu_si256((const __m256i *)p); }
static inline bytes ball(int x) { return _mm256_set1_epi8((char)x); }
static inline bytes bsubs(bytes a, bytes b) { return _mm256_subs_epu8(a, b); }
static inline bytes bmax(bytes a, bytes b) { return _mm256_max_epu8(a, b); }
static inline bytes bmin(bytes a, bytes b) { return _mm256_min_epu8(a, b); }
static inline vec widen_lo(bytes b) { return _mm256_cvtepu8_epi16(_mm256_castsi256_si128(b)); }
static inline vec widen_hi(bytes b) { return _mm256_cvtepu8_epi16(_mm256_extracti128_si256(b, 1)); }
static inline vec shr2(vec v) { return _mm256_srli_epi16(v, 2); }
#endif

/* The lowest lane (as int16), by SSE4.1's minpos on a 128-bit fold. */
static inline int hmin(vec v) {
    const __m256i h = halves_min(v);
    __m128i m = _mm_min_epi16(_mm256_castsi256_si128(h), _mm256_extracti128_si256(h, 1));
    m = _mm_minpos_epu16(_mm_xor_si128(m, _mm_set1_epi16((short)0x8000)));
    return (int16_t)(_mm_extract_epi16(m, 0) ^ 0x8000);
}

/* The lowest lane in every lane: no trip through a general register on the paths' serial chain. */
static inline vec min_all(vec v) {
#if LANES == 32
    v = vmin(v, _mm512_shuffle_i64x2(v, v, 0x4E));
    v = vmin(v, _mm512_shuffle_i64x2(v, v, 0xB1));
    v = vmin(v, _mm512_shuffle_epi32(v, (_MM_PERM_ENUM)0x4E));
    v = vmin(v, _mm512_shuffle_epi32(v, (_MM_PERM_ENUM)0xB1));
    return vmin(v, _mm512_shufflehi_epi16(_mm512_shufflelo_epi16(v, 0xB1), 0xB1));
#else
    v = vmin(v, _mm256_permute2x128_si256(v, v, 0x01));
    v = vmin(v, _mm256_shuffle_epi32(v, 0x4E));
    v = vmin(v, _mm256_shuffle_epi32(v, 0xB1));
    return vmin(v, _mm256_shufflehi_epi16(_mm256_shufflelo_epi16(v, 0xB1), 0xB1));
#endif
}

typedef struct {
    int width, height, min_d, max_d, d, min_x1, max_x1, width1;
    int sw2, sh2, p1, p2, uniqueness, disp12;
    int stripe_size, stripe_overlap;
    const uint8_t *left, *right;
    const uint8_t *tab; /* clip table, indexable from -TAB_OFS */
    int16_t *out;
} Params;

typedef struct {
    int16_t *cost;      /* (width1, d): the current row's block-summed costs, offset by p2 */
    int16_t *hsum;      /* (hsum_rows, width1, d): each row's horizontal block sums, a ring */
    int16_t *pix;       /* (width1, d): one row's pixel costs */
    int16_t *left;      /* (width1 + 2, d): left-to-right path, then the total */
    int16_t *top;       /* (width1 + 2, d): top-to-bottom path */
    int16_t *top_min;   /* (width1 + 2) */
    int16_t *right;     /* (d) */
    int16_t *disp2_cost, *disp2; /* (width): the one-map left-right check */
    uint8_t *row1, *row2, *lo2, *hi2; /* (2 width): Sobel and raw, left and mirrored right; right's bounds */
    int hsum_rows;
} Buffers;

/* calcPixelCostBT for one channel of grey images: the pixel costs of row y into pix. */
static void pixel_costs(const Params *p, const Buffers *b, int y) {
    const int width = p->width, min_d = p->min_d, max_d = p->max_d, d_count = p->d;
    const int min_x1 = p->min_x1, max_x1 = p->max_x1;
    const int min_x2 = min_x1 - max_d > 0 ? min_x1 - max_d : 0;
    const int max_x2 = max_x1 - min_d < width ? max_x1 - min_d : width;
    const uint8_t *r1 = p->left + (int64_t)y * width, *r2 = p->right + (int64_t)y * width;
    const int n = y > 0 ? -width : 0, s = y < p->height - 1 ? width : 0;
    const uint8_t *tab = p->tab;
    uint8_t *sob1 = b->row1, *raw1 = b->row1 + width, *sob2 = b->row2, *raw2 = b->row2 + width;
    sob1[0] = sob1[width - 1] = raw1[0] = raw1[width - 1] = tab[0];
    sob2[0] = sob2[width - 1] = raw2[0] = raw2[width - 1] = tab[0];
    int lo = (min_x1 < min_x2 ? min_x1 : min_x2) - 1, hi = (max_x1 > max_x2 ? max_x1 : max_x2) + 1;
    if (lo < 1) lo = 1;
    if (hi > width - 1) hi = width - 1;
    for (int x = lo; x < hi; ++x) {
        sob1[x] = tab[(r1[x + 1] - r1[x - 1]) * 2 + r1[x + n + 1] - r1[x + n - 1] + r1[x + s + 1] - r1[x + s - 1]];
        sob2[width - 1 - x] = tab[(r2[x + 1] - r2[x - 1]) * 2 + r2[x + n + 1] - r2[x + n - 1] + r2[x + s + 1] - r2[x + s - 1]];
        raw1[x] = r1[x];
        raw2[width - 1 - x] = r2[x];
    }
    /* The mirrored right rows' half-pixel bounds, for both channels. */
    for (int c = 0; c < 2; ++c) {
        const uint8_t *row = b->row2 + c * width;
        uint8_t *lo2 = b->lo2 + c * width, *hi2 = b->hi2 + c * width;
        for (int x = width - max_x2; x < width - min_x2; ++x) {
            int v = row[x];
            int vl = x > 0 ? (v + row[x - 1]) / 2 : v;
            int vr = x < width - 1 ? (v + row[x + 1]) / 2 : v;
            int v0 = vl < vr ? vl : vr, v1 = vl > vr ? vl : vr;
            lo2[x] = (uint8_t)(v0 < v ? v0 : v);
            hi2[x] = (uint8_t)(v1 > v ? v1 : v);
        }
    }
    /* The bounds of left pixel x in both channels, as bytes for the vector compares. */
    for (int x = min_x1; x < max_x1; ++x) {
        int16_t *cost = b->pix + (int64_t)(x - min_x1) * d_count;
        bytes vu[2], vu0[2], vu1[2];
        for (int c = 0; c < 2; ++c) {
            const uint8_t *row1 = b->row1 + c * width;
            const int u = row1[x];
            const int ul = x > 0 ? (u + row1[x - 1]) / 2 : u;
            const int ur = x < width - 1 ? (u + row1[x + 1]) / 2 : u;
            int u0 = ul < ur ? ul : ur, u1 = ul > ur ? ul : ur;
            u0 = u0 < u ? u0 : u;
            u1 = u1 > u ? u1 : u;
            vu[c] = ball(u);
            vu0[c] = ball(u0);
            vu1[c] = ball(u1);
        }
        const int base = width - x - 1 + min_d;
        /* Sobel's cost in full, the raw image's over 4, as OpenCV adds them (no sum saturates:
         * both are bytes). 2 LANES disparities a step; the rows have room for the last step's
         * overrun. */
        for (int k = 0; k < d_count; k += 2 * LANES) {
            bytes diff[2];
            for (int c = 0; c < 2; ++c) {
                const bytes v = bld(b->row2 + c * width + base + k);
                const bytes v0 = bld(b->lo2 + c * width + base + k);
                const bytes v1 = bld(b->hi2 + c * width + base + k);
                diff[c] = bmin(bmax(bsubs(vu[c], v1), bsubs(v0, vu[c])), bmax(bsubs(v, vu1[c]), bsubs(vu0[c], v)));
            }
            st(cost + k, adds(widen_lo(diff[0]), shr2(widen_lo(diff[1]))));
            if (k + LANES < d_count) st(cost + k + LANES, adds(widen_hi(diff[0]), shr2(widen_hi(diff[1]))));
        }
    }
}

static inline int16_t *hsum_row(const Buffers *b, const Params *p, int y) {
    return b->hsum + (int64_t)(y % b->hsum_rows) * p->width1 * p->d;
}

/* Row k's horizontal block sums (of b->pix) into add, a running sum over the columns, and the
 * block costs updated by them: C + h - sub (sub given) or C + h * scale, saturating. */
static void add_row(const Params *p, const Buffers *b, int16_t *add, const int16_t *sub, int scale) {
    const int D = p->d, width1 = p->width1, sw2 = p->sw2;
    int16_t *C = b->cost;
    const int16_t *pix = b->pix;
    for (int x = 0; x < width1 * D; x += D) {
        const int16_t *pa = pix + (x + sw2 * D < (width1 - 1) * D ? x + sw2 * D : (width1 - 1) * D);
        const int16_t *ps = pix + (x - (sw2 + 1) * D > 0 ? x - (sw2 + 1) * D : 0);
        for (int d = 0; d < D; d += LANES) {
            vec h;
            if (x == 0) { /* the left border's pixel counted sw2 + 1 times */
                h = mul_sat(ld(pix + d), sw2 + 1);
                for (int c = D; c <= sw2 * D; c += D) h = adds(h, ld(pix + c + d));
            } else {
                h = subs(adds(ld(add + x - D + d), ld(pa + d)), ld(ps + d));
            }
            st(add + x + d, h);
            const vec c = ld(C + x + d);
            st(C + x + d, sub ? subs(adds(c, h), ld(sub + x + d))
                              : adds(c, mul_sat(h, scale)));
        }
    }
}

/* getRawMatchingCost: the block-summed costs of row y into b->cost (incremental over rows; rows
 * past the image repeat its last row's sums). */
static void block_costs(const Params *p, const Buffers *b, int y, int start) {
    const int64_t line = (int64_t)p->width1 * p->d;
    const int sh2 = p->sh2, height = p->height;
    int16_t *C = b->cost;
    const int dy1 = y == start ? start : y + sh2, dy2 = y == start ? start + sh2 : dy1;
    const int16_t *sub = y > start ? hsum_row(b, p, y - sh2 - 1 > start ? y - sh2 - 1 : start) : NULL;
    for (int k = dy1; k <= dy2; ++k) {
        int16_t *add = hsum_row(b, p, k < height - 1 ? k : height - 1);
        if (k < height) {
            pixel_costs(p, b, k);
            add_row(p, b, add, sub, k == start ? sh2 + 1 : 1);
        } else if (sub) {
            for (int64_t x = 0; x < line; x += LANES)
                st(C + x, subs(adds(ld(C + x), ld(add + x)), ld(sub + x)));
        } else {
            for (int64_t x = 0; x < line; x += LANES) st(C + x, adds(ld(C + x), ld(add + x)));
        }
    }
}

/* One path step: cost + min(L[d], L[d -+ 1] + P1, minL + P2) - (minL + P2), saturating, in
 * OpenCV's order; prev holds the path's previous values and is read before res is written. */
#define PATH_STEP(res, cost_v, l0, l1, l2, p1v, mp2)                                                      \
    res = adds(cost_v, subs(vmin(adds(                  \
                                        vmin(lower(l1, l0), higher(l1, l2)), p1v),              \
                                        vmin(l1, mp2)), mp2))

/* accumulateCostsLeftTop at column j: the left path from column j - 1, the top path in place. */
static void left_top(const Params *p, const Buffers *b, int j, vec *left_min) {
    const int D = p->d;
    const int16_t *costs = b->cost + (int64_t)j * D, *left_prev = b->left + (int64_t)j * D;
    int16_t *left = b->left + (int64_t)(j + 1) * D, *top = b->top + (int64_t)(j + 1) * D;
    int16_t *top_min = b->top_min + j + 1;
    const vec p1v = all(sat16(p->p1)), p2v = all(p->p2), big = all(SHRT_MAX);
    const vec lmp2 = adds(*left_min, p2v), tmp2 = all(sat16(*top_min + p->p2));
    vec lnew = big, tnew = big, l0 = big, l1 = ld(left_prev), t0 = big, t1 = ld(top), res;
    for (int i = 0; i < D; i += LANES) {
        const vec c = ld(costs + i);
        const vec l2 = i + LANES < D ? ld(left_prev + i + LANES) : big;
        PATH_STEP(res, c, l0, l1, l2, p1v, lmp2);
        lnew = vmin(lnew, res);
        st(left + i, res);
        l0 = l1;
        l1 = l2;
        const vec t2 = i + LANES < D ? ld(top + i + LANES) : big;
        PATH_STEP(res, c, t0, t1, t2, p1v, tmp2);
        tnew = vmin(tnew, res);
        st(top + i, res);
        t0 = t1;
        t1 = t2;
    }
    *left_min = min_all(lnew);
    *top_min = (int16_t)hmin(tnew);
}

/* The disparity OpenCV's 8-lane min_pos picks among ties: per lane (d mod 8) the last d with
 * the lowest total, then the lowest of those. mins/pos: per lane of ours, its lowest total and
 * the block offset of its last occurrence. */
static int tied_best(vec mins, vec pos, int best_cost) {
    int16_t m[LANES], at[LANES];
    st(m, mins);
    st(at, pos);
    int last[8];
    for (int r = 0; r < 8; ++r) last[r] = -1;
    for (int l = 0; l < LANES; ++l) {
        if (m[l] != best_cost) continue;
        const int d = at[l] + l;
        if (d > last[l & 7]) last[l & 7] = d;
    }
    int best = INT_MAX;
    for (int r = 0; r < 8; ++r)
        if (last[r] >= 0 && last[r] < best) best = last[r];
    return best;
}

/* accumulateCostsRight at column j: the right path in place, the total into b->left's column,
 * and the lowest total and its disparity. */
static void right_total(const Params *p, const Buffers *b, int j, vec *right_min, int *best_d, int *min_cost) {
    const int D = p->d;
    const int16_t *costs = b->cost + (int64_t)j * D, *top = b->top + (int64_t)(j + 1) * D;
    int16_t *total = b->left + (int64_t)(j + 1) * D, *right = b->right;
    const vec p1v = all(sat16(p->p1)), big = all(SHRT_MAX);
    const vec rmp2 = adds(*right_min, all(p->p2));
    vec rnew = big, r0 = big, r1 = ld(right), res, mins = big, pos = zero();
    for (int i = 0; i < D; i += LANES) {
        const vec r2 = i + LANES < D ? ld(right + i + LANES) : big;
        PATH_STEP(res, ld(costs + i), r0, r1, r2, p1v, rmp2);
        rnew = vmin(rnew, res);
        st(right + i, res);
        res = adds(adds(res, ld(total + i)), ld(top + i));
        st(total + i, res);
        mins = vmin(mins, res);
        pos = take_where_eq(pos, all(i), mins, res);
        r0 = r1;
        r1 = r2;
    }
    *right_min = min_all(rnew);
    const int m = hmin(mins);
    const uint32_t eq = eq_lanes(mins, all(m));
    if (one_lane(eq)) { /* one slot holds the minimum: its last occurrence */
        int16_t at[LANES];
        st(at, pos);
        *best_d = at[first_lane(eq)] + first_lane(eq);
    } else {
        *best_d = tied_best(mins, pos, m);
    }
    *min_cost = m;
}

/* Whether some disparity other than best_d +- 1 costs at most 100 min_cost / (100 - ratio)
 * (the 8-lane test's threshold, which keeps costs equal to it). */
static int not_unique(const Params *p, const int16_t *total, int best_d, int min_cost) {
    const int thresh = (100 * min_cost) / (100 - p->uniqueness);
    const vec limit = all(thresh + 1), below = all(best_d - 1), above = all(best_d + 1);
    vec d = iota();
    const vec step = all(LANES);
    for (int i = 0; i < p->d; i += LANES) {
        if (any_below_outside(limit, ld(total + i), d, below, above)) return 1;
        d = adds(d, step);
    }
    return 0;
}

static void run_stripe(const Params *p, Buffers *b, int stripe) {
    const int D = p->d, width = p->width, width1 = p->width1, height = p->height;
    const int invalid = (p->min_d - 1) * SGBM_SCALE;
    int start = stripe * p->stripe_size - p->stripe_overlap;
    start = start < height ? start : height;
    start = start > 0 ? start : 0;
    const int end = (stripe + 1) * p->stripe_size < height ? (stripe + 1) * p->stripe_size : height;
    const int own = stripe * p->stripe_size; /* the stripe's first output row; those above warm it up */
    const int64_t line = (int64_t)width1 * D;
    memset(b->hsum, 0, sizeof(int16_t) * line * b->hsum_rows);
    memset(b->pix, 0, sizeof(int16_t) * line);
    memset(b->left, 0, sizeof(int16_t) * (width1 + 2) * D);
    memset(b->top, 0, sizeof(int16_t) * (width1 + 2) * D);
    memset(b->top_min, 0, sizeof(int16_t) * (width1 + 2));
    memset(b->row1, 0, 2 * width);
    memset(b->row2, 0, 2 * width);
    memset(b->lo2, 0, 2 * width);
    memset(b->hi2, 0, 2 * width);
    for (int64_t i = 0; i < line; ++i) b->cost[i] = (int16_t)p->p2;
    for (int y = start; y < end; ++y) {
        block_costs(p, b, y, start);
        /* Where OpenCV's assembly puts this row: its place in the stripe's buffer, less the
         * warm-up rows, from the stripe's first own row (y itself, unless the image is so short
         * that the warm-up would start above row 0). */
        const int slot = (stripe == 0 ? p->stripe_overlap : 0) + (y - start) - p->stripe_overlap;
        const int out_y = own + slot;
        int16_t *row = slot >= 0 && slot < p->stripe_size && out_y < height ? p->out + (int64_t)out_y * width : NULL;
        for (int x = 0; x < width; ++x) {
            b->disp2[x] = (int16_t)invalid;
            b->disp2_cost[x] = SHRT_MAX;
        }
        vec left_min = zero();
        for (int j = 0; j < width1; ++j) left_top(p, b, j, &left_min);
        memset(b->right, 0, sizeof(int16_t) * D);
        vec right_min = zero();
        for (int j = width1 - 1; j >= 0; --j) {
            int best_d = 0, min_cost = 0;
            right_total(p, b, j, &right_min, &best_d, &min_cost);
            const int16_t *total = b->left + (int64_t)(j + 1) * D;
            if (p->uniqueness > 0 && not_unique(p, total, best_d, min_cost)) continue;
            int d = best_d;
            const int x2 = j + p->min_x1 - d - p->min_d;
            if (x2 >= 0 && x2 < width && b->disp2_cost[x2] > min_cost) {
                b->disp2_cost[x2] = (int16_t)min_cost;
                b->disp2[x2] = (int16_t)(d + p->min_d);
            }
            if (0 < d && d < D - 1) {
                int denom2 = total[d - 1] + total[d + 1] - 2 * total[d];
                denom2 = denom2 > 1 ? denom2 : 1;
                d = d * SGBM_SCALE + ((total[d - 1] - total[d + 1]) * SGBM_SCALE + denom2) / (denom2 * 2);
            } else {
                d *= SGBM_SCALE;
            }
            if (row) row[j + p->min_x1] = (int16_t)(d + p->min_d * SGBM_SCALE);
        }
        if (!row) continue;
        for (int x = p->min_x1; x < p->max_x1; ++x) {
            const int d1 = row[x];
            if (d1 == invalid) continue;
            const int lo = d1 >> SGBM_SHIFT, hi = (d1 + SGBM_SCALE - 1) >> SGBM_SHIFT;
            const int xl = x - lo, xh = x - hi;
            if (0 <= xl && xl < width && b->disp2[xl] >= p->min_d && abs(b->disp2[xl] - lo) > p->disp12 &&
                0 <= xh && xh < width && b->disp2[xh] >= p->min_d && abs(b->disp2[xh] - hi) > p->disp12)
                row[x] = (int16_t)invalid;
        }
    }
}

/* Room past the end for the last vector loads. */
/* The int16 lanes of this build's vectors (the number of disparities must be a multiple). */
int drisf_sgbm_lanes(void) { return LANES; }

static void *take(size_t count, size_t size) { return malloc(count * size + 64); }

int drisf_sgbm_3way(int64_t height, int64_t width, const uint8_t *left, const uint8_t *right, int min_d, int num_d,
                    int block, int p1, int p2, int prefilter_cap, int uniqueness, int disp12, int16_t *out,
                    int n_threads) {
    if (num_d <= 0 || num_d % LANES != 0 || block < 1 || height < 1 || width < 1) return 1;
    Params p;
    p.width = (int)width;
    p.height = (int)height;
    p.min_d = min_d;
    p.max_d = min_d + num_d;
    p.d = num_d;
    p.min_x1 = p.max_d > 0 ? p.max_d : 0;
    p.max_x1 = (int)width + (min_d < 0 ? min_d : 0);
    p.width1 = p.max_x1 - p.min_x1;
    p.sw2 = p.sh2 = block / 2;
    p.p1 = p1 > 0 ? p1 : 2;
    p.p2 = p2 > 0 ? p2 : 5;
    if (p.p2 < p.p1 + 1) p.p2 = p.p1 + 1;
    if (p.p2 > SHRT_MAX) return 1; /* the paths add P2 in int16 vectors; OpenCV saturates an int sum */
    p.uniqueness = uniqueness >= 0 ? uniqueness : 10;
    p.disp12 = disp12 > 0 ? disp12 : 1;
    p.stripe_size = (int)((height + STRIPES - 1) / STRIPES);
    p.stripe_overlap = block / 2 + 1;
    { /* ceil(0.1 * stripe_size) as OpenCV computes it, in double */
        double tenth = 0.1 * p.stripe_size;
        int c = (int)tenth;
        p.stripe_overlap += c + ((double)c < tenth);
    }
    p.left = left;
    p.right = right;
    p.out = out;
    /* OpenCV's first block sum reads sw2 columns past a row this narrow: no result to match. */
    if (p.width1 <= p.sw2) return 1;
    for (int64_t i = 0; i < height * width; ++i) out[i] = (int16_t)((min_d - 1) * SGBM_SCALE);
    uint8_t table[256 + TAB_OFS * 2];
    const int ftzero = (prefilter_cap > 15 ? prefilter_cap : 15) | 1;
    for (int k = 0; k < (int)sizeof table; ++k) {
        int v = k - TAB_OFS;
        v = v < -ftzero ? -ftzero : v > ftzero ? ftzero : v;
        table[k] = (uint8_t)(v + ftzero);
    }
    p.tab = table + TAB_OFS;
    int failed = 0;
#pragma omp parallel for num_threads(n_threads) schedule(dynamic, 1) reduction(| : failed)
    for (int stripe = 0; stripe < STRIPES; ++stripe) {
        Buffers b;
        const int64_t line = (int64_t)p.width1 * p.d;
        b.hsum_rows = 2 * p.sh2 + 2;
        b.cost = take(line, 2);
        b.hsum = take(line * b.hsum_rows, 2);
        b.pix = take(line + LANES, 2);
        b.left = take((int64_t)(p.width1 + 2) * p.d, 2);
        b.top = take((int64_t)(p.width1 + 2) * p.d, 2);
        b.top_min = take(p.width1 + 2, 2);
        b.right = take(p.d, 2);
        b.disp2_cost = take(p.width, 2);
        b.disp2 = take(p.width, 2);
        /* Room past the rows for the 32-byte loads at the highest disparity. */
        b.row1 = take(2 * p.width + 64, 1);
        b.row2 = take(2 * p.width + 64, 1);
        b.lo2 = take(2 * p.width + 64, 1);
        b.hi2 = take(2 * p.width + 64, 1);
        if (!b.cost || !b.hsum || !b.pix || !b.left || !b.top || !b.top_min || !b.right || !b.disp2_cost || !b.disp2 ||
            !b.row1 || !b.row2 || !b.lo2 || !b.hi2)
            failed |= 1;
        else
            run_stripe(&p, &b, stripe);
        free(b.cost); free(b.hsum); free(b.pix); free(b.left); free(b.top); free(b.top_min); free(b.right);
        free(b.disp2_cost); free(b.disp2); free(b.row1); free(b.row2); free(b.lo2); free(b.hi2);
    }
    return failed ? 2 : 0;
}

#else

int drisf_sgbm_lanes(void) { return 0; }

int drisf_sgbm_3way(int64_t height, int64_t width, const uint8_t *left, const uint8_t *right, int min_d, int num_d,
                    int block, int p1, int p2, int prefilter_cap, int uniqueness, int disp12, int16_t *out,
                    int n_threads) {
    (void)height; (void)width; (void)left; (void)right; (void)min_d; (void)num_d; (void)block; (void)p1; (void)p2;
    (void)prefilter_cap; (void)uniqueness; (void)disp12; (void)out; (void)n_threads;
    return 1; /* no AVX2: stereo.py calls OpenCV */
}

#endif

/* stereo.py's last step on the matcher's int16 output, rows ``stride`` apart: the disparity
 * fixed / 16 - doffs where fixed >= min_fixed (a match), keep (if given; (h, w) 0/1) and the
 * result is above 0, else 0.0 and not valid. numpy's float32 steps to the bit: the division by
 * 16 and the subtraction are each one rounding, as there (no contraction can change them: the
 * quotient is exact). */
void drisf_sgbm_disparity(int64_t h, int64_t w, int64_t stride, const int16_t *fixed, int min_fixed, double doffs,
                          const uint8_t *keep, float *disp, uint8_t *valid) {
    const float offset = (float)doffs;
    for (int64_t y = 0; y < h; ++y) {
        const int16_t *row = fixed + y * stride;
        const uint8_t *kept = keep != NULL ? keep + y * w : NULL;
        float *d_out = disp + y * w;
        uint8_t *v_out = valid + y * w;
        for (int64_t x = 0; x < w; ++x) {
            const float d = (float)row[x] / 16.0f - offset;
            const int ok = (row[x] >= min_fixed) & (kept != NULL ? kept[x] != 0 : 1) & (d > 0.0f);
            d_out[x] = ok ? d : 0.0f;
            v_out[x] = (uint8_t)ok;
        }
    }
}

static int32_t speckle_root(int32_t *parent, int32_t a) {
    while (parent[a] != a) {
        parent[a] = parent[parent[a]];
        a = parent[a];
    }
    return a;
}

/* cv2.filterSpeckles on an int16 disparity image in place (rows ``stride`` apart), the same
 * pixels to the bit: the 4-connected regions of pixels other than new_val whose neighbours differ
 * by at most max_diff, of at most max_size pixels, become new_val. OpenCV grows each region from
 * its first pixel by a stack; here each row's runs of joined pixels get a label, each run is
 * joined to the runs above it that it touches (union-find, every set named by its lowest label:
 * one join per pair of runs, not per pixel) and two more passes count and clear: the same
 * regions. ``labels`` (h * w int32) and ``parent`` and ``size`` (h * w + 1 int32 each) are the
 * caller's scratch. */
void drisf_filter_speckles(int64_t h, int64_t w, int64_t stride, int16_t *image, int new_val, int max_size,
                           int max_diff, int32_t *labels, int32_t *parent, int32_t *size) {
    int32_t next = 1;
    parent[0] = 0;
    for (int64_t y = 0; y < h; ++y) {
        const int16_t *row = image + y * stride, *above = row - stride;
        int32_t *lab = labels + y * w, *lab_above = lab - w;
        for (int64_t x = 0; x < w; ++x) {
            const int d = row[x];
            if (d == new_val) {
                lab[x] = 0;
            } else if (x > 0 && lab[x - 1] != 0 && abs(d - row[x - 1]) <= max_diff) {
                lab[x] = lab[x - 1];
                ++size[lab[x]];
            } else {
                parent[next] = next;
                size[next] = 1;
                lab[x] = next++;
            }
        }
        if (y == 0) continue;
        int32_t last_run = 0, last_above = 0;
        for (int64_t x = 0; x < w; ++x) {
            const int32_t run = lab[x], run_above = lab_above[x];
            if (run == 0 || run_above == 0 || abs(row[x] - above[x]) > max_diff) continue;
            if (run == last_run && run_above == last_above) continue;
            last_run = run;
            last_above = run_above;
            const int32_t a = speckle_root(parent, run), b = speckle_root(parent, run_above);
            if (a < b) parent[b] = a; else if (b < a) parent[a] = b;
        }
    }
    /* A set's lowest label comes first, so one pass in label order names every label's set and
     * adds its run's pixels to the set's. */
    for (int32_t k = 1; k < next; ++k) {
        parent[k] = parent[parent[k]];
        if (parent[k] != k) size[parent[k]] += size[k];
    }
    for (int64_t y = 0; y < h; ++y) {
        int16_t *row = image + y * stride;
        const int32_t *lab = labels + y * w;
        for (int64_t x = 0; x < w; ++x)
            if (lab[x] != 0 && size[parent[lab[x]]] <= max_size) row[x] = (int16_t)new_val;
    }
}
