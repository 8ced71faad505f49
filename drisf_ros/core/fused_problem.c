/* problem.smooth_disparity in one pass per image row (CPU; float32, or float64 with -DDRISF_DOUBLE).
 *
 * The eager version makes ~8 full-image passes per window offset (200 for radius 2); here the
 * window sums of 16 pixels at a time stay in registers over the whole window. Compiled with
 * fused_energies.c by fused.py.
 */

/* 512-bit vectors where the CPU has them (gcc's tuning picks 256): every loop here computes each
 * element on its own, so the width changes no bit. */
#if defined(__AVX512F__)
#pragma GCC target("prefer-vector-width=512")
#endif

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifdef DRISF_DOUBLE
typedef double real;
#else
typedef float real;
#endif

#if defined(__AVX512F__) && !defined(DRISF_DOUBLE)
#include <immintrin.h>
#define SMOOTH_BLOCK 16

/* The window sums of the 16 pixels from ``at`` (y * w + x; the window inside the image's
 * columns) in 512-bit registers over the whole window, each lane's in the pixel loop's order.
 * Masked loads leave invalid neighbours 0 before any arithmetic; a masked add leaves a sum as
 * adding 0 would (a sum here is never -0). The division rounds as IEEE's (the rounding is
 * given, so the compiler cannot trade it for a reciprocal under -ffast-math). */
