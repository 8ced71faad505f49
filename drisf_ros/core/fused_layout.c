/* Per-point layouts in one pass each (CPU, float32): problem.build_problem's gather of dense
 * pixels, and ransac.ransac's centred point matrix with its error weights; and other per-pixel
 * and per-point passes that must give the eager results to the bit (the proposals' same-as-ego
 * disagreement, the ground plane's counts and band, assign's motion costs and road band, scene's static test,
 * raw flow without depth and ego-check samples, compose's D1 sample, the occlusion test, backproject).
 *
 * The eager versions make ~40 (gather) and ~15 (RANSAC) passes over the points, each writing a
 * new tensor (with a 100 000-point background that is ~10 and ~4 ms a problem on one core); here
 * each point's quantities are formed in registers. The arithmetic is torch's, operation by
 * operation and in the same order (backproject's reciprocal-then-multiply, grid_sample's
 * normalise-unnormalise round trip and its bilinear sum, a chain of fused multiply-adds in
 * torch's vectorised kernel, as is its norm of a 3-vector), so the results are the eager ones to
 * the bit. That is why this file is compiled without -ffast-math (fused.IEEE_SOURCES) and
 * without contracted multiply-adds (below) other than the explicit fmaf.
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

#include <float.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* torch.nan_to_num(x, 0.0): NaN -> 0, +-inf -> +-the largest float; as selects, so the loops
 * that use it vectorise. */
#define NAN_TO_NUM(x) (isnan(x) ? 0.0f : (isinf(x) ? ((x) > 0 ? FLT_MAX : -FLT_MAX) : (x)))

/* backproject(): X = ((u - cx) z / fx, (v - cy) z / fy, z) with z = (1 / d) fxb, where d is
 * finite and above min_disparity; elsewhere d is taken as 1 and the point is invalid. */
static int backproject(float u, float v, float d, float fx, float fy, float cx, float cy, float fxb,
                       float min_disparity, float *out) {
    const int ok = isfinite(d) && d > min_disparity;
    const float dd = ok ? d : 1.0f;
    const float z = (1.0f / dd) * fxb;
    out[0] = (u - cx) * z / fx;
    out[1] = (v - cy) * z / fy;
    out[2] = z;
    return ok;
}

/* grid_sample's coordinate (align_corners, border padding): normalised by sample_image, then
 * unnormalised and clipped inside the image as the CPU kernel does. */
static float sample_coordinate(float q, int64_t n) {
    const float norm = 2.0f * q / (float)(n > 1 ? n - 1 : 1) - 1.0f;
    const float scale = (float)(n - 1) / 2.0f;
    float x = (norm + 1.0f) * scale;
    x = x > 0.0f ? x : 0.0f;
    return x < (float)(n - 1) ? x : (float)(n - 1);
}

/* grid_sample's bilinear read (align_corners, border padding) at pixel coordinate (qu, qv) of an
 * (h, w) image (under 2^31 pixels): the four corner weights, the north-west pixel and its east,
 * south and south-east neighbours; one beyond the last column or row stays at the north-west
 * pixel, its weight is 0 and the caller reads 0 there (has_e, has_s). */
typedef struct {
    float nw, ne, sw, se;
    int32_t at, at_e, at_s, at_se;
    int has_e, has_s;
} Bilinear;

static inline Bilinear bilinear_at(float qu, float qv, int32_t w, int32_t h) {
    Bilinear b;
    const float x = sample_coordinate(qu, w), y = sample_coordinate(qv, h);
    /* floor of coordinates in [0, n - 1]: the truncation (floorf would not vectorise) */
    const float xw = (float)(int32_t)x, yn = (float)(int32_t)y;
    const float tx = x - xw, e = 1.0f - tx, ty = y - yn, s = 1.0f - ty;
    b.nw = s * e, b.ne = s * tx, b.sw = ty * e, b.se = ty * tx;
    const int32_t ix = (int32_t)xw, iy = (int32_t)yn;
    b.has_e = ix + 1 < w, b.has_s = iy + 1 < h;
    b.at = iy * w + ix;
    b.at_e = b.has_e ? b.at + 1 : b.at, b.at_s = b.has_s ? b.at + w : b.at;
    b.at_se = b.has_e & b.has_s ? b.at + w + 1 : b.at;
    return b;
}

/* c ? a : b for 0/1 c, on the bits: a float select on a flag lets gcc fold the isfinite of
 * backproject's input into a boolean select that its vectoriser rejects. */
static inline float pick(int c, float a, float b) {
    int32_t ai, bi;
    memcpy(&ai, &a, 4);
    memcpy(&bi, &b, 4);
    const int32_t take = -(int32_t)c, chosen = (ai & take) | (bi & ~take);
    float out;
    memcpy(&out, &chosen, 4);
    return out;
}

/* The slots [first, last) of drisf_gather_pixels, in vector lanes: 32-bit pixel indices (the
 * caller keeps images under 2^31 pixels), the row by a multiplication corrected by one where it
 * rounds across a row, every read unconditional (each index is inside its array), and the
 * per-pixel flags as 32-bit words (flag32: bit 0 valid1, bit 1 flow_ok), so that no lane needs a
 * branch or a byte gather. */
