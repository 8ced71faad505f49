/* The Middlebury-wheel pictures of drisf_ros/viz/colour.py (flow_to_colour, scene_flow_to_colour)
 * in one pass over the pixels (CPU, float32 vectors, uint8 RGB out); its disparity and instance
 * pictures likewise (the replay writes all four every pair).
 *
 * numpy builds a full-resolution picture from ~25 full-size temporaries (~100 ms at 1226 x 370);
 * the replay writes two of them every pair. Here each pixel's colour is formed in registers, with
 * the same float32 arithmetic in the same order as colour.py; only atan2f and numpy's arctan2
 * may round differently, which moves a few pixels in a million by one level. This file is
 * compiled without -ffast-math (below): the wheel's seam depends on the sign of a zero, which
 * fast-math may drop.
 *
 * Compiled into one library with fused_energies.c by drisf_ros/core/fused.py.
 */

#pragma GCC optimize("no-fast-math")
/* Nor contracted multiply-adds: the disparity picture rounds as numpy does, one operation at a time. */
#pragma GCC optimize("fp-contract=off")

#include <math.h>
#include <stddef.h>
#include <stdint.h>

#define PI_F 3.14159265358979323846f

enum { FLOW_PICTURE = 0, SCENE_FLOW_PICTURE = 1 };

/* Whether vector i (c components) is finite and valid, and its norm (float32, summed in order). */
static int usable(const float *x, int64_t c, const uint8_t *valid, int64_t i, float *norm) {
    const float *p = x + i * c;
    float sq = 0.0f;
    for (int64_t k = 0; k < c; ++k) {
        if (!isfinite(p[k])) return 0;
        sq += p[k] * p[k];
    }
    *norm = sqrtf(sq);
    return valid == NULL || valid[i] != 0;
}

/* The largest norm of the usable vectors of x (n of c float32), or -1 when none is usable. */
double drisf_max_norm(int64_t n, int64_t c, const float *x, const uint8_t *valid) {
    float best = -1.0f;
    for (int64_t i = 0; i < n; ++i) {
        float norm;
        if (usable(x, c, valid, i, &norm) && norm > best) best = norm;
    }
    return (double)best;
}

/* colour.py _wheel_colour for one unit-normalised (u, v): rgb[0..2]. */
static void wheel_colour(float u, float v, const float *wheel, int64_t ncols, uint8_t *rgb) {
    const float rad = sqrtf(u * u + v * v);
    /* -(v + 0): a zero v of either sign gives -0, so exact rightward motion is wheel entry 0. */
    const float a = atan2f(-(v + 0.0f), -u) / PI_F;
    const float fk = (a + 1.0f) * (float)((ncols - 1) / 2.0);
    const int64_t k0 = (int64_t)fk;
    const float f = fk - (float)k0;
    const int64_t k1 = k0 + 1 == ncols ? 0 : k0 + 1;
    for (int c = 0; c < 3; ++c) {
        float col = wheel[k0 * 3 + c] * (1.0f - f) + wheel[k1 * 3 + c] * f;
        col = rad <= 1.0f ? 1.0f - rad * (1.0f - col) : col * 0.75f;
        col = col < 0.0f ? 0.0f : (col > 1.0f ? 1.0f : col);
        rgb[c] = (uint8_t)(col * 255.0f);
    }
}

/* The picture of x (n vectors of c float32; c = 2 for FLOW_PICTURE, 3 for SCENE_FLOW_PICTURE) with
 * saturation at max_norm, into out (n x 3 uint8); wheel (ncols x 3) in [0, 1]. Unusable pixels
 * are black; a scene-flow vector with no ground-plane part is grey by its magnitude. */
void drisf_wheel_picture(int64_t n, int64_t c, const float *x, const uint8_t *valid, int mode, double max_norm,
                         const float *wheel, int64_t ncols, uint8_t *out, int n_threads) {
    const float scale_norm = (float)max_norm;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t i = 0; i < n; ++i) {
        uint8_t *rgb = out + i * 3;
        float mag;
        if (!usable(x, c, valid, i, &mag)) {
            rgb[0] = rgb[1] = rgb[2] = 0;
            continue;
        }
        const float *p = x + i * c;
        if (mode == FLOW_PICTURE) {
            wheel_colour(p[0] / scale_norm, p[1] / scale_norm, wheel, ncols, rgb);
            continue;
        }
        const float ground = sqrtf(p[0] * p[0] + p[2] * p[2]);
        if (ground == 0.0f && mag > 0.0f) {  /* purely vertical motion */
            float g = mag / scale_norm;
            g = g < 0.0f ? 0.0f : (g > 1.0f ? 1.0f : g);
            rgb[0] = rgb[1] = rgb[2] = (uint8_t)(255.0f * (1.0f - g));
            continue;
        }
        const float scale = ground > 0.0f ? mag / (ground * scale_norm) : 0.0f;
        wheel_colour(p[0] * scale, -p[2] * scale, wheel, ncols, rgb);
    }
}

/* colour.py disparity_to_colour for n float32 disparities d (valid 0/1 or NULL): the devkit's
 * piecewise-linear false colours with the same float32 arithmetic in the same order as numpy
 * (the bin is found by comparing in double, as numpy's searchsorted against float64 edges does).
 * edges: the 7 upper bin edges (float64), starts: the 8 bin starts and scales: the 7 bin widths'
 * reciprocals (float32), knots: 8 x 3 float32 colours. Unusable pixels are black. */
void drisf_disparity_picture(int64_t n, const float *d, const uint8_t *valid, float max_disp, const double *edges,
                             const float *starts, const float *scales, const float *knots, uint8_t *out, int n_threads) {
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t i = 0; i < n; ++i) {
        uint8_t *rgb = out + i * 3;
        const float x = d[i];
        if (!isfinite(x) || (valid != NULL && valid[i] == 0)) {
            rgb[0] = rgb[1] = rgb[2] = 0;
            continue;
        }
        float val = x / max_disp;
        val = val < 0.0f ? 0.0f : (val > 1.0f ? 1.0f : val);
        int k = 0;
        /* numpy counts all 7 edges and clips to 6: counting the first 6 is the same. */
        for (int j = 0; j < 6; ++j) k += edges[j] <= (double)val;
        const float w = 1.0f - (val - starts[k]) * scales[k];
        const float rest = 1.0f - w;
        for (int c = 0; c < 3; ++c) {
            const float a = w * knots[k * 3 + c];
            const float b = rest * knots[(k + 1) * 3 + c];
            float col = (a + b) * 255.0f;
            col = col < 0.0f ? 0.0f : (col > 255.0f ? 255.0f : col);
            rgb[c] = (uint8_t)col;
        }
    }
}

/* colour.py instance_colours: out[i] = table[ids[i] - lo] (n ids, int64, all in [lo, lo + count)). */
void drisf_table_picture(int64_t n, const int64_t *ids, int64_t lo, const uint8_t *table, uint8_t *out, int n_threads) {
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t i = 0; i < n; ++i) {
        const uint8_t *src = table + (ids[i] - lo) * 3;
        uint8_t *rgb = out + i * 3;
        rgb[0] = src[0];
        rgb[1] = src[1];
        rgb[2] = src[2];
    }
}
