/* compose.dense_scene_flow (Eq. 10 of the paper) in one pass over the pixels (CPU; float32, or
 * float64 with -DDRISF_DOUBLE).
 *
 * The eager version gathers every pixel's [R | t] into an (H, W, 3, 4) tensor and streams ~30
 * full-size intermediates through memory (~60 ms a pair at 1226 x 370 on one core); here each
 * pixel's point, its motion and its outputs stay in registers. Compiled with fused_energies.c by
 * fused.py; without -ffast-math (below), which would assume the NaN disparities away.
 */

#pragma GCC optimize("no-fast-math")

#include <math.h>
#include <stdint.h>

#ifdef DRISF_DOUBLE
typedef double real;
#else
typedef float real;
#endif

/* For every pixel p = (u, v) of the (h, w) grid, with its row r = row[p] in motions (K x 12,
 * [R | t] row-major; r < 0: no usable motion):
 *   X0 = backproject(p, d0)   (valid when d0 is finite and > fxb / 1e4)
 *   X1 = R X0 + t, in front when z1 > min_depth
 *   disparity0_out = d0 where valid0 and X0 is valid, else NaN
 *   valid = valid0 and X0 valid and r >= 0 and X1 in front
 *   disparity_warp = fxb / z1, flow = pi(X1) - p, scene_flow = X1 - X0 where valid, else NaN
 *   source = ids[r] where r >= 0, else -1. */
void drisf_dense_compose(int64_t h, int64_t w, const real *d0, const uint8_t *valid0, const int64_t *row,
                         const real *motions, const int64_t *ids, double fx_, double fy_, double cx_, double cy_,
                         double fxb_, double min_depth_, real *d0_out, real *d_warp, real *flow, real *scene_flow,
                         uint8_t *valid, int64_t *source, int n_threads) {
    const real fx = (real)fx_, fy = (real)fy_, cx = (real)cx_, cy = (real)cy_, fxb = (real)fxb_;
    const real min_depth = (real)min_depth_, min_disparity = (real)(fxb_ / 1e4), nan_ = (real)NAN;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t y = 0; y < h; ++y) {
        for (int64_t x = 0; x < w; ++x) {
            const int64_t p = y * w + x;
            const real d = d0[p];
            const int point_ok = isfinite(d) && d > min_disparity;
            const int64_t r = row[p];
            d0_out[p] = (valid0[p] && point_ok) ? d : nan_;
            source[p] = r >= 0 ? ids[r] : -1;
            int ok = valid0[p] && point_ok && r >= 0;
            real x1 = 0, y1 = 0, z1 = 0, x0 = 0, y0 = 0, z0 = 0;
            if (ok) {
                z0 = fxb / d;
                x0 = ((real)x - cx) * z0 / fx;
                y0 = ((real)y - cy) * z0 / fy;
                const real *m = motions + r * 12;
                x1 = m[3] + m[0] * x0 + m[1] * y0 + m[2] * z0;
                y1 = m[7] + m[4] * x0 + m[5] * y0 + m[6] * z0;
                z1 = m[11] + m[8] * x0 + m[9] * y0 + m[10] * z0;
                ok = z1 > min_depth;
            }
            valid[p] = (uint8_t)ok;
            if (ok) {
                d_warp[p] = fxb / z1;
                flow[2 * p] = fx * x1 / z1 + cx - (real)x;
                flow[2 * p + 1] = fy * y1 / z1 + cy - (real)y;
                scene_flow[3 * p] = x1 - x0;
                scene_flow[3 * p + 1] = y1 - y0;
                scene_flow[3 * p + 2] = z1 - z0;
            } else {
                d_warp[p] = flow[2 * p] = flow[2 * p + 1] = nan_;
                scene_flow[3 * p] = scene_flow[3 * p + 1] = scene_flow[3 * p + 2] = nan_;
            }
        }
    }
}