static void gather_slots(int64_t first, int64_t last, int32_t h, int32_t w, const int64_t *index, const uint8_t *real,
                         const float *d0, const float *grey0, const float *flow, const float *d1, const int32_t *flag32,
                         float fx, float fy, float cx, float cy, float fxb, float min_disparity, float d1_edge_px,
                         float *pixels, float *points0, float *points1, float *flow_out, float *intensity0,
                         uint8_t *valid, uint8_t *flow_valid, uint8_t *rigid_valid) {
    const float full_weight = (float)(1 - 1e-6);
    const double inv_w = 1.0 / (double)w;
    const float last_x = (float)(w - 1), last_y = (float)(h - 1);
#pragma omp simd
    for (int64_t i = first; i < last; ++i) {
        const int32_t p = (int32_t)index[i];
        int32_t row = (int32_t)((double)p * inv_w);
        row -= row * w > p;
        row += (row + 1) * w <= p;
        const float u = (float)(p - row * w), v = (float)row;
        pixels[2 * i] = u;
        pixels[2 * i + 1] = v;
        const int is_real = real[i] != 0;
        const int ok0 = backproject(u, v, pick(is_real, d0[p], 1.0f), fx, fy, cx, cy, fxb, min_disparity, points0 + 3 * i);
        float fu = flow[2 * p], fv = flow[2 * p + 1];
        const int fl_ok = ((flag32[p] & 2) != 0) & isfinite(fu) & isfinite(fv);
        fu = pick(fl_ok, fu, 0.0f);
        fv = pick(fl_ok, fv, 0.0f);
        flow_out[2 * i] = fu;
        flow_out[2 * i + 1] = fv;
        intensity0[i] = grey0[p];
        const float qu = u + fu, qv = v + fv;
        const int inside = (qu >= 0.0f) & (qu <= last_x) & (qv >= 0.0f) & (qv <= last_y);
        /* Bilinear D1 and its validity weight at q. */
        const Bilinear b = bilinear_at(qu, qv, w, h);
        const float r_nw = NAN_TO_NUM(d1[b.at]), r_ne = NAN_TO_NUM(d1[b.at_e]);
        const float r_sw = NAN_TO_NUM(d1[b.at_s]), r_se = NAN_TO_NUM(d1[b.at_se]);
        const float d_nw = r_nw, d_ne = b.has_e ? r_ne : 0.0f, d_sw = b.has_s ? r_sw : 0.0f;
        const float d_se = b.has_e & b.has_s ? r_se : 0.0f;
        const int g_nw = flag32[b.at] & 1, g_ne = flag32[b.at_e] & 1, g_sw = flag32[b.at_s] & 1, g_se = flag32[b.at_se] & 1;
        const float v_nw = g_nw ? 1.0f : 0.0f, v_ne = b.has_e & g_ne ? 1.0f : 0.0f;
        const float v_sw = b.has_s & g_sw ? 1.0f : 0.0f, v_se = b.has_e & b.has_s & g_se ? 1.0f : 0.0f;
        /* torch's kernel sums the four products as a chain of fused multiply-adds. */
        const float d1q = fmaf(d_se, b.se, fmaf(d_sw, b.sw, fmaf(d_ne, b.ne, d_nw * b.nw)));
        const float weight = fmaf(v_se, b.se, fmaf(v_sw, b.sw, fmaf(v_ne, b.ne, v_nw * b.nw)));
        /* The 2 x 2 block at floor(q) clamped into the image, border replicated (problem._neighbour_spread). */
        /* (clamped into the image, then truncated: the floor clamped, as the bounds are whole) */
        const float rf = qv < 0.0f ? 0.0f : (qv > last_y ? last_y : qv), cf = qu < 0.0f ? 0.0f : (qu > last_x ? last_x : qu);
        const int32_t r0 = (int32_t)rf, c0 = (int32_t)cf;
        const int32_t r1 = r0 + 1 < h ? r0 + 1 : h - 1, c1 = c0 + 1 < w ? c0 + 1 : w - 1;
        const float b0 = NAN_TO_NUM(d1[r0 * w + c0]), b1 = NAN_TO_NUM(d1[r0 * w + c1]);
        const float b2 = NAN_TO_NUM(d1[r1 * w + c0]), b3 = NAN_TO_NUM(d1[r1 * w + c1]);
        /* (the four are finite: plain compares give fmaxf's and fminf's values up to the sign of
         * a zero, which hi - lo cannot show) */
        const float hi01 = b0 > b1 ? b0 : b1, hi23 = b2 > b3 ? b2 : b3, lo01 = b0 < b1 ? b0 : b1, lo23 = b2 < b3 ? b2 : b3;
        const float hi = hi01 > hi23 ? hi01 : hi23, lo = lo01 < lo23 ? lo01 : lo23;
        const int d1_ok = (weight > full_weight) & inside & (d1q > 0.0f) & (hi - lo <= d1_edge_px);
        const int ok1 = backproject(qu, qv, pick(d1_ok, d1q, 1.0f), fx, fy, cx, cy, fxb, min_disparity, points1 + 3 * i);
        const int is_valid = is_real & ok0;
        valid[i] = (uint8_t)is_valid;
        flow_valid[i] = (uint8_t)(is_valid & fl_ok);
        rigid_valid[i] = (uint8_t)(is_valid & fl_ok & d1_ok & ok1);
    }
}

/* For each of n slots: ``index`` the pixel (row-major, < h * w < 2^31) and ``real`` 0/1 whether the slot
 * holds one (padding slots read pixel ``index`` too, with D0 taken as 1, as the eager code does).
 * Inputs per pixel: d0, grey0, d1 (h * w), flow (h * w, 2), flow_ok and valid1 (0/1).
 * Outputs per slot: pixels (2), points0 (3), points1 (3), flow (2), intensity0, and the 0/1 flags
 * valid (real, D0 usable), flow_valid (also a finite valid flow) and rigid_valid (also a usable
 * D1 at q = p + flow: inside the image, its four bilinear neighbours valid and within
 * d1_edge_px of each other). Returns 1 where the flags' copy cannot be allocated (nothing
 * written), else 0. */
