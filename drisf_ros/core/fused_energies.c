/* The three DRISF energies and their Gauss-Newton sums in one pass per chunk (CPU; float32, or float64 with -DDRISF_DOUBLE).
 *
 * The same mathematics as drisf_ros/core/energies.py (read its docstring first): for each
 * chunk of C points and each term the chunk's instance uses, every point's residual, IRLS
 * weight and Jacobian row(s) are formed in registers and summed straight into the chunk's
 * H (upper triangle), b and energy. Nothing per point is written to memory, which is what the
 * eager torch version cannot avoid (each of its ~60 elementwise passes streams megabytes).
 * Loops over points are `omp simd` reductions; chunks are split between OpenMP threads.
 *
 * Built and loaded by drisf_ros/core/fused.py; tested against the eager evaluator.
 */

#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <stdlib.h>

#ifdef DRISF_DOUBLE
typedef double real;
#define EXP exp
#define LOG log
#define FMAX fmax
#define FMIN fmin
#else
typedef float real;
#define EXP expf
#define LOG logf
#define FMAX fmaxf
#define FMIN fminf
#endif

typedef struct {
    int64_t n_chunks, chunk; /* K, C */
    int64_t width, height;
    double fx, fy, cx, cy;
    double alpha, eps2, min_depth;
    const real *motion;      /* (K, 12): R row-major, then t; X' = R X0 + t */
    const real *points0;     /* (K, 3, C) */
    /* (K, 3): row of chunk k in the arrays of term [photometric, rigid, flow], -1 if unused.
     * Each term's arrays hold only the chunks that use it (as the eager evaluator keeps them). */
    const int64_t *term_row;
    const real *photo_scale; /* (K_t, C) sqrt(2 alpha lambda) on usable points, 0 elsewhere */
    const real *intensity0;  /* (K_t, C) */
    const real *image1;      /* (H, W, 4): L1, fx dL1/du, fy dL1/dv, 0 per pixel */
    const real *rigid_scale; /* (K_t, C) */
    const real *points1;     /* (K_t, 3, C) */
    const real *flow_scale;  /* (K_t, C) */
    const real *neg_target_u, *neg_target_v; /* (K_t, C): cx - (u + F_u), cy - (v + F_v) */
    const real *floor;       /* (K, 3) floor of s per chunk and term (covariance mode) */
    real *pixel_scores;      /* (K, 6, C) g_p per pixel out (covariance mode), or NULL */
} Problem;

/* Per-chunk output rows. Plain: H upper triangle (21), b (6), energy. Covariance adds the
 * residual count, sum w r^2, the rho'' curvature (21) and sum over pixels g_p g_p^T (21). */
enum { OUT_H = 0, OUT_B = 21, OUT_E = 27, OUT_PLAIN = 28, OUT_COUNT = 28, OUT_WSQ = 29, OUT_CURV = 30,
       OUT_SCORE = 51, OUT_COV = 72 };
/* Statistics mode: per term, sum of |r|^2 and count over usable points (for the floor). */
enum { STATS = 6 };

enum { PLAIN = 0, STATISTICS = 1, COVARIANCE = 2 };

#define INLINE static inline __attribute__((always_inline))

#define SYM21(P) P##00, P##01, P##02, P##03, P##04, P##05, P##11, P##12, P##13, P##14, P##15, \
                 P##22, P##23, P##24, P##25, P##33, P##34, P##35, P##44, P##45, P##55
#define DECL21(P) real SYM21(P); P##00 = P##01 = P##02 = P##03 = P##04 = P##05 = P##11 = P##12 = \
    P##13 = P##14 = P##15 = P##22 = P##23 = P##24 = P##25 = P##33 = P##34 = P##35 = P##44 = \
    P##45 = P##55 = (real)0
/* P += s * u u^T (upper triangle) for a 6-vector u0..u5 */
#define OUTER21(P, s, u0, u1, u2, u3, u4, u5) do { \
    const real s0_ = (s) * (u0), s1_ = (s) * (u1), s2_ = (s) * (u2), s3_ = (s) * (u3), \
                s4_ = (s) * (u4), s5_ = (s) * (u5); \
    P##00 += s0_ * (u0); P##01 += s0_ * (u1); P##02 += s0_ * (u2); P##03 += s0_ * (u3); \
    P##04 += s0_ * (u4); P##05 += s0_ * (u5); P##11 += s1_ * (u1); P##12 += s1_ * (u2); \
    P##13 += s1_ * (u3); P##14 += s1_ * (u4); P##15 += s1_ * (u5); P##22 += s2_ * (u2); \
    P##23 += s2_ * (u3); P##24 += s2_ * (u4); P##25 += s2_ * (u5); P##33 += s3_ * (u3); \
    P##34 += s3_ * (u4); P##35 += s3_ * (u5); P##44 += s4_ * (u4); P##45 += s4_ * (u5); \
    P##55 += s5_ * (u5); } while (0)
