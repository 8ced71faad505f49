/* The flow cue's forward-backward check (drisf_ros/cues/flow.py, forward_backward_valid), in one
 * pass over the pixels (CPU, float32), OpenCV's remap of the backward flow included.
 *
 * numpy makes ~20 full-image passes for it (~6 ms a pair at 1226 x 370, beside remap's ~3).
 * Here each pixel's target, its sample of the backward flow and its round trip stay in
 * registers, with numpy's float32 arithmetic in numpy's order (a Python number beside a float32
 * array is a float32: NEP 50) and remap's, so the mask is numpy's to the bit; compiled without
 * -ffast-math and without contracted multiply-adds (below).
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

/* Pixel (x, y)'s target u = x + F_u, v = y + F_v (float32) of the forward flow F at ``f`` (its
 * two components), and whether both are finite and in [0, right] x [0, bottom]. */
static inline int flow_target(int64_t x, int64_t y, const float *f, float right, float bottom, float *tu, float *tv) {
    *tu = (float)x + f[0];
    *tv = (float)y + f[1];
    return isfinite(*tu) & isfinite(*tv) & (*tu >= 0.0f) & (*tu <= right) & (*tv >= 0.0f) & (*tv <= bottom);
}

/* For every pixel (x, y) of the forward flow F (h, w, 2): its target (flow_target; float32 maps
 * for remap), and inside = 1 where it is inside the image. */
void drisf_flow_targets(int64_t h, int64_t w, const float *flow, float *u, float *v, uint8_t *inside, int n_threads) {
    const float right = (float)(w - 1), bottom = (float)(h - 1);
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t y = 0; y < h; ++y) {
        for (int64_t x = 0; x < w; ++x) {
            const int64_t p = y * w + x;
            float tu, tv;
            inside[p] = (uint8_t)flow_target(x, y, flow + 2 * p, right, bottom, &tu, &tv);
            u[p] = tu;
            v[p] = tv;
        }
    }
}

/* Both passes in one, B sampled here as cv2.remap samples it (INTER_LINEAR, float32 maps of the
 * targets, BORDER_REPLICATE) and only at the targets inside the image: inside = the target of
 * drisf_flow_targets is inside and |F(p) + B(p + F(p))| <= tolerance. The target rounded to 1/32
 * px (half to even), the four weights of OpenCV's table (products of float32 1 - f and f, the
 * row's weight first) and the four terms summed in its order, the last column and row repeated:
 * remap's values to the bit (tested against it), without its maps, its pass over the pixels
 * outside nor its (h, w, 2) output. */
void drisf_forward_backward(int64_t h, int64_t w, const float *flow, const float *backward, double tolerance_,
                            uint8_t *inside, int n_threads) {
    const float tolerance = (float)tolerance_, right = (float)(w - 1), bottom = (float)(h - 1);
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t y = 0; y < h; ++y) {
        for (int64_t x = 0; x < w; ++x) {
            const int64_t p = y * w + x;
            float tu, tv;
            if (!flow_target(x, y, flow + 2 * p, right, bottom, &tu, &tv)) {
                inside[p] = 0;
                continue;
            }
            const long iu = lrintf(tu * 32.0f), iv = lrintf(tv * 32.0f);
            const int64_t sx = iu >> 5, sy = iv >> 5;
            const float ax = (float)(iu & 31) / 32.0f, ay = (float)(iv & 31) / 32.0f;
            const float w00 = (1.0f - ay) * (1.0f - ax), w01 = (1.0f - ay) * ax, w10 = ay * (1.0f - ax), w11 = ay * ax;
            const int64_t sx1 = sx + 1 < w ? sx + 1 : w - 1, sy1 = sy + 1 < h ? sy + 1 : h - 1;
            const float *b00 = backward + 2 * (sy * w + sx), *b01 = backward + 2 * (sy * w + sx1);
            const float *b10 = backward + 2 * (sy1 * w + sx), *b11 = backward + 2 * (sy1 * w + sx1);
            const float su = b00[0] * w00 + b01[0] * w01 + b10[0] * w10 + b11[0] * w11;
            const float sv = b00[1] * w00 + b01[1] * w01 + b10[1] * w10 + b11[1] * w11;
            const float du = flow[2 * p] + su, dv = flow[2 * p + 1] + sv;
            const float uu = du * du, vv = dv * dv;
            inside[p] = (uint8_t)(sqrtf(uu + vv) <= tolerance);
        }
    }
}