int drisf_gather_pixels(int64_t n, int64_t h, int64_t w, const int64_t *index, const uint8_t *real, const float *d0,
                        const float *grey0, const float *flow, const uint8_t *flow_ok, const float *d1,
                        const uint8_t *valid1, double fx_, double fy_, double cx_, double cy_, double fxb_,
                        double min_disparity_, double d1_edge_px_, float *pixels, float *points0, float *points1,
                        float *flow_out, float *intensity0, uint8_t *valid, uint8_t *flow_valid, uint8_t *rigid_valid,
                        int n_threads) {
    const float fx = (float)fx_, fy = (float)fy_, cx = (float)cx_, cy = (float)cy_, fxb = (float)fxb_;
    const float min_disparity = (float)min_disparity_, d1_edge_px = (float)d1_edge_px_;
    int32_t *flag32 = malloc(sizeof(int32_t) * (h * w > 0 ? h * w : 1));
    if (flag32 == NULL) return 1;
#pragma omp parallel for simd num_threads(n_threads) schedule(static)
    for (int64_t p = 0; p < h * w; ++p) flag32[p] = (valid1[p] != 0) | ((flow_ok[p] != 0) << 1);
    const int64_t block = 4096, blocks = (n + block - 1) / block;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t b = 0; b < blocks; ++b)
        gather_slots(b * block, b * block + block < n ? b * block + block : n, (int32_t)h, (int32_t)w, index, real, d0,
                     grey0, flow, d1, flag32, fx, fy, cx, cy, fxb, min_disparity, d1_edge_px, pixels, points0, points1,
                     flow_out, intensity0, valid, flow_valid, rigid_valid);
    free(flag32);
    return 0;
}

/* Entry i of a float32 (``single``) or float64 array, as float64 (exact either way). */
static inline double coordinate(const void *points, int single, int64_t i) {
    return single ? (double)((const float *)points)[i] : ((const double *)points)[i];
}

/* usable * X for point i, coordinate q of a chunk's (c, 3) run (float64, the product written
 * out: 0 * NaN is NaN, as the eager product). */
static inline double masked(const void *points, int single, const uint8_t *usable, int64_t first, int64_t i, int q) {
    return (usable[first + i] ? 1.0 : 0.0) * coordinate(points, single, 3 * (first + i) + q);
}

static int64_t ceil_log2(int64_t x) {
    if (x <= 2) return 1;
    int64_t bits = 0;
    for (uint64_t v = (uint64_t)(x - 1); v; v >>= 1) ++bits;
    return bits;
}

/* torch's float64 sum over a chunk's c points of coordinate q (at::native's row_sum: four
 * interleaved partial sums, each by multi_row_sum's four-level cascade, then added in order), so
 * the centres are the eager ones to the bit. */
static double chunk_sum(const void *points, int single, const uint8_t *usable, int64_t first, int64_t c, int q) {
    enum { LEVELS = 4, ROWS = 4 };
    const int64_t size = c / ROWS;
    const int64_t power = ceil_log2(size) / LEVELS > 4 ? ceil_log2(size) / LEVELS : 4;
    const int64_t step = (int64_t)1 << power, level_mask = step - 1;
    double acc[LEVELS][ROWS] = {{0.0}};
    int64_t i = 0;
    while (i + step <= size) {
        for (int64_t j = 0; j < step; ++j, ++i)
            for (int r = 0; r < ROWS; ++r) acc[0][r] += masked(points, single, usable, first, i * ROWS + r, q);
        for (int level = 1; level < LEVELS; ++level) {
            for (int r = 0; r < ROWS; ++r) {
                acc[level][r] += acc[level - 1][r];
                acc[level - 1][r] = 0.0;
            }
            if ((i & (level_mask << (level * power))) != 0) break;
        }
    }
    for (; i < size; ++i)
        for (int r = 0; r < ROWS; ++r) acc[0][r] += masked(points, single, usable, first, i * ROWS + r, q);
    for (int level = 1; level < LEVELS; ++level)
        for (int r = 0; r < ROWS; ++r) acc[0][r] += acc[level][r];
    for (int64_t j = size * ROWS; j < c; ++j) acc[0][0] += masked(points, single, usable, first, j, q);
    return acc[0][0] + acc[0][1] + acc[0][2] + acc[0][3];
}

/* ransac()'s instance centres before the division by the counts: segment_sum((usable[..., None]
 * * X).sum(1)) for points0 and points1 (k, c, 3) as in drisf_ransac_layout, to the bit: each
 * chunk's sum as torch forms it (chunk_sum), then the chunks into their instance in chunk order
 * from 0 (index_add). usable (k, c) 0/1; sum0/sum1 (b, 3). */
void drisf_ransac_centres(int64_t k, int64_t c, const void *points0, const void *points1, int single,
                          const uint8_t *usable, const int64_t *chunk_instance, int64_t b, double *sum0, double *sum1) {
    for (int64_t i = 0; i < 3 * b; ++i) sum0[i] = sum1[i] = 0.0;
    for (int64_t chunk = 0; chunk < k; ++chunk) {
        double *out0 = sum0 + 3 * chunk_instance[chunk], *out1 = sum1 + 3 * chunk_instance[chunk];
        for (int q = 0; q < 3; ++q) {
            /* (0.0 + s: the reduction's output starts at +0 and is added to) */
            out0[q] += 0.0 + chunk_sum(points0, single, usable, chunk * c, c, q);
            out1[q] += 0.0 + chunk_sum(points1, single, usable, chunk * c, c, q);
        }
    }
}

/* ransac()'s per-point layout, for k chunks of c points (points0/points1 (k, c, 3), float32 where
 * ``single``, else float64; read as float64 either way, exactly) whose
 * instances ``chunk_instance`` (k) are centred on ref0/ref1 (b, 3, float64):
 *   points (k, 7, c) and flat (k * c, 7): [X0 - ref0; 1; X1 - ref1] in float32 (centred in float64);
 *   ray_t (k, 3, c) and ray (k * c, 3): X1 / max(|X1|, 1e-9);
 *   a, b, precision (k * c): the error weights of ransac._error_weights and their sum,
 *   from z = max(z1, 1e-3), tau_d = threshold_m + z z (threshold_disparity_px / fxb) and
 *   tau_l = threshold_m + z (threshold_pixel_px / fx): a = 1 / tau_l^2, b = 1 / tau_d^2 - a. */