#define STORE21(dst, P) do { real *d_ = (dst); \
    d_[0] += P##00; d_[1] += P##01; d_[2] += P##02; d_[3] += P##03; d_[4] += P##04; d_[5] += P##05; \
    d_[6] += P##11; d_[7] += P##12; d_[8] += P##13; d_[9] += P##14; d_[10] += P##15; \
    d_[11] += P##22; d_[12] += P##23; d_[13] += P##24; d_[14] += P##25; d_[15] += P##33; \
    d_[16] += P##34; d_[17] += P##35; d_[18] += P##44; d_[19] += P##45; d_[20] += P##55; } while (0)

/* Everything a term's loop accumulates; unused ones are dropped by the compiler per mode. */
#define ACC_DECL DECL21(h); DECL21(k); real g0 = 0, g1 = 0, g2 = 0, g3 = 0, g4 = 0, g5 = 0, \
    energy = 0, count = 0, wsq = 0, nsq_sum = 0
#define ACC_LIST SYM21(h), SYM21(k), g0, g1, g2, g3, g4, g5, energy, count, wsq, nsq_sum

/* The robust weight and energy of one point: s = |r|^2 + eps^2, w = scale^2 s_w^(alpha - 1)
 * with s_w = max(s, floor) (floor 0 outside the covariance), energy scale^2 s^alpha / (2 alpha). */
#define ROBUST(mode, live, scale, nsq, fl, w, sw) \
    const real s_ = (nsq) + eps2; \
    const real sw = (mode) == COVARIANCE ? FMAX(s_, (fl)) : s_; \
    const real sc2_ = (live) ? (scale) * (scale) : (real)0; \
    const real w = sc2_ * EXP(am1 * LOG(sw)); \
    if ((mode) == COVARIANCE) energy += sc2_ * EXP(alpha * LOG(s_)) * inv2a; \
    else energy += w * sw * inv2a

/* After a point's weight w, squared residual, score q = J^T r (6) and s_w: the covariance
 * extras, and g_p += w q into the chunk's per-pixel score. */
#define COV_EXTRAS(mode, live, w, sw, nsq, q0, q1, q2, q3, q4, q5, gp, i) \
    if ((mode) == COVARIANCE) { \
        count += (live) ? (real)1 : (real)0; \
        wsq += (w) * (nsq); \
        const real kap_ = curv * (w) / (sw); \
        OUTER21(k, kap_, q0, q1, q2, q3, q4, q5); \
        gp[0 * C + (i)] += (w) * (q0); gp[1 * C + (i)] += (w) * (q1); gp[2 * C + (i)] += (w) * (q2); \
        gp[3 * C + (i)] += (w) * (q3); gp[4 * C + (i)] += (w) * (q4); gp[5 * C + (i)] += (w) * (q5); \
    }

#define STATISTICS_POINT(live, nsq) nsq_sum += (live) ? (nsq) : (real)0; count += (live) ? (real)1 : (real)0

#define ACC_B(w, q0, q1, q2, q3, q4, q5) \
    g0 += (w) * (q0); g1 += (w) * (q1); g2 += (w) * (q2); g3 += (w) * (q3); g4 += (w) * (q4); g5 += (w) * (q5)

#define ACC_STORE(mode, out, stats, term) do { \
    if ((mode) == STATISTICS) { (stats)[2 * (term)] += nsq_sum; (stats)[2 * (term) + 1] += count; } \
    else { \
        STORE21((out) + OUT_H, h); \
        (out)[OUT_B + 0] += g0; (out)[OUT_B + 1] += g1; (out)[OUT_B + 2] += g2; \
        (out)[OUT_B + 3] += g3; (out)[OUT_B + 4] += g4; (out)[OUT_B + 5] += g5; \
        (out)[OUT_E] += energy; \
        if ((mode) == COVARIANCE) { \
            (out)[OUT_COUNT] += count; (out)[OUT_WSQ] += wsq; STORE21((out) + OUT_CURV, k); \
        } \
    } } while (0)

