/* The pictures of drisf_ros/viz/colour.py: the Middlebury-wheel flow and scene-flow pictures (two
 * passes around numpy's arctan2, see drisf_wheel_vectors), the disparity and the instance
 * pictures (CPU, uint8 RGB out; the replay writes all four every pair).
 *
 * numpy builds a full-resolution picture from ~25 full-size temporaries (~100 ms at 1226 x 370).
 * Here each pixel's colour is formed in registers, with the same arithmetic in the same order as
 * colour.py (float32, and double where numpy's promotion makes it so): the colours are exactly
 * numpy's. This file is compiled without -ffast-math and without contracted multiply-adds
 * (below): the wheel's seam depends on the sign of a zero, which fast-math may drop, and a fused
 * multiply-add rounds once where numpy rounds twice.
 *
 * Compiled into one library with fused_energies.c by drisf_ros/core/fused.py.
 */

#pragma GCC optimize("no-fast-math")
#pragma GCC optimize("fp-contract=off")
/* No errno from sqrtf (of a sum of squares) and no floating-point traps: the same results, and
 * gcc may then form both sides of the colour loop's selects, so the loop vectorises. */
#pragma GCC optimize("no-math-errno")
#pragma GCC optimize("no-trapping-math")

/* 512-bit vectors where the CPU has them (gcc's tuning picks 256): every loop here computes each
 * element on its own, so the width changes no bit. */
#if defined(__AVX512F__)
#pragma GCC target("prefer-vector-width=512")
#endif

#include <math.h>
#include <stddef.h>
#include <stdint.h>

enum { FLOW_PICTURE = 0, SCENE_FLOW_PICTURE = 1 };

/* Each pass below runs over all pixels without a branch (unusable vectors are computed too, and
 * their results not selected), so gcc vectorises it; a per-pixel early exit kept it scalar. The
 * flow (c = 2) and scene-flow (c = 3) vectors have loops of their own, and a missing mask reads
 * as all valid. */
static const uint8_t *mask_or_ones(const uint8_t *valid, int64_t start, uint8_t *ones, int count) {
    if (valid != NULL) return valid + start;
    for (int i = 0; i < count; ++i) ones[i] = 1;
    return ones;
}

#define PIXEL_BLOCK 1024

/* The largest norm of the usable (all components finite, valid) vectors of x (n of c float32, the
 * squares summed in order), or -1 when none is usable. sqrtf is monotone and correctly rounded,
 * so the root of the largest square is the largest root. */
double drisf_max_norm(int64_t n, int64_t c, const float *x, const uint8_t *valid) {
    float best = -1.0f;
    uint8_t ones[PIXEL_BLOCK];
    for (int64_t start = 0; start < n; start += PIXEL_BLOCK) {
        const int count = (int)(n - start < PIXEL_BLOCK ? n - start : PIXEL_BLOCK);
        const uint8_t *ok = mask_or_ones(valid, start, ones, count);
        const float *p = x + start * c;
        if (c == 2) {
#pragma omp simd reduction(max : best)
            for (int i = 0; i < count; ++i) {
                const float a = p[2 * i], b = p[2 * i + 1];
                const float sq = a * a + b * b;
                const int use = (ok[i] != 0) & isfinite(a) & isfinite(b);
                best = use && sq > best ? sq : best;
            }
        } else {
#pragma omp simd reduction(max : best)
            for (int i = 0; i < count; ++i) {
                const float a = p[3 * i], b = p[3 * i + 1], d = p[3 * i + 2];
                const float sq = a * a + b * b + d * d;
                const int use = (ok[i] != 0) & isfinite(a) & isfinite(b) & isfinite(d);
                best = use && sq > best ? sq : best;
            }
        }
    }
    return best < 0.0f ? -1.0 : (double)sqrtf(best);
}

/* The wheel pictures in two passes around numpy's arctan2 (fused.wheel_picture): numpy's float32
 * arctan2 is vectorised and ~10x faster than a call to atan2f per pixel, and with its angles the
 * colours are exactly colour.py's.
 *
 * Pass 1: the unit-normalised (u, v) of every pixel that takes a wheel colour (need[i] = 1) into
 * uv (n x 2); for the others need[i] = 0, uv = 0 and grey[i] their grey level: 0 (black) for an
 * unusable pixel, by its magnitude for a scene-flow vector with no ground-plane part. x: n vectors
 * of c float32 (c = 2 for FLOW_PICTURE, 3 for SCENE_FLOW_PICTURE), saturation at max_norm. */