/* One chunk's points j = 0 .. c - 1 (float type T) into the chunk's rows (7, c) and rays (3, c)
 * and the error weights: each point's operations as they were point by point, on all lanes at
 * once (every one is correctly rounded, and nothing is reassociated or contracted here). */
#define LAYOUT_CHUNK(T)                                                                                  \
    do {                                                                                                 \
        const T *p0 = (const T *)points0 + 3 * first, *p1 = (const T *)points1 + 3 * first;             \
        _Pragma("omp simd")                                                                              \
        for (int64_t j = 0; j < c; ++j) {                                                                \
            const double dx = (double)p1[3 * j], dy = (double)p1[3 * j + 1], dz = (double)p1[3 * j + 2]; \
            rows[j] = (float)((double)p0[3 * j] - r0[0]);                                               \
            rows[c + j] = (float)((double)p0[3 * j + 1] - r0[1]);                                       \
            rows[2 * c + j] = (float)((double)p0[3 * j + 2] - r0[2]);                                   \
            rows[3 * c + j] = 1.0f;                                                                      \
            rows[4 * c + j] = (float)(dx - r1[0]);                                                       \
            rows[5 * c + j] = (float)(dy - r1[1]);                                                       \
            rows[6 * c + j] = (float)(dz - r1[2]);                                                       \
            double norm = sqrt(fma(dz, dz, fma(dy, dy, dx * dx)));                                       \
            norm = norm > 1e-9 ? norm : 1e-9;                                                            \
            rays[j] = (float)(dx / norm);                                                                \
            rays[c + j] = (float)(dy / norm);                                                            \
            rays[2 * c + j] = (float)(dz / norm);                                                        \
            const double z = dz > 1e-3 ? dz : 1e-3;                                                      \
            const double tau_d = z * z * depth_scale + threshold_m;                                      \
            const double tau_l = z * lateral_scale + threshold_m;                                        \
            const double wa = 1.0 / (tau_l * tau_l);                                                     \
            const double wb = 1.0 / (tau_d * tau_d) - wa;                                                \
            a[first + j] = (float)wa;                                                                    \
            b[first + j] = (float)wb;                                                                    \
            precision[first + j] = (float)(wa + wb);                                                     \
        }                                                                                                \
    } while (0)

void drisf_ransac_layout(int64_t k, int64_t c, const void *points0, const void *points1, int single,
                         const int64_t *chunk_instance,
                         const double *ref0, const double *ref1, double fx, double fxb, double threshold_m,
                         double threshold_disparity_px, double threshold_pixel_px, float *points, float *flat,
                         float *ray_t, float *ray, float *a, float *b, float *precision, int n_threads) {
    const double depth_scale = threshold_disparity_px / fxb, lateral_scale = threshold_pixel_px / fx;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t chunk = 0; chunk < k; ++chunk) {
        const double *r0 = ref0 + 3 * chunk_instance[chunk], *r1 = ref1 + 3 * chunk_instance[chunk];
        float *rows = points + chunk * 7 * c, *rays = ray_t + chunk * 3 * c;
        const int64_t first = chunk * c;
        if (single)
            LAYOUT_CHUNK(float);
        else
            LAYOUT_CHUNK(double);
        /* the same values point-major, for the subsets */
        for (int64_t j = 0; j < c; ++j) {
            for (int q = 0; q < 7; ++q) flat[7 * (first + j) + q] = rows[q * c + j];
            for (int q = 0; q < 3; ++q) ray[3 * (first + j) + q] = rays[q * c + j];
        }
    }
}

#undef LAYOUT_CHUNK

/* geometry.backproject for n pixels (u, v) with disparity d: points (n, 3) and ok (n) 0/1. */
void drisf_backproject(int64_t n, const float *u, const float *v, const float *d, double fx_, double fy_, double cx_,
                       double cy_, double fxb_, double min_disparity_, float *points, uint8_t *ok, int n_threads) {
    const float fx = (float)fx_, fy = (float)fy_, cx = (float)cx_, cy = (float)cy_, fxb = (float)fxb_;
    const float min_disparity = (float)min_disparity_;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t i = 0; i < n; ++i)
        ok[i] = (uint8_t)backproject(u[i], v[i], d[i], fx, fy, cx, cy, fxb, min_disparity, points + 3 * i);
}

/* build_problem's choice of pixels: the usable ones (valid0, a finite disparity above 0, and
 * keep where given) of the wanted instances, in scan order. ``slot_of`` (span) maps id - lo to
 * the instance's index among the wanted (-1: not wanted). With starts == NULL, counts (n_slots)
 * the pixels per instance; else writes each instance's pixels from its start in ``gather``, with
 * real = 1 (the rest of gather/real is left as it is: the padding). */
void drisf_select_pixels(int64_t n, const int64_t *ids, const uint8_t *valid0, const float *d0, const uint8_t *keep,
                         int64_t lo, int64_t span, const int64_t *slot_of, int64_t n_slots, int64_t *counts,
                         const int64_t *starts, int64_t *gather, uint8_t *real) {
    if (starts == NULL) {
        for (int64_t s = 0; s < n_slots; ++s) counts[s] = 0;
    } else {
        for (int64_t s = 0; s < n_slots; ++s) counts[s] = starts[s];
    }
    for (int64_t p = 0; p < n; ++p) {
        const int64_t at = ids[p] - lo;
        if (at < 0 || at >= span) continue;
        const int64_t slot = slot_of[at];
        if (slot < 0) continue;
        const float d = d0[p];
        if (!(valid0[p] && d > 0.0f && isfinite(d) && (keep == NULL || keep[p]))) continue;
        if (starts == NULL) {
            ++counts[slot];
        } else {
            gather[counts[slot]] = p;
            real[counts[slot]] = 1;
            ++counts[slot];
        }
    }
}

/* energy_rows.scaled_image's interleaved layout: from the (3, h, w) planes L1, Ix, Iy (float32),
 * the (h, w, 4) rows [L1, fx Ix, fy Iy, 0] the energy kernel reads per pixel. */