/* Constants, the chunk's motion and the term's per-point scale and covariance floor. */
#define CHUNK_SETUP(p, kk, term, scale_field) \
    const int64_t C = (p)->chunk; \
    const int64_t row = (p)->term_row[3 * (kk) + (term)]; \
    const real *scale = (p)->scale_field + row * C; \
    const real fl = mode == COVARIANCE ? (p)->floor[3 * (kk) + (term)] : (real)0; \
    const real *m_ = (p)->motion + 12 * (kk); \
    const real r00 = m_[0], r01 = m_[1], r02 = m_[2], r10 = m_[3], r11 = m_[4], r12 = m_[5], \
                r20 = m_[6], r21 = m_[7], r22 = m_[8], t0 = m_[9], t1 = m_[10], t2 = m_[11]; \
    const real *X0 = (p)->points0 + (kk) * 3 * C, *Y0 = X0 + C, *Z0 = X0 + 2 * C; \
    const real alpha = (p)->alpha, eps2 = (p)->eps2, am1 = alpha - (real)1, inv2a = (real)0.5 / alpha; \
    const real curv = (real)2 * (alpha - (real)1); \
    const real fx = (p)->fx, fy = (p)->fy, cx = (p)->cx, cy = (p)->cy, min_depth = (p)->min_depth; \
    (void)curv; (void)fx; (void)fy; (void)cx; (void)cy; (void)min_depth

#define TRANSFORM(i) \
    const real x = r00 * X0[i] + r01 * Y0[i] + r02 * Z0[i] + t0; \
    const real y = r10 * X0[i] + r11 * Y0[i] + r12 * Z0[i] + t1; \
    const real z = r20 * X0[i] + r21 * Y0[i] + r22 * Z0[i] + t2

#define PROJECT \
    const int front = z > min_depth; \
    const real c = (real)1 / FMAX(z, min_depth); \
    const real a = x * c, b = y * c

/* Points per block of the photometric loop (its scratch rows stay in L1). */
enum { BLOCK = 128 };
typedef real real4 __attribute__((vector_size(4 * sizeof(real))));

INLINE void photo_chunk(const Problem *p, int64_t kk, int mode, real *out, real *stats, real *gp) {
    CHUNK_SETUP(p, kk, 0, photo_scale);
    const int64_t W = p->width, H = p->height;
    const real wmax = (real)(W - 1), hmax = (real)(H - 1);
    const int32_t w32 = (int32_t)W, wlast = (int32_t)W - 1, hlast = (int32_t)H - 1;
    const real *i0 = p->intensity0 + row * C;
    const real4 *img = (const real4 *)p->image1;
    ACC_DECL;
    for (int64_t lo = 0; lo < C; lo += BLOCK) {
        const int n = (int)(C - lo < BLOCK ? C - lo : BLOCK);
        int32_t at[BLOCK], dx[BLOCK], dy[BLOCK];
        real ex[BLOCK], ey[BLOCK], li[BLOCK], gx[BLOCK], gy[BLOCK];
        /* Where each point lands: grid_sample's bilinear taps with border padding,
         * align_corners=True (coordinates clamped into the image). */
#pragma omp simd
        for (int j = 0; j < n; ++j) {
            const int64_t i = lo + j;
            TRANSFORM(i);
            PROJECT;
            (void)front;
            const real uc = FMIN(FMAX(fx * a + cx, (real)0), wmax), vc = FMIN(FMAX(fy * b + cy, (real)0), hmax);
            /* Clamped again as integers: a NaN coordinate (its conversion is undefined, INT_MIN on
             * x86) must not index outside the image; its weights are NaN and so is its term. */
            int32_t xa = (int32_t)uc, ya = (int32_t)vc;
            xa = xa < 0 ? 0 : (xa > wlast ? wlast : xa);
            ya = ya < 0 ? 0 : (ya > hlast ? hlast : ya);
            at[j] = ya * w32 + xa;
            dx[j] = xa < wlast ? 1 : 0;
            dy[j] = ya < hlast ? w32 : 0;
            ex[j] = uc - (real)xa;
            ey[j] = vc - (real)ya;
        }
        /* The taps: one vector load per corner gives L1 and both gradients (pixel-interleaved
         * image), far cheaper than twelve gathered scalars. */
        for (int j = 0; j < n; ++j) {
            const real4 *q = img + at[j];
            const real4 top = q[0] + (q[dx[j]] - q[0]) * ex[j];
            const real4 bot = q[dy[j]] + (q[dy[j] + dx[j]] - q[dy[j]]) * ex[j];
            const real4 v = top + (bot - top) * ey[j];
            li[j] = v[0];
            gx[j] = v[1];
            gy[j] = v[2];
        }
#pragma omp simd reduction(+ : ACC_LIST)
        for (int j = 0; j < n; ++j) {
            const int64_t i = lo + j;
            TRANSFORM(i);
            PROJECT;
            const real u = fx * a + cx, v = fy * b + cy;
            const int live = front & (u >= (real)0) & (u <= wmax) & (v >= (real)0) & (v <= hmax) & (scale[i] > (real)0);
            const real r = li[j] - i0[i];
            const real nsq = r * r;
            if (mode == STATISTICS) {
                STATISTICS_POINT(live, nsq);
            } else {
                ROBUST(mode, live, scale[i], nsq, fl, w, sw);
                /* J = [n, X' x n] with n = (gx c, gy c, -(gx a + gy b) c) */
                const real j0 = gx[j] * c, j1 = gy[j] * c, j2 = j0 * a + j1 * b;
                const real J0 = j0, J1 = j1, J2 = -j2, J3 = -(y * j2 + z * j1), J4 = z * j0 + x * j2, J5 = x * j1 - y * j0;
                OUTER21(h, w, J0, J1, J2, J3, J4, J5);
                ACC_B(w * r, J0, J1, J2, J3, J4, J5);
                COV_EXTRAS(mode, live, w, sw, nsq, J0 * r, J1 * r, J2 * r, J3 * r, J4 * r, J5 * r, gp, i);
            }
        }
    }
    ACC_STORE(mode, out, stats, 0);
}

