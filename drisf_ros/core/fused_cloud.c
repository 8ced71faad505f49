/* The scene-flow point cloud's records (drisf_ros/ros/outputs.py, _points) in one pass over the
 * pixels (CPU; float32 maps in, msg_adapters.pointcloud2.SCENE_FLOW_DTYPE records out).
 *
 * numpy builds them from ~15 passes over ~400 000 kept pixels and 7 strided field copies (~10 ms
 * a pair on one core). Here each kept pixel's record is formed at once, with numpy's arithmetic:
 * the tests in float32 (a Python float compared with a float32 array is a float32, NEP 50), the
 * point in double, in the same order, rounded to float32. So the records are numpy's to the bit;
 * this file is compiled without -ffast-math and without contracted multiply-adds (below).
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
#include <string.h>

/* One SCENE_FLOW_DTYPE record: x y z dx dy dz (float32), instance (uint32); 28 bytes, packed. */
typedef struct {
    float x, y, z, dx, dy, dz;
    uint32_t instance;
} cloud_record;

/* For every stride-th row and column of the (h, w) maps: where the scene flow (h, w, 3) is finite
 * and the disparity finite and above both 0 and min_disparity, one record: the back-projected
 * t0 point z = fxb / d, x = (u - cx) z / fx, y = (v - cy) z / fy (double), its scene flow and its
 * instance id clipped at 0. Records are written in row-major order; returns their number. */
int64_t drisf_cloud_records(int64_t h, int64_t w, int64_t stride, const float *disparity, const float *scene_flow,
                            const int32_t *instances, double fx, double fy, double cx, double cy, double fxb,
                            double min_disparity_, cloud_record *out) {
    const float min_disparity = (float)min_disparity_;
    int64_t n = 0;
    for (int64_t y = 0; y < h; y += stride) {
        for (int64_t x = 0; x < w; x += stride) {
            const int64_t p = y * w + x;
            const float d = disparity[p];
            const float *sf = scene_flow + 3 * p;
            if (!(isfinite(sf[0]) && isfinite(sf[1]) && isfinite(sf[2]) && isfinite(d) && d > 0.0f && d > min_disparity))
                continue;
            const double z = fxb / (double)d;
            cloud_record r;
            r.x = (float)(((double)x - cx) * z / fx);
            r.y = (float)(((double)y - cy) * z / fy);
            r.z = (float)z;
            r.dx = sf[0];
            r.dy = sf[1];
            r.dz = sf[2];
            r.instance = instances[p] > 0 ? (uint32_t)instances[p] : 0u;
            memcpy(out + n, &r, sizeof r);
            ++n;
        }
    }
    return n;
}