void drisf_interleave_image(int64_t n, const float *planes, double fx_, double fy_, float *out, int n_threads) {
    const float fx = (float)fx_, fy = (float)fy_;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t p = 0; p < n; ++p) {
        out[4 * p] = planes[p];
        out[4 * p + 1] = planes[n + p] * fx;
        out[4 * p + 2] = planes[2 * n + p] * fy;
        out[4 * p + 3] = 0.0f;
    }
}

/* One row y of drisf_occlusion_mask (its own function: gcc vectorises the loop here, not inside
 * the OpenMP region). */
__attribute__((noinline))
static void occlusion_row(int64_t h, int64_t w, int64_t y, const float *restrict d0, const float *restrict d1,
                          const float *restrict flow, float threshold, uint8_t *restrict out) {
    const float last_x = (float)(w - 1), last_y = (float)(h - 1), v = (float)y;
    for (int64_t x = 0; x < w; ++x) {
        const float qu = rintf((float)x + NAN_TO_NUM(flow[2 * x])), qv = rintf(v + NAN_TO_NUM(flow[2 * x + 1]));
        const int outside = (qu < 0.0f) | (qu > last_x) | (qv < 0.0f) | (qv > last_y);
        const float cu = qu < 0.0f ? 0.0f : (qu > last_x ? last_x : qu);
        const float cv = qv < 0.0f ? 0.0f : (qv > last_y ? last_y : qv);
        const float d1w = d1[(int64_t)(cv * (float)w + cu)];
        const float d = d0[x];
        out[x] = (uint8_t)(outside | (isfinite(d1w) & isfinite(d) & (fabsf(d1w - d) > threshold)));
    }
}

/* ransac.occlusion_mask: for every pixel p, q = round(p + F(p)) (half to even, NaN flow 0, an
 * infinite one the largest float); occluded where q leaves the image or D1(q) is finite and
 * differs from a finite D0(p) by more than threshold px. d0, d1 (h, w); flow (h, w, 2). */
void drisf_occlusion_mask(int64_t h, int64_t w, const float *d0, const float *d1, const float *flow, double threshold_,
                          uint8_t *out, int n_threads) {
    const float threshold = (float)threshold_;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t y = 0; y < h; ++y) occlusion_row(h, w, y, d0 + y * w, d1, flow + 2 * y * w, threshold, out + y * w);
}

/* compose.sample_disparity for n points (x, y) on the (h, w) t1 disparity d1 with valid1 0/1:
 * the bilinear read, NaN where a point is not finite, leaves [0, w - 1] x [0, h - 1], or has an
 * invalid or non-finite neighbour among its four. In the eager code's float32 operations and
 * order (each rounded, none contracted), so the values are its to the bit. */
void drisf_sample_disparity(int64_t n, int64_t h, int64_t w, const float *d1, const uint8_t *valid1, const float *x,
                            const float *y, float *out, int n_threads) {
    const float right = (float)(w - 1), bottom = (float)(h - 1);
    const int64_t max_x0 = w - 2 > 0 ? w - 2 : 0, max_y0 = h - 2 > 0 ? h - 2 : 0;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t i = 0; i < n; ++i) {
        const float px = x[i], py = y[i];
        const int inside = isfinite(px) && isfinite(py) && px >= 0.0f && px <= right && py >= 0.0f && py <= bottom;
        const float xs = inside ? px : 0.0f, ys = inside ? py : 0.0f;
        int64_t c0 = (int64_t)floorf(xs), r0 = (int64_t)floorf(ys);
        c0 = c0 < 0 ? 0 : (c0 > max_x0 ? max_x0 : c0);
        r0 = r0 < 0 ? 0 : (r0 > max_y0 ? max_y0 : r0);
        const int64_t c1 = c0 + 1 < w - 1 ? c0 + 1 : w - 1, r1 = r0 + 1 < h - 1 ? r0 + 1 : h - 1;
        const float fx = xs - (float)c0, fy = ys - (float)r0;
        const int64_t p00 = r0 * w + c0, p01 = r0 * w + c1, p10 = r1 * w + c0, p11 = r1 * w + c1;
        const int g00 = valid1[p00] && isfinite(d1[p00]), g01 = valid1[p01] && isfinite(d1[p01]);
        const int g10 = valid1[p10] && isfinite(d1[p10]), g11 = valid1[p11] && isfinite(d1[p11]);
        const int good = g00 && g01 && g10 && g11;
        const float d00 = g00 ? d1[p00] : 0.0f, d01 = g01 ? d1[p01] : 0.0f;
        const float d10 = g10 ? d1[p10] : 0.0f, d11 = g11 ? d1[p11] : 0.0f;
        const float gx = 1.0f - fx, gy = 1.0f - fy;
        const float top = gx * d00 + fx * d01, low = gx * d10 + fx * d11;
        const float value = gy * top + fy * low;
        out[i] = inside && good ? value : NAN;
    }
}

/* Point (x, y, z) moved by m (12, row-major [R | t]) as torch's (N, 3) @ R^T + t computes it:
 * each row's products summed in order, none fused, then t added. */
static inline void rigid_move(const float *m, float x, float y, float z, float out[3]) {
    out[0] = ((m[0] * x + m[1] * y) + m[2] * z) + m[3];
    out[1] = ((m[4] * x + m[5] * y) + m[6] * z) + m[7];
    out[2] = ((m[8] * x + m[9] * y) + m[10] * z) + m[11];
}

/* One point's pixel-and-disparity image (fx x / z, fy y / z, fxb / z) under motion m:
 * clamp_min(0.1) keeps NaN, and fxb / z is torch's reciprocal-then-multiply. */
static void moved_image(const float *m, float x, float y, float z, float fx, float fy, float fxb, float out[3]) {
    float moved[3];
    rigid_move(m, x, y, z, moved);
    const float xp = moved[0], yp = moved[1], zp = moved[2];
    const float zc = zp < 0.1f ? 0.1f : zp;
    out[0] = fx * xp / zc;
    out[1] = fy * yp / zc;
    out[2] = (1.0f / zc) * fxb;
}