INLINE void rigid_chunk(const Problem *p, int64_t kk, int mode, real *out, real *stats, real *gp) {
    CHUNK_SETUP(p, kk, 1, rigid_scale);
    const real *X1 = p->points1 + row * 3 * C, *Y1 = X1 + C, *Z1 = X1 + 2 * C;
    ACC_DECL;
#pragma omp simd reduction(+ : ACC_LIST)
    for (int64_t i = 0; i < C; ++i) {
        TRANSFORM(i);
        const real rx = x - X1[i], ry = y - Y1[i], rz = z - Z1[i];
        const real nsq = rx * rx + ry * ry + rz * rz;
        const int live = scale[i] > (real)0;
        if (mode == STATISTICS) {
            STATISTICS_POINT(live, nsq);
        } else {
            ROBUST(mode, live, scale[i], nsq, fl, w, sw);
            /* J_m = e_m^T [I, -hat(X')]; sum_m J_m^T J_m = [[I, -hat], [hat, -hat^2]] */
            OUTER21(h, w, (real)1, (real)0, (real)0, (real)0, z, -y);
            OUTER21(h, w, (real)0, (real)1, (real)0, -z, (real)0, x);
            OUTER21(h, w, (real)0, (real)0, (real)1, y, -x, (real)0);
            /* J^T r = [r, X' x r] */
            const real q3 = y * rz - z * ry, q4 = z * rx - x * rz, q5 = x * ry - y * rx;
            ACC_B(w, rx, ry, rz, q3, q4, q5);
            COV_EXTRAS(mode, live, w, sw, nsq, rx, ry, rz, q3, q4, q5, gp, i);
        }
    }
    ACC_STORE(mode, out, stats, 1);
}

INLINE void flow_chunk(const Problem *p, int64_t kk, int mode, real *out, real *stats, real *gp) {
    CHUNK_SETUP(p, kk, 2, flow_scale);
    const real *ntu = p->neg_target_u + row * C, *ntv = p->neg_target_v + row * C;
    ACC_DECL;
#pragma omp simd reduction(+ : ACC_LIST)
    for (int64_t i = 0; i < C; ++i) {
        TRANSFORM(i);
        PROJECT;
        const real ru = ntu[i] + fx * a, rv = ntv[i] + fy * b;
        const real nsq = ru * ru + rv * rv;
        const int live = front & (scale[i] > (real)0);
        if (mode == STATISTICS) {
            STATISTICS_POINT(live, nsq);
        } else {
            ROBUST(mode, live, scale[i], nsq, fl, w, sw);
            /* J_u = fx [c, 0, -a c, -a b, 1 + a^2, -b],  J_v = fy [0, c, -b c, -(1 + b^2), a b, a] */
            const real u0 = fx * c, u2 = -fx * a * c, u3 = -fx * a * b, u4 = fx * (1 + a * a), u5 = -fx * b;
            const real v1 = fy * c, v2 = -fy * b * c, v3 = -fy * (1 + b * b), v4 = fy * a * b, v5 = fy * a;
            OUTER21(h, w, u0, (real)0, u2, u3, u4, u5);
            OUTER21(h, w, (real)0, v1, v2, v3, v4, v5);
            const real q0 = u0 * ru, q1 = v1 * rv, q2 = u2 * ru + v2 * rv, q3 = u3 * ru + v3 * rv,
                        q4 = u4 * ru + v4 * rv, q5 = u5 * ru + v5 * rv;
            ACC_B(w, q0, q1, q2, q3, q4, q5);
            COV_EXTRAS(mode, live, w, sw, nsq, q0, q1, q2, q3, q4, q5, gp, i);
        }
    }
    ACC_STORE(mode, out, stats, 2);
}