void drisf_wheel_vectors(int64_t n, int64_t c, const float *x, const uint8_t *valid, int mode, double max_norm,
                         float *uv, uint8_t *need, uint8_t *grey, int n_threads) {
    const float scale_norm = (float)max_norm;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t start = 0; start < n; start += PIXEL_BLOCK) {
        const int count = (int)(n - start < PIXEL_BLOCK ? n - start : PIXEL_BLOCK);
        uint8_t ones[PIXEL_BLOCK];
        const uint8_t *ok = mask_or_ones(valid, start, ones, count);
        const float *p = x + start * c;
        float *q = uv + 2 * start;
        uint8_t *wheel = need + start, *level = grey + start;
        if (mode == FLOW_PICTURE) {
            for (int i = 0; i < count; ++i) {
                const float a = p[2 * i], b = p[2 * i + 1];
                const int use = (ok[i] != 0) & isfinite(a) & isfinite(b);
                q[2 * i] = use ? a / scale_norm : 0.0f;
                q[2 * i + 1] = use ? b / scale_norm : 0.0f;
                wheel[i] = (uint8_t)use;
                level[i] = 0;
            }
            continue;
        }
        for (int i = 0; i < count; ++i) {
            const float a = p[3 * i], b = p[3 * i + 1], d = p[3 * i + 2];
            const int use = (ok[i] != 0) & isfinite(a) & isfinite(b) & isfinite(d);
            const float mag = sqrtf(a * a + b * b + d * d);
            const float ground = sqrtf(a * a + d * d);
            const int vertical = (ground == 0.0f) & (mag > 0.0f); /* purely vertical motion: grey */
            float g = mag / scale_norm;
            g = g < 0.0f ? 0.0f : (g > 1.0f ? 1.0f : g);
            const uint8_t vertical_grey = (uint8_t)(255.0f * (1.0f - g));
            const float scale = ground > 0.0f ? mag / (ground * scale_norm) : 0.0f;
            /* Wheel direction from (dx, -dz): the wheel's "v" points down the picture, towards the camera. */
            const int on_wheel = use & !vertical;
            q[2 * i] = on_wheel ? a * scale : 0.0f;
            q[2 * i + 1] = on_wheel ? -d * scale : 0.0f;
            wheel[i] = (uint8_t)on_wheel;
            level[i] = use & vertical ? vertical_grey : 0;
        }
    }
}

/* Pass 2, colour.py _wheel_colour for the pixels with need[i]: angle[i] = arctan2(-(v + 0), -u) / pi
 * (numpy, float32); radius > 1 darkened by 0.75. Like numpy, the interpolation weight and the
 * colour are double (fk - k0 mixes float32 with an integer there). Each block's colours are
 * formed for every pixel without a branch (the compiler vectorises that loop; the others' uv and
 * angles are finite, their colours unused), then written out: the wheel colour where need[i],
 * grey[i] in all three channels elsewhere. */
/* One channel of a wheel colour: between wheel entries w0 and w1 by f, whitened inside the unit
 * radius or darkened outside it, clipped to [0, 1], times 255 truncated. */