/* proposals.MotionProposals._same_as_ego's per-point disagreement of two motions a and b (12,
 * row-major): for each of the n points (n, 3) where valid, in order, the norm of the difference
 * of their moved images (torch's norm of a 3-vector: sqrt(fma(z, z, fma(y, y, x x)))), written
 * compacted to out (n floats: every slot is computed first, in vector lanes, then the valid
 * ones are moved forward). Returns how many were written. */
int64_t drisf_motion_disagreement(int64_t n, const float *points, const uint8_t *valid, const float *a, const float *b,
                                  double fx_, double fy_, double fxb_, float *out) {
    const float fx = (float)fx_, fy = (float)fy_, fxb = (float)fxb_;
#pragma omp simd
    for (int64_t i = 0; i < n; ++i) {
        const float *X = points + 3 * i;
        float pa[3], pb[3];
        moved_image(a, X[0], X[1], X[2], fx, fy, fxb, pa);
        moved_image(b, X[0], X[1], X[2], fx, fy, fxb, pb);
        const float dx = pa[0] - pb[0], dy = pa[1] - pb[1], dz = pa[2] - pb[2];
        out[i] = sqrtf(fmaf(dz, dz, fmaf(dy, dy, dx * dx)));
    }
    int64_t written = 0;
    for (int64_t i = 0; i < n; ++i)
        if (valid[i]) out[written++] = out[i];
    return written;
}

/* One point's rigid flow under motion m (12, row-major) as assign.rigid_flow forms it: the point
 * moved (rigid_move), then project(): z at most min_depth taken as 1, u' = fx x / z + cx, v'
 * likewise, D1 = (1 / z) fxb (torch's scalar / tensor); flow = (u' - u, v' - v). */
static void rigid_flow_at(const float *m, const float *X, float u, float v, float fx, float fy, float cx, float cy,
                          float fxb, float min_depth, float out[3]) {
    float moved[3];
    rigid_move(m, X[0], X[1], X[2], moved);
    const float z = moved[2] > min_depth ? moved[2] : 1.0f;
    out[0] = fx * moved[0] / z + cx - u;
    out[1] = fy * moved[1] / z + cy - v;
    out[2] = (1.0f / z) * fxb;
}

/* scene._merge_static's per-pixel disagreement of an object's motion a with the background's b
 * (12 each, row-major): for each of the n pixels (u, v) with t0 disparity d where backproject()
 * holds, in order, max(|flow_a - flow_b|, |D1_a - D1_b|) as the eager code forms it (rigid_flow_at;
 * torch's norm of a 2-vector, sqrt(fma(y, y, x x)); torch.maximum's NaN), written compacted to out
 * (n floats: every slot is computed first, in vector lanes, then the kept ones are moved forward).
 * Returns how many were written. */
int64_t drisf_static_apart(int64_t n, const float *u, const float *v, const float *d, double fx_, double fy_,
                           double cx_, double cy_, double fxb_, double min_disparity_, double min_depth_, const float *a,
                           const float *b, float *out, uint8_t *kept) {
    const float fx = (float)fx_, fy = (float)fy_, cx = (float)cx_, cy = (float)cy_, fxb = (float)fxb_;
    const float min_disparity = (float)min_disparity_, min_depth = (float)min_depth_;
#pragma omp simd
    for (int64_t i = 0; i < n; ++i) {
        float X[3], fa[3], fb[3];
        kept[i] = (uint8_t)backproject(u[i], v[i], d[i], fx, fy, cx, cy, fxb, min_disparity, X);
        rigid_flow_at(a, X, u[i], v[i], fx, fy, cx, cy, fxb, min_depth, fa);
        rigid_flow_at(b, X, u[i], v[i], fx, fy, cx, cy, fxb, min_depth, fb);
        const float dx = fa[0] - fb[0], dy = fa[1] - fb[1];
        const float flow_apart = sqrtf(fmaf(dy, dy, dx * dx)), disparity_apart = fabsf(fa[2] - fb[2]);
        out[i] = (isnan(flow_apart) | isnan(disparity_apart)) ? NAN
                 : (flow_apart > disparity_apart ? flow_apart : disparity_apart);
    }
    int64_t written = 0;
    for (int64_t i = 0; i < n; ++i)
        if (kept[i]) out[written++] = out[i];
    return written;
}

/* geometry.fit_ground_plane's support counts: for each of the m planes (unit normals (m, 3),
 * offsets (m,)), how many of the n points (n, 3) lie within tol of it. MKL's product of an
 * (n, 3) by a (3, 200) matrix chains its three terms in fused multiply-adds, x first (the test
 * checks this against torch), then torch subtracts the offset and compares in float32. */
void drisf_plane_counts(int64_t n, int64_t m, const float *points, const float *normals, const float *offsets,
                        double tol_, int64_t *counts) {
    const float tol = (float)tol_;
    for (int64_t j = 0; j < m; ++j) {
        const float a = normals[3 * j], b = normals[3 * j + 1], c = normals[3 * j + 2], off = offsets[j];
        int64_t count = 0;
#pragma omp simd reduction(+ : count)
        for (int64_t i = 0; i < n; ++i) {
            const float s = fmaf(c, points[3 * i + 2], fmaf(b, points[3 * i + 1], a * points[3 * i]));
            count += fabsf(s - off) < tol;
        }
        counts[j] = count;
    }
}

/* geometry.ground_pixels' band: ok and |n . X - offset| < tol for the n points (n, 3), with
 * torch's (n, 3) by (3,) product (MKL sums the three products in order, none fused). */
