/* The proposals' ego-motion residuals (drisf_ros/cues/proposals.py, _ego_residuals) in one pass
 * over the pixels (CPU, float32).
 *
 * The eager version streams ~30 full-size intermediates (~40 ms a pair at 1226 x 370 on one
 * core); here each pixel's prediction and both residuals stay in registers. Compiled without
 * -ffast-math (below), which would assume the NaN and infinite projections away; with
 * fused_energies.c by fused.py.
 */

#pragma GCC optimize("no-fast-math")

#include <float.h>
#include <math.h>
#include <stdint.h>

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
void drisf_ego_residuals(int64_t h, int64_t w, const float *x0, const float *flow, const float *d1, const uint8_t *v1,
                         const float *ego, double fx_, double fy_, double cx_, double cy_, double fxb_,
                         double hidden_px_, float *flow_res, float *disp_res, int n_threads) {
    const float fx = (float)fx_, fy = (float)fy_, cx = (float)cx_, cy = (float)cy_, fxb = (float)fxb_;
    const float hidden_px = (float)hidden_px_;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t y = 0; y < h; ++y) {
        for (int64_t x = 0; x < w; ++x) {
            const int64_t p = y * w + x;
            const float *X = x0 + 3 * p;
            const float xp = ego[0] * X[0] + ego[1] * X[1] + ego[2] * X[2] + ego[3];
            const float yp = ego[4] * X[0] + ego[5] * X[1] + ego[6] * X[2] + ego[7];
            const float zp = ego[8] * X[0] + ego[9] * X[1] + ego[10] * X[2] + ego[11];
            const float z = zp > 0.1f ? zp : 0.1f;
            const float pu = fx * xp / z + cx, pv = fy * yp / z + cy;
            const float fu = flow[2 * p], fv = flow[2 * p + 1];
            float fr = hypotf(pu - (float)x - fu, pv - (float)y - fv);
            const int64_t q = nearest((float)y + fv, h) * w + nearest((float)x + fu, w);
            float dr = v1[q] ? fabsf(fxb / z - d1[q]) : 0.0f;
            /* torch: nan_to_num(pu, -1).round().long(), in the image or not */
            const float eu = isnan(pu) ? -1.0f : rintf(pu), ev = isnan(pv) ? -1.0f : rintf(pv);
            if (eu >= 0.0f && eu < (float)w && ev >= 0.0f && ev < (float)h) {
                const int64_t e = (int64_t)ev * w + (int64_t)eu;
                if (v1[e] && d1[e] - fxb / z > hidden_px) fr = dr = 0.0f;
            }
            /* torch's nan_to_num(0): NaN -> 0, inf -> the largest float */
            flow_res[p] = isnan(fr) ? 0.0f : (isinf(fr) ? FLT_MAX : fr);
            disp_res[p] = isnan(dr) ? 0.0f : (isinf(dr) ? FLT_MAX : dr);
        }
    }
}
