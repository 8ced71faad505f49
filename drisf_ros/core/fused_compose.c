/* compose.dense_scene_flow (Eq. 10 of the paper) in one pass over the pixels (CPU; float32, or
 * float64 with -DDRISF_DOUBLE).
 *
 * The eager version gathers every pixel's [R | t] into an (H, W, 3, 4) tensor and streams ~30
 * full-size intermediates through memory (~60 ms a pair at 1226 x 370 on one core); here each
 * pixel's point, its motion and its outputs stay in registers. Compiled with fused_energies.c by
 * fused.py; without -ffast-math (below), which would assume the NaN disparities away.
 */

#pragma GCC optimize("no-fast-math")
/* No floating-point traps: the same values, and gcc may then compute both sides of each select,
 * so the loop over a row vectorises. */
#pragma GCC optimize("no-trapping-math")

/* 512-bit vectors where the CPU has them (gcc's tuning picks 256): every pixel is computed on its
 * own, so the width changes no bit. */
#if defined(__AVX512F__)
#pragma GCC target("prefer-vector-width=512")
#endif

#include <math.h>
#include <stddef.h>
#include <stdint.h>

#ifdef DRISF_DOUBLE
typedef double real;
#else
typedef float real;
#endif

/* Pixels x0 .. x0 + n - 1 of row y, all with motion m ([R | t] row-major; NULL: none) and
 * instance id (-1 without a motion): every pixel's outputs are computed without a branch (one
 * without a usable point or motion is computed too, its results not selected), so the loop
 * vectorises. The arrays start at the run's first pixel (flow and scene_flow: its first vector). */
__attribute__((noinline))
static void compose_run(int64_t n, int64_t x0, int64_t y, const real *restrict d0, const uint8_t *restrict valid0,
                        const real *restrict m, int64_t id, real fx, real fy, real cx, real cy, real fxb,
                        real min_depth, real min_disparity, real *restrict d0_out, real *restrict d_warp,
                        real *restrict flow, real *restrict scene_flow, uint8_t *restrict valid,
                        int64_t *restrict source) {
    static const real no_motion[12] = {0};
    const int has_motion = m != NULL;
    const real *restrict t = has_motion ? m : no_motion;
    const real nan_ = (real)NAN, v = (real)y;
    for (int64_t i = 0; i < n; ++i) {
        const real d = d0[i], u = (real)(x0 + i);
        const int point_ok = (valid0[i] != 0) & isfinite(d) & (d > min_disparity);
        d0_out[i] = point_ok ? d : nan_;
        source[i] = id;
        const real z0 = fxb / d;
        const real xx = (u - cx) * z0 / fx;
        const real yy = (v - cy) * z0 / fy;
        const real x1 = t[3] + t[0] * xx + t[1] * yy + t[2] * z0;
        const real y1 = t[7] + t[4] * xx + t[5] * yy + t[6] * z0;
        const real z1 = t[11] + t[8] * xx + t[9] * yy + t[10] * z0;
        const int ok = point_ok & has_motion & (z1 > min_depth);
        valid[i] = (uint8_t)ok;
        d_warp[i] = ok ? fxb / z1 : nan_;
        flow[2 * i] = ok ? fx * x1 / z1 + cx - u : nan_;
        flow[2 * i + 1] = ok ? fy * y1 / z1 + cy - v : nan_;
        scene_flow[3 * i] = ok ? x1 - xx : nan_;
        scene_flow[3 * i + 1] = ok ? y1 - yy : nan_;
        scene_flow[3 * i + 2] = ok ? z1 - z0 : nan_;
    }
}

/* For every pixel p = (u, v) of the (h, w) grid, with its row r = rows_of[max(instances[p], 0)]
 * in motions (K x 12, [R | t] row-major; r < 0: no usable motion; every id of ``instances`` is
 * below the table's length):
 *   X0 = backproject(p, d0)   (valid when d0 is finite and > fxb / 1e4)
 *   X1 = R X0 + t, in front when z1 > min_depth
 *   disparity0_out = d0 where valid0 and X0 is valid, else NaN
 *   valid = valid0 and X0 valid and r >= 0 and X1 in front
 *   disparity_warp = fxb / z1, flow = pi(X1) - p, scene_flow = X1 - X0 where valid, else NaN
 *   source = ids[r] where r >= 0, else -1.
 * Each row goes in runs of pixels with one motion row (compose_run). */
void drisf_dense_compose(int64_t h, int64_t w, const real *d0, const uint8_t *valid0, const int64_t *instances,
                         const int64_t *rows_of, const real *motions, const int64_t *ids, double fx_, double fy_, double cx_, double cy_,
                         double fxb_, double min_depth_, real *d0_out, real *d_warp, real *flow, real *scene_flow,
                         uint8_t *valid, int64_t *source, int n_threads) {
    const real fx = (real)fx_, fy = (real)fy_, cx = (real)cx_, cy = (real)cy_, fxb = (real)fxb_;
    const real min_depth = (real)min_depth_, min_disparity = (real)(fxb_ / 1e4);
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t y = 0; y < h; ++y) {
        const int64_t *id = instances + y * w;
        for (int64_t start = 0; start < w;) {
            const int64_t r = rows_of[id[start] > 0 ? id[start] : 0];
            int64_t end = start + 1;
            while (end < w && rows_of[id[end] > 0 ? id[end] : 0] == r) ++end;
            const int64_t p = y * w + start;
            compose_run(end - start, start, y, d0 + p, valid0 + p, r >= 0 ? motions + r * 12 : NULL,
                        r >= 0 ? ids[r] : -1, fx, fy, cx, cy, fxb, min_depth, min_disparity, d0_out + p, d_warp + p,
                        flow + 2 * p, scene_flow + 3 * p, valid + p, source + p);
            start = end;
        }
    }
}