static void smooth_block(int64_t w, const real *d, const uint8_t *valid, const int64_t *segments, int64_t at,
                         int64_t y0, int64_t y1, int64_t y, int64_t radius, real tol, real *out) {
    const __m128i centre_flags = _mm_loadu_si128((const __m128i *)(valid + at));
    const __mmask16 centre_ok = _mm_test_epi8_mask(centre_flags, centre_flags);
    const __m512 centre = _mm512_maskz_loadu_ps(centre_ok, d + at);
    __m512i seg_lo = _mm512_setzero_si512(), seg_hi = _mm512_setzero_si512();
    if (segments != NULL) {
        seg_lo = _mm512_loadu_si512((const void *)(segments + at));
        seg_hi = _mm512_loadu_si512((const void *)(segments + at + 8));
    }
    const __m512 tolerance = _mm512_set1_ps(tol), one = _mm512_set1_ps(1.0f);
    __m512 total = _mm512_setzero_ps(), n = _mm512_setzero_ps();
    const int64_t column = at - y * w;
    for (int64_t yy = y0; yy <= y1; ++yy)
        for (int64_t dx = -radius; dx <= radius; ++dx) {
            const int64_t base = yy * w + column + dx;
            const __m128i flags = _mm_loadu_si128((const __m128i *)(valid + base));
            const __mmask16 near_ok = _mm_test_epi8_mask(flags, flags);
            const __m512 nd = _mm512_maskz_loadu_ps(near_ok, d + base);
            __mmask16 ok = _mm512_mask_cmp_ps_mask(near_ok, _mm512_abs_ps(_mm512_sub_ps(nd, centre)), tolerance, _CMP_LE_OQ);
            if (segments != NULL) {
                const __mmask8 lo = _mm512_cmpeq_epi64_mask(_mm512_loadu_si512((const void *)(segments + base)), seg_lo);
                const __mmask8 hi = _mm512_cmpeq_epi64_mask(_mm512_loadu_si512((const void *)(segments + base + 8)), seg_hi);
                ok &= (__mmask16)(lo | ((unsigned)hi << 8));
            }
            total = _mm512_mask_add_ps(total, ok, total, nd);
            n = _mm512_mask_add_ps(n, ok, n, one);
        }
    const __mmask16 counted = _mm512_cmp_ps_mask(n, _mm512_setzero_ps(), _CMP_GT_OQ);
    const __m512 mean = _mm512_div_round_ps(total, _mm512_mask_blend_ps(counted, one, n),
                                            _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    _mm512_storeu_ps(out + at, _mm512_mask_blend_ps(centre_ok & counted, _mm512_loadu_ps(d + at), mean));
}
#else
#define SMOOTH_BLOCK 0
#endif

/* total / n rounded as IEEE's: under -ffast-math gcc would turn a vectorised float32 division
 * into a reciprocal estimate, one ulp off the eager version (and off the blocks' division). */
__attribute__((optimize("no-unsafe-math-optimizations"))) static real smooth_mean(real total, real n) {
    return total / n;
}

/* problem.smooth_disparity: for every pixel, where it is valid and any neighbour counts, the mean
 * of the (2r+1)^2 neighbours that are valid, within ``tolerance`` of the centre and (segments !=
 * NULL) in the centre's segment; elsewhere its own disparity. d: the disparity (any value where
 * invalid: only chosen, never computed with), valid 0/1, segments (h, w) or NULL; out (h, w).
 * Each pixel's sums run over its window in the eager version's order (rows, then columns). With
 * AVX-512 (float32), 16 pixels at a time away from the left and right edges; elsewhere a row at a
 * time, its sums in two row buffers. Returns 0, or -1 when a row buffer could not be allocated. */
int drisf_smooth_disparity(int64_t h, int64_t w, const real *d, const uint8_t *valid, const int64_t *segments,
                           int64_t radius, double tolerance, real *out, int n_threads) {
    int failed = 0;
    const real tol = (real)tolerance;
#pragma omp parallel num_threads(n_threads) reduction(| : failed)
    {
        real *total = (real *)malloc(sizeof(real) * (size_t)w);
        real *n = (real *)malloc(sizeof(real) * (size_t)w);
        real *centre = (real *)malloc(sizeof(real) * (size_t)w);
        if (total == NULL || n == NULL || centre == NULL) failed = 1;
#pragma omp for schedule(static)
        for (int64_t y = 0; y < h; ++y) {
            if (total == NULL || n == NULL || centre == NULL) continue;
            const int64_t y0 = y - radius < 0 ? 0 : y - radius, y1 = y + radius >= h ? h - 1 : y + radius;
            /* Columns [lo, hi) go by blocks; the rest by the row loop. */
            int64_t lo = 0, hi = 0;
#if SMOOTH_BLOCK > 0
            lo = radius;
            hi = lo + (w - 2 * radius > 0 ? (w - 2 * radius) / SMOOTH_BLOCK * SMOOTH_BLOCK : 0);
            for (int64_t x = lo; x < hi; x += SMOOTH_BLOCK) smooth_block(w, d, valid, segments, y * w + x, y0, y1, y, radius, tol, out);
#endif
            const uint8_t *valid_c = valid + y * w;
            const int64_t *seg_c = segments != NULL ? segments + y * w : NULL;
            for (int64_t x = 0; x < w; ++x) {
                total[x] = n[x] = 0;
                centre[x] = valid_c[x] ? d[y * w + x] : (real)0;
            }
            for (int64_t yy = y0; yy <= y1; ++yy) {
                for (int64_t dx = -radius; dx <= radius; ++dx) {
                    const real *nd = d + yy * w + dx;
                    const uint8_t *nv = valid + yy * w + dx;
                    const int64_t *ns = segments != NULL ? segments + yy * w + dx : NULL;
                    const int64_t x0 = dx < 0 ? -dx : 0, x1 = dx > 0 ? w - dx : w;
                    /* Only the columns the blocks left: [x0, lo) and [hi, x1). */
                    for (int part = 0; part < 2; ++part) {
                        const int64_t from = part == 0 ? x0 : (hi > x0 ? hi : x0);
                        const int64_t to = part == 0 ? (lo < x1 ? lo : x1) : x1;
                        if (ns != NULL) {
#pragma omp simd
                            for (int64_t x = from; x < to; ++x) {
                                const real value = nv[x] ? nd[x] : (real)0;
                                const int ok = nv[x] & (fabs(value - centre[x]) <= tol) & (ns[x] == seg_c[x]);
                                total[x] += ok ? value : (real)0;
                                n[x] += ok ? (real)1 : (real)0;
                            }
                        } else {
#pragma omp simd
                            for (int64_t x = from; x < to; ++x) {
                                const real value = nv[x] ? nd[x] : (real)0;
                                const int ok = nv[x] & (fabs(value - centre[x]) <= tol);
                                total[x] += ok ? value : (real)0;
                                n[x] += ok ? (real)1 : (real)0;
                            }
                        }
                    }
                }
            }
            for (int64_t x = 0; x < w; ++x) {
                if (x == lo) x = hi;
                if (x >= w) break;
                const int64_t at = y * w + x;
                out[at] = valid_c[x] && n[x] > 0 ? smooth_mean(total[x], n[x]) : d[at];
            }
        }
        free(total);
        free(n);
        free(centre);
    }
    return failed ? -1 : 0;
}