void drisf_plane_band(int64_t n, const float *points, const uint8_t *ok, const float *normal, double offset_, double tol_,
                      uint8_t *out, int n_threads) {
    const float a = normal[0], b = normal[1], c = normal[2], off = (float)offset_, tol = (float)tol_;
#pragma omp parallel for simd num_threads(n_threads) schedule(static)
    for (int64_t i = 0; i < n; ++i) {
        const float s = (a * points[3 * i] + b * points[3 * i + 1]) + c * points[3 * i + 2];
        out[i] = (uint8_t)(ok[i] && fabsf(s - off) < tol);
    }
}

/* assign._costs for n pixels at (u, v) (floats) with t0 points x0 (n, 3), flags ok0 and
 * flow_valid, measured flow (n, 2) and brightness grey0: the cost in [0, 1] of explaining each
 * by motion m (12, row-major [R | t]), from the (h, w) t1 disparity d1 with valid1 and grey1.
 * Torch's operations in its order: the (n, 3) by (3, 3) product's rows summed unfused (rigid_move),
 * project's z floor (min_depth; 1 behind it) and fxb's reciprocal-then-multiply, nan_to_num,
 * round half to even, true division by the scalar bounds, a 2-vector norm as
 * sqrt(fma(y, y, x x)), grid_sample's bilinear read (border, align_corners: sample_image) as in
 * the gather, and the weighted sum ((wf cf + wd cd) + wb cb) / sum, so the costs are the eager
 * ones to the bit. Images under 2^31 pixels. */
/* flags[q] (0/1 bytes, n >= 4 of them) read as part of a 32-bit word (a byte cannot be gathered
 * into a vector lane; the word may start anywhere up to n - 4). */
static inline int flag_at(const uint8_t *restrict flags, int32_t q, int32_t last_word) {
    const int32_t base = q < last_word ? q : last_word;
    int32_t word;
    memcpy(&word, flags + base, 4);
    return (word >> (8 * (q - base))) & 0xff;
}

typedef struct {
    float fx, fy, cx, cy, fxb, min_depth, flow_px, disparity_px, brightness, wf, wd, wb, weight_sum;
} CostBounds;

/* Pixels [first, last) of drisf_motion_costs in a function of its own (gcc vectorises the loop
 * here, not inside the OpenMP region), every read unconditional (the bilinear corners are
 * clamped indices; an unused one is not selected). */
__attribute__((noinline))
static void motion_costs_range(int64_t first, int64_t last, int32_t h, int32_t w, const float *restrict u,
                               const float *restrict v, const float *restrict x0, const uint8_t *restrict ok0,
                               const float *restrict flow, const uint8_t *restrict flow_valid,
                               const float *restrict grey0, const float *restrict d1, const uint8_t *restrict valid1,
                               const float *restrict grey1, const float *restrict m, CostBounds k,
                               float *restrict out) {
    const float last_x = (float)(w - 1), last_y = (float)(h - 1);
    const int32_t last_word = h * w < 4 ? 0 : h * w - 4;
    for (int64_t i = first; i < last; ++i) {
        /* rigid_move's sums, written out (an array for its result keeps the loop scalar) */
        const float x = x0[3 * i], y = x0[3 * i + 1], z = x0[3 * i + 2];
        const float xp = ((m[0] * x + m[1] * y) + m[2] * z) + m[3];
        const float yp = ((m[4] * x + m[5] * y) + m[6] * z) + m[7];
        const float zp = ((m[8] * x + m[9] * y) + m[10] * z) + m[11];
        const int front = zp > k.min_depth;
        const float zs = front ? zp : 1.0f;
        const float pu = k.fx * xp / zs + k.cx, pv = k.fy * yp / zs + k.cy, pred_disp = (1.0f / zs) * k.fxb;
        const float du = pu - u[i], dv = pv - v[i];  /* the predicted flow */
        const float tu = u[i] + du, tv = v[i] + dv;  /* its target */
        const int inside = front & (tu >= 0.0f) & (tu <= last_x) & (tv >= 0.0f) & (tv <= last_y);
        const int usable = (ok0[i] != 0) & inside;
        const float fu = flow[2 * i], fv = flow[2 * i + 1];
        const int flow_ok = usable & (flow_valid[i] != 0) & isfinite(fu) & isfinite(fv);
        const float eu = du - NAN_TO_NUM(fu), ev = dv - NAN_TO_NUM(fv);
        const float ratio_f = sqrtf(fmaf(ev, ev, eu * eu)) / k.flow_px;
        const float c_flow = flow_ok ? (ratio_f > 1.0f ? 1.0f : ratio_f) : 0.5f;
        const float su = NAN_TO_NUM(tu), sv = NAN_TO_NUM(tv);
        float ru = rintf(su), rv = rintf(sv);
        ru = ru < 0.0f ? 0.0f : (ru > last_x ? last_x : ru);
        rv = rv < 0.0f ? 0.0f : (rv > last_y ? last_y : rv);
        const int32_t q = (int32_t)rv * w + (int32_t)ru;
        const float d1q = d1[q];
        const int disp_ok = usable & (flag_at(valid1, q, last_word) != 0) & isfinite(d1q);
        const float d1n = NAN_TO_NUM(d1q);
        const int hidden = disp_ok & (d1n - pred_disp > k.disparity_px);
        const int seen = usable & !hidden;
        const float ratio_d = fabsf(pred_disp - d1n) / k.disparity_px;
        const float c_disp = disp_ok & seen ? (ratio_d > 1.0f ? 1.0f : ratio_d) : 0.5f;
        /* sample_image's read of grey1 at the target, as the gather's of D1 */
        const Bilinear b = bilinear_at(su, sv, w, h);
        const float r_ne = grey1[b.at_e], r_sw = grey1[b.at_s], r_se = grey1[b.at_se];
        const float g_nw = grey1[b.at], g_ne = b.has_e ? r_ne : 0.0f;
        const float g_sw = b.has_s ? r_sw : 0.0f, g_se = b.has_e & b.has_s ? r_se : 0.0f;
        const float g1 = fmaf(g_se, b.se, fmaf(g_sw, b.sw, fmaf(g_ne, b.ne, g_nw * b.nw)));
        const float ratio_b = fabsf(g1 - grey0[i]) / k.brightness;
        const float c_bright = seen ? (ratio_b > 1.0f ? 1.0f : ratio_b) : 0.5f;
        out[i] = ((k.wf * c_flow + k.wd * c_disp) + k.wb * c_bright) / k.weight_sum;
    }
}

