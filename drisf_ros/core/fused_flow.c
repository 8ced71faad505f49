/* The flow cue's forward-backward check (drisf_ros/cues/flow.py, forward_backward_valid) around
 * OpenCV's remap, in two passes over the pixels (CPU, float32).
 *
 * numpy makes ~20 full-image passes for it (~6 ms a pair at 1226 x 370, beside remap's ~2).
 * Here each pixel's target and round trip stay in registers, with numpy's float32 arithmetic in
 * numpy's order (a Python number beside a float32 array is a float32: NEP 50), so the mask is
 * numpy's to the bit; compiled without -ffast-math and without contracted multiply-adds (below).
 *
 * Compiled into one library with fused_energies.c by drisf_ros/core/fused.py.
 */

#pragma GCC optimize("no-fast-math")
#pragma GCC optimize("fp-contract=off")

/* 512-bit vectors where the CPU has them (gcc's tuning picks 256): every loop here computes each
 * element on its own, so the width changes no bit. */
#if defined(__AVX512F__)
#pragma GCC target("prefer-vector-width=512")
#endif

#include <math.h>
#include <stdint.h>

/* For every pixel (x, y) of the forward flow F (h, w, 2): its target u = x + F_u, v = y + F_v
 * (float32 maps for remap), and inside = 1 where both are finite and in [0, w - 1] x [0, h - 1]. */
void drisf_flow_targets(int64_t h, int64_t w, const float *flow, float *u, float *v, uint8_t *inside, int n_threads) {
    const float right = (float)(w - 1), bottom = (float)(h - 1);
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t y = 0; y < h; ++y) {
        for (int64_t x = 0; x < w; ++x) {
            const int64_t p = y * w + x;
            const float tu = (float)x + flow[2 * p], tv = (float)y + flow[2 * p + 1];
            u[p] = tu;
            v[p] = tv;
            inside[p] = (uint8_t)(isfinite(tu) & isfinite(tv) & (tu >= 0.0f) & (tu <= right) & (tv >= 0.0f) &
                                  (tv <= bottom));
        }
    }
}

/* inside &= |F(p) + B(p + F(p))| <= tolerance, with B already sampled at the targets (h, w, 2). */
void drisf_round_trip(int64_t n, const float *flow, const float *sampled, double tolerance_, uint8_t *inside,
                      int n_threads) {
    const float tolerance = (float)tolerance_;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t p = 0; p < n; ++p) {
        const float du = flow[2 * p] + sampled[2 * p], dv = flow[2 * p + 1] + sampled[2 * p + 1];
        const float uu = du * du, vv = dv * dv;
        inside[p] = (uint8_t)(inside[p] & (sqrtf(uu + vv) <= tolerance));
    }
}
