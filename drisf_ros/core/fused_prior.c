/* The motion prior's static-world flow (drisf_ros/core/motion_prior.py, static_flow) in one pass
 * over the pixels (CPU, float32).
 *
 * numpy makes ~15 full-image passes for it (~7 ms a flow at 1226 x 370; a pair that skipped sets
 * predicts two). Here each pixel's moved point and flow stay in registers, with numpy's float32
 * arithmetic in numpy's order (a Python float beside a float32 array is a float32: NEP 50), so
 * the flow is numpy's to the bit; compiled without -ffast-math and without contracted
 * multiply-adds (below).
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

#include <stdint.h>

/* For every pixel of the (h, w) disparity d (> 0 everywhere: holes filled): z = fxb / d, the
 * point z * ray moved by [R | t] (rt: 12 float32, row-major) with ray = (ray_u[x], ray_v[y], 1),
 * and its flow fx mx / mz + (cx - x), fy my / mz + (cy - y) where mz > 0.1; 0 elsewhere (behind
 * the camera). flow (h, w, 2). */
void drisf_static_flow(int64_t h, int64_t w, const float *d, const float *ray_u, const float *ray_v, const float *rt,
                       double fx_, double fy_, double cx_, double cy_, double fxb_, float *flow, int n_threads) {
    const float fx = (float)fx_, fy = (float)fy_, cx = (float)cx_, cy = (float)cy_, fxb = (float)fxb_;
    const float near = (float)0.1;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t y = 0; y < h; ++y) {
        const float rv = ray_v[y];
        for (int64_t x = 0; x < w; ++x) {
            const int64_t p = y * w + x;
            const float z = fxb / d[p];
            const float ru = ray_u[x];
            const float mx = z * ((rt[0] * ru + rt[1] * rv) + rt[2]) + rt[3];
            const float my = z * ((rt[4] * ru + rt[5] * rv) + rt[6]) + rt[7];
            const float mz = z * ((rt[8] * ru + rt[9] * rv) + rt[10]) + rt[11];
            if (mz > near) {
                const float inv_z = 1.0f / mz;
                flow[2 * p] = fx * mx * inv_z + (cx - (float)x);
                flow[2 * p + 1] = fy * my * inv_z + (cy - (float)y);
            } else {
                flow[2 * p] = flow[2 * p + 1] = 0.0f;
            }
        }
    }
}