#define COST_BLOCK 1024

void drisf_motion_costs(int64_t n, int64_t h, int64_t w, const float *u, const float *v, const float *x0,
                        const uint8_t *ok0, const float *flow, const uint8_t *flow_valid, const float *grey0,
                        const float *d1, const uint8_t *valid1, const float *grey1, const float *m, double fx_,
                        double fy_, double cx_, double cy_, double fxb_, double min_depth_, double flow_px_,
                        double disparity_px_, double brightness_, double wf_, double wd_, double wb_, float *out,
                        int n_threads) {
    const CostBounds k = {(float)fx_, (float)fy_, (float)cx_, (float)cy_, (float)fxb_, (float)min_depth_,
                          (float)flow_px_, (float)disparity_px_, (float)brightness_, (float)wf_, (float)wd_, (float)wb_,
                          (float)(wf_ + wd_ + wb_)};
    uint8_t tiny[4] = {0, 0, 0, 0}; /* an image under 4 pixels: its flags padded to one word */
    if (h * w < 4) {
        memcpy(tiny, valid1, (size_t)(h * w));
        valid1 = tiny;
    }
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t first = 0; first < n; first += COST_BLOCK)
        motion_costs_range(first, first + COST_BLOCK < n ? first + COST_BLOCK : n, (int32_t)h, (int32_t)w, u, v, x0,
                           ok0, flow, flow_valid, grey0, d1, valid1, grey1, m, k, out);
}

/* scene.solve_scene's raw flow without depth, in one pass: raw |= the pixel took a motion
 * (source >= 0) but has no finite rigid flow, and its measured flow is valid and finite.
 * flow_rigid and flow (n, 2); raw (n,) 0/1, updated in place. */
void drisf_raw_without_depth(int64_t n, const int64_t *source, const float *flow_rigid, const uint8_t *flow_valid,
                             const float *flow, uint8_t *raw, int n_threads) {
    /* (a plain parallel loop: gcc's combined "parallel for simd" loses this file's no-fast-math
     * for isfinite, which then passes NaN) */
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t i = 0; i < n; ++i) {
        const int rigid = isfinite(flow_rigid[2 * i]) & isfinite(flow_rigid[2 * i + 1]);
        const int measured = (flow_valid[i] != 0) & isfinite(flow[2 * i]) & isfinite(flow[2 * i + 1]);
        raw[i] = (uint8_t)((raw[i] != 0) | ((source[i] >= 0) & !rigid & measured));
    }
}

/* assign._road's last step: out = has_depth & |z * ray - offset| < tolerance, with z = fxb / d and
 * each pixel's ray ray = (rx[x] + ry[y]) + n2, numpy's float32 operations in numpy's order (the
 * ray's two terms are numpy's; fxb, n2, offset and tolerance are rounded to float32 as numpy
 * rounds a float32 scalar and a Python number beside float32 arrays). */
void drisf_road_band(int64_t h, int64_t w, const float *d, const uint8_t *has_depth, const float *rx, const float *ry,
                     double n2_, double fxb_, double offset_, double tolerance_, uint8_t *out, int n_threads) {
    const float n2 = (float)n2_, fxb = (float)fxb_, offset = (float)offset_, tolerance = (float)tolerance_;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t y = 0; y < h; ++y) {
        for (int64_t x = 0; x < w; ++x) {
            const int64_t p = y * w + x;
            const float ray = (rx[x] + ry[y]) + n2;
            const float z = fxb / d[p];
            out[p] = (uint8_t)(has_depth[p] & (fabsf(z * ray - offset) < tolerance));
        }
    }
}

/* scene.ego_samples's per-pixel part: of the ``mask`` pixels on every stride-th row and column
 * from the first (solver.grid_stride picks it) whose rigid-flow target p + F(p) (float32, as torch
 * adds it) is finite and inside the image, in row-major order: |grey1(target) - grey0(p)| in
 * ``moved`` (grid_sample's bilinear read, align_corners and border padding, as sample_image
 * makes it) and |grey1(p) - grey0(p)| in ``still``. Returns how many. */
int64_t drisf_ego_samples(int64_t h, int64_t w, const uint8_t *mask, const float *flow, const float *grey0,
                          const float *grey1, int64_t stride, float *moved, float *still) {
    const float last_x = (float)(w - 1), last_y = (float)(h - 1);
    int64_t n = 0;
    for (int64_t y = 0; y < h; y += stride) {
        for (int64_t x = 0; x < w; x += stride) {
            const int64_t p = y * w + x;
            if (!mask[p]) continue;
            const float qu = (float)x + flow[2 * p], qv = (float)y + flow[2 * p + 1];
            if (!(isfinite(qu) && isfinite(qv) && qu >= 0.0f && qu <= last_x && qv >= 0.0f && qv <= last_y)) continue;
            const Bilinear b = bilinear_at(qu, qv, (int32_t)w, (int32_t)h);
            const float g_nw = grey1[b.at], g_ne = b.has_e ? grey1[b.at_e] : 0.0f, g_sw = b.has_s ? grey1[b.at_s] : 0.0f;
            const float g_se = b.has_e & b.has_s ? grey1[b.at_se] : 0.0f;
            /* torch's kernel sums the four products as a chain of fused multiply-adds. */
            const float warped = fmaf(g_se, b.se, fmaf(g_sw, b.sw, fmaf(g_ne, b.ne, g_nw * b.nw)));
            moved[n] = fabsf(warped - grey0[p]);
            still[n] = fabsf(grey1[p] - grey0[p]);
            ++n;
        }
    }
    return n;
}