/* sum over the chunk's pixels of g_p g_p^T */
INLINE void score_outer(int64_t C, const real *gp, real *out) {
    DECL21(s);
#pragma omp simd reduction(+ : SYM21(s))
    for (int64_t i = 0; i < C; ++i) {
        OUTER21(s, (real)1, gp[i], gp[C + i], gp[2 * C + i], gp[3 * C + i], gp[4 * C + i], gp[5 * C + i]);
    }
    STORE21(out, s);
}

INLINE int chunk_range(const Problem *p, int64_t k0, int64_t k1, int mode, real *out, real *stats) {
    const int64_t C = p->chunk;
    const int64_t stride = mode == COVARIANCE ? OUT_COV : OUT_PLAIN;
    real *gp = NULL;
    if (mode == COVARIANCE) {
        gp = (real *)malloc(sizeof(real) * 6 * (size_t)C);
        if (gp == NULL) return -1;
    }
    for (int64_t kk = k0; kk < k1; ++kk) {
        const int64_t *rows = p->term_row + 3 * kk;
        real *o = out == NULL ? NULL : out + kk * stride;
        real *st = stats == NULL ? NULL : stats + kk * STATS;
        if (gp != NULL)
            for (int64_t i = 0; i < 6 * C; ++i) gp[i] = (real)0;
        if (rows[0] >= 0) photo_chunk(p, kk, mode, o, st, gp);
        if (rows[1] >= 0) rigid_chunk(p, kk, mode, o, st, gp);
        if (rows[2] >= 0) flow_chunk(p, kk, mode, o, st, gp);
        if (gp != NULL) score_outer(C, gp, o + OUT_SCORE);
        if (gp != NULL && p->pixel_scores != NULL)
            for (int64_t i = 0; i < 6 * C; ++i) p->pixel_scores[kk * 6 * C + i] = gp[i];
    }
    free(gp);
    return 0;
}

/* Entry points (ctypes): parts [bounds[i], bounds[i + 1]) of the chunks, i < n_parts, shared
 * out among the threads of one OpenMP team. Loaded into a process that has torch, libgomp is
 * torch's own (same soname), so the team is torch's intra-op pool: no second set of threads
 * competing with it for the cores. out/stats rows are added to, so the caller zeroes them.
 * Returns 0, or -1 when scratch memory could not be allocated. */
/* One parallel region per entry point, so that each outlined body sees its mode as a constant. */
#define RUN_PARTS(mode, out, stats) do { \
    int failed_ = 0; \
    _Pragma("omp parallel num_threads(n_parts) reduction(| : failed_)") \
    { \
        const int nt_ = omp_get_num_threads(); \
        for (int part_ = omp_get_thread_num(); part_ < n_parts; part_ += nt_) \
            failed_ |= chunk_range(p, bounds[part_], bounds[part_ + 1], (mode), (out), (stats)) != 0; \
    } \
    return failed_ ? -1 : 0; } while (0)

int drisf_sums(const Problem *p, const int64_t *bounds, int n_parts, real *out) {
    RUN_PARTS(PLAIN, out, NULL);
}

int drisf_statistics(const Problem *p, const int64_t *bounds, int n_parts, real *stats) {
    RUN_PARTS(STATISTICS, NULL, stats);
}

int drisf_covariance_sums(const Problem *p, const int64_t *bounds, int n_parts, real *out) {
    RUN_PARTS(COVARIANCE, out, NULL);
}

int drisf_abi_version(void) { return 26; }
