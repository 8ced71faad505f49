/* problem.smooth_disparity in one pass per image row (CPU; float32, or float64 with -DDRISF_DOUBLE).
 *
 * The eager version makes ~8 full-image passes per window offset (200 for radius 2); here each
 * row's window sums stay in two row buffers. Compiled with fused_energies.c by fused.py.
 */

/* 512-bit vectors where the CPU has them (gcc's tuning picks 256): every loop here computes each
 * element on its own, so the width changes no bit. */
#if defined(__AVX512F__)
#pragma GCC target("prefer-vector-width=512")
#endif

#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#ifdef DRISF_DOUBLE
typedef double real;
#else
typedef float real;
#endif

/* For every pixel: the mean of the (2r+1)^2 neighbours that are valid, within ``tolerance`` of
 * the centre and (segments != NULL) in the centre's segment, and their count. d is the disparity
 * with invalid pixels set to 0 (finite everywhere), valid 0/1, segments (h, w) or NULL.
 * Returns 0, or -1 when the row buffers could not be allocated. */
int drisf_smooth_disparity(int64_t h, int64_t w, const real *d, const uint8_t *valid, const int64_t *segments,
                           int64_t radius, double tolerance, real *mean, real *count, int n_threads) {
    int failed = 0;
    const real tol = (real)tolerance;
#pragma omp parallel num_threads(n_threads) reduction(| : failed)
    {
        real *total = (real *)malloc(sizeof(real) * (size_t)w);
        real *n = (real *)malloc(sizeof(real) * (size_t)w);
        if (total == NULL || n == NULL) failed = 1;
#pragma omp for schedule(static)
        for (int64_t y = 0; y < h; ++y) {
            if (total == NULL || n == NULL) continue;
            const real *centre = d + y * w;
            const int64_t *seg_c = segments != NULL ? segments + y * w : NULL;
            for (int64_t x = 0; x < w; ++x) total[x] = n[x] = 0;
            for (int64_t dy = -radius; dy <= radius; ++dy) {
                const int64_t yy = y + dy;
                if (yy < 0 || yy >= h) continue;
                for (int64_t dx = -radius; dx <= radius; ++dx) {
                    const real *nd = d + yy * w + dx;
                    const uint8_t *nv = valid + yy * w + dx;
                    const int64_t *ns = segments != NULL ? segments + yy * w + dx : NULL;
                    const int64_t x0 = dx < 0 ? -dx : 0, x1 = dx > 0 ? w - dx : w;
                    if (ns != NULL) {
#pragma omp simd
                        for (int64_t x = x0; x < x1; ++x) {
                            const int ok = nv[x] & (fabs(nd[x] - centre[x]) <= tol) & (ns[x] == seg_c[x]);
                            total[x] += ok ? nd[x] : (real)0;
                            n[x] += ok ? (real)1 : (real)0;
                        }
                    } else {
#pragma omp simd
                        for (int64_t x = x0; x < x1; ++x) {
                            const int ok = nv[x] & (fabs(nd[x] - centre[x]) <= tol);
                            total[x] += ok ? nd[x] : (real)0;
                            n[x] += ok ? (real)1 : (real)0;
                        }
                    }
                }
            }
            for (int64_t x = 0; x < w; ++x) {
                mean[y * w + x] = total[x] / (n[x] > 0 ? n[x] : (real)1);
                count[y * w + x] = n[x];
            }
        }
        free(total);
        free(n);
    }
    return failed ? -1 : 0;
}