static inline uint8_t wheel_channel(float w0, float w1, double f, int inside, float rad) {
    double c = (double)w0 * (1.0 - f) + (double)w1 * f;
    c = inside ? 1.0 - (double)rad * (1.0 - c) : c * 0.75;
    c = c < 0.0 ? 0.0 : (c > 1.0 ? 1.0 : c);
    return (uint8_t)(int)(c * 255.0);
}
void drisf_wheel_colours(int64_t n, const float *uv, const float *angle, const uint8_t *need, const uint8_t *grey,
                         const float *wheel, int64_t ncols, uint8_t *out, int n_threads) {
    const float half = (float)((ncols - 1) / 2.0);
    const int last = (int)ncols - 1;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t start = 0; start < n; start += PIXEL_BLOCK) {
        const int count = (int)(n - start < PIXEL_BLOCK ? n - start : PIXEL_BLOCK);
        const float *q = uv + 2 * start, *a = angle + start;
        uint8_t red[PIXEL_BLOCK], green[PIXEL_BLOCK], blue[PIXEL_BLOCK];
        for (int i = 0; i < count; ++i) {
            const float u = q[2 * i], v = q[2 * i + 1];
            const float rad = sqrtf(u * u + v * v);
            const float fk = (a[i] + 1.0f) * half;
            int k0 = (int)fk; /* fk >= 0: truncation is the floor */
            k0 = k0 > last ? last : k0;
            const double f = (double)fk - (double)k0;
            const int k1 = k0 == last ? 0 : k0 + 1;
            const int inside = rad <= 1.0f;
            red[i] = wheel_channel(wheel[k0 * 3], wheel[k1 * 3], f, inside, rad);
            green[i] = wheel_channel(wheel[k0 * 3 + 1], wheel[k1 * 3 + 1], f, inside, rad);
            blue[i] = wheel_channel(wheel[k0 * 3 + 2], wheel[k1 * 3 + 2], f, inside, rad);
        }
        const uint8_t *wanted = need + start, *level = grey + start;
        uint8_t *rgb = out + 3 * start;
        for (int i = 0; i < count; ++i) {
            rgb[3 * i] = wanted[i] ? red[i] : level[i];
            rgb[3 * i + 1] = wanted[i] ? green[i] : level[i];
            rgb[3 * i + 2] = wanted[i] ? blue[i] : level[i];
        }
    }
}

/* One channel of a disparity colour: w of knot a and rest of knot b, times 255, clipped, truncated. */
static inline uint8_t disparity_channel(float w, float rest, float a, float b) {
    float col = (w * a + rest * b) * 255.0f;
    col = col < 0.0f ? 0.0f : (col > 255.0f ? 255.0f : col);
    return (uint8_t)(int)col;
}

/* colour.py disparity_to_colour for n float32 disparities d (valid 0/1 or NULL): the devkit's
 * piecewise-linear false colours with the same float32 arithmetic in the same order as numpy
 * (the bin is found by comparing in double, as numpy's searchsorted against float64 edges does).
 * edges: the 7 upper bin edges (float64), starts: the 8 bin starts and scales: the 7 bin widths'
 * reciprocals (float32), knots: 8 x 3 float32 colours. Unusable pixels are black. */
void drisf_disparity_picture(int64_t n, const float *d, const uint8_t *valid, float max_disp, const double *edges,
                             const float *starts, const float *scales, const float *knots, uint8_t *out, int n_threads) {
    /* Blocks as the wheel's colours: every pixel's colour without a branch (an unusable one from
     * disparity 0, then painted black), so the loop vectorises. */
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t start = 0; start < n; start += PIXEL_BLOCK) {
        const int count = (int)(n - start < PIXEL_BLOCK ? n - start : PIXEL_BLOCK);
        const float *x = d + start;
        uint8_t red[PIXEL_BLOCK], green[PIXEL_BLOCK], blue[PIXEL_BLOCK], usable[PIXEL_BLOCK];
        for (int i = 0; i < count; ++i) {
            const int ok = isfinite(x[i]) && (valid == NULL || valid[start + i] != 0);
            float val = (ok ? x[i] : 0.0f) / max_disp;
            val = val < 0.0f ? 0.0f : (val > 1.0f ? 1.0f : val);
            /* numpy counts all 7 edges and clips to 6: counting the first 6 is the same. */
            const double dv = (double)val;
            const int k = (edges[0] <= dv) + (edges[1] <= dv) + (edges[2] <= dv) + (edges[3] <= dv) + (edges[4] <= dv) +
                          (edges[5] <= dv);
            const float w = 1.0f - (val - starts[k]) * scales[k];
            const float rest = 1.0f - w;
            red[i] = disparity_channel(w, rest, knots[k * 3], knots[(k + 1) * 3]);
            green[i] = disparity_channel(w, rest, knots[k * 3 + 1], knots[(k + 1) * 3 + 1]);
            blue[i] = disparity_channel(w, rest, knots[k * 3 + 2], knots[(k + 1) * 3 + 2]);
            usable[i] = (uint8_t)ok;
        }
        uint8_t *rgb = out + 3 * start;
        for (int i = 0; i < count; ++i) {
            rgb[3 * i] = usable[i] ? red[i] : 0;
            rgb[3 * i + 1] = usable[i] ? green[i] : 0;
            rgb[3 * i + 2] = usable[i] ? blue[i] : 0;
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
